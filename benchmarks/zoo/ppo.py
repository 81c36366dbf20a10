"""rl-zoo3 ``--conf-file benchmarks.zoo.ppo``: PPO + PG-RA on the built-in Mazes."""

from . import zoo_hyperparams

hyperparams = zoo_hyperparams("ppo-pgra")

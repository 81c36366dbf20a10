"""rl-zoo3 ``--conf-file benchmarks.zoo.a2c``: A2C + PG-RA on the built-in Mazes."""

from . import zoo_hyperparams

hyperparams = zoo_hyperparams("a2c-pgra")

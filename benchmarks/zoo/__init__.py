"""
rl-zoo3 hyper-parameter files for A2C/PPO + PG-RA on the built-in Mazes, built from the benchmark's
defaults (``benchmarks/hyperparams.yml``), so both train the same agent::

    python -m rl_zoo3.train --algo a2c --env sb3_pgra/Maze8-v0 --gym-packages sb3_pgra --conf-file benchmarks.zoo.a2c
"""

from __future__ import annotations

from typing import Any

from sb3_pgra import FourierFeaturesExtractor

from ..config import resolve

# RL steps per Maze: the budgets of benchmarks/RESULTS.md (300k on 2^4, 2^8 and 2^16; 1M on 2^12 and 2^20).
BUDGETS = {"maze4": 300_000, "maze8": 300_000, "maze12": 1_000_000, "maze16": 300_000, "maze20": 1_000_000}
# Maze-2^20 as RESULTS.md, "A million actions", ran it: rows from the env's actuator bits, a 200k-step initial phase.
SETTINGS = {"maze20": {"wrapper.action_features": "actuator_bits", "pgra.initial_phase_steps": 200_000}}


def zoo_hyperparams(algorithm: str) -> dict[str, dict[str, Any]]:
    """
    :param algorithm: ``"a2c-pgra"`` or ``"ppo-pgra"``
    :return: rl-zoo3's ``hyperparams``: gymnasium id -> the algorithm's settings, the wrapper as
        ``vec_env_wrapper`` and the action-representation callback as ``callback``
    """
    hyperparams = {}
    for env in BUDGETS:
        config = resolve(env, algorithm, SETTINGS.get(env))
        policy_kwargs = dict(config.policy_kwargs)
        if config.features == "fourier":
            policy_kwargs["features_extractor_class"] = FourierFeaturesExtractor  # a class: rl-zoo3 does not import it
        hyperparams[config.env_id.partition(":")[2]] = {
            "policy": "sb3_pgra.PGRAPolicy",
            "n_envs": config.n_envs,
            "n_timesteps": BUDGETS[env],
            "policy_kwargs": policy_kwargs,
            "vec_env_wrapper": [{"sb3_pgra.VecActionEmbedding": {"embedding_dim": config.embedding_dim, **config.wrapper}}],
            "callback": [{"sb3_pgra.ActionRepresentationCallback": dict(config.pgra)}],
            **config.hyperparams,
        }
    return hyperparams

"""
Where the initial phase's time goes (``python -m benchmarks.initial_phase``): for each env and
seed, the default phase of :class:`~sb3_pgra.ActionRepresentationCallback` run alone (``learn(1)``),
its random env steps timed against the same env stepped bare, its fitting epochs and their cost,
and the table it leaves (R² against the true moves, loss against an untrained table's). The
envs: the Maze at 2^8, 2^12 and 2^16 actions and ``moves2000``, a user's own env of 2,000 random
2-D moves (``benchmarks.domains``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch as th
from stable_baselines3 import A2C
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.utils import set_random_seed

from sb3_pgra import ActionRepresentationCallback, PGRAPolicy, VecActionEmbedding

from .config import env_id_for, env_kwargs_for


def bare_steps_per_second(env_name: str, steps: int, seed: int) -> float:
    """:return: Env steps per second of the same 8-env VecEnv, stepped with random actions and nothing else."""
    venv = make_vec_env(env_id_for(env_name), n_envs=8, seed=seed, env_kwargs=env_kwargs_for(env_name))
    rng = np.random.default_rng(seed)
    venv.reset()
    start = time.perf_counter()
    for _ in range(steps // 8):
        venv.step(rng.integers(venv.action_space.n, size=8))
    return steps / (time.perf_counter() - start)


def phase_row(env_name: str, seed: int) -> dict[str, float]:
    """:return: The default initial phase's figures on one env and seed."""
    set_random_seed(seed)
    venv = make_vec_env(env_id_for(env_name), n_envs=8, seed=seed, env_kwargs=env_kwargs_for(env_name))
    model = A2C(PGRAPolicy, VecActionEmbedding(venv, embedding_dim=2), seed=seed)
    callback = ActionRepresentationCallback(seed=seed, verbose=0)
    start = time.perf_counter()
    model.learn(1, callback=callback)
    stats = dict(callback.initial_phase_stats)
    stats["wall_s"] = time.perf_counter() - start
    stats["n_actions"] = float(venv.action_space.n)
    stats["negative_samples"] = float(callback.trainer.negative_count or 0)
    return stats


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog=f"python -m {__package__}.initial_phase", description=__doc__)
    parser.add_argument("--envs", nargs="+", default=["maze8", "maze12", "moves2000", "maze16"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    print("| env | actions | seed | random steps | collect s | bare env steps/s | collecting steps/s | epochs "
          "| fit s | s per epoch | softmax classes | loss (uniform) | R² | wall s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for env_name in args.envs:
        for seed in args.seeds:
            row = phase_row(env_name, seed)
            bare = bare_steps_per_second(env_name, 20_000, seed)
            classes = int(row["negative_samples"]) + 1 if row["negative_samples"] else int(row["n_actions"])
            cells = [env_name, f"{row['n_actions']:,.0f}", seed, f"{row['random_steps']:,.0f}", f"{row['collect_time_s']:.1f}",
                     f"{bare:,.0f}", f"{row['random_steps'] / row['collect_time_s']:,.0f}", f"{row['epochs']:.0f}",
                     f"{row['fit_time_s']:.1f}", f"{row['fit_time_s'] / row['epochs']:.2f}", f"{classes:,}",
                     f"{row['loss']:.3f} ({row['uniform_loss']:.3f})", f"{row.get('structure_r2', float('nan')):.3f}",
                     f"{row['wall_s']:.1f}"]  # fmt: skip
            print("| " + " | ".join(map(str, cells)) + " |", flush=True)


if __name__ == "__main__":
    main()

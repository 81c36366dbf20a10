"""
Cost of the recommender MDPs (``python -m benchmarks.recommender_speed``): seconds to build an env
from a synthetic click log of ``--clicks`` clicks (log generation timed apart), and plain
``env.step`` steps/s with uniformly random actions, for that env and the registered domains; with
``--catalogue`` sizes, the same for ``sb3_pgra/Catalogue-v0`` of that many items, each built in a
process of its own so that its peak memory (``ru_maxrss``: the interpreter and its imports
included, about 0.35 GiB) is its own.
"""

from __future__ import annotations

import argparse
import resource
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import gymnasium as gym
import numpy as np
import pandas as pd

import sb3_pgra  # noqa: F401  (registers the ids)
from sb3_pgra import NGramRecommenderEnv, synthetic_click_log


def steps_per_second(env: gym.Env, steps: int, seed: int = 0) -> float:
    actions = np.random.default_rng(seed).integers(env.action_space.n, size=steps).tolist()
    env.reset(seed=seed)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def catalogue_cost(n_items: int, steps: int) -> dict:
    """:return: A row of the table for ``sb3_pgra/Catalogue-v0`` of ``n_items`` items, built in this process."""
    start = time.perf_counter()
    env = gym.make("sb3_pgra/Catalogue-v0", n_items=n_items).unwrapped
    built = time.perf_counter() - start
    peak_build = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux
    return {
        "env": f"sb3_pgra/Catalogue-v0 n_items={n_items:,}: {len(env.model.clicks):,} clicks, {env.action_space.n:,} kept",
        "log s": np.nan,
        "build s": built,  # the log's generation included
        "steps/s": steps_per_second(env, steps),
        "peak GiB": peak_build,
        "n-gram rows": len(env.model.ngram.indptr) - 1,
    }


def catalogue_rows(sizes: list[int], steps: int) -> list[dict]:
    """:return: :func:`catalogue_cost` of every size, each in a fresh (spawned) process of its own."""
    rows = []
    for n_items in sizes:
        with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
            rows.append(pool.submit(catalogue_cost, n_items, steps).result())
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--clicks", type=float, default=1e7, help="size of the synthetic log")
    parser.add_argument("--items", type=int, default=5000)
    parser.add_argument("--steps", type=int, default=100_000, help="env steps per measurement")
    parser.add_argument("--catalogue", nargs="*", type=float, default=[], help="sizes of sb3_pgra/Catalogue-v0 to build")
    args = parser.parse_args()
    rows = []
    rows += catalogue_rows([int(n_items) for n_items in args.catalogue], args.steps)
    start = time.perf_counter()
    log = synthetic_click_log(args.items, n_sessions=int(args.clicks / 12), seed=0)
    generated = time.perf_counter()
    env = NGramRecommenderEnv.from_log(log, order_col="position", n=3)
    built = time.perf_counter()
    label = f"from_log: {len(log):,} clicks, {env.action_space.n} items, n=3"
    rows.append(
        {"env": label, "log s": generated - start, "build s": built - generated, "steps/s": steps_per_second(env, args.steps)}
    )
    registered = [("sb3_pgra/Tutorials-v0", {}), ("sb3_pgra/SoftwareTools-v0", {})]
    registered += [
        (f"sb3_pgra/{domain}Choice-v0", {"item_bias_std": sigma})
        for domain in ("Tutorials", "SoftwareTools")
        for sigma in (0.0, 2.0)
    ]
    for env_id, kwargs in registered:
        start = time.perf_counter()
        env = gym.make(env_id, **kwargs).unwrapped  # the plain env, as the spec says: no checker wrappers
        rows.append(
            {
                "env": env_id + "".join(f" {key}={value:g}" for key, value in kwargs.items()),
                "log s": np.nan,
                "build s": time.perf_counter() - start,
                "steps/s": steps_per_second(env, args.steps),
            }
        )
    print(pd.DataFrame(rows).to_string(index=False, float_format=lambda x: f"{x:,.2f}"))


if __name__ == "__main__":
    main()

"""
What carries over to an item's nearest rows (``python -m benchmarks.carry_over``): on benchmark
recommender envs, ``sb3_pgra.envs.neighbour_transfer`` of the three values it reads (the chance of
a click, that chance times the item's reward, and Q* under the env's known user model) over the
item features, and over the learned tables that finished runs saved (``--runs``: run folders with a
``table.npy``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import numpy as np

import sb3_pgra  # noqa: F401 (registers the envs)
from sb3_pgra.envs import neighbour_transfer
from sb3_pgra.envs.transfer import VALUES

from .config import env_id_for, env_kwargs_for

HEADER = (
    "| env | rows | carry-over of the chance | of chance × reward | of Q* | best item's Q* | its 10 nearest rows' "
    "| a random item's |"
)


def carry_over_row(env: str, rows: str, table: np.ndarray | None, contexts: int, seed: int) -> str:
    """:return: One markdown row: the three carry-overs of ``env``'s user over ``table`` (``None``: the item features)"""
    recommender = gym.make(env_id_for(env), **env_kwargs_for(env)).unwrapped
    transfers = {
        value: neighbour_transfer(
            recommender.model, table=table, response=recommender.response, n_contexts=contexts, seed=seed, value=value
        )
        for value in VALUES
    }
    q = transfers["return"]
    cells = [f"{transfers[value].carry_over:.2f}" for value in VALUES] + [
        f"{q.best:.1f}",
        f"{q.neighbours:.1f}",
        f"{q.random:.1f}",
    ]
    return f"| {env} | {rows} | " + " | ".join(cells) + " |"


def run_tables(runs: list[Path]) -> list[tuple[str, str, np.ndarray]]:
    """:return: (env, run name, table) of every run folder holding a ``table.npy``"""
    tables = []
    for run in runs:
        path = run / "table.npy"
        if path.exists():
            env = json.loads((run / "result.json").read_text())["env"]
            tables.append((env, run.name, np.load(path)))
    return tables


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.carry_over", description=__doc__)
    parser.add_argument(
        "--envs",
        nargs="*",
        default=["tutorials-choice-norepeat-sigma0", "software-choice-norepeat-sigma0"],
        help="over item features",
    )
    parser.add_argument("--runs", nargs="*", type=Path, default=[], help="run folders whose learned tables to measure too")
    parser.add_argument("--contexts", type=int, default=1000, help="contexts drawn from the log")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(HEADER)
    print("|" + "---|" * (HEADER.count("|") - 1))
    for env in args.envs:
        print(carry_over_row(env, "item features", None, args.contexts, args.seed), flush=True)
    for env, name, table in run_tables(args.runs):
        print(carry_over_row(env, f"learned ({name})", table, args.contexts, args.seed), flush=True)


if __name__ == "__main__":
    main()

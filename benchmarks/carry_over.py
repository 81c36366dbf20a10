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
from sb3_pgra.envs.transfer import VALUES, checked_rows, context_values, table_carry_over

from .config import env_id_for, env_kwargs_for

NEAREST = 10
HEADER = (
    f"| env | rows | carry-over of the chance | of chance × reward | of Q* | best item's Q* | its {NEAREST} nearest rows' "
    "| a random item's |"
)


def carry_over_rows(
    env: str, tables: list[tuple[str, np.ndarray | None]], contexts: int, seed: int, k: int = NEAREST
) -> list[str]:
    """
    :param tables: (name, table) pairs; a ``None`` table: the item features
    :param k: Nearest rows per item
    :return: One markdown row per table: the three carry-overs of ``env``'s user over it, each value
        computed once for all the tables (Q* plans)
    """
    recommender = gym.make(env_id_for(env), **env_kwargs_for(env)).unwrapped
    model, response = recommender.model, recommender.response
    for _, table in tables:  # a wrong-sized table fails before Q* plans, not after
        if table is not None:
            checked_rows(table, model.ngram.n_items)
    settings = dict(n_contexts=contexts, seed=seed, reward=recommender.reward)
    values = {value: context_values(model, response, value=value, **settings) for value in VALUES}
    lines = []
    for name, table in tables:
        rows = model.features if table is None else table
        transfers = {value: table_carry_over(values[value], rows, k) for value in VALUES}
        q = transfers["return"]
        cells = [f"{transfers[value].carry_over:.2f}" for value in VALUES]
        cells += [f"{q.best:.1f}", f"{q.neighbours:.1f}", f"{q.random:.1f}"]
        lines.append(f"| {env} | {name} | " + " | ".join(cells) + " |")
    return lines


def run_tables(runs: list[Path]) -> list[tuple[str, str, np.ndarray]]:
    """
    :return: (env, name, table) of every run folder holding a ``table.npy``; the name is the folder's,
        or its path as given where two folders share a name (runs of one grid under two outputs)
    """
    names = [run.name for run in runs]
    tables = []
    for run in runs:
        path = run / "table.npy"
        if path.exists():
            env = json.loads((run / "result.json").read_text())["env"]
            tables.append((env, run.name if names.count(run.name) == 1 else str(run), np.load(path)))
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
    tables: dict[str, list[tuple[str, np.ndarray | None]]] = {env: [("item features", None)] for env in args.envs}
    for env, name, table in run_tables(args.runs):
        tables.setdefault(env, []).append((f"learned ({name})", table))
    for env, env_tables in tables.items():
        print("\n".join(carry_over_rows(env, env_tables, args.contexts, args.seed)), flush=True)


if __name__ == "__main__":
    main()

"""
What a learning table's drift costs the approximate mapping: A2C + PG-RA trains with the table
learning online and an index that is never rebuilt (``rebuild_every=None``); every ``--every``
rollouts, the rollout's own embeddings and uniform box points are mapped through that stale index,
through a fresh one built over the current table, and exactly. Recall@1 against the exact row,
per table change since the build, says how often to rebuild (``ApproximateIndex(rebuild_every=k)``).

``python -m benchmarks.index_staleness --env maze16 --steps 200000 --output benchmark-results/index_staleness``
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_pgra import ApproximateIndex, VecActionEmbedding

from .config import parse_override, resolve
from .runner import build_model

COLUMNS = ["RL steps", "table changes since build", "fresh build s", "queries", "recall stale", "recall fresh"]


class StalenessProbe(BaseCallback):
    """
    Every ``every`` rollouts: recall@1 of the wrapper's (never rebuilt) index and of a fresh one.

    :param wrapper: The training env's :class:`~sb3_pgra.VecActionEmbedding`, with the approximate mapping
    :param every: Rollouts between probes
    :param box_points: Uniform points of ``[-1, 1]^d`` mapped at every probe, beside the rollout's embeddings
    :param writer: Where each probe's rows go
    """

    def __init__(self, wrapper: VecActionEmbedding, every: int, box_points: np.ndarray, writer: csv.DictWriter):
        super().__init__()
        self.wrapper, self.every, self.box_points, self.writer = wrapper, every, box_points, writer
        self.rollouts = 0

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self.rollouts += 1
        index = self.wrapper.approximate_index
        table = self.wrapper.action_representation
        if self.rollouts % self.every or index is None or index.changes_since_build(table) is None:
            return
        space = self.wrapper.action_space
        rollout = np.clip(self.model.rollout_buffer.actions.reshape(-1, table.embedding_dim), space.low, space.high)
        settings = {name: getattr(index, name) for name in ("n_lists", "n_probe", "candidates", "seed", "threads")}
        fresh = ApproximateIndex(**settings, rebuild_every=None)
        start = time.perf_counter()
        table.map_to_actions(self.box_points[:1], index=fresh)  # builds it
        build_seconds = time.perf_counter() - start
        for kind, queries in (("rollout", rollout.astype(np.float32)), ("box", self.box_points)):
            exact = table.map_to_actions(queries).numpy()
            row: dict[str, Any] = {
                "RL steps": self.num_timesteps,
                "table changes since build": index.changes_since_build(table),
                "fresh build s": round(build_seconds, 2),
                "queries": kind,
                "recall stale": round(float((table.map_to_actions(queries, index=index).numpy() == exact).mean()), 4),
                "recall fresh": round(float((table.map_to_actions(queries, index=fresh).numpy() == exact).mean()), 4),
            }
            self.writer.writerow(row)
            print("| " + " | ".join(str(row[column]) for column in COLUMNS) + " |", flush=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="maze16")
    parser.add_argument("--algo", default="a2c-pgra")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--every", type=int, default=250, help="rollouts between probes")
    parser.add_argument("--box-points", type=int, default=1024)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="settings over the benchmark's, as python -m benchmarks --set")  # fmt: skip
    parser.add_argument("--output", type=Path, default=Path("benchmark-results/index_staleness"))
    args = parser.parse_args(argv)
    # The table learns online, and the index is never rebuilt: the drift's whole cost shows.
    overrides = {"pgra.freeze": False, "wrapper.mapping": "approximate", "wrapper.mapping_kwargs": {"rebuild_every": None}}
    overrides.update(dict(parse_override(text) for text in args.overrides))
    config = resolve(args.env, args.algo, overrides)
    args.output.mkdir(parents=True, exist_ok=True)
    model, callbacks = build_model(config, args.seed, args.output / "tb")
    wrapper = model.get_env()
    assert isinstance(wrapper, VecActionEmbedding), "the probe needs the PG-RA wrapper as the model's env"
    box = np.random.default_rng(args.seed).uniform(-1, 1, (args.box_points, wrapper.embedding_dim)).astype(np.float32)
    path = args.output / f"{args.env}__{args.algo}__seed{args.seed}.csv"
    print(f"{args.env}, {args.algo}, seed {args.seed}: rows into {path}")
    print("| " + " | ".join(COLUMNS) + " |\n|" + "---|" * len(COLUMNS))
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, COLUMNS)
        writer.writeheader()
        model.learn(args.steps, callback=[*callbacks, StalenessProbe(wrapper, args.every, box, writer)])


if __name__ == "__main__":
    main()

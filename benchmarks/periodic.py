"""Callbacks that add a row every so many env steps to a CSV file: the evaluation curve, the DPG-RA trace."""

from __future__ import annotations

import csv
from pathlib import Path

from stable_baselines3.common.callbacks import BaseCallback


class PeriodicRecorder(BaseCallback):
    """
    Adds :meth:`record`'s row every ``every`` env steps, counted from where ``learn()`` starts (and
    there too, with ``at_start``), and rewrites ``csv_path`` with every row so far after each, so a
    run stopped part-way keeps its rows.

    :param every: Env steps between rows
    :param csv_path: Where the rows go
    :param at_start: Also add a row when ``learn()`` starts (after the callbacks before this one in
        the list, e.g. the PG-RA callback's initial phase or a warm start)
    """

    def __init__(self, every: int, csv_path: Path, at_start: bool = False):
        super().__init__()
        self.every, self.csv_path, self.at_start = every, Path(csv_path), at_start
        self.rows: list[dict[str, float]] = []
        self._next = every

    def record(self) -> dict[str, float]:
        """:return: The row for the current step (every row with the same keys)"""
        raise NotImplementedError

    def add_row(self) -> dict[str, float]:
        """Record a row now, append it and rewrite the CSV file; :return: the row."""
        row = self.record()
        self.rows.append(row)
        with self.csv_path.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(row))
            writer.writeheader()
            writer.writerows(self.rows)
        return row

    def _on_training_start(self) -> None:
        self._next = self.num_timesteps + self.every  # a learn() that goes on from an earlier one's steps
        if self.at_start:
            self.add_row()

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._next += self.every
            self.add_row()
        return True

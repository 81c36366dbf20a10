"""Live progress of a benchmark grid: finished runs, and where each running run is."""

from __future__ import annotations

import sys
import time
from collections.abc import MutableMapping
from typing import Any, TextIO

from stable_baselines3.common.callbacks import BaseCallback
from tqdm import tqdm


class RunProgress(BaseCallback):
    """
    Reports a run's env steps and its last evaluation into a mapping shared with the grid's main
    process (a ``multiprocessing.Manager`` dict), about every hundredth of the run.

    :param status: The shared mapping, run name -> one-line status
    :param name: This run's name
    :param total_steps: The run's RL budget
    :param last_score: Returns the last evaluation's score as text ("" before the first)
    """

    def __init__(self, status: MutableMapping[str, str], name: str, total_steps: int, last_score: Any):
        super().__init__()
        self.status, self.name, self.total_steps, self.last_score = status, name, total_steps, last_score
        self._every = max(1_000, total_steps // 100)
        self._next = 0

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._next = self.num_timesteps + self._every
            self._report()
        return True

    def _on_training_end(self) -> None:
        self._report()

    def _report(self) -> None:
        score = self.last_score()
        steps = f"{self.num_timesteps / 1e3:.0f}k/{self.total_steps / 1e3:.0f}k"
        self.status[self.name] = steps + (f", eval {score}" if score else "")


class GridProgress:
    """
    The grid's display in one terminal: a bar of finished runs whose description lists the running
    ones. Where the output is not a terminal (CI logs), a plain status line every ``log_every``
    seconds and one per finished run instead.

    :param total: Runs in the grid
    :param status: The mapping the runs report into (:class:`RunProgress`)
    :param stream: Where it writes (standard error by default)
    :param log_every: Seconds between status lines when ``stream`` is not a terminal
    """

    def __init__(self, total: int, status: MutableMapping[str, str], stream: TextIO | None = None, log_every: float = 60.0):
        self.total, self.status, self.done = total, status, 0
        self.stream = stream or sys.stderr
        self.interactive = self.stream.isatty()
        self.log_every = log_every
        self._last_line = time.monotonic()
        self.bar = tqdm(total=total, desc="benchmark runs", unit="run", file=self.stream) if self.interactive else None

    def running(self) -> str:
        """:return: Every running run's status, one line."""
        return "; ".join(f"{name}: {line}" for name, line in sorted(dict(self.status).items()))

    def finished(self, result: dict) -> None:
        """Count a finished run (its status line goes)."""
        self.done += 1
        self.status.pop(f"{result['env']} {result['algorithm']} s{result['seed']}", None)
        summary = f"{result['env']} {result['algorithm']} s{result['seed']}: success {result['final_success_rate']:.2f}"
        if self.bar is not None:
            self.bar.update()
            self.bar.set_postfix_str(summary)
        else:
            self._line(f"finished {summary}")

    def tick(self) -> None:
        """Show the running runs: on the bar, or as a line once ``log_every`` seconds have passed."""
        if self.bar is not None:
            self.bar.set_description_str(f"benchmark runs [{self.running()}]" if self.status else "benchmark runs")
        elif time.monotonic() - self._last_line >= self.log_every and self.status:
            self._line(f"running {self.running()}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def _line(self, text: str) -> None:
        self._last_line = time.monotonic()
        print(f"[{time.strftime('%H:%M:%S')}] {self.done}/{self.total} runs done; {text}", file=self.stream, flush=True)

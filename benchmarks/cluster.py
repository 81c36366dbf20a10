"""
Where a grid's runs execute: local processes (the default), or the tasks of a Ray cluster
(``--cluster ray``), with the same resume semantics, results and report.

On Ray, each run trains in a scratch folder of the node that took it, and its whole run folder
(TensorBoard logs, evaluation curve, table, ``result.json``) comes back to the driver's ``--output``:
the nodes need no shared file system, only sb3-pgra installed (the ``cluster`` extra). Finished runs
are found in ``--output`` before anything is sent, as :func:`~benchmarks.runner.run_one` finds them
locally; a run whose node died is simply run again.
"""

from __future__ import annotations

import io
import shutil
import tarfile
import tempfile
from collections.abc import Callable, Iterator, MutableMapping
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import contextmanager
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from .config import RunConfig
from .runner import run_name, run_one

# submit(config, seed, total_steps, eval_freq, eval_episodes) -> the run's result, when it lands in the output folder
Submit = Callable[[RunConfig, int, int, int, int], "Future[dict]"]


@contextmanager
def local_processes(output: Path, workers: int) -> Iterator[tuple[Submit, MutableMapping[str, str]]]:
    """One spawned process per run, ``workers`` at a time; the runs report into a Manager dict."""
    context = get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, max_tasks_per_child=1)  # clean peak memory
    with context.Manager() as manager, pool:
        status = manager.dict()

        def submit(config: RunConfig, seed: int, *budget: int) -> Future[dict]:
            return pool.submit(run_one, config, seed, *budget, output, status)

        yield submit, status


@contextmanager
def ray_tasks(output: Path, workers: int, address: str | None = None) -> Iterator[tuple[Submit, MutableMapping[str, str]]]:
    """
    One Ray task (one CPU) per run.

    :param address: A running cluster's address (``"auto"`` finds the one ``ray start`` made on this
        machine); ``None`` starts a local instance of ``workers`` CPUs for this grid alone
    """
    import ray

    started = not ray.is_initialized()
    if started:
        ray.init(address=address, num_cpus=workers if address is None else None, include_dashboard=False, log_to_driver=False)
    try:
        status = RemoteStatus(ray.remote(StatusBoard).remote())
        task = ray.remote(num_cpus=1, max_calls=1)(run_in_scratch)  # a fresh worker per run, as local ones

        def submit(config: RunConfig, seed: int, *budget: int) -> Future[dict]:
            landed: Future[dict] = Future()
            finished = output / "runs" / run_name(config.env, config.algorithm, seed) / "result.json"
            if finished.exists():  # resume: as run_one skips it, without sending it anywhere
                landed.set_result(run_one(config, seed, *budget, output))
                return landed
            shipped = task.remote(config, seed, *budget, status).future()
            shipped.add_done_callback(lambda done: land(done, landed, output))
            return landed

        yield submit, status
    finally:
        if started:
            ray.shutdown()


def run_in_scratch(
    config: RunConfig, seed: int, total_steps: int, eval_freq: int, eval_episodes: int, status: MutableMapping[str, str]
) -> tuple[dict, bytes]:
    """On a node: :func:`run_one` into a scratch folder; :return: its result and its run folder, archived."""
    with tempfile.TemporaryDirectory(prefix="sb3-pgra-run-") as scratch:
        result = run_one(config, seed, total_steps, eval_freq, eval_episodes, Path(scratch), status)
        archive = io.BytesIO()
        with tarfile.open(fileobj=archive, mode="w:gz") as tar:
            tar.add(Path(scratch) / "runs", arcname="runs")
        return result, archive.getvalue()


def land(shipped: Future, landed: Future, output: Path) -> None:
    """Unpack a run's archive into ``output`` (replacing a killed local attempt) and pass its result on."""
    try:
        result, archive = shipped.result()
        run_dir = output / "runs" / run_name(result["env"], result["algorithm"], result["seed"])
        if run_dir.exists():
            shutil.rmtree(run_dir)
        with tarfile.open(fileobj=io.BytesIO(archive), mode="r:gz") as tar:
            tar.extractall(output, filter="data")
        landed.set_result(result)
    except BaseException as error:  # the driver's wait loop re-raises it
        landed.set_exception(error)


class StatusBoard:
    """A Ray actor holding each running run's status line (the cluster's stand-in for a Manager dict)."""

    def __init__(self) -> None:
        self.lines: dict[str, str] = {}

    def set(self, name: str, line: str) -> None:
        self.lines[name] = line

    def delete(self, name: str) -> None:
        self.lines.pop(name, None)

    def snapshot(self) -> dict[str, str]:
        return dict(self.lines)


class RemoteStatus(MutableMapping):
    """The :class:`StatusBoard` actor as the mapping the runs and the grid's display use: writes do not wait."""

    def __init__(self, board: Any):
        self.board = board

    def __setitem__(self, name: str, line: str) -> None:
        self.board.set.remote(name, line)

    def __delitem__(self, name: str) -> None:
        self.board.delete.remote(name)

    def __getitem__(self, name: str) -> str:
        return self._snapshot()[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._snapshot())

    def __len__(self) -> int:
        return len(self._snapshot())

    def _snapshot(self) -> dict[str, str]:
        import ray

        return ray.get(self.board.snapshot.remote())

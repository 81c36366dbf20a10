"""
The exact mapping against the approximate one (``VecActionEmbedding(mapping="approximate")``, faiss's
inverted file through :class:`sb3_pgra.ApproximateIndex`) and against hnswlib's graph index, on large
tables: milliseconds per call, recall@1 against the exact row, the distance ratio of a miss, build
time and the memory an index keeps.

``pip install "sb3-pgra[ann]"`` first, and ``pip install hnswlib`` for ``--hnsw-ef``.
``python -m benchmarks.approximate_index --actions 1e6 1e7 --hnsw-ef 16 64 --output benchmark-results/approximate_index``
"""

from __future__ import annotations

import argparse
import csv
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_pgra import ActionRepresentation, ApproximateIndex
from sb3_pgra.approximate_index import default_lists

from .speed import seconds_per_call

Search = Callable[[np.ndarray], np.ndarray]
Rows = Callable[[np.ndarray], np.ndarray]


def median_ms(search: Search, queries: list[np.ndarray]) -> float:
    """:return: Median milliseconds per call of ``search`` over the query batches (after one warm-up call)."""
    search(queries[0])
    return 1e3 * float(np.median(seconds_per_call(search, queries)))


def query_batches(rows: Rows, n_actions: int, dim: int, batch: int, calls: int, kind: str, seed: int) -> list[np.ndarray]:
    """
    :param rows: Gives the table's rows of an array of action ids
    :param kind: ``"box"``: uniform points of ``[-1, 1]^d`` (undirected exploration); ``"near"``: rows
        plus Gaussian noise of std 0.05 (a policy that has settled near its actions)
    """
    rng = np.random.default_rng(seed)
    shape = (batch, dim)
    if kind == "box":
        return [rng.uniform(-1.0, 1.0, shape).astype(np.float32) for _ in range(calls)]
    near = [rows(rng.integers(n_actions, size=batch)) for _ in range(calls)]
    return [(row + rng.normal(0.0, 0.05, shape)).astype(np.float32) for row in near]


def agreement(found: np.ndarray, exact: np.ndarray, rows: Rows, queries: np.ndarray) -> tuple[float, float, float, float]:
    """
    :return: Recall@1 (the share of queries given the exact mapping's row), the share given a row at
        least as near as it (distances in float64: in a dense table the mapping's float32 scores can
        rank near-ties either way), and the mean and worst ratio of found to exact distance
    """
    queries64 = queries.astype(np.float64)
    found_distance = ((rows(found).astype(np.float64) - queries64) ** 2).sum(axis=1)
    exact_distance = ((rows(exact).astype(np.float64) - queries64) ** 2).sum(axis=1)
    ratio = np.sqrt(found_distance / np.maximum(exact_distance, 1e-300))
    return (
        float((found == exact).mean()),
        float((found_distance <= exact_distance).mean()),
        float(ratio.mean()),
        float(ratio.max()),
    )


def index_gigabytes(search: str, n_actions: int, dim: int, n_lists: int, m: int) -> float:
    """
    :return: What a search keeps beside the table, in GB: the exact mapping's cached score matrix
        ``(d + 1) x n`` float32; faiss's inverted file, each row's code of 4 bits per coordinate (d >= 8)
        or its d floats, its int64 id, and the cells' centroids; hnswlib's graph, each row's d
        floats, 2M level-0 links, their count and its label
    """
    if search.startswith("exact"):
        return 4 * (dim + 1) * n_actions / 1e9
    if search.startswith("approximate"):
        per_row = (dim + 1) // 2 if dim >= 8 else 4 * dim  # ApproximateIndex's codes, or the rows themselves
        return (n_actions * (per_row + 8) + n_lists * 4 * dim) / 1e9
    return n_actions * (4 * dim + 4 * 2 * m + 4 + 8) / 1e9


def timed(make: Callable[[], Search]) -> tuple[Search, float]:
    """:return: The search ``make`` builds and its build seconds."""
    start = time.perf_counter()
    search = make()
    return search, time.perf_counter() - start


def approximate_search(representation: ActionRepresentation, settings: dict) -> Callable[[], Search]:
    """The library's approximate mapping, built at its first call (timed here, not in the searches)."""

    def make() -> Search:
        index = ApproximateIndex(**settings)
        representation.map_to_actions(np.zeros((1, representation.embedding_dim), np.float32), index=index)  # builds it
        return lambda batch: representation.map_to_actions(batch, index=index).numpy()

    return make


class HNSWGraph:
    """
    hnswlib's HNSW graph over the rows, built at the first ``ef`` searched and kept for the others
    (built on ``threads``: a graph built on several threads is not reproducible).
    """

    def __init__(self, representation: ActionRepresentation, m: int, threads: int):
        self.representation, self.m, self.threads = representation, m, threads
        self.index: Any = None

    def search(self, ef: int) -> Callable[[], Search]:
        def make() -> Search:
            import hnswlib

            if self.index is None:
                table = self.representation.action_embeddings().numpy()  # hnswlib keeps its own copy
                self.index = hnswlib.Index(space="l2", dim=table.shape[1])
                self.index.init_index(max_elements=len(table), M=self.m, ef_construction=100, random_seed=0)
                self.index.add_items(table, num_threads=self.threads)
                self.index.set_num_threads(self.threads)
            index = self.index

            def search(batch: np.ndarray) -> np.ndarray:
                index.set_ef(ef)
                return index.knn_query(batch, k=1)[0][:, 0].astype(np.int64)

            return search

        return make


def measure(args: argparse.Namespace, n_actions: int, dim: int, writer: csv.DictWriter) -> None:
    """Every search at one table shape: a row per (search, batch, query kind)."""
    th.manual_seed(0)
    representation = ActionRepresentation(spaces.Box(0.0, 1.0, (2,)), n_actions, dim)
    representation.requires_grad_(False)

    def rows(ids: np.ndarray) -> np.ndarray:  # no copy of the whole table: at 10^8 rows it is 6.4 GB
        return representation.rows(th.as_tensor(ids)).numpy()

    queries = {  # at least --queries queries per setting for its recall, in at least --calls calls for its time
        (kind, batch): query_batches(rows, n_actions, dim, batch, max(args.calls, -(-args.queries // batch)), kind, seed=1)
        for kind in args.kinds
        for batch in args.batches
    }
    exact: Search = lambda batch: representation.map_to_actions(batch).numpy()  # noqa: E731
    truth = {key: np.concatenate([exact(batch) for batch in value]) for key, value in queries.items()}
    searches: list[tuple[str, Callable[[], Search]]] = [("exact (sb3-pgra)", lambda: exact)]
    for n_probe in args.n_probes:
        settings = {"n_probe": n_probe, "n_lists": args.n_lists, "threads": args.threads}
        settings.update({} if args.candidates is None else {"candidates": args.candidates})
        searches.append((f"approximate (sb3-pgra, faiss), n_probe {n_probe}", approximate_search(representation, settings)))
    graph = HNSWGraph(representation, args.hnsw_m, args.threads)  # "build s": the first ef's row
    searches += [(f"hnswlib HNSW M {args.hnsw_m}, ef {ef}", graph.search(ef)) for ef in args.hnsw_ef]
    for name, make in searches:
        search, build_seconds = timed(make)
        gigabytes = index_gigabytes(name, n_actions, dim, args.n_lists or default_lists(n_actions), args.hnsw_m)
        for (kind, batch), batches in queries.items():
            found = np.concatenate([search(queries_) for queries_ in batches])
            recall, as_near, mean_ratio, worst_ratio = agreement(found, truth[kind, batch], rows, np.concatenate(batches))
            row = {
                "actions": n_actions, "dim": dim, "batch": batch, "queries": kind, "search": name,
                "build s": round(build_seconds, 3), "index GB": round(gigabytes, 3),
                "ms/call": round(median_ms(search, batches), 3), "recall@1": round(recall, 4), "as near": round(as_near, 4),
                "mean distance ratio": round(mean_ratio, 4), "worst distance ratio": round(worst_ratio, 4),
            }  # fmt: skip
            writer.writerow(row)
            print("| " + " | ".join(str(value) for value in row.values()) + " |", flush=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--actions", nargs="+", type=float, default=[1e6, 1e7], help="table sizes")
    parser.add_argument("--dims", nargs="+", type=int, default=[2, 16])
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 16, 256], help="embeddings per call (envs)")
    parser.add_argument("--kinds", nargs="+", choices=["box", "near"], default=["box", "near"])
    parser.add_argument("--calls", type=int, default=20, help="calls timed per setting, at least")
    parser.add_argument("--queries", type=int, default=1024, help="queries judged per setting, at least")
    parser.add_argument("--n-lists", type=int, default=None, help="cells of the inverted file (default: ApproximateIndex's)")
    parser.add_argument("--n-probes", nargs="+", type=int, default=[8, 32], help="cells searched per query")
    parser.add_argument(
        "--candidates", type=int, default=None, help="rows the index proposes per query (default: ApproximateIndex's, 8)"
    )
    parser.add_argument(
        "--hnsw-ef", nargs="*", type=int, default=[], help="hnswlib's ef values to measure it at (pip install hnswlib)"
    )
    parser.add_argument("--hnsw-m", type=int, default=16)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--output", type=Path, default=Path("benchmark-results/approximate_index"))
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    args.output.mkdir(parents=True, exist_ok=True)
    columns = ["actions", "dim", "batch", "queries", "search", "build s", "index GB", "ms/call", "recall@1", "as near",
               "mean distance ratio", "worst distance ratio"]  # fmt: skip
    path = args.output / "approximate_index.csv"
    print(f"{args.threads} threads; rows into {path}")
    print("| " + " | ".join(columns) + " |\n|" + "---|" * len(columns))
    with path.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, columns)
        if handle.tell() == 0:
            writer.writeheader()
        for n_actions in args.actions:
            for dim in args.dims:
                measure(args, int(n_actions), dim, writer)
                handle.flush()


if __name__ == "__main__":
    main()

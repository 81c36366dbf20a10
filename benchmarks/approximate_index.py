"""
Exact nearest-row search (the library's mapping) against faiss's indexes on one large table:
does an approximate index beat exact search without losing accuracy?

``pip install faiss-cpu`` first (not a dependency of sb3-pgra: RESULTS.md, "An approximate index at 10^7 rows", says why).
``python -m benchmarks.approximate_index --actions 10000000``
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_pgra import ActionRepresentation

from .speed import seconds_per_call


def median_ms(search: Callable[[np.ndarray], np.ndarray], queries: list[np.ndarray]) -> float:
    """:return: Median milliseconds per call of ``search`` over the query batches (after one warm-up call)."""
    search(queries[0])
    return 1e3 * float(np.median(seconds_per_call(search, queries)))


def query_batches(table: np.ndarray, batch: int, calls: int, kind: str, seed: int) -> list[np.ndarray]:
    """
    :param kind: ``"box"``: uniform points of ``[-1, 1]^d`` (undirected exploration); ``"near"``: rows
        plus Gaussian noise of std 0.05 (a policy that has settled near its actions)
    """
    rng = np.random.default_rng(seed)
    shape = (batch, table.shape[1])
    if kind == "box":
        return [rng.uniform(-1.0, 1.0, shape).astype(np.float32) for _ in range(calls)]
    rows = [table[rng.integers(len(table), size=batch)] for _ in range(calls)]
    return [(near + rng.normal(0.0, 0.05, shape)).astype(np.float32) for near in rows]


def agreement(found: np.ndarray, exact: np.ndarray, table: np.ndarray, queries: np.ndarray) -> tuple[float, float]:
    """:return: Share of queries given the exact nearest row, and the worst ratio of found to exact distance."""
    found_distance = ((table[found] - queries) ** 2).sum(axis=1)
    exact_distance = ((table[exact] - queries) ** 2).sum(axis=1)
    return float((found == exact).mean()), float(np.sqrt(found_distance / np.maximum(exact_distance, 1e-12)).max())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--actions", type=int, default=10_000_000)
    parser.add_argument("--dim", type=int, default=16)
    parser.add_argument("--batch", type=int, default=16, help="embeddings per call (envs)")
    parser.add_argument("--calls", type=int, default=30)
    parser.add_argument("--nlist", type=int, default=4096, help="IVF cells")
    parser.add_argument("--nprobes", nargs="+", type=int, default=[1, 8, 32, 128], help="IVF cells searched per query")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    import faiss

    th.set_num_threads(args.threads)
    faiss.omp_set_num_threads(args.threads)
    th.manual_seed(0)
    representation = ActionRepresentation(spaces.Box(0.0, 1.0, (2,)), args.actions, args.dim)
    table = np.ascontiguousarray(representation.action_embeddings().detach().numpy())

    def exact(batch: np.ndarray) -> np.ndarray:
        return representation.map_to_actions(batch).numpy()

    start = time.perf_counter()
    flat = faiss.IndexFlatL2(args.dim)
    flat.add(table)
    flat_build = time.perf_counter() - start
    start = time.perf_counter()
    ivf = faiss.IndexIVFFlat(faiss.IndexFlatL2(args.dim), args.dim, args.nlist)
    ivf.train(table[np.random.default_rng(0).choice(args.actions, min(args.actions, 256 * args.nlist), replace=False)])
    ivf.add(table)
    ivf_build = time.perf_counter() - start

    def faiss_search(index, nprobe: int | None = None) -> Callable[[np.ndarray], np.ndarray]:
        def search(batch: np.ndarray) -> np.ndarray:
            if nprobe is not None:
                index.nprobe = nprobe
            return index.search(batch, 1)[1][:, 0]

        return search

    print(f"{args.actions:,} rows x d {args.dim}, {args.batch} embeddings per call, {args.threads} threads")
    print("| queries | search | build s | median ms/call | same action as exact | worst distance ratio |")
    print("|---|---|---|---|---|---|")
    for kind in ("box", "near"):
        queries = query_batches(table, args.batch, args.calls, kind, seed=1)
        truth = [exact(batch) for batch in queries]
        everything, truths = np.concatenate(queries), np.concatenate(truth)
        searches = [("exact (sb3-pgra)", 0.0, exact), ("faiss IndexFlatL2 (exact)", flat_build, faiss_search(flat))]
        for nprobe in args.nprobes:
            searches.append((f"faiss IVF{args.nlist}, nprobe {nprobe}", ivf_build, faiss_search(ivf, nprobe)))
        for name, build, search in searches:
            found = np.concatenate([search(batch) for batch in queries])
            same, ratio = agreement(found, truths, table, everything)
            cells = (kind, name, f"{build:.1f}", f"{median_ms(search, queries):.2f}", f"{same:.4f}", f"{ratio:.4f}")
            print("| " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()

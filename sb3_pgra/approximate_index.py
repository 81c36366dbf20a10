"""
The approximate mapping for large tables (``VecActionEmbedding(mapping="approximate")``): an
inverted-file index over the table's rows (faiss's ``IndexIVFPQFastScan``, 4-bit codes; below 8
dimensions ``IndexIVFFlat``, the rows themselves) proposes each embedding's nearest rows among the
cells nearest it, and the table's current rows choose among them
(:meth:`~sb3_pgra.ActionRepresentation.map_to_actions`). faiss is an optional dependency:
``pip install "sb3-pgra[ann]"``. Measured against the exact mapping and hnswlib in
benchmarks/RESULTS.md, "Large action sets", its approximate mapping.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th

if TYPE_CHECKING:
    from sb3_pgra.action_representation import ActionRepresentation

# faiss's k-means warns below 39 training rows per cell; 64 per cell keeps the cells stable.
_TRAIN_PER_LIST = 64
_ADD_CHUNK = 2**20
_CODED_DIM = 8  # rows of at least this many coordinates are stored as 4-bit codes


def import_faiss() -> Any:
    """:return: The faiss module, or an ImportError that names the extra to install."""
    try:
        import faiss
    except ImportError as error:
        raise ImportError(
            'mapping="approximate" needs faiss: pip install "sb3-pgra[ann]" (or faiss-cpu), or keep the default '
            'mapping="exact".'
        ) from error
    return faiss


def rows_of(matrix: th.Tensor, which: slice | th.Tensor) -> np.ndarray:
    """:return: The table's rows ``which``, a contiguous float32 ``(rows, d)`` array, from its ``(d + 1, n)`` score matrix."""
    return np.ascontiguousarray(matrix[:-1, which].T.cpu().numpy(), dtype=np.float32)


def default_lists(n_actions: int) -> int:
    """
    :return: Cells of the inverted file for a table of ``n_actions`` rows: about ``sqrt(n)``, a power
        of two. faiss suggests 4-16 sqrt(n) for the fastest search; the build's k-means and its
        assignment of every row cost O(n * cells), and fewer, larger cells keep a rebuild short
    """
    return max(1, min(2 ** round(math.log2(math.sqrt(n_actions))), n_actions // _TRAIN_PER_LIST))


def default_probes(dim: int) -> int:
    """
    :return: Cells searched per embedding for rows of ``dim`` coordinates: 4 below 3 (in the plane a
        cell has few neighbours: at d = 2, 2^16-2^24 rows, recall@1 was the same at 4 as at 32, at a
        fifth to a half of the time), else 32 (at d = 16, 10^7 rows: 0.992 on the box against 0.965 at 16;
        RESULTS.md, "Large action sets")
    """
    return 4 if dim <= 2 else 32


class ApproximateIndex:
    """
    An inverted file over the rows of one table: the rows are clustered into ``n_lists`` cells
    (k-means on a seeded sample) and stored as codes of 4 bits per coordinate (rows of fewer than
    8 coordinates whole); an embedding is compared only with the rows of the ``n_probe`` cells
    nearest it, which propose its ``candidates`` nearest rows. The table's current rows then
    choose among the candidates by exact distance, masks and retired actions honoured; a query
    whose candidates are all invalid takes the exact search (so a mask is never broken, at the
    exact mapping's cost for that query). The map is deterministic for a given table and build:
    the same table, settings and seed give the same index, whatever the thread count.

    The index is built at first use and rebuilt when the table's size changes, or when the mapping
    has seen the table change ``rebuild_every`` times since the last build (its cached score
    matrix rebuilt after an update). Between rebuilds the candidates come from the rows as they
    were at the build and are ranked by the current ones: a learning table's drift costs recall,
    not validity. A frozen table (``ActionRepresentationCallback(freeze=True)``) is indexed once.
    Not pickled: a loaded wrapper rebuilds it from the loaded table.

    :param n_lists: Cells of the inverted file (default: about ``sqrt(n_actions)``, a power of two)
    :param n_probe: Cells searched per embedding, recall against cost (default: :func:`default_probes`
        of the table's width, 4 at d <= 2, else 32)
    :param candidates: Rows proposed per embedding, among which the current rows choose (8: at
        10^7 rows 32 found no more exact rows and cost 1.6-1.9x the time, RESULTS.md, "Large action sets"). With masks
        that leave few actions valid, raise it: a query whose candidates are all masked is searched exactly
    :param rebuild_every: Table changes seen by the mapping between rebuilds (default 1: a rebuild
        at every change; measured on Maze-2^16 with rows from features, where an update moves every
        row, one change left a stale index 0.62 recall on the box, 0.83 on the policy's own
        embeddings: RESULTS.md, "Large action sets"); ``None``: rebuild only when the number of actions changes
    :param seed: Seed of the training sample and of faiss's k-means
    :param threads: faiss's threads (default: torch's ``get_num_threads()``)
    """

    def __init__(
        self,
        n_lists: int | None = None,
        n_probe: int | None = None,
        candidates: int = 8,
        rebuild_every: int | None = 1,
        seed: int = 0,
        threads: int | None = None,
    ):
        optional = (("n_lists", n_lists), ("n_probe", n_probe), ("rebuild_every", rebuild_every), ("threads", threads))
        for name, value in optional:
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ValueError(f"{name} must be a positive int or None, got {value!r}.")
        if not isinstance(candidates, int) or candidates < 1:
            raise ValueError(f"candidates must be a positive int, got {candidates!r}.")
        self.faiss = import_faiss()
        self.n_lists, self.n_probe, self.candidates = n_lists, n_probe, candidates
        self.rebuild_every, self.seed, self.threads = rebuild_every, seed, threads
        self.builds = 0
        self.build_seconds = 0.0  # of the last build
        self._index: Any = None
        self._table: ActionRepresentation | None = None  # the table the index was built over
        self._built_at = 0  # the table's changes_seen at the build

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.update(faiss=None, _index=None, _table=None)  # an index is rebuilt from the loaded table
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.faiss = import_faiss()

    def changes_since_build(self, table: ActionRepresentation) -> int | None:
        """:return: Table changes the mapping saw since the index was built over ``table``; ``None`` if it was not."""
        return None if self._table is not table else table.changes_seen - self._built_at

    def stale(self, table: ActionRepresentation) -> bool:
        """:return: Whether the next search rebuilds the index (a new table or size, or ``rebuild_every`` changes)."""
        changes = self.changes_since_build(table)
        if changes is None or self._index.ntotal != table.n_actions:
            return True
        return self.rebuild_every is not None and changes >= self.rebuild_every

    def build(self, table: ActionRepresentation, matrix: th.Tensor) -> None:
        """
        Index the rows of ``table``.

        :param matrix: The table's current ``(d + 1, n_actions)`` score matrix, whose first ``d``
            rows are the table's transposed rows (both metrics)
        """
        faiss = self.faiss
        start = time.perf_counter()
        dim, n_actions = matrix.shape[0] - 1, matrix.shape[1]
        n_lists = self.n_lists or default_lists(n_actions)
        if n_lists > n_actions:
            raise ValueError(f"n_lists={n_lists} exceeds the table's {n_actions} rows: lower n_lists.")
        faiss.omp_set_num_threads(self.threads or th.get_num_threads())
        metric = faiss.METRIC_L2 if table.metric == "euclidean" else faiss.METRIC_INNER_PRODUCT
        # Codes of 4 bits per coordinate, scanned 32 rows at a time in SIMD registers, rank the candidates
        # that the current rows choose among; in a few dimensions 16 levels cannot tell near rows apart,
        # and the rows are stored whole (measured at d = 16 and 2: RESULTS.md, "Large action sets").
        codes = f"PQ{dim}x4fs" if dim >= _CODED_DIM else "Flat"
        index = faiss.index_factory(dim, f"IVF{n_lists},{codes}", metric)  # IndexIVFPQFastScan or IndexIVFFlat
        index.cp.seed = self.seed
        if hasattr(index, "pq"):
            index.pq.cp.seed = self.seed
        sample = np.random.default_rng(self.seed).choice(n_actions, min(n_actions, _TRAIN_PER_LIST * n_lists), replace=False)
        index.train(rows_of(matrix, th.from_numpy(np.sort(sample))))
        for begin in range(0, n_actions, _ADD_CHUNK):  # rows copied out a chunk at a time: no second table in memory
            index.add(rows_of(matrix, slice(begin, begin + _ADD_CHUNK)))
        index.nprobe = min(self.n_probe or default_probes(dim), n_lists)
        self._index, self._table, self._built_at = index, table, table.changes_seen
        self.builds += 1
        self.build_seconds = time.perf_counter() - start

    def propose(self, table: ActionRepresentation, matrix: th.Tensor, embeddings: th.Tensor) -> th.Tensor:
        """
        :param table: The table mapped through
        :param matrix: Its current score matrix (:meth:`build`)
        :param embeddings: ``(batch, d)`` queries
        :return: ``(batch, candidates)`` proposed action ids, ``-1`` where the probed cells held fewer
        """
        if self.stale(table):
            self.build(table, matrix)
        self.faiss.omp_set_num_threads(self.threads or th.get_num_threads())
        queries = np.ascontiguousarray(embeddings.cpu().numpy(), dtype=np.float32)
        _, ids = self._index.search(queries, min(self.candidates, table.n_actions))
        return th.from_numpy(ids).to(matrix.device)

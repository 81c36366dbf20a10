"""
The table as the mapping and the loss score it: the ``(d + 1, |A|)`` matrix ``[Wᵀ; -‖w‖²]`` whose
product with a query ``[2e, 1]`` gives every action's similarity, and the mapping's cached copy
of it, kept until the rows change.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import torch as th

from sb3_pgra import compiled_mapping


def score_matrix(table: th.Tensor, metric: str) -> th.Tensor:
    """
    The similarity z_a of every action as one matmul: ``query(e) @ score_matrix(W)``, with the
    ``(d + 1, |A|)`` matrix ``[Wᵀ; -‖w‖²]`` and the query ``[2e, 1]`` (Euclidean:
    -‖e - w‖² = 2 e·w - ‖w‖² - ‖e‖², and the last term, the same for every action, changes
    neither the argmax nor the softmax), or ``[Wᵀ; 0]`` and ``[e, 1]`` (dot product).

    :param table: ``(n_actions, d)`` rows
    :param metric: ``"euclidean"`` or ``"dot"``
    """
    last = -(table * table).sum(dim=1) if metric == "euclidean" else table.new_zeros(len(table))
    return th.cat([table.T, last[None, :]], dim=0)


def query(embeddings: th.Tensor, metric: str) -> th.Tensor:
    """:return: ``[2e, 1]`` (Euclidean) or ``[e, 1]`` (dot), the left factor of :func:`score_matrix`."""
    scale = 2.0 if metric == "euclidean" else 1.0
    return th.cat([scale * embeddings, embeddings.new_ones(len(embeddings), 1)], dim=1)


def rounding_slack(query: th.Tensor, metric: str) -> th.Tensor:
    """
    :param query: ``(batch, d + 1)`` queries
    :param metric: ``"euclidean"`` or ``"dot"``
    :return: Per query, a bound on how far two float32 sums of one score ``query @ matrix`` (in
        different orders) can differ: 2 (d + 1) eps sum_k |q_k| max|m_k|, where the rows are
        tanh-bounded (|w_k| <= 1, so ||w||^2 <= d)
    """
    magnitudes = query.new_ones(query.shape[1])
    magnitudes[-1] = query.shape[1] - 1 if metric == "euclidean" else 0.0
    return 2 * query.shape[1] * th.finfo(th.float32).eps * (query.abs() @ magnitudes)


class CachedScoreMatrix:
    """
    The mapping's copy of :func:`score_matrix`, rebuilt when the rows change. It follows the
    version counters of the tensors the rows come from: an optimiser step or ``load_state_dict``
    bumps them (a fused optimiser step does not: :meth:`invalidate` after it), and ``.to()`` moves
    their storage. Rebuilt in place where it can be, in a buffer whose rows are staggered for the
    compiled first pass (:func:`~sb3_pgra.compiled_mapping.staggered_empty`).
    """

    def __init__(self) -> None:
        self.version: tuple[tuple[int, th.device, int], ...] | None = None
        self.matrix: th.Tensor | None = None
        self.rebuilds = 0  # how many times the rows were seen to change (an approximate index's clock)

    def invalidate(self) -> None:
        """Rebuild on next use."""
        self.version = None

    def get(
        self, sources: Sequence[th.Tensor], blocks: Callable[[], Iterable[th.Tensor]], n_rows: int, metric: str
    ) -> th.Tensor:
        """
        :param sources: The tensors the rows are computed from (the free table, or h's weights and the features)
        :param blocks: Computes the ``(n_rows, d)`` rows as consecutive blocks, each written into the
            matrix as it comes (the rows whole would sit beside it: 6.4 GB at 10^8 rows × d = 16)
        :param n_rows: The number of rows
        :param metric: ``"euclidean"`` or ``"dot"``
        :return: The ``(d + 1, n_rows)`` score matrix of the current rows
        """
        version = tuple((part.data_ptr(), part.device, part._version) for part in sources)
        if version != self.version:
            with th.no_grad():
                begin, bad, out = 0, [], None
                for block in blocks():
                    bad.append(th.nonzero(~th.isfinite(block).all(dim=1)).flatten() + begin)
                    out = self._buffer((block.shape[1] + 1, n_rows), block) if out is None else out
                    write_scores(block, metric, out[:, begin : begin + len(block)])
                    begin += len(block)
                check_finite(th.cat(bad))
                self.matrix = out
            self.version = version
            self.rebuilds += 1
        assert self.matrix is not None
        return self.matrix

    def _buffer(self, shape: tuple[int, int], like: th.Tensor) -> th.Tensor:
        old = self.matrix
        if old is not None and (old.shape, old.dtype, old.device) == (shape, like.dtype, like.device):
            return old
        self.matrix = None  # the old buffer freed before the new one is taken
        return compiled_mapping.staggered_empty(*shape, like.dtype, like.device)  # its pages fault on first write


def check_finite(bad: th.Tensor) -> None:
    """Raise a ``ValueError`` naming the actions ``bad`` whose rows are not finite, if there are any."""
    if len(bad):  # a NaN row would otherwise attract every embedding
        raise ValueError(
            f"The action table has {len(bad)} non-finite row(s) (actions {bad[:10].tolist()}): its "
            "training diverged, e.g. on NaN/inf observations. Check the env's observations (VecCheckNan) "
            "or lower ActionRepresentationCallback's learning_rate, and reload a saved model."
        )


def write_scores(block: th.Tensor, metric: str, out: th.Tensor) -> None:
    """Write :func:`score_matrix` of a block of rows into ``out``, its ``(d + 1, rows)`` columns of the matrix."""
    out[:-1] = block.T
    if metric == "euclidean":
        th.sum(block * block, dim=1, out=out[-1]).neg_()
    else:
        out[-1] = 0.0

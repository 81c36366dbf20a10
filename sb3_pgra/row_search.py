"""
The mapping's search: the nearest valid row of the table for a batch of embeddings, given the
table's cached ``(d + 1, |A|)`` score matrix and the queries
(:meth:`~sb3_pgra.ActionRepresentation.score_matrix`, :meth:`~sb3_pgra.ActionRepresentation.query`).
Scores come in chunks of actions, through a scratch buffer the caller keeps; past one chunk, in
two passes: the best score of every block of actions, then the index within the best blocks (both
compiled where a compiler is found, :mod:`sb3_pgra.compiled_mapping`). Masks lower the
scores of invalid actions inside the matmul.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import torch as th

from sb3_pgra import compiled_mapping

Scratch = dict[th.dtype, th.Tensor]

# Actions are scored in chunks, so no (batch, |A|) score matrix exists for 10^6 actions: each chunk
# holds about _SCRATCH_SCORES scores (16 MiB of float32), at least _MAPPING_CHUNK actions: each chunk
# costs a fixed overhead, so a small batch gets large chunks and a large batch small ones (the
# measured chunk sizes: benchmarks/RESULTS.md, "Throughput on Maze-2^12, and the mapping's chunk size").
_MAPPING_CHUNK = 4096
_SCRATCH_SCORES = 2**22
# The first pass keeps each block's best score; only the best blocks are searched for an index.
# Blocks of 256 to 4096 cost the first pass the same at 10^6 x 16 (64: more); 256 keeps the
# second pass's gather small (RESULTS-archive.md, "The mapping in two passes").
_MAPPING_BLOCK = 256
# With masks, the rounds of blocks searched exactly (by their unmasked best score) before a row takes
# the masked pass: its best block settles most rows when few actions are masked, and the rest search 8
# (RESULTS.md, "The mapping's first pass compiled"). About this many flags per row judge whether masks leave
# most actions valid.
_SEARCHED_BLOCKS = (1, 8)
_MASK_SAMPLE = 1024
# A masked action's score is lowered by this much, inside the matmul: the chunk's output starts as
# the masked flags and the matmul adds onto -_MASK_PENALTY times them (beta), one pass where a
# select or a separate addition took two or three (benchmarks/RESULTS-archive.md, "The mapping's scratch buffer"). Real scores
# are bounded by the embedding space's box, far above -_MASK_PENALTY / 2.
_MASK_PENALTY = 3e38


def mapping_chunk(batch: int) -> int:
    """:return: Actions scored at once when mapping ``batch`` embeddings, a multiple of ``_MAPPING_BLOCK``."""
    return max(_MAPPING_CHUNK, _SCRATCH_SCORES // max(batch, 1) // _MAPPING_BLOCK * _MAPPING_BLOCK)


def mapping_block(chunk: int) -> int:
    """:return: Actions per block of the mapping's first pass, for chunks of ``chunk`` actions (a multiple of it)."""
    return _MAPPING_BLOCK if chunk % _MAPPING_BLOCK == 0 else chunk


def row_max(scores: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """
    :return: Each row's largest score and the first column that holds it, as ``scores.max(dim=1)``.
        On the CPU through numpy's argmax, measured 4x faster there than torch's max with indices
        (benchmarks/RESULTS-archive.md, "each chunk's argmax through numpy")
    """
    if scores.device.type != "cpu":
        values, indices = scores.max(dim=1)
        return values, indices
    array = scores.numpy()
    indices = array.argmax(axis=1)
    return th.from_numpy(array[np.arange(len(array)), indices]), th.from_numpy(indices.astype(np.int64, copy=False))


def chunk_scores(
    matrix: th.Tensor, query: th.Tensor, valid: th.Tensor | None, scratch: Scratch
) -> Iterator[tuple[int, th.Tensor]]:
    """
    :param matrix: ``(d + 1, n_actions)`` the table's score matrix
    :param query: ``(batch, d + 1)`` the queries
    :param valid: ``(batch, n_actions)`` booleans, false for the actions to leave out
    :param scratch: The caller's buffers by dtype, reused between calls
    :return: ``(first action id, scores of the chunk's actions)`` per chunk, in order, lowered by
        ``_MASK_PENALTY`` where not ``valid``. Each chunk's scores live in a scratch buffer that the
        next chunk overwrites: use them before asking for the next.
    """
    n_actions = matrix.shape[1]
    batch, size = len(query), mapping_chunk(len(query))
    for start in range(0, n_actions, size):
        width = min(size, n_actions - start)
        scores = scratch_view(scratch, batch, width, th.float32, query.device)
        if valid is None:
            th.mm(query, matrix[:, start : start + width], out=scores)
        else:  # scores = -_MASK_PENALTY * masked + query @ matrix, in one pass of the matmul
            # Flags as uint8 (kept: a fresh buffer page-faults): converted to float 3x faster than bools
            masked = scratch_view(scratch, batch, width, th.uint8, query.device)
            scores.copy_(th.bitwise_xor(valid[:, start : start + width].view(th.uint8), 1, out=masked))
            scores.addmm_(query, matrix[:, start : start + width], beta=-_MASK_PENALTY)
        yield start, scores


def scratch_view(scratch: Scratch, batch: int, width: int, dtype: th.dtype, device: th.device) -> th.Tensor:
    """:return: A ``(batch, width)`` view of the scratch buffer of ``dtype``, grown (or moved) when it must be"""
    buffer = scratch.get(dtype)
    if buffer is None or buffer.numel() < batch * width or buffer.device != device:
        buffer = scratch[dtype] = th.empty(batch * mapping_chunk(batch), dtype=dtype, device=device)
    return buffer[: batch * width].view(batch, width)


def check_some_valid(best_score: th.Tensor) -> None:
    """Refuse a row whose best score is a masked action's: its masks left no valid action."""
    # Finite rows and embeddings score far above -_MASK_PENALTY / 2: a best below it was masked.
    empty = best_score < -_MASK_PENALTY / 2
    if bool(empty.any()):
        raise ValueError(
            f"Every action is masked in row(s) {th.nonzero(empty).flatten().tolist()} of the batch (one row per sub-env "
            "or observation): the env's action_masks() left no valid action (or only retired ones). An env must allow "
            "at least one action in every state."
        )


def nearest_rows(
    matrix: th.Tensor, query: th.Tensor, valid: th.Tensor | None, slack: Callable[[], th.Tensor], scratch: Scratch
) -> th.Tensor:
    """
    The most similar (valid) row of every query; ties go to the lowest action id.

    :param slack: Gives, per query, the bound on float32 rounding between two sums of one score
        (the table's float32 rounding bound), needed only by a masked search
    :return: Long tensor of shape ``(batch,)``
    """
    if matrix.shape[1] <= mapping_chunk(len(query)):  # one chunk: its argmax, where two passes cost more
        best_score, best_index = row_max(next(chunk_scores(matrix, query, valid, scratch))[1])
        if valid is not None:
            check_some_valid(best_score)
        return best_index
    # Two passes, so that few scores are searched for an index: the best score of every block of
    # actions (a max is a cheaper pass than an argmax), then the index within the best blocks.
    block = mapping_block(mapping_chunk(len(query)))
    if valid is None:
        return best_of_all_blocks(matrix, query, None, block, scratch)[1]
    best_score, best_index = masked_search(matrix, query, valid, block, slack(), scratch)
    check_some_valid(best_score)
    return best_index


def masked_search(
    matrix: th.Tensor, query: th.Tensor, valid: th.Tensor, block: int, slack: th.Tensor, scratch: Scratch
) -> tuple[th.Tensor, th.Tensor]:
    """
    The best valid action of each row. The unmasked maxima bound each block's valid ones, so
    where masks leave most actions valid, the best valid action of a row's best blocks is the
    answer once it beats the next block's bound: its best block first, then its 8 best. Other
    rows, and batches whose masks leave fewer than half valid, take the masked first pass over
    every block (benchmarks/RESULTS-archive.md, "The mapping in two passes"; RESULTS.md, "The mapping's first pass compiled").

    :param slack: Per query, the rounding bound a row's best must beat the next bound by
    :return: As :func:`best_in_blocks`
    """
    n_actions = matrix.shape[1]
    sample = valid[:, :: max(1, n_actions // _MASK_SAMPLE)]
    if 2 * int(th.count_nonzero(sample)) < sample.numel():  # mostly masked: the bounds would rarely settle a row
        return best_of_all_blocks(matrix, query, valid, block, scratch)
    maxima = block_maxima(matrix, query, None, block, scratch)
    # A row settles only where its best beats the bound by more than rounding: the bound and the score
    # come from different passes, so exact copies of a row in two blocks could otherwise settle on the later.
    best_score = th.full((len(query),), -th.inf, device=query.device)
    best_index = th.full((len(query),), n_actions, dtype=th.long, device=query.device)
    rows = th.arange(len(query), device=query.device)
    for round_blocks in _SEARCHED_BLOCKS:
        searched = min(round_blocks, maxima.shape[1])
        bounds, blocks = maxima[rows].topk(min(searched + 1, maxima.shape[1]), dim=1)  # in any order among ties
        score, index = best_in_blocks(matrix, query[rows], valid, blocks[:, :searched], block, rows)
        best_score[rows], best_index[rows] = score, index
        rows = rows[score <= bounds[:, searched] + slack[rows] if searched < maxima.shape[1] else score == -th.inf]
        if len(rows) == 0:
            return best_score, best_index
    best_score[rows], best_index[rows] = best_of_all_blocks(matrix, query[rows], valid[rows], block, scratch)
    return best_score, best_index


def best_of_all_blocks(
    matrix: th.Tensor, query: th.Tensor, valid: th.Tensor | None, block: int, scratch: Scratch
) -> tuple[th.Tensor, th.Tensor]:
    """:return: As :func:`best_in_blocks`, in each row's first block with the best (valid) score"""
    compiled = compiled_mapping.nearest_in_blocks(matrix, query, block, valid)
    if compiled is not None:
        return compiled
    best_block = row_max(block_maxima(matrix, query, valid, block, scratch))[1][:, None]
    return best_in_blocks(matrix, query, valid, best_block, block)


def block_maxima(matrix: th.Tensor, query: th.Tensor, valid: th.Tensor | None, block: int, scratch: Scratch) -> th.Tensor:
    """:return: ``(batch, blocks)``: each block of ``block`` actions' best score, of the ``valid`` ones if given"""
    compiled = compiled_mapping.block_maxima(matrix, query, block, matrix.shape[1], valid)
    if compiled is not None:
        return compiled
    maxima = []
    for _, scores in chunk_scores(matrix, query, valid, scratch):
        full = scores.shape[1] // block * block
        maxima.append(scores[:, :full].view(len(query), -1, block).amax(dim=2))
        if full < scores.shape[1]:  # the table's last, shorter block
            maxima.append(scores[:, full:].amax(dim=1, keepdim=True))
    return th.cat(maxima, dim=1)


def best_in_blocks(
    matrix: th.Tensor,
    query: th.Tensor,
    valid: th.Tensor | None,
    blocks: th.Tensor,
    block: int,
    rows: th.Tensor | None = None,
) -> tuple[th.Tensor, th.Tensor]:
    """
    :param blocks: ``(batch, k)`` block numbers to search in each row
    :param rows: The rows of ``valid`` that ``query``'s rows are, if not all (not copied out: masks are large)
    :return: Per row, the best score among those blocks' actions (of the ``valid`` ones; -inf if
        none is) and the lowest action id that holds it
    """
    n_actions = matrix.shape[1]
    width = min(block, n_actions)
    # The table's last block may be short: its window starts earlier, on actions of a block before it.
    starts = (blocks * block).clamp_(max=n_actions - width).to(query.device)
    windows = matrix.unfold(1, width, 1)[:, starts].flatten(2)  # (d + 1, batch, k * width), a gather
    scores = th.bmm(query[:, None, :], windows.transpose(0, 1)).squeeze(1)
    ids = (starts[:, :, None] + th.arange(width, device=query.device)).flatten(1)
    if valid is not None:
        flags = valid.gather(1, ids) if rows is None else valid[rows[:, None], ids]
        scores.masked_fill_(flags.logical_not(), -th.inf)
    return best_with_lowest_id(scores, ids, n_actions)


def best_with_lowest_id(scores: th.Tensor, ids: th.Tensor, n_actions: int) -> tuple[th.Tensor, th.Tensor]:
    """:return: Per row of ``(batch, k)`` scores, the best score and the lowest of the ``ids`` that hold it."""
    best = scores.amax(dim=1)
    return best, th.where(scores == best[:, None], ids, n_actions).amin(dim=1)


def best_of_candidates(
    matrix: th.Tensor, query: th.Tensor, candidates: th.Tensor, valid: th.Tensor | None
) -> tuple[th.Tensor, th.Tensor]:
    """
    :param candidates: ``(batch, k)`` action ids to choose among (an approximate index's
        proposals), ``-1`` for none
    :return: Per row, the best score among its candidates (of the ``valid`` ones; -inf if none is,
        and then no meaningful id) and the lowest action id that holds it
    """
    present = candidates >= 0
    ids = candidates.clamp(min=0)
    scores = th.bmm(query[:, None, :], matrix[:, ids].permute(1, 0, 2)).squeeze(1)  # a gather, (batch, k)
    if valid is not None:
        present &= valid.gather(1, ids)
    scores.masked_fill_(present.logical_not(), -th.inf)
    return best_with_lowest_id(scores, ids, matrix.shape[1])


def k_nearest_rows(matrix: th.Tensor, query: th.Tensor, k: int, valid: th.Tensor | None, scratch: Scratch) -> th.Tensor:
    """
    The ``k`` most similar rows of every query, most similar first, chunk by chunk in memory
    O(batch * k); with masks, a row with fewer than ``k`` valid actions ends with masked ones.

    :return: Long tensor of shape ``(batch, k)``
    """
    best_score = th.empty(query.shape[0], 0, device=query.device)
    best_index = th.empty(query.shape[0], 0, dtype=th.long, device=query.device)
    for start, chunk in chunk_scores(matrix, query, valid, scratch):
        chunk_score, chunk_index = chunk.topk(min(k, chunk.shape[1]), dim=1)
        # Keep the k best of (the best so far, this chunk's best).
        scores = th.cat([best_score, chunk_score], dim=1)
        indices = th.cat([best_index, chunk_index + start], dim=1)
        best_score, order = scores.topk(min(k, scores.shape[1]), dim=1)
        best_index = indices.gather(1, order)
    if valid is not None:
        check_some_valid(best_score[:, 0])
    return best_index

"""
The n-gram user model of the recommender MDPs (Shani et al., 2005): counting P̂(next | last n-1
items) with back-off over every session of a click log, into one CSR table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class NGramModel:
    """
    Maximum-likelihood n-gram user model with back-off, stored as one CSR table.

    Tokens: items are ``0 .. K-1``; in a context, ``K`` is the "start" token that pads a session's
    first n-1 positions; as a next event, ``K`` is the end of the session. For every context order
    ``k = n-1, ..., 0`` (the last k items) that occurs in the log, one row holds the counts of the
    next events. A context unseen in the log backs off to its longest seen suffix (down to the
    unigram row, which always exists), as in "stupid back-off" without the discount: P̂(x | c) is
    then the relative frequency of x after that suffix.

    :param n: Order: n-1 items of context
    :param n_items: K, the number of items
    :param context_keys: Per order k, the sorted integer keys of its contexts (``_context_key``)
    :param row_starts: Per order k, the row of its first context
    :param indptr: CSR row pointers, ``(n_rows + 1,)``
    :param next_tokens: Next events of each row, sorted within the row
    :param counts: Count of every next event
    :param cum_counts: Cumulative counts within each row (the last entry of a row is its total)
    """

    n: int
    n_items: int
    context_keys: tuple[np.ndarray, ...]
    row_starts: tuple[int, ...]
    indptr: np.ndarray
    next_tokens: np.ndarray
    counts: np.ndarray
    cum_counts: np.ndarray

    @property
    def end(self) -> int:
        """Token of the end-of-session event (and of the start padding in a context)."""
        return self.n_items

    def row(self, context: list[int]) -> int:
        """
        :param context: The last n-1 tokens, oldest first (``end`` pads a session's start)
        :return: The row of the longest suffix of ``context`` seen in the log
        """
        base = self.n_items + 1
        keys = [0]
        for j in range(1, self.n):
            keys.append(keys[-1] + context[-j] * base ** (j - 1))
        for order in range(self.n - 1, 0, -1):
            table = self.context_keys[order]
            index = int(np.searchsorted(table, keys[order]))
            if index < len(table) and table[index] == keys[order]:
                return self.row_starts[order] + index
        return self.row_starts[0]

    def context_tokens(self) -> np.ndarray:
        """
        :return: ``(n_rows, n - 1)`` int64, the tokens of every row's context, newest first; a
            backed-off row of order k < n-1 knows only its last k tokens, the rest is ``end``
        """
        base = self.n_items + 1
        tokens = np.full((len(self.indptr) - 1, self.n - 1), self.end, dtype=np.int64)
        for order in range(1, self.n):
            keys = self.context_keys[order]
            rows = self.row_starts[order] + np.arange(len(keys))
            for j in range(order):  # the key's digit j is the token j+1 places back
                tokens[rows, j] = keys // base**j % base
        return tokens

    def count(self, row: int, token: int) -> tuple[int, int]:
        """:return: (count of ``token`` in ``row``, position of its interval's start in the cumulative counts)"""
        lo, hi = self.indptr[row], self.indptr[row + 1]
        position = lo + int(np.searchsorted(self.next_tokens[lo:hi], token))
        below = int(self.cum_counts[position - 1]) if position > lo else 0
        if position < hi and self.next_tokens[position] == token:
            return int(self.cum_counts[position]) - below, below
        return 0, below

    def total(self, row: int) -> int:
        return int(self.cum_counts[self.indptr[row + 1] - 1])

    def sample_excluding(self, row: int, token: int, uniform: float) -> int:
        """
        Draw a next event from ``row`` conditioned on it not being ``token``, by inverting the
        cumulative counts with ``token``'s interval cut out: O(log row length), no loop.

        :param uniform: A draw from U[0, 1)
        """
        count, below = self.count(row, token)
        value = uniform * (self.total(row) - count)
        if value >= below:
            value += count
        lo, hi = self.indptr[row], self.indptr[row + 1]
        # The counts are integers: the first above value is the first above its floor. A float would make
        # searchsorted copy the row as floats, O(row length) where a unigram row holds 10^6 items.
        return int(self.next_tokens[lo + int(np.searchsorted(self.cum_counts[lo:hi], int(value), side="right"))])

    def distribution(self, context: list[int]) -> np.ndarray:
        """:return: P̂(· | context) as a dense ``(K + 1,)`` vector, the end event last."""
        row = self.row(context)
        lo, hi = self.indptr[row], self.indptr[row + 1]
        probabilities = np.zeros(self.n_items + 1)
        probabilities[self.next_tokens[lo:hi]] = self.counts[lo:hi] / self.total(row)
        return probabilities


def _count_ngrams(
    items: np.ndarray, starts: np.ndarray, lengths: np.ndarray, n_items: int, n: int, min_context_count: int
) -> NGramModel:
    """
    Count next events after every context of order 0 .. n-1 in one pass per order, vectorised;
    contexts of order >= 1 seen fewer than ``min_context_count`` times get no row (they back off).
    A (context, next) pair is keyed by the context's rank among the seen contexts, not by its key,
    so catalogues of 10^7 items fit n = 3 in 64 bits (the keys need (K + 1)^(n-1) < 2^62, the
    pairs as many contexts as the log has clicks, times K + 1).
    """
    base = n_items + 1
    if float(base) ** (n - 1) >= 2**62:
        raise ValueError(f"n={n} with {n_items} items overflows the 64-bit context keys; use a smaller n.")
    # Each session becomes [start]*(n-1) + items + [end]; a next event's context is simply the n-1
    # tokens before it in that padded sequence, so no session-boundary logic is needed.
    pad = n - 1
    padded_lengths = lengths + pad + 1
    padded = np.full(int(padded_lengths.sum()), n_items, dtype=np.int64)
    first_events = np.r_[0, np.cumsum(padded_lengths)[:-1]] + pad
    padded[_ranges(first_events, lengths)] = items
    events = _ranges(first_events, lengths + 1)
    next_tokens = padded[events]
    keys = np.zeros(len(events), dtype=np.int64)
    tokens_per_order, counts_per_order, lengths_per_order, context_keys = [], [], [], []
    for order in range(n):
        if order:
            keys += padded[events - order] * base ** (order - 1)
        contexts, rank = np.unique(keys, return_inverse=True)
        pairs, counts = np.unique(rank * base + next_tokens, return_counts=True)
        row_lengths = np.bincount(pairs // base, minlength=len(contexts))
        if order:
            seen = np.bincount(rank, minlength=len(contexts)) >= min_context_count  # each context's events
            kept = np.repeat(seen, row_lengths)
            pairs, counts, contexts, row_lengths = pairs[kept], counts[kept], contexts[seen], row_lengths[seen]
        context_keys.append(contexts)
        tokens_per_order.append(pairs % base)
        counts_per_order.append(counts)
        lengths_per_order.append(row_lengths)
    row_lengths = np.concatenate(lengths_per_order)
    indptr = np.r_[0, np.cumsum(row_lengths)].astype(np.int64)
    row_starts = tuple(int(start) for start in np.cumsum([0] + [len(seen_keys) for seen_keys in context_keys[:-1]]))
    counts = np.concatenate(counts_per_order)
    cum_counts = np.cumsum(counts) - np.repeat(np.r_[0, np.cumsum(counts)[indptr[1:-1] - 1]], row_lengths)
    arrays = (indptr, np.concatenate(tokens_per_order), counts, cum_counts)
    for array in (*arrays, *context_keys):
        array.setflags(write=False)
    return NGramModel(n, n_items, tuple(context_keys), row_starts, *arrays)


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """:return: ``concatenate([arange(s, s + l) for s, l in zip(starts, lengths)])``, without the loop."""
    offsets = np.arange(int(lengths.sum())) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    return np.repeat(starts, lengths) + offsets

"""
n-gram recommender MDPs estimated from click logs (Shani et al., 2005), the model behind the
Tutorial and Software domains of Chandak et al. (2019, Sec. 6.1).

From a log of (session, order, item) rows: items with fewer than ``min_clicks`` clicks are dropped
(their clicks vanish from the sessions), the kept items get action ids ``0 .. K-1`` in sorted order
of their raw ids, and P̂(next | last n-1 items) is estimated by counting over all sessions, with an
end-of-session event as one more "next". The state is the feature vectors of the last n-1 items.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pandas as pd
from gymnasium import spaces
from scipy import sparse
from scipy.sparse.linalg import svds

PAPER_GAMMA = 0.9  # Chandak et al. (2019), appendix: γ of the recommender domains
PAPER_MIN_CLICKS = 100  # items with fewer clicks were discarded
PAPER_REWARD_FRACTION = 0.05  # 5% of the items carry a reward ...
PAPER_MAX_REWARD = 100.0  # ... of at most 100
REWARD_RULES = ("random", "session_end", "session_depth")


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
        return int(self.next_tokens[lo + int(np.searchsorted(self.cum_counts[lo:hi], value, side="right"))])

    def distribution(self, context: list[int]) -> np.ndarray:
        """:return: P̂(· | context) as a dense ``(K + 1,)`` vector, the end event last."""
        row = self.row(context)
        lo, hi = self.indptr[row], self.indptr[row + 1]
        probabilities = np.zeros(self.n_items + 1)
        probabilities[self.next_tokens[lo:hi]] = self.counts[lo:hi] / self.total(row)
        return probabilities


@dataclass(frozen=True)
class ClickModel:
    """
    Everything an env needs, estimated once from a log and shared read-only by all envs built on it.

    :param ngram: The user model
    :param item_ids: Raw item id of every action id
    :param item_clicks: Clicks of every kept item in the log
    :param features: ``(K, d)`` feature vector of every item
    :param rewards: ``(K,)`` reward for a click on every item
    :param clicks: Action id of every click of the filtered log, sessions contiguous, in click order
    :param session_starts: Index in ``clicks`` of every session's first click
    """

    ngram: NGramModel
    item_ids: np.ndarray
    item_clicks: np.ndarray
    features: np.ndarray
    rewards: np.ndarray
    clicks: np.ndarray
    session_starts: np.ndarray

    @property
    def n_sessions(self) -> int:
        """Sessions of the filtered log."""
        return len(self.session_starts)

    @property
    def longest_session(self) -> int:
        """Clicks in the filtered log's longest session."""
        return int(self._session_lengths().max())

    def _session_lengths(self) -> np.ndarray:
        return np.diff(np.r_[self.session_starts, len(self.clicks)])

    @cached_property
    def _token_features(self) -> np.ndarray:
        # Row K is the start token's all-zero features, so one fancy index builds an observation.
        return np.vstack([self.features, np.zeros((1, self.features.shape[1]), dtype=np.float32)])

    def observations(self, contexts: np.ndarray | list[int]) -> np.ndarray:
        """
        The env's state encoding: the feature vectors of a context's n-1 tokens, oldest first,
        concatenated; the "start" token (``K``) is all zeros.

        :param contexts: ``(..., n-1)`` tokens
        :return: ``(..., (n-1) * feature_dim)`` float32
        """
        contexts = np.asarray(contexts)
        return self._token_features[contexts].reshape(*contexts.shape[:-1], -1)

    def logged_transitions(self, max_transitions: int | None = None, seed: int = 0):
        """
        Every logged click as the (s, a, s') transition that "recommend that item, accepted" would
        cause in :class:`NGramRecommenderEnv`: s encodes the n-1 tokens before the click (start
        padding at a session's start), a is the clicked item, s' the context that ends with it.
        What a real recommender has before any RL: PG-RA's initial phase can fit on it
        (``ActionRepresentationCallback(initial_transitions=...)``) instead of on random actions.

        :param max_transitions: Keep a uniform random subset of this many (``None``: all)
        :param seed: Seeds the subset
        :return: :class:`sb3_pgra.transitions.Transitions`
        """
        from sb3_pgra.transitions import Transitions  # the envs do not depend on torch otherwise

        pad = self.ngram.n - 1
        lengths = self._session_lengths()
        padded_starts = np.r_[0, np.cumsum(lengths + pad)[:-1]]
        padded = np.full(int((lengths + pad).sum()), self.ngram.end, dtype=np.int64)
        click_positions = _ranges(padded_starts + pad, lengths)
        padded[click_positions] = self.clicks
        if max_transitions is not None and max_transitions < len(click_positions):
            rng = np.random.default_rng(seed)
            click_positions = np.sort(rng.choice(click_positions, size=max_transitions, replace=False))
        # Context of the click at p: padded[p - pad : p]; the next context: padded[p - pad + 1 : p + 1].
        windows = padded[click_positions[:, None] + np.arange(-pad, 1)]
        return Transitions(self.observations(windows[:, :-1]), padded[click_positions], self.observations(windows[:, 1:]))


def build_click_model(
    log: pd.DataFrame | str | os.PathLike,
    session_col: str = "session",
    item_col: str = "item",
    order_col: str | None = None,
    n: int = 3,
    *,
    min_clicks: int = PAPER_MIN_CLICKS,
    min_context_count: int = 1,
    features: pd.DataFrame | Mapping[Any, Any] | None = None,
    feature_dim: int = 16,
    rewards: pd.Series | Mapping[Any, float] | str | None = None,
    reward_fraction: float = PAPER_REWARD_FRACTION,
    max_reward: float = PAPER_MAX_REWARD,
    seed: int = 0,
) -> ClickModel:
    """
    Estimate a :class:`ClickModel` from a click log (:meth:`NGramRecommenderEnv.from_log` builds
    the env on it).

    :param log: A DataFrame, or the path of a CSV (any ``read_csv`` can open) or ``.parquet`` file
    :param session_col: Column of the session (or user) id
    :param item_col: Column of the item id (any hashable, sortable type)
    :param order_col: Column that orders a session's clicks (timestamp or position); ``None``:
        the rows are already in click order within each session
    :param n: n-gram order: the state is the last n-1 items
    :param min_clicks: Items with fewer clicks are dropped (paper: 100); their clicks vanish from
        the sessions, which close up around them
    :param min_context_count: A context of 1 .. n-1 items seen fewer times backs off to a shorter
        one, which sharpens the estimates of sparse logs (1: only unseen contexts back off)
    :param features: Item features: a DataFrame indexed by raw item id (one column per dimension)
        or a dict raw id → vector; ``None``: :func:`transition_svd_features` of dimension ``feature_dim``
    :param feature_dim: Dimension of the derived features
    :param rewards: Reward per raw item id (Series or dict; missing items get 0, ids of dropped
        items are ignored, ids the log lacks are an error), or a rule of the paper's sparse scheme
        (``reward_fraction`` of the items rewarded, the largest reward ``max_reward``; Chandak et
        al. 2019, Sec. 6.1): ``"session_end"`` (the paper's Software domain, "popularity of final
        outcomes of user interactions": the items that end the most sessions, rewarded in
        proportion to how many, :func:`ranked_rewards` of the session-end counts);
        ``"session_depth"`` (a log-only surrogate for the Tutorial domain's "difficulty level":
        the items clicked furthest into sessions on average, rewarded in proportion to that mean
        position); ``"random"`` or ``None``: :func:`sparse_rewards`, items drawn at random
    :param reward_fraction: Fraction of rewarded items in the sparse schemes (paper: 5%)
    :param max_reward: Largest reward in the sparse schemes (paper: 100)
    :param seed: Seeds the sparse rewards and the SVD
    """
    if int(n) < 2:
        raise ValueError(f"n must be at least 2 (n-1 items of context make the state), got {n}.")
    n = int(n)
    frame = _read_log(log, [c for c in (session_col, item_col, order_col) if c is not None])
    sessions, items = _sorted_clicks(frame, session_col, item_col, order_col)
    log_ids, raw_ids, clicks_per_id, item_codes = _filter_items(items, min_clicks)
    kept = item_codes >= 0
    sessions, item_codes = sessions[kept], item_codes[kept]
    starts = np.flatnonzero(np.r_[True, sessions[1:] != sessions[:-1]])
    lengths = np.diff(np.r_[starts, len(sessions)])
    if n > lengths.max():
        raise ValueError(
            f"n={n} is larger than the longest session ({lengths.max()} clicks after filtering): "
            f"no n-gram of n items occurs in the log. Use a smaller n."
        )
    ngram = _count_ngrams(item_codes, starts, lengths, len(raw_ids), n, min_context_count)
    if features is None:
        item_features = transition_svd_features(transition_matrix(item_codes, sessions, len(raw_ids)), feature_dim, seed)
    else:
        item_features = _table_features(features, raw_ids)
    if rewards is None or isinstance(rewards, str):
        item_rewards = _rule_rewards(
            rewards or "random", item_codes, starts, lengths, len(raw_ids), reward_fraction, max_reward, seed
        )
    else:
        item_rewards = _table_rewards(rewards, raw_ids, log_ids)
    clicks = item_codes.astype(np.int32)
    for array in (item_features, item_rewards, clicks, starts):
        array.setflags(write=False)
    return ClickModel(ngram, raw_ids, clicks_per_id, item_features, item_rewards, clicks, starts)


def _read_log(log: pd.DataFrame | str | os.PathLike, columns: list[str]) -> pd.DataFrame:
    frame = None
    if isinstance(log, pd.DataFrame):
        frame = log
    elif os.fspath(log).endswith(".parquet"):
        frame = pd.read_parquet(log)
    present = pd.read_csv(log, nrows=0).columns if frame is None else frame.columns
    missing = [c for c in columns if c not in present]
    if missing:
        raise KeyError(
            f"The click log lacks the column(s) {missing}; it has {list(present)}. "
            "Name the right ones with session_col=, item_col= and order_col=."
        )
    if frame is None:  # a CSV: read only the columns needed
        frame = pd.read_csv(log, usecols=columns)
    if len(frame) == 0:
        raise ValueError("The click log is empty: it has no rows.")
    for column in columns:
        n_missing = int(frame[column].isna().sum())
        if n_missing:
            raise ValueError(f"Column {column!r} has {n_missing} missing (NaN) values; drop or fill those rows first.")
    return frame


def _sorted_clicks(frame: pd.DataFrame, session_col: str, item_col: str, order_col: str | None):
    """:return: (session code, raw item id) per click, sessions contiguous, clicks in order within each."""
    sessions = pd.factorize(frame[session_col])[0]
    items = frame[item_col].to_numpy()
    order = None if order_col is None else frame[order_col].to_numpy()
    same = sessions[1:] == sessions[:-1]
    in_order = np.all(sessions[1:] >= sessions[:-1]) and (order is None or np.all(order[1:][same] >= order[:-1][same]))
    if not in_order:  # a stable sort keeps the file's order of ties (and of rows, without order_col)
        permutation = np.lexsort((order, sessions)) if order is not None else np.argsort(sessions, kind="stable")
        sessions, items = sessions[permutation], items[permutation]
    return sessions, items


def _filter_items(items: np.ndarray, min_clicks: int):
    """:return: (all raw ids of the log; the kept ones, sorted; their clicks; action id of every click, -1 if dropped)"""
    codes, uniques = pd.factorize(items, sort=True)
    clicks = np.bincount(codes, minlength=len(uniques))
    keep = clicks >= min_clicks
    if keep.sum() < 2:
        raise ValueError(
            f"Only {int(keep.sum())} of {len(uniques)} items have at least min_clicks={min_clicks} clicks; "
            f"an MDP needs 2 or more. Lower min_clicks (the most clicked item has {clicks.max()})."
        )
    action_of_code = np.where(keep, np.cumsum(keep) - 1, -1)
    return np.asarray(uniques), np.asarray(uniques)[keep], clicks[keep], action_of_code[codes]


def _count_ngrams(
    items: np.ndarray, starts: np.ndarray, lengths: np.ndarray, n_items: int, n: int, min_context_count: int
) -> NGramModel:
    """
    Count next events after every context of order 0 .. n-1 in one pass per order, vectorised;
    contexts of order >= 1 seen fewer than ``min_context_count`` times get no row (they back off).
    """
    base = n_items + 1
    if float(base) ** n >= 2**62:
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
    rows_tokens, rows_counts, indptr_list, context_keys, row_starts = [], [], [0], [], []
    for order in range(n):
        if order:
            keys += padded[events - order] * base ** (order - 1)
        pairs, counts = np.unique(keys * base + next_tokens, return_counts=True)
        contexts, first, row_lengths = np.unique(pairs // base, return_index=True, return_counts=True)
        if order:
            seen = np.add.reduceat(counts, first) >= min_context_count
            kept = np.repeat(seen, row_lengths)
            pairs, counts, contexts, row_lengths = pairs[kept], counts[kept], contexts[seen], row_lengths[seen]
        row_starts.append(len(indptr_list) - 1)
        context_keys.append(contexts)
        indptr_list.extend((indptr_list[-1] + np.cumsum(row_lengths)).tolist())
        rows_tokens.append(pairs % base)
        rows_counts.append(counts)
    indptr = np.asarray(indptr_list, dtype=np.int64)
    counts = np.concatenate(rows_counts)
    cum_counts = np.cumsum(counts) - np.repeat(np.r_[0, np.cumsum(counts)[indptr[1:-1] - 1]], np.diff(indptr))
    arrays = (indptr, np.concatenate(rows_tokens), counts, cum_counts)
    for array in (*arrays, *context_keys):
        array.setflags(write=False)
    return NGramModel(n, n_items, tuple(context_keys), tuple(row_starts), *arrays)


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """:return: ``concatenate([arange(s, s + l) for s, l in zip(starts, lengths)])``, without the loop."""
    offsets = np.arange(int(lengths.sum())) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    return np.repeat(starts, lengths) + offsets


def transition_matrix(items: np.ndarray, sessions: np.ndarray, n_items: int) -> sparse.csr_matrix:
    """:return: ``(K, K)`` counts of item i directly followed by item j within a session."""
    same = sessions[1:] == sessions[:-1]
    ones = np.ones(int(same.sum()))
    return sparse.csr_matrix((ones, (items[:-1][same], items[1:][same])), shape=(n_items, n_items))


def transition_svd_features(transitions: sparse.spmatrix, dim: int, seed: int = 0) -> np.ndarray:
    """
    Item features from the log alone: the top-``dim`` left singular vectors of the row-normalised
    item-to-next-item transition matrix, scaled by their singular values, so items followed by
    similar items get similar features; each dimension is then scaled to [-1, 1].

    :param dim: Feature dimension, at most the number of items
    :param seed: Seeds ARPACK, so the features are reproducible
    """
    n_items = transitions.shape[0]
    if not 1 <= dim <= n_items:
        raise ValueError(f"feature_dim must be between 1 and the number of items ({n_items}), got {dim}.")
    out_degree = np.asarray(transitions.sum(axis=1)).ravel()
    matrix = sparse.diags(1.0 / np.maximum(out_degree, 1.0)) @ transitions
    if dim < n_items - 1:
        rng = np.random.default_rng(seed)
        left, singular, _ = svds(matrix, k=dim, v0=rng.uniform(-1.0, 1.0, n_items), rng=rng)
        order = np.argsort(singular)[::-1]
        left, singular = left[:, order], singular[order]
    else:  # ARPACK needs dim < K - 1; tiny item sets are cheap densely
        left, singular, _ = np.linalg.svd(matrix.toarray())
        left, singular = left[:, :dim], singular[:dim]
    features = left * singular
    features *= np.sign(features[np.argmax(np.abs(features), axis=0), np.arange(dim)])  # fix SVD's sign freedom
    return (features / np.maximum(np.abs(features).max(axis=0), 1e-12)).astype(np.float32)


def sparse_rewards(n_items: int, fraction: float, max_reward: float, seed: int = 0) -> np.ndarray:
    """
    The paper's reward scheme: ``round(fraction * K)`` items (at least one), chosen uniformly,
    get a reward drawn uniformly from (0, max_reward], rescaled so the largest is exactly
    ``max_reward``; all other items give 0.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"reward_fraction must be in (0, 1], got {fraction}.")
    rng = np.random.default_rng(seed)
    rewarded = rng.choice(n_items, size=max(1, round(fraction * n_items)), replace=False)
    values = 1.0 - rng.random(len(rewarded))  # in (0, 1]
    rewards = np.zeros(n_items, dtype=np.float64)
    rewards[rewarded] = max_reward * values / values.max()
    return rewards


def ranked_rewards(scores: np.ndarray, fraction: float, max_reward: float) -> np.ndarray:
    """
    The paper's sparse scheme over a score: the ``round(fraction * K)`` items (at least one) with
    the highest positive scores (ties: the lower action id) are rewarded in proportion to their
    score, the highest exactly ``max_reward``; all other items give 0.

    :param scores: ``(K,)`` a score per item (e.g. how many sessions it ends, or its difficulty)
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"reward_fraction must be in (0, 1], got {fraction}.")
    scores = np.asarray(scores, dtype=np.float64)
    if not np.isfinite(scores).all() or scores.max() <= 0:
        raise ValueError("ranked_rewards needs finite scores, at least one of them positive.")
    top = np.argsort(-scores, kind="stable")[: max(1, round(fraction * len(scores)))]
    rewards = np.zeros(len(scores))
    rewards[top] = max_reward * np.maximum(scores[top], 0.0) / scores.max()
    return rewards


def _rule_rewards(
    rule: str,
    items: np.ndarray,
    starts: np.ndarray,
    lengths: np.ndarray,
    n_items: int,
    fraction: float,
    max_reward: float,
    seed: int,
) -> np.ndarray:
    """The rewards of a named rule (see :func:`build_click_model`) on the filtered log."""
    if rule == "random":
        return sparse_rewards(n_items, fraction, max_reward, seed)
    if rule == "session_end":
        return ranked_rewards(np.bincount(items[starts + lengths - 1], minlength=n_items), fraction, max_reward)
    if rule == "session_depth":
        positions = np.arange(len(items)) - np.repeat(starts, lengths)
        sums = np.bincount(items, weights=positions, minlength=n_items)
        return ranked_rewards(sums / np.maximum(np.bincount(items, minlength=n_items), 1), fraction, max_reward)
    raise ValueError(f"Unknown reward rule {rule!r}: use one of {list(REWARD_RULES)}, a mapping item id -> reward, or None.")


def _table_features(table: pd.DataFrame | Mapping[Any, Any], raw_ids: np.ndarray) -> np.ndarray:
    """Rows of a user's feature table (indexed by raw item id), in action order."""
    frame = table if isinstance(table, pd.DataFrame) else pd.DataFrame.from_dict(dict(table), orient="index")
    duplicated = frame.index[frame.index.duplicated()].unique()
    if len(duplicated):
        raise ValueError(
            f"The feature table has several rows for {len(duplicated)} item id(s), e.g. {list(duplicated[:5])}: "
            "keep one row per item (e.g. features.groupby(level=0).mean())."
        )
    missing = pd.Index(raw_ids).difference(frame.index)
    if len(missing):
        raise KeyError(
            f"The feature table has no row for {len(missing)} kept item(s), e.g. {list(missing[:5])}; "
            "index it by the raw item ids of the log."
        )
    return np.asarray(frame.loc[raw_ids], dtype=np.float32).reshape(len(raw_ids), -1)


def _table_rewards(table: pd.Series | Mapping[Any, float], raw_ids: np.ndarray, log_ids: np.ndarray) -> np.ndarray:
    """A user's reward per raw item id, in action order; items the log lacks are an error, dropped ones are ignored."""
    series = table if isinstance(table, pd.Series) else pd.Series(dict(table), dtype=float)
    unknown = series.index.difference(pd.Index(log_ids))
    if len(unknown):
        raise KeyError(
            f"The reward table names {len(unknown)} item id(s) that never occur in the log, e.g. {list(unknown[:5])}; "
            "check the ids' type and spelling (the log's item column is compared as is)."
        )
    return series.reindex(raw_ids, fill_value=0.0).to_numpy(dtype=np.float64)


class NGramRecommenderEnv(gym.Env):
    """
    A recommender MDP on an n-gram user model (Shani et al., 2005; Chandak et al., 2019).

    State: the feature vectors of the last n-1 clicked items, oldest first, concatenated (zeros
    for the start padding of a fresh session). Action ``a``: recommend item ``a``. Each episode
    starts at a session's start (context all "start").

    Acceptance model, after Shani et al. (2005), who raise the predicted probability of
    the recommended item by a constant factor and scale the others down so they still sum to one:
    in context c, recommending r makes the user click r with probability
    ``p = min(1, ε + α·P̂(r|c))`` (``α = acceptance_boost`` ≥ 1, so a recommendation never makes
    an item less likely; ``ε = acceptance_floor`` lets a user follow a recommendation the log never
    saw in this context, which is how an agent can steer users to new contexts). Otherwise the user
    ignores it and moves on by the log's statistics without r: next event x ≠ r (an item or the
    end of the session) with probability ``(1 - p)·P̂(x|c) / (1 - P̂(r|c))``.

    Reward: the reward of the item the user clicks next (recommended or not); 0 when the session
    ends. The episode terminates at the end-of-session event and is truncated after
    ``max_steps`` clicks. The paper used γ = 0.9 (``gamma``); SB3 takes γ from the algorithm, so
    pass ``gamma=NGramRecommenderEnv.gamma`` to it.

    :param model: Built by :func:`build_click_model` (or use :meth:`from_log`)
    :param acceptance_boost: α, the factor on P̂(r|c) of a recommended item
    :param acceptance_floor: ε, the chance a user follows any recommendation
    :param max_steps: Session-length limit (clicks per episode)
    """

    # gymnasium annotates Env.metadata as an instance variable, though it is a class attribute (ruff's RUF012 wants ClassVar).
    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}  # type: ignore[misc]
    gamma: ClassVar[float] = PAPER_GAMMA
    # A recommendation the user ignored leaves s' as if it had not been made: only the followed
    # ones reveal their action, so ActionRepresentationCallback trains on those ("auto" filter).
    informative_transition_key: ClassVar[str] = "accepted"

    def __init__(self, model: ClickModel, acceptance_boost: float = 3.0, acceptance_floor: float = 0.02, max_steps: int = 50):
        if acceptance_boost < 1.0:
            raise ValueError(
                f"acceptance_boost must be >= 1 (a recommendation never lowers a click's odds), got {acceptance_boost}."
            )
        if not 0.0 <= acceptance_floor <= 1.0:
            raise ValueError(f"acceptance_floor must be in [0, 1], got {acceptance_floor}.")
        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}.")
        self.model = model
        self.acceptance_boost = float(acceptance_boost)
        self.acceptance_floor = float(acceptance_floor)
        self.max_steps = int(max_steps)
        n_items = model.features.shape[0]
        context = model.ngram.n - 1
        low = np.minimum(model.features.min(axis=0), 0.0)  # the start token's features are zeros
        high = np.maximum(model.features.max(axis=0), 0.0)
        self.action_space = spaces.Discrete(n_items)
        self.observation_space = spaces.Box(np.tile(low, context), np.tile(high, context), dtype=np.float32)
        self._action_of = {raw: action for action, raw in enumerate(model.item_ids.tolist())}
        self._context = [n_items] * context
        self._row = model.ngram.row(self._context)
        self._steps = 0

    @classmethod
    def from_log(
        cls,
        log: pd.DataFrame | str | os.PathLike,
        session_col: str = "session",
        item_col: str = "item",
        order_col: str | None = None,
        n: int = 3,
        *,
        acceptance_boost: float = 3.0,
        acceptance_floor: float = 0.02,
        max_steps: int = 50,
        **model_kwargs: Any,
    ) -> NGramRecommenderEnv:
        """
        Build the env from a click log: :func:`build_click_model`, which documents the log's
        arguments and ``model_kwargs`` (``min_clicks``, ``features``, ``rewards``...), then the env.

        :param acceptance_boost: α (see the class)
        :param acceptance_floor: ε (see the class)
        :param max_steps: Session-length limit
        :return: The env; build more like it (for a VecEnv) from its :attr:`env_kwargs`
        """
        model = build_click_model(log, session_col, item_col, order_col, n, **model_kwargs)
        return cls(model, acceptance_boost, acceptance_floor, max_steps)

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """
        This env's constructor arguments, model included, to build more like it:
        ``make_vec_env(NGramRecommenderEnv, n_envs=8, env_kwargs=recommender.env_kwargs)`` (all
        of them share the one model, so the log is not rebuilt per env).
        """
        return {
            "model": self.model,
            "acceptance_boost": self.acceptance_boost,
            "acceptance_floor": self.acceptance_floor,
            "max_steps": self.max_steps,
        }

    @property
    def item_ids(self) -> np.ndarray:
        """Raw item id of every action id."""
        return self.model.item_ids

    @property
    def action_features(self) -> np.ndarray:
        """The items' feature descriptors, one row per action: a-priori action features (Dulac-Arnold et al.)."""
        return self.model.features

    def logged_transitions(self, max_transitions: int | None = None, seed: int = 0):
        """The click log as (s, a, s') transitions of this env: :meth:`ClickModel.logged_transitions`."""
        return self.model.logged_transitions(max_transitions, seed)

    def action_of(self, raw_id: Any) -> int:
        """:return: The action id of a raw item id (``KeyError`` if it was dropped or never in the log)."""
        return self._action_of[raw_id]

    def next_event_distribution(self) -> np.ndarray:
        """:return: P̂(· | current context) from the log, ``(K + 1,)``, the end of the session last."""
        return self.model.ngram.distribution(self._context)

    def acceptance_probability(self, action: int) -> float:
        """:return: The chance that the user clicks ``action`` if it is recommended now."""
        ngram = self.model.ngram
        count, _ = ngram.count(self._row, int(action))
        return min(1.0, self.acceptance_floor + self.acceptance_boost * count / ngram.total(self._row))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._context = [self.model.ngram.end] * (self.model.ngram.n - 1)
        self._row = self.model.ngram.row(self._context)
        self._steps = 0
        return self._observation(), {}

    def step(self, action: int):
        if not self.action_space.contains(action):
            raise ValueError(f"Action {action!r} is not in {self.action_space}.")
        action = int(action)
        accepted = self.np_random.random() < self.acceptance_probability(action)
        clicked = action if accepted else self.model.ngram.sample_excluding(self._row, action, self.np_random.random())
        info = {"accepted": accepted, "clicked": clicked}
        if clicked == self.model.ngram.end:
            info["clicked"] = -1
            return self._observation(), 0.0, True, False, info
        self._context = [*self._context[1:], clicked]
        self._row = self.model.ngram.row(self._context)
        self._steps += 1
        return self._observation(), float(self.model.rewards[clicked]), False, self._steps >= self.max_steps, info

    def _observation(self) -> np.ndarray:
        return self.model.observations(self._context)

"""
From a click log to the recommender MDP's parts (:class:`ClickModel`): the kept items and their ids,
the n-gram user model (:mod:`sb3_pgra.envs.ngrams`), item features and rewards, after Chandak et
al. (2019, Sec. 6.1 and appendix). The env itself is :class:`~sb3_pgra.envs.recommender.NGramRecommenderEnv`.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import pandas as pd
from scipy import sparse
from scipy.sparse.linalg import svds

from sb3_pgra.envs.ngrams import NGramModel, _count_ngrams

PAPER_MIN_CLICKS = 100  # items with fewer clicks were discarded
PAPER_REWARD_FRACTION = 0.05  # 5% of the items carry a reward ...
PAPER_MAX_REWARD = 100.0  # ... of at most 100
REWARD_RULES = ("random", "session_end", "session_depth")
DEFAULT_FEATURE_DIM = 16  # the SVD features' width unless feature_dim says otherwise (capped at the items)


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
    def item_index(self) -> pd.Index:
        """The raw item ids as a pandas Index: its hash table (built at the first lookup, shared by every env on
        this model) finds an id's action in O(1), whatever the ids' type."""
        return pd.Index(self.item_ids)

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

        windows = self.logged_windows(max_transitions, seed)
        return Transitions(self.observations(windows[:, :-1]), windows[:, -1], self.observations(windows[:, 1:]))

    def logged_windows(self, max_transitions: int | None = None, seed: int = 0) -> np.ndarray:
        """
        The tokens behind :meth:`logged_transitions`: per logged click, the n-1 tokens before it
        and the click itself.

        :param max_transitions: Keep a uniform random subset of this many (``None``: all)
        :param seed: Seeds the subset
        :return: ``(clicks, n)`` tokens, the click last
        """
        pad = self.ngram.n - 1
        clicks = np.arange(len(self.clicks))
        if max_transitions is not None and max_transitions < len(clicks):
            # The subset's clicks alone are windowed: no padded copy of a log of 10^8 clicks.
            clicks = np.sort(np.random.default_rng(seed).choice(len(clicks), size=max_transitions, replace=False))
        position = clicks - self.session_starts[np.searchsorted(self.session_starts, clicks, side="right") - 1]
        back = np.arange(-pad, 1)
        # The n-1 tokens before a click are its session's clicks, or the start token before the session's first.
        before = np.where(position[:, None] + back >= 0, self.clicks[np.maximum(clicks[:, None] + back, 0)], self.ngram.end)
        return before.astype(np.int64, copy=False)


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
    feature_dim: int | None = None,
    rewards: pd.Series | Mapping[Any, float] | str | None = None,
    reward_fraction: float = PAPER_REWARD_FRACTION,
    max_reward: float = PAPER_MAX_REWARD,
    seed: int = 0,
) -> ClickModel:
    """
    Estimate a :class:`ClickModel` from a click log (:meth:`NGramRecommenderEnv.from_log` builds
    the env on it).

    :param log: A DataFrame, or the path of a CSV (any ``read_csv`` can open) or ``.parquet`` file
        (the ``sb3-pgra[parquet]`` extra installs its reader, pyarrow)
    :param session_col: Column of the session (or user) id
    :param item_col: Column of the item id (any hashable, sortable type)
    :param order_col: Column that orders a session's clicks (timestamp or position); ``None``:
        the rows are already in click order within each session. Numbers, datetimes, and text that
        holds numbers or dates (``"10:00"``, ``"2024-05-01 09:30"``) are compared as such, never as
        text (which would put "10:00" before "9:00")
    :param n: n-gram order: the state is the last n-1 items
    :param min_clicks: Items with fewer clicks are dropped (paper: 100); their clicks vanish from
        the sessions, which close up around them
    :param min_context_count: A context of 1 .. n-1 items seen fewer times backs off to a shorter
        one, which sharpens the estimates of sparse logs (1: only unseen contexts back off)
    :param features: Item features: a DataFrame indexed by raw item id (one column per dimension)
        or a dict raw id → vector; ``None``: :func:`transition_svd_features` of dimension ``feature_dim``
    :param feature_dim: Dimension of the derived features; ``None``: 16 (at most the number of items)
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
        dim = min(DEFAULT_FEATURE_DIM, len(raw_ids)) if feature_dim is None else feature_dim
        item_features = transition_svd_features(transition_matrix(item_codes, sessions, len(raw_ids)), dim, seed)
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
    frame = log if isinstance(log, pd.DataFrame) else _read_file(log)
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


def _read_file(path: str | os.PathLike) -> pd.DataFrame | None:
    """:return: A parquet file's frame, ``None`` for a CSV (read by columns later); clear errors for the rest."""
    local = "://" not in os.fspath(path)  # pandas also reads URLs (http, s3, ...): those it checks itself
    if local and not os.path.isfile(path):
        raise FileNotFoundError(
            f"The click log {os.fspath(path)!r} does not exist (working directory: {os.getcwd()}): pass the path of a "
            "CSV or .parquet file, or a DataFrame."
        )
    if local and os.path.getsize(path) == 0:
        raise ValueError(f"The click log {os.fspath(path)!r} is an empty file (0 bytes): it has no header and no clicks.")
    if not os.fspath(path).endswith(".parquet"):
        return None
    try:
        return pd.read_parquet(path)
    except ImportError as error:
        raise ImportError(
            f"Reading {os.fspath(path)!r} needs a parquet engine: pip install 'sb3-pgra[parquet]' (pyarrow), "
            "or read it yourself and pass the DataFrame."
        ) from error


def order_values(column: pd.Series) -> np.ndarray:
    """
    :param column: A log's order column
    :return: Values that sort like the clicks happened: numbers as they are, datetimes (time zones
        included) as UTC nanoseconds, and text parsed as numbers or else as dates
    """
    if pd.api.types.is_numeric_dtype(column) and not pd.api.types.is_bool_dtype(column):
        return column.to_numpy()
    if pd.api.types.is_datetime64_any_dtype(column):
        return pd.DatetimeIndex(column).asi8
    if pd.api.types.is_timedelta64_dtype(column):
        return pd.TimedeltaIndex(column).asi8
    try:
        return pd.to_numeric(column).to_numpy()
    except (ValueError, TypeError):
        pass
    try:
        with warnings.catch_warnings():  # "could not infer format": each value is parsed on its own then
            warnings.simplefilter("ignore", UserWarning)
            return pd.DatetimeIndex(pd.to_datetime(column, format="mixed", utc=True)).asi8
    except (ValueError, TypeError):
        example = column.iloc[0]
        raise ValueError(
            f"order_col {column.name!r} holds values that are neither numbers nor dates (e.g. {example!r}), so the "
            "clicks' order is unknown: convert it to numbers or datetimes first, or leave order_col=None if the rows "
            "are already in click order within each session."
        ) from None


def _sorted_clicks(frame: pd.DataFrame, session_col: str, item_col: str, order_col: str | None):
    """:return: (session code, raw item id) per click, sessions contiguous, clicks in order within each."""
    sessions = pd.factorize(frame[session_col])[0]
    items = frame[item_col].to_numpy()
    order = None if order_col is None else order_values(frame[order_col])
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

"""
Seeded synthetic click logs with latent structure, and the registered stand-ins for the paper's
Tutorial (1498 items) and Software (1843 items) domains, whose logs are private.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Any

import numpy as np
import pandas as pd

from sb3_pgra.envs.recommender import (
    PAPER_MAX_REWARD,
    PAPER_MIN_CLICKS,
    PAPER_REWARD_FRACTION,
    ClickModel,
    NGramRecommenderEnv,
    build_click_model,
)


def synthetic_click_log(
    n_items: int,
    n_sessions: int,
    n_groups: int | None = None,
    mean_session_length: float = 12.0,
    max_session_length: int = 100,
    p_forward: float = 0.6,
    p_repeat: float = 0.1,
    p_related: float = 0.2,
    seed: int = 0,
) -> pd.DataFrame:
    """
    A click log whose items form ``n_groups`` sequential progressions (e.g. the tutorials of one
    software, from beginner to expert), the groups arranged on a ring of related topics.

    A session picks a group (popularity ∝ 1/√rank) and starts near its beginning. Each next click
    moves one step forward in the progression with probability ``p_forward`` (past its end: to the
    start of the next group), repeats the item with ``p_repeat``, jumps to a random item of a
    neighbouring group with ``p_related``, and otherwise to a uniformly random item. Sessions have
    geometric lengths with mean ``mean_session_length``, at most ``max_session_length``. Items in
    the same place of the structure lead to similar next items: the structure PG-RA should find.
    Raw item ids are a random permutation of ``0 .. n_items-1``, so they reveal nothing.

    :param n_items: Number of items
    :param n_sessions: Number of sessions
    :param n_groups: Number of progressions (default: one per 20 items)
    :param seed: Seed of everything
    :return: Columns ``session``, ``position`` (0, 1, ... within a session) and ``item``
    """
    n_groups = n_groups or max(1, n_items // 20)
    if not 1 <= n_groups <= n_items:
        raise ValueError(f"n_groups must be between 1 and n_items ({n_items}), got {n_groups}.")
    if p_forward + p_repeat + p_related > 1.0:
        raise ValueError("p_forward + p_repeat + p_related must be at most 1 (the rest is uniform jumps).")
    rng = np.random.default_rng(seed)
    group_starts = np.linspace(0, n_items, n_groups + 1).astype(np.int64)
    group_of = np.repeat(np.arange(n_groups), np.diff(group_starts))
    popularity = 1.0 / np.sqrt(np.arange(1, n_groups + 1))
    lengths = np.minimum(rng.geometric(1.0 / mean_session_length, n_sessions), max_session_length)
    lengths[::-1].sort()  # longest first: the sessions still running at step t are a prefix
    first_group = rng.choice(n_groups, n_sessions, p=popularity / popularity.sum())
    group_sizes = np.diff(group_starts)[first_group]
    current = group_starts[first_group] + np.minimum(rng.geometric(0.5, n_sessions) - 1, group_sizes - 1)
    clicks = np.empty(int(lengths.sum()), dtype=np.int64)
    session_starts = np.r_[0, np.cumsum(lengths)[:-1]]
    for t in range(int(lengths[0])):  # vectorised over the sessions, one loop step per position
        running = int(np.searchsorted(-lengths, -t, side="left"))  # sessions with length > t
        current = current[:running]
        clicks[session_starts[:running] + t] = current
        current = _next_items(current, rng, group_of, group_starts, p_forward, p_repeat, p_related)
    sessions = np.repeat(np.arange(n_sessions), lengths)
    positions = np.arange(len(clicks)) - np.repeat(session_starts, lengths)
    raw_ids = rng.permutation(n_items)
    return pd.DataFrame({"session": sessions, "position": positions, "item": raw_ids[clicks]})


def _next_items(current, rng, group_of, group_starts, p_forward, p_repeat, p_related) -> np.ndarray:
    n_items, n_groups = len(group_of), len(group_starts) - 1
    move = rng.random(len(current))
    forward = (current + 1) % n_items  # a progression's last item leads to the next group's first
    group = (group_of[current] + rng.choice([-1, 1], len(current))) % n_groups
    sizes = group_starts[group + 1] - group_starts[group]
    related = group_starts[group] + (rng.random(len(current)) * sizes).astype(np.int64)
    uniform = rng.integers(0, n_items, len(current))
    return np.select(
        [move < p_forward, move < p_forward + p_repeat, move < p_forward + p_repeat + p_related],
        [forward, current, related],
        uniform,
    )


@dataclass(frozen=True)
class SyntheticDomain:
    """Arguments of :func:`synthetic_click_log` for a registered domain."""

    n_items: int
    n_sessions: int
    n_groups: int
    mean_session_length: float
    p_forward: float
    p_repeat: float
    p_related: float
    seed: int


# Tutorials: long progressions through one software's tutorials, few repeats. Software tools:
# shorter tool workflows, used repeatedly, with more switching between related tools. Sized so
# that every item keeps at least the paper's 100 clicks (tested).
DOMAINS = {
    "Tutorials": SyntheticDomain(1498, 60_000, 75, 12.0, 0.65, 0.05, 0.2, seed=1498),
    "SoftwareTools": SyntheticDomain(1843, 60_000, 150, 15.0, 0.45, 0.25, 0.2, seed=1843),
}


@lru_cache(maxsize=8)
def synthetic_click_model(domain: SyntheticDomain, n: int = 3, feature_dim: int = 16, reward_seed: int = 0) -> ClickModel:
    """One :class:`ClickModel` per process and argument set, shared by all envs built from it."""
    return build_click_model(
        synthetic_click_log(**asdict(domain)),
        order_col="position",
        n=n,
        min_clicks=PAPER_MIN_CLICKS,
        min_context_count=10,  # most 2-item contexts of 60k sessions are seen once or twice
        feature_dim=feature_dim,
        reward_fraction=PAPER_REWARD_FRACTION,
        max_reward=PAPER_MAX_REWARD,
        seed=reward_seed,
    )


def make_synthetic_recommender(
    domain: str = "Tutorials", n: int = 3, feature_dim: int = 16, reward_seed: int = 0, **env_kwargs: Any
) -> NGramRecommenderEnv:
    """
    Entry point of ``sb3_pgra/Tutorials-v0`` and ``sb3_pgra/SoftwareTools-v0``.

    :param domain: A key of ``DOMAINS``
    :param n: n-gram order
    :param feature_dim: Dimension of the SVD item features
    :param reward_seed: Which 5% of the items are rewarded, and how much
    :param env_kwargs: Passed to :class:`NGramRecommenderEnv`
    """
    if domain not in DOMAINS:
        raise KeyError(f"Unknown domain {domain!r}; choose one of {sorted(DOMAINS)}.")
    return NGramRecommenderEnv(synthetic_click_model(DOMAINS[domain], n, feature_dim, reward_seed), **env_kwargs)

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

from sb3_pgra.envs.click_model import (
    PAPER_MAX_REWARD,
    PAPER_MIN_CLICKS,
    PAPER_REWARD_FRACTION,
    ClickModel,
    build_click_model,
    ranked_rewards,
)
from sb3_pgra.envs.recommender import NGramRecommenderEnv
from sb3_pgra.envs.responses import ChoiceResponse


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
    Raw item ids are a random permutation of ``0 .. n_items-1``, so they reveal nothing
    (:func:`synthetic_item_structure` gives the structure behind them).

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
    group_starts, group_of = _groups(n_items, n_groups)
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
    return pd.DataFrame({"session": sessions, "position": positions, "item": _raw_ids(n_items, seed)[clicks]})


def _raw_ids(n_items: int, seed: int) -> np.ndarray:
    """Raw id of every latent item: a permutation from its own stream, so the structure needs no log."""
    return np.random.default_rng([seed, 1]).permutation(n_items)


def synthetic_item_structure(n_items: int, n_groups: int | None = None, seed: int = 0) -> pd.DataFrame:
    """
    The latent structure behind the item ids of a :func:`synthetic_click_log` with the same
    arguments: what a learned action table should recover, and the difficulty behind the
    Tutorials domain's rewards.

    :return: Indexed by raw item id, sorted (so in action-id order when every item is kept): each
        item's ``group`` (its progression; groups lie on a ring, ``g`` next to ``g ± 1``) and
        ``depth`` (0 at the start of its progression)
    """
    group_starts, group_of = _groups(n_items, n_groups or max(1, n_items // 20))
    depth = np.arange(n_items) - group_starts[group_of]
    frame = pd.DataFrame({"group": group_of, "depth": depth}, index=pd.Index(_raw_ids(n_items, seed), name="item"))
    return frame.sort_index()


def _groups(n_items: int, n_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """:return: (first latent item of every group and one past the last, group of every latent item)"""
    group_starts = np.linspace(0, n_items, n_groups + 1).astype(np.int64)
    return group_starts, np.repeat(np.arange(n_groups), np.diff(group_starts))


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
    """
    Arguments of :func:`synthetic_click_log` for a registered domain, and its reward rule:
    ``"depth"`` (the items deepest in their progression, :func:`depth_rewards`) or a rule of
    :func:`~sb3_pgra.envs.click_model.build_click_model` (e.g. ``"session_end"``).
    """

    n_items: int
    n_sessions: int
    n_groups: int
    mean_session_length: float
    p_forward: float
    p_repeat: float
    p_related: float
    seed: int
    rewards: str


# Tutorials: long progressions through one software's tutorials, few repeats; rewarded by
# difficulty, the paper's "surrogate measure for difficulty level of tutorials": the 5% deepest
# items of their progression, which only a run of followed recommendations reaches. Software
# tools: shorter tool workflows, used repeatedly, with more switching between related tools;
# rewarded by the paper's "popularity of final outcomes of user interactions": the 5% of items
# that end the most sessions. Sized so that every item keeps at least the paper's 100 clicks (tested).
DOMAINS = {
    "Tutorials": SyntheticDomain(1498, 60_000, 75, 12.0, 0.65, 0.05, 0.2, seed=1498, rewards="depth"),
    "SoftwareTools": SyntheticDomain(1843, 60_000, 150, 15.0, 0.45, 0.25, 0.2, seed=1843, rewards="session_end"),
}


def depth_rewards(domain: SyntheticDomain, reward_fraction: float = PAPER_REWARD_FRACTION) -> pd.Series:
    """
    Rewards by difficulty: :func:`~sb3_pgra.envs.click_model.ranked_rewards` of every item's depth
    in its progression (the paper's 5% by default, max 100), per raw item id.

    :param reward_fraction: Fraction of the items rewarded, the deepest
    """
    structure = synthetic_item_structure(domain.n_items, domain.n_groups, domain.seed)
    values = ranked_rewards(structure["depth"].to_numpy(), reward_fraction, PAPER_MAX_REWARD)
    return pd.Series(values, index=structure.index)


@lru_cache(maxsize=8)
def synthetic_click_model(
    domain: SyntheticDomain, n: int = 3, feature_dim: int = 16, reward_fraction: float = PAPER_REWARD_FRACTION
) -> ClickModel:
    """
    One :class:`ClickModel` per process and argument set, shared by all envs built from it.

    :param reward_fraction: Fraction of the items the domain's reward rule rewards (paper: 5%, since
        "such data is sparse"; 1: every item paid by its score, an item of score 0 nothing)
    """
    log_kwargs = {key: value for key, value in asdict(domain).items() if key != "rewards"}
    return build_click_model(
        synthetic_click_log(**log_kwargs),
        order_col="position",
        n=n,
        min_clicks=PAPER_MIN_CLICKS,
        min_context_count=10,  # most 2-item contexts of 60k sessions are seen once or twice
        feature_dim=feature_dim,
        rewards=depth_rewards(domain, reward_fraction) if domain.rewards == "depth" else domain.rewards,
        reward_fraction=reward_fraction,
        max_reward=PAPER_MAX_REWARD,
    )


@lru_cache(maxsize=16)
def synthetic_choice_response(
    domain: SyntheticDomain, n: int, feature_dim: int, item_bias_std: float, repeats: str = "choice"
) -> ChoiceResponse:
    """One calibrated :class:`~sb3_pgra.envs.responses.ChoiceResponse` per process and argument set (a few seconds each)."""
    model = synthetic_click_model(domain, n, feature_dim, PAPER_REWARD_FRACTION)  # the key make_synthetic_recommender uses
    return ChoiceResponse.calibrate(model, item_bias_std=item_bias_std, seed=domain.seed, repeats=repeats)


def make_synthetic_recommender(
    domain: str = "Tutorials",
    n: int = 3,
    feature_dim: int = 16,
    response: str = "boost",
    item_bias_std: float = 0.0,
    repeats: str = "choice",
    reward_fraction: float = PAPER_REWARD_FRACTION,
    **env_kwargs: Any,
) -> NGramRecommenderEnv:
    """
    Entry point of ``sb3_pgra/Tutorials-v0``, ``sb3_pgra/SoftwareTools-v0`` (Shani et al.'s boost,
    the paper's domains) and ``sb3_pgra/TutorialsChoice-v0``, ``sb3_pgra/SoftwareToolsChoice-v0``
    (the same logs with a choice-model user over the items' SVD features,
    :class:`~sb3_pgra.envs.responses.ChoiceResponse`; ``item_bias_std`` is its σ).

    :param domain: A key of ``DOMAINS``
    :param n: n-gram order
    :param feature_dim: Dimension of the SVD item features
    :param response: ``"boost"`` or ``"choice"``
    :param item_bias_std: σ of the choice model's per-item bias
    :param repeats: The choice model's response to recommending an item of the context: ``"choice"``
        (like any other item, the v0 domains as first committed) or ``"log"`` (only the log's own
        re-click chance; :class:`~sb3_pgra.envs.responses.ChoiceResponse`)
    :param reward_fraction: Fraction of the items rewarded by the domain's rule: the paper's 5%, or up
        to 1 (every item paid by its score under the rule; Tutorials' depth-0 items pay 0). Only the
        rewards change: the log, the features and the user's response are the paper-fraction domain's
    :param env_kwargs: Passed to :class:`NGramRecommenderEnv` (e.g. ``reward="followed"``)
    """
    if domain not in DOMAINS:
        raise KeyError(f"Unknown domain {domain!r}; choose one of {sorted(DOMAINS)}.")
    model = synthetic_click_model(DOMAINS[domain], n, feature_dim, float(reward_fraction))
    if response == "boost":
        if item_bias_std or repeats != "choice":
            raise ValueError(
                "item_bias_std and repeats are the choice model's: use response='choice' (the *Choice-v0 ids) with them."
            )
        return NGramRecommenderEnv(model, **env_kwargs)
    if response != "choice":
        raise ValueError(f"Unknown response {response!r}: use 'boost' or 'choice'.")
    choice = synthetic_choice_response(DOMAINS[domain], n, feature_dim, float(item_bias_std), repeats)
    return NGramRecommenderEnv(model, response=choice, **env_kwargs)

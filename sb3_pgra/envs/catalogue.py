"""
A synthetic catalogue of 10^6 to 10^7 items: the click log of
:func:`~sb3_pgra.envs.click_logs.synthetic_click_log` at that size (groups of items in progressions,
on a ring of related groups, group popularity ∝ 1/√rank), the n-gram MDP built on it, item features
from the log's latent structure with noise, and the Tutorials domain's depth rewards.

Two choices differ from the 1,500-item domains, both for scale: every clicked item is kept (the
paper's 100-click filter keeps only a catalogue's head: a power law leaves most items with a few
clicks), and the features come from the structure rather than an SVD of the (K, K) transition
matrix, which at 10^7 items costs more than the MDP. The features are not derived from the rewards,
but one of them is the item's depth, which the rewards rank: like a catalogue's metadata (a
tutorial's level), they describe what makes an item worth recommending.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np
import pandas as pd

from sb3_pgra.envs.click_logs import synthetic_click_log, synthetic_item_structure
from sb3_pgra.envs.click_model import PAPER_MAX_REWARD, PAPER_REWARD_FRACTION, ClickModel, build_click_model, ranked_rewards
from sb3_pgra.envs.recommender import NGramRecommenderEnv

CATALOGUE_ITEMS = 10**6
CLICKS_PER_ITEM = 10  # the log's size: 10^7 clicks for 10^6 items
# The Tutorials domain's session dynamics (click_logs.DOMAINS), groups of 20 items
SESSION_LENGTH, P_FORWARD, P_REPEAT, P_RELATED = 12.0, 0.65, 0.05, 0.2
# Groups within this many places of each other on the ring share part of their feature direction
RELATED_WINDOW = 4


def synthetic_item_features(
    n_items: int, n_groups: int | None = None, dim: int = 16, noise: float = 0.05, seed: int = 0
) -> pd.DataFrame:
    """
    Item features of a :func:`~sb3_pgra.envs.click_logs.synthetic_click_log`'s latent structure
    (same ``n_items``, ``n_groups`` and ``seed``), with noise: a direction per group, the mean of
    ``RELATED_WINDOW`` random normal vectors of consecutive places on the ring of groups (so related
    groups, neighbours on the ring, point alike), and the item's depth in its progression in [-1, 1];
    then Gaussian noise of std ``noise`` on every entry, and each dimension scaled to [-1, 1].

    :param n_items: Items of the log
    :param n_groups: Its progressions (default: one per 20 items)
    :param dim: Feature dimension (at least 2: the group's direction and the depth)
    :param noise: Std of the noise, relative to the unit-length group direction
    :param seed: The log's seed (the features draw from a stream of their own)
    :return: ``(n_items, dim)`` float32, indexed by raw item id, sorted
    """
    if dim < 2:
        raise ValueError(f"dim must be at least 2 (the group's direction and the depth), got {dim}.")
    structure = synthetic_item_structure(n_items, n_groups, seed)
    group, depth = structure["group"].to_numpy(), structure["depth"].to_numpy()
    n_groups = int(group.max()) + 1
    rng = np.random.default_rng([seed, 2])
    places = rng.standard_normal((n_groups, dim - 1), dtype=np.float32)
    directions = sum(np.roll(places, -shift, axis=0) for shift in range(RELATED_WINDOW))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    deepest = np.maximum(np.bincount(group, minlength=n_groups) - 1, 1)
    features = np.empty((n_items, dim), dtype=np.float32)
    features[:, :-1] = directions[group]
    features[:, -1] = 2.0 * depth / deepest[group] - 1.0
    features += noise * rng.standard_normal(features.shape, dtype=np.float32)
    features /= np.maximum(np.abs(features).max(axis=0), 1e-12)
    return pd.DataFrame(features, index=structure.index)


def catalogue_click_model(
    n_items: int = CATALOGUE_ITEMS,
    clicks_per_item: float = CLICKS_PER_ITEM,
    n: int = 3,
    feature_dim: int = 16,
    feature_noise: float = 0.05,
    seed: int = 0,
) -> ClickModel:
    """
    The catalogue's :class:`~sb3_pgra.envs.click_model.ClickModel`, shared by all envs built on it
    (the log itself is not kept). The last one built stays cached in the process: at 10^7 items
    one takes gigabytes, so a second size replaces it.

    :param n_items: Items of the catalogue
    :param clicks_per_item: The log's clicks per item, on average (sessions of 12 clicks on average)
    :param n: n-gram order
    :param feature_dim: Dimension of the item features (:func:`synthetic_item_features`)
    :param feature_noise: Their noise
    :param seed: Seed of the log, the features and the rewards
    :return: The model
    """
    settings = (int(n_items), float(clicks_per_item), int(n), int(feature_dim), float(feature_noise), int(seed))
    return _catalogue_click_model(*settings)  # one cache entry however the arguments were passed


@lru_cache(maxsize=1)
def _catalogue_click_model(
    n_items: int, clicks_per_item: float, n: int, feature_dim: int, feature_noise: float, seed: int
) -> ClickModel:
    n_sessions = max(1, round(n_items * clicks_per_item / SESSION_LENGTH))
    log = synthetic_click_log(
        n_items, n_sessions, None, SESSION_LENGTH, p_forward=P_FORWARD, p_repeat=P_REPEAT, p_related=P_RELATED, seed=seed
    ).astype(np.int32)  # half the log's memory while the model is built: 1.2 GB at 10^8 clicks
    structure = synthetic_item_structure(n_items, None, seed)
    # The Tutorials domain's rule: the 5% of items deepest in their progression, in proportion to depth.
    depth = structure["depth"].to_numpy()
    rewards = pd.Series(ranked_rewards(depth, PAPER_REWARD_FRACTION, PAPER_MAX_REWARD), index=structure.index)
    clicked = rewards.index.isin(log["item"].unique())  # the log must name every rewarded id
    return build_click_model(
        log,
        order_col="position",
        n=n,
        min_clicks=1,
        min_context_count=10,  # as the synthetic domains: a context seen less often backs off
        features=synthetic_item_features(n_items, None, feature_dim, feature_noise, seed),
        rewards=rewards[clicked],
    )


def make_catalogue_recommender(
    n_items: int = CATALOGUE_ITEMS,
    clicks_per_item: float = CLICKS_PER_ITEM,
    n: int = 3,
    feature_dim: int = 16,
    feature_noise: float = 0.05,
    seed: int = 0,
    **env_kwargs: Any,
) -> NGramRecommenderEnv:
    """
    Entry point of ``sb3_pgra/Catalogue-v0``: an :class:`~sb3_pgra.envs.recommender.NGramRecommenderEnv`
    with Shani et al.'s boost (the paper's user) on :func:`catalogue_click_model`'s model. Rows of
    PG-RA's table from the items' features: ``VecActionEmbedding(..., action_features="action_features")``.

    :param n_items: Items of the catalogue
    :param clicks_per_item: The log's clicks per item, on average
    :param n: n-gram order
    :param feature_dim: Dimension of the item features
    :param feature_noise: Their noise
    :param seed: Seed of the log, the features and the rewards
    :param env_kwargs: Passed to :class:`~sb3_pgra.envs.recommender.NGramRecommenderEnv`
    """
    model = catalogue_click_model(n_items, clicks_per_item, n, feature_dim, feature_noise, seed)
    return NGramRecommenderEnv(model, **env_kwargs)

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
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pandas as pd
from gymnasium import spaces

from sb3_pgra.envs.click_model import (
    PAPER_MAX_REWARD,
    PAPER_MIN_CLICKS,
    PAPER_REWARD_FRACTION,
    REWARD_RULES,
    ClickModel,
    build_click_model,
    ranked_rewards,
    sparse_rewards,
    transition_matrix,
    transition_svd_features,
)
from sb3_pgra.envs.ngrams import NGramModel

# The env's module before the split: its parts stay importable from here (pickles, user code).
__all__ = [
    "PAPER_GAMMA",
    "PAPER_MAX_REWARD",
    "PAPER_MIN_CLICKS",
    "PAPER_REWARD_FRACTION",
    "REWARD_RULES",
    "ClickModel",
    "NGramModel",
    "NGramRecommenderEnv",
    "build_click_model",
    "ranked_rewards",
    "sparse_rewards",
    "transition_matrix",
    "transition_svd_features",
]

PAPER_GAMMA = 0.9  # Chandak et al. (2019), appendix: γ of the recommender domains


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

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

from sb3_pgra.envs.actions import check_discrete_action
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
from sb3_pgra.envs.responses import (
    RANDOM_FOLLOW_RATE,
    BoostResponse,
    ChoiceResponse,
    ResponseModel,
    make_response,
)

# The env's module before the split: its parts stay importable from here (pickles, user code).
__all__ = [
    "PAPER_GAMMA",
    "PAPER_MAX_REWARD",
    "PAPER_MIN_CLICKS",
    "PAPER_REWARD_FRACTION",
    "REWARD_RULES",
    "BoostResponse",
    "ChoiceResponse",
    "ClickModel",
    "NGramModel",
    "NGramRecommenderEnv",
    "ResponseModel",
    "build_click_model",
    "ranked_rewards",
    "sparse_rewards",
    "transition_matrix",
    "transition_svd_features",
]

PAPER_GAMMA = 0.9  # Chandak et al. (2019), appendix: γ of the recommender domains
# What a step pays: the reward of the item clicked next (the paper's), or 1 for a followed recommendation (RecoGym's click).
REWARDS = ("item", "followed")


class NGramRecommenderEnv(gym.Env):
    """
    A recommender MDP on an n-gram user model (Shani et al., 2005; Chandak et al., 2019).

    State: the feature vectors of the last n-1 clicked items, oldest first, concatenated (zeros
    for the start padding of a fresh session). Action ``a``: recommend item ``a``. Each episode
    starts at a session's start (context all "start").

    Response to a recommendation (``response``, :mod:`sb3_pgra.envs.responses`): in context c,
    recommending r makes the user click r with probability ``p(c, r)``. Otherwise the user ignores
    it and moves on by the log's statistics without r: next event x ≠ r (an item or the end of the
    session) with probability ``(1 - p)·P̂(x|c) / (1 - P̂(r|c))``. The default is Shani et al.'s
    (2005) boost, the paper's domains: ``p = min(1, ε + α·P̂(r|c))`` (``α = acceptance_boost`` ≥ 1,
    so a recommendation never makes an item less likely; ``ε = acceptance_floor`` lets a user
    follow a recommendation the log never saw in this context, which is how an agent can steer
    users to new contexts). Only the items the log saw after this very context are worth
    recommending there, so the value of an item does not carry over to similar items.
    :class:`~sb3_pgra.envs.responses.ChoiceResponse` is a choice-model user who takes
    recommendations close to the context's interest in feature space, plus a per-item bias of
    std σ: smooth in the features at σ = 0 (PG-RA's premise), item-specific as σ grows.

    Reward (``reward``): ``"item"``, the reward of the item the user clicks next (recommended or
    not; the paper's); ``"followed"``, 1 when the user clicks the recommended item and 0 otherwise,
    the item rewards unused (RecoGym's reward, a click on the recommendation; Rohde et al., 2018).
    Either way 0 when the session ends. The episode terminates at the end-of-session event and is truncated after
    ``max_steps`` clicks. The paper used γ = 0.9 (``gamma``); SB3 takes γ from the algorithm, so
    pass ``gamma=NGramRecommenderEnv.gamma`` to it.

    With ``echo_recommendation`` the observation is a Dict: ``"context"``, the state above, and
    ``"recommended"``, the id of the last recommended item (``K`` before the first), as many
    recommender simulators echo the slate back. That echo is a function of the action alone: ĝ
    can read the action off it, any table then meets the supervised loss, and no similarity is
    learned. :class:`~sb3_pgra.ActionRepresentationCallback` warns about such a part
    (:func:`~sb3_pgra.diagnostics.action_echo`); the remedy is ``g_inputs=["context"]`` on
    :class:`~sb3_pgra.VecActionEmbedding`.

    :param model: Built by :func:`build_click_model` (or use :meth:`from_log`)
    :param acceptance_boost: α, the factor on P̂(r|c) of a recommended item (the boost only)
    :param acceptance_floor: ε, the chance a user follows any recommendation (the boost only)
    :param max_steps: Session-length limit (clicks per episode)
    :param response: How the user responds to a recommendation: ``None`` for the boost of
        ``acceptance_boost`` and ``acceptance_floor``, or a
        :class:`~sb3_pgra.envs.responses.ResponseModel` built on this ``model`` (e.g.
        ``ChoiceResponse.calibrate(model, item_bias_std=1.0)``)
    :param echo_recommendation: Observe the last recommended item's id beside the context (a Dict
        observation; see above)
    :param reward: ``"item"`` or ``"followed"`` (see above)
    """

    # gymnasium annotates Env.metadata as an instance variable, though it is a class attribute (ruff's RUF012 wants ClassVar).
    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}  # type: ignore[misc]
    gamma: ClassVar[float] = PAPER_GAMMA
    # A recommendation the user ignored leaves s' as if it had not been made: only the followed
    # ones reveal their action, so ActionRepresentationCallback trains on those ("auto" filter).
    informative_transition_key: ClassVar[str] = "accepted"

    def __init__(
        self,
        model: ClickModel,
        acceptance_boost: float = 3.0,
        acceptance_floor: float = RANDOM_FOLLOW_RATE,
        max_steps: int = 50,
        response: ResponseModel | None = None,
        echo_recommendation: bool = False,
        reward: str = "item",
    ):
        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}.")
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {reward!r}.")
        self.model = model
        self.reward = reward
        self.acceptance_boost = float(acceptance_boost)
        self.acceptance_floor = float(acceptance_floor)
        boost = BoostResponse(self.acceptance_boost, self.acceptance_floor)  # checks them, whichever model is used
        self.response: ResponseModel = boost if response is None else response
        self.max_steps = int(max_steps)
        n_items = model.features.shape[0]
        if isinstance(self.response, ChoiceResponse):
            covered = (self.response.features.shape[0], self.response.interests.shape[0])
            if covered != (n_items, len(model.ngram.indptr) - 1):
                raise ValueError(
                    f"The choice model covers {covered[0]} items and {covered[1]} n-gram rows, but the click model has "
                    f"{n_items} and {len(model.ngram.indptr) - 1}: calibrate it on this model "
                    "(ChoiceResponse.calibrate(model, ...))."
                )
        context = model.ngram.n - 1
        low = np.minimum(model.features.min(axis=0), 0.0)  # the start token's features are zeros
        high = np.maximum(model.features.max(axis=0), 0.0)
        self.action_space = spaces.Discrete(n_items)
        self.echo_recommendation = bool(echo_recommendation)
        state = spaces.Box(np.tile(low, context), np.tile(high, context), dtype=np.float32)
        echoed = {"context": state, "recommended": spaces.Discrete(n_items + 1)}  # n_items: none yet
        self.observation_space: spaces.Box | spaces.Dict = spaces.Dict(echoed) if self.echo_recommendation else state
        self._context = [n_items] * context
        self._row = model.ngram.row(self._context)
        self._recommended = n_items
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
        acceptance_floor: float = RANDOM_FOLLOW_RATE,
        max_steps: int = 50,
        response: str | ResponseModel = "boost",
        response_kwargs: dict[str, Any] | None = None,
        echo_recommendation: bool = False,
        reward: str = "item",
        **model_kwargs: Any,
    ) -> NGramRecommenderEnv:
        """
        Build the env from a click log: :func:`build_click_model`, which documents the log's
        arguments and ``model_kwargs`` (``min_clicks``, ``features``, ``rewards``...), then the env.

        :param acceptance_boost: α (see the class; the boost only, ignored otherwise)
        :param acceptance_floor: ε (see the class; the boost only, ignored otherwise)
        :param max_steps: Session-length limit
        :param response: ``"boost"`` (Shani et al.'s, the default), ``"choice"`` (a
            :class:`~sb3_pgra.envs.responses.ChoiceResponse` calibrated on the log, over the
            model's item features) or a response model
        :param response_kwargs: For ``"choice"``: :meth:`ChoiceResponse.calibrate`'s
            ``item_bias_std`` (σ), ``random_rate``, ``likely_rate``, ``bias_scope``, ``n_contexts``,
            ``repeats`` and ``seed`` (default: the model's ``seed``)
        :param echo_recommendation: Observe the last recommended item too (see the class)
        :param reward: ``"item"`` (the clicked item's reward) or ``"followed"`` (1 per followed recommendation; see the class)
        :return: The env; build more like it (for a VecEnv) from its :attr:`env_kwargs`
        """
        if response_kwargs and response != "choice":
            raise ValueError(
                f"response_kwargs {sorted(response_kwargs)} calibrate a choice model: pass response='choice' with them "
                "(a response model instance comes calibrated already)."
            )
        model = build_click_model(log, session_col, item_col, order_col, n, **model_kwargs)
        settings = {"seed": int(model_kwargs.get("seed", 0)), **(response_kwargs or {})}
        chosen = None if response == "boost" else make_response(model, response, **settings)
        return cls(model, acceptance_boost, acceptance_floor, max_steps, chosen, echo_recommendation, reward)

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
            "response": self.response,
            "echo_recommendation": self.echo_recommendation,
            "reward": self.reward,
        }

    @property
    def click_rewards(self) -> np.ndarray:
        """``(K,)`` what a click on each item pays: the model's rewards under ``reward="item"``, zeros under ``"followed"``"""
        return self.model.rewards if self.reward == "item" else np.zeros_like(self.model.rewards)

    @property
    def follow_reward(self) -> float:
        """What following a recommendation pays on top of the click: 1 under ``reward="followed"``, else 0"""
        return 1.0 if self.reward == "followed" else 0.0

    @property
    def context(self) -> tuple[int, ...]:
        """The last n-1 tokens, oldest first (the start token pads a fresh session): what the user model conditions on"""
        return tuple(self._context)

    @property
    def episode_step(self) -> int:
        """Clicks already done in this episode: the step a horizon plan (``plan_recommender``) acts at"""
        return self._steps

    @property
    def item_ids(self) -> np.ndarray:
        """Raw item id of every action id."""
        return self.model.item_ids

    @property
    def action_features(self) -> np.ndarray:
        """The items' feature descriptors, one row per action: a-priori action features (Dulac-Arnold et al.)."""
        return self.model.features

    def logged_transitions(self, max_transitions: int | None = None, seed: int = 0):
        """
        The click log as (s, a, s') transitions of this env: :meth:`ClickModel.logged_transitions`.
        With ``echo_recommendation``, every logged click counts as a followed recommendation: s
        echoes the click before it (``K`` at a session's start), s' the click itself.
        """
        if not self.echo_recommendation:
            return self.model.logged_transitions(max_transitions, seed)
        from sb3_pgra.transitions import Transitions  # the envs do not depend on torch otherwise

        windows = self.model.logged_windows(max_transitions, seed)
        obs = {"context": self.model.observations(windows[:, :-1]), "recommended": windows[:, -2]}
        next_obs = {"context": self.model.observations(windows[:, 1:]), "recommended": windows[:, -1]}
        return Transitions(obs, windows[:, -1], next_obs)

    def action_of(self, raw_id: Any) -> int:
        """:return: The action id of a raw item id (``KeyError`` if it was dropped or never in the log)."""
        # The model's one index, not a dict per env: a dict of 10^7 ids costs about 1 GB in every sub-env.
        try:
            return int(self.model.item_index.get_loc(raw_id))
        except (TypeError, pd.errors.InvalidIndexError):  # an unhashable id (a list) cannot name an item
            raise KeyError(raw_id) from None

    def next_event_distribution(self) -> np.ndarray:
        """:return: P̂(· | current context) from the log, ``(K + 1,)``, the end of the session last."""
        return self.model.ngram.distribution(self._context)

    def most_likely_next_item(self) -> int:
        """
        :return: The item the log makes most likely next in the current context (its mode, read off
            the click log alone: no reward, no response model); a DAgger expert for
            :class:`~sb3_pgra.BehaviourCloningCallback` (``expert="most_likely_next_item"``)
        """
        return int(np.argmax(self.next_event_distribution()[:-1]))  # the end of the session last

    def acceptance_probability(self, action: int) -> float:
        """:return: The chance that the user clicks ``action`` if it is recommended now."""
        return self.response.acceptance(self.model.ngram, self._row, int(action))

    def acceptance_probabilities(self) -> np.ndarray:
        """:return: ``(K,)`` the chance that the user clicks each item if it is recommended now."""
        return self.response.acceptance_table(self.model.ngram, np.array([self._row]))[0]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._context = [self.model.ngram.end] * (self.model.ngram.n - 1)
        self._row = self.model.ngram.row(self._context)
        self._recommended = self.model.ngram.end
        self._steps = 0
        return self._observation(), {}

    def step(self, action: int):
        check_discrete_action(action, self.action_space)
        action = int(action)
        self._recommended = action
        accepted = self.np_random.random() < self.acceptance_probability(action)
        clicked = action if accepted else self.model.ngram.sample_excluding(self._row, action, self.np_random.random())
        info = {"accepted": accepted, "clicked": clicked}
        if clicked == self.model.ngram.end:
            info["clicked"] = -1
            return self._observation(), 0.0, True, False, info
        self._context = [*self._context[1:], clicked]
        self._row = self.model.ngram.row(self._context)
        self._steps += 1
        reward = float(self.model.rewards[clicked]) if self.reward == "item" else float(accepted)
        return self._observation(), reward, False, self._steps >= self.max_steps, info

    def _observation(self) -> np.ndarray | dict[str, Any]:
        state = self.model.observations(self._context)
        return {"context": state, "recommended": self._recommended} if self.echo_recommendation else state

"""
The planning optimum of :class:`~sb3_pgra.envs.recommender.NGramRecommenderEnv`: exact dynamic
programming on the env's known user model, the best any learner could do on it.

The env's dynamics, in context c (the last n-1 tokens) with P(x|c) the n-gram row of c: recommending
item r is followed with probability ``p_r`` of the env's response model (the boost's
``min(1, ε + α·P(r|c))``, or a choice model's); otherwise the next event is ``x ≠ r`` with
probability ``P(x|c) / (1 - P(r|c))``. Clicking item x pays ``R(x)`` and moves to
the context ``c[1:] + [x]``; the end event pays 0 and terminates. With
``G(c, x) = R(x) + γ·V(c[1:] + [x])`` (0 for the end) and ``B(c) = Σ_x P(x|c)·G(c, x)``::

    Q(c, r) = p_r·G(c, r) + (1 - p_r)·(B(c) - P(r|c)·G(c, r)) / (1 - P(r|c)) + p_r·F

where F pays a followed recommendation (the env's ``follow_reward``: 1 under
``reward="followed"``, where R is 0, else 0).

States, for n ≤ 3: every seen 2-item context (one with its own order-2 row) is a state; an unseen
one backs off to a row of its last token alone, and its next contexts depend on that token alone,
so all unseen contexts ending in token t share one "back-off" state (for n = 2 these K + 1 are all
the states).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import cast

import gymnasium as gym
import numpy as np

from sb3_pgra.envs.ngrams import NGramModel, _ranges
from sb3_pgra.envs.recommender import NGramRecommenderEnv
from sb3_pgra.envs.responses import ResponseModel, context_rows, next_item_probabilities

MAX_PLANNING_ORDER = 3
VALUE_TOLERANCE = 1e-8  # value iteration stops once no value changes by this much ...
MAX_VALUE_ITERATIONS = 10_000  # ... or after this many sweeps
CHUNK_STATES = 2048  # states per dense block of Q: a (2048, K) float64 array, ~30 MB for K ≈ 1800
# The dense acceptance of every (state, item) is kept: n_states × K × 16 bytes, about 216 MB for the
# SoftwareTools domain (7,335 states × 1,843 items), 8 more where a followed recommendation pays; a
# sweep then reads it once.


@dataclass(frozen=True)
class PlanningResult:
    """
    An optimal policy and its values, from :func:`plan_recommender`.

    :param values: ``(n_states,)`` optimal value of every state (for a horizon plan: with the whole
        horizon still to go)
    :param policy: Greedy action of every state: ``(n_states,)`` for an infinite-horizon plan,
        ``(horizon, n_states)`` for a horizon plan, row ``t`` once ``t`` clicks are done
    :param seen_keys: Sorted keys ``c2 + c1·(K+1)`` of the seen contexts ``(c1, c2)``: state ``i``
        is the i-th of them, state ``len(seen_keys) + t`` the back-off state of the unseen
        contexts ending in token ``t`` (``seen_keys`` is empty for n = 2)
    :param n: n-gram order of the planned model
    :param n_items: K, the number of items (token K is the start padding)
    :param gamma: Discount
    :param horizon: Clicks planned for (``None``: infinite horizon)
    :param iterations: Bellman sweeps done (``horizon`` for a horizon plan)
    """

    values: np.ndarray
    policy: np.ndarray
    seen_keys: np.ndarray
    n: int
    n_items: int
    gamma: float
    horizon: int | None
    iterations: int

    @property
    def n_states(self) -> int:
        return len(self.values)

    def state(self, context: list[int]) -> int:
        """
        :param context: The last n-1 tokens, oldest first (as the env's ``_context``)
        :return: The state index of ``context``
        """
        if len(context) != self.n - 1:
            raise ValueError(f"A context of this n={self.n} model has {self.n - 1} tokens, got {len(context)}.")
        last = int(context[-1])
        if self.n == 3:
            key = last + int(context[-2]) * (self.n_items + 1)
            index = int(np.searchsorted(self.seen_keys, key))
            if index < len(self.seen_keys) and self.seen_keys[index] == key:
                return index
        return len(self.seen_keys) + last

    @property
    def start_state(self) -> int:
        """The state at reset: the all-start context."""
        return self.state([self.n_items] * (self.n - 1))

    @property
    def start_value(self) -> float:
        """The optimal expected (discounted) return from reset."""
        return float(self.values[self.start_state])

    def action(self, context: list[int], step: int = 0) -> int:
        """
        :param context: The last n-1 tokens, oldest first
        :param step: Clicks already done in the episode (only horizon plans depend on it)
        :return: The optimal action
        """
        if self.horizon is None:
            return int(self.policy[self.state(context)])
        if not 0 <= step < self.horizon:
            raise ValueError(f"This plan covers steps 0 .. {self.horizon - 1}, got step {step}.")
        return int(self.policy[step, self.state(context)])


class PlannedPolicy:
    """
    Acts by a plan in the env: ``action = PlannedPolicy(plan)(env)``, from the env's current context
    and click count.

    :param plan: From :func:`plan_recommender` on the same model
    """

    def __init__(self, plan: PlanningResult):
        self.plan = plan

    def __call__(self, env: gym.Env) -> int:
        env = cast(NGramRecommenderEnv, env.unwrapped)  # the plan's env (or one with its context and episode_step)
        return self.plan.action(list(env.context), env.episode_step)


def plan_recommender(
    env: gym.Env,
    gamma: float = 0.9,
    horizon: int | None = None,
    tolerance: float = VALUE_TOLERANCE,
    max_iterations: int = MAX_VALUE_ITERATIONS,
) -> PlanningResult:
    """
    Optimal values and policy of the env's known user model, by dynamic programming.

    With ``horizon=None``: value iteration for the infinite-horizon discounted problem (the env's
    ``max_steps`` truncation ignored) until no value changes by ``tolerance`` or more. With
    ``horizon=H``: backward induction over H clicks, a time-dependent policy; with
    ``H = env.max_steps`` and ``gamma=1`` the start value is the best expected episode return.

    :param env: The env (wrappers are looked through); only its model and response model matter
    :param gamma: Discount; below 1 for an infinite horizon, up to 1 for a horizon plan
    :param horizon: Clicks to plan for, or ``None`` for an infinite horizon
    :param tolerance: Stopping threshold on the largest value change of a sweep
    :param max_iterations: Sweeps at most (infinite horizon); a warning if they do not converge
    """
    recommender, model = _checked_model(env, gamma, horizon, max_iterations)
    return _solve(model, recommender, gamma, None if horizon is None else int(horizon), tolerance, max_iterations)


def _checked_model(
    env: gym.Env, gamma: float, horizon: int | None, max_iterations: int
) -> tuple[NGramRecommenderEnv, _StateModel]:
    """:return: The recommender under ``env`` and its reduced MDP, once :func:`plan_recommender`'s arguments are checked"""
    env = env.unwrapped
    if not isinstance(env, NGramRecommenderEnv):
        raise TypeError(f"plan_recommender needs an NGramRecommenderEnv, got {type(env).__name__}.")
    ngram = env.model.ngram
    if ngram.n > MAX_PLANNING_ORDER:
        raise ValueError(
            f"plan_recommender supports n <= {MAX_PLANNING_ORDER}, got n={ngram.n}: for larger n an unseen context's "
            f"next contexts depend on its last n-2 tokens, not just the last one, so the states do not reduce to the "
            f"seen contexts plus one back-off state per token (up to (K+1)^{ngram.n - 2} back-off states)."
        )
    if horizon is None:
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"An infinite-horizon plan needs 0 <= gamma < 1, got {gamma}; or pass a horizon.")
    else:
        if int(horizon) < 1:
            raise ValueError(f"horizon must be at least 1 (or None), got {horizon}.")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}.")
    if horizon is None and int(max_iterations) < 1:
        raise ValueError(f"max_iterations must be at least 1, got {max_iterations}.")
    return env, _StateModel.build(ngram, env.response, keep_acceptance=env.follow_reward != 0)


def _solve(
    model: _StateModel, env: NGramRecommenderEnv, gamma: float, horizon: int | None, tolerance: float, max_iterations: int
) -> PlanningResult:
    """:func:`plan_recommender` on the reduced MDP already built for ``env``'s model and response."""
    ngram = env.model.ngram
    rewards, follow = np.asarray(env.click_rewards, dtype=np.float64), env.follow_reward
    values = np.zeros(model.n_states)
    if horizon is not None:
        policy = np.empty((horizon, model.n_states), dtype=np.int32)
        for steps_left in range(1, horizon + 1):
            values, policy[horizon - steps_left] = model.sweep(values, rewards, gamma, follow)
        iterations = horizon
    else:
        iterations, change = 0, np.inf
        while change >= tolerance and iterations < max_iterations:
            new_values, policy = model.sweep(values, rewards, gamma, follow)
            change = float(np.max(np.abs(new_values - values)))
            values, iterations = new_values, iterations + 1
        if change >= tolerance:
            warnings.warn(
                f"Value iteration did not converge in {max_iterations} sweeps (last change {change:.3g} >= {tolerance}).",
                stacklevel=2,
            )
    values.setflags(write=False)
    policy.setflags(write=False)
    return PlanningResult(values, policy, model.seen_keys, ngram.n, ngram.n_items, float(gamma), horizon, iterations)


def planned_action_values(
    env: gym.Env, contexts: list[list[int]], gamma: float = 0.9, tolerance: float = VALUE_TOLERANCE
) -> np.ndarray:
    """
    The long-run value of every recommendation: ``Q*(c, r)``, recommending r in context c and acting
    optimally afterwards, under the env's known user model (the infinite-horizon discounted plan of
    :func:`plan_recommender`).

    :param env: The env (wrappers are looked through)
    :param contexts: Contexts, each the last n-1 tokens oldest first (token K: the start padding)
    :param gamma: Discount, below 1
    :param tolerance: Value iteration's stopping threshold (:func:`plan_recommender`)
    :return: ``(len(contexts), K)`` action values
    """
    recommender, model, states, gains, mean_gains = _planned_gains(env, contexts, gamma, tolerance)
    return model.action_values(states, gains, mean_gains, recommender.follow_reward)


@dataclass(frozen=True)
class OutcomeValues:
    """
    :func:`planned_action_values` split by the user's response to each recommendation:
    ``Q*(c, r) = acceptance·followed + (1 - acceptance)·ignored``.

    :param followed: ``(n, K)`` the value if r is followed: its reward, any reward of a followed
        recommendation, and γ·V* of the context that ends with r
    :param ignored: ``(n, K)`` the value if r is ignored: the organic click's expected reward and
        γ·V* after it, the log's next click given that it is not r (0 where the log's next click is
        always r: the user must follow then)
    :param acceptance: ``(n, K)`` the chance that r is followed
    """

    followed: np.ndarray
    ignored: np.ndarray
    acceptance: np.ndarray


def planned_outcome_values(
    env: gym.Env, contexts: list[list[int]], gamma: float = 0.9, tolerance: float = VALUE_TOLERANCE
) -> OutcomeValues:
    """
    What a recommendation is worth in each of the user's two responses, under the env's known user
    model: a sample of one is what a learner's single step sees (with the optimal continuation), and
    their mean under the acceptance is :func:`planned_action_values`.

    :param env: The env (wrappers are looked through)
    :param contexts: Contexts, each the last n-1 tokens oldest first (token K: the start padding)
    :param gamma: Discount, below 1
    :param tolerance: Value iteration's stopping threshold (:func:`plan_recommender`)
    """
    recommender, model, states, gains, mean_gains = _planned_gains(env, contexts, gamma, tolerance)
    ngram = recommender.model.ngram
    rows = context_rows(ngram, [list(context) for context in contexts])
    acceptance = recommender.response.acceptance_table(ngram, rows)
    likely = next_item_probabilities(ngram, rows)
    gain = gains[model.last_tokens[states]]
    organic = np.divide(mean_gains[states, None] - likely * gain, 1.0 - likely, out=np.zeros_like(gain), where=likely < 1.0)
    return OutcomeValues(gain + recommender.follow_reward, organic, acceptance)


def _planned_gains(
    env: gym.Env, contexts: list[list[int]], gamma: float, tolerance: float
) -> tuple[NGramRecommenderEnv, _StateModel, np.ndarray, np.ndarray, np.ndarray]:
    """:return: The recommender, its reduced MDP, the contexts' states and the plan's G and B (:meth:`_StateModel.gains`)"""
    recommender, model = _checked_model(env, gamma, None, MAX_VALUE_ITERATIONS)
    plan = _solve(model, recommender, gamma, None, tolerance, MAX_VALUE_ITERATIONS)
    states = np.array([plan.state(list(context)) for context in contexts], dtype=np.int64)
    rewards = np.asarray(recommender.click_rewards, dtype=np.float64)
    return recommender, model, states, *model.gains(plan.values, rewards, gamma)


@dataclass(frozen=True)
class _StateModel:
    """
    The reduced MDP. P(·|s) is kept sparse, as the rows' (state, item, P) entries in state order, for
    the mean gain B(s); the response's weights of every (state, item) are dense.

    :param seen_keys: Keys of the seen contexts, states ``0 .. len-1``
    :param last_tokens: ``(n_states,)`` the last token of every state
    :param next_states: ``(K + 1, K)``: the state after a click on item x from a state ending in t
    :param entry_states: State of every entry (items only: the end's G is 0)
    :param entry_items: Item of every entry
    :param entry_probabilities: P(item | state) of every entry
    :param gain_weights: ``(n_states, K)`` ``p - w·P`` (see :meth:`sweep`)
    :param mean_weights: ``(n_states, K)`` ``w = (1-p)/(1-P)``, 0 where P = 1
    :param acceptance: ``(n_states, K)`` p, kept where a followed recommendation pays; else ``None``
    """

    seen_keys: np.ndarray
    last_tokens: np.ndarray
    next_states: np.ndarray
    entry_states: np.ndarray
    entry_items: np.ndarray
    entry_probabilities: np.ndarray
    gain_weights: np.ndarray
    mean_weights: np.ndarray
    acceptance: np.ndarray | None = None

    @property
    def n_states(self) -> int:
        return len(self.last_tokens)

    @classmethod
    def build(cls, ngram: NGramModel, response: ResponseModel, keep_acceptance: bool = False) -> _StateModel:
        n_items, base = ngram.n_items, ngram.n_items + 1
        seen_keys = ngram.context_keys[2] if ngram.n == 3 else np.zeros(0, dtype=np.int64)
        n_seen = len(seen_keys)
        # An unseen context ending in t backs off to the order-1 row of t, or to the unigram row.
        tokens = np.arange(base)
        order_1 = ngram.context_keys[1]
        index = np.minimum(np.searchsorted(order_1, tokens), max(len(order_1) - 1, 0))
        found = order_1[index] == tokens if len(order_1) else np.zeros(base, dtype=bool)
        backoff_rows = np.where(found, ngram.row_starts[1] + index, ngram.row_starts[0])
        rows = np.r_[ngram.row_starts[2] + np.arange(n_seen), backoff_rows] if n_seen else backoff_rows
        lengths = ngram.indptr[rows + 1] - ngram.indptr[rows]
        positions = _ranges(ngram.indptr[rows], lengths)
        states = np.repeat(np.arange(len(rows)), lengths)
        probabilities = ngram.counts[positions] / np.repeat(ngram.cum_counts[ngram.indptr[rows + 1] - 1], lengths)
        items = ngram.next_tokens[positions]
        is_item = items < n_items
        gain_weights = np.empty((len(rows), n_items))
        mean_weights = np.empty((len(rows), n_items))
        acceptance = np.empty((len(rows), n_items)) if keep_acceptance else None
        for lo in range(0, len(rows), CHUNK_STATES):
            block = rows[lo : lo + CHUNK_STATES]
            likely = next_item_probabilities(ngram, block)
            accept = response.acceptance_table(ngram, block)
            ignored = np.divide(1.0 - accept, 1.0 - likely, out=np.zeros_like(accept), where=likely < 1.0)
            mean_weights[lo : lo + len(block)] = ignored
            gain_weights[lo : lo + len(block)] = accept - ignored * likely
            if acceptance is not None:
                acceptance[lo : lo + len(block)] = accept
        next_states = np.broadcast_to(n_seen + np.arange(n_items, dtype=np.int64), (base, n_items)).copy()
        first, second = seen_keys // base, seen_keys % base
        is_next = second < n_items  # only (start, start) ends in the start token, and no click leads to it
        next_states[first[is_next], second[is_next]] = np.flatnonzero(is_next)
        return cls(
            seen_keys=seen_keys,
            last_tokens=np.r_[second, tokens],
            next_states=next_states,
            entry_states=states[is_item],
            entry_items=items[is_item],
            entry_probabilities=probabilities[is_item],
            gain_weights=gain_weights,
            mean_weights=mean_weights,
            acceptance=acceptance,
        )

    def sweep(
        self, next_values: np.ndarray, rewards: np.ndarray, gamma: float, follow: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        One Bellman sweep: ``Q(s, r) = p·G + (1-p)·(B - P·G)/(1-P) + p·F = (p - w·P)·G + w·B + p·F``
        with ``w = (1-p)/(1-P)`` (0 where P = 1, where the response must follow: p = 1).

        :param next_values: Values of the next states
        :param follow: F, the reward of a followed recommendation
        :return: ``max_r Q(s, r)`` and its argmax for every state
        """
        values = np.empty(self.n_states)
        policy = np.empty(self.n_states, dtype=np.int32)
        gains, mean_gains = self.gains(next_values, rewards, gamma)
        for lo in range(0, self.n_states, CHUNK_STATES):
            q = self.action_values(slice(lo, lo + CHUNK_STATES), gains, mean_gains, follow)  # a slice: views, not copies
            best = q.argmax(axis=1)
            policy[lo : lo + len(q)] = best
            values[lo : lo + len(q)] = q[np.arange(len(q)), best]
        return values, policy

    def gains(self, next_values: np.ndarray, rewards: np.ndarray, gamma: float) -> tuple[np.ndarray, np.ndarray]:
        """
        :return: ``G``, the ``(K + 1, K)`` gain of a click on item x after last token t
            (``R(x) + γ·V(next state)``: it depends on the state only through t), and ``B(s)``,
            every state's mean gain under the log
        """
        gains = rewards + gamma * next_values[self.next_states]
        entry_gains = gains[self.last_tokens[self.entry_states], self.entry_items]
        mean_gains = np.bincount(self.entry_states, self.entry_probabilities * entry_gains, minlength=self.n_states)
        return gains, mean_gains

    def action_values(
        self, states: np.ndarray | slice, gains: np.ndarray, mean_gains: np.ndarray, follow: float = 0.0
    ) -> np.ndarray:
        """:return: ``(n, K)`` ``Q(s, r) = (p - w·P)·G + w·B + p·F`` of n states (indices or a slice), a fresh array"""
        q = gains[self.last_tokens[states]]
        q *= self.gain_weights[states]
        q += self.mean_weights[states] * mean_gains[states, None]
        if follow:
            if self.acceptance is None:
                raise ValueError("A followed recommendation pays here: build the model with keep_acceptance=True.")
            q += follow * self.acceptance[states]
        return q

import functools
import itertools

import numpy as np
import pandas as pd
import pytest

from sb3_pgra import NGramRecommenderEnv
from sb3_pgra.envs.click_model import build_click_model
from sb3_pgra.envs.planning import PlannedPolicy, plan_recommender, planned_action_values, planned_outcome_values
from sb3_pgra.envs.responses import ChoiceResponse, context_interests

A, B, C = 0, 1, 2  # action ids of the items "a" < "b" < "c"


def recommender(*sessions: str, n: int, rewards: dict[str, float], **env_kwargs) -> NGramRecommenderEnv:
    """An env on a log of one-letter items, one string per session."""
    rows = [(f"s{i}", t, item) for i, session in enumerate(sessions) for t, item in enumerate(session)]
    log = pd.DataFrame(rows, columns=["session", "t", "item"])
    model = build_click_model(log, order_col="t", n=n, min_clicks=0, feature_dim=1, rewards=rewards)
    return NGramRecommenderEnv(model, **env_kwargs)


def small_n3_env(**env_kwargs) -> NGramRecommenderEnv:
    # Seen and unseen 2-item contexts, repeats, and a context ((start, b)) that can end the session
    sessions = ("abc", "ab", "bca", "cab", "aab", "b", "cc")
    return recommender(*sessions, n=3, rewards={"a": 1.0, "b": 0.0, "c": 5.0}, **env_kwargs)


def documented_acceptance(env: NGramRecommenderEnv, context: tuple[int, ...], action: int) -> float:
    """p(c, r) from the response models' documented formulas, computed here rather than by the library."""
    p_next = env.model.ngram.distribution(list(context))
    if not isinstance(env.response, ChoiceResponse):
        return min(1.0, env.acceptance_floor + env.acceptance_boost * p_next[action])
    choice, items = env.response, p_next[:-1]
    interest = items @ choice.features / items.sum() if items.sum() else np.zeros(choice.features.shape[1])
    bias = choice.item_biases(np.array([env.model.ngram.row(list(context))]))[0, action]  # μ of the context's row
    logit = choice.intercept - choice.slope * np.sum((interest - choice.features[action]) ** 2) + bias
    follow = 1.0 / (1.0 + np.exp(-logit))
    return follow + (1.0 - follow) * p_next[action]


def choice_env(item_bias_std: float = 0.0, scope: str = "item", **env_kwargs) -> NGramRecommenderEnv:
    """``small_n3_env`` with a choice-model user of hand-set b and β over 1-D features."""
    env = small_n3_env()
    features = np.array([[0.0], [0.5], [1.0]])
    interests = context_interests(env.model.ngram, features)
    choice = ChoiceResponse(interests, features, 0.5, 2.0, item_bias_std, bias_seed=3, bias_scope=scope)
    return NGramRecommenderEnv(env.model, response=choice, **env_kwargs)


def transitions(env: NGramRecommenderEnv, context: tuple[int, ...], action: int) -> list[tuple[float, int]]:
    """(probability, next event) of recommending ``action`` in ``context``, from the env's documented model."""
    ngram = env.model.ngram
    p_next = ngram.distribution(list(context))
    accept = documented_acceptance(env, context, action)
    outcomes = [(accept, action)]
    if accept < 1.0:
        outcomes += [
            ((1.0 - accept) * p_next[x] / (1.0 - p_next[action]), x)
            for x in range(ngram.n_items + 1)
            if x != action and p_next[x] > 0
        ]
    return outcomes


def paid(env: NGramRecommenderEnv, action: int, x: int) -> float:
    """The documented reward of a click on ``x`` after recommending ``action`` (an ignored one's click is never ``action``)."""
    return env.model.rewards[x] if env.reward == "item" else float(x == action)


def all_contexts(env: NGramRecommenderEnv) -> list[tuple[int, ...]]:
    ngram = env.model.ngram
    return list(itertools.product(range(ngram.n_items + 1), repeat=ngram.n - 1))


def brute_force_value(env: NGramRecommenderEnv, context: tuple[int, ...], steps: int, gamma: float) -> float:
    """Exhaustive expectimax over ``steps`` clicks."""
    end = env.model.ngram.end

    @functools.cache
    def value(context: tuple[int, ...], steps: int) -> float:
        if steps == 0:
            return 0.0
        return max(
            sum(
                probability * (0.0 if x == end else paid(env, action, x) + gamma * value((*context[1:], x), steps - 1))
                for probability, x in transitions(env, context, action)
            )
            for action in range(env.action_space.n)
        )

    return value(context, steps)


def policy_values(env: NGramRecommenderEnv, policy, gamma: float) -> dict[tuple[int, ...], float]:
    """Infinite-horizon values of a stationary ``policy(context) -> action``, by solving the linear system."""
    contexts = all_contexts(env)
    index = {context: i for i, context in enumerate(contexts)}
    transition = np.zeros((len(contexts), len(contexts)))
    reward = np.zeros(len(contexts))
    for context in contexts:
        for probability, x in transitions(env, context, policy(context)):
            if x != env.model.ngram.end:
                reward[index[context]] += probability * paid(env, policy(context), x)
                transition[index[context], index[(*context[1:], x)]] += probability
    values = np.linalg.solve(np.eye(len(contexts)) - gamma * transition, reward)
    return dict(zip(contexts, values))


def test_hand_computed_horizon_one_and_two():
    # n = 2, sessions "ab", "a": P(a | start) = 1; P(b | a) = P(end | a) = 1/2; P(end | b) = 1.
    # R(a) = 1, R(b) = 3, p_r = min(1, 0.05 + 1.5·P(r|c)).
    env = recommender("ab", "a", n=2, rewards={"a": 1.0, "b": 3.0}, acceptance_boost=1.5, acceptance_floor=0.05)
    start = env.model.ngram.end
    # One click from start: recommend a: p = 1, reward 1. Recommend b: p = 0.05 -> 3, else a -> 1:
    # 0.05·3 + 0.95·1 = 1.1. Optimum 1.1, by recommending b.
    plan = plan_recommender(env, gamma=1.0, horizon=1)
    assert plan.start_value == pytest.approx(1.1)
    assert plan.action([start]) == B
    # One click left, in a: recommend b: p = 0.05 + 0.75 = 0.8 -> 3, else the end: 2.4;
    # recommend a: 0.05·1 + 0.95·(b, end at 1/2 each: 1.5) = 1.475. V1(a) = 2.4 (b).
    # In b: recommend b: 0.05·3 = 0.15, else the end; recommend a: 0.05. V1(b) = 0.15 (b).
    # Two clicks from start, γ = 1: recommend a: 1 + V1(a) = 3.4. Recommend b:
    # 0.05·(3 + V1(b)) + 0.95·(1 + V1(a)) = 0.1575 + 3.23 = 3.3875. Optimum 3.4, by a, then b.
    plan = plan_recommender(env, gamma=1.0, horizon=2)
    assert plan.start_value == pytest.approx(3.4)
    assert (plan.action([start], 0), plan.action([A], 1), plan.action([B], 1)) == (A, B, B)
    # Two clicks from a: recommend b: 0.8·(3 + V1(b)) = 2.52; recommend a: 0.05·(1 + V1(a)) + 0.95·(1/2)·(3 + V1(b)) = 1.66625
    assert plan.values[plan.state([A])] == pytest.approx(2.52)
    # γ = 0.5: recommend a: 1 + 0.5·2.4 = 2.2; recommend b: 0.05·(3 + 0.075) + 0.95·(1 + 1.2) = 2.24375
    plan = plan_recommender(env, gamma=0.5, horizon=2)
    assert plan.start_value == pytest.approx(2.24375)
    assert plan.action([start], 0) == B


def test_hand_computed_horizon_one_and_two_under_the_choice_model():
    # n = 2, sessions "ab", "a", R(a) = 1, R(b) = 3; features a: 0, b: 1. The context's interest u_c is
    # the mean feature of its next items: 0 after start (a), 1 after a (b; the end is no item), 0 after b
    # (none). q = sigmoid(0 - ln 4 · (u_c - φ_r)²): 1/2 where φ_r = u_c, 1/5 a unit away; p = q + (1 - q)·P̂(r|c).
    env = recommender("ab", "a", n=2, rewards={"a": 1.0, "b": 3.0})
    features = np.array([[0.0], [1.0]])
    choice = ChoiceResponse(context_interests(env.model.ngram, features), features, 0.0, np.log(4.0), 0.0)
    env = NGramRecommenderEnv(env.model, response=choice)
    start = env.model.ngram.end
    # From start: recommend a: p = 1/2 + 1/2·1 = 1 -> 1. Recommend b: p = 1/5 -> 3, else a -> 1: 1.4.
    plan = plan_recommender(env, gamma=1.0, horizon=1)
    assert plan.start_value == pytest.approx(1.4)
    assert plan.action([start]) == B
    # One click left, in a: recommend b: p = 1/2 + 1/2·1/2 = 3/4 -> 3, else the end: 2.25; recommend a:
    # p = 1/5 -> 1, else b or the end at 2/5 each: 0.2 + 1.2 = 1.4. V1(a) = 2.25 (b).
    # In b: recommend a: p = 1/2 -> 1, else the end: 0.5; recommend b: p = 1/5 -> 3: 0.6. V1(b) = 0.6 (b).
    # Two clicks from start, γ = 1: recommend a: 1 + V1(a) = 3.25; recommend b:
    # 0.2·(3 + V1(b)) + 0.8·(1 + V1(a)) = 0.72 + 2.6 = 3.32. Optimum 3.32, by b, then b.
    plan = plan_recommender(env, gamma=1.0, horizon=2)
    assert plan.start_value == pytest.approx(3.32)
    assert (plan.action([start], 0), plan.action([A], 1), plan.action([B], 1)) == (B, B, B)
    # Two clicks from a: recommend b: 0.75·(3 + V1(b)) = 2.7; recommend a: 0.2·(1 + V1(a)) + 0.4·(3 + V1(b)) = 2.09
    assert plan.values[plan.state([A])] == pytest.approx(2.7)


@pytest.mark.parametrize(
    "response", ["boost", "choice", "choice with item bias", "choice with context bias", "boost, followed", "choice, followed"]
)
@pytest.mark.parametrize("gamma", [1.0, 0.7])
def test_horizon_plans_match_brute_force_expectimax(gamma, response):
    reward = "followed" if "followed" in response else "item"
    if response.startswith("boost"):
        env = small_n3_env(acceptance_boost=2.0, acceptance_floor=0.1, reward=reward)
    else:
        env = choice_env(
            item_bias_std=1.5 if "bias" in response else 0.0,
            scope="context" if "context" in response else "item",
            reward=reward,
        )
    for horizon in range(1, 5):
        plan = plan_recommender(env, gamma=gamma, horizon=horizon)
        assert plan.start_value == pytest.approx(brute_force_value(env, (3, 3), horizon, gamma), rel=1e-12)
        for context in all_contexts(env):  # every context, seen or backed off, maps to a state of its value
            expected = brute_force_value(env, context, horizon, gamma)
            assert plan.values[plan.state(list(context))] == pytest.approx(expected, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("response", ["boost", "choice", "choice, followed"])
def test_planned_policy_reaches_the_planned_return_in_the_env(response):
    if response == "boost":
        env = small_n3_env(acceptance_boost=2.0, acceptance_floor=0.1, max_steps=5)
    else:
        env = choice_env(1.0, max_steps=5, reward="followed" if "followed" in response else "item")
    plan = plan_recommender(env, gamma=1.0, horizon=env.max_steps)
    policy = PlannedPolicy(plan)
    returns = []
    env.reset(seed=0)
    for _ in range(3000):
        env.reset()
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(policy(env))
            total += reward
            done = terminated or truncated
        returns.append(total)
    standard_error = np.std(returns) / np.sqrt(len(returns))
    assert abs(np.mean(returns) - plan.start_value) < 3 * standard_error


@pytest.mark.parametrize("response", ["boost", "choice"])
def test_value_iteration_is_the_limit_of_horizon_plans_and_beats_fixed_policies(response):
    env = small_n3_env(acceptance_boost=2.0, acceptance_floor=0.1) if response == "boost" else choice_env(1.0)
    plan = plan_recommender(env, gamma=0.9)
    assert plan.horizon is None and plan.iterations > 1
    assert plan_recommender(env, gamma=0.9, horizon=200).start_value == pytest.approx(plan.start_value, abs=1e-6)
    for fixed in (A, B, C):
        values = policy_values(env, lambda context, action=fixed: action, 0.9)
        assert all(plan.values[plan.state(list(context))] >= value - 1e-9 for context, value in values.items())
    # The greedy policy's own values are the planned values
    greedy = policy_values(env, lambda context: plan.action(list(context)), 0.9)
    for context, value in greedy.items():
        assert plan.values[plan.state(list(context))] == pytest.approx(value, abs=1e-6)


LOOKAHEAD_RESPONSES = ["boost", "choice with item bias", "boost, followed"]


def lookahead_env(response: str) -> NGramRecommenderEnv:
    """The small n = 3 env under one of ``LOOKAHEAD_RESPONSES``"""
    if response.startswith("boost"):
        reward = "followed" if "followed" in response else "item"
        return small_n3_env(acceptance_boost=2.0, acceptance_floor=0.1, reward=reward)
    return choice_env(1.5)


@pytest.mark.parametrize("response", LOOKAHEAD_RESPONSES)
def test_action_values_and_their_two_outcomes_are_lookaheads_on_the_planned_values(response):
    env = lookahead_env(response)
    plan = plan_recommender(env, gamma=0.8)
    contexts = [list(context) for context in all_contexts(env)]
    q = planned_action_values(env, contexts, gamma=0.8)
    outcomes = planned_outcome_values(env, contexts, gamma=0.8)
    end = env.model.ngram.end

    def after(context: list[int], action: int, x: int) -> float:
        return 0.0 if x == end else paid(env, action, x) + 0.8 * plan.values[plan.state([*context[1:], x])]

    for i, context in enumerate(contexts):  # from the documented model, not the library's reduced MDP
        p_next = env.model.ngram.distribution(context)
        for action in range(env.action_space.n):
            lookahead = sum(p * after(context, action, x) for p, x in transitions(env, tuple(context), action))
            assert q[i, action] == pytest.approx(lookahead, rel=1e-9)
            # Split by the response: followed, or ignored (the organic click is then not the recommended item)
            assert outcomes.acceptance[i, action] == pytest.approx(documented_acceptance(env, tuple(context), action))
            assert outcomes.followed[i, action] == pytest.approx(after(context, action, action), rel=1e-9)
            organic = [(p_next[x], after(context, action, x)) for x in range(end + 1) if x != action and p_next[x] > 0]
            expected = sum(p * value for p, value in organic) / (1.0 - p_next[action]) if p_next[action] < 1 else 0.0
            assert outcomes.ignored[i, action] == pytest.approx(expected, rel=1e-9, abs=1e-12)
        assert q[i].max() == pytest.approx(plan.values[plan.state(context)], rel=1e-7)
        assert q[i].argmax() == plan.action(context)
    mean = outcomes.acceptance * outcomes.followed + (1 - outcomes.acceptance) * outcomes.ignored
    assert mean == pytest.approx(q, rel=1e-9)


def test_rejects_unsupported_orders_and_arguments():
    env = recommender("abca", "bcab", n=4, rewards={"a": 1.0})
    with pytest.raises(ValueError, match=r"supports n <= 3, got n=4.*do not reduce"):
        plan_recommender(env)
    env = small_n3_env()
    with pytest.raises(ValueError, match="infinite-horizon plan needs 0 <= gamma < 1"):
        plan_recommender(env, gamma=1.0)
    with pytest.raises(ValueError, match=r"covers steps 0 \.\. 2"):
        plan_recommender(env, gamma=1.0, horizon=3).action([3, 3], step=3)


def test_one_step_greedy_leaves_out_an_ignored_recommendations_click_and_the_one_step_optimum_counts_it():
    from benchmarks.references import one_step_greedy, planned_policies

    # The hand-computed env above, at the start: recommending a is followed for sure (reward 1);
    # recommending b is followed at 0.05 (reward 3), and otherwise the user clicks a anyway (reward 1):
    # an expected 1.1 against 1. Acceptance × reward ranks them 1 against 0.15.
    env = recommender("ab", "a", n=2, rewards={"a": 1.0, "b": 3.0}, acceptance_boost=1.5, acceptance_floor=0.05)
    env.reset(seed=0)
    assert one_step_greedy(env) == A
    assert planned_policies(env)[0]["one-step optimum"](env) == B
    # Paid for b alone, greedy recommends b at the start (0.05·3 against a's 1·0); paid 1 per followed
    # recommendation, the most acceptable item, a (1 against 0.05)
    only_b = recommender("ab", "a", n=2, rewards={"b": 3.0}, acceptance_boost=1.5, acceptance_floor=0.05)
    followed = NGramRecommenderEnv(only_b.model, acceptance_boost=1.5, acceptance_floor=0.05, reward="followed")
    for each in (only_b, followed):
        each.reset(seed=0)
    assert (one_step_greedy(only_b), one_step_greedy(followed)) == (B, A)

import pickle

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from scipy.special import expit

from sb3_pgra import NGramRecommenderEnv
from sb3_pgra.envs.click_model import build_click_model
from sb3_pgra.envs.responses import (
    BoostResponse,
    ChoiceResponse,
    context_interests,
    make_response,
    next_item_probabilities,
)

A, B, C, D = 0, 1, 2, 3  # action ids of the items "a" < "b" < "c" < "d"


def model_of(*sessions: str, features: dict[str, list[float]] | None = None, n: int = 2):
    rows = [(f"s{i}", t, item) for i, session in enumerate(sessions) for t, item in enumerate(session)]
    log = pd.DataFrame(rows, columns=["session", "t", "item"])
    return build_click_model(log, order_col="t", n=n, min_clicks=0, feature_dim=1, features=features)


def test_choice_probabilities_match_a_hand_computation():
    # n = 2. After a: b twice, c once, the end once. Features a=0, b=1, c=3, d=1.
    model = model_of("abd", "ab", "ac", "a", features={"a": [0.0], "b": [1.0], "c": [3.0], "d": [1.0]})
    ngram = model.ngram
    row = ngram.row([A])
    np.testing.assert_allclose(ngram.distribution([A]), [0, 2 / 4, 1 / 4, 0, 1 / 4])
    # u(a) = (2·1 + 1·3) / 3 = 5/3: the mean features of the next click, the end left out
    interests = context_interests(ngram, model.features.astype(float))
    assert interests[row, 0] == pytest.approx(5 / 3)
    choice = ChoiceResponse(interests, model.features.astype(float), 1.0, 2.0, item_bias_std=0.5, bias_seed=7)
    mu = choice.item_biases(np.array([row]))[0]
    # q(a, c) = sigmoid(1 - 2·(5/3 - 3)² + μ_c); p = q + (1 - q)·1/4
    q_c = expit(1.0 - 2.0 * (4 / 3) ** 2 + mu[C])
    assert choice.acceptance(ngram, row, C) == pytest.approx(q_c + (1 - q_c) / 4)
    # q(a, b) = sigmoid(1 - 2·(2/3)² + μ_b), P̂(b|a) = 1/2; d was never seen after a: p = q
    q_b, q_d = expit(1.0 - 2.0 * (2 / 3) ** 2 + mu[B]), expit(1.0 - 2.0 * (2 / 3) ** 2 + mu[D])
    assert choice.acceptance(ngram, row, B) == pytest.approx(q_b + (1 - q_b) / 2)
    assert choice.acceptance(ngram, row, D) == pytest.approx(q_d)
    table = choice.acceptance_table(ngram, np.array([row]))[0]
    np.testing.assert_allclose(table, [choice.acceptance(ngram, row, item) for item in range(4)])


def test_without_item_bias_equal_features_get_equal_acceptance():
    # b and d share their features; in the start context neither was seen next, so P̂ = 0 for both
    model = model_of("abd", "cdb", "cab", "cc", features={"a": [0.0, 1.0], "b": [1.0, 0.0], "c": [0.5, 0.5], "d": [1.0, 0.0]})
    ngram = model.ngram
    flat = ChoiceResponse.calibrate(model, item_bias_std=0.0, random_rate=0.6, likely_rate=0.8)
    biased = ChoiceResponse.calibrate(model, item_bias_std=2.0, random_rate=0.6, likely_rate=0.8)
    rows = np.arange(len(ngram.indptr) - 1)
    q = flat.follow_probabilities(rows)
    np.testing.assert_allclose(q[:, B], q[:, D])  # in every context, whatever the log says
    assert not np.allclose(biased.follow_probabilities(rows)[:, B], biased.follow_probabilities(rows)[:, D])
    # where the log gives b and d the same P̂, p is equal too
    likely = next_item_probabilities(ngram, rows)
    same = np.isclose(likely[:, B], likely[:, D])
    table = flat.acceptance_table(ngram, rows)
    assert same.any()
    np.testing.assert_allclose(table[same, B], table[same, D])


def test_calibration_hits_both_rates_and_sigma_keeps_the_random_rate():
    env = gym.make("sb3_pgra/TutorialsChoice-v0").unwrapped
    model = env.model
    rng = np.random.default_rng(3)  # other contexts than the calibration's
    from sb3_pgra.envs.responses import logged_context_rows

    rows = logged_context_rows(model, 800, rng)
    likely = next_item_probabilities(model.ngram, rows).argmax(axis=1)
    for sigma in (0.0, 4.0):
        choice = ChoiceResponse.calibrate(model, item_bias_std=sigma, seed=1)
        table = choice.acceptance_table(model.ngram, rows)
        assert table.mean() == pytest.approx(0.02, abs=0.003)
        if sigma == 0:
            assert table[np.arange(len(rows)), likely].mean() == pytest.approx(0.85, abs=0.03)
            slope = choice.slope
        else:  # β kept, the most likely item followed less: its μ is as random as any item's
            assert choice.slope == slope
            assert table[np.arange(len(rows)), likely].mean() < 0.82
            assert choice.feature_share(rows) < 0.9


@pytest.mark.parametrize("scope", ["item", "context"])
def test_item_biases_are_deterministic_normal_and_shared_or_not_across_contexts(scope):
    def biases(seed: int, sigma: float = 2.0) -> np.ndarray:
        choice = ChoiceResponse(np.zeros((300, 2)), np.zeros((500, 2)), 0.0, 1.0, sigma, bias_seed=seed, bias_scope=scope)
        return choice.item_biases(np.arange(300))

    mu = biases(5)
    np.testing.assert_array_equal(mu, biases(5))  # the same draws on every call
    assert mu.mean() == pytest.approx(0.0, abs=0.2) and mu.std() == pytest.approx(2.0, rel=0.1)
    assert abs(np.corrcoef(mu.ravel(), biases(6).ravel())[0, 1]) < 0.1  # another seed, other draws
    if scope == "item":  # one μ per item, in every context
        np.testing.assert_array_equal(mu, np.broadcast_to(mu[0], mu.shape))
    else:  # no item keeps its μ across contexts
        assert abs(np.corrcoef(mu[:-1].ravel(), mu[1:].ravel())[0, 1]) < 0.01
    assert not biases(5, sigma=0.0).any()
    with pytest.raises(ValueError, match="bias_scope must be one of"):
        ChoiceResponse(np.zeros((3, 2)), np.zeros((5, 2)), 0.0, 1.0, bias_scope="session")


def test_env_follows_recommendations_at_the_response_models_rate():
    model = model_of("abd", "ab", "ac", "a", features={"a": [0.0], "b": [1.0], "c": [3.0], "d": [1.0]})
    choice = ChoiceResponse(context_interests(model.ngram, model.features.astype(float)), model.features.astype(float),
                            0.0, 0.5, item_bias_std=1.0)  # fmt: skip
    env = NGramRecommenderEnv(model, response=choice)
    env.reset(seed=0)
    env.step(A)  # the first click is a (every session starts with it) or the recommended a
    assert env._context == [A]
    expected = env.acceptance_probability(D)
    follows = []
    for _ in range(4000):
        env._context, env._row = [A], model.ngram.row([A])
        follows.append(env.step(D)[4]["accepted"])
    assert np.mean(follows) == pytest.approx(expected, abs=3 * np.sqrt(expected * (1 - expected) / 4000))
    np.testing.assert_allclose(env.acceptance_probabilities(), [choice.acceptance(model.ngram, env._row, i) for i in range(4)])


def test_bad_response_arguments_name_the_fix():
    model = model_of("ab", "ba", "ab", features={"a": [0.0], "b": [1.0]})
    with pytest.raises(ValueError, match="Unknown response model 'logit'"):
        make_response(model, "logit")
    with pytest.raises(ValueError, match=r"response_kwargs \['item_bias_std'\] calibrate a choice model"):
        NGramRecommenderEnv.from_log(pd.DataFrame({"session": [0, 0], "item": ["a", "b"]}), min_clicks=0,
                                     feature_dim=1, response_kwargs={"item_bias_std": 1.0})  # fmt: skip
    with pytest.raises(ValueError, match="σ\\) must be a finite number >= 0"):
        ChoiceResponse.calibrate(model, item_bias_std=-1.0)
    with pytest.raises(ValueError, match="raise random_rate"):  # two items: each is clicked half the time anyway
        ChoiceResponse.calibrate(model)
    other = model_of("abc", "cab", features={"a": [0.0], "b": [1.0], "c": [2.0]})
    choice = ChoiceResponse.calibrate(other, random_rate=0.7, likely_rate=0.9)
    with pytest.raises(ValueError, match=r"covers 3 items and \d+ n-gram rows, but the click model has 2"):
        NGramRecommenderEnv(model, response=choice)
    longer = model_of("abab", "baab", "abba", features={"a": [0.0], "b": [1.0]}, n=3)  # 2 items, more contexts
    choice = ChoiceResponse.calibrate(longer, random_rate=0.7, likely_rate=0.9)
    with pytest.raises(ValueError, match=r"covers 2 items and \d+ n-gram rows, but the click model has 2 and \d+"):
        NGramRecommenderEnv(model, response=choice)
    with pytest.raises(ValueError, match="acceptance_boost must be >= 1"):
        BoostResponse(0.5)
    for kwargs in ({"item_bias_std": 1.0}, {"repeats": "log"}):
        with pytest.raises(ValueError, match="item_bias_std and repeats are the choice model's"):
            gym.make("sb3_pgra/Tutorials-v0", **kwargs)


def test_from_log_builds_a_choice_user_and_its_env_kwargs_rebuild_it():
    log = pd.DataFrame({"session": np.repeat(np.arange(40), 3), "item": list("abcbcdcdaadb" * 10)})
    settings = {"item_bias_std": 0.5, "random_rate": 0.4, "likely_rate": 0.8}  # 4 items: 0.02 is below P̂
    env = NGramRecommenderEnv.from_log(log, min_clicks=0, feature_dim=2, response="choice", response_kwargs=settings)
    assert isinstance(env.response, ChoiceResponse) and env.response.item_bias_std == 0.5
    copy = pickle.loads(pickle.dumps(env))  # what SubprocVecEnv sends to its workers
    for recommender in (env, copy):
        recommender.reset(seed=0)
    np.testing.assert_array_equal(copy.acceptance_probabilities(), env.acceptance_probabilities())
    with pytest.raises(ValueError, match="calibrate a choice model: pass response='choice'"):
        NGramRecommenderEnv.from_log(log, min_clicks=0, feature_dim=2, response=env.response, response_kwargs=settings)
    context = NGramRecommenderEnv.from_log(
        log, min_clicks=0, feature_dim=2, response="choice", response_kwargs={**settings, "bias_scope": "context"}
    )
    assert context.response.bias_scope == "context"


def test_context_tokens_name_each_rows_context_newest_first():
    model = model_of("abc", "abd", "ab", n=3)
    ngram, end = model.ngram, model.ngram.end
    tokens = ngram.context_tokens()
    assert tokens.shape == (len(ngram.indptr) - 1, 2)
    assert tokens[ngram.row([A, B])].tolist() == [B, A]
    assert tokens[ngram.row([end, A])].tolist() == [A, end]
    assert tokens[ngram.row([end, end])].tolist() == [end, end]
    assert tokens[ngram.row([C, B])].tolist() == [B, end]  # unseen: backs off to the row of b alone
    assert tokens[ngram.row([D, D])].tolist() == [D, end]


def test_with_repeats_from_the_log_a_just_clicked_item_gains_nothing():
    # n = 2. After a: b twice, c once, the end once; after b: d once, the end twice.
    model = model_of("abd", "ab", "ac", "a", features={"a": [0.0], "b": [1.0], "c": [3.0], "d": [1.0]})
    ngram = model.ngram
    settings = {"item_bias_std": 0.5, "random_rate": 0.5, "likely_rate": 0.9}
    choice = ChoiceResponse.calibrate(model, **settings)
    fresh = ChoiceResponse.calibrate(model, **settings, repeats="log")
    assert (fresh.intercept, fresh.slope, fresh.repeats, choice.repeats) == (choice.intercept, choice.slope, "log", "choice")
    after_a, after_b = ngram.row([A]), ngram.row([B])
    assert fresh.acceptance(ngram, after_a, A) == 0.0  # the log never shows a again after a
    assert fresh.acceptance(ngram, after_b, B) == 0.0
    assert choice.acceptance(ngram, after_a, A) > 0.0
    for row, item in ((after_a, B), (after_a, C), (after_a, D), (after_b, A), (after_b, D)):
        assert fresh.acceptance(ngram, row, item) == choice.acceptance(ngram, row, item)
    repeat = model_of("aab", "ab", features={"a": [0.0], "b": [1.0]})
    again = ChoiceResponse.calibrate(repeat, random_rate=0.6, likely_rate=0.9, repeats="log")
    assert again.acceptance(repeat.ngram, repeat.ngram.row([A]), A) == pytest.approx(1 / 3)  # P̂(a|a): a, b, b
    rows = np.arange(len(ngram.indptr) - 1)
    table = fresh.acceptance_table(ngram, rows)
    np.testing.assert_allclose(table, [[fresh.acceptance(ngram, row, item) for item in range(4)] for row in rows])
    no_item = {ngram.row_starts[0], ngram.row([ngram.end])}  # the unigram row, the start context
    assert fresh.recent_mask(rows).sum(axis=1).tolist() == [0 if row in no_item else 1 for row in rows]
    with pytest.raises(ValueError, match="repeats must be one of"):
        ChoiceResponse.calibrate(model, **settings, repeats="never")
    with pytest.raises(ValueError, match="one row per n-gram row"):
        ChoiceResponse(choice.interests, choice.features, 0.0, 1.0, recent_items=np.zeros((1, 1), dtype=np.int64))

import dataclasses

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv

from sb3_pgra import NGramRecommenderEnv, synthetic_click_log
from sb3_pgra.envs.click_logs import DOMAINS, synthetic_item_structure
from sb3_pgra.envs.click_model import build_click_model, ranked_rewards, sparse_rewards
from sb3_pgra.envs.ngrams import _count_ngrams

A, B, C = 0, 1, 2  # action ids of the items "a" < "b" < "c"


def clicks(*sessions: str, shuffle: bool = False) -> pd.DataFrame:
    """A log from strings of one-letter items, one string per session; ``shuffle`` mixes the rows."""
    rows = [(f"s{i}", t, item) for i, session in enumerate(sessions) for t, item in enumerate(session)]
    frame = pd.DataFrame(rows, columns=["session", "t", "item"])
    return frame.sample(frac=1.0, random_state=0) if shuffle else frame


def model_of(log: pd.DataFrame, **kwargs):
    kwargs = {"order_col": "t", "n": 3, "min_clicks": 0, "feature_dim": 2, **kwargs}
    return build_click_model(log, **kwargs)


def test_ngram_probabilities_match_hand_counts_with_end_and_back_off():
    model = model_of(clicks("abc", "ab", "bca", shuffle=True))  # rows out of order: sorted by session, t
    ngram, start, end = model.ngram, model.ngram.end, model.ngram.end
    np.testing.assert_allclose(ngram.distribution([start, start]), [2 / 3, 1 / 3, 0, 0])  # first clicks a, a, b
    np.testing.assert_allclose(ngram.distribution([start, A]), [0, 1, 0, 0])
    np.testing.assert_allclose(ngram.distribution([A, B]), [0, 0, 1 / 2, 1 / 2])  # "ab" -> c, then the end
    assert ngram.distribution([C, A])[end] == 1.0
    # (c, b) never occurs: back off to (b), followed by c, the end, c
    np.testing.assert_allclose(ngram.distribution([C, B]), [0, 0, 2 / 3, 1 / 3])
    # Every context is seen at most 3 times: with min_context_count=3, (b, a) (seen once) backs off
    # to (a) -> b, b, end; with 4, everything backs off to the unigram a3 b3 c2 end3
    log = clicks("abc", "ab", "bca")
    np.testing.assert_allclose(model_of(log, min_context_count=3).ngram.distribution([B, A]), [0, 2 / 3, 0, 1 / 3])
    pruned = model_of(log, min_context_count=4).ngram
    for context in ([B, A], [start, start]):
        np.testing.assert_allclose(pruned.distribution(context), np.array([3, 3, 2, 3]) / 11)


def test_filtering_closes_sessions_and_maps_ids():
    log = pd.DataFrame({"user": [7, 7, 7, 8, 8, 8], "item": [30, 99, 10, 30, 10, 30], "ts": [1, 2, 3, 1, 2, 3]})
    env = NGramRecommenderEnv.from_log(log, "user", "item", "ts", n=2, min_clicks=2, feature_dim=1)
    np.testing.assert_array_equal(env.item_ids, [10, 30])  # 99 (1 click) dropped; sorted raw ids
    np.testing.assert_array_equal(env.model.item_clicks, [2, 3])
    assert env.action_of(30) == 1 and env.action_space.n == 2
    with pytest.raises(KeyError):
        env.action_of(99)
    # user 7 becomes 30 -> 10 -> end: 30 is followed by 10 twice and the end once
    np.testing.assert_allclose(env.model.ngram.distribution([1]), [2 / 3, 0, 1 / 3])


def test_episode_terminates_at_the_end_of_session_with_the_clicked_items_reward():
    log = clicks("ab", "ab", "ab")
    env = NGramRecommenderEnv.from_log(log, order_col="t", n=2, min_clicks=0, feature_dim=1, rewards={"a": 1.0, "b": 5.0})
    env = NGramRecommenderEnv(env.model, acceptance_floor=0.0)  # never follows an unseen recommendation
    env.reset(seed=0)
    assert env.step(B)[1:4] == (1.0, False, False)  # b never starts a session: the user clicks a
    _, reward, terminated, truncated, info = env.step(A)
    assert (reward, terminated, truncated, info["clicked"]) == (5.0, False, False, B)
    _, reward, terminated, truncated, info = env.step(A)
    assert (reward, terminated, truncated, info["clicked"]) == (0.0, True, False, -1)


def test_truncates_at_max_steps_and_observes_the_last_items_features():
    features = pd.DataFrame({"x": [1.0, 2.0], "y": [-1.0, 0.5]}, index=["a", "b"])
    model = model_of(clicks("abababab", "babababa"), features=features)
    env = NGramRecommenderEnv(model, max_steps=3)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs, np.zeros(4))  # start padding
    for t in range(3):
        assert env.episode_step == t
        obs, _, terminated, truncated, info = env.step(A)
        assert not terminated and truncated == (t == 2)
    last_two = [features.iloc[item].to_numpy() for item in env.context]
    np.testing.assert_array_equal(obs, np.concatenate(last_two))
    assert info["clicked"] == env.context[-1]
    env.reset()
    assert env.episode_step == 0


def test_followed_recommendations_reach_unseen_contexts_which_back_off():
    env = NGramRecommenderEnv(model_of(clicks("abc", "abc", "cab")), acceptance_floor=1.0)  # always followed
    env.reset(seed=0)
    for action in (C, C):  # (start, c) is seen; (c, c) is not: it backs off to (c) -> a, end
        info = env.step(action)[-1]
        assert info["accepted"] and info["clicked"] == action
    ngram = env.model.ngram
    assert ngram.row_starts[1] <= env._row < ngram.row_starts[2]  # an order-1 row ...
    np.testing.assert_allclose(ngram.distribution([C, C]), [1 / 3, 0, 0, 2 / 3])  # ... that of (c)


def test_acceptance_frequency_matches_the_documented_formula():
    # Sessions start with a (2), b (4) or c (2): P̂(a | start) = 1/4
    env = NGramRecommenderEnv(model_of(clicks("aa", "aa", "bb", "bb", "bb", "bb", "cc", "cc"), n=2), 2.0, 0.1)
    p = min(1.0, 0.1 + 2.0 * 0.25)
    env.reset(seed=0)
    assert env.acceptance_probability(A) == pytest.approx(p)
    first = []
    for _ in range(20_000):
        env.reset()
        first.append(env.step(A)[-1]["clicked"])
    frequencies = np.bincount(first, minlength=3) / len(first)
    # a with p; otherwise b and c in their logged ratio 4 : 2
    expected = [p, (1 - p) * (4 / 8) / (1 - 1 / 4), (1 - p) * (2 / 8) / (1 - 1 / 4)]
    np.testing.assert_allclose(frequencies, expected, atol=4 * np.sqrt(0.25 / len(first)))


def test_derived_features_are_seeded_bounded_and_group_similar_items():
    # Two groups whose items lead to every item of their own group alike: features separate them
    log = clicks("abacbcab", "cbacabba", "defedfde", "fedfdeef")
    model = model_of(log, n=2, feature_dim=2)
    assert model.features.shape == (6, 2) and np.abs(model.features).max() <= 1.0
    np.testing.assert_array_equal(model.features, model_of(log, n=2, feature_dim=2).features)
    unit = model.features / np.linalg.norm(model.features, axis=1, keepdims=True)
    similarity = unit @ unit.T
    assert similarity[:3, :3].min() > similarity[:3, 3:].max()


def test_reads_csv_like_a_dataframe(tmp_path):
    log = clicks("abc", "ab", "bca", "cab")
    log.to_csv(tmp_path / "log.csv", index=False)
    from_csv = model_of(str(tmp_path / "log.csv"))
    np.testing.assert_array_equal(from_csv.ngram.counts, model_of(log).ngram.counts)
    with pytest.raises(KeyError, match=r"\['time'\].*\['session', 't', 'item'\]"):
        model_of(tmp_path / "log.csv", order_col="time")


@pytest.mark.parametrize(
    ("log", "kwargs", "error", "message"),
    [
        (clicks("ab"), {"item_col": "product"}, KeyError, r"lacks the column\(s\) \['product'\].*item_col="),
        (clicks("ab").iloc[:0], {}, ValueError, "empty"),
        (clicks("ab").assign(item=["a", None]), {}, ValueError, "'item' has 1 missing"),
        (clicks("abc", "ab"), {"n": 4}, ValueError, "n=4 is larger than the longest session"),
        (clicks("abc", "ab"), {"rewards": {"a": 1.0, "z": 2.0}}, KeyError, r"never occur in the log, e\.g\. \['z'\]"),
        (clicks("abc", "ab"), {"min_clicks": 3}, ValueError, "Only 0 of 3 items.*Lower min_clicks"),
        (clicks("abc", "ab"), {"features": {"a": [1.0], "b": [2.0]}}, KeyError, r"no row for 1 kept item"),
        (
            clicks("abc", "ab"),
            {"features": pd.DataFrame({"f": [1.0, 2.0, 3.0, 4.0]}, index=list("abca"))},
            ValueError,
            r"several rows for 1 item id\(s\), e\.g\. \['a'\]",
        ),
        (clicks("abc", "ab"), {"n": 1}, ValueError, "at least 2"),
    ],
)
def test_bad_logs_get_clear_errors(log, kwargs, error, message):
    with pytest.raises(error, match=message):
        model_of(log, **kwargs)


def test_ids_of_dropped_items_in_the_reward_table_are_ignored():
    model = model_of(clicks("abab", "abc"), min_clicks=2, rewards={"b": 3.0, "c": 9.0})
    np.testing.assert_array_equal(model.rewards, [0.0, 3.0])


def test_sparse_rewards_scheme():
    rewards = sparse_rewards(1000, 0.05, 100.0, seed=3)
    assert (rewards > 0).sum() == 50 and rewards.max() == 100.0 and rewards.min() == 0.0
    np.testing.assert_array_equal(rewards, sparse_rewards(1000, 0.05, 100.0, seed=3))


def test_reward_rules_by_hand():
    log = clicks("abc", "ab", "bca", "cb")
    # Sessions end on c, b, a, b: b ends two, a and c one each.
    np.testing.assert_allclose(model_of(log, rewards="session_end", reward_fraction=1.0).rewards, [50.0, 100.0, 50.0])
    np.testing.assert_allclose(model_of(log, rewards="session_end", reward_fraction=0.34).rewards, [0.0, 100.0, 0.0])
    # Mean click positions within sessions: a (0, 0, 2) -> 2/3, b (1, 1, 0, 1) -> 3/4, c (2, 1, 0) -> 1.
    np.testing.assert_allclose(model_of(log, rewards="session_depth", reward_fraction=1.0).rewards, [200 / 3, 75.0, 100.0])
    np.testing.assert_allclose(model_of(log, rewards="session_depth", reward_fraction=0.5).rewards, [0.0, 75.0, 100.0])
    with pytest.raises(ValueError, match="Unknown reward rule 'popular'"):
        model_of(log, rewards="popular")


def test_ranked_rewards_keep_the_top_fraction_in_proportion():
    np.testing.assert_allclose(ranked_rewards(np.array([1.0, 4.0, 2.0, 4.0]), 0.5, 10.0), [0.0, 10.0, 0.0, 10.0])
    np.testing.assert_allclose(ranked_rewards(np.array([0.0, 3.0, 0.0]), 1.0, 6.0), [0.0, 6.0, 0.0])
    with pytest.raises(ValueError, match="at least one of them positive"):
        ranked_rewards(np.zeros(3), 0.5, 1.0)


def test_logged_transitions_are_the_env_transitions_of_followed_recommendations():
    features = {"a": [1.0], "b": [2.0], "c": [3.0]}
    model = model_of(clicks("abc", "ab"), features=features)
    data = model.logged_transitions()
    # Contexts of n-1 = 2 tokens, start padding = 0: (S,S)->a, (S,a)->b, (a,b)->c; then (S,S)->a, (S,a)->b.
    np.testing.assert_array_equal(data.observations, [[0, 0], [0, 1], [1, 2], [0, 0], [0, 1]])
    np.testing.assert_array_equal(data.actions, [A, B, C, A, B])
    np.testing.assert_array_equal(data.next_observations, [[0, 1], [1, 2], [2, 3], [0, 1], [1, 2]])
    env = NGramRecommenderEnv(model, acceptance_floor=1.0)  # every recommendation is followed
    obs, _ = env.reset(seed=0)
    for s, a, next_s in zip(*data[:3]):
        np.testing.assert_array_equal(obs, s)
        obs = env.step(a)[0]
        np.testing.assert_array_equal(obs, next_s)
        if a == C:
            break
    subset = model.logged_transitions(max_transitions=3, seed=1)
    assert subset.size == 3 and set(map(tuple, subset.observations)) <= set(map(tuple, data.observations))


def test_synthetic_structure_names_the_items_of_the_log():
    structure = synthetic_item_structure(100, 5, seed=1)
    assert list(structure.index) == list(range(100)) and set(structure["depth"]) == set(range(20))
    log = synthetic_click_log(100, 400, n_groups=5, seed=1)
    # A session's clicks mostly step forward in their progression: depth + 1, same group.
    ordered = log.join(structure, on="item")
    forward = (ordered["depth"].diff() == 1) & (ordered["group"].diff() == 0) & (ordered["session"].diff() == 0)
    assert forward.sum() / (ordered["session"].diff() == 0).sum() > 0.5  # p_forward = 0.6


def test_synthetic_log_is_seeded():
    log = synthetic_click_log(100, 50, seed=1)
    assert list(log.columns) == ["session", "position", "item"]
    pd.testing.assert_frame_equal(log, synthetic_click_log(100, 50, seed=1))
    assert not log.equals(synthetic_click_log(100, 50, seed=2))
    assert set(log["item"]) <= set(range(100))


@pytest.mark.filterwarnings("ignore:.*render modes")  # the env has none
def test_passes_gymnasium_and_sb3_env_checkers():
    env = NGramRecommenderEnv.from_log(synthetic_click_log(60, 500, seed=0), order_col="position", min_clicks=5, feature_dim=4)
    gym_check_env(env)
    sb3_check_env(env, warn=True)


@pytest.mark.parametrize(("env_id", "n_items"), [("sb3_pgra/Tutorials-v0", 1498), ("sb3_pgra/SoftwareTools-v0", 1843)])
def test_registered_domains_are_sized_like_the_papers(env_id, n_items):
    env = gym.make(env_id)
    assert env.action_space.n == n_items
    rewards = env.unwrapped.model.rewards
    assert (rewards > 0).sum() == round(0.05 * n_items) and rewards.max() == 100.0
    assert env.unwrapped.model.item_clicks.min() >= 100  # every item survives the paper's filter
    env.reset(seed=0)
    assert env.observation_space.contains(env.step(0)[0])
    assert gym.make(env_id).unwrapped.model is env.unwrapped.model  # built once per process


def test_the_dense_domain_rewards_every_item_by_the_papers_rule_and_keeps_its_user():
    dense = gym.make("sb3_pgra/TutorialsChoice-v0", repeats="log", reward_fraction=1.0).unwrapped
    paper = gym.make("sb3_pgra/TutorialsChoice-v0", repeats="log").unwrapped
    domain = DOMAINS["Tutorials"]
    depth = synthetic_item_structure(domain.n_items, domain.n_groups, domain.seed)["depth"]
    expected = 100.0 * depth.loc[dense.model.item_ids].to_numpy() / depth.max()  # every item paid by its depth
    np.testing.assert_allclose(dense.model.rewards, expected)
    paid = paper.model.rewards > 0  # the paper's 5% are the deepest, paid alike in both
    assert paid.sum() == 75 and (dense.model.rewards > 0).sum() == (depth > 0).sum()
    np.testing.assert_array_equal(dense.model.rewards[paid], paper.model.rewards[paid])
    assert dense.response is paper.response  # the same calibrated user: only the rewards differ
    np.testing.assert_array_equal(dense.model.features, paper.model.features)
    np.testing.assert_array_equal(dense.model.clicks, paper.model.clicks)
    with pytest.raises(ValueError, match="reward_fraction must be in"):
        gym.make("sb3_pgra/Tutorials-v0", reward_fraction=0.0)


def test_registered_ids_in_vec_envs_and_subprocesses():
    venv = make_vec_env("sb3_pgra:sb3_pgra/Tutorials-v0", n_envs=2, seed=0)
    assert venv.action_space.n == 1498
    venv.reset()
    venv.step(np.array([0, 1]))
    sub = make_vec_env("sb3_pgra:sb3_pgra/SoftwareTools-v0", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    try:
        assert sub.action_space.n == 1843
        sub.reset()
        assert sub.step(np.array([0, 1]))[0].shape == (2, 32)
    finally:
        sub.close()


def test_tutorials_reward_the_deepest_items_and_software_the_session_ends():
    tutorials = gym.make("sb3_pgra/Tutorials-v0").unwrapped.model
    depth = synthetic_item_structure(1498, 75, DOMAINS["Tutorials"].seed)["depth"].to_numpy()
    assert depth[tutorials.rewards > 0].min() >= np.sort(depth)[-75] and tutorials.rewards[depth == depth.max()].min() == 100.0
    software = gym.make("sb3_pgra/SoftwareTools-v0").unwrapped.model
    ends = np.bincount(software.clicks[np.r_[software.session_starts[1:], len(software.clicks)] - 1], minlength=1843)
    assert software.rewards.argmax() == ends.argmax() and ends[software.rewards > 0].min() >= np.sort(ends)[-92]


def test_envs_built_from_a_logs_env_kwargs_keep_its_settings():
    log = synthetic_click_log(60, 500, seed=0)
    recommender = NGramRecommenderEnv.from_log(log, order_col="position", min_clicks=5, feature_dim=4, max_steps=5,
                                               acceptance_boost=10.0, acceptance_floor=0.1)  # fmt: skip
    venv = make_vec_env(NGramRecommenderEnv, n_envs=2, seed=0, env_kwargs=recommender.env_kwargs)
    assert venv.get_attr("max_steps") == [5, 5] and venv.get_attr("acceptance_boost") == [10.0, 10.0]
    assert venv.get_attr("acceptance_floor") == [0.1, 0.1] and venv.get_attr("model")[1] is recommender.model


def test_a_followed_recommendation_pays_one_and_a_click_alone_nothing():
    log = synthetic_click_log(60, 500, seed=0)
    env = NGramRecommenderEnv.from_log(log, order_col="position", min_clicks=5, feature_dim=4, reward="followed",
                                       rewards="session_end", acceptance_floor=0.0, acceptance_boost=1.0)  # fmt: skip
    assert env.model.rewards.max() == 100.0 and not env.click_rewards.any() and env.follow_reward == 1.0
    env.reset(seed=0)
    paid = {True: [], False: []}
    for step in range(400):  # with α = 1 and ε = 0 the user follows as often as the log would click the item anyway
        likely = int(np.argmax(env.next_event_distribution()[:-1]))
        action = likely if step % 2 else int(env.np_random.integers(env.action_space.n))
        _, reward, terminated, truncated, info = env.step(action)
        if info["clicked"] >= 0:  # a click (not the end): paid 1 exactly when it was the recommended item
            paid[info["accepted"]].append(reward)
        if terminated or truncated:
            env.reset()
    assert set(paid[True]) == {1.0} and set(paid[False]) == {0.0} and min(map(len, paid.values())) >= 20
    copy = make_vec_env(NGramRecommenderEnv, n_envs=1, seed=0, env_kwargs=env.env_kwargs)
    assert copy.get_attr("reward") == ["followed"]
    item = NGramRecommenderEnv(env.model)
    assert item.follow_reward == 0.0 and item.click_rewards is env.model.rewards
    with pytest.raises(ValueError, match=r"reward must be one of \('item', 'followed'\), got 'click'"):
        NGramRecommenderEnv(env.model, reward="click")


def test_user_features_are_matched_by_item_id_not_by_row_position():
    table = pd.DataFrame({"f": [30.0, 10.0, 20.0]}, index=["c", "a", "b"])  # not in action order
    model = model_of(clicks("abc", "cab"), features=table)
    np.testing.assert_allclose(model.features[:, 0] * 30.0 / model.features[:, 0].max(), [10.0, 20.0, 30.0])


def test_interleaved_sessions_without_an_order_column_keep_file_order_within_each():
    sessions = ("abcab", "cbacb")
    ordered = clicks(*sessions)
    interleaved = ordered.sort_values(["t", "session"], kind="stable")  # s0, s1, s0, s1, ...
    a = model_of(ordered.drop(columns="t"), order_col=None)
    b = model_of(interleaved.drop(columns="t"), order_col=None)
    np.testing.assert_array_equal(a.ngram.counts, b.ngram.counts)
    np.testing.assert_array_equal(a.ngram.counts, model_of(ordered).ngram.counts)


def test_the_echo_variant_observes_the_last_recommended_item_and_logs_like_it():
    features = {"a": [1.0], "b": [2.0], "c": [3.0]}
    model = model_of(clicks("abc", "ab"), features=features)
    env = NGramRecommenderEnv(model, acceptance_floor=1.0, echo_recommendation=True)
    assert isinstance(env.observation_space, gym.spaces.Dict) and env.observation_space["recommended"].n == 4
    obs, _ = env.reset(seed=0)
    assert obs["recommended"] == 3  # K: nothing recommended yet
    np.testing.assert_array_equal(obs["context"], [0, 0])
    obs = env.step(B)[0]
    assert obs["recommended"] == B
    np.testing.assert_array_equal(obs["context"], [0, 2])  # followed: the plain env's state beside the echo
    data = env.logged_transitions()
    plain = model.logged_transitions()
    np.testing.assert_array_equal(data.observations["context"], plain.observations)
    np.testing.assert_array_equal(data.next_observations["context"], plain.next_observations)
    np.testing.assert_array_equal(data.next_observations["recommended"], data.actions)  # each logged click was "recommended"
    np.testing.assert_array_equal(data.observations["recommended"], [3, A, B, 3, A])  # the click before (K at a start)
    rebuilt = NGramRecommenderEnv(**env.env_kwargs)
    assert rebuilt.echo_recommendation and rebuilt.observation_space == env.observation_space
    gym_check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=True)


@pytest.mark.parametrize(
    "times",
    [
        ["9:00", "10:00", "11:00", "12:00"],  # as text, "10:00" < "9:00"
        ["9", "10", "11", "12"],  # positions as text
        list(pd.to_datetime(["2024-05-01 09:00", "2024-05-01 10:00", "2024-05-01 11:00", "2024-05-01 12:00"])),
        list(pd.date_range("2024-05-01 09:00", periods=4, freq="h", tz="Europe/Paris")),
    ],
)
def test_order_columns_of_text_and_datetimes_sort_by_time_not_as_text(times, tmp_path):
    shuffled = pd.DataFrame({"session": ["s"] * 4, "time": times, "item": list("abcd")}).iloc[[2, 0, 3, 1]]
    expected = model_of(clicks("abcd"), min_clicks=1)
    for log in (shuffled, tmp_path / "log.csv"):
        if not isinstance(log, pd.DataFrame):
            shuffled.to_csv(log, index=False)  # read back as text
        model = model_of(log, order_col="time", min_clicks=1)
        np.testing.assert_array_equal(model.clicks, expected.clicks)
    with pytest.raises(ValueError, match="order_col 'time' holds values that are neither numbers nor dates"):
        model_of(shuffled.assign(time=["x", "y", "z", "w"]), order_col="time", min_clicks=1)


def test_log_files_that_are_missing_empty_or_unreadable_say_so(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match=r"'.*clicks\.csv' does not exist"):
        model_of(tmp_path / "clicks.csv")
    from sb3_pgra.envs.click_model import _read_file

    assert _read_file("https://example.org/clicks.csv") is None  # a URL is pandas' to open: no local checks
    (tmp_path / "empty.csv").write_bytes(b"")
    with pytest.raises(ValueError, match="is an empty file"):
        model_of(tmp_path / "empty.csv")
    log = clicks("abc", "ab", "bca", "cab")
    log.to_parquet(tmp_path / "log.parquet")  # the [parquet] extra's pyarrow, in the dev install
    np.testing.assert_array_equal(model_of(tmp_path / "log.parquet").ngram.counts, model_of(log).ngram.counts)

    def no_engine(*args, **kwargs):
        raise ImportError("Unable to find a usable engine; tried using: 'pyarrow', 'fastparquet'.")

    monkeypatch.setattr(pd, "read_parquet", no_engine)
    with pytest.raises(ImportError, match=r"pip install 'sb3-pgra\[parquet\]'"):
        model_of(tmp_path / "log.parquet")


def test_the_default_feature_width_fits_small_catalogues():
    model = build_click_model(clicks("abcd", "bcda", "cdab"), order_col="t", min_clicks=1)  # 4 items < 16
    assert model.features.shape == (4, 4)
    assert build_click_model(synthetic_click_log(60, 500, seed=0), order_col="position", min_clicks=1).features.shape[1] == 16


def test_without_the_recsys_extra_the_recommender_side_names_it(monkeypatch):
    import sys

    import gymnasium as gym

    import sb3_pgra.envs

    for name in [module for module in sys.modules if module.startswith("sb3_pgra.envs.")]:
        if name.removeprefix("sb3_pgra.envs.") in {"click_logs", "click_model", "recommender", "responses", "planning"}:
            monkeypatch.delitem(sys.modules, name)  # imported afresh, without pandas
    monkeypatch.setitem(sys.modules, "pandas", None)
    hint = r'need pandas, which the recsys extra installs: pip install "sb3-pgra\[recsys\]"'
    with pytest.raises(ModuleNotFoundError, match=hint):
        sb3_pgra.envs.NGramRecommenderEnv  # noqa: B018 (the attribute access is the import)
    with pytest.raises(ModuleNotFoundError, match=hint):
        gym.make("sb3_pgra/Tutorials-v0")
    gym.make("sb3_pgra/Maze4-v0").close()  # the Maze needs neither


def test_action_of_finds_text_ids_and_refuses_unknown_or_mistyped_ones():
    env = NGramRecommenderEnv.from_log(clicks("abc", "cab"), "session", "item", "t", n=2, min_clicks=0, feature_dim=1)
    assert [env.action_of(item) for item in "abc"] == [A, B, C]
    for unknown in ("0", "bb", "z", 5, ["a"]):  # before the first, between two, past the last, another type, unhashable
        with pytest.raises(KeyError):
            env.action_of(unknown)
    mixed = NGramRecommenderEnv.from_log(
        pd.DataFrame({"session": [0, 0, 0, 1, 1], "item": [2, "x", 1, "x", 2]}), min_clicks=0, feature_dim=1
    )
    assert [mixed.action_of(item) for item in mixed.item_ids] == [0, 1, 2] and mixed.action_of("x") == 2
    narrow = NGramRecommenderEnv(dataclasses.replace(model_of(clicks("ab", "ba"), n=2), item_ids=np.array([10, 20], np.int32)))
    assert narrow.action_of(20) == 1 and narrow.action_of(np.int64(10)) == 0 and narrow.action_of(20.0) == 1


def test_ngrams_of_a_catalogue_whose_pair_keys_would_overflow_64_bits():
    # (K + 1)^3 > 2^62 at K = 2 * 10^6: the (context, next) pairs are keyed by the context's rank instead.
    n_items, top = 2_000_000, 1_999_999
    items = np.array([top, 5, top, 5, 7, top, 5], dtype=np.int64)  # sessions "top 5 top", "5 7 top 5"
    ngram = _count_ngrams(items, np.array([0, 3]), np.array([3, 4]), n_items, 3, 1)
    assert ngram.distribution([top, 5])[[top, 7]].tolist() == [1 / 2, 0.0] and ngram.distribution([top, 5])[-1] == 1 / 2
    assert ngram.distribution([5, 7])[top] == 1.0 and ngram.distribution([7, top])[5] == 1.0
    assert ngram.distribution([n_items, n_items])[[top, 5]].tolist() == [1 / 2, 1 / 2]  # the sessions' first clicks
    with pytest.raises(ValueError, match="overflows the 64-bit context keys"):
        _count_ngrams(items, np.array([0]), np.array([7]), 10**7, 4, 1)


def test_next_events_drawn_by_integer_search_match_the_float_inversion():
    ngram = model_of(synthetic_click_log(40, 300, seed=2), order_col="position", min_clicks=0).ngram
    rng = np.random.default_rng(0)
    for row, token, uniform in zip(rng.integers(len(ngram.indptr) - 1, size=300), rng.integers(41, size=300), rng.random(300)):
        count, below = ngram.count(row, token)
        value = uniform * (ngram.total(row) - count)
        value += count if value >= below else 0
        lo, hi = ngram.indptr[row], ngram.indptr[row + 1]
        expected = ngram.next_tokens[lo + np.searchsorted(ngram.cum_counts[lo:hi].astype(float), value, side="right")]
        assert ngram.sample_excluding(row, token, uniform) == expected


def test_a_subset_of_logged_windows_is_the_seeded_sample_of_all_of_them():
    model = model_of(synthetic_click_log(30, 200, seed=4), order_col="position", min_clicks=0, n=4)
    everything = model.logged_windows()
    picked = np.sort(np.random.default_rng(9).choice(len(everything), size=150, replace=False))
    np.testing.assert_array_equal(model.logged_windows(150, seed=9), everything[picked])
    # Each window is its click's 3 predecessors in the session, start tokens before the first
    first = model.session_starts[1]
    np.testing.assert_array_equal(everything[first], [model.ngram.end] * 3 + [model.clicks[first]])
    np.testing.assert_array_equal(everything[first + 2], [model.ngram.end, *model.clicks[first : first + 3]])

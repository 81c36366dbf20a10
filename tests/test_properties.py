"""Rules that hold for every input, checked on many drawn by hypothesis."""

from unittest import mock

import numpy as np
import pandas as pd
from conftest import CounterEnv
from gymnasium import spaces
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_pgra import ActionRepresentation, VecActionEmbedding
from sb3_pgra.envs.click_model import build_click_model

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FAST
@given(
    n_actions=st.integers(1, 60),
    dim=st.integers(1, 4),
    batch=st.integers(1, 9),
    chunk=st.integers(1, 70),
    metric=st.sampled_from(["euclidean", "dot"]),
    seed=st.integers(0, 2**16),
)
def test_mapping_and_neighbours_equal_brute_force_for_any_table_batch_and_chunk(n_actions, dim, batch, chunk, metric, seed):
    rng = np.random.default_rng(seed)
    table = rng.uniform(-1, 1, (n_actions, dim)).astype(np.float32)
    if n_actions > 2:
        table[1] = table[0]  # a tie: the lowest id wins
    rep = ActionRepresentation(spaces.Box(-1, 1, (2,)), n_actions, dim, metric=metric, initial_embeddings=table)
    table = rep.action_embeddings().detach().numpy().astype(np.float64)
    queries = rng.uniform(-2, 2, (batch, dim)).astype(np.float32)
    if metric == "euclidean":
        scores = -((queries[:, None, :].astype(np.float64) - table[None]) ** 2).sum(axis=2)
    else:
        scores = queries.astype(np.float64) @ table.T
    with mock.patch("sb3_pgra.row_search.mapping_chunk", lambda _: chunk):
        mapped = rep.map_to_actions(queries).numpy()
        k = min(3, n_actions)
        nearest = rep.nearest_actions(queries, k).numpy()
    best = scores.max(axis=1, keepdims=True)
    # Float32 scores may order near-ties differently from float64: accept any action within 1e-5 of the best,
    # and among exact ties the lowest id.
    assert (scores[np.arange(batch), mapped] >= best[:, 0] - 1e-5).all()
    exact = (scores == best).sum(axis=1) > 1
    assert (mapped[exact] <= np.argmax(scores[exact] == best[exact], axis=1)).all() or not exact.any()
    kth = np.sort(scores, axis=1)[:, -k]
    assert (np.take_along_axis(scores, nearest, axis=1) >= kth[:, None] - 1e-5).all()
    assert all(len(set(row)) == k for row in nearest.tolist())


@FAST
@given(
    n_actions=st.integers(1, 80),
    batch=st.integers(1, 6),
    chunk=st.integers(1, 30),
    valid_share=st.floats(0.02, 1.0),
    seed=st.integers(0, 2**16),
)
def test_masked_mapping_is_a_nearest_valid_action_for_any_mask_density(n_actions, batch, chunk, valid_share, seed):
    # Both masked paths (the bounded search of the best blocks, and the masked pass for dense masks
    # or rows it cannot settle), with near-ties across blocks.
    rng = np.random.default_rng(seed)
    table = rng.uniform(-1, 1, (n_actions, 2)).astype(np.float32)
    table[n_actions // 2 :: 7] = table[0]  # near-ties with row 0 in later blocks (tanh may round copies apart)
    rep = ActionRepresentation(spaces.Box(-1, 1, (2,)), n_actions, 2, initial_embeddings=table)
    table = rep.action_embeddings().detach().numpy().astype(np.float64)
    queries = np.concatenate([table[:1], rng.uniform(-1.5, 1.5, (batch, 2))]).astype(np.float32)
    masks = rng.random((batch + 1, n_actions)) < valid_share
    masks[np.arange(batch + 1), rng.integers(n_actions, size=batch + 1)] = True
    distances = ((queries[:, None, :].astype(np.float64) - table[None]) ** 2).sum(axis=2)
    distances[~masks] = np.inf
    with mock.patch("sb3_pgra.row_search.mapping_chunk", lambda _: chunk):
        mapped = rep.map_to_actions(queries, masks).numpy()
    assert masks[np.arange(batch + 1), mapped].all()
    best = distances.min(axis=1)
    assert (distances[np.arange(batch + 1), mapped] <= best + 1e-5).all()


@FAST
@given(lengths=st.lists(st.integers(1, 5), min_size=1, max_size=4), steps=st.integers(1, 12), as_dict=st.booleans())
def test_recorded_transitions_are_what_the_envs_did_for_any_episode_ends(lengths, steps, as_dict):
    def make(length):
        env = CounterEnv(n_actions=3, length=length)
        return DictCounter(env) if as_dict else env

    venv = DummyVecEnv([lambda length=length: make(length) for length in lengths])
    wrapper = VecActionEmbedding(venv, initial_embeddings=np.array([[-1.0], [0.0], [1.0]], dtype=np.float32))
    wrapper.recording = True
    wrapper.reset()
    rng = np.random.default_rng(0)
    for _ in range(steps):
        wrapper.step(rng.uniform(-1.5, 1.5, (len(lengths), 1)).astype(np.float32))
    recorded = wrapper.pop_recorded().transitions
    obs, next_obs = recorded.observations, recorded.next_observations
    if as_dict:
        obs, next_obs = obs["counter"], next_obs["counter"]
    assert recorded.size == steps * len(lengths)
    # Within an episode s' is s one step on; the last step of an episode ends at [episode, length]
    np.testing.assert_array_equal(next_obs[:, 0], obs[:, 0])
    np.testing.assert_array_equal(next_obs[:, 1], obs[:, 1] + 1)
    ends = np.tile(lengths, steps)
    assert (next_obs[:, 1] <= ends).all()


class DictCounter(CounterEnv):
    """CounterEnv with Dict observations."""

    def __init__(self, inner: CounterEnv):
        super().__init__(n_actions=3, length=inner.length)
        self.observation_space = spaces.Dict({"counter": self.observation_space})

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed)
        return {"counter": obs}, info

    def step(self, action):
        obs, *rest = super().step(action)
        return {"counter": obs}, *rest


@FAST
@given(seed=st.integers(0, 2**16), n=st.integers(2, 3))
def test_a_log_with_an_order_column_gives_one_model_whatever_its_row_order(seed, n):
    rows = [
        (f"s{i}", t, item) for i, session in enumerate(["abcab", "cbacbb", "aab", "bcca"]) for t, item in enumerate(session)
    ]
    log = pd.DataFrame(rows, columns=["session", "t", "item"])
    shuffled = log.sample(frac=1.0, random_state=seed)
    a = build_click_model(log, order_col="t", n=n, min_clicks=0, feature_dim=2)
    b = build_click_model(shuffled, order_col="t", n=n, min_clicks=0, feature_dim=2)
    np.testing.assert_array_equal(a.ngram.counts, b.ngram.counts)
    np.testing.assert_array_equal(a.item_ids, b.item_ids)
    np.testing.assert_allclose(a.features, b.features, atol=1e-6)

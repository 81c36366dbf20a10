import warnings

import numpy as np
import pytest
import torch as th
from conftest import CounterEnv, maze_venv
from gymnasium.wrappers import TimeLimit
from stable_baselines3 import DDPG, TD3
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

from sb3_pgra import ActionRepresentationCallback, EmbeddingTD3Policy, PGRATD3Policy, VecActionEmbedding

NOISE = NormalActionNoise(np.zeros(2), np.full(2, 0.3))


def ddpg(env, **kwargs):
    kwargs.setdefault("learning_starts", 16)
    return DDPG(PGRATD3Policy, env, action_noise=NOISE, policy_kwargs=dict(net_arch=[32, 32], **kwargs.pop("policy", {})),
                batch_size=32, **kwargs)  # fmt: skip


def test_refuses_an_env_without_the_wrapper_and_bad_k():
    with pytest.raises(TypeError, match="Wrap the env first"):
        TD3(PGRATD3Policy, make_vec_env("Pendulum-v1"))
    env = VecActionEmbedding(maze_venv(4), embedding_dim=2, action_bound=1.0)
    with pytest.raises(ValueError, match="knn_k must be between 1 and the number of actions"):
        ddpg(env, policy=dict(knn_k=17))


def test_warns_when_the_action_box_is_wider_than_the_table():
    with pytest.warns(UserWarning, match="action_bound=1.0"):
        TD3(PGRATD3Policy, VecActionEmbedding(maze_venv(4), embedding_dim=2))


@pytest.mark.parametrize("algo", [DDPG, TD3])
def test_owns_one_table_that_only_the_callback_trains(algo):
    env = VecActionEmbedding(maze_venv(4), embedding_dim=2, action_bound=1.0)
    model = algo(PGRATD3Policy, env, learning_starts=16, batch_size=32, policy_kwargs=dict(net_arch=[32]))
    assert PGRATD3Policy is EmbeddingTD3Policy
    assert model.policy.action_representation is env.action_representation
    table = model.policy.action_representation.action_embeddings().detach().clone()
    model.learn(64)
    th.testing.assert_close(model.policy.action_representation.action_embeddings(), table)
    model.learn(200, callback=ActionRepresentationCallback(initial_phase_steps=500, batch_size=64))
    assert not th.allclose(model.policy.action_representation.action_embeddings(), table)


@pytest.mark.parametrize("knn_k", [1, 4])
def test_off_policy_tuples_are_exact_through_termination_and_truncation(knn_k):
    """Episodes of length 3 truncated at 2 steps (sub-env 0) or terminated at 3 (sub-env 1)."""
    venv = DummyVecEnv([lambda: TimeLimit(CounterEnv(length=3), 2), lambda: CounterEnv(length=3)])
    env = VecActionEmbedding(venv, embedding_dim=2, action_bound=1.0)
    model = ddpg(env, policy=dict(knn_k=knn_k), train_freq=3)
    callback = ActionRepresentationCallback(initial_phase_steps=0, batch_size=10_000)  # records, never trains
    model.learn(60, callback=callback)
    data = callback.buffer.contents()
    assert data.size == model.num_timesteps == 60
    np.testing.assert_array_equal(data.next_observations[:, 0], data.observations[:, 0])  # never the next reset
    np.testing.assert_array_equal(data.next_observations[:, 1], data.observations[:, 1] + 1)
    steps = data.observations.reshape(-1, 2, 2)[:, :, 1]  # (time, sub-env): step index in the episode
    assert steps[:, 0].max() == 1 and steps[:, 1].max() == 2
    # The replay buffer's embedding of every step maps to the action the env executed.
    stored = model.replay_buffer.actions[: model.replay_buffer.pos].reshape(-1, 2)
    np.testing.assert_array_equal(env.embeddings_to_actions(stored), data.actions)
    timeouts = model.replay_buffer.timeouts[: model.replay_buffer.pos]
    assert timeouts[:, 0].sum() == 15 and timeouts[:, 1].sum() == 0  # SB3 still tells truncation apart


@pytest.mark.parametrize("bound", [1.0, 2.0])  # the actor's [-1, 1] is the action box [-bound, bound]
def test_knn_refinement_picks_the_critic_best_of_the_k_nearest_rows(bound):
    env = VecActionEmbedding(maze_venv(8), embedding_dim=2, action_bound=bound)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a box wider than the table: warned about, and still correct
        model = ddpg(env, policy=dict(knn_k=5))
    policy = model.policy
    obs = th.as_tensor(np.random.default_rng(0).uniform(size=(32, 2)), dtype=th.float32)
    with th.no_grad():
        proposal = policy.actor(obs)
        chosen = policy._predict(obs)
        table = policy.action_representation.action_embeddings()
        for i in range(len(obs)):
            distances = ((table - proposal[i] * bound) ** 2).sum(dim=1)  # rows live in the action box
            candidates = th.argsort(distances)[:5]
            values = policy.critic.q1_forward(obs[i].expand(5, 2), table[candidates] / bound).flatten()
            th.testing.assert_close(chosen[i], table[candidates[values.argmax()]] / bound)
    assert not th.allclose(chosen, proposal)  # refinement changed the actions


def test_subproc_and_vec_normalize():
    venv = make_vec_env("sb3_pgra:sb3_pgra/Maze4-v0", n_envs=2, vec_env_cls=SubprocVecEnv)
    try:
        env = VecNormalize(VecActionEmbedding(venv, embedding_dim=2, action_bound=1.0))
        model = ddpg(env)
        callback = ActionRepresentationCallback(initial_phase_steps=600, batch_size=64)
        model.learn(200, callback=callback)
        sample = callback.buffer.contents()
        assert sample.observations.min() >= 0.0 and sample.observations.max() <= 1.0  # raw Maze positions
        assert callback.buffer.contents().size == 600 + 200
    finally:
        env.close()

"""A seed reproduces a run exactly, in the README's order (wrapper first, then the seeded model)."""

import numpy as np
import pytest
import torch as th
from stable_baselines3 import A2C, DDPG
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from sb3_pgra import ActionRepresentationCallback, PGRAPolicy, PGRATD3Policy, VecActionEmbedding


def seeded_run(vec_env_cls, algorithm) -> tuple[np.ndarray, float, list[float], np.ndarray]:
    venv = make_vec_env("sb3_pgra:sb3_pgra/Maze4-v0", n_envs=2, seed=0, vec_env_cls=vec_env_cls)
    env = VecActionEmbedding(venv, embedding_dim=2, action_bound=1.0)  # drawn before the model seeds torch
    if algorithm is A2C:
        model = A2C(PGRAPolicy, env, n_steps=5, seed=0)
    else:
        noise = NormalActionNoise(np.zeros(2), np.full(2, 0.5))
        model = DDPG(PGRATD3Policy, env, learning_starts=100, action_noise=noise, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps=1000)
    model.learn(300, callback=callback)
    eval_env = VecActionEmbedding(
        make_vec_env("sb3_pgra/Maze4-v0", n_envs=1, seed=1), action_representation=model.policy.action_representation
    )
    returns, _ = evaluate_policy(model, eval_env, n_eval_episodes=2, return_episode_rewards=True)
    parameters = th.nn.utils.parameters_to_vector(model.policy.parameters()).detach().numpy()
    env.close()
    table = model.policy.action_representation.action_embeddings().detach().numpy()
    return table, callback.initial_phase_stats["loss"], returns, parameters


@pytest.mark.parametrize("vec_env_cls", [DummyVecEnv, SubprocVecEnv])
@pytest.mark.parametrize("algorithm", [A2C, DDPG])
def test_the_same_seed_gives_the_same_run(vec_env_cls, algorithm):
    first = seeded_run(vec_env_cls, algorithm)
    th.rand(17)  # whatever the global RNG did in between
    np.random.default_rng().random()
    second = seeded_run(vec_env_cls, algorithm)
    np.testing.assert_array_equal(first[0], second[0])  # the table
    assert first[1] == second[1] and first[2] == second[2]  # the initial phase's loss, the evaluation returns
    np.testing.assert_array_equal(first[3], second[3])  # every policy parameter, table and ĝ included

"""End-to-end: PG-RA really learns the Maze. The fast one runs in CI; `-m slow` runs the rest."""

import gymnasium as gym
import pytest
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.utils import set_random_seed

from sb3_pgra import ActionRepresentationCallback, FourierFeaturesExtractor, PGRAPolicy, VecActionEmbedding

# The Maze defaults we ship (benchmarks/hyperparams.yml).
POLICY_KWARGS = dict(features_extractor_class=FourierFeaturesExtractor, log_std_init=0.239)


def success_rate(policy, n_actuators: int, episodes: int = 10) -> float:
    env = gym.make(f"sb3_pgra/Maze{n_actuators}-v0")
    successes = 0
    for episode in range(episodes):
        obs, _ = env.reset(seed=episode)
        terminated = truncated = False
        while not (terminated or truncated):
            obs, _, terminated, truncated, _ = env.step(policy.predict_discrete(obs))
        successes += terminated
    return successes / episodes


def train(algorithm, n_actuators: int, steps: int, seed: int = 0, **kwargs):
    set_random_seed(seed)  # the initial table too: the runs below are then those of the benchmark grid
    env = VecActionEmbedding(make_vec_env(f"sb3_pgra/Maze{n_actuators}-v0", n_envs=8, seed=seed), embedding_dim=2)
    model = algorithm(PGRAPolicy, env, seed=seed, policy_kwargs=POLICY_KWARGS, **kwargs)
    model.learn(steps, callback=ActionRepresentationCallback(freeze=True))
    return model


def test_a2c_pgra_reaches_the_goal_on_maze4():
    # Measured: 0-20% success after 30k steps; after 120k, 100% on seeds 0-3. Uniformly random
    # actions succeed in about 4% of episodes, so a broken PG-RA stays far below the bar.
    model = train(A2C, 4, 120_000)
    assert success_rate(model.policy, 4) >= 0.5


@pytest.mark.slow
@pytest.mark.parametrize("algorithm, steps, kwargs", [(A2C, 200_000, {}), (PPO, 300_000, {"n_steps": 256, "batch_size": 256})])
def test_pgra_reaches_the_goal_on_maze8(algorithm, steps, kwargs):
    # Seed 0 reached 100% by 60k (A2C) and 120k (PPO) steps in the 2^8 grid of benchmarks/RESULTS.md
    # ("Maze-2^4 and 2^8: 300k steps, 5 seeds, all seven algorithms").
    model = train(algorithm, 8, steps, **kwargs)
    assert success_rate(model.policy, 8) >= 0.8

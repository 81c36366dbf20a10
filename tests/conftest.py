import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env

from sb3_pgra import VecActionEmbedding


@pytest.fixture(autouse=True)
def _single_thread():
    th.set_num_threads(1)


def maze_venv(n_actuators: int = 4, n_envs: int = 2, seed: int = 0, **kwargs):
    return make_vec_env(f"sb3_pgra/Maze{n_actuators}-v0", n_envs=n_envs, seed=seed, **kwargs)


@pytest.fixture
def maze4_env():
    return VecActionEmbedding(maze_venv(4), embedding_dim=2)


def random_obs_space(dim: int = 3) -> spaces.Box:
    return spaces.Box(-1.0, 1.0, shape=(dim,), dtype=np.float32)


class CounterEnv(gym.Env):
    """Deterministic: obs = [episode index, step index]; terminates after `length` steps."""

    def __init__(self, n_actions: int = 6, length: int = 3):
        self.action_space = spaces.Discrete(n_actions)
        self.observation_space = spaces.Box(0.0, 1e6, shape=(2,), dtype=np.float32)
        self.length = length
        self.episode = -1
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode += 1
        self.t = 0
        return np.array([self.episode, 0], dtype=np.float32), {}

    def step(self, action):
        self.t += 1
        return np.array([self.episode, self.t], dtype=np.float32), 0.0, self.t >= self.length, False, {}

"""
A user's own env, as issue 26 describes the one a newcomer tried: ``Discrete(n)`` actions, each a
fixed random 2-D move, a reward at a target. The benchmark's ``moves<n>`` (e.g. ``moves2000``).

Designed from that description and committed before any learner ran on it: the agent starts at
(0.1, 0.1) in the unit square; action ``a`` moves it by ``d_a``, drawn once per env (``seed``)
uniformly in the disk of radius ``move_radius``, the position clipped to the square; reaching the
target disk (centre (0.9, 0.9), radius 0.1) ends the episode with reward 10, every other step
costs 0.01, and an episode is cut at 100 steps. The best policy crosses in about 11 steps
(return ≈ 9.9); the true moves are ``action_features`` (the fixed-table baseline's table, and what
a learned table's R² is measured against).
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_pgra.envs.actions import check_discrete_action

START = (0.1, 0.1)
TARGET, TARGET_RADIUS = (0.9, 0.9), 0.1
ENV_ID = "sb3_pgra_benchmarks/RandomMoves-v0"
MAX_EPISODE_STEPS = 100


class RandomMovesEnv(gym.Env):
    """
    :param n_actions: Number of discrete actions
    :param move_radius: Largest move
    :param moves_seed: Seeds the moves (fixed for the env's life, whatever ``reset(seed=...)``)
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}  # type: ignore[misc]

    def __init__(self, n_actions: int = 2000, move_radius: float = 0.1, moves_seed: int = 0):
        if n_actions < 2:
            raise ValueError(f"n_actions must be at least 2, got {n_actions}.")
        rng = np.random.default_rng(moves_seed)
        radius = move_radius * np.sqrt(rng.random(n_actions))  # uniform in the disk
        angle = rng.uniform(0.0, 2.0 * np.pi, n_actions)
        self.moves = np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])
        self.move_radius = float(move_radius)
        self.action_space = spaces.Discrete(n_actions)
        self.observation_space = spaces.Box(0.0, 1.0, shape=(2,), dtype=np.float32)
        self._position = np.array(START)

    @property
    def action_features(self) -> np.ndarray:
        """The true moves, scaled to [-1, 1]: the a-priori table, and the structure a learned one should find."""
        return self.moves / self.move_radius

    action_displacements = action_features  # the name the benchmark's table R² reads

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._position = np.array(START)
        return self._position.astype(np.float32), {}

    def step(self, action: int):
        check_discrete_action(action, self.action_space)
        self._position = np.clip(self._position + self.moves[int(action)], 0.0, 1.0)
        reached = bool(np.hypot(*(self._position - TARGET)) <= TARGET_RADIUS)
        return self._position.astype(np.float32), 10.0 if reached else -0.01, reached, False, {"is_success": reached}


def register() -> None:
    """Register :data:`ENV_ID` (``n_actions`` and the rest as ``gym.make`` kwargs)."""
    if ENV_ID not in gym.registry:
        gym.register(ENV_ID, entry_point=RandomMovesEnv, max_episode_steps=MAX_EPISODE_STEPS)


register()

"""Action masks in sb3-contrib's convention: the nearest valid row, never a masked action."""

import gymnasium as gym
import numpy as np
import pytest
from conftest import maze_venv
from gymnasium import spaces
from sb3_contrib.common.wrappers import ActionMasker
from stable_baselines3 import A2C
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from sb3_pgra import ActionRepresentation, ActionRepresentationCallback, PGRAPolicy, VecActionEmbedding


class RandomlyMaskedEnv(gym.Env):
    """Discrete(20); a fresh random set of valid actions every step; a masked action raises."""

    def __init__(self, seed: int = 0):
        self.action_space = spaces.Discrete(20)
        self.observation_space = spaces.Box(0.0, 1.0, shape=(2,), dtype=np.float32)
        self.rng = np.random.default_rng(seed)
        self.valid = np.ones(20, dtype=bool)

    def _draw(self):
        self.valid = self.rng.random(20) < 0.2
        self.valid[self.rng.integers(20)] = True  # at least one
        return self.rng.random(2).astype(np.float32)

    def action_masks(self) -> np.ndarray:
        return self.valid.copy()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self._draw(), {}

    def step(self, action):
        if not self.valid[action]:
            raise ValueError(f"masked action {action} executed")
        return self._draw(), 0.0, False, False, {}


def test_masked_mapping_is_the_nearest_valid_row():
    rng = np.random.default_rng(0)
    rep = ActionRepresentation(spaces.Box(0, 1, (2,)), 50, 2)
    table = rep.action_embeddings().detach().numpy()
    queries = rng.uniform(-1, 1, (200, 2)).astype(np.float32)
    masks = rng.random((200, 50)) < 0.1
    masks[np.arange(200), rng.integers(50, size=200)] = True
    distances = ((queries[:, None, :] - table[None]) ** 2).sum(axis=2)
    expected = np.where(masks, distances, np.inf).argmin(axis=1)
    np.testing.assert_array_equal(rep.map_to_actions(queries, masks).numpy(), expected)
    nearest = rep.nearest_actions(queries, 1, masks).numpy()[:, 0]
    np.testing.assert_array_equal(nearest, expected)
    with pytest.raises(ValueError, match=r"Every action is masked in row\(s\) \[3\]"):
        rep.map_to_actions(queries[:5], np.where(np.arange(5)[:, None] == 3, False, masks[:5]))
    with pytest.raises(ValueError, match="one flag per action"):
        rep.map_to_actions(queries[:2], masks[:2, :10])


@pytest.mark.parametrize("vec_env_cls", [DummyVecEnv, SubprocVecEnv])
def test_the_wrapper_never_executes_a_masked_action(vec_env_cls):
    venv = vec_env_cls([lambda seed=seed: RandomlyMaskedEnv(seed) for seed in range(3)])
    env = VecActionEmbedding(venv, embedding_dim=2)
    env.action_representation.fitted.fill_(True)  # a table as after an initial phase
    assert env.masked
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(100):
        env.step(rng.uniform(-2, 2, (3, 2)).astype(np.float32))
    # The initial phase's random actions too, and training on top of it
    model = A2C(PGRAPolicy, env, n_steps=5, seed=0)
    env.action_representation.fitted.fill_(False)
    model.learn(100, callback=ActionRepresentationCallback(initial_phase_steps=600))
    env.close()


def test_sb3_contribs_action_masker_and_training_and_deployment_with_masks():
    # The Maze with the actions that switch on actuator 0 masked, through sb3-contrib's wrapper.
    def masked_maze():
        return ActionMasker(gym.make("sb3_pgra/Maze4-v0"), lambda env: np.arange(16) % 2 == 0)

    env = VecActionEmbedding(DummyVecEnv([masked_maze] * 2), embedding_dim=2)
    model = A2C(PGRAPolicy, env, n_steps=5, seed=0)
    model.learn(300, callback=ActionRepresentationCallback(initial_phase_steps=1000))
    executed = []
    env.reset()
    for _ in range(50):
        *_, infos = env.step(np.random.default_rng(len(executed)).uniform(-3, 3, (2, 2)).astype(np.float32))
        executed += [info["discrete_action"] for info in infos]
    assert all(action % 2 == 0 for action in executed) and len(set(executed)) > 3
    observations = np.random.default_rng(1).uniform(size=(64, 2)).astype(np.float32)
    masks = np.tile(np.arange(16) % 2 == 1, (64, 1))  # the opposite set at deployment
    assert (model.policy.predict_discrete(observations, action_masks=masks) % 2 == 1).all()
    assert model.policy.predict_discrete(observations[0], action_masks=masks[0]) % 2 == 1
    unmasked = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    assert not unmasked.masked


def blocks_of_seven(monkeypatch, table: np.ndarray) -> ActionRepresentation:
    """A 1-d table mapped in two passes with blocks of 7 actions."""
    from sb3_pgra import row_search

    monkeypatch.setattr(row_search, "_MAPPING_CHUNK", 7)
    monkeypatch.setattr(row_search, "_SCRATCH_SCORES", 0)
    return ActionRepresentation(spaces.Box(0, 1, (2,)), len(table), 1, initial_embeddings=table)


LINE = np.linspace(-0.9, 0.9, 300, dtype=np.float32)[:, None]


def test_rows_whose_best_blocks_are_all_masked_still_get_the_nearest_valid_action(monkeypatch):
    # Most actions valid, but the nearest 70 (ten blocks of 7) masked: every block searched first
    # by its unmasked best is empty, so the row must take the masked pass.
    rep = blocks_of_seven(monkeypatch, LINE)
    masks = np.ones((2, 300), dtype=bool)
    masks[0, :70] = False
    masks[1, 5] = False  # a sparse mask whose best block still settles the row
    assert rep.map_to_actions(np.array([[-1.0], [-1.0]], dtype=np.float32), masks).tolist() == [70, 0]


def test_a_row_that_searches_its_8_best_blocks_reads_its_own_masks(monkeypatch):
    # Row 0 settles in its best block (block 0, actions 0-6). Row 1 has that block masked, so it alone
    # searches its 8 best blocks, with its own flags: action 7, where row 0's flags would give 0.
    rep = blocks_of_seven(monkeypatch, LINE)
    masks = np.ones((2, 300), dtype=bool)
    masks[1, :7] = False
    assert rep.map_to_actions(np.array([[-1.0], [-1.0]], dtype=np.float32), masks).tolist() == [0, 7]


def test_a_tie_between_searched_blocks_goes_to_the_lowest_valid_id(monkeypatch):
    # Block 21 (actions 147-153) is searched first: it holds the nearest action, 151, masked.
    # Actions 150 and 20 tie behind it; 20 is in a block searched later, and wins.
    table = np.full((300, 1), 0.9, dtype=np.float32)
    table[[20, 150]], table[151] = -0.49, -0.5
    rep = blocks_of_seven(monkeypatch, table)
    masks = np.ones((1, 300), dtype=bool)
    masks[0, 151] = False
    assert rep.map_to_actions(np.array([[-0.5]], dtype=np.float32), masks).tolist() == [20]

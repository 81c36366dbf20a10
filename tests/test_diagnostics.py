import numpy as np
import pytest
from gymnasium import spaces

from benchmarks.diagnostics import recommender_reference_returns, walk_through_table
from sb3_pgra import ActionRepresentation, MazeEnv, structure_r2


def test_structure_r2_is_one_for_any_affine_image_and_low_for_noise():
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(500, 2))
    rotated = truth @ np.array([[0.0, -2.0], [1.5, 0.3]]) + 0.7  # rotation, scaling, shift
    assert structure_r2(rotated, truth) == pytest.approx(1.0)
    assert structure_r2(rng.normal(size=(500, 2)), truth) < 0.05
    with pytest.raises(ValueError, match="one row per action"):
        structure_r2(truth[:10], truth)


def test_the_recommender_rewards_a_policy_that_reads_the_user_model():
    returns = recommender_reference_returns("sb3_pgra/Tutorials-v0", episodes=100, seed=0)
    assert returns["most likely next item"]["return"] > 2 * returns["uniformly random"]["return"]  # 103.5 vs 24.5 (500)


def test_walks_through_the_true_table_go_as_far_as_their_embeddings():
    truth = MazeEnv(n_actuators=4).action_displacements
    table = ActionRepresentation(spaces.Box(0, 1, (2,)), 16, 2, initial_embeddings=truth / np.abs(truth).max())
    still = walk_through_table(table, truth, lambda rng: np.zeros((1, 2)), seed=0, episodes=3)
    wide = walk_through_table(table, truth, lambda rng: rng.uniform(-1, 1, (1, 2)), seed=0, episodes=3)
    assert still[0] == pytest.approx(np.linalg.norm(truth, axis=1).min(), abs=1e-6)
    assert still[1] == 0.0 and wide[0] > 0.3
    assert 3 * still[2] < wide[2]  # the dynamics' noise alone moves a still agent a little

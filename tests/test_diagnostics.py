import numpy as np
import pytest

from benchmarks.diagnostics import recommender_reference_returns
from sb3_pgra import structure_r2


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

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_pgra import FourierFeaturesExtractor


def test_coupled_fourier_basis_of_order_3_on_the_maze():
    space = spaces.Box(0.0, 1.0, shape=(2,), dtype=np.float32)
    extractor = FourierFeaturesExtractor(space, order=3)
    assert extractor.features_dim == 16
    x = th.tensor([[0.2, 0.7]])
    features = extractor(x)[0]
    expected = [np.cos(np.pi * (i * 0.2 + j * 0.7)) for i in range(4) for j in range(4)]
    np.testing.assert_allclose(features.numpy(), expected, atol=1e-6)


def test_needs_bounds():
    with pytest.raises(ValueError, match="bounded Box"):
        FourierFeaturesExtractor(spaces.Box(-np.inf, np.inf, shape=(2,)))


def test_observations_outside_the_box_are_refused_with_the_fix():
    extractor = FourierFeaturesExtractor(spaces.Box(0.0, 1.0, shape=(2,), dtype=np.float32))
    extractor(th.tensor([[0.0, 1.0]]))  # the box's own corners are fine
    with pytest.raises(ValueError, match=r"values in \[-1.50, 0.50\]\). VecNormalize does this"):
        extractor(th.tensor([[-1.5, 0.5]]))


def test_vec_normalize_on_top_of_the_wrapper_is_caught_in_training():
    from stable_baselines3 import A2C
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from sb3_pgra import PGRAPolicy, VecActionEmbedding

    venv = make_vec_env("sb3_pgra/Maze4-v0", n_envs=4, seed=0)
    env = VecNormalize(VecActionEmbedding(venv, embedding_dim=2))
    model = A2C(PGRAPolicy, env, n_steps=5, policy_kwargs=dict(features_extractor_class=FourierFeaturesExtractor))
    with pytest.raises(ValueError, match="norm_obs=False"):
        model.learn(400)


def test_the_basis_rescales_the_box_to_the_unit_cube():
    extractor = FourierFeaturesExtractor(spaces.Box(np.array([2.0, -1.0]), np.array([4.0, 1.0]), dtype=np.float32), order=1)
    features = extractor(th.tensor([[3.0, 1.0]]))[0]  # the point (0.5, 1.0) of the unit cube
    np.testing.assert_allclose(features.numpy(), [1.0, np.cos(np.pi), np.cos(np.pi * 0.5), np.cos(np.pi * 1.5)], atol=1e-6)

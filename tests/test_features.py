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

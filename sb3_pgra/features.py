"""State features: the coupled Fourier basis the paper used on the Maze."""

from __future__ import annotations

import itertools

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor


class FourierFeaturesExtractor(BaseFeaturesExtractor):
    """
    Coupled Fourier basis of order ``k`` (Konidaris et al., 2011): ``cos(π c·x)`` for every
    integer vector ``c`` in ``{0..k}^m``, with ``x`` the observation rescaled to ``[0, 1]^m``
    by the space's bounds. ``(k + 1)^m`` features; the paper used ``k = 3`` on the Maze (16).

    :param observation_space: A bounded ``Box`` space
    :param order: The basis order ``k``
    """

    def __init__(self, observation_space: spaces.Box, order: int = 3):
        if not isinstance(observation_space, spaces.Box) or not observation_space.is_bounded():
            raise ValueError(f"FourierFeaturesExtractor needs a bounded Box observation space, got {observation_space}.")
        dims = int(np.prod(observation_space.shape))
        if (order + 1) ** dims > 10_000:
            raise ValueError(
                f"A coupled Fourier basis of order {order} on {dims} dims has {(order + 1) ** dims} features: "
                "too many; lower the order or reduce the observation first."
            )
        coefficients = np.array(list(itertools.product(range(order + 1), repeat=dims)), dtype=np.float32)
        super().__init__(observation_space, features_dim=len(coefficients))
        self.register_buffer("coefficients", th.as_tensor(coefficients))
        self.register_buffer("low", th.as_tensor(observation_space.low.reshape(-1), dtype=th.float32))
        span = (observation_space.high - observation_space.low).reshape(-1)
        self.register_buffer("span", th.as_tensor(span, dtype=th.float32))

    def forward(self, observations: th.Tensor) -> th.Tensor:
        unit = (th.flatten(observations, start_dim=1) - self.low) / self.span
        return th.cos(th.pi * unit @ self.coefficients.T)

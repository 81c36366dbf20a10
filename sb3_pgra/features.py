"""State features: the coupled Fourier basis the paper used on the Maze."""

from __future__ import annotations

import itertools

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

# Float slack on the box check (in units of the box's span).
_BOX_SLACK = 1e-4


class FourierFeaturesExtractor(BaseFeaturesExtractor):
    """
    Coupled Fourier basis of order ``k`` (Konidaris et al., 2011): ``cos(π c·x)`` for every
    integer vector ``c`` in ``{0..k}^m``, with ``x`` the observation rescaled to ``[0, 1]^m``
    by the space's bounds. ``(k + 1)^m`` features; the paper used ``k = 3`` on the Maze (16).
    Observations outside the box raise a ``ValueError`` (e.g. under ``VecNormalize``'s ``norm_obs``).

    :param observation_space: A bounded ``Box`` space
    :param order: The basis order ``k``
    """

    # Buffers registered in __init__ (nn.Module's __getattr__ would type them as Tensor | Module).
    coefficients: th.Tensor
    low: th.Tensor
    span: th.Tensor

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
        if unit.numel() and (unit.min() < -_BOX_SLACK or unit.max() > 1 + _BOX_SLACK):
            # cos(π c·x) is a basis on the box only: outside it, distinct states alias.
            raise ValueError(
                "FourierFeaturesExtractor got observations outside the observation space's box (rescaled to [0, 1]: "
                f"values in [{float(unit.min()):.2f}, {float(unit.max()):.2f}]). VecNormalize does this: with this "
                "extractor use VecNormalize(env, norm_obs=False) (rewards can still be normalised), or drop the extractor."
            )
        return th.cos(th.pi * unit @ self.coefficients.T)

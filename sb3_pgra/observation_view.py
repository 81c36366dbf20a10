"""What ĝ reads of an observation: SB3's preprocessing, flattened, and the parts ``g_inputs`` names."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim, preprocess_obs


def flatten_observation(obs: th.Tensor | dict[str, th.Tensor], observation_space: spaces.Space) -> th.Tensor:
    """
    Preprocess an observation batch the way SB3 does (one-hot for discrete, images to [0, 1])
    and flatten it to ``(batch, features)``; Dict observations are concatenated key by key.

    :param obs: Observation batch as a tensor, or a dict of tensors for Dict spaces
    :param observation_space: The observation space the batch comes from
    :return: Flat float tensor
    """
    processed = preprocess_obs(obs, observation_space, normalize_images=True)
    if isinstance(processed, dict):
        assert isinstance(observation_space, spaces.Dict)  # preprocess_obs returns a dict for Dict spaces only
        return th.cat([th.flatten(processed[key], start_dim=1) for key in observation_space.spaces], dim=1)
    return th.flatten(processed, start_dim=1)


def flat_observation_dim(observation_space: spaces.Space) -> int:
    """:return: The width of :func:`flatten_observation`'s output for this space."""
    if isinstance(observation_space, spaces.Dict):
        return sum(get_flattened_obs_dim(sub) for sub in observation_space.spaces.values())
    return get_flattened_obs_dim(observation_space)


def observation_columns(observation_space: spaces.Space, inputs: Sequence[str] | Sequence[int]) -> np.ndarray:
    """
    The columns of the flattened observation (:func:`flatten_observation`) that ``inputs`` name.

    :param observation_space: The observation space
    :param inputs: Keys of a Dict space, or indices into the flattened observation
    :return: Sorted column indices, without repeats
    """
    width = flat_observation_dim(observation_space)
    parts: list[Any] = list(inputs)
    if not parts:
        raise ValueError("g_inputs names no part of the observation: leave it None for all of it.")
    if all(isinstance(name, str) for name in parts):
        if not isinstance(observation_space, spaces.Dict):
            raise ValueError(
                f"g_inputs {parts} are Dict keys, but the observation space is {observation_space}: pass column "
                "indices into the flattened observation instead."
            )
        unknown = sorted(set(parts) - set(observation_space.spaces))
        if unknown:
            keys = list(observation_space.spaces)
            raise ValueError(f"g_inputs {unknown} are not keys of the observation space (it has {keys}).")
        widths = [get_flattened_obs_dim(sub) for sub in observation_space.spaces.values()]
        starts = np.r_[0, np.cumsum(widths)[:-1]]
        spans = zip(observation_space.spaces, starts, widths)
        return np.concatenate([np.arange(start, start + size) for key, start, size in spans if key in parts])
    if not all(isinstance(index, (int, np.integer)) and not isinstance(index, bool) for index in parts):
        raise TypeError(f"g_inputs takes Dict keys or integer column indices, not a mix: got {parts}.")
    columns = np.unique(np.asarray(parts, dtype=np.int64))
    if columns[0] < 0 or columns[-1] >= width:
        raise ValueError(f"g_inputs indices must lie in 0..{width - 1} (the flattened observation's width), got {inputs}.")
    return columns


class ObservationView:
    """
    The part of an observation batch that ĝ reads, flattened (:func:`flatten_observation`) to
    floats: all of it, the Dict keys ``g_inputs`` names (only those are flattened, so a wide key
    left out, such as an id's one-hot, costs nothing), or the flat columns it names.

    :param observation_space: The observation space
    :param g_inputs: ``None``, Dict keys, or column indices (:func:`observation_columns`)
    """

    def __init__(self, observation_space: spaces.Space, g_inputs: Sequence[str] | Sequence[int] | None = None):
        # The columns read, in the whole observation's flattening (None: all); checks g_inputs.
        self.columns = None if g_inputs is None else observation_columns(observation_space, g_inputs)
        self.space = observation_space
        self._pick: th.Tensor | None = None if self.columns is None else th.as_tensor(self.columns)
        if g_inputs is not None and isinstance(next(iter(g_inputs)), str):
            assert isinstance(observation_space, spaces.Dict)  # observation_columns refuses keys otherwise
            kept = [key for key in observation_space.spaces if key in g_inputs]
            self.space, self._pick = spaces.Dict({key: observation_space[key] for key in kept}), None
        self.width = flat_observation_dim(self.space) if self._pick is None else len(self._pick)

    def __call__(self, obs: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        if isinstance(self.space, spaces.Dict):
            assert isinstance(obs, dict)  # a Dict space's batches are dicts
            obs = {key: obs[key] for key in self.space.spaces}
        flat = flatten_observation(obs, self.space).float()
        return flat if self._pick is None else flat[:, self._pick]

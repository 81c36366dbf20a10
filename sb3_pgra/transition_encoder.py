"""ĝ(s, s'): the transition encoder that the supervised loss pairs with the table's rows."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch as th
from gymnasium import spaces
from torch import nn

from sb3_pgra.observation_view import ObservationView


def mlp_layers(width: int, hidden: Sequence[int], out: int) -> list[nn.Module]:
    """:return: ReLU layers of the ``hidden`` sizes, then a linear layer to ``out`` and ``tanh`` (ĝ's and h's shape)."""
    layers: list[nn.Module] = []
    for size in hidden:
        layers += [nn.Linear(width, size), nn.ReLU()]
        width = size
    return [*layers, nn.Linear(width, out), nn.Tanh()]


class TransitionEncoder(nn.Sequential):
    """
    ĝ(s, s') of PG-RA (Chandak et al., 2019, Sec. 4.2): the parts of ``s`` and ``s'`` that
    ``g_inputs`` names, flattened (:class:`~sb3_pgra.observation_view.ObservationView`), given as
    ``[φ(s), φ(s') - φ(s)]`` standardised (:meth:`inputs`) to ReLU layers of the ``net_arch``
    sizes, a linear layer to ``embedding_dim`` and ``tanh`` (the layers are this module's items).

    :param observation_space: Observation space of the environment (raw, before any normalisation)
    :param embedding_dim: Dimension d of the embedding space
    :param net_arch: Hidden layer sizes before the output layer (empty: the paper's single layer)
    :param g_inputs: The parts of the observation read: Dict keys or flat column indices; ``None``: all
    """

    # Buffers registered in __init__ (nn.Module's __getattr__ would type them as Tensor | Module).
    input_mean: th.Tensor
    input_std: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        embedding_dim: int,
        net_arch: Sequence[int] = (),
        g_inputs: Sequence[str] | Sequence[int] | None = None,
    ):
        view = ObservationView(observation_space, g_inputs)
        super().__init__(*mlp_layers(2 * view.width, net_arch, embedding_dim))
        self._attach(observation_space, g_inputs, th.zeros(2 * view.width), th.ones(2 * view.width))

    @classmethod
    def from_layers(
        cls,
        layers: nn.Sequential,
        observation_space: spaces.Space,
        g_inputs: Sequence[str] | Sequence[int] | None,
        input_mean: th.Tensor,
        input_std: th.Tensor,
    ) -> TransitionEncoder:
        """:return: ĝ made of these layers and standardisation, as they are (no new draws: a loaded model's)."""
        encoder = cls.__new__(cls)
        nn.Sequential.__init__(encoder, *layers)
        encoder._attach(observation_space, g_inputs, input_mean, input_std)
        return encoder.train(layers.training)

    def _attach(
        self, observation_space: spaces.Space, g_inputs: Sequence[str] | Sequence[int] | None, mean: th.Tensor, std: th.Tensor
    ) -> None:
        self.observation_space, self.g_inputs = observation_space, g_inputs
        self.view = ObservationView(observation_space, g_inputs)
        self.register_buffer("input_mean", mean)
        self.register_buffer("input_std", std)

    def __getitem__(self, idx: slice | int) -> nn.Sequential | nn.Module:
        # A slice is layers only (nn.Sequential would call this class's constructor with them).
        if isinstance(idx, slice):
            return nn.Sequential(*list(self._modules.values())[idx])
        return super().__getitem__(idx)

    def inputs(self, obs: th.Tensor | dict[str, th.Tensor], next_obs: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        """
        The layers' input: ``[φ(s), φ(s') - φ(s)]``, standardised. This is the paper's
        concatenation ``[φ(s), φ(s')]`` under an invertible linear change of coordinates (the same
        function class for the first layer), but well conditioned: what an action changes is small
        next to where the agent is, and would otherwise take ĝ many epochs to single out.
        """
        flat_obs, flat_next = self.view(obs), self.view(next_obs)
        return (th.cat([flat_obs, flat_next - flat_obs], dim=1) - self.input_mean) / self.input_std

    def encode(self, obs: th.Tensor | dict[str, th.Tensor], next_obs: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        """:return: ĝ(s, s'), shape ``(batch, embedding_dim)``, in ``[-1, 1]``."""
        return self(self.inputs(obs, next_obs))

    @th.no_grad()
    def fit_input_normalization(
        self, obs: th.Tensor | dict[str, th.Tensor], next_obs: th.Tensor | dict[str, th.Tensor]
    ) -> None:
        """
        Set the standardisation of the inputs from a batch of transitions (the initial phase's).

        :param obs: Observations s
        :param next_obs: Next observations s'
        """
        self.input_mean.zero_()
        self.input_std.fill_(1.0)
        inputs = self.inputs(obs, next_obs)
        self.input_mean.copy_(inputs.mean(dim=0))
        # Constant features (e.g. one-hot entries never seen) keep a unit scale.
        std = inputs.std(dim=0)
        self.input_std.copy_(th.where(std > 1e-6, std, th.ones_like(std)))

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("view")  # derived: rebuilt on loading
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        self.view = ObservationView(self.observation_space, self.g_inputs)

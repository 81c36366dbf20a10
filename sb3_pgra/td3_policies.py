"""Deterministic actors in the embedding space for DDPG/TD3 (DPG-RA), with k-NN refinement."""

from __future__ import annotations

import warnings
from typing import Any, cast

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs
from stable_baselines3.td3.policies import TD3Policy

from sb3_pgra.embedding_space import EmbeddingSpace
from sb3_pgra.policies import (
    DictObservationsMixin,
    DiscreteDeploymentMixin,
    attach_action_representation,
    check_embedding_space,
)
from sb3_pgra.transitions import map_observation


class EmbeddingTD3Policy(DiscreteDeploymentMixin, TD3Policy):
    """
    The internal policy π_i of DPG-RA for SB3's ``DDPG`` and ``TD3``: a deterministic actor whose
    actions are embeddings, the critic Q(s, e), and the action-representation module
    ``action_representation`` (saved and loaded with the policy). Needs an env wrapped in
    :class:`~sb3_pgra.VecActionEmbedding`, best with ``action_bound=1.0``: SB3 rescales the
    actor's ``tanh`` output to the action box, which should then be the table's ``[-1, 1]^d``.
    All ``TD3Policy`` arguments apply, and:

    :param knn_k: Dulac-Arnold et al. (2015)'s refinement: evaluate the critic on the ``knn_k``
        rows nearest to the actor's output and act with the best of them (1: off, plain DPG-RA).
        SB3 then adds its exploration noise to that row, as to any actor output, and the wrapper
        executes the row nearest to the noisy embedding, so the replay buffer's embedding always
        maps to the executed action. The actor's and the target's updates are SB3's, unchanged
        (the target action is the target actor's output, not refined).
    """

    action_space: EmbeddingSpace  # checked in __init__

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Any,
        *args: Any,
        knn_k: int = 1,
        **kwargs: Any,
    ):
        check_embedding_space(action_space, type(self).__name__)
        assert isinstance(action_space, EmbeddingSpace)  # checked just above
        if not 1 <= knn_k <= action_space.n_actions:
            raise ValueError(f"knn_k must be between 1 and the number of actions ({action_space.n_actions}), got {knn_k}.")
        if float(action_space.high[0]) != 1.0:
            warnings.warn(
                f"{type(self).__name__} rescales its tanh actor to the action box [-{action_space.high[0]:g}, "
                f"{action_space.high[0]:g}]^d, but the table spans [-1, 1]^d: most of the actor's range then maps "
                "to the table's edge rows. Wrap the env with VecActionEmbedding(venv, action_bound=1.0).",
                stacklevel=2,
            )
        self.knn_k = int(knn_k)
        super().__init__(observation_space, action_space, lr_schedule, *args, **kwargs)
        attach_action_representation(self, action_space)  # after _build: no RL optimiser trains it

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(knn_k=self.knn_k)
        return data

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        proposal = self.actor(observation)
        if self.knn_k == 1:
            return proposal
        return self.refine_with_critic(observation, proposal)

    def refine_with_critic(self, observation: PyTorchObs, proposal: th.Tensor) -> th.Tensor:
        """
        :param observation: Preprocessed observation batch, as the actor takes it
        :param proposal: The actor's output, in its ``[-1, 1]^d`` (scaled) range
        :return: Of the ``knn_k`` rows nearest to the proposal, the one the critic's first
            Q-network values most, in the same scaled range
        """
        scale = action_scale(self, proposal)
        candidates = self.action_representation.nearest_actions(proposal * scale, self.knn_k)  # (batch, k)
        rows = self.action_representation.action_embeddings().detach()[candidates] / scale  # (batch, k, d)
        batch, k, dim = rows.shape
        repeated = map_observation(lambda value: value.repeat_interleave(k, dim=0), observation)
        # SB3 annotates q1_forward's obs as a Tensor, but it takes Dict observations too (through extract_features).
        values = self.critic.q1_forward(repeated, rows.reshape(batch * k, dim)).reshape(batch, k)  # type: ignore[arg-type]
        return rows[th.arange(batch, device=rows.device), values.argmax(dim=1)]


def action_scale(policy: BasePolicy, like: th.Tensor) -> th.Tensor:
    """:return: The half-width of the policy's symmetric action box, which a tanh actor's ``[-1, 1]`` is scaled to"""
    return th.as_tensor(cast(spaces.Box, policy.action_space).high, dtype=like.dtype, device=like.device)


class MultiInputEmbeddingTD3Policy(DictObservationsMixin, EmbeddingTD3Policy):
    """:class:`EmbeddingTD3Policy` for Dict observation spaces (``CombinedExtractor`` by default)."""


PGRATD3Policy = EmbeddingTD3Policy
MultiInputPGRATD3Policy = MultiInputEmbeddingTD3Policy

"""Actor-critic policies whose actions are embeddings: π_i, with the table f̂ it points into."""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import Distribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import CombinedExtractor
from stable_baselines3.common.type_aliases import PyTorchObs

from sb3_pgra.action_representation import ActionRepresentation
from sb3_pgra.embedding_space import EmbeddingSpace, name_table

if TYPE_CHECKING:  # a type only: the index's module is not needed to deploy exactly
    from sb3_pgra.approximate_index import ApproximateIndex


def check_embedding_space(action_space: spaces.Space, policy_name: str) -> None:
    """Raise a ``TypeError`` naming the fix unless the space comes from a :class:`VecActionEmbedding`."""
    if not isinstance(action_space, EmbeddingSpace):
        raise TypeError(
            f"{policy_name} acts in a learned embedding space, but the env's action space is {action_space}. "
            "Wrap the env first: env = VecActionEmbedding(venv, embedding_dim=2), then A2C(PGRAPolicy, env)."
        )


def attach_action_representation(policy: th.nn.Module, action_space: spaces.Space) -> ActionRepresentation:
    """
    Give a policy its ``action_representation``: the wrapper's module, which the wrapper's space
    carries, when the policy is built for a fresh model (one table for env and policy); a new one
    of the same shape when it is built from a saved space, to load saved weights into. A module
    no policy held yet and not fitted is drawn again (:meth:`ActionRepresentation.redraw`), so the
    model's ``seed`` fixes it.

    Called after the policy built its optimiser, so the table is not trained by the RL loss.

    :param policy: The policy being constructed
    :param action_space: Its action space, which must come from a :class:`VecActionEmbedding`
    :return: The attached module
    """
    check_embedding_space(action_space, type(policy).__name__)
    assert isinstance(action_space, EmbeddingSpace)  # checked just above
    representation = action_space.representation or action_space.build_representation()
    if representation.held_by_policy:
        warnings.warn(
            f"{type(policy).__name__} takes a table another policy already holds (a second model built on the same "
            "VecActionEmbedding): the two share it, and this model's seed does not draw it. For an independent model, "
            "wrap a fresh env.",
            stacklevel=4,
        )
    elif not bool(representation.fitted):
        # The wrapper drew its table before the algorithm seeded torch: draw it under the model's seed.
        representation.redraw()
    policy.action_representation = representation
    representation.held_by_policy = True
    return representation


class DiscreteDeploymentMixin:
    """
    For any SB3 policy holding ``action_representation``: ``predict_discrete`` (π_o = f̂ ∘ π_i), and
    ``predict`` returning :class:`~sb3_pgra.PolicyEmbeddings` that name the policy's table.
    """

    action_representation: ActionRepresentation

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        SB3's ``predict``; the embeddings name this policy's table, so that a wrapper with none of
        its own (an evaluation env) maps them through it.
        """
        embeddings, state = super().predict(observation, state, episode_start, deterministic)  # type: ignore[misc]
        return name_table(embeddings, self.action_representation), state

    def predict_discrete(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        deterministic: bool = True,
        action_masks: np.ndarray | None = None,
        index: ApproximateIndex | None = None,
    ) -> np.ndarray:
        """
        Deploy the overall policy π_o = f̂ ∘ π_i: observations in, discrete action ids out,
        no training env needed.

        :param observation: One observation or a batch (as the policy saw them in training: apply
            ``VecNormalize.normalize_obs`` first if the model was trained under ``VecNormalize``)
        :param deterministic: Use the policy's deterministic action (a Gaussian's mean; π_o's most
            probable action with ``mode_samples``) instead of a sample
        :param action_masks: Optional booleans, true for the valid actions: ``(n_actions,)`` for one
            observation, ``(batch, n_actions)`` for a batch (sb3-contrib's convention); the nearest
            valid row is taken
        :param index: The approximate mapping's index (a ``VecActionEmbedding(mapping="approximate")``'s
            ``approximate_index``), to deploy the map the agent trained through; ``None``: the exact mapping
        :return: An action id (for one observation) or an array of ids (for a batch)
        """
        chosen = self._deterministic_ids(observation, action_masks, index) if deterministic else None
        if chosen is not None:
            return chosen
        embeddings, _ = self.predict(observation, deterministic=deterministic)
        batch = embeddings.reshape(-1, self.action_representation.embedding_dim)
        actions = self.action_representation.map_to_actions(batch, action_masks, index).cpu().numpy()
        return actions if embeddings.ndim == 2 else actions[0]

    def _deterministic_ids(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        action_masks: np.ndarray | None,
        index: ApproximateIndex | None,
    ) -> np.ndarray | None:
        """
        The deterministic action ids of a policy that chooses them among the actions (π_o's mode),
        not as the valid row nearest one embedding; ``None`` (here): the deterministic embedding's
        nearest row.
        """
        return None


MODE_QUERIES = 65_536  # queries per mapping call in overall_mode: 0.5 GB of scores at 2,000 rows
MODE_MASK_BYTES = 2**27  # and at most 128 MiB of their masks' flags


def overall_mode(
    mean: th.Tensor,
    std: th.Tensor,
    table: ActionRepresentation,
    draws: th.Tensor,
    action_masks: np.ndarray | None = None,
    index: ApproximateIndex | None = None,
) -> th.Tensor:
    """
    π_o's most probable action in each state, estimated by Monte Carlo: ``mean + std * draw`` for
    each of ``draws`` mapped through the table, and the most frequent action kept (the smallest id
    on ties). The same draws for every state and call make it a deterministic function of the
    Gaussian.

    :param mean: The Gaussians' means, ``(batch, d)``
    :param std: Their standard deviations, ``(batch, d)`` or ``(d,)``
    :param table: The table f̂ to map through
    :param draws: Standard-normal draws, ``(n, d)``
    :param action_masks: Optional ``(batch, n_actions)`` booleans, true for the valid actions: the
        mode among the valid ones
    :param index: An approximate index to map through; ``None``: the exact mapping
    :return: Long tensor of shape ``(batch,)``
    """
    batch, n = len(mean), len(draws)
    std = std.expand_as(mean)
    valid = None if action_masks is None else np.asarray(action_masks, dtype=bool).reshape(batch, -1)
    step = max(1, MODE_QUERIES // n)  # the mapping scores each block's queries against every row at once
    if valid is not None:  # and each query carries its state's flags: (step * n, n_actions) booleans
        step = max(1, min(step, MODE_MASK_BYTES // (n * valid.shape[1])))
    return th.cat(
        [
            _mode_of_draws(mean[start : start + step], std[start : start + step], table, draws, valid, start, index)
            for start in range(0, batch, step)
        ]
    )


def _mode_of_draws(
    mean: th.Tensor,
    std: th.Tensor,
    table: ActionRepresentation,
    draws: th.Tensor,
    valid: np.ndarray | None,
    start: int,
    index: ApproximateIndex | None,
) -> th.Tensor:
    batch, n = len(mean), len(draws)
    samples = (mean.unsqueeze(1) + std.unsqueeze(1) * draws).reshape(batch * n, -1)
    masks = None if valid is None else np.repeat(valid[start : start + batch], n, axis=0)
    actions = table.map_to_actions(samples, masks, index).reshape(batch, n).sort(dim=1).values
    # Runs of equal ids in each sorted row: the first longest is the mode, the smallest id on ties.
    starts = th.ones_like(actions, dtype=th.bool)
    starts[:, 1:] = actions[:, 1:] != actions[:, :-1]
    run = starts.cumsum(dim=1) - 1
    lengths = th.zeros_like(actions).scatter_add_(1, run, th.ones_like(actions))
    longest = lengths.argmax(dim=1, keepdim=True)  # the first maximum: runs are in ascending id order
    return actions.gather(1, th.searchsorted(run, longest)).squeeze(1)


class EmbeddingActorCriticPolicy(DiscreteDeploymentMixin, ActorCriticPolicy):
    """
    The internal policy π_i of PG-RA for A2C/PPO: a diagonal Gaussian over embeddings in ``R^d``,
    plus the action-representation module ``action_representation`` (saved and loaded with the
    policy) that maps an embedding to a discrete action. Needs an env wrapped in
    :class:`~sb3_pgra.VecActionEmbedding`. All ``ActorCriticPolicy`` arguments apply, and:

    :param learn_std: Learn the standard deviation (the paper's "-1"), or keep it at
        ``exp(log_std_init)``
    :param squash_mean: Bound the Gaussian's mean to the table's ``[-1, 1]^d`` with ``tanh``
        (samples stay unbounded), so the mean cannot drift far outside the table. Off by default:
        on the Maze the optimal actions are edge rows, which a squashed mean reaches only by
        saturating ``tanh`` and shrinking the std (measured: A2C then collapsed late in training).
    :param mode_samples: The deterministic action (``predict(deterministic=True)``, evaluation,
        ``predict_discrete``): 0, the row nearest the Gaussian's mean (the paper's); ``n > 0``,
        π_o's most probable action, estimated from ``n`` fixed draws of the Gaussian
        (:func:`overall_mode`), and ``predict`` returns that action's row: the Gaussian's mass can
        fall mostly outside the mean's own cell. Measured on the recommenders (RESULTS §57, 128
        draws), it returned 1.0-1.26x the mean's nearest row, and the policy's samples 1.5-2x.
        Costs ``n`` mappings per state; the training's samples are unchanged. With action masks,
        ``predict_discrete(obs, action_masks=...)`` finds the mode among the valid actions, whereas
        ``predict``'s row (the unmasked mode's) is mapped to the valid row nearest it. Settable on
        a loaded policy for deployment (``model.policy.mode_samples = 64``); ``model.save()`` keeps
        the value its ``policy_kwargs`` gave
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Any,
        *args: Any,
        learn_std: bool = True,
        squash_mean: bool = False,
        mode_samples: int = 0,
        **kwargs: Any,
    ):
        check_embedding_space(action_space, type(self).__name__)
        if kwargs.get("use_sde", False):
            raise ValueError("gSDE (use_sde=True) is not supported in the embedding space: PG-RA's π_i is a plain Gaussian.")
        if isinstance(mode_samples, bool) or not isinstance(mode_samples, int) or mode_samples < 0:
            raise ValueError(f"mode_samples must be an int of at least 0 (0: the mean's nearest row), got {mode_samples!r}.")
        self.learn_std = learn_std
        self.squash_mean = squash_mean
        self.mode_samples = mode_samples
        self._cached_mode_draws: th.Tensor | None = None
        super().__init__(observation_space, action_space, lr_schedule, *args, **kwargs)
        self.log_std.requires_grad_(learn_std)
        attach_action_representation(self, action_space)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(learn_std=self.learn_std, squash_mean=self.squash_mean, mode_samples=self.mode_samples)
        return data

    def _mode_draws(self) -> th.Tensor:
        """The standard-normal draws of :func:`overall_mode`, the same on every call (a seed of their own)."""
        shape = (self.mode_samples, self.action_representation.embedding_dim)
        cached = self._cached_mode_draws
        if cached is None or cached.shape != shape or cached.device != self.device:
            generator = th.Generator().manual_seed(0)
            self._cached_mode_draws = cached = th.randn(*shape, generator=generator).to(self.device)
        return cached

    def _overall_mode(
        self, observation: PyTorchObs, action_masks: np.ndarray | None = None, index: ApproximateIndex | None = None
    ) -> th.Tensor:
        gaussian = cast(th.distributions.Normal, self.get_distribution(observation).distribution)
        table, draws = self.action_representation, self._mode_draws()
        return overall_mode(gaussian.mean, gaussian.stddev, table, draws, action_masks, index)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        if not (deterministic and self.mode_samples):
            return super()._predict(observation, deterministic)
        return self.action_representation.rows(self._overall_mode(observation)).detach()

    def _deterministic_ids(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        action_masks: np.ndarray | None,
        index: ApproximateIndex | None,
    ) -> np.ndarray | None:
        if not self.mode_samples:
            return None
        self.set_training_mode(False)
        obs_tensor, vectorized = self.obs_to_tensor(observation)
        with th.no_grad():
            actions = self._overall_mode(obs_tensor, action_masks, index).cpu().numpy()
        return actions if vectorized else actions[0]

    def _get_action_dist_from_latent(self, latent_pi: th.Tensor) -> Distribution:
        mean = self.action_net(latent_pi)
        if self.squash_mean:
            mean = th.tanh(mean)
        return self.action_dist.proba_distribution(mean, self.log_std)


class DictObservationsMixin:
    """Makes SB3's ``CombinedExtractor`` the default features extractor, for Dict observation spaces."""

    def __init__(self, *args: Any, features_extractor_class: type = CombinedExtractor, **kwargs: Any):
        # Passed through kwargs: mypy checks a mixin's super() against object, not the policy class that follows it.
        kwargs["features_extractor_class"] = features_extractor_class
        super().__init__(*args, **kwargs)


class MultiInputEmbeddingActorCriticPolicy(DictObservationsMixin, EmbeddingActorCriticPolicy):
    """:class:`EmbeddingActorCriticPolicy` for Dict observation spaces (``CombinedExtractor`` by default)."""


PGRAPolicy = EmbeddingActorCriticPolicy
MultiInputPGRAPolicy = MultiInputEmbeddingActorCriticPolicy

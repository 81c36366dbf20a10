"""
The supervised, reward-free learning of f̂ and ĝ: predict which action caused s → s'.

:class:`RepresentationTrainer` holds the optimisers and the negative sampling, and takes gradient
steps: one at a time, ``n`` on minibatches of a buffer, or full passes until the loss plateaus.
:class:`~sb3_pgra.ActionRepresentationCallback` drives it from SB3's hooks, as ``EvalCallback``
hands off to ``evaluate_policy``; ``benchmarks/speed.py`` times it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
import torch as th
from stable_baselines3.common.type_aliases import PyTorchObs
from stable_baselines3.common.utils import obs_as_tensor

from sb3_pgra.action_representation import ActionRepresentation
from sb3_pgra.transitions import TransitionBuffer, Transitions, select_rows

# Above this many actions the supervised loss scores a uniform sample of them, not all.
SAMPLED_SOFTMAX_ABOVE = 8192
# Transitions on which the accuracy (over all actions) is measured: of the fitted data once, and
# of the last minibatch of each later update (there it costs a mapping of 64 embeddings, about a
# sampled step's time at 2^16 x 16, not the 512 of a whole minibatch).
_ACCURACY_SAMPLE = 4096
_ACCURACY_ROWS = 64
_LOSS_ENTRIES = 2**21  # (transitions x actions) scores per forward pass when a loss is only measured


def auto_negative_samples(n_actions: int) -> int | None:
    """
    Default of ``negative_samples``: the full softmax up to 8192 actions, 1024 sampled ones above
    (measured on 2^16 actions: a step with 4096 took 4x as long, its cost in the (batch, K) scores).
    """
    return None if n_actions <= SAMPLED_SOFTMAX_ABOVE else 1024


def negative_count(negative_samples: int | Literal["auto"] | None, n_actions: int) -> int | None:
    """:return: K of the sampled softmax that ``negative_samples`` asks for, or ``None`` for the full one."""
    k = auto_negative_samples(n_actions) if negative_samples == "auto" else negative_samples
    return None if k is None or k >= n_actions else int(k)


def representation_optimizers(
    representation: ActionRepresentation, learning_rate: float, sampled: bool
) -> list[th.optim.Optimizer]:
    """
    The optimisers of f̂ and ĝ: Adam, or with the sampled softmax, ``SparseAdam`` for the table
    (lazy Adam: only the rows a step scored move, so it costs O(K·d), not O(|A|·d); measured by
    ``python -m benchmarks.speed --sections update``) and Adam for ĝ.

    :param representation: The module to train
    :param learning_rate: Learning rate of both
    :param sampled: Whether the loss is the sampled softmax (its table gradient is sparse)
    """
    table = representation.raw_embeddings
    if not sampled or table is None:  # rows from features (h): dense gradients, sampled or not
        return [th.optim.Adam(representation.parameters(), lr=learning_rate)]
    encoder = [param for param in representation.parameters() if param is not table]
    return [th.optim.SparseAdam([table], lr=learning_rate), th.optim.Adam(encoder, lr=learning_rate)]


def minimize(optimizers: Sequence[th.optim.Optimizer], loss: th.Tensor) -> float:
    """
    One gradient step of ``loss`` with every optimiser, leaving no gradient behind: f̂ and ĝ sit
    inside the policy, whose RL update clips the norm of all its parameters' gradients (and could
    not take the norm of a sparse one).

    :return: The loss's value
    """
    for optimizer in optimizers:
        optimizer.zero_grad()
    loss.backward()
    for optimizer in optimizers:
        optimizer.step()
        optimizer.zero_grad()
    return loss.item()


def grow_optimizer_state(optimizer: th.optim.Optimizer, param: th.Tensor, n_before: int) -> None:
    """
    After rows were appended to ``param`` (:meth:`~sb3_pgra.ActionRepresentation.add_actions`),
    give the new rows a fresh per-row state (zero moments) in ``optimizer``, the old rows keeping theirs.
    Adam's step count is per parameter, so the new rows' first moments get no bias correction:
    their first few steps are up to about 3x the learning rate (the fitting of new rows,
    :meth:`RepresentationTrainer.fit_new_rows`, uses a fresh optimiser and is not affected).

    :param optimizer: Any optimiser whose state is per element (Adam, SparseAdam, RMSprop, SGD's momentum)
    :param param: The grown parameter
    :param n_before: Its number of rows before
    """
    state = optimizer.state.get(param, {})
    for key, value in state.items():
        if th.is_tensor(value) and value.shape[:1] == (n_before,) and value.shape[1:] == param.shape[1:]:
            state[key] = th.cat([value, value.new_zeros((len(param) - n_before, *value.shape[1:]))])


def _only_rows_from(first: int) -> Callable[[th.Tensor], th.Tensor]:
    """:return: A gradient hook that zeroes the table's gradient in rows ``0..first-1`` (dense or sparse)."""

    def hook(grad: th.Tensor) -> th.Tensor:
        if grad.is_sparse:
            grad = grad.coalesce()
            keep = grad.indices()[0] >= first
            indices, values = grad.indices()[:, keep], grad.values()[keep]
            return th.sparse_coo_tensor(indices, values, grad.shape, is_coalesced=True, check_invariants=False)
        grad = grad.clone()
        grad[:first] = 0.0
        return grad

    return hook


class RepresentationTrainer:
    """
    Gradient steps of the supervised loss of an :class:`~sb3_pgra.ActionRepresentation`.

    :param representation: The module to train (its table and ĝ)
    :param learning_rate: Learning rate of f̂ and ĝ
    :param batch_size: Minibatch size
    :param negative_samples: ``None``: the softmax over all actions; an int ``K``: a sampled softmax
        over the taken action and ``K`` uniformly drawn others per step; ``"auto"``:
        :func:`auto_negative_samples`. Whether it samples fixes the optimisers
        (:func:`representation_optimizers`); ``K`` itself may change between steps
    :param rng: The generator that draws minibatches, shuffles and negatives
    """

    def __init__(
        self,
        representation: ActionRepresentation,
        learning_rate: float,
        batch_size: int,
        negative_samples: int | Literal["auto"] | None,
        rng: np.random.Generator,
    ):
        self.representation = representation
        self.learning_rate = learning_rate
        self.batch_size = batch_size
        self.negative_samples = negative_samples
        self.rng = rng
        self.table = representation.table_parameters()  # the tensors the optimisers were built for
        self.sampled = self.negative_count is not None
        self.optimizers = representation_optimizers(representation, learning_rate, sampled=self.sampled)

    def trains(self, representation: ActionRepresentation, negative_samples: int | Literal["auto"] | None) -> bool:
        """:return: Whether these optimisers fit ``representation``'s table under ``negative_samples``."""
        sampled = negative_count(negative_samples, representation.n_actions) is not None
        table = representation.table_parameters()
        same = len(table) == len(self.table) and all(mine is theirs for mine, theirs in zip(self.table, table))
        return same and sampled == self.sampled

    @property
    def negative_count(self) -> int | None:
        """K of the sampled softmax, or ``None`` for the full one."""
        return negative_count(self.negative_samples, self.representation.n_actions)

    @property
    def loss_classes(self) -> int:
        """The classes the loss is over: |A|, or K + 1 sampled (its uniform value is their log)."""
        k = self.negative_count
        return self.representation.n_actions if k is None else k + 1

    def to_tensors(self, data: Transitions) -> tuple[PyTorchObs, th.Tensor, PyTorchObs]:
        """:return: ``data`` as tensors on the module's device."""
        device = self.representation.device
        return (
            obs_as_tensor(data.observations, device),
            th.as_tensor(data.actions, device=device),
            obs_as_tensor(data.next_observations, device),
        )

    def step(
        self, obs: PyTorchObs, actions: th.Tensor, next_obs: PyTorchObs, optimizers: Sequence[th.optim.Optimizer] | None = None
    ) -> float:
        """
        One gradient step on a minibatch, with fresh negatives if the loss is sampled.

        :param optimizers: The optimisers to step (default: the trainer's own, over f̂ and ĝ)
        :return: The minibatch's loss
        """
        loss = self.representation.loss(obs, actions, next_obs, self._negatives())
        value = minimize(self.optimizers if optimizers is None else optimizers, loss)
        # A fused optimiser (Adam(fused=True)) writes past the version counter the mapping's cache keys on.
        self.representation.invalidate_cache()
        return value

    def grow(self, n_before: int) -> None:
        """Extend the optimisers' state to rows appended to the table, which had ``n_before`` rows."""
        table = self.representation.raw_embeddings
        if table is None:  # rows from features have no per-row state
            return
        for optimizer in self.optimizers:
            grow_optimizer_state(optimizer, table, n_before)

    def train_steps(self, buffer: TransitionBuffer, n_steps: int) -> tuple[float, float]:
        """
        ``n_steps`` gradient steps on minibatches drawn from ``buffer``.

        :return: The mean loss, and the accuracy on part of the last minibatch after the steps
        """
        losses = []
        for _ in range(n_steps):
            batch = self.to_tensors(buffer.sample(self.batch_size, self.rng))
            losses.append(self.step(*batch))
        return float(np.mean(losses)), self.representation.accuracy(*select_rows(batch, slice(_ACCURACY_ROWS)))

    def fit_new_rows(
        self, data: Transitions, first: int, max_epochs: int, tolerance: float, patience: int, bar: Any = None
    ) -> tuple[int, float, float]:
        """
        :meth:`fit_until_plateau` on the table's rows ``first, ...`` alone (actions just added):
        ĝ, τ and the older rows stay as they are, so the actions a trained policy already uses
        keep their places. A fresh Adam (SparseAdam for the sampled loss) moves the new rows.
        """
        representation, table = self.representation, self.representation.raw_embeddings
        if table is None:
            raise ValueError(
                "Rows computed from action_features have no rows of their own to fit: train h with fit_until_plateau."
            )
        optimizer_class = th.optim.SparseAdam if self.sampled else th.optim.Adam
        optimizers = [optimizer_class([table], lr=self.learning_rate)]
        fixed = [param for param in representation.parameters() if param is not table and param.requires_grad]
        handle = table.register_hook(_only_rows_from(first))
        for param in fixed:
            param.requires_grad_(False)
        try:
            return self.fit_until_plateau(data, max_epochs, tolerance, patience, bar, optimizers)
        finally:
            handle.remove()
            for param in fixed:
                param.requires_grad_(True)

    def fit_until_plateau(
        self,
        data: Transitions,
        max_epochs: int,
        tolerance: float,
        patience: int,
        bar: Any = None,
        optimizers: Sequence[th.optim.Optimizer] | None = None,
    ) -> tuple[int, float, float]:
        """
        Shuffled full passes over ``data`` until ``patience`` passes in a row improve the best loss
        by less than ``tolerance`` (relative), at most ``max_epochs``.

        :param bar: A progress bar to advance per pass, with the loss and its uniform value
        :param optimizers: As for :meth:`step`
        :return: The passes taken, the last pass's mean loss, and the accuracy on up to 4,096 transitions
        """
        tensors = self.to_tensors(data)
        best, flat_epochs = np.inf, 0
        epochs, loss = 0, float("nan")
        while epochs < max_epochs and flat_epochs < patience:
            order, loss = self._shuffled_pass(tensors, data.size, optimizers)
            epochs += 1
            if bar is not None:
                bar.set_postfix(loss=f"{loss:.3f}", uniform=f"{np.log(self.loss_classes):.3f}", refresh=False)
                bar.update()
            flat_epochs = flat_epochs + 1 if loss > best - tolerance * abs(best) else 0
            best = min(best, loss)
        if bar is not None:  # ended on a plateau: the bar shows it complete
            bar.total = epochs
        # The last pass's shuffle doubles as the accuracy's random sample.
        return epochs, loss, self.representation.accuracy(*select_rows(tensors, order[:_ACCURACY_SAMPLE]))

    def _shuffled_pass(
        self, tensors: tuple, size: int, optimizers: Sequence[th.optim.Optimizer] | None = None
    ) -> tuple[th.Tensor, float]:
        """One pass over ``size`` transitions in a fresh random order. :return: The order and the pass's mean loss"""
        order = th.as_tensor(self.rng.permutation(size))
        batches = (select_rows(tensors, rows) for rows in th.split(order, self.batch_size))
        losses = [self.step(obs, actions, next_obs, optimizers) for obs, actions, next_obs in batches]
        return order, float(np.mean(losses))

    def measured_loss(self, data: Transitions | tuple) -> float:
        """
        :param data: Transitions, or the tuple of tensors :meth:`to_tensors` makes of them
        :return: The loss over all actions on ``data``, without a gradient, in chunks
        """
        tensors = self.to_tensors(data) if isinstance(data, Transitions) else data
        size, total = len(tensors[1]), 0.0
        with th.no_grad():
            for chunk in th.split(th.arange(size), max(1, _LOSS_ENTRIES // self.representation.n_actions)):
                total += float(self.representation.loss(*select_rows(tensors, chunk))) * len(chunk)
        return total / max(size, 1)

    def fit_until_held_out_plateau(
        self, data: Transitions, held_out: Transitions, max_epochs: int, min_gain_share: float, patience: int, bar: Any = None
    ) -> tuple[int, float, float]:
        """
        Shuffled full passes over ``data`` until ``patience`` passes in a row improve the loss on
        ``held_out`` (over all actions) by less than ``min_gain_share`` of its gain so far over an
        untrained table, at most ``max_epochs``. Measured early on, when the loss barely moves
        from its untrained value, the gain is small too, so a slow start does not end the fit.

        :param held_out: Transitions the fit does not train on; the first 4,096 are measured
        :param bar: A progress bar to advance per pass, with the held-out loss
        :return: The passes taken, the last held-out loss, and the accuracy on the measured held-out transitions
        """
        tensors = self.to_tensors(data)
        held = select_rows(self.to_tensors(held_out), slice(_ACCURACY_SAMPLE))
        uniform = float(np.log(self.representation.n_actions))
        best = loss = self.measured_loss(held)
        flat_epochs, epochs = 0, 0
        while epochs < max_epochs and flat_epochs < patience:
            self._shuffled_pass(tensors, data.size)
            epochs += 1
            loss = self.measured_loss(held)
            if bar is not None:
                bar.set_postfix(held_out_loss=f"{loss:.3f}", uniform=f"{uniform:.3f}", refresh=False)
                bar.update()
            flat_epochs = flat_epochs + 1 if best - loss < min_gain_share * max(uniform - loss, 0.0) else 0
            best = min(best, loss)
        if bar is not None:
            bar.total = epochs
        return epochs, loss, self.representation.accuracy(*held)

    def _negatives(self) -> th.Tensor | None:
        k = self.negative_count
        if k is None:
            return None
        negatives = self.rng.choice(self.representation.n_actions, size=k, replace=False)
        return th.as_tensor(negatives, device=self.representation.device)

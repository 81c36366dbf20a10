"""Checks of a table's settings (size, metric, τ, a-priori rows, features) and of what it maps, each error naming the fix."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal, cast

import numpy as np
import torch as th

if TYPE_CHECKING:
    from sb3_pgra.action_representation import ActionRepresentation

METRICS = ("euclidean", "dot")


def validate_temperature(temperature: float | str) -> float | Literal["learned"]:
    """:return: ``"learned"`` or τ as a float; a ``ValueError`` naming the fix otherwise."""
    if temperature == "learned":
        return cast(Literal["learned"], temperature)
    if isinstance(temperature, str) or not np.isfinite(temperature) or temperature <= 0:
        raise ValueError(f"temperature must be a positive number (the paper: 1.0) or 'learned', got {temperature!r}.")
    return float(temperature)


def validate_table_spec(n_actions: int, embedding_dim: int, metric: str) -> None:
    """Raise a ``ValueError`` naming the fix when the table's size or metric is invalid."""
    if int(n_actions) < 1:
        raise ValueError(f"n_actions must be at least 1, got {n_actions}.")
    if not float(embedding_dim).is_integer() or int(embedding_dim) < 1:
        raise ValueError(f"embedding_dim must be a whole number >= 1, got {embedding_dim!r}.")
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}.")


def validate_initial_embeddings(initial_embeddings: np.ndarray, n_actions: int, embedding_dim: int) -> np.ndarray:
    """
    :return: The a-priori table as float32, after checking its shape, finiteness and range.
    """
    table = np.asarray(initial_embeddings, dtype=np.float32)
    if table.shape != (n_actions, embedding_dim):
        raise ValueError(
            f"initial_embeddings must have shape (n_actions, embedding_dim) = ({n_actions}, {embedding_dim}), "
            f"got {table.shape}: one row per discrete action of the wrapped env, one column per embedding dimension."
        )
    if not np.all(np.isfinite(table)):
        raise ValueError("initial_embeddings contains NaN or inf values.")
    if np.abs(table).max(initial=0.0) > 1.0:
        raise ValueError(
            "initial_embeddings must lie in [-1, 1] (the table is tanh-bounded): rescale them, "
            "e.g. table / np.abs(table).max()."
        )
    return table


def validate_action_features(features: np.ndarray | int, n_rows: int, width: int | None = None) -> th.Tensor:
    """
    :param features: ``(n_rows, k)`` per-action features, or an int ``k``: zero features of that width
    :param width: The ``k`` they must have (a table's own), if any
    :return: The features as a float32 tensor (a copy: an env may hand out a read-only view)
    """
    if isinstance(features, (int, np.integer)):
        return th.zeros(n_rows, int(features))
    table = th.as_tensor(np.array(features, dtype=np.float32))
    if table.ndim != 2 or len(table) != n_rows or (width is not None and table.shape[1] != width):
        raise ValueError(
            f"action_features must have shape ({n_rows}, {'k' if width is None else width}): one row of features per "
            f"action, got {tuple(table.shape)}."
        )
    if not bool(th.isfinite(table).all()):
        raise ValueError("action_features contains NaN or inf values.")
    return table


def validate_embeddings(embeddings: th.Tensor | np.ndarray, embedding_dim: int, device: th.device) -> th.Tensor:
    """:return: A batch of embeddings to map, as float32 on ``device``, after checking its shape and finiteness."""
    emb = th.as_tensor(embeddings, dtype=th.float32, device=device)
    if emb.ndim != 2 or emb.shape[1] != embedding_dim:
        raise ValueError(f"Expected embeddings of shape (batch, {embedding_dim}), got {tuple(emb.shape)}.")
    finite = th.isfinite(emb).all(dim=1)
    if not bool(finite.all()):
        raise ValueError(
            f"NaN or inf embeddings in row(s) {th.nonzero(~finite).flatten().tolist()} of the batch "
            "(one row per sub-env or observation): the policy has diverged. Lower the learning rate or "
            "clip gradients (max_grad_norm), and check the observations for NaN (VecCheckNan)."
        )
    return emb


def check_shared_table(shared: ActionRepresentation, **settings: Any) -> None:
    """
    Raise a ``ValueError`` naming the fix when a wrapper is given a shared table and settings that
    build a table: ``None`` is "not given"; a layout setting may repeat the table's own value.

    :param shared: The table to share
    :param settings: The wrapper's table settings, by name
    """
    layout = ("embedding_dim", "metric", "g_net_arch", "temperature", "g_inputs")
    conflicts = [
        name
        for name, value in settings.items()
        if value is not None and (name not in layout or value != getattr(shared, name))
    ]
    if conflicts:
        raise ValueError(
            f"{', '.join(conflicts)} conflict with the shared action_representation: pass only "
            "action_representation (its table fixes them), or build a new table without it."
        )

"""Checks of a table's settings (size, metric, temperature, a-priori rows), each error naming the fix."""

from __future__ import annotations

from typing import Literal, cast

import numpy as np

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

"""
What is logged about the action table and the exploration through SB3's logger: scalars
(``pgra/...``), the table's geometry, its picture (TensorBoard image ``pgra/table``) and
TensorBoard's embedding projector. :class:`~sb3_pgra.ActionRepresentationCallback` calls these.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.logger import Image, Logger
from stable_baselines3.common.vec_env import VecEnv

from sb3_pgra.action_representation import ActionRepresentation
from sb3_pgra.diagnostics import table_geometry, table_image
from sb3_pgra.transitions import Transitions

# Uniform box points of the table's geometry after the initial phase (about 1 s at 2^16 actions),
# fewer beyond 2^16 so that the scores stay within 2^31 (at 2^20: 2,048 points; 20,000 took 70 s there).
GEOMETRY_POINTS = 20_000
GEOMETRY_SCORES = 2**31


def env_attribute(venv: VecEnv, name: str) -> Any | None:
    """:return: Sub-env 0's attribute ``name`` (e.g. the Maze's ``action_features``), or ``None`` if it has none"""
    return venv.get_attr(name, [0])[0] if venv.has_attr(name) else None


def log_exploration(logger: Logger, transitions: Transitions, embeddings: np.ndarray) -> None:
    """A rollout's share of distinct actions and its embeddings' size (``pgra/distinct_actions``, ...)."""
    logger.record_mean("pgra/distinct_actions", len(np.unique(transitions.actions)) / transitions.size)
    logger.record_mean("pgra/embedding_norm", float(np.linalg.norm(embeddings, axis=1).mean()))
    logger.record_mean("pgra/embedding_outside_table", float((np.abs(embeddings) > 1.0).any(axis=1).mean()))


def log_table_statistics(logger: Logger, representation: ActionRepresentation) -> None:
    """The rows' mean size, their share at tanh's bounds, and τ (``pgra/table_abs_mean``, ...)."""
    with th.no_grad():
        table = representation.action_embeddings()
        logger.record("pgra/table_abs_mean", float(table.abs().mean()))
        logger.record("pgra/table_saturation", float((table.abs() > 0.99).float().mean()))
        logger.record("pgra/temperature", representation.current_temperature())


def geometry_of(representation: ActionRepresentation, venv: VecEnv) -> dict[str, float]:
    """:return: :func:`~sb3_pgra.diagnostics.table_geometry` against the env's ``action_features``, if it has them"""
    n_points = min(GEOMETRY_POINTS, max(GEOMETRY_SCORES // representation.n_actions, 1))
    return table_geometry(representation, env_attribute(venv, "action_features"), n_points=n_points, seed=0)


def log_table_picture(logger: Logger, representation: ActionRepresentation, venv: VecEnv, projector: bool, step: int) -> None:
    """
    The table's picture (``pgra/table``), and with ``projector`` the rows in TensorBoard's embedding
    projector in the logger's folder, each labelled by the env's ``item_ids`` if it has them, else
    by its action id.

    :param step: The projector's step (the callback's update count)
    """
    with th.no_grad():
        table = representation.action_embeddings()
    picture = table_image(table, env_attribute(venv, "action_features"))
    logger.record("pgra/table", Image(picture, "HWC"), exclude=("stdout", "log", "json", "csv"))
    if not projector or logger.dir is None:
        return
    from torch.utils.tensorboard import SummaryWriter  # only when asked: it imports TensorBoard's writer

    names = env_attribute(venv, "item_ids")
    labels = [str(name) for name in (range(representation.n_actions) if names is None else names)]
    with SummaryWriter(logger.dir) as writer:
        writer.add_embedding(table.cpu(), metadata=labels, tag="pgra_table", global_step=step)

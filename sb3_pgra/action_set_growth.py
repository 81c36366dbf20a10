"""
An env that gained actions between two ``learn()`` calls: the checks, the random steps on the new
actions, and the table, the trainer, the wrapper and the action spaces grown together.
:meth:`~sb3_pgra.ActionRepresentationCallback.add_actions` drives these.
"""

from __future__ import annotations

import time

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecEnv

from sb3_pgra.action_representation import ActionRepresentation
from sb3_pgra.initial_phase import progress
from sb3_pgra.trainer import RepresentationTrainer
from sb3_pgra.transitions import Transitions, collect_random_transitions
from sb3_pgra.vec_action_embedding import VecActionEmbedding


def new_action_count(
    representation: ActionRepresentation, wrapper: VecActionEmbedding, venv: VecEnv, n_steps: int | str
) -> int:
    """
    Check, before anything changes, that ``venv`` can replace the env ``wrapper`` wraps with more actions.

    :param n_steps: ``add_actions``'s random steps on the new actions (``"auto"`` or an int)
    :return: The number of new actions
    """
    n_before = representation.n_actions
    n_after = VecActionEmbedding.discrete_actions(venv)
    if n_after <= n_before:
        raise ValueError(
            f"The new env has {n_after} actions and the table {n_before}: add_actions() grows the action set. "
            "To take actions away, retire them (model.policy.action_representation.retire_actions(ids)) or mask them "
            "(the env's action_masks())."
        )
    if n_steps != "auto" and representation.row_encoder is not None:
        raise ValueError(f"Rows from action_features need no fitting phase: leave n_steps at 'auto', got {n_steps!r}.")
    if n_steps != "auto" and (not isinstance(n_steps, int) or n_steps < 1):
        raise ValueError(f"n_steps must be 'auto' or an int >= 1, got {n_steps!r}.")
    if venv.num_envs != wrapper.num_envs:
        raise ValueError(
            f"The new env has {venv.num_envs} sub-envs and the model's {wrapper.num_envs}: the model's rollout "
            "buffer is sized for its own, so give the new env as many."
        )
    VecActionEmbedding.check_observations(representation, venv)
    return n_after - n_before


def collect_on_new_actions(
    venv: VecEnv, new_ids: np.ndarray, steps: int, rng: np.random.Generator, informative_key: str | None, progress_bar: bool
) -> tuple[Transitions, dict[str, float]]:
    """
    :return: The transitions of ``steps`` uniformly random steps among ``new_ids`` (those
        ``informative_key`` keeps), and their count and time
    """
    start = time.perf_counter()
    with progress(progress_bar, total=steps, desc="PG-RA new actions: random steps", unit="step") as bar:
        data = collect_random_transitions(venv, steps, rng, informative_key, None if bar is None else bar.update, new_ids)
    if data.size == 0:
        raise ValueError(
            f"{steps} random steps on the new actions kept no transition under transition_filter={informative_key!r}: "
            "take more steps (n_steps)."
        )
    return data, {"transitions": float(data.size), "collect_time_s": time.perf_counter() - start}


def grow_action_set(
    model: BaseAlgorithm,
    wrapper: VecActionEmbedding,
    trainer: RepresentationTrainer,
    venv: VecEnv,
    rows: np.ndarray | None = None,
    features: np.ndarray | None = None,
) -> None:
    """
    Append one row per new action of ``venv`` to the model's table (``rows`` or random; from
    ``features`` for rows computed from action features), extend the trainer's optimiser state to
    them, re-point ``wrapper`` at ``venv``, and give the model, its policy and every VecEnv wrapper
    above ``wrapper`` the grown action space.
    """
    representation = trainer.representation
    n_before = representation.n_actions
    representation.add_actions(VecActionEmbedding.discrete_actions(venv) - n_before, rows, features)
    trainer.grow(n_before)
    wrapper.set_venv(venv)
    wrapper.publish_action_space(model)

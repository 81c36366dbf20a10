"""The built-in envs' check of an incoming action, with the fix for the most common slip."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces


def check_discrete_action(action: Any, space: spaces.Space) -> None:
    """
    :param action: What ``step`` was given
    :param space: The env's action space (a ``Discrete`` one)
    :raises ValueError: For an action outside ``space``; a float vector (a PG-RA embedding that
        reached the env without going through :class:`~sb3_pgra.VecActionEmbedding`) is named as such
    """
    if space.contains(action):
        return
    message = f"Action {action!r} is not in {space}."
    if np.ndim(action) == 1 and np.issubdtype(np.asarray(action).dtype, np.floating):
        message += (
            f" A float vector of length {np.size(action)} is a PG-RA model's embedding: step this env through "
            "VecActionEmbedding, which maps it to an action id. To evaluate, pass the model's own env "
            "(evaluate_policy(model, model.get_env())) or wrap the evaluation env with the model's table "
            "(VecActionEmbedding(eval_venv, action_representation=model.policy.action_representation)); to "
            "deploy, use model.policy.predict_discrete(obs)."
        )
    raise ValueError(message)

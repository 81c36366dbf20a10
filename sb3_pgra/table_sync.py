"""An evaluation env given a model's table, as SB3's ``sync_envs_normalization`` gives it ``VecNormalize``'s statistics."""

from __future__ import annotations

from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecEnv, unwrap_vec_wrapper

from sb3_pgra.action_representation import ActionRepresentation
from sb3_pgra.vec_action_embedding import VecActionEmbedding


def sync_action_representation(source: VecEnv | BaseAlgorithm, eval_env: VecEnv) -> None:
    """
    Give ``eval_env``'s :class:`VecActionEmbedding` the table of ``source``, as SB3's
    ``sync_envs_normalization`` gives an evaluation env the training env's ``VecNormalize``
    statistics. The module is shared, not copied: the evaluation env follows it as it learns.

    :param source: A PG-RA model (its policy's table) or a VecEnv with a :class:`VecActionEmbedding`
        in its wrapper stack (that wrapper's table)
    :param eval_env: A VecEnv with a :class:`VecActionEmbedding` in its wrapper stack
    """
    if isinstance(source, BaseAlgorithm):
        table = getattr(source.policy, "action_representation", None)
        if not isinstance(table, ActionRepresentation):
            raise TypeError(f"{type(source.policy).__name__} holds no action table: pass a PG-RA model (PGRAPolicy).")
    else:
        wrapper = unwrap_vec_wrapper(source, VecActionEmbedding)
        if not isinstance(wrapper, VecActionEmbedding):
            raise TypeError(f"{type(source).__name__} has no VecActionEmbedding in its wrapper stack: pass the training env.")
        table = wrapper.action_representation
    target = unwrap_vec_wrapper(eval_env, VecActionEmbedding)
    if not isinstance(target, VecActionEmbedding):
        raise TypeError(
            f"The evaluation env ({type(eval_env).__name__}) has no VecActionEmbedding in its wrapper stack: wrap it, "
            "VecActionEmbedding(venv, embedding_dim=d), before syncing."
        )
    if target.action_representation is not table:
        target.set_action_representation(table)
        target.publish_action_space(env=eval_env)  # wrappers above it carry the new table's space
    else:
        target.table_given = True

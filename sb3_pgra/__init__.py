"""sb3-pgra: policy gradients with learned action representations (PG-RA) for Stable-Baselines3."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"  # the one version source (pyproject.toml reads it)

from sb3_pgra import envs
from sb3_pgra.action_representation import ActionRepresentation
from sb3_pgra.approximate_index import ApproximateIndex
from sb3_pgra.behaviour_cloning import BehaviourCloningCallback
from sb3_pgra.callbacks import ActionRepresentationCallback
from sb3_pgra.diagnostics import box_shares, neighbour_agreement, structure_r2, table_geometry
from sb3_pgra.embedding_space import EmbeddingSpace, PolicyEmbeddings
from sb3_pgra.envs import MazeEnv, register_envs
from sb3_pgra.features import FourierFeaturesExtractor
from sb3_pgra.policies import (
    EmbeddingActorCriticPolicy,
    MultiInputEmbeddingActorCriticPolicy,
    MultiInputPGRAPolicy,
    PGRAPolicy,
)
from sb3_pgra.table_sync import sync_action_representation
from sb3_pgra.td3_policies import (
    EmbeddingTD3Policy,
    MultiInputEmbeddingTD3Policy,
    MultiInputPGRATD3Policy,
    PGRATD3Policy,
)
from sb3_pgra.transitions import Transitions
from sb3_pgra.vec_action_embedding import UnfittedTableWarning, VecActionEmbedding

if TYPE_CHECKING:
    from sb3_pgra.envs import NGramRecommenderEnv, synthetic_click_log, synthetic_item_structure

register_envs()

_FROM_ENVS = ("NGramRecommenderEnv", "synthetic_click_log", "synthetic_item_structure")  # pandas/scipy: on first use


def __getattr__(name: str) -> Any:
    if name not in _FROM_ENVS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(envs, name)


__all__ = [  # noqa: RUF022 (in the order a user meets them, each alias beside its class)
    # The env wrapper: embeddings in, the nearest row's discrete action out
    "VecActionEmbedding",
    "EmbeddingSpace",
    "ApproximateIndex",
    # The policies acting in the embedding space, each class under its canonical name and its
    # SB3-style alias (the name user code writes)
    "EmbeddingActorCriticPolicy",
    "PGRAPolicy",
    "MultiInputEmbeddingActorCriticPolicy",
    "MultiInputPGRAPolicy",
    "EmbeddingTD3Policy",
    "PGRATD3Policy",
    "MultiInputEmbeddingTD3Policy",
    "MultiInputPGRATD3Policy",
    "FourierFeaturesExtractor",
    # The callback that fits the table f̂ and ĝ, the module it fits, and what it fits on
    "ActionRepresentationCallback",
    "ActionRepresentation",
    "Transitions",
    "BehaviourCloningCallback",
    # Evaluating and deploying: predictions that name their table, an eval env given the table
    "PolicyEmbeddings",
    "sync_action_representation",
    "UnfittedTableWarning",
    # Built-in domains
    "MazeEnv",
    "NGramRecommenderEnv",
    "synthetic_click_log",
    "synthetic_item_structure",
    # Diagnostics of a learned table
    "box_shares",
    "neighbour_agreement",
    "structure_r2",
    "table_geometry",
]

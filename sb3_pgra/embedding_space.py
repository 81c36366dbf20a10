"""
The action space a PG-RA policy acts in (a box of embeddings that carries its action table's
layout), and the embeddings a policy predicts, which name the table they were predicted for.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_pgra.action_representation import ActionRepresentation


class EmbeddingSpace(spaces.Box):
    """
    The action space of a :class:`VecActionEmbedding`: the box ``[-bound, bound]^d``.

    The bound lies far outside the table's ``[-1, 1]^d`` on purpose. SB3 clips sampled actions to
    the space's bounds (and needs them finite); clipping a Gaussian sample to the table's box would
    pile the exploration mass onto its boundary, while an unclipped far-out sample maps to a row on
    the table's edge (in the Maze, a large displacement), which is what exploration here needs.

    It also carries what a policy needs to build (or share) the action-representation module: the
    layout, and the wrapper's own module, which a policy built on this space takes (one table for
    the env and the model).

    :param n_actions: Number of discrete actions of the wrapped env
    :param embedding_dim: Dimension d
    :param representation_kwargs: Keyword arguments of :class:`ActionRepresentation` other than
        ``n_actions``, ``embedding_dim`` and ``initial_embeddings``
    :param bound: Half-width of the box
    :param representation: The wrapper's module (not pickled: a saved policy saves its own)
    """

    def __init__(
        self,
        n_actions: int,
        embedding_dim: int,
        representation_kwargs: dict[str, Any],
        bound: float = 10.0,
        representation: ActionRepresentation | None = None,
    ):
        super().__init__(low=-bound, high=bound, shape=(embedding_dim,), dtype=np.float32)
        self.n_actions = int(n_actions)
        self.representation_kwargs = dict(representation_kwargs)
        self.representation = representation

    @classmethod
    def of_table(cls, representation: ActionRepresentation, bound: float) -> EmbeddingSpace:
        """:return: The space of this table, carrying it and its layout (the inverse of :meth:`build_representation`)."""
        rep = representation
        kwargs: dict[str, Any] = dict(
            observation_space=rep.observation_space, metric=rep.metric, g_net_arch=rep.g_net_arch, temperature=rep.temperature
        )
        if rep.g_inputs is not None:
            kwargs["g_inputs"] = rep.g_inputs
        if rep.action_features is not None:  # the width only: the features are saved with the weights
            kwargs.update(action_features=rep.action_features.shape[1], feature_net_arch=rep.feature_net_arch)
        return cls(rep.n_actions, rep.embedding_dim, kwargs, bound=bound, representation=rep)

    def build_representation(self) -> ActionRepresentation:
        """:return: A new (untrained) module of the right shape, e.g. to load saved weights into."""
        representation = ActionRepresentation(
            n_actions=self.n_actions, embedding_dim=self.shape[0], **self.representation_kwargs
        )
        return representation

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["representation"] = None
        return state

    def __setstate__(self, state: Iterable[tuple[str, Any]] | Mapping[str, Any]) -> None:
        state = dict(state)
        state.pop("_wrapper_ref", None)  # pickled when the space named its wrapper
        state.setdefault("representation", None)
        super().__setstate__(state)

    def __eq__(self, other: object) -> bool:
        # Two spaces of the same d but different |A| must not pass SB3's env/model space check.
        return super().__eq__(other) and getattr(other, "n_actions", None) == self.n_actions

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"EmbeddingSpace(embedding_dim={self.shape[0]}, n_actions={self.n_actions}, bound={float(self.high[0])})"

    def __str__(self) -> str:
        # What SB3's space checks print (set_env, load(env=...), algorithms that need Discrete actions): the fix with it.
        return (
            f"{self!r} (a PG-RA model's action space: it acts on envs wrapped in VecActionEmbedding, e.g. "
            "VecActionEmbedding(venv, action_representation=model.policy.action_representation); MaskablePPO "
            "needs Discrete actions: A2C, PPO and TRPO follow the env's action_masks() through the wrapper)"
        )


class PolicyEmbeddings(np.ndarray):
    """
    Embeddings predicted by a PG-RA policy (``model.predict``), which name the module of that
    policy as ``action_representation``. A :class:`~sb3_pgra.VecActionEmbedding` not bound to a
    model maps them through it: ``model.predict``'s actions on an evaluation env, or on an env given
    to ``A2C.load(path, env=...)``, map through the model's table with no setup (rollouts that SB3
    takes from the policy's forward pass are not named: ``learn`` binds through the callback or
    :func:`~sb3_pgra.sync_action_representation`). Otherwise a plain ``np.ndarray``; arithmetic
    and views keep the name, copies through ``np.array`` drop it.
    """

    action_representation: ActionRepresentation | None

    def __array_finalize__(self, obj: Any) -> None:
        self.action_representation = getattr(obj, "action_representation", None)


def name_table(embeddings: np.ndarray, representation: ActionRepresentation) -> PolicyEmbeddings:
    """:return: A view of ``embeddings`` that names ``representation`` (:class:`PolicyEmbeddings`)"""
    named = embeddings.view(PolicyEmbeddings)
    named.action_representation = representation
    return named

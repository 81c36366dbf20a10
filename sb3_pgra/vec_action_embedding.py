"""A VecEnv wrapper that exposes a ``Discrete(n)`` env as a continuous embedding space."""

from __future__ import annotations

import pickle
import warnings
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from gymnasium import spaces
from sb3_contrib.common.maskable.utils import get_action_masks
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize, unwrap_vec_wrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from sb3_pgra.action_representation import ActionRepresentation
from sb3_pgra.approximate_index import ApproximateIndex
from sb3_pgra.embedding_space import EmbeddingSpace, PolicyEmbeddings  # EmbeddingSpace: where earlier saved models pickled it
from sb3_pgra.table_spec import check_shared_table, validate_table_spec
from sb3_pgra.transitions import (
    Transitions,
    check_finite_observations,
    concatenate_observations,
    informative_flags,
    map_observation,
    next_observations_with_terminals,
)

DISCRETE_ACTION_KEY = "discrete_action"


class UnfittedTableWarning(UserWarning):
    """
    A model acts through a random table that nothing fitted or is training: its actions are
    arbitrary. Silence it where that is meant (a random-table baseline):
    ``warnings.simplefilter("ignore", UnfittedTableWarning)``.
    """


class Recording(NamedTuple):
    """What :meth:`VecActionEmbedding.pop_recorded` returns."""

    transitions: Transitions
    embeddings: np.ndarray
    informative: np.ndarray  # per transition: flagged by the wrapper's informative_key (all True without one)


class VecActionEmbedding(VecEnvWrapper):
    """
    Wrap a VecEnv of ``Discrete(n)`` envs so that its actions are embeddings in ``R^d``.

    Each incoming embedding is mapped, in the main process and for all sub-envs at once, to the
    action whose row of the learned table is nearest; the action taken is reported as
    ``info["discrete_action"]``. Envs with an ``action_masks()`` method (sb3-contrib's convention,
    e.g. under its ``ActionMasker``) map to the nearest *valid* row, the masks read every step. While ``recording`` is on (the
    :class:`~sb3_pgra.ActionRepresentationCallback` turns it on) the exact (s, a, s') tuples are
    kept, terminal observations included, for training the table, each flagged by the info entry
    ``informative_key`` when one is set (the callback's ``transition_filter``).

    Put observation/reward normalisation (``VecNormalize``) on top of this wrapper, so that the
    table learns from raw observations: beneath it, ``norm_obs`` is refused.

    Whose table it maps through, explicitly: a model built on this wrapper takes the wrapper's
    table (one table for env and policy); the callback gives the wrapper the model's table (after
    ``A2C.load(path, env=...)``); :func:`~sb3_pgra.sync_action_representation` gives an evaluation env the
    training env's or a model's; ``action_representation=`` shares one from the start. A wrapper
    left with a random table that nothing fitted, gave or holds (an evaluation env) maps the
    embeddings a PG-RA policy predicts through that policy's table (they name it:
    :class:`~sb3_pgra.PolicyEmbeddings`), so ``evaluate_policy(model, env)``, ``EvalCallback`` and
    rl-zoo3's evaluation env map through the model's; any other embeddings (an off-policy
    algorithm's random warm-up, a loaded model's rollouts trained without the callback) through its
    own table, with an :class:`UnfittedTableWarning` that names the fix if that table is random.

    :param venv: The VecEnv to wrap (Dummy or Subproc), with a ``Discrete`` action space
    :param embedding_dim: Dimension d of the embedding space (default: that of ``initial_embeddings``,
        else 2; the paper: 2 on the Maze, 16-64 on the recommender domains)
    :param initial_embeddings: Optional a-priori table of shape ``(n, d)`` with entries in
        ``[-1, 1]``; random otherwise
    :param metric: ``"euclidean"`` (default) or ``"dot"``
    :param g_net_arch: Hidden layers of ĝ(s, s') (default: none, the paper's single layer)
    :param temperature: τ of the supervised softmax: ``"learned"`` (default) or a number (the
        paper's 1.0; see :class:`~sb3_pgra.ActionRepresentation`)
    :param action_representation: An existing module to share instead of creating one (e.g.
        ``model.policy.action_representation`` for an evaluation env)
    :param action_bound: Half-width of the action box; SB3 clips samples to it. Keep it well
        outside the table's ``[-1, 1]`` (see :class:`EmbeddingSpace`)
    :param action_features: Optional ``(n, k)`` per-action features: rows are then computed from
        them by a small network, ``tanh(h(features))``, so that actions never taken get meaningful
        rows (see :class:`~sb3_pgra.ActionRepresentation`); default: one free row per action. A
        string names the env attribute that holds them (e.g. the Maze's ``"actuator_bits"``), for
        settings files that cannot hold an array, such as rl-zoo3's
    :param feature_net_arch: Hidden layers of h (default ``(64,)``)
    :param g_inputs: The parts of the observation ĝ(s, s') reads: Dict keys, or column indices into
        the flattened observation (default: all of it). Leave out an echo of the action (a
        recommender's "recommended" id), which the callback warns about
    :param mapping: ``"exact"`` (default): the nearest valid row; ``"approximate"``: the nearest
        valid row among those an inverted-file index proposes (:class:`~sb3_pgra.ApproximateIndex`,
        needs ``pip install "sb3-pgra[ann]"``), for tables of millions of rows
    :param mapping_kwargs: Settings of the approximate mapping's :class:`~sb3_pgra.ApproximateIndex`
        (``n_probe``, ``candidates``, ``rebuild_every``, ...)
    """

    action_space: EmbeddingSpace  # always set from _make_space()

    def __init__(
        self,
        venv: VecEnv,
        embedding_dim: int | None = None,
        initial_embeddings: np.ndarray | None = None,
        metric: str | None = None,
        g_net_arch: Sequence[int] | None = None,
        action_representation: ActionRepresentation | None = None,
        action_bound: float = 10.0,
        temperature: float | str | None = None,
        action_features: np.ndarray | str | None = None,
        feature_net_arch: Sequence[int] | None = None,
        g_inputs: Sequence[str] | Sequence[int] | None = None,
        mapping: str = "exact",
        mapping_kwargs: dict[str, Any] | None = None,
    ):
        if mapping not in ("exact", "approximate"):
            raise ValueError(f'mapping must be "exact" or "approximate", got {mapping!r}.')
        if mapping_kwargs and mapping == "exact":
            raise ValueError('mapping_kwargs configure the approximate mapping: pass mapping="approximate" with them.')
        self.mapping = mapping
        self.approximate_index = ApproximateIndex(**(mapping_kwargs or {})) if mapping == "approximate" else None
        if not np.isfinite(action_bound) or action_bound < 1.0:
            raise ValueError(f"action_bound must be finite and >= 1 (the table spans [-1, 1]), got {action_bound}.")
        self.action_bound = float(action_bound)
        normalize = unwrap_vec_wrapper(venv, VecNormalize)
        if normalize is not None and normalize.norm_obs:
            raise ValueError(
                "VecActionEmbedding wraps a VecNormalize with norm_obs=True: the table would learn from observations whose "
                "normalisation keeps changing. Put VecNormalize on top instead: VecNormalize(VecActionEmbedding(venv, ...))."
            )
        n_actions = self.discrete_actions(venv)
        if isinstance(action_features, str):
            action_features = self._env_features(venv, action_features)
        assert isinstance(venv.action_space, spaces.Discrete)  # checked by discrete_actions
        # Table row i is the env's action start + i (Discrete(n, start=1) envs act with 1..n).
        self.action_start = int(venv.action_space.start)
        # sb3-contrib's convention: an env (or its ActionMasker) with action_masks() has its masks read every step.
        self.masked = bool(venv.has_attr("action_masks"))
        shared_given = action_representation is not None
        if action_representation is None:
            if embedding_dim is None:  # the a-priori table's width, else 2
                embedding_dim = 2 if initial_embeddings is None else int(np.shape(initial_embeddings)[-1])
            validate_table_spec(n_actions, embedding_dim, metric or "euclidean")
            action_representation = ActionRepresentation(
                venv.observation_space,
                n_actions,
                int(embedding_dim),
                metric or "euclidean",
                g_net_arch or (),
                initial_embeddings,
                "learned" if temperature is None else temperature,
                action_features,
                (64,) if feature_net_arch is None else feature_net_arch,
                g_inputs,
            )
        else:
            check_shared_table(
                action_representation,
                embedding_dim=embedding_dim,
                metric=metric,
                g_net_arch=None if g_net_arch is None else tuple(g_net_arch),
                temperature=temperature,
                g_inputs=None if g_inputs is None else tuple(g_inputs),
                initial_embeddings=initial_embeddings,
                action_features=action_features,
                feature_net_arch=feature_net_arch,
            )
        self.recording = False
        self.informative_key: str | None = None
        self._recorded: list[tuple[VecEnvObs, np.ndarray, VecEnvObs, np.ndarray, np.ndarray]] = []
        self._last_obs: VecEnvObs | None = None
        self._pending: tuple[np.ndarray, np.ndarray] | None = None
        self._warned_unfitted = False
        self._known_fitted: ActionRepresentation | None = None  # the table last seen fitted (or given)
        # A shared module is meant as it is; a table drawn here is meant only once a policy holds it.
        self.table_given = shared_given
        self.action_representation = action_representation  # set before the space refers to it
        self._check_representation(action_representation, venv, n_actions)
        super().__init__(venv, action_space=self._make_space())

    # --- the table -------------------------------------------------------------------------------
    @staticmethod
    def discrete_actions(venv: VecEnv) -> int:
        """:return: The number of actions of ``venv``'s ``Discrete`` action space (a ``TypeError`` naming the fix otherwise)"""
        if not isinstance(venv.action_space, spaces.Discrete):
            raise TypeError(
                f"VecActionEmbedding wraps envs with a Discrete action space, got {venv.action_space}. "
                "MultiDiscrete or MultiBinary actions can be enumerated into one Discrete space first "
                "(e.g. the Maze's 2^n actuator subsets)."
            )
        return int(venv.action_space.n)

    @staticmethod
    def _env_features(venv: VecEnv, name: str) -> np.ndarray:
        """:return: The per-action features that sub-env 0 holds as attribute ``name``."""
        if not venv.has_attr(name):
            raise ValueError(
                f"action_features={name!r} names no attribute of the env: pass the (n_actions, k) array itself, "
                "or the name of an env attribute that holds it (the Maze's is 'actuator_bits')."
            )
        return np.asarray(venv.get_attr(name, [0])[0])

    @staticmethod
    def _check_representation(representation: ActionRepresentation, venv: VecEnv, n_actions: int) -> None:
        if representation.n_actions != n_actions:
            raise ValueError(
                f"The action-representation table has {representation.n_actions} rows but the wrapped env has "
                f"{n_actions} actions: the model or table was trained on a different env (one row per action)."
            )
        VecActionEmbedding.check_observations(representation, venv)

    @staticmethod
    def check_observations(representation: ActionRepresentation, venv: VecEnv) -> None:
        """Raise a ``ValueError`` unless ``venv``'s observations have the shape the module was built for."""
        if representation.observation_space.shape != venv.observation_space.shape:
            raise ValueError(
                f"The action-representation module was built for observations of shape "
                f"{representation.observation_space.shape}, the wrapped env has {venv.observation_space.shape}."
            )

    def _make_space(self) -> EmbeddingSpace:
        return EmbeddingSpace.of_table(self.action_representation, self.action_bound)

    def publish_action_space(self, model: BaseAlgorithm | None = None, env: VecEnv | None = None) -> None:
        """
        Give every VecEnv wrapper above this one in ``env``'s stack (default: the model's env; each
        copied the space when it was built) and the model (whose saved space ``load`` checks envs
        against) and its policy this wrapper's action space: the one place that rewrites them,
        after the action set grew or the wrapper was given another table.

        :param model: The model trained on an env with this wrapper in its stack
        :param env: The stack this wrapper is in, if not the model's env
        """
        space = self.action_space
        if model is not None:
            model.action_space = model.policy.action_space = space
            env = model.get_env() if env is None else env
        while isinstance(env, VecEnvWrapper) and env is not self:
            env.action_space = space
            env = env.venv

    @property
    def embedding_dim(self) -> int:
        return self.action_representation.embedding_dim

    def set_action_representation(self, action_representation: ActionRepresentation) -> None:
        """
        Map through another module from now on, e.g. ``model.policy.action_representation`` after
        ``A2C.load(path, env=...)`` (the :class:`~sb3_pgra.ActionRepresentationCallback` does this
        itself; :func:`~sb3_pgra.sync_action_representation` finds the wrapper in a stack of VecEnv wrappers).

        :param action_representation: The module to use; its table must have one row per action
        """
        self._check_representation(action_representation, self.venv, self.action_space.n_actions)
        if action_representation.embedding_dim != self.embedding_dim:
            raise ValueError(
                f"The table has embedding_dim={action_representation.embedding_dim}, this wrapper "
                f"{self.embedding_dim}: wrap the env with embedding_dim={action_representation.embedding_dim}."
            )
        self.action_representation = action_representation
        self.table_given = True
        self.action_space = self._make_space()  # carries the new module's metric and ĝ layout

    @property
    def has_table(self) -> bool:
        """
        Whether the wrapper's table is meant as it is: given (``action_representation=``,
        :meth:`set_action_representation`), held by a policy, fitted, or an a-priori table; a
        random table that is none of these is warned about when it maps. Embeddings a policy
        predicted map through that policy's table unless the wrapper is bound to a model (given a
        table, or held by a policy): :meth:`table_for`.
        """
        own = self.action_representation
        return self.table_given or own.held_by_policy or bool(own.fitted) or not getattr(own, "random_table", True)

    def embeddings_to_actions(self, embeddings: np.ndarray, action_masks: np.ndarray | None = None) -> np.ndarray:
        """
        :param embeddings: Shape ``(num_envs, d)``
        :param action_masks: Optional ``(num_envs, n)`` booleans, true for the valid actions
        :return: Discrete action ids (table rows), shape ``(num_envs,)``: the nearest valid row
            that is not retired (:meth:`~sb3_pgra.ActionRepresentation.retire_actions`), in the
            table of :meth:`table_for` these embeddings
        """
        table = self.table_for(embeddings)
        return table.map_to_actions(np.asarray(embeddings), action_masks, self.approximate_index).cpu().numpy()

    def table_for(self, embeddings: np.ndarray) -> ActionRepresentation:
        """
        :return: The table these embeddings map through: the wrapper's own if it was given one or a
            policy holds it (it is bound to a model); else the table the predicting policy named
            (:class:`~sb3_pgra.PolicyEmbeddings`); else its own, which it warns about unless it
            :attr:`has_table` (fitted, or a-priori)
        """
        own = self.action_representation
        named = embeddings.action_representation if isinstance(embeddings, PolicyEmbeddings) else None
        if named is None or named is own or self.table_given or own.held_by_policy:
            if not self.has_table:
                self._warn_no_table()
            return own
        if named.n_actions != self.action_space.n_actions or named.embedding_dim != self.embedding_dim:
            raise ValueError(
                f"These embeddings come from a policy whose table has {named.n_actions} rows of width "
                f"{named.embedding_dim}, and this wrapper's env has {self.action_space.n_actions} actions and "
                f"embedding_dim={self.embedding_dim}: step the env the model was built for."
            )
        self.check_observations(named, self.venv)
        return named

    # --- VecEnv API ------------------------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        obs = self.venv.reset()
        self._last_obs = map_observation(np.array, obs)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._warn_if_unfitted()
        if self.action_representation.n_actions != self.action_space.n_actions:
            raise ValueError(
                f"The table now has {self.action_representation.n_actions} actions and this wrapper's env "
                f"{self.action_space.n_actions}: actions were added through another env "
                "(ActionRepresentationCallback.add_actions). Re-point this wrapper at an env with all of them: "
                "env.set_venv(venv)."
            )
        # asanyarray: a policy's prediction keeps the table it names (PolicyEmbeddings) through the conversion.
        embeddings = np.asanyarray(actions, dtype=np.float32)
        if embeddings.shape not in ((self.num_envs, self.embedding_dim), (self.num_envs * self.embedding_dim,)):
            transposed = embeddings.shape == (self.embedding_dim, self.num_envs)
            raise ValueError(
                f"VecActionEmbedding expects one embedding per sub-env, shape ({self.num_envs}, {self.embedding_dim}), "
                f"got {embeddings.shape}" + (": transposed?" if transposed else ".")
            )
        embeddings = embeddings.reshape(self.num_envs, self.embedding_dim)
        discrete = self.embeddings_to_actions(embeddings, get_action_masks(self.venv) if self.masked else None)
        self._pending = (discrete, np.asarray(embeddings))
        self.venv.step_async(discrete + self.action_start)

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        assert self._pending is not None, "step_wait() without step_async()"
        discrete, embeddings = self._pending
        for info, action in zip(infos, discrete):
            info[DISCRETE_ACTION_KEY] = int(action) + self.action_start
        if self.recording and self._last_obs is not None:
            next_obs = next_observations_with_terminals(obs, dones, infos)
            check_finite_observations(next_obs)
            self._recorded.append(
                (self._last_obs, discrete, next_obs, embeddings, informative_flags(infos, self.informative_key))
            )
        # Kept for the next tuple's s; copied, since a VecEnv may reuse its observation buffers.
        self._last_obs = map_observation(np.array, obs) if self.recording else obs
        return obs, rewards, dones, infos

    def pop_recorded(self) -> Recording | None:
        """
        :return: The transitions recorded since the last call, the embeddings that chose their
            actions and their ``informative_key`` flags, or ``None`` if nothing was recorded
        """
        if not self._recorded:
            return None
        obs, actions, next_obs, embeddings, informative = zip(*self._recorded)
        self._recorded = []
        return Recording(
            Transitions(
                concatenate_observations(list(obs)), np.concatenate(actions), concatenate_observations(list(next_obs))
            ),
            np.concatenate(embeddings),
            np.concatenate(informative),
        )

    def _warn_if_unfitted(self) -> None:
        # Recording on: ActionRepresentationCallback trains the table from these steps.
        representation = self.action_representation
        if self._warned_unfitted or self.recording or representation is self._known_fitted:
            return  # every step: the cheap checks first
        if bool(representation.fitted) or not getattr(representation, "random_table", True):
            self._known_fitted = representation  # fitted, or a table the user gave: it stays so
            return
        if not representation.held_by_policy:
            return  # not a policy's table: table_for warns
        self._warned_unfitted = True
        warnings.warn(
            "This PG-RA model acts through its random table, which was never fitted, and no ActionRepresentationCallback "
            "is training it: its actions are arbitrary. Pass model.learn(..., callback=ActionRepresentationCallback()). "
            "If a random table is what you mean (the random-table baseline), silence this with "
            'warnings.simplefilter("ignore", sb3_pgra.UnfittedTableWarning).',
            UnfittedTableWarning,
            stacklevel=3,
        )

    def _warn_no_table(self) -> None:
        if self._warned_unfitted:
            return
        self._warned_unfitted = True
        warnings.warn(
            "VecActionEmbedding maps through a random table that was never fitted and that no model holds or gave it: "
            "its actions are arbitrary. Build the model on this env, or give it the model's table: "
            "sync_action_representation(model, env) (model.predict's embeddings need neither: they name their table).",
            UnfittedTableWarning,
            stacklevel=5,
        )

    # --- persistence, like VecNormalize ------------------------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        for key in ("venv", "class_attributes", "_recorded", "_last_obs", "_pending", "_known_fitted"):
            state.pop(key, None)
        state["table_given"] = False  # a copy is meant as it is only if fitted or a-priori (has_table)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._recorded, self._last_obs, self._pending = [], None, None
        self.__dict__.setdefault("_warned_unfitted", False)  # pickled before it existed (set_venv sets the env's own)
        self.__dict__.setdefault("table_given", False)
        self.__dict__.setdefault("mapping", "exact")  # pickled before the approximate mapping existed
        self.__dict__.setdefault("approximate_index", None)
        self._known_fitted = None

    def set_venv(self, venv: VecEnv) -> None:
        """
        Set the wrapped VecEnv after loading; it must match the saved table.

        :param venv: VecEnv with a ``Discrete`` action space of the saved size
        """
        self._check_representation(self.action_representation, venv, self.discrete_actions(venv))
        assert isinstance(venv.action_space, spaces.Discrete)  # checked by discrete_actions
        self.action_start = int(venv.action_space.start)
        self.masked = bool(venv.has_attr("action_masks"))
        VecEnvWrapper.__init__(self, venv, action_space=self._make_space())

    def save(self, save_path: str) -> None:
        """
        Save the wrapper (its table and settings, not the wrapped env), like ``VecNormalize.save``.

        :param save_path: File path
        """
        with open(save_path, "wb") as file_handler:
            pickle.dump(self, file_handler)

    @staticmethod
    def load(load_path: str, venv: VecEnv) -> VecActionEmbedding:
        """
        Load a saved wrapper onto a VecEnv, like ``VecNormalize.load``.

        :param load_path: File written by :meth:`save`
        :param venv: The VecEnv to wrap
        """
        with open(load_path, "rb") as file_handler:
            wrapper = pickle.load(file_handler)
        if not isinstance(wrapper, VecActionEmbedding):
            raise TypeError(f"{load_path} does not hold a VecActionEmbedding (got {type(wrapper).__name__}).")
        wrapper.set_venv(venv)
        return wrapper


def __getattr__(name: str) -> Any:
    # Imported from here before it had its own module (table_sync imports this one, hence no plain import).
    if name == "sync_action_representation":
        from sb3_pgra.table_sync import sync_action_representation

        return sync_action_representation
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

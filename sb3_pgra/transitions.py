"""(s, a, s') transitions: exact next observations at episode ends, and a buffer of recent ones."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple, TypeVar, cast

import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib.common.maskable.utils import get_action_masks
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs

Observation = np.ndarray | dict[str, np.ndarray]
_In = TypeVar("_In")
_Out = TypeVar("_Out")


class Transitions(NamedTuple):
    """A batch of transitions; observations are arrays, or dicts of arrays for Dict spaces."""

    observations: Observation
    actions: np.ndarray
    next_observations: Observation

    @property
    def size(self) -> int:
        """Number of transitions (``len()`` stays the tuple's field count, as NamedTuple needs)."""
        return len(self.actions)


def map_observation(fn: Callable[[_In], _Out], obs: _In | dict[str, _In]) -> _Out | dict[str, _Out]:
    """Apply ``fn`` to an observation array, or to every array of a Dict observation."""
    if isinstance(obs, dict):
        return {key: fn(value) for key, value in obs.items()}
    return fn(obs)


def concatenate_observations(parts: list[Observation]) -> Observation:
    """Concatenate observation batches along the first axis."""
    if isinstance(parts[0], dict):
        return {key: np.concatenate([part[key] for part in parts]) for key in parts[0]}
    return np.concatenate(cast("list[np.ndarray]", parts))  # arrays: the first part is not a dict


def concatenate_transitions(parts: list[Transitions]) -> Transitions:
    """:return: The transitions of ``parts``, in order."""
    return Transitions._make(concatenate_observations(list(part)) for part in zip(*parts))


def select_rows(parts: tuple, index: slice | np.ndarray | th.Tensor) -> tuple:
    """:return: The rows ``index`` of every part of an (observations, actions, next observations) tuple."""
    return tuple(map_observation(lambda value: value[index], part) for part in parts)


def next_observations_with_terminals(new_obs: VecEnvObs, dones: np.ndarray, infos: list[dict]) -> Observation:
    """
    The true s' of every sub-env. A VecEnv resets finished sub-envs at once and returns the next
    episode's first observation; the observation that ended the episode is in
    ``infos[i]["terminal_observation"]``.

    :param new_obs: Observations returned by ``VecEnv.step_wait``
    :param dones: Episode-end flags returned with them
    :param infos: Infos returned with them
    :return: A copy of ``new_obs`` with the terminal observations put back
    """
    next_obs = map_observation(np.array, new_obs)  # copy: the caller keeps new_obs for the next step
    for env_index in np.flatnonzero(dones):
        terminal = infos[env_index]["terminal_observation"]
        if isinstance(next_obs, dict):
            for key in next_obs:
                next_obs[key][env_index] = terminal[key]
        else:
            next_obs[env_index] = terminal
    return next_obs


def informative_flags(infos: list[dict], info_key: str | None) -> np.ndarray:
    """
    :param infos: The infos of one VecEnv step
    :param info_key: A boolean info entry that marks the transitions that reveal their action
        (e.g. ``"accepted"``: the user followed the recommendation); ``None``: all do
    :return: One flag per sub-env
    """
    if info_key is None:
        return np.ones(len(infos), dtype=bool)
    try:
        return np.array([bool(info[info_key]) for info in infos])
    except KeyError:
        raise KeyError(
            f"transition_filter={info_key!r}, but the env's info has no {info_key!r} entry (it has "
            f"{sorted(infos[0])}): name an entry the env reports, or pass transition_filter=None."
        ) from None


def check_finite_observations(obs: VecEnvObs) -> None:
    """Refuse NaN/inf observations (terminal ones included) before they train the table."""
    arrays = obs.values() if isinstance(obs, dict) else [obs]
    for array in arrays:
        array = np.asarray(array)
        if np.issubdtype(array.dtype, np.floating) and not np.isfinite(array).all():
            envs = np.nonzero(~np.isfinite(array.reshape(len(array), -1)).all(axis=1))[0].tolist()
            raise ValueError(
                f"Sub-env(s) {envs} returned NaN or inf observations (terminal observations included): they would turn "
                "the action table NaN. Fix the env, or check it with VecCheckNan beneath VecActionEmbedding."
            )


def collect_random_transitions(
    venv: VecEnv,
    n_transitions: int,
    rng: np.random.Generator,
    info_key: str | None = None,
    progress: Callable[[int], object] | None = None,
    actions: np.ndarray | None = None,
) -> Transitions:
    """
    Step a ``Discrete(n)`` VecEnv with uniformly random actions (valid ones, for envs with
    ``action_masks()``) and record exact (s, a, s') tuples.
    The env is left mid-episode: reset it before handing it to an RL algorithm.

    :param venv: The VecEnv, with discrete actions
    :param n_transitions: How many env steps to take (rounded up to a multiple of ``num_envs``)
    :param rng: Random generator for the actions
    :param info_key: Keep only the transitions whose info flags them informative
        (:func:`informative_flags`); ``None`` keeps all
    :param progress: Called with the number of env steps after each step of all sub-envs (a progress bar's ``update``)
    :param actions: Draw from these table indices only (e.g. actions just added); default: all
    :return: The recorded transitions; their actions are table indices ``0..n-1``, whatever the space's ``start``
    """
    action_space = cast(spaces.Discrete, venv.action_space)  # a Discrete(n) VecEnv, as documented (not checked here)
    n_actions, start = int(action_space.n), int(action_space.start)
    masked = venv.has_attr("action_masks")
    choices = None if actions is None else np.unique(np.asarray(actions, dtype=np.int64))
    obs = venv.reset()
    observations, taken, next_observations, informative = [], [], [], []
    for _ in range(-(-n_transitions // venv.num_envs)):
        if masked:  # uniformly among the valid actions (sb3-contrib's action_masks())
            masks = get_action_masks(venv)
            if choices is not None:
                masks = masks[:, choices]
            if not masks.any(axis=1).all():
                raise ValueError(
                    "A sub-env's action_masks() allow none of the actions to draw from: every state must allow one of them."
                )
            action = np.array([rng.choice(np.flatnonzero(mask)) for mask in masks])
            action = action if choices is None else choices[action]
        elif choices is not None:
            action = rng.choice(choices, size=venv.num_envs)
        else:
            action = rng.integers(n_actions, size=venv.num_envs)
        new_obs, _, dones, infos = venv.step(action + start)
        observations.append(obs)
        taken.append(action)
        next_observations.append(next_observations_with_terminals(new_obs, dones, infos))
        check_finite_observations(next_observations[-1])
        informative.append(informative_flags(infos, info_key))
        obs = new_obs
        if progress is not None:
            progress(venv.num_envs)
    # SB3's VecEnvObs also admits tuple observations, which neither SB3's algorithms nor this library support.
    data = (concatenate_observations(observations), np.concatenate(taken), concatenate_observations(next_observations))  # type: ignore[arg-type]
    return Transitions(*(data if info_key is None else select_rows(data, np.concatenate(informative))))


class TransitionBuffer:
    """
    The most recent ``capacity`` transitions in preallocated ring storage, for training the
    representation from the agent's own experience.

    :param capacity: Maximum number of transitions kept
    """

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}.")
        self.capacity = int(capacity)
        self._storage: Transitions | None = None
        self._position = 0
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def add(self, transitions: Transitions) -> None:
        """Append a batch; the oldest transitions beyond ``capacity`` are overwritten."""
        if transitions.size > self.capacity:
            transitions = self._select(transitions, slice(transitions.size - self.capacity, None))
        if self._storage is None:
            self._storage = Transitions._make(
                map_observation(lambda v: np.empty((self.capacity, *v.shape[1:]), v.dtype), part) for part in transitions
            )
        index = (self._position + np.arange(transitions.size)) % self.capacity
        for stored, new in zip(self._storage, transitions):
            if isinstance(stored, dict):
                for key in stored:
                    stored[key][index] = new[key]
            else:
                stored[index] = new
        self._position = (self._position + transitions.size) % self.capacity
        self._size = min(self.capacity, self._size + transitions.size)

    def sample(self, batch_size: int, rng: np.random.Generator) -> Transitions:
        """:return: ``batch_size`` transitions drawn uniformly with replacement."""
        if self._storage is None:
            raise RuntimeError("sample() on an empty TransitionBuffer")
        return self._select(self._storage, rng.integers(self._size, size=batch_size))

    def contents(self) -> Transitions:
        """:return: Every stored transition (in storage order, not time order)."""
        if self._storage is None:
            raise RuntimeError("contents() of an empty TransitionBuffer")
        return self._select(self._storage, slice(0, self._size))

    @staticmethod
    def _select(data: Transitions, index: slice | np.ndarray) -> Transitions:
        return Transitions(*select_rows(data, index))

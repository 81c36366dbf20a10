"""Measuring the quality of a learned table against a known action structure, and what ĝ learns it from."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_pgra.observation_view import ObservationView, observation_columns
from sb3_pgra.transitions import Transitions, map_observation


def as_array(table: np.ndarray | th.Tensor) -> np.ndarray:
    """:return: ``table`` as a float64 array, a tensor detached first (e.g. ``action_embeddings()``)."""
    if isinstance(table, th.Tensor):
        table = table.detach().cpu().numpy()
    return np.asarray(table, dtype=np.float64)


def structure_r2(learned: np.ndarray | th.Tensor, reference: np.ndarray | th.Tensor) -> float:
    """
    How much of a known action structure a learned table preserves: the R² of the least-squares
    affine map from the learned rows to the reference rows (e.g. the Maze's true displacements),
    pooled over the reference's columns. 1 is a perfect linear correspondence, 0 no better than
    the mean. The paper's Fig. 3, as a number.

    :param learned: ``(n_actions, d)`` learned table (an array or a tensor, e.g.
        ``policy.action_representation.action_embeddings()``)
    :param reference: ``(n_actions, k)`` reference features
    :return: R² in ``(-inf, 1]``
    """
    learned, reference = as_array(learned), as_array(reference)
    if learned.shape[0] != reference.shape[0]:
        raise ValueError(f"Both tables need one row per action: {learned.shape[0]} vs {reference.shape[0]} rows.")
    design = np.hstack([learned, np.ones((len(learned), 1))])
    coefficients, *_ = np.linalg.lstsq(design, reference, rcond=None)
    residual = ((reference - design @ coefficients) ** 2).sum()
    total = ((reference - reference.mean(axis=0)) ** 2).sum()
    return float(1.0 - residual / total)


def neighbour_agreement(learned: np.ndarray | th.Tensor, labels: np.ndarray, k: int = 10) -> float:
    """
    How well a learned table groups actions known to belong together: the fraction of every row's
    ``k`` nearest other rows (squared Euclidean) that share its label (e.g. the recommender items'
    progression). A random table scores about the labels' chance rate, ``sum(p_label²)``.

    :param learned: ``(n_actions, d)`` learned table
    :param labels: ``(n_actions,)`` a label per action
    :param k: Neighbours per row, at most ``n_actions - 1``
    :return: Agreement in ``[0, 1]``
    """
    learned, labels = as_array(learned), np.asarray(labels)
    if learned.shape[0] != labels.shape[0]:
        raise ValueError(f"One label per action needed: {learned.shape[0]} rows vs {labels.shape[0]} labels.")
    return float((labels[nearest_rows(learned, k)] == labels[:, None]).mean())


def nearest_rows(table: np.ndarray | th.Tensor, k: int) -> np.ndarray:
    """
    :param table: ``(n_actions, d)`` rows
    :param k: Neighbours per row, at most ``n_actions - 1``
    :return: ``(n_actions, k)`` the ids of every row's ``k`` nearest other rows (squared Euclidean), unordered
    """
    table = as_array(table)
    if not 1 <= k < len(table):
        raise ValueError(f"k must be between 1 and n_actions - 1 ({len(table) - 1}), got {k}.")
    squared = (table**2).sum(axis=1)
    distances = squared[:, None] - 2 * table @ table.T + squared[None, :]
    np.fill_diagonal(distances, np.inf)
    return np.argpartition(distances, k - 1, axis=1)[:, :k]


def box_shares(representation, n_points: int = 100_000, seed: int = 0) -> np.ndarray:
    """
    The share of the table's box ``[-1, 1]^d`` that each row's cell owns (the action a uniform
    point of the box maps to), estimated from ``n_points`` uniform points: what undirected
    exploration inside the box, e.g. DDPG's warm-up, picks. Multiply by a per-action effect
    (the Maze's displacement norms) for the effect such exploration produces on average.

    :param representation: An :class:`~sb3_pgra.ActionRepresentation`
    :param n_points: Uniform points drawn
    :param seed: Seeds the points
    :return: ``(n_actions,)`` shares summing to 1
    """
    points = np.random.default_rng(seed).uniform(-1.0, 1.0, (n_points, representation.embedding_dim)).astype(np.float32)
    actions = representation.map_to_actions(points).cpu().numpy()
    return np.bincount(actions, minlength=representation.n_actions) / n_points


def table_geometry(
    representation, action_features: np.ndarray | None = None, n_points: int = 100_000, seed: int = 0
) -> dict[str, float]:
    """
    The table's geometry as undirected exploration inside its box sees it: a table whose rows pile
    on the box's edge leaves most of the box to a few rows (measured on the Maze with τ = 1: the
    largest moves then own little of the box, and DDPG's uniform warm-up picks short moves).

    :param representation: An :class:`~sb3_pgra.ActionRepresentation`
    :param action_features: Optional a-priori ``(n_actions, k)`` features (an env's
        ``action_features``, e.g. the Maze's true displacements): the "effect" of an action is
        its feature vector's norm, and the a-priori table is the features scaled into ``[-1, 1]``
    :param n_points: Uniform points of the box drawn (:func:`box_shares`)
    :param seed: Seeds the points
    :return: ``box_rows_reached`` (share of rows whose cell any point fell in), ``box_largest_share``
        (the largest cell's share of the box), ``rows_saturated`` (rows with a coordinate beyond
        ±0.95); with ``action_features`` also ``structure_r2`` (:func:`structure_r2`),
        ``box_effect`` (the mean effect of the actions uniform points pick) and
        ``box_effect_prior`` (the same through the a-priori table: what the learned one should match)
    """
    shares = box_shares(representation, n_points, seed)
    with th.no_grad():
        table = representation.action_embeddings().cpu().numpy()
    geometry = {
        "box_rows_reached": float((shares > 0).mean()),
        "box_largest_share": float(shares.max()),
        "rows_saturated": float((np.abs(table) > 0.95).any(axis=1).mean()),
    }
    if action_features is None:
        return geometry
    features = as_array(action_features)
    if features.ndim != 2 or features.shape[0] != representation.n_actions:
        raise ValueError(
            f"action_features need one row per action: shape {features.shape} for {representation.n_actions} actions."
        )
    with th.random.fork_rng(devices=[]):  # ĝ's unused initialisation must not move the caller's torch RNG
        prior = type(representation)(
            representation.observation_space,
            representation.n_actions,
            features.shape[1],
            representation.metric,
            initial_embeddings=(features / max(np.abs(features).max(), 1e-8)).astype(np.float32),
        )
    effects = np.linalg.norm(features, axis=1)
    geometry["structure_r2"] = structure_r2(table, features)
    geometry["box_effect"] = float(shares @ effects)
    geometry["box_effect_prior"] = float(box_shares(prior, n_points, seed) @ effects)
    return geometry


def table_image(
    table: np.ndarray | th.Tensor, action_features: np.ndarray | None = None, size: int = 256, max_rows: int = 2**18
) -> np.ndarray:
    """
    The table as a picture (the paper's Fig. 3), for TensorBoard: every row a dot at its first two
    coordinates (the first two principal components when ``d > 2``) in the box ``[-1, 1]^2``,
    coloured by the a-priori structure where there is one (hue: the direction of the features'
    first two principal components; brightness: their length, e.g. the Maze's displacement), else
    by action id.

    :param table: ``(n_actions, d)`` rows, in ``[-1, 1]``
    :param action_features: Optional ``(n_actions, k)`` a-priori features
    :param size: Width and height in pixels
    :param max_rows: Rows drawn at most: beyond, a seeded sample of them, in id order (a 256 x 256 picture
        of 2^24 rows took 29 s whole)
    :return: ``(size, size, 3)`` uint8 image, white background
    """
    table = as_array(table)
    if len(table) > max_rows:
        keep = np.sort(np.random.default_rng(0).choice(len(table), max_rows, replace=False))
        table, action_features = table[keep], None if action_features is None else as_array(action_features)[keep]
    points = table[:, :2] if table.shape[1] <= 2 else _principal_components(table, 2)
    if points.shape[1] == 1:
        points = np.hstack([points, np.zeros_like(points)])
    if action_features is None:
        hue, value = np.arange(len(table)) / max(len(table), 1), np.full(len(table), 0.8)
    else:
        plane = _principal_components(as_array(action_features), 2)
        plane = np.hstack([plane, np.zeros((len(plane), 2 - plane.shape[1]))])
        radius = np.linalg.norm(plane, axis=1)
        hue = (np.arctan2(plane[:, 1], plane[:, 0]) / (2 * np.pi)) % 1.0
        value = 0.35 + 0.65 * radius / max(radius.max(), 1e-12)
    image = np.full((size, size, 3), 255, dtype=np.uint8)
    pixels = np.clip(((points + 1.0) / 2.0 * (size - 1)).round().astype(int), 1, size - 2)
    colours = (_hsv_to_rgb(hue, value) * 255).astype(np.uint8)
    for dy in (-1, 0, 1):  # 3x3 dots; rows drawn later paint over earlier ones
        for dx in (-1, 0, 1):
            image[size - 1 - (pixels[:, 1] + dy), pixels[:, 0] + dx] = colours
    return image


def _principal_components(data: np.ndarray, k: int) -> np.ndarray:
    centred = data - data.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return centred @ vt[:k].T


def _hsv_to_rgb(hue: np.ndarray, value: np.ndarray, saturation: float = 0.85) -> np.ndarray:
    # matplotlib has one, but it is only a dependency of the benchmarks extra, not of the library.
    sector = np.floor(hue * 6).astype(int) % 6
    fraction = hue * 6 - np.floor(hue * 6)
    p, q, t = value * (1 - saturation), value * (1 - saturation * fraction), value * (1 - saturation * (1 - fraction))
    choices = [(value, t, p), (q, value, p), (p, value, t), (p, q, value), (t, p, value), (value, p, q)]
    return np.stack([np.choose(sector, [choice[channel] for choice in choices]) for channel in range(3)], axis=1)


class ActionEcho(NamedTuple):
    """What :func:`action_echo` found."""

    columns: np.ndarray  # columns of ĝ's flattened observation whose value in s' is fixed by the action alone
    keys: tuple[str, ...]  # the Dict keys those columns belong to (empty for other spaces)
    actions: int  # distinct actions whose codes were compared
    rank: int  # rank of those actions' codes in ``columns``
    other_keys: tuple[str, ...] = ()  # the Dict keys ĝ reads besides ``keys``

    @property
    def decodes_actions(self) -> bool:
        """The codes tell every action apart linearly: ĝ can read the action off them and meet the loss with any table."""
        return self.actions >= ECHO_MIN_ACTIONS and self.rank >= ECHO_RANK_SHARE * self.actions

    def describe(self) -> str:
        """:return: One sentence on the finding, naming the parts and the remedy."""
        where = f"the observation key(s) {list(self.keys)}" if self.keys else f"{len(self.columns)} observation column(s)"
        if not self.decodes_actions:
            return f"No echo of the action: {where} of s' set by the action alone, rank {self.rank} of {self.actions} actions."
        remedy = f"leave them out with g_inputs={list(self.other_keys)}" if self.other_keys else "leave them out (g_inputs=)"
        return (
            f"{where} of s' echo the action: fixed by the action alone, and their codes tell all {self.actions} actions "
            f"sampled apart (rank {self.rank}). ĝ can read the action off them, so any table meets the supervised loss and "
            f"the table learns no similarity between actions. On VecActionEmbedding, {remedy}, or compute the rows from "
            "the actions' features (action_features=)."
        )


ECHO_MIN_ACTIONS = 16  # fewer distinct actions say nothing about a rank
ECHO_RANK_SHARE = 0.9  # codes of rank ≥ 90% of the actions compared: (nearly) one free code per action


def action_echo(
    observation_space: spaces.Space,
    transitions: Transitions,
    g_inputs: Sequence[str] | Sequence[int] | None = None,
    max_transitions: int = 20_000,
    max_actions: int = 256,
    seed: int = 0,
) -> ActionEcho:
    """
    Does ĝ see a part of the observation that echoes the action, such as a recommender's
    "recommended item" field? Such a part lets ĝ decode the action without learning anything
    about what the action does, and the table then stays unstructured (``benchmarks/RESULTS.md``,
    "The action echo"). The test: the columns of the flattened s' that are constant within each
    action (among actions taken more than once) yet vary across actions are a function of the
    action alone; they echo it when their codes for distinct actions are (nearly) linearly
    independent, rank ≥ 90% of the actions compared (a one-hot id: full rank). A real effect of the
    action has low rank instead: an item's 16 features in a recommender's next state, shared
    structure that the table learns from. Codes from more than ~230 features can reach full rank
    over 256 actions: raise ``max_actions`` for such envs.

    :param observation_space: The env's observation space
    :param transitions: (s, a, s') transitions, e.g. the initial phase's
    :param g_inputs: The parts ĝ reads (see :class:`~sb3_pgra.ActionRepresentation`); default: all
    :param max_transitions: Test a random subset of at most this many (fewer for wide observations,
        down to 1,000, to keep the test within about 100 MB)
    :param max_actions: Compare the codes of at most this many distinct actions
    :param seed: Seeds the subsets
    :return: The columns, their keys, and the rank of their codes
    """
    rng = np.random.default_rng(seed)
    view = ObservationView(observation_space, g_inputs)  # what ĝ reads, flattened as ĝ flattens it
    max_transitions = min(max_transitions, max(1000, 25_000_000 // view.width))
    index = np.arange(transitions.size)
    if transitions.size > max_transitions:
        index = np.sort(rng.choice(transitions.size, size=max_transitions, replace=False))
    actions = np.asarray(transitions.actions)[index]
    next_obs = map_observation(lambda value: th.as_tensor(np.asarray(value)[index]), transitions.next_observations)
    flat = view(next_obs).numpy()
    columns = np.arange(flat.shape[1]) if view.columns is None else view.columns
    order = np.argsort(actions, kind="stable")
    actions, flat = actions[order], flat[order]
    repeated = actions[1:] == actions[:-1]
    varies_within = (flat[1:][repeated] != flat[:-1][repeated]).any(axis=0)
    fixed = ~varies_within & (flat != flat[:1]).any(axis=0) if repeated.any() else np.zeros(flat.shape[1], dtype=bool)
    firsts = np.flatnonzero(np.r_[True, ~repeated])
    if len(firsts) > max_actions:
        firsts = np.sort(rng.choice(firsts, size=max_actions, replace=False))
    codes = flat[firsts][:, fixed]
    rank = _code_rank(codes)
    echoed = columns[fixed]
    keys: tuple[str, ...] = ()
    others: tuple[str, ...] = ()
    if isinstance(observation_space, spaces.Dict):  # name the keys that echo on their own, else all that hold such columns
        spans = {key: np.isin(echoed, observation_columns(observation_space, [key])) for key in observation_space.spaces}
        keys = tuple(key for key, inside in spans.items() if inside.any())
        alone = tuple(key for key in keys if _code_rank(codes[:, spans[key]]) >= ECHO_RANK_SHARE * len(firsts))
        keys = alone or keys
        read = observation_space.spaces if g_inputs is None else [key for key in observation_space.spaces if key in g_inputs]
        others = tuple(key for key in read if key not in keys)
    return ActionEcho(echoed, keys, len(firsts), rank, others)


def _code_rank(codes: np.ndarray) -> int:
    """:return: The rank of ``(actions, columns)`` codes, through their Gram matrix (columns can be many)."""
    codes = codes.astype(np.float64)
    return int(np.linalg.matrix_rank(codes @ codes.T)) if codes.size else 0

"""The Maze of Chandak et al. (2019, Sec. 6.1): 2^n actions from n actuators, one sparse goal."""

from __future__ import annotations

import weakref
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_pgra.envs.actions import check_discrete_action

# Geometry (fractions of the unit square), as in the authors' code: the agent starts below a
# horizontal wall and must go round the end of a vertical one to reach the goal above it.
START = (0.25, 0.1)
GOAL = (0.25, 0.45, 0.30, 0.50)  # x_min, y_min, x_max, y_max
WALLS = np.array([(0.0, 0.25, 0.50, 0.30), (0.50, 0.25, 0.55, 0.80)])
WALL_WIDTH = 0.05
SUB_STEP = WALL_WIDTH - 0.005  # one sub-step never jumps across a wall
SUB_STEPS = 4  # int(0.2 / SUB_STEP): a full-strength action moves the agent 0.18
MAX_ACTUATORS = 24  # 2^24 = 16,777,216 actions, the largest Maze measured


def actuator_subsets(n_actuators: int) -> np.ndarray:
    """:return: ``(2^n, n)`` float32 0/1 matrix; row ``a`` holds the bits of ``a`` (actuator ``i`` is bit ``i``)."""
    ids = np.arange(2**n_actuators, dtype=np.uint32)
    bits = np.empty((len(ids), n_actuators), dtype=np.float32)
    for i in range(n_actuators):  # a column at a time: at n = 24 an int64 shift-and-mask of the whole took 3.2 GB
        bits[:, i] = (ids >> i) & 1
    return bits


def spread_order(n_actuators: int) -> np.ndarray:
    """
    An order of the ``n`` equally spaced actuators in which every prefix is spread around the
    circle: each next one is the farthest from those already taken (ties: the farthest from the
    last taken, then the lowest index). For 12: 0, 6, 3, 9, 2, 8, 1, 7, 11, 5, 10, 4.
    """

    def gap(i: int, taken: list[int]) -> int:  # in steps of 2π / n round the circle
        return min(min(abs(i - j), n_actuators - abs(i - j)) for j in taken)

    order = [0]
    while len(order) < n_actuators:
        rest = [i for i in range(n_actuators) if i not in order]
        order.append(max(rest, key=lambda i: (gap(i, order), gap(i, order[-1:]), -i)))
    return np.array(order)


def action_displacements(n_actuators: int, active_actuators: int | None = None) -> np.ndarray:
    """
    :param active_actuators: ``None``: all ``n``, bit ``i`` of an action switching on actuator
        ``i``. Otherwise only the first ``k`` of :func:`spread_order`, bit ``i`` switching on its
        ``i``-th: the ``2^k`` actions are the first ``2^k`` of every larger ``k``, with the same effects
    :return: ``(2^k, 2)`` unit-free displacement of every action: the vector sum of the switched-on
        actuators' directions (``n`` equally spaced around the agent), scaled so that the largest
        of all ``2^n`` has norm 1 (so an action moves as far whatever ``k``)
    """
    angles = np.linspace(0.0, 2.0 * np.pi, n_actuators, endpoint=False)
    directions = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    sums = subset_sums(directions)
    scale = np.linalg.norm(sums, axis=1).max()
    if active_actuators is not None:
        sums = subset_sums(directions[spread_order(n_actuators)[:active_actuators]])
    sums /= scale
    return sums


# One table of each kind per size, shared by every env that uses it: the displacements are (2^n, 2)
# float64, 268 MB at n = 24, and a VecEnv of 8 copies plus an evaluation env would hold nine.
_SHARED: weakref.WeakValueDictionary[tuple[str, int, int | None], np.ndarray] = weakref.WeakValueDictionary()


def shared_table(kind: str, n_actuators: int, active_actuators: int | None) -> np.ndarray:
    """
    :param kind: ``"displacements"`` (:func:`action_displacements`) or ``"bits"`` (:func:`actuator_subsets`
        of the working actuators)
    :return: The table, read-only, the same array for every caller while one holds it
    """
    key = (kind, n_actuators, active_actuators)
    table = _SHARED.get(key)
    if table is None:
        if kind == "displacements":
            table = action_displacements(n_actuators, active_actuators)
        else:
            table = actuator_subsets(active_actuators or n_actuators)
        table.flags.writeable = False
        _SHARED[key] = table
    return table


def subset_sums(directions: np.ndarray) -> np.ndarray:
    """
    :return: ``actuator_subsets(n) @ directions`` without the ``(2^n, n)`` matrix: the actions
        with bit ``i`` set are those below ``2^i`` plus direction ``i`` (the same sums in the same
        order; 0.07 s and 32 MB at n = 20, where the matrix product took 3.7 s and 170 MB)
    """
    sums = np.zeros((1, directions.shape[1]))
    for direction in directions:
        sums = np.concatenate([sums, sums + direction])
    return sums


class MazeEnv(gym.Env):
    """
    Continuous 2-D maze. State: the agent's position in ``[0, 1]^2``. Action ``a`` in
    ``Discrete(2^n)`` switches on the actuators given by the bits of ``a``; the agent moves by
    the normalised vector sum in ``SUB_STEPS`` sub-steps, stopping before the first sub-step that
    would end inside a wall or outside the border (only end points are checked, as in the
    authors' code: a diagonal sub-step, shorter than a wall is thick, can clip a corner). With
    probability ``noise_probability`` a sub-step is replaced by a random one (a uniformly random
    direction and length up to a full sub-step; the authors' code drew it from the positive
    quadrant only, a bias we do not copy). Reward -0.05 per step, +100 on reaching the goal,
    which ends the episode; ``TimeLimit`` truncates at 150 steps when made through ``gym.make``.

    :param n_actuators: Number of actuators n (|A| = 2^n)
    :param active_actuators: Only this many of them work (|A| = 2^k), taken in
        :func:`spread_order` so that the working ones point all around: an agent that gains
        actuators (a changing action set, Chandak et al. 2020) keeps its first ``2^k`` actions and
        their effects. ``None``: all ``n``, in their own order
    :param noise_probability: Chance that a sub-step is random
    :param step_reward: Reward of every step
    :param goal_reward: Reward for reaching the goal
    """

    # gymnasium annotates Env.metadata as an instance variable, though it is a class attribute (ruff's RUF012 wants ClassVar).
    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}  # type: ignore[misc]

    def __init__(
        self,
        n_actuators: int = 8,
        active_actuators: int | None = None,
        noise_probability: float = 0.1,
        step_reward: float = -0.05,
        goal_reward: float = 100.0,
        render_mode: str | None = None,
    ):
        if not 1 <= int(n_actuators) <= MAX_ACTUATORS:
            raise ValueError(f"n_actuators must be between 1 and {MAX_ACTUATORS} (2^n actions), got {n_actuators}.")
        self.n_actuators = int(n_actuators)
        if active_actuators is not None and not 1 <= int(active_actuators) <= self.n_actuators:
            raise ValueError(f"active_actuators must be between 1 and n_actuators ({n_actuators}), got {active_actuators}.")
        self.active_actuators = None if active_actuators is None else int(active_actuators)
        self.noise_probability = float(noise_probability)
        self.step_reward = float(step_reward)
        self.goal_reward = float(goal_reward)
        self.render_mode = render_mode
        self.action_displacements = shared_table("displacements", self.n_actuators, self.active_actuators)
        self.action_space = spaces.Discrete(len(self.action_displacements))
        self.observation_space = spaces.Box(0.0, 1.0, shape=(2,), dtype=np.float32)
        self._position = np.array(START, dtype=np.float64)

    @property
    def action_features(self) -> np.ndarray:
        """A-priori action features (the fixed-table baseline's table): the true displacements."""
        return self.action_displacements

    @property
    def actuator_bits(self) -> np.ndarray:
        """
        A-priori action metadata that does not reveal the effect: ``(|A|, k)`` float32 0/1, which of
        the working actuators each action switches on (rows for ``action_features=``, RESULTS.md, "A million actions").
        """
        # Not held by the env: a table built from them copies them, and 2^24 actions' bits are 1.6 GB.
        # SB3's has_attr reads them from every sub-env at once, which then share one array.
        return shared_table("bits", self.n_actuators, self.active_actuators)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._position = np.array(START, dtype=np.float64)
        return self._position.astype(np.float32), {}

    def step(self, action: int):
        check_discrete_action(action, self.action_space)
        deltas = np.broadcast_to(self.action_displacements[int(action)] * SUB_STEP, (SUB_STEPS, 2)).copy()
        noisy = self.np_random.random(SUB_STEPS) < self.noise_probability
        if noisy.any():
            n = int(noisy.sum())
            angle = self.np_random.uniform(0.0, 2.0 * np.pi, n)
            length = self.np_random.uniform(0.0, SUB_STEP, n)
            deltas[noisy] = np.stack([np.cos(angle), np.sin(angle)], axis=1) * length[:, None]
        reached = False
        x, y = self._position
        for dx, dy in deltas:
            nx, ny = x + dx, y + dy
            if not _free(nx, ny):
                break
            x, y = nx, ny
            if GOAL[0] <= x <= GOAL[2] and GOAL[1] <= y <= GOAL[3]:
                reached = True
                break
        self._position = np.array((x, y))
        reward = self.step_reward + (self.goal_reward if reached else 0.0)
        return self._position.astype(np.float32), reward, reached, False, {"is_success": reached}

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        size = 200
        image = np.full((size, size, 3), 255, dtype=np.uint8)
        for x0, y0, x1, y1 in WALLS:
            image[size - int(y1 * size) : size - int(y0 * size), int(x0 * size) : int(x1 * size)] = 90
        x0, y0, x1, y1 = GOAL
        image[size - int(y1 * size) : size - int(y0 * size), int(x0 * size) : int(x1 * size)] = (250, 200, 0)
        px, py = (self._position * (size - 1)).astype(int)
        image[max(size - 1 - py - 2, 0) : size - py + 1, max(px - 2, 0) : px + 3] = (220, 0, 0)
        return image


def _free(x: float, y: float) -> bool:
    # Scalar comparisons: cheaper than numpy for two walls, and this runs every sub-step.
    if not (0.0 <= x <= 1.0 and 0.0 <= y <= 1.0):
        return False
    return all(not (x0 <= x <= x1 and y0 <= y <= y1) for x0, y0, x1, y1 in _WALL_TUPLES)


_WALL_TUPLES = tuple(tuple(float(v) for v in wall) for wall in WALLS)

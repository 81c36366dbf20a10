import numpy as np
import pytest
from conftest import CounterEnv
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_pgra.transitions import TransitionBuffer, Transitions, collect_random_transitions, next_observations_with_terminals


def test_random_transitions_use_terminal_observations():
    venv = DummyVecEnv([lambda: CounterEnv(length=3)] * 2)
    data = collect_random_transitions(venv, 20, np.random.default_rng(0))
    assert data.size == 20
    # Within an episode, s' is s one step later; at an episode end it is the terminal
    # observation [episode, 3], never the next episode's first observation [episode + 1, 0].
    np.testing.assert_array_equal(data.next_observations[:, 0], data.observations[:, 0])
    np.testing.assert_array_equal(data.next_observations[:, 1], data.observations[:, 1] + 1)
    assert (data.next_observations[:, 1] == 3).sum() > 0
    assert data.actions.min() >= 0 and data.actions.max() < 6


class ShiftedIdsEnv(CounterEnv):
    """Discrete(6, start=5): records the ids it is sent, refuses any outside 5..10; a NaN terminal obs if asked."""

    def __init__(self, nan_terminal: bool = False):
        super().__init__(n_actions=6, length=3)
        self.action_space = spaces.Discrete(6, start=5)
        self.sent, self.nan_terminal = [], nan_terminal

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action {action} outside {self.action_space}")
        self.sent.append(int(action))
        obs, reward, terminated, truncated, info = super().step(action)
        return (obs * np.nan if terminated and self.nan_terminal else obs), reward, terminated, truncated, info


def test_random_actions_are_sent_as_the_envs_ids_and_recorded_as_table_rows():
    venv = DummyVecEnv([ShiftedIdsEnv])
    data = collect_random_transitions(venv, 60, np.random.default_rng(0))
    sent = np.array(venv.envs[0].unwrapped.sent)
    np.testing.assert_array_equal(data.actions, sent - 5)
    assert set(data.actions) == set(range(6))


def test_a_nan_terminal_observation_is_refused_in_the_random_phase():
    venv = DummyVecEnv([lambda: ShiftedIdsEnv(nan_terminal=True)])
    with pytest.raises(ValueError, match="NaN or inf"):
        collect_random_transitions(venv, 10, np.random.default_rng(0))


def _batch(start: int, size: int) -> Transitions:
    values = np.arange(start, start + size, dtype=np.float32)[:, None]
    return Transitions({"x": values}, np.arange(start, start + size), {"x": values + 0.5})


def test_ring_buffer_keeps_the_most_recent_transitions():
    buffer = TransitionBuffer(capacity=5)
    buffer.add(_batch(0, 3))
    buffer.add(_batch(3, 4))
    assert len(buffer) == 5
    sample = buffer.sample(200, np.random.default_rng(0))
    assert set(sample.actions.tolist()) == {2, 3, 4, 5, 6}
    np.testing.assert_array_equal(sample.observations["x"][:, 0], sample.actions)
    np.testing.assert_array_equal(sample.next_observations["x"][:, 0], sample.actions + 0.5)
    buffer.add(_batch(100, 12))  # larger than capacity: only the newest five survive
    assert set(buffer.sample(200, np.random.default_rng(1)).actions.tolist()) == set(range(107, 112))
    with pytest.raises(ValueError, match="capacity"):
        TransitionBuffer(0)


def test_the_buffer_keeps_what_it_is_given_down_to_one_transition():
    buffer = TransitionBuffer(capacity=1)
    buffer.add(_batch(0, 3))
    kept = buffer.contents()
    assert kept.actions.tolist() == [2]
    added = _batch(0, 1)
    assert kept.actions.dtype == added.actions.dtype and kept.observations["x"].dtype == added.observations["x"].dtype


def test_nan_in_any_part_of_a_dict_observation_names_the_sub_env():
    from sb3_pgra.transitions import check_finite_observations

    obs = {"x": np.array([[0.0], [np.nan], [1.0]], dtype=np.float32), "count": np.array([[1], [2], [3]])}
    with pytest.raises(ValueError, match=r"Sub-env\(s\) \[1\] returned NaN or inf"):
        check_finite_observations(obs)
    check_finite_observations({"x": np.zeros((3, 1), dtype=np.float32), "count": obs["count"]})  # finite: passes


def test_terminal_observations_are_put_back_into_dict_observations():
    new_obs = {"x": np.array([[10.0], [20.0]]), "y": np.array([[1], [2]])}
    infos = [{}, {"terminal_observation": {"x": np.array([99.0]), "y": np.array([7])}}]
    next_obs = next_observations_with_terminals(new_obs, np.array([False, True]), infos)
    np.testing.assert_array_equal(next_obs["x"], [[10.0], [99.0]])
    np.testing.assert_array_equal(next_obs["y"], [[1], [7]])
    assert new_obs["x"][1, 0] == 20.0  # the caller's next-step observations are left alone


class FixedMaskEnv(CounterEnv):
    """CounterEnv whose action_masks() allow a fixed set of actions; a masked action raises."""

    def __init__(self, allowed):
        super().__init__(n_actions=6)
        self.allowed = np.isin(np.arange(6), allowed)

    def action_masks(self) -> np.ndarray:
        return self.allowed.copy()

    def step(self, action):
        if not self.allowed[action]:
            raise ValueError(f"masked action {action} executed")
        return super().step(action)


def test_random_actions_drawn_from_some_actions_keep_to_each_sub_envs_masks():
    venv = DummyVecEnv([lambda: FixedMaskEnv([0, 2, 4]), lambda: FixedMaskEnv([3, 4])])
    rng = np.random.default_rng(0)
    taken = collect_random_transitions(venv, 200, rng, actions=[1, 2, 3, 4]).actions.reshape(-1, 2)
    assert set(taken[:, 0]) == {2, 4} and set(taken[:, 1]) == {3, 4}
    with pytest.raises(ValueError, match="allow none of the actions to draw from"):
        collect_random_transitions(venv, 10, rng, actions=[2])  # sub-env 1 allows neither

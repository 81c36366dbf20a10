import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_checker import check_env

from sb3_pgra import MazeEnv
from sb3_pgra.envs.maze import (
    GOAL,
    START,
    SUB_STEP,
    SUB_STEPS,
    action_displacements,
    actuator_subsets,
    spread_order,
    subset_sums,
)


@pytest.mark.parametrize("n", [4, 8, 12])
def test_registered_ids_and_action_table(n):
    env = gym.make(f"sb3_pgra/Maze{n}-v0")
    assert env.action_space.n == 2**n
    table = env.unwrapped.action_displacements
    assert table.shape == (2**n, 2)
    np.testing.assert_allclose(np.linalg.norm(table, axis=1).max(), 1.0)
    np.testing.assert_allclose(table[0], 0.0)  # no actuator on: no movement
    assert gym.make("sb3_pgra/Maze-v0", n_actuators=n).action_space.n == 2**n


def test_envs_of_one_size_share_one_read_only_displacement_table_and_one_table_of_bits():
    first, second, other = MazeEnv(n_actuators=10), MazeEnv(n_actuators=10), MazeEnv(n_actuators=10, active_actuators=6)
    assert first.action_displacements is second.action_displacements  # 8 sub-envs at 2^24 would hold 2.1 GB
    assert not first.action_displacements.flags.writeable
    np.testing.assert_array_equal(first.action_displacements, action_displacements(10))
    bits = first.actuator_bits  # shared while held: SB3's has_attr reads every sub-env's at once
    assert second.actuator_bits is bits and not bits.flags.writeable
    assert first.actuator_bits.dtype == np.float32 and other.actuator_bits.shape == (2**6, 6)
    np.testing.assert_array_equal(first.actuator_bits, (np.arange(2**10)[:, None] >> np.arange(10)) & 1)
    assert gym.spec("sb3_pgra/Maze24-v0").kwargs == {"n_actuators": 24}
    with pytest.raises(ValueError, match="between 1 and 24"):
        MazeEnv(n_actuators=25)


def test_displacement_is_the_sum_of_switched_on_actuators():
    table = action_displacements(4)  # actuators point right, up, left, down
    scale = 1 / np.sqrt(2)  # the largest sum is two neighbouring actuators
    np.testing.assert_allclose(table[0b0001], [scale, 0], atol=1e-12)
    np.testing.assert_allclose(table[0b0011], [scale, scale], atol=1e-12)
    np.testing.assert_allclose(table[0b0101], [0, 0], atol=1e-12)  # opposite actuators cancel


@pytest.mark.parametrize("n", [1, 5, 12])
def test_subset_sums_are_the_bits_times_the_directions(n):
    directions = np.random.default_rng(n).normal(size=(n, 2))
    np.testing.assert_allclose(subset_sums(directions), actuator_subsets(n) @ directions, rtol=0, atol=1e-12)


def test_spread_order_keeps_every_prefix_spread():
    assert spread_order(12).tolist() == [0, 6, 3, 9, 2, 8, 1, 7, 11, 5, 10, 4]
    assert sorted(spread_order(16).tolist()) == list(range(16))
    assert spread_order(8)[:4].tolist() == [0, 4, 2, 6]  # right, left, up, down first


def test_gaining_actuators_keeps_the_old_actions_and_their_effects():
    envs = {k: MazeEnv(12, active_actuators=k, noise_probability=0.0) for k in (8, 10, 12)}
    assert [env.action_space.n for env in envs.values()] == [2**8, 2**10, 2**12]
    full = envs[12].action_displacements
    for k in (8, 10):
        np.testing.assert_allclose(envs[k].action_displacements, full[: 2**k])
    # All 12 working: the Maze-2^12 up to relabelling (the same effects, in spread order), one scale for every k.
    np.testing.assert_allclose(
        np.sort(np.linalg.norm(full, axis=1)), np.sort(np.linalg.norm(action_displacements(12), axis=1)), atol=1e-12
    )
    # Bit 0 is actuator 0 (right), bit 1 actuator 6 (left), bit 2 actuator 3 (up): the spread order's first three.
    assert full[0b001, 0] > 0 and abs(full[0b001, 1]) < 1e-12
    np.testing.assert_allclose(full[0b010], -full[0b001], atol=1e-12)
    np.testing.assert_allclose(full[0b100], [0, full[0b001, 0]], atol=1e-12)
    with pytest.raises(ValueError, match="active_actuators"):
        MazeEnv(4, active_actuators=5)


def test_passes_sb3_env_checker():
    check_env(MazeEnv(4), warn=True)


def test_moves_stops_at_walls_and_truncates():
    env = gym.make("sb3_pgra/Maze4-v0", noise_probability=0.0)
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs, START)
    up = 0b0010
    obs, reward, terminated, truncated, _ = env.step(up)
    np.testing.assert_allclose(obs, [START[0], START[1] + SUB_STEPS * SUB_STEP / np.sqrt(2)], atol=1e-6)
    assert reward == pytest.approx(-0.05) and not terminated and not truncated
    for _ in range(20):  # the horizontal wall at y = 0.25 stops the agent below it
        obs, *_ = env.step(up)
    assert 0.25 - SUB_STEP <= obs[1] < 0.25
    steps = 21
    while not truncated:
        _, _, terminated, truncated, _ = env.step(up)
        steps += 1
    assert steps == 150 and not terminated


def test_goal_gives_the_reward_and_terminates():
    env = MazeEnv(4, noise_probability=0.0)
    env.reset(seed=0)
    env._position = np.array([GOAL[0] + 0.01, GOAL[1] - 0.05])
    _, reward, terminated, truncated, info = env.step(0b0010)
    assert terminated and not truncated and info["is_success"]
    assert reward == pytest.approx(100 - 0.05)


def test_noise_is_seeded():
    def rollout(seed):
        env = gym.make("sb3_pgra/Maze8-v0", noise_probability=0.5)
        env.reset(seed=seed)
        return np.array([env.step(17)[0] for _ in range(10)])

    np.testing.assert_array_equal(rollout(1), rollout(1))
    assert not np.array_equal(rollout(1), rollout(2))


def test_the_border_stops_the_agent_inside_the_unit_square():
    env = gym.make("sb3_pgra/Maze4-v0", noise_probability=0.0)
    for action in range(16):  # every direction, pushed against the border for 30 steps
        obs, _ = env.reset(seed=0)
        for _ in range(30):
            obs, *_ = env.step(action)
            assert ((obs >= 0.0) & (obs <= 1.0)).all(), (action, obs)
    down = 0b1000  # the actuator at 270°: from START (y = 0.1) the border is 2 full moves away
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        obs, *_ = env.step(down)
    assert 0.0 <= obs[1] < SUB_STEP and obs[0] == pytest.approx(START[0])


@pytest.mark.parametrize("active", [None, 3])
def test_actuator_bits_say_which_working_actuators_each_action_switches_on(active):
    env = MazeEnv(6, active_actuators=active)
    bits = env.actuator_bits
    k = active or 6
    assert bits.shape == (2**k, k) and bits.dtype == np.float32 and set(np.unique(bits)) == {0.0, 1.0}
    np.testing.assert_array_equal(bits @ (2.0 ** np.arange(k)), np.arange(2**k))  # action a is the bits of a
    directions, *_ = np.linalg.lstsq(bits, env.action_displacements, rcond=None)  # an actuator's move, from the bits
    np.testing.assert_allclose(bits @ directions, env.action_displacements, atol=1e-9)  # the sum of its actuators' moves

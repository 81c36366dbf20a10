"""The warm start from logged behaviour: vanilla and PG-RA policies take the logged action, nothing else moves."""

import numpy as np
import pytest
import torch as th
from conftest import maze_venv
from stable_baselines3 import A2C

from sb3_pgra import BehaviourCloningCallback, PGRAPolicy, VecActionEmbedding
from sb3_pgra.transitions import collect_random_transitions


def logged_rule(n: int = 2000) -> "object":
    """Maze-2^4 states with a logged action that depends on the state: 2 left of x = 0.5, 9 right of it."""
    data = collect_random_transitions(maze_venv(4), n, np.random.default_rng(0))
    return data._replace(actions=np.where(data.observations[:, 0] < 0.5, 2, 9))


def test_a_softmax_policy_takes_the_logged_action_and_its_value_head_stays():
    model = A2C("MlpPolicy", maze_venv(4), n_steps=4, seed=0)
    value_before = [param.detach().clone() for param in model.policy.value_net.parameters()]
    cloning = BehaviourCloningCallback(logged_rule(), epochs=20, learning_rate=3e-3)
    model.learn(0, callback=cloning)  # the warm start alone, no RL update
    assert cloning.done and cloning.stats["agreement"] > 0.95
    assert model.logger.name_to_value["pgra/cloning_agreement"] == cloning.stats["agreement"]
    assert all(th.equal(a, b) for a, b in zip(value_before, model.policy.value_net.parameters()))
    model.learn(8, callback=cloning)  # once: a later learn() does not clone again
    assert cloning.stats["agreement"] > 0.95


def test_a_pgra_policy_moves_its_mean_onto_the_logged_actions_row_and_the_table_stays():
    rows = np.random.default_rng(1).uniform(-1, 1, (16, 2)).astype(np.float32)
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4), initial_embeddings=rows), n_steps=4, seed=0)
    table, log_std = model.policy.action_representation.action_embeddings().detach().clone(), model.policy.log_std.clone()
    data = logged_rule()
    before = np.mean(model.policy.predict_discrete(data.observations[:500]) == data.actions[:500])
    cloning = BehaviourCloningCallback(data, epochs=20, learning_rate=3e-3)
    model.learn(0, callback=cloning)  # the warm start alone, no RL update
    chosen = model.policy.predict_discrete(data.observations[:500])  # what deployment does, through the table
    assert before < 0.3 and np.mean(chosen == data.actions[:500]) > 0.7 and cloning.stats["agreement"] > 0.7
    th.testing.assert_close(model.policy.action_representation.action_embeddings(), table)
    th.testing.assert_close(model.policy.log_std, log_std)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match=r"needs logged sb3_pgra\.Transitions"):
        BehaviourCloningCallback(None)
    with pytest.raises(ValueError, match="targets must be"):
        BehaviourCloningCallback(logged_rule(10), targets="best")
    with pytest.raises(ValueError, match="epochs and batch_size must be at least 1"):
        BehaviourCloningCallback(logged_rule(10), epochs=0)


def test_modal_targets_are_each_states_most_frequent_logged_action():
    from sb3_pgra.behaviour_cloning import modal_actions

    observations = np.array([[0, 1], [0, 1], [0, 1], [2, 3], [2, 3], [5, 5]], dtype=np.float32)
    states, modes = modal_actions(observations, np.array([4, 7, 7, 2, 1, 9]))
    np.testing.assert_array_equal(states, [[0, 1], [2, 3], [5, 5]])
    np.testing.assert_array_equal(modes, [7, 1, 9])  # [2, 3]: a tie, the smaller id


def test_modal_targets_put_a_pgra_mean_on_the_states_mode_where_logged_actions_vary():
    # Each state logs action 2 twice and action 9 once: regressed onto every logged row, the mean
    # lands at their average, which is row 5's place; onto the mode's row, on row 2.
    rows = np.tile(np.array([[0.0, 0.9]], dtype=np.float32), (16, 1))  # the other rows, out of the way
    rows[2], rows[9], rows[5] = [-0.9, 0.0], [0.9, 0.0], [-0.3, 0.0]
    data = collect_random_transitions(maze_venv(4), 600, np.random.default_rng(0))
    data = data._replace(observations=np.repeat(data.observations[:200], 3, axis=0), actions=np.tile([2, 2, 9], 200))
    chosen = {}
    for targets in ("logged", "mode"):
        model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4), initial_embeddings=rows), n_steps=4, seed=0)
        model.learn(0, callback=BehaviourCloningCallback(data, targets=targets, epochs=200, learning_rate=3e-3))
        chosen[targets] = model.policy.predict_discrete(data.observations[::3])
    assert np.mean(chosen["mode"] == 2) > 0.9 and np.mean(chosen["logged"] == 5) > 0.9

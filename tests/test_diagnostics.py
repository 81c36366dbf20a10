import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from benchmarks import references
from benchmarks.diagnostics import walk_through_table
from benchmarks.references import reference_results
from sb3_pgra import ActionRepresentation, MazeEnv, neighbour_agreement, structure_r2, table_geometry
from sb3_pgra.diagnostics import action_echo, table_image
from sb3_pgra.transitions import Transitions


def test_structure_r2_is_one_for_any_affine_image_and_low_for_noise():
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(500, 2))
    rotated = truth @ np.array([[0.0, -2.0], [1.5, 0.3]]) + 0.7  # rotation, scaling, shift
    assert structure_r2(rotated, truth) == pytest.approx(1.0)
    assert structure_r2(rng.normal(size=(500, 2)), truth) < 0.05
    # What the library's own methods return: a tensor that requires grad
    table = th.tensor(rotated, requires_grad=True)
    assert structure_r2(table * 1.0, th.as_tensor(truth)) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="one row per action"):
        structure_r2(truth[:10], truth)


def test_reference_policies_are_ordered_up_to_the_planning_optimum(tmp_path, monkeypatch):
    results = reference_results("tutorials", "sb3_pgra/Tutorials-v0", seeds=[0], episodes=60, out_dir=tmp_path)
    returns = {result["algorithm"]: result["final_mean_return"] for result in results}
    # 200 episodes: random 45.9, most likely 186.3, optimum 339.9 (expected 332.5)
    assert returns["ref: planning optimum"] > returns["ref: most likely next item"] > 2 * returns["ref: uniformly random"]
    optimum = next(result for result in results if result["algorithm"] == "ref: planning optimum")
    assert optimum["expected_return"] == pytest.approx(optimum["final_mean_return"], rel=0.15)
    with monkeypatch.context() as patched:  # read from the cache without building the env (minutes at 10^7 items)
        patched.setattr(references.gym, "make", lambda *args, **kwargs: pytest.fail("the env was built"))
        cached = reference_results("tutorials", "sb3_pgra/Tutorials-v0", [0], 60, tmp_path)
    assert len(list(tmp_path.glob("references/*.json"))) == 1
    assert [result["final_mean_return"] for result in cached] == list(returns.values())
    assert reference_results("maze4", "sb3_pgra/Maze4-v0", [0], 60, tmp_path) == []  # no known model


def test_one_item_for_everyone_finds_the_item_a_large_item_bias_makes_followed_everywhere(tmp_path):
    # σ = 8: recommending item 492 at every step returned 4900 of the 5000 a session can (100 episodes)
    results = reference_results("tc8", "sb3_pgra/TutorialsChoice-v0", [0], 30, tmp_path, {"item_bias_std": 8.0})
    returns = {result["algorithm"]: result["final_mean_return"] for result in results}
    assert returns["ref: one item for everyone"] > 0.8 * returns["ref: planning optimum"]
    assert returns["ref: one item for everyone"] > 20 * returns["ref: uniformly random"]
    boost = reference_results("tutorials", "sb3_pgra/Tutorials-v0", [0], 30, tmp_path)  # the boost: no such item
    returns = {result["algorithm"]: result["final_mean_return"] for result in boost}
    assert returns["ref: one item for everyone"] < 0.5 * returns["ref: planning optimum"]


def test_neighbour_agreement_counts_shared_labels_among_the_nearest_rows():
    table = np.array([[0.0, 0.0], [0.1, 0.0], [5.0, 5.0], [5.1, 5.0]])
    assert neighbour_agreement(table, np.array([0, 0, 1, 1]), k=1) == 1.0
    assert neighbour_agreement(table, np.array([0, 1, 0, 1]), k=1) == 0.0
    assert neighbour_agreement(table, np.array([0, 0, 1, 1]), k=2) == 0.5
    with pytest.raises(ValueError, match="k must be between 1"):
        neighbour_agreement(table, np.zeros(4), k=4)


def test_walks_through_the_true_table_go_as_far_as_their_embeddings():
    truth = MazeEnv(n_actuators=4).action_displacements
    table = ActionRepresentation(spaces.Box(0, 1, (2,)), 16, 2, initial_embeddings=truth / np.abs(truth).max())
    still = walk_through_table(table, truth, lambda rng: np.zeros((1, 2)), seed=0, episodes=3)
    wide = walk_through_table(table, truth, lambda rng: rng.uniform(-1, 1, (1, 2)), seed=0, episodes=3)
    assert still[0] == pytest.approx(np.linalg.norm(truth, axis=1).min(), abs=1e-6)
    assert still[1] == 0.0 and wide[0] > 0.3
    assert 3 * still[2] < wide[2]  # the dynamics' noise alone moves a still agent a little


def test_table_geometry_sees_rows_piled_on_the_box_edge():
    truth = MazeEnv(n_actuators=8).action_displacements
    scaled = (truth / np.abs(truth).max()).astype(np.float32)

    def geometry(table, features=truth):
        return table_geometry(ActionRepresentation(spaces.Box(0, 1, (2,)), 256, 2, initial_embeddings=table), features, 20_000)

    true = geometry(scaled)
    assert true["structure_r2"] == pytest.approx(1.0) and true["box_effect"] == true["box_effect_prior"]
    # tanh(4x) keeps every row's direction but pushes the large moves onto the edge (measured: 0.28 vs 0.68)
    piled = geometry(np.tanh(4 * scaled))
    assert piled["box_effect"] < 0.5 * piled["box_effect_prior"] and piled["rows_saturated"] > 5 * true["rows_saturated"]
    assert set(geometry(scaled, None)) == {"box_rows_reached", "box_largest_share", "rows_saturated"}
    spread = geometry(np.random.default_rng(0).uniform(-1, 1, (256, 2)).astype(np.float32))
    assert spread["box_rows_reached"] == 1.0 > true["box_rows_reached"]  # the true table repeats rows
    with pytest.raises(ValueError, match="one row per action"):
        geometry(scaled, truth[:10])


def test_the_table_image_puts_each_row_where_it_is_and_colours_it_by_its_structure():
    table = np.array([[1.0, 1.0], [-1.0, -1.0]])
    image = table_image(table, action_features=np.array([[1.0, 0.0], [-1.0, 0.0]]), size=64)
    top_right, bottom_left = image[1:4, 60:63].reshape(-1, 3), image[60:63, 1:4].reshape(-1, 3)
    assert (top_right != 255).any() and (bottom_left != 255).any()  # drawn at their coordinates
    assert not np.array_equal(top_right[4], bottom_left[4])  # opposite directions, different hues
    assert (image[20:44, 20:44] == 255).all()  # nothing where no row is
    wide = table_image(np.random.default_rng(0).uniform(-1, 1, (50, 5)))  # d > 2: principal components
    assert wide.shape == (256, 256, 3) and wide.dtype == np.uint8


def test_a_table_too_large_to_draw_whole_is_drawn_from_a_sample_of_its_rows():
    rng = np.random.default_rng(0)
    table = np.vstack([rng.uniform(-1, 1, (1000, 2)), [[0.95, 0.95]]])  # one row alone in the top right
    features = np.vstack([rng.uniform(-1, 1, (1000, 2)), [[1.0, 0.0]]])
    whole = table_image(table, action_features=features, max_rows=len(table))
    np.testing.assert_array_equal(table_image(table, action_features=features), whole)  # under the cap: every row
    sampled = table_image(table, action_features=features, max_rows=100)
    drawn = lambda image: (image != 255).any(axis=2).sum()  # noqa: E731
    assert 0 < drawn(sampled) < drawn(whole) / 3  # about a tenth of the dots
    np.testing.assert_array_equal(sampled, table_image(table, action_features=features, max_rows=100))  # seeded


def test_obstruction_report_counts_the_transitions_that_hide_their_action(capsys):
    from benchmarks.diagnostics import obstruction_report

    obstruction_report([4], [0], ())
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| 2^4")]
    assert [row.split(" | ")[4] for row in rows] == ["all", "those showing it"]
    still, hidden = (float(cell) for cell in rows[0].split(" | ")[2:4])
    # 4 of Maze-2^4's 16 actions cancel out, so a quarter of the random steps stay put by design;
    # walls, the border and the noise hide the displacement of ~45% (measured 0.450).
    assert 0.25 < still < 0.4 and 0.3 < hidden < 0.6
    transitions = [int(row.split(" | ")[7]) for row in rows]
    assert transitions[0] == 20_000 and abs(transitions[1] - (1 - hidden) * 20_000) <= 10  # the share is rounded


def _small_recommender(echo: bool):
    from sb3_pgra import NGramRecommenderEnv, synthetic_click_log

    log = synthetic_click_log(80, 2000, seed=0)
    return NGramRecommenderEnv.from_log(log, order_col="position", min_clicks=1, feature_dim=4, echo_recommendation=echo)


def test_action_echo_fires_on_an_echoed_id_and_is_silent_on_real_effects():
    echoed = _small_recommender(echo=True)
    found = action_echo(echoed.observation_space, echoed.logged_transitions())
    assert found.decodes_actions and found.keys == ("recommended",) and found.other_keys == ("context",)
    assert found.actions >= 64 and found.rank == found.actions
    assert "g_inputs=['context']" in found.describe()
    # What ĝ reads without the echo: the next state's newest item features, a function of the action of rank 4.
    without = action_echo(echoed.observation_space, echoed.logged_transitions(), g_inputs=["context"])
    assert not without.decodes_actions and without.rank == 4 and without.keys == ("context",)
    plain = _small_recommender(echo=False)
    found = action_echo(plain.observation_space, plain.logged_transitions())
    assert not found.decodes_actions and len(found.columns) == 4 and found.keys == ()
    assert found.describe().startswith("No echo of the action")

    # The Maze: s' depends on where the agent was, never on the action alone.
    maze = MazeEnv(n_actuators=6)
    rng = np.random.default_rng(0)
    obs, _ = maze.reset(seed=0)
    rows = []
    for _ in range(3000):
        action = int(rng.integers(64))
        next_obs, *_ = maze.step(action)
        rows.append((obs, action, next_obs))
        obs = next_obs
    data = Transitions(*(np.array(part) for part in zip(*rows)))
    assert not action_echo(maze.observation_space, data).decodes_actions


def test_action_echo_finds_an_echo_inside_a_box_by_its_columns():
    rng = np.random.default_rng(0)
    actions = rng.integers(40, size=2000)
    state = rng.normal(size=(2000, 3)).astype(np.float32)
    one_hot = np.eye(40, dtype=np.float32)[actions]
    space = spaces.Box(-10, 10, (43,))
    data = Transitions(np.zeros((2000, 43), np.float32), actions, np.hstack([state, one_hot]))
    found = action_echo(space, data)
    assert found.decodes_actions and list(found.columns) == list(range(3, 43)) and found.rank == 40
    assert not action_echo(space, data, g_inputs=[0, 1, 2]).decodes_actions
    few = Transitions(data.observations[:12], actions[:12], data.next_observations[:12])  # too few actions to judge
    assert not action_echo(space, few).decodes_actions


def test_structure_r2_measures_about_the_mean_of_features_that_are_not_centred():
    # The Maze's displacements have mean 0, which hides a total sum of squares taken about 0.
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(500, 2)) + 5.0
    assert structure_r2(rng.uniform(-1, 1, (500, 2)), truth) < 0.05
    assert structure_r2((truth - 5.0) @ np.array([[0.3, -0.1], [0.2, 0.4]]), truth) > 0.999

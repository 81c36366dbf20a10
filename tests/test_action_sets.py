"""Changing action sets: actions added to a trained model, and actions retired."""

import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import random_obs_space
from gymnasium import spaces
from stable_baselines3 import A2C
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

from sb3_pgra import ActionRepresentation, ActionRepresentationCallback, MazeEnv, PGRAPolicy, VecActionEmbedding
from sb3_pgra.trainer import RepresentationTrainer, grow_optimizer_state
from sb3_pgra.transitions import Transitions, collect_random_transitions


class WideObservationEnv(gym.Env):
    """64 actions, but 3-d observations: not an env the Maze's table can go on with."""

    observation_space = spaces.Box(0.0, 1.0, (3,), dtype=np.float32)
    action_space = spaces.Discrete(64)

    def reset(self, *, seed=None, options=None):
        return np.zeros(3, dtype=np.float32), {}

    def step(self, action):
        return np.zeros(3, dtype=np.float32), 0.0, False, False, {}


def growing_maze(active: int, n_envs: int = 2, seed: int = 0):
    """The Maze of 12 actuators with ``active`` working, noise-free (moves are exact)."""
    kwargs = dict(n_actuators=12, active_actuators=active, noise_probability=0.0)
    return make_vec_env(MazeEnv, n_envs=n_envs, seed=seed, env_kwargs=kwargs)


# --- the table ----------------------------------------------------------------------------------
def test_added_rows_are_appended_and_mapped_exactly():
    rep = ActionRepresentation(random_obs_space(2), 10, 3)
    param, old = rep.raw_embeddings, rep.action_embeddings().detach().clone()
    rep.map_to_actions(np.zeros((1, 3)))  # the mapping's cache now holds the 10 rows
    rows = np.random.default_rng(0).uniform(-0.9, 0.9, (5, 3)).astype(np.float32)
    ids = rep.add_actions(5, rows)
    assert ids.tolist() == list(range(10, 15)) and rep.n_actions == 15
    assert rep.raw_embeddings is param  # optimisers that hold the table keep it
    th.testing.assert_close(rep.action_embeddings()[:10], old, rtol=0, atol=0)
    th.testing.assert_close(rep.action_embeddings()[10:], th.as_tensor(rows), rtol=0, atol=1e-6)
    assert rep.map_to_actions(rows).tolist() == ids.tolist()  # the cache was rebuilt
    assert rep.add_actions(2).tolist() == [15, 16] and rep.action_embeddings().abs().max() <= 1
    with pytest.raises(ValueError, match="n_new must be at least 1"):
        rep.add_actions(0)
    with pytest.raises(ValueError, match=r"shape \(n_actions, embedding_dim\) = \(2, 3\)"):
        rep.add_actions(2, rows)


def test_optimizer_state_grows_with_zero_moments_for_the_new_rows():
    table = th.nn.Parameter(th.randn(4, 2))
    optimizer = th.optim.Adam([table], lr=0.1)
    (table**2).sum().backward()
    optimizer.step()
    moments = optimizer.state[table]["exp_avg"].clone()
    table.data = th.cat([table.data, th.zeros(3, 2)])
    grow_optimizer_state(optimizer, table, 4)
    th.testing.assert_close(optimizer.state[table]["exp_avg"][:4], moments)
    assert optimizer.state[table]["exp_avg"][4:].abs().sum() == 0
    assert optimizer.state[table]["exp_avg_sq"].shape == (7, 2)
    table.grad = th.ones(7, 2)
    optimizer.step()  # runs: the state fits the grown table


@pytest.mark.parametrize("negative_samples", [None, 3])
def test_fitting_new_rows_moves_only_them(negative_samples):
    rng = np.random.default_rng(0)
    rep = ActionRepresentation(random_obs_space(2), 6, 2, g_net_arch=(8,))
    trainer = RepresentationTrainer(rep, 0.05, 32, negative_samples, rng)
    obs = rng.uniform(-1, 1, (64, 2)).astype(np.float32)
    actions = rng.integers(6, size=64)
    next_obs = obs + 0.1 * actions[:, None].astype(np.float32)
    trainer.fit_until_plateau(Transitions(obs, actions, next_obs), 5, 1e-3, 2)
    before = {name: value.detach().clone() for name, value in rep.named_parameters()}
    rep.add_actions(4)
    trainer.grow(6)
    new_actions = rng.integers(6, 10, size=64)
    epochs, _, _ = trainer.fit_new_rows(Transitions(obs, new_actions, obs + 0.1 * new_actions[:, None]), 6, 5, 1e-3, 2)
    assert epochs >= 1
    after = dict(rep.named_parameters())
    for name, value in before.items():
        if name == "raw_embeddings":
            th.testing.assert_close(after[name][:6], value, rtol=0, atol=0)
        else:
            th.testing.assert_close(after[name], value, rtol=0, atol=0)  # ĝ and τ are fixed
    assert all(value.requires_grad for value in rep.parameters())  # unfrozen again
    trainer.fit_until_plateau(Transitions(obs, new_actions, obs + 0.1 * new_actions[:, None]), 1, 1e-3, 1)
    assert not th.equal(dict(rep.named_parameters())["raw_embeddings"][:6], before["raw_embeddings"])


@pytest.mark.parametrize("negative_samples", [None, 3])
def test_each_new_row_is_moved_by_the_trainers_learning_rate(negative_samples):
    # Transitions take rows 6-8 of 10, never the last: each of them moves, the first new one too,
    # by about Adam's first steps (2 steps of about lr = 0.05 per coordinate).
    rng = np.random.default_rng(1)
    rep = ActionRepresentation(random_obs_space(2), 6, 2)
    trainer = RepresentationTrainer(rep, 0.05, 32, negative_samples, rng)
    rep.add_actions(4)
    trainer.grow(6)
    before = rep.raw_embeddings.detach().clone()
    obs = rng.uniform(-1, 1, (64, 2)).astype(np.float32)
    new_actions = rng.integers(6, 9, size=64)
    trainer.fit_new_rows(Transitions(obs, new_actions, obs + 0.1 * new_actions[:, None]), 6, 1, 1e-3, 1)
    change = (rep.raw_embeddings.detach() - before).abs().amax(dim=1)
    assert (change[:6] == 0).all() and (change[6:9] > 0.02).all() and (change <= 0.11).all()
    # No gradient left behind on ĝ either: the policy's RL update would clip it with its own.
    assert all(param.grad is None for param in rep.parameters())


def test_random_transitions_can_take_only_some_actions():
    venv = growing_maze(4)
    data = collect_random_transitions(venv, 200, np.random.default_rng(0), actions=np.array([3, 7, 11]))
    assert set(np.unique(data.actions)) == {3, 7, 11}


# --- the callback: a trained model that gains actions -------------------------------------------
@pytest.fixture(scope="module")
def grown_model():
    """A2C + PG-RA on 2^3 actions, then given the env of 2^5 (the same 8 first actions, 24 new)."""
    env = VecMonitor(VecActionEmbedding(growing_maze(3), embedding_dim=2))
    model = A2C(PGRAPolicy, env, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps=2000, freeze=True)
    model.learn(200, callback=callback)
    before = {name: value.detach().clone() for name, value in model.policy.named_parameters()}
    stats = callback.add_actions(growing_maze(5), n_steps=3000)
    after = {name: value.detach().clone() for name, value in model.policy.named_parameters()}  # later tests train on
    return model, callback, (before, after), stats


def test_adding_actions_keeps_the_policy_and_the_old_rows(grown_model):
    model, _, (before, after), stats = grown_model
    assert model.policy.action_representation.n_actions == 32 and stats["actions"] == 24 and stats["transitions"] == 3000
    for name, value in after.items():
        old = before[name]
        th.testing.assert_close(value[:8] if name.endswith("raw_embeddings") else value, old, rtol=0, atol=0)
    # The model's space and every wrapper's count the new actions: a save loads on the grown env.
    assert model.action_space.n_actions == model.get_env().action_space.n_actions == 32
    assert stats["accuracy"] > 1 / 32


def test_added_actions_are_reachable_and_executed_exactly(grown_model):
    model, _, _, _ = grown_model
    rep = model.policy.action_representation
    wrapper = model.get_env().venv
    rows = rep.action_embeddings().detach().numpy()
    truth = MazeEnv(12, active_actuators=5).action_displacements
    reached = set()
    for action in range(8, 32):
        wrapper.reset()
        start = np.array(wrapper.venv.get_attr("_position"))
        _, _, _, infos = wrapper.step(np.repeat(rows[action][None], 2, axis=0))
        assert infos[0]["discrete_action"] == action  # its own row maps to it
        moved = np.array(wrapper.venv.get_attr("_position")) - start
        direction = truth[action] / max(np.linalg.norm(truth[action]), 1e-12)
        if np.linalg.norm(moved[0]) > 1e-9:  # not stopped by a wall: it moved along its own effect
            np.testing.assert_allclose(moved[0] / np.linalg.norm(moved[0]), direction, atol=1e-6)
        reached.add(infos[0]["discrete_action"])
    assert reached == set(range(8, 32))


def test_a_wrapper_sharing_the_table_refuses_to_step_on_its_old_env(grown_model):
    model, _, _, _ = grown_model
    rep = model.policy.action_representation
    evaluation = VecActionEmbedding(growing_maze(5), action_representation=rep)
    evaluation.reset()
    rep.add_actions(1)  # as another env's add_actions() would
    try:
        with pytest.raises(ValueError, match="Re-point this wrapper"):
            evaluation.step(np.zeros((2, 2), dtype=np.float32))
    finally:  # the shared model stays as the other tests expect it
        rep.raw_embeddings.data = rep.raw_embeddings.data[:32]
        rep.retired = rep.retired[:32]
        rep.n_actions = 32
        rep.invalidate_cache()


def test_a_grown_model_saves_loads_and_trains_on(grown_model, tmp_path):
    model, callback, _, _ = grown_model
    model.learn(100, callback=callback, reset_num_timesteps=False)
    model.save(tmp_path / "grown.zip")
    loaded = A2C.load(tmp_path / "grown.zip", env=VecActionEmbedding(growing_maze(5), embedding_dim=2))
    assert loaded.policy.action_representation.n_actions == 32
    obs = np.array([[0.25, 0.1], [0.6, 0.5]], dtype=np.float32)
    np.testing.assert_array_equal(loaded.policy.predict_discrete(obs), model.policy.predict_discrete(obs))


def test_adding_actions_refuses_what_it_cannot_do(grown_model):
    model, callback, _, _ = grown_model
    rep = model.policy.action_representation
    with pytest.raises(ValueError, match="grows the action set"):
        callback.add_actions(growing_maze(4))
    with pytest.raises(ValueError, match="grows the action set"):
        callback.add_actions(growing_maze(5))  # as many actions as the table
    with pytest.raises(ValueError, match="n_steps must be"):
        callback.add_actions(growing_maze(6), n_steps=0)
    with pytest.raises(ValueError, match="3 sub-envs and the model's 2"):
        callback.add_actions(growing_maze(6, n_envs=3))
    with pytest.raises(ValueError, match="observations of shape"):
        callback.add_actions(make_vec_env(WideObservationEnv, n_envs=2))
    assert rep.n_actions == 32  # nothing changed
    with pytest.raises(RuntimeError, match="after a first learn"):
        ActionRepresentationCallback().add_actions(growing_maze(6))


class EvenActionsShown(gym.Wrapper):
    """Flags a transition informative (info["shown"]) when its action is even and below 16."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "shown": int(action) % 2 == 0 and int(action) < 16}


def shown_maze(active: int, n_envs: int = 2):
    kwargs = dict(n_actuators=12, active_actuators=active, noise_probability=0.0)
    return make_vec_env(MazeEnv, n_envs=n_envs, seed=0, env_kwargs=kwargs, wrapper_class=EvenActionsShown)


def test_the_automatic_fitting_of_new_rows_reports_itself_and_keeps_to_the_filter(monkeypatch):
    import stable_baselines3.common.callbacks as sb3_callbacks
    from test_callback import RecordingBar

    monkeypatch.setattr(sb3_callbacks, "tqdm", RecordingBar)
    RecordingBar.made = []
    # Two wrappers above the embedding wrapper: every level's space must count the new actions.
    env = VecNormalize(VecMonitor(VecActionEmbedding(shown_maze(2), embedding_dim=2)), norm_obs=False)
    model = A2C(PGRAPolicy, env, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps=400, transition_filter="shown", freeze=True)
    model.learn(40, callback=callback)
    assert RecordingBar.made == []  # no bar unless asked
    stats = callback.add_actions(shown_maze(3))  # 4 new actions: 50 random steps each by default
    assert RecordingBar.made == []
    assert set(stats) == {"actions", "transitions", "epochs", "loss", "accuracy", "collect_time_s", "fit_time_s"}
    assert stats["actions"] == 4 and 0 < stats["transitions"] < 200  # only the even new actions (4, 6) were kept
    assert callback.added_actions_stats == [stats] and stats["epochs"] >= 1 and stats["fit_time_s"] > 0
    kept = callback.buffer.sample(len(callback.buffer), np.random.default_rng(0)).actions
    assert set(np.unique(kept)) <= {0, 2, 4, 6} and {4, 6} <= set(np.unique(kept))
    level = model.get_env()
    while level is not None:
        assert level.action_space.n_actions == 8, type(level).__name__
        level = getattr(level, "venv", None) if not isinstance(level, VecActionEmbedding) else None
    callback.add_actions(shown_maze(4), n_steps=100, progress_bar=True)
    steps, fitting = [bar for bar in RecordingBar.made if bar.desc.startswith("PG-RA new actions")]
    assert (steps.total, steps.done) == (100, 100) and fitting.total == fitting.done >= 1
    with pytest.raises(ValueError, match="kept no transition"):
        callback.add_actions(shown_maze(5), n_steps=10)  # the new actions 16..31 are never shown
    assert model.policy.action_representation.n_actions == 16  # a failed call changes nothing


# --- retired actions ----------------------------------------------------------------------------
def test_retired_actions_are_never_executed_and_come_back():
    wrapper = VecActionEmbedding(growing_maze(4, n_envs=4), embedding_dim=2)
    rep = wrapper.action_representation
    wrapper.reset()
    rng = np.random.default_rng(0)
    for _ in range(30):
        retired = rng.choice(16, size=rng.integers(1, 15), replace=False)
        rep.retire_actions(retired)
        _, _, _, infos = wrapper.step(rng.uniform(-1.2, 1.2, (4, 2)).astype(np.float32))
        assert not {info["discrete_action"] for info in infos} & set(retired.tolist())
        rep.restore_actions(retired)
    assert not rep.retired.any()  # everything restored
    row = rep.action_embeddings()[5].detach().numpy()
    rep.retire_actions([5])
    assert wrapper.step(np.repeat(row[None], 4, axis=0))[3][0]["discrete_action"] != 5
    rep.restore_actions([5])
    assert wrapper.step(np.repeat(row[None], 4, axis=0))[3][0]["discrete_action"] == 5


def test_retiring_is_checked_and_saved_with_the_model(tmp_path):
    env = VecActionEmbedding(growing_maze(2), embedding_dim=2)
    model = A2C(PGRAPolicy, env, seed=0)
    rep = model.policy.action_representation
    with pytest.raises(ValueError, match="leave none to map to"):
        rep.retire_actions([0, 1, 2, 3])
    assert not rep.retired.any()  # a refused call changes nothing
    with pytest.raises(ValueError, match=r"table rows 0..3"):
        rep.retire_actions([4])
    rep.retire_actions(np.array([2, 1], dtype=np.uint8))  # ids, not a mask, whatever their integer type
    assert rep.retired.tolist() == [False, True, True, False]
    obs = np.random.default_rng(0).uniform(0, 1, (50, 2)).astype(np.float32)
    assert not set(model.policy.predict_discrete(obs).tolist()) & {1, 2}  # deployment too
    model.save(tmp_path / "model.zip")
    loaded = A2C.load(tmp_path / "model.zip")
    assert loaded.policy.action_representation.retired.tolist() == [False, True, True, False]
    assert pickle.loads(pickle.dumps(rep)).retired.tolist() == [False, True, True, False]
    # A model saved before actions could be retired loads with none retired.
    state = {key: value for key, value in rep.state_dict().items() if key != "retired"}
    fresh = ActionRepresentation(rep.observation_space, 4, 2)
    fresh.load_state_dict(state)
    assert not fresh.retired.any()


def test_retired_actions_combine_with_the_env_masks():
    wrapper = VecActionEmbedding(growing_maze(2), embedding_dim=2)
    wrapper.action_representation.retire_actions([0])
    masks = np.array([[True, True, False, False], [False, False, True, True]])
    embeddings = np.zeros((2, 2), dtype=np.float32)
    rows = wrapper.action_representation.action_embeddings().detach().numpy()
    distances = ((rows[None] - embeddings[:, None]) ** 2).sum(axis=2)
    expected = np.where(masks & [False, True, True, True], distances, np.inf).argmin(axis=1)
    np.testing.assert_array_equal(wrapper.embeddings_to_actions(embeddings, masks), expected)
    assert expected[0] == 1
    with pytest.raises(ValueError, match="or only retired ones"):
        wrapper.embeddings_to_actions(embeddings, np.array([[True, False, False, False]] * 2))


def test_retired_flags_hold_across_growth_between_mappings():
    rep = ActionRepresentation(random_obs_space(2), 4, 2)
    rows = rep.action_embeddings().detach()
    rep.map_to_actions(rows)  # the "nothing retired" answer is cached
    rep.add_actions(2)
    rep.retire_actions([1])
    rep.add_actions(2)  # a new flags tensor, no mapping in between
    assert 1 not in rep.map_to_actions(rows).tolist()
    rep.restore_actions([1])
    assert rep.map_to_actions(rows[[1]]).tolist() == [1]


def test_an_unfrozen_model_gains_actions_fits_their_rows_and_trains_on():
    import time

    env = VecActionEmbedding(growing_maze(2), embedding_dim=2)
    model = A2C(PGRAPolicy, env, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps=1000, batch_size=64)
    model.learn(200, callback=callback)
    rows = np.random.default_rng(0).uniform(-0.5, 0.5, (4, 2)).astype(np.float32)
    start = time.perf_counter()
    stats = callback.add_actions(growing_maze(3), rows=rows)
    elapsed = time.perf_counter() - start
    assert stats["transitions"] == 50 * 4  # "auto": 50 random steps per new action
    assert all(model.logger.name_to_value[f"pgra/added_{key}"] == value for key, value in stats.items())
    assert stats["collect_time_s"] > 0 and stats["collect_time_s"] + stats["fit_time_s"] <= elapsed
    rep = model.policy.action_representation
    assert not np.allclose(rep.action_embeddings()[4:].detach().numpy(), rows, atol=1e-3)  # the given rows were fitted
    model.learn(400, callback=callback, reset_num_timesteps=False)  # online updates over the grown table
    assert callback.n_updates > 0 and rep.n_actions == 8
    assert callback.add_actions(growing_maze(4), n_steps=1)["transitions"] == 2  # one step of each sub-env


# --- guards for bugs that once passed the whole fast suite (issue 28, item 8) ----------------------
def test_retiring_the_nearest_action_right_after_a_mapping_takes_effect():
    # The "any action retired?" flag is cached between mappings: retiring writes the flags in place
    # (same storage, same length), so only their version tells that they changed.
    rep = ActionRepresentation(spaces.Box(0, 1, (2,)), 10, 2)
    query = rep.action_embeddings()[[3]].detach()
    assert rep.map_to_actions(query).tolist() == [3]
    rep.retire_actions([3])
    assert rep.map_to_actions(query).tolist() != [3]


def test_the_nearest_neighbours_leave_out_retired_actions_without_masks():
    rep = ActionRepresentation(spaces.Box(0, 1, (2,)), 10, 2)
    query = rep.action_embeddings()[[3, 7]].detach()
    rep.retire_actions([3, 5, 7])
    neighbours = rep.nearest_actions(query, 7)  # 7 of the 7 actions still in the catalogue
    assert set(neighbours.flatten().tolist()).isdisjoint({3, 5, 7})
    assert all(sorted(row) == [0, 1, 2, 4, 6, 8, 9] for row in neighbours.tolist())

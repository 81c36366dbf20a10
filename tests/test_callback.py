import json
import time
import warnings
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import maze_venv
from stable_baselines3 import A2C
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import KVWriter, Logger, configure
from stable_baselines3.common.utils import set_random_seed

from sb3_pgra import ActionRepresentationCallback, PGRAPolicy, UnfittedTableWarning, VecActionEmbedding, structure_r2
from sb3_pgra.envs.maze import START
from sb3_pgra.initial_phase import auto_initial_phase_steps, warn_if_nothing_learned
from sb3_pgra.table_logging import log_exploration, log_table_picture, log_table_statistics
from sb3_pgra.trainer import auto_negative_samples
from sb3_pgra.transitions import collect_random_transitions


def test_requires_the_wrapper(tmp_path):
    model = A2C("MlpPolicy", maze_venv(4), n_steps=4)
    with pytest.raises(ValueError, match="wrapped in VecActionEmbedding"):
        model.learn(8, callback=ActionRepresentationCallback())
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4), embedding_dim=2), n_steps=4)
    model.save(tmp_path / "model.zip")
    loaded = A2C.load(tmp_path / "model.zip")  # no env
    with pytest.raises(ValueError, match="wrapped in VecActionEmbedding"):
        ActionRepresentationCallback().init_callback(loaded)


def test_rejects_bad_settings():
    with pytest.raises(ValueError, match="initial_phase_steps"):
        ActionRepresentationCallback(initial_phase_steps=-5)
    with pytest.raises(ValueError, match="batch_size"):
        ActionRepresentationCallback(batch_size=0)
    with pytest.raises(ValueError, match="negative_samples"):
        ActionRepresentationCallback(negative_samples=0)
    with pytest.raises(ValueError, match="n_epochs must be > 0"):
        ActionRepresentationCallback(n_epochs=0)


@pytest.mark.parametrize("negative_samples", ["auto", 32])  # the full softmax at 2^8; sampled, with SparseAdam
def test_initial_phase_recovers_the_maze_structure(negative_samples):
    """The paper's Fig. 3 as a number: after the initial phase alone, on 2^8 actions."""
    # Measured with the learned τ (the default), seeds 0-4: R² 0.853-0.865 (full softmax) and
    # 0.866-0.875 (sampled); with τ = 1 it was 0.805-0.821, and a random table scores about 0.1.
    venv = maze_venv(8, n_envs=8, seed=3)
    env = VecActionEmbedding(venv, embedding_dim=2)
    model = A2C(PGRAPolicy, env, n_steps=5, seed=3)
    callback = ActionRepresentationCallback(
        initial_phase_steps=auto_initial_phase_steps(256), negative_samples=negative_samples
    )
    model.learn(1, callback=callback)
    table = model.policy.action_representation.action_embeddings().detach().numpy()
    r2 = structure_r2(table, venv.envs[0].unwrapped.action_displacements)
    assert r2 >= 0.8, f"R² {r2:.3f}, initial phase {callback.initial_phase_stats}"
    stats = callback.initial_phase_stats
    assert stats["loss"] < stats["uniform_loss"] - 0.5 and stats["accuracy"] > 4 / 256
    # Later updates leave no gradient in the policy, whose RL step clips every parameter's gradient.
    model.learn(1200, callback=callback, reset_num_timesteps=False)
    assert callback.update_seconds > 0
    assert all(param.grad is None for param in model.policy.action_representation.parameters())


def test_rl_starts_from_a_fresh_reset_after_the_initial_phase():
    env = VecActionEmbedding(maze_venv(4, n_envs=2), embedding_dim=2)
    model = A2C(PGRAPolicy, env, n_steps=5)
    callback = ActionRepresentationCallback(initial_phase_steps=1_001)
    observed = {}

    def probe(locals_, globals_):
        observed.setdefault("first_obs", locals_["self"]._last_obs.copy())
        observed.setdefault("starts", locals_["self"]._last_episode_starts.copy())
        return True

    model.learn(10, callback=[callback, probe_callback(probe)])
    np.testing.assert_allclose(observed["first_obs"], np.tile(START, (2, 1)), atol=1e-6)
    assert observed["starts"].dtype == bool and observed["starts"].all()  # as SB3's own reset leaves them


def probe_callback(fn):
    from stable_baselines3.common.callbacks import CallbackList, ConvertCallback

    return CallbackList([ConvertCallback(fn)])


@pytest.mark.parametrize("freeze", [True, False])
def test_freeze_keeps_the_table_and_learning_moves_it(freeze):
    env = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    model = A2C(PGRAPolicy, env, n_steps=8)
    model.set_logger(configure(None, ["csv"]))
    callback = ActionRepresentationCallback(initial_phase_steps=1_000, freeze=freeze, batch_size=64)
    callback_table = {}

    def after_initial_phase(locals_, globals_):
        callback_table.setdefault("t", model.policy.action_representation.action_embeddings().detach().clone())
        return True

    model.learn(320, callback=[callback, probe_callback(after_initial_phase)])
    moved = not th.allclose(model.policy.action_representation.action_embeddings(), callback_table["t"])
    assert moved != freeze
    logged = model.logger.name_to_value
    assert "pgra/distinct_actions" in logged
    assert ("pgra/loss" in logged) != freeze and ("pgra/accuracy" in logged) != freeze


def test_switching_to_the_sampled_softmax_between_learn_calls_rebuilds_the_optimisers():
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4), embedding_dim=2), n_steps=8)
    callback = ActionRepresentationCallback(initial_phase_steps=1_000, batch_size=64)
    model.learn(320, callback=callback)  # 16 actions: the full softmax, Adam
    callback.negative_samples = 4  # SparseAdam for the table from now on
    before = model.policy.action_representation.action_embeddings().detach().clone()
    model.learn(320, callback=callback, reset_num_timesteps=False)
    assert not th.allclose(model.policy.action_representation.action_embeddings(), before)


def test_auto_initial_phase_scales_with_the_action_set():
    assert auto_initial_phase_steps(16) == 20_000
    assert auto_initial_phase_steps(4096) == 204_800
    assert auto_initial_phase_steps(2**20, feature_rows=True) == 20_000  # rows from features: not per action
    assert auto_negative_samples(4096) is None and auto_negative_samples(65_536) == 1024


def test_a_loaded_model_skips_the_initial_phase(tmp_path):
    env = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    model = A2C(PGRAPolicy, env, n_steps=8)
    model.learn(16, callback=ActionRepresentationCallback(initial_phase_steps=600))
    model.save(tmp_path / "model.zip")
    loaded = A2C.load(tmp_path / "model.zip", env=VecActionEmbedding(maze_venv(4), embedding_dim=2))
    table = loaded.policy.action_representation.action_embeddings().detach().clone()
    callback = ActionRepresentationCallback(initial_phase_steps=600, freeze=True)
    loaded.learn(16, callback=callback)  # reset_num_timesteps=True, SB3's default
    assert callback.initial_phase_stats == {} and callback.update_seconds == 0.0  # frozen: no update to time
    th.testing.assert_close(loaded.policy.action_representation.action_embeddings(), table)


def test_without_an_initial_phase_inputs_are_standardised_on_the_first_batch():
    env = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    model = A2C(PGRAPolicy, env, n_steps=8)
    representation = model.policy.action_representation
    callback = ActionRepresentationCallback(initial_phase_steps=0, batch_size=64)
    model.learn(32, callback=callback)  # 32 transitions < one batch: nothing trained yet
    assert not bool(representation.fitted) and th.all(representation.transition_encoder.input_std == 1)
    model.learn(64, callback=callback, reset_num_timesteps=False)
    assert bool(representation.fitted) and not th.all(representation.transition_encoder.input_std == 1)


class HalfShownEnv(gym.Env):
    """Only even actions change the state (to [action, step]); ``info["shown"]`` says which did."""

    informative_transition_key = "shown"

    def __init__(self):
        self.action_space = gym.spaces.Discrete(6)
        self.observation_space = gym.spaces.Box(0.0, 100.0, shape=(2,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = np.zeros(2, dtype=np.float32)
        return self.state.copy(), {}

    def step(self, action):
        shown = int(action) % 2 == 0
        if shown:
            self.state = np.array([action, self.state[1] + 1], dtype=np.float32)
        return self.state.copy(), 0.0, False, self.state[1] >= 20, {"shown": shown}


def half_shown_model(seed: int = 0) -> A2C:
    venv = make_vec_env(HalfShownEnv, n_envs=2, seed=seed)
    return A2C(PGRAPolicy, VecActionEmbedding(venv, embedding_dim=2), n_steps=8, seed=seed)


@pytest.mark.parametrize(("transition_filter", "kept"), [("auto", {0, 2, 4}), ("shown", {0, 2, 4}), (None, set(range(6)))])
def test_transition_filter_keeps_only_the_transitions_that_show_their_action(transition_filter, kept):
    model = half_shown_model()
    callback = ActionRepresentationCallback(initial_phase_steps=600, transition_filter=transition_filter, batch_size=16)
    model.learn(400, callback=callback)
    stats = callback.initial_phase_stats
    assert stats["random_steps"] == 600 and (stats["transitions"] < 400) == (kept != set(range(6)))
    contents = callback.buffer.contents()  # initial-phase and online transitions
    assert set(np.unique(contents.actions)) == kept and len(callback.buffer) > stats["transitions"]
    shown = contents.next_observations[:, 0] == contents.actions
    assert shown.all() == (kept != set(range(6)))


def test_transition_filter_names_a_missing_info_entry():
    callback = ActionRepresentationCallback(initial_phase_steps=50, transition_filter="accepted")
    with pytest.raises(KeyError, match=r"info has no 'accepted' entry \(it has \['TimeLimit.truncated', 'shown'\]"):
        half_shown_model().learn(10, callback=callback)


def test_initial_phase_fits_on_given_transitions_without_stepping_the_env():
    set_random_seed(0)
    data = collect_random_transitions(maze_venv(4, n_envs=4, seed=1), 8_000, np.random.default_rng(0))
    env = VecActionEmbedding(maze_venv(4, n_envs=2), embedding_dim=2)
    model = A2C(PGRAPolicy, env, n_steps=5, seed=0)
    callback = ActionRepresentationCallback(initial_transitions=data, freeze=True)
    reset_calls = []
    env.venv.reset = lambda reset=env.venv.reset: reset_calls.append(1) or reset()
    model.learn(10, callback=callback)
    stats = callback.initial_phase_stats
    assert stats["given_transitions"] == stats["transitions"] == data.size and stats["random_steps"] == 0
    assert len(reset_calls) == 1  # only SB3's own reset: no random steps, no restart
    table = model.policy.action_representation.action_embeddings().detach().numpy()
    assert structure_r2(table, env.venv.envs[0].unwrapped.action_displacements) > 0.6  # measured 0.77; random ~0.1
    assert stats["loss"] < stats["uniform_loss"] - 0.5
    with pytest.raises(TypeError, match=r"initial_transitions must be sb3_pgra\.Transitions"):
        ActionRepresentationCallback(initial_transitions=(data.observations, data.actions, data.next_observations))


def test_a_learned_temperature_keeps_the_maze_table_off_the_box_edge():
    """
    Measured on Maze-2^8 (diagnostics table, seeds 0 and 1): τ = 1 leaves 19-41% of the rows beyond
    ±0.95 and R² 0.81-0.82; a learned τ settles at 0.06-0.08, with no row there and R² 0.86-0.88.
    """
    set_random_seed(1)
    venv = maze_venv(8, n_envs=8, seed=1)
    model = A2C(PGRAPolicy, VecActionEmbedding(venv, embedding_dim=2, temperature="learned"), n_steps=5, seed=1)
    # The fixed phase: what an off-policy learner gets by default, whose warm-up explores the box
    callback = ActionRepresentationCallback(initial_phase_steps="fixed", freeze=True)
    model.learn(1, callback=callback)
    representation = model.policy.action_representation
    table = representation.action_embeddings().detach().numpy()
    assert representation.current_temperature() < 0.3
    assert (np.abs(table) > 0.95).any(axis=1).mean() < 0.05
    assert structure_r2(table, venv.envs[0].unwrapped.action_displacements) > 0.82
    # The geometry logged after the initial phase: a uniform box point picks a move nearly as long
    # as through the true table (measured 0.56-0.64 vs 0.68; with τ = 1, 0.28-0.30)
    geometry = callback.initial_phase_stats
    assert geometry["structure_r2"] == pytest.approx(structure_r2(table, venv.envs[0].unwrapped.action_displacements))
    assert geometry["rows_saturated"] < 0.05 and geometry["box_effect"] > 0.7 * geometry["box_effect_prior"]


def test_the_initial_phase_says_in_words_how_it_did(capsys):
    venv = maze_venv(4, n_envs=4, seed=0)
    model = A2C(PGRAPolicy, VecActionEmbedding(venv, embedding_dim=2), n_steps=5, seed=0)
    model.learn(1, callback=ActionRepresentationCallback(initial_phase_steps=4000, verbose=1))
    printed = capsys.readouterr().out
    assert "nats below an untrained table's 2.773" in printed  # ln 16
    assert "over all 16 actions" in printed and "against the env's action_features: R² " in printed
    # An initial phase that cannot learn (one epoch at a negligible learning rate) is not silent.
    model = A2C(PGRAPolicy, VecActionEmbedding(venv, embedding_dim=2), n_steps=5, seed=0)
    stalled = ActionRepresentationCallback(initial_phase_steps=2000, max_initial_epochs=1, learning_rate=1e-7, verbose=0)
    with pytest.warns(UserWarning, match="no better than an untrained table's 2.773"):
        model.learn(1, callback=stalled)
    assert "PG-RA initial phase" not in capsys.readouterr().out  # verbose=0 prints nothing


class RecordingBar:
    """Stands in for tqdm.rich: records what a bar was asked to show."""

    made: ClassVar[list["RecordingBar"]] = []

    def __init__(self, total=None, desc=None, unit=None):
        self.total, self.desc, self.done, self.postfix, self.closed = total, desc, 0, {}, False
        RecordingBar.made.append(self)

    def update(self, n=1):
        self.done += n

    def set_postfix(self, refresh=True, **postfix):
        self.postfix = postfix

    def refresh(self):
        pass

    def close(self):
        self.closed = True


@pytest.mark.parametrize("progress_bar", [True, False])
def test_the_initial_phase_shows_progress_when_learn_does(progress_bar, monkeypatch):
    import stable_baselines3.common.callbacks as sb3_callbacks

    monkeypatch.setattr(sb3_callbacks, "tqdm", RecordingBar)
    RecordingBar.made = []
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4, n_envs=4), embedding_dim=2), n_steps=5, seed=0)
    model.learn(
        20, callback=ActionRepresentationCallback(initial_phase_steps=1000, max_initial_epochs=5), progress_bar=progress_bar
    )
    ours = [bar for bar in RecordingBar.made if bar.desc and bar.desc.startswith("PG-RA")]
    if not progress_bar:
        assert RecordingBar.made == []
        return
    steps, fitting = ours
    assert (steps.total, steps.done) == (1000, 1000) and fitting.total == fitting.done and 1 <= fitting.done <= 5
    assert "loss" in fitting.postfix and all(bar.closed for bar in ours)


def test_the_table_is_pictured_in_tensorboard(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4, n_envs=4), embedding_dim=2), n_steps=5, seed=0)
    model.set_logger(configure(str(tmp_path), ["tensorboard"]))
    callback = ActionRepresentationCallback(initial_phase_steps=1000, table_image_every=2)
    model.learn(2000, callback=callback)
    events = EventAccumulator(str(tmp_path), size_guidance={"images": 0})
    events.Reload()
    images = events.Images("pgra/table")
    # After the initial phase, written at step 0 with its other keys; then every 2nd later update (one per
    # 512 new transitions), written at SB3's log dump (every 100 rollouts of 20 steps for A2C here): the
    # newest one per dump.
    assert callback.n_updates >= 2 and [image.step for image in images] == [0, 2000]
    assert (images[0].width, images[0].height) == (256, 256)


def test_updates_come_at_n_epochs_steps_per_batch_of_new_transitions_carried_over_rollouts():
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4, n_envs=4), embedding_dim=2), n_steps=5, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps=1000, batch_size=256, n_epochs=1)
    model.learn(5120, callback=callback)  # 256 rollouts of 20 transitions: one gradient step per 256 transitions
    assert callback.n_updates == 5120 // 256


def test_a_rollout_cut_short_does_not_leak_into_the_next_learn_call():
    env = VecActionEmbedding(maze_venv(4, n_envs=2), embedding_dim=2)
    model = A2C(PGRAPolicy, env, n_steps=5, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps=1000, batch_size=64)
    stop_mid_rollout = probe_callback(lambda locals_, globals_: locals_["n_steps"] < 3)
    model.learn(100, callback=[callback, stop_mid_rollout])  # stops after 3 of a rollout's 5 steps
    assert env.pop_recorded() is None and not env.recording
    buffered = len(callback.buffer)
    model.learn(10, callback=callback, reset_num_timesteps=False)  # one full rollout: 5 steps x 2 envs
    assert len(callback.buffer) == buffered + 10


def test_the_initial_phase_standardises_the_encoders_inputs_on_its_own_data():
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4, n_envs=4), embedding_dim=2), n_steps=5, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps=2000, freeze=True)
    model.learn(1, callback=callback)
    data = callback.buffer.contents()  # the phase's data, nothing else yet
    inputs = np.hstack([data.observations, data.next_observations - data.observations])
    representation = model.policy.action_representation
    np.testing.assert_allclose(representation.transition_encoder.input_mean.numpy(), inputs.mean(axis=0), atol=1e-5)
    np.testing.assert_allclose(representation.transition_encoder.input_std.numpy(), inputs.std(axis=0, ddof=1), rtol=1e-3)


def test_the_table_goes_to_the_embedding_projector_labelled_by_item_id(tmp_path):
    from sb3_pgra import NGramRecommenderEnv, synthetic_click_log

    recommender = NGramRecommenderEnv.from_log(synthetic_click_log(30, 300, seed=0), order_col="position", min_clicks=5)
    venv = make_vec_env(NGramRecommenderEnv, n_envs=2, seed=0, env_kwargs=recommender.env_kwargs)
    model = A2C(PGRAPolicy, VecActionEmbedding(venv, embedding_dim=3), n_steps=5, seed=0)
    model.set_logger(configure(str(tmp_path), ["tensorboard"]))
    model.learn(10, callback=ActionRepresentationCallback(initial_phase_steps=600, projector=True))
    assert (tmp_path / "projector_config.pbtxt").exists()
    labels = next(tmp_path.rglob("metadata.tsv")).read_text().split()
    assert labels == [str(item) for item in recommender.item_ids]
    rows = next(tmp_path.rglob("tensors.tsv")).read_text().splitlines()
    assert len(rows) == len(labels) and len(rows[0].split("\t")) == 3


# --- behaviours the mutation run found untested (benchmarks/RESULTS-archive.md, "Mutation testing, continued") ---------------
class NamedActions(gym.Wrapper):
    """The Maze-2^4 with item-style names for its actions."""

    item_ids = np.array([f"item-{index}" for index in range(16)])


def test_every_logger_format_takes_the_callbacks_records(tmp_path):
    # One sub-env (the env's action_features read from index 0); stdout, log, json and csv cannot show an image.
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4, n_envs=1), embedding_dim=2), n_steps=5, seed=0)
    model.set_logger(configure(str(tmp_path), ["stdout", "log", "json", "csv", "tensorboard"]))
    callback = ActionRepresentationCallback(initial_phase_steps=500, max_initial_epochs=3, table_image_every=1)
    start = time.perf_counter()
    model.learn(200, callback=callback, log_interval=1)
    elapsed = time.perf_counter() - start
    stats = callback.initial_phase_stats
    assert min(stats["collect_time_s"], stats["fit_time_s"]) > 0
    assert stats["collect_time_s"] + stats["fit_time_s"] <= elapsed
    first = json.loads((tmp_path / "progress.json").read_text().splitlines()[0])
    assert first["pgra/initial_loss"] == pytest.approx(stats["loss"]) and "pgra/table" not in first
    assert "pgra/table" not in (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert not (tmp_path / "projector_config.pbtxt").exists()  # only when asked


def test_the_projector_labels_rows_by_the_envs_names_or_action_ids(tmp_path):
    for wrapper_class, expected in (
        (NamedActions, [f"item-{index}" for index in range(16)]),
        (None, [str(i) for i in range(16)]),
    ):
        folder = tmp_path / str(wrapper_class)
        venv = maze_venv(4, n_envs=1, wrapper_class=wrapper_class)  # names read from sub-env 0
        model = A2C(PGRAPolicy, VecActionEmbedding(venv, embedding_dim=2), n_steps=5, seed=0)
        model.set_logger(configure(str(folder), ["tensorboard"]))
        model.learn(10, callback=ActionRepresentationCallback(initial_phase_steps=400, max_initial_epochs=2, projector=True))
        assert (folder / "00000" / "pgra_table" / "metadata.tsv").read_text().split() == expected  # step 0, its tag


def test_saturation_is_the_share_of_table_entries_on_the_box_edge():
    table = np.array([[0.995, -0.995]] * 8 + [[0.5, 0.0]] * 8, dtype=np.float32)
    env = VecActionEmbedding(maze_venv(4, n_envs=1), initial_embeddings=table)
    model = A2C(PGRAPolicy, env, n_steps=5, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps=0, freeze=True)
    model.learn(5, callback=callback)  # no phase, frozen: the table is as given
    log_table_statistics(model.logger, model.policy.action_representation)
    logged = model.logger.name_to_value
    assert logged["pgra/table_saturation"] == pytest.approx(0.5)
    assert logged["pgra/table_abs_mean"] == pytest.approx((0.995 * 2 * 8 + 0.5 * 8) / 32, abs=1e-5)
    assert logged["pgra/temperature"] == model.policy.action_representation.current_temperature()


def test_an_initial_phase_with_nothing_to_fit_says_so():
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4, n_envs=2), embedding_dim=2), n_steps=5, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps=0)
    model.learn(10, callback=callback)
    with pytest.raises(ValueError, match="no transition to fit"):
        callback.run_initial_phase(0)
    callback.wrapper.informative_key = "never"  # a filter that keeps nothing
    with pytest.raises(KeyError, match="never"):
        callback.run_initial_phase(10)


def test_table_images_come_every_k_updates_and_the_input_standardisation_stays():
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4, n_envs=4), embedding_dim=2), n_steps=5, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps=1000, table_image_every=3, batch_size=64)
    representation, pictured, standardisation = model.policy.action_representation, [], []
    original = callback._log_table_picture

    def spy() -> None:
        pictured.append(callback.n_updates)
        standardisation.append(representation.transition_encoder.input_mean.clone())
        original()

    callback._log_table_picture = spy
    model.learn(2000, callback=callback)
    assert callback.n_updates >= 6
    assert pictured == [0] + [update for update in range(1, callback.n_updates + 1) if update % 3 == 0]
    # fitted once, in the initial phase
    th.testing.assert_close(representation.transition_encoder.input_mean, standardisation[0])


def test_an_explicit_seed_fixes_the_random_phase_whatever_the_models():
    actions = []
    for model_seed in (0, 1):
        model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4, n_envs=2), embedding_dim=2), n_steps=5, seed=model_seed)
        callback = ActionRepresentationCallback(initial_phase_steps=200, max_initial_epochs=1, seed=7)
        model.learn(10, callback=callback)
        actions.append(callback.buffer.contents().actions[:200])
    np.testing.assert_array_equal(actions[0], actions[1])


def test_the_smallest_settings_are_accepted():
    callback = ActionRepresentationCallback(negative_samples=1, table_image_every=0)
    assert (callback.negative_samples, callback.table_image_every) == (1, 0)


def test_a_one_step_initial_phase_runs_and_restarts_the_episode():
    env = VecActionEmbedding(maze_venv(4, n_envs=1), embedding_dim=2)
    model = A2C(PGRAPolicy, env, n_steps=5, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps=1, max_initial_epochs=1)
    observed = {}

    def probe(locals_, globals_):  # at the first RL step
        observed.setdefault("episode_steps", len(env.venv.get_attr("rewards")[0]))  # Monitor's count since the reset
        return True

    model.learn(5, callback=[callback, probe_callback(probe)])
    assert callback.initial_phase_stats["transitions"] == 1 and bool(model.policy.action_representation.fitted)
    assert observed["episode_steps"] == 1  # the random step's episode was reset: RL's first step is its episode's first


def test_the_fitting_time_leaves_out_the_collection():
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4, n_envs=2), embedding_dim=2), n_steps=5, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps=4000, max_initial_epochs=2)
    model.learn(10, callback=callback)
    fitting = []
    fit = callback.trainer.fit_until_plateau

    def timed(*args, **kwargs):
        start = time.perf_counter()
        out = fit(*args, **kwargs)
        fitting.append(time.perf_counter() - start)
        return out

    callback.trainer.fit_until_plateau = timed
    stats = callback.run_initial_phase(4000)
    # fit_time_s: the fitting and its input standardisation, not the collection before it
    assert fitting[0] <= stats["fit_time_s"] < fitting[0] + stats["collect_time_s"]


def test_a_phase_of_a_single_transition_is_fitted():
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4, n_envs=1), embedding_dim=2), n_steps=5, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps=0)
    model.learn(5, callback=callback)
    one = collect_random_transitions(maze_venv(4, n_envs=1), 1, np.random.default_rng(0))
    callback.initial_transitions = one
    assert callback.run_initial_phase(0)["transitions"] == 1


def test_the_exploration_statistics_are_per_embedding():
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4, n_envs=1), embedding_dim=2), n_steps=5, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps=0, freeze=True)
    model.learn(5, callback=callback)
    model.logger.name_to_value.clear(), model.logger.name_to_count.clear()
    transitions = collect_random_transitions(maze_venv(4, n_envs=1), 4, np.random.default_rng(0))
    transitions = transitions._replace(actions=np.array([3, 3, 5, 3]))
    log_exploration(model.logger, transitions, np.array([[3.0, 4.0], [0.0, 0.5], [0.6, 0.8], [0.0, -2.0]]))
    logged = model.logger.name_to_value
    assert logged["pgra/distinct_actions"] == pytest.approx(2 / 4)
    assert logged["pgra/embedding_norm"] == pytest.approx((5.0 + 0.5 + 1.0 + 2.0) / 4)  # the norm of each embedding
    assert logged["pgra/embedding_outside_table"] == pytest.approx(2 / 4)  # embeddings with a coordinate beyond ±1


def test_the_projector_writes_each_pictured_update_at_its_own_step(tmp_path):
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4, n_envs=4), embedding_dim=2), n_steps=5, seed=0)
    model.set_logger(configure(str(tmp_path), ["tensorboard"]))
    callback = ActionRepresentationCallback(
        initial_phase_steps=500, max_initial_epochs=2, projector=True, table_image_every=1, batch_size=64
    )
    model.learn(200, callback=callback)
    steps = sorted(path.name for path in tmp_path.iterdir() if path.is_dir() and path.name.isdigit())
    assert callback.n_updates >= 2 and steps == [f"{update:05d}" for update in range(callback.n_updates + 1)]


def test_an_off_policy_learner_under_vec_normalize_restarts_from_the_original_reset():
    from stable_baselines3 import TD3
    from stable_baselines3.common.vec_env import VecNormalize

    from sb3_pgra import PGRATD3Policy

    venv = make_vec_env("CartPole-v1", n_envs=4, seed=0)  # random starts, unlike the Maze's
    env = VecNormalize(VecActionEmbedding(venv, embedding_dim=2, action_bound=1.0), norm_reward=False)
    model = TD3(PGRATD3Policy, env, learning_starts=100, seed=0)
    observed = {}

    class AtRolloutStart(ActionRepresentationCallback):  # right after the restart, before any RL step
        def _on_rollout_start(self) -> None:
            super()._on_rollout_start()
            observed.setdefault("original", model._last_original_obs.copy())
            observed.setdefault("normalised", model._last_obs.copy())
            observed.setdefault("renormalised", env.normalize_obs(model._last_original_obs))

    model.learn(8, callback=AtRolloutStart(initial_phase_steps=400, max_initial_epochs=1))
    starts = observed["original"]
    assert len(np.unique(starts.round(4), axis=0)) > 1  # the resets differ, so a stale one would show
    np.testing.assert_allclose(observed["renormalised"], observed["normalised"], atol=1e-5)


def test_the_logged_geometry_and_picture_are_the_tables_own():
    import sb3_pgra.table_logging as table_logging
    from sb3_pgra import table_geometry
    from sb3_pgra.diagnostics import table_image

    venv = maze_venv(4, n_envs=1)
    model = A2C(PGRAPolicy, VecActionEmbedding(venv, embedding_dim=2), n_steps=5, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps=500, max_initial_epochs=2, freeze=True)
    model.learn(5, callback=callback)
    rep, features = model.policy.action_representation, venv.get_attr("action_features", [0])[0]
    expected = table_geometry(rep, features, n_points=20_000, seed=0)
    assert {key: callback.initial_phase_stats[key] for key in expected} == expected
    log_table_picture(model.logger, rep, venv, projector=False, step=0)
    picture = model.logger.name_to_value["pgra/table"].image
    np.testing.assert_array_equal(picture, table_image(rep.action_embeddings(), features))  # coloured by the features
    assert not np.array_equal(picture, table_image(rep.action_embeddings()))
    table_logging.GEOMETRY_SCORES, saved = 24, table_logging.GEOMETRY_SCORES
    try:  # a huge table gets fewer points: here 24 // 16 = 1
        assert table_logging.geometry_of(rep, venv)["box_rows_reached"] == 1 / 16
    finally:
        table_logging.GEOMETRY_SCORES = saved


@pytest.mark.parametrize("loss, uniform, warns", [(2.0, 2.02, True), (1.99, 2.02, False), (4.0, 4.039, True)])
def test_the_learned_nothing_warning_is_a_share_of_the_untrained_loss(loss, uniform, warns):
    stats = {"loss": loss, "uniform_loss": uniform}  # a gain of less than 1% of it warns
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        warn_if_nothing_learned(stats)
    assert any("learned nothing" in str(warning.message) for warning in caught) == warns


def test_online_updates_log_their_time_and_later_learn_calls_go_on_with_the_rng():
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4, n_envs=4), embedding_dim=2), n_steps=5, seed=0)
    model.set_logger(configure(None, ["csv"]))
    callback = ActionRepresentationCallback(initial_phase_steps=500, max_initial_epochs=2, batch_size=64)
    start = time.perf_counter()
    model.learn(200, callback=callback)
    elapsed = time.perf_counter() - start
    assert callback.n_updates > 0 and 0 < model.logger.name_to_value["pgra/update_time_s"] < elapsed
    rng = callback._rng  # seeded once from the model's seed...
    model.learn(40, callback=callback, reset_num_timesteps=False)
    assert callback._rng is rng  # ...and not re-seeded by a later learn(), which would repeat its draws


def test_the_initial_phase_warns_when_g_can_read_the_action_off_an_echo_and_g_inputs_silence_it(tmp_path):
    import warnings

    from sb3_pgra import MultiInputPGRAPolicy, NGramRecommenderEnv, synthetic_click_log

    log = synthetic_click_log(80, 2000, seed=0)
    recommender = NGramRecommenderEnv.from_log(
        log, order_col="position", min_clicks=1, feature_dim=4, echo_recommendation=True
    )
    logged = recommender.logged_transitions()
    for g_inputs in (None, ["context"]):
        venv = make_vec_env(NGramRecommenderEnv, n_envs=2, seed=0, env_kwargs=recommender.env_kwargs)
        model = A2C(MultiInputPGRAPolicy, VecActionEmbedding(venv, embedding_dim=2, g_inputs=g_inputs), n_steps=4, seed=0)
        callback = ActionRepresentationCallback(initial_transitions=logged, max_initial_epochs=2)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            model.learn(8, callback=callback)
        echoes = [str(warning.message) for warning in caught if "echo the action" in str(warning.message)]
        if g_inputs is None:
            assert len(echoes) == 1 and "['recommended']" in echoes[0] and "g_inputs=['context']" in echoes[0]
        else:
            assert echoes == []
    model.save(tmp_path / "model.zip")  # the setting travels with the model: ĝ keeps reading the context only
    loaded = A2C.load(tmp_path / "model.zip", env=model.get_env())
    assert loaded.policy.action_representation.g_inputs == ("context",)
    assert loaded.policy.action_representation.transition_encoder[0].in_features == 16


class RecordingWriter(KVWriter):
    """Keeps every (values, step) the logger writes."""

    def __init__(self):
        self.rows: list[tuple[dict, int]] = []

    def write(self, key_values, key_excluded, step=0):
        self.rows.append((dict(key_values), step))


def test_by_default_the_initial_phase_says_it_starts_and_stays_out_of_sb3s_fps(capsys):
    venv = maze_venv(4, n_envs=4, seed=0)
    model = A2C(PGRAPolicy, VecActionEmbedding(venv, embedding_dim=2), n_steps=5, seed=0)
    writer = RecordingWriter()
    model.set_logger(Logger(None, [writer]))
    callback = ActionRepresentationCallback(initial_phase_steps=4000)  # SB3's defaults otherwise
    start = time.perf_counter()
    model.learn(100, callback=callback, log_interval=1)
    wall_s = time.perf_counter() - start
    printed = capsys.readouterr().out
    assert printed.startswith("PG-RA initial phase: 4,000 random env steps (250 per action of 16), then up to 100 fitting")
    first_values, first_step = writer.rows[0]
    assert first_step == 0 and "pgra/initial_collect_time_s" in first_values and "time/fps" not in first_values
    stats = callback.initial_phase_stats
    rl_rows = [values for values, _ in writer.rows if "time/time_elapsed" in values]
    # The time SB3's fps implies is the RL part of learn() only: the whole call's wall time minus the phase.
    last = rl_rows[-1]
    assert last["time/total_timesteps"] / last["time/fps"] < wall_s - 0.8 * (stats["collect_time_s"] + stats["fit_time_s"])


def test_eval_callback_on_a_fresh_wrapper_maps_through_the_models_table():
    from stable_baselines3.common.callbacks import EvalCallback

    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4), embedding_dim=2), n_steps=8, seed=0)
    eval_env = VecActionEmbedding(maze_venv(4, n_envs=1, seed=3), embedding_dim=2)  # its own random table
    evaluation = EvalCallback(eval_env, eval_freq=40, n_eval_episodes=1, warn=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnfittedTableWarning)
        model.learn(160, callback=[ActionRepresentationCallback(initial_phase_steps=400), evaluation])
    assert evaluation.n_calls >= 40 and np.isfinite(evaluation.last_mean_reward)  # it evaluated
    assert eval_env.action_representation is not model.policy.action_representation  # named per call, not adopted

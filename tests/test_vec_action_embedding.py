import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import CounterEnv, maze_venv
from gymnasium import spaces
from stable_baselines3 import A2C
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

from sb3_pgra import (
    ActionRepresentation,
    ActionRepresentationCallback,
    MazeEnv,
    PGRAPolicy,
    UnfittedTableWarning,
    VecActionEmbedding,
    sync_action_representation,
)
from sb3_pgra.envs.maze import SUB_STEP, SUB_STEPS, action_displacements


def test_rejects_non_discrete_action_spaces():
    venv = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    with pytest.raises(TypeError, match="Discrete action space"):
        VecActionEmbedding(venv)


@pytest.mark.parametrize("dim", [0, -1, 1.5])
def test_rejects_bad_embedding_dim(dim):
    with pytest.raises(ValueError, match="embedding_dim"):
        VecActionEmbedding(maze_venv(4), embedding_dim=dim)


def test_rejects_mismatched_table():
    with pytest.raises(ValueError, match=r"shape \(n_actions, embedding_dim\) = \(16, 2\)"):
        VecActionEmbedding(maze_venv(4), embedding_dim=2, initial_embeddings=np.zeros((256, 2)))
    other = ActionRepresentation(spaces.Box(0, 1, (2,)), n_actions=256, embedding_dim=2)
    with pytest.raises(ValueError, match="256 rows but the wrapped env has 16 actions"):
        VecActionEmbedding(maze_venv(4), action_representation=other)


def test_space_is_a_wide_box_carrying_the_table_size(maze4_env):
    space = maze4_env.action_space
    assert space.shape == (2,) and space.high[0] >= 10 and space.n_actions == 16
    wider = VecActionEmbedding(maze_venv(8), embedding_dim=2).action_space
    assert space != wider  # same d, different |A|: SB3's env/model check must refuse it


def test_a_space_pickled_under_its_old_module_still_loads(maze4_env):
    import pickle

    old = pickle.dumps(maze4_env.action_space, protocol=0).replace(
        b"sb3_pgra.embedding_space", b"sb3_pgra.vec_action_embedding"
    )
    assert b"sb3_pgra.vec_action_embedding" in old  # models saved before EmbeddingSpace had its own module
    assert pickle.loads(old) == maze4_env.action_space


def test_step_reports_the_discrete_action_and_rejects_nan(maze4_env):
    maze4_env.reset()
    embeddings = np.array([[0.3, -0.2], [5.0, 5.0]], dtype=np.float32)
    _, _, _, infos = maze4_env.step(embeddings)
    expected = maze4_env.action_representation.map_to_actions(embeddings).numpy()  # the table it stepped through
    assert [info["discrete_action"] for info in infos] == expected.tolist()
    _, _, _, infos = maze4_env.step(embeddings.reshape(-1))  # a flat batch, as SB3 may pass it
    assert [info["discrete_action"] for info in infos] == expected.tolist()
    with pytest.raises(ValueError, match="NaN or inf"):
        maze4_env.step(np.array([[np.inf, 0.0], [0.0, 0.0]], dtype=np.float32))


def test_recorded_tuples_are_exact_at_episode_ends_and_across_calls():
    venv = DummyVecEnv([lambda: CounterEnv(length=3)] * 2)
    env = VecActionEmbedding(venv, embedding_dim=2)
    env.recording = True
    obs = env.reset()
    rng = np.random.default_rng(0)
    for _ in range(4):
        obs, *_ = env.step(rng.normal(size=(2, 2)))
    first = env.pop_recorded().transitions
    for _ in range(3):  # a new "rollout": its first s must be the last s' above (or a fresh reset)
        env.step(rng.normal(size=(2, 2)))
    second, embeddings, informative = env.pop_recorded()
    assert informative.dtype == bool and informative.all()  # no informative_key: every transition counts
    for data in (first, second):
        np.testing.assert_array_equal(data.next_observations[:, 0], data.observations[:, 0])
        np.testing.assert_array_equal(data.next_observations[:, 1], data.observations[:, 1] + 1)
    np.testing.assert_array_equal(second.observations[:2], obs)  # the boundary tuple starts where the last ended
    assert embeddings.shape == (6, 2) and embeddings.dtype == np.float32
    assert env.pop_recorded() is None


def test_one_embedding_maps_to_one_action_under_subproc_and_dummy():
    table = np.random.default_rng(0).uniform(-1, 1, size=(16, 3)).astype(np.float32)
    # "module:id" makes the subprocesses import sb3_pgra, which registers the Maze.
    envs = [
        VecActionEmbedding(
            make_vec_env("sb3_pgra:sb3_pgra/Maze4-v0", n_envs=2, vec_env_cls=cls), embedding_dim=3, initial_embeddings=table
        )
        for cls in (DummyVecEnv, SubprocVecEnv)
    ]
    try:
        queries = np.random.default_rng(1).normal(size=(20, 2, 3)).astype(np.float32)
        taken = []
        for env in envs:
            env.reset()
            taken.append([[info["discrete_action"] for info in env.step(q)[3]] for q in queries])
        assert taken[0] == taken[1]
        # Same embedding in both sub-envs, same action.
        same = np.repeat(queries[:, :1], 2, axis=1)
        for q in same[:5]:
            ids = [info["discrete_action"] for info in envs[1].step(q)[3]]
            assert ids[0] == ids[1]
    finally:
        for env in envs:
            env.close()


def test_save_and_load_like_vec_normalize(tmp_path, maze4_env):
    path = tmp_path / "embedding.pkl"
    maze4_env.save(str(path))
    loaded = VecActionEmbedding.load(str(path), maze_venv(4))
    query = np.random.default_rng(0).normal(size=(2, 2)).astype(np.float32)
    np.testing.assert_array_equal(loaded.embeddings_to_actions(query), maze4_env.embeddings_to_actions(query))
    with pytest.raises(ValueError, match="16 rows but the wrapped env has 256 actions"):
        VecActionEmbedding.load(str(path), maze_venv(8))


@pytest.mark.filterwarnings("ignore:VecActionEmbedding maps through a random table")
def test_a_loaded_wrapper_steps_as_the_saved_one_did(tmp_path):
    from test_masks import RandomlyMaskedEnv

    saved = VecActionEmbedding(DummyVecEnv([lambda: RandomlyMaskedEnv(seed=0)]), embedding_dim=2)
    saved.save(str(tmp_path / "wrapper.pkl"))
    loaded = VecActionEmbedding.load(str(tmp_path / "wrapper.pkl"), DummyVecEnv([lambda: RandomlyMaskedEnv(seed=0)]))
    assert loaded.action_space == saved.action_space and loaded.masked
    saved.reset(), loaded.reset()
    for embedding in np.random.default_rng(0).uniform(-1, 1, (50, 1, 2)).astype(np.float32):
        # Masked actions raise in this env: the loaded wrapper reads the masks, as the saved one did.
        assert saved.step(embedding)[3][0]["discrete_action"] == loaded.step(embedding)[3][0]["discrete_action"]


def test_saving_leaves_the_wrapped_env_out(tmp_path):
    import threading

    venv = maze_venv(4)
    venv.envs[0].unwrapped.lock = threading.Lock()  # an env that cannot be pickled
    VecActionEmbedding(venv, embedding_dim=2).save(str(tmp_path / "wrapper.pkl"))
    assert VecActionEmbedding.load(str(tmp_path / "wrapper.pkl"), maze_venv(4)).venv is not venv


def test_a_wrapper_saved_before_start_ids_and_masks_existed_loads_and_steps(tmp_path):
    import pickle

    old = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    for name in ("action_start", "masked", "_warned_unfitted"):
        del old.__dict__[name]
    (tmp_path / "old.pkl").write_bytes(pickle.dumps(old))
    loaded = VecActionEmbedding.load(str(tmp_path / "old.pkl"), maze_venv(4))
    loaded.reset()
    with pytest.warns(UserWarning, match="never fitted"):  # its random table, said once as for a new wrapper
        infos = loaded.step(np.zeros((2, 2), dtype=np.float32))[3]
    assert all(0 <= info["discrete_action"] < 16 for info in infos)


def test_a_new_table_set_on_the_wrapper_is_the_one_new_policies_adopt():
    env = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    table = ActionRepresentation(env.observation_space, 16, 2, metric="dot")
    env.set_action_representation(table)
    assert env.action_space.representation_kwargs["metric"] == "dot"
    assert A2C(PGRAPolicy, env, n_steps=2).policy.action_representation is table


def test_an_env_given_to_a_loaded_model_maps_its_predictions_through_its_table(tmp_path):
    env = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    model = A2C(PGRAPolicy, env, n_steps=2)
    model.save(tmp_path / "m.zip")
    fresh_env = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    loaded = A2C.load(tmp_path / "m.zip", env=fresh_env)
    other = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4), embedding_dim=2), n_steps=2)  # alive, same layout
    obs = fresh_env.reset()
    embeddings, _ = loaded.predict(obs, deterministic=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnfittedTableWarning)  # the model's table is named: no warning
        _, _, _, infos = fresh_env.step(embeddings)
    expected = loaded.policy.action_representation.map_to_actions(np.asarray(embeddings)).tolist()
    assert [info["discrete_action"] for info in infos] == expected
    # The same wrapper maps another model's predictions through that model's table, not the last one's.
    other_embeddings, _ = other.predict(obs, deterministic=True)
    other_embeddings[:] = embeddings  # the same points, named by the other table
    _, _, _, infos = fresh_env.step(other_embeddings)
    assert [info["discrete_action"] for info in infos] == other.policy.action_representation.map_to_actions(
        np.asarray(embeddings)
    ).tolist()
    assert fresh_env.action_representation is not loaded.policy.action_representation  # nothing was adopted
    env.reset()
    env.step(embeddings)  # the first model's own env keeps its table
    assert env.action_representation is model.policy.action_representation


def test_evaluate_policy_on_a_fresh_wrapper_matches_the_models_own_env_with_another_model_alive():
    from stable_baselines3.common.evaluation import evaluate_policy

    model_a = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4, n_envs=1), embedding_dim=2), n_steps=8, seed=0)
    model_a.learn(64, callback=ActionRepresentationCallback(initial_phase_steps=500))
    model_b = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4, n_envs=1), embedding_dim=2), n_steps=8, seed=1)
    own, _ = evaluate_policy(
        model_a,
        VecActionEmbedding(maze_venv(4, n_envs=1, seed=5), action_representation=model_a.policy.action_representation),
        n_eval_episodes=2,
    )
    fresh = VecActionEmbedding(maze_venv(4, n_envs=1, seed=5), embedding_dim=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnfittedTableWarning)
        mean, _ = evaluate_policy(model_a, fresh, n_eval_episodes=2)
    assert mean == own and model_b.policy.action_representation is not model_a.policy.action_representation


def test_sync_action_representation_gives_the_eval_env_the_models_or_the_training_envs_table():
    from stable_baselines3.common.vec_env import VecMonitor

    train_env = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    model = A2C(PGRAPolicy, train_env, n_steps=2)
    eval_env = VecNormalize(VecMonitor(VecActionEmbedding(maze_venv(4), embedding_dim=2)), norm_obs=False)
    sync_action_representation(model, eval_env)
    wrapper = eval_env.venv.venv
    assert wrapper.action_representation is model.policy.action_representation and wrapper.has_table
    # the wrappers above carry the new table's space: a model built on the stack shares the table
    assert eval_env.action_space.representation is eval_env.venv.action_space.representation is wrapper.action_representation
    other_eval = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    sync_action_representation(train_env, other_eval)
    assert other_eval.action_representation is train_env.action_representation
    with pytest.raises(TypeError, match="no VecActionEmbedding in its wrapper stack: wrap it"):
        sync_action_representation(model, maze_venv(4))
    with pytest.raises(TypeError, match="pass the training env"):
        sync_action_representation(maze_venv(4), other_eval)
    with pytest.raises(TypeError, match="holds no action table: pass a PG-RA model"):
        sync_action_representation(A2C("MlpPolicy", maze_venv(4), n_steps=2), other_eval)
    with pytest.raises(ValueError, match="has 256 rows but the wrapped env has 16 actions"):
        sync_action_representation(A2C(PGRAPolicy, VecActionEmbedding(maze_venv(8), embedding_dim=2)), other_eval)


def test_vec_normalize_beneath_the_wrapper_is_refused():
    with pytest.raises(ValueError, match="Put VecNormalize on top instead"):
        VecActionEmbedding(VecNormalize(maze_venv(4)), embedding_dim=2)
    VecActionEmbedding(VecNormalize(maze_venv(4), norm_obs=False), embedding_dim=2)  # rewards only: harmless


def test_vec_normalize_goes_on_top():
    env = VecNormalize(VecActionEmbedding(maze_venv(4), embedding_dim=2))
    model = A2C(PGRAPolicy, env, n_steps=4)
    model.learn(16)
    assert model.policy.action_representation is env.venv.action_representation


def test_shared_table_settings_must_agree():
    shared = ActionRepresentation(maze_venv(4).observation_space, n_actions=16, embedding_dim=3)
    env = VecActionEmbedding(maze_venv(4), action_representation=shared)
    assert env.embedding_dim == 3 and env.action_representation is shared
    with pytest.raises(ValueError, match="embedding_dim conflict"):
        VecActionEmbedding(maze_venv(4), embedding_dim=2, action_representation=shared)
    with pytest.raises(ValueError, match="initial_embeddings conflict"):
        VecActionEmbedding(maze_venv(4), initial_embeddings=np.zeros((16, 3)), action_representation=shared)


def test_an_evaluation_env_with_its_own_fresh_table_maps_a_models_predictions_through_its_table():
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4), embedding_dim=5), n_steps=2)
    model.policy.action_representation.fitted.fill_(True)  # as after training (an unfitted one warns: UnfittedTableWarning)
    eval_env = VecActionEmbedding(maze_venv(4), embedding_dim=5)  # its own fresh table, not the model's
    obs = eval_env.reset()
    embeddings, _ = model.predict(obs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        infos = eval_env.step(embeddings)[3]
        prior = VecActionEmbedding(maze_venv(4), initial_embeddings=np.zeros((16, 5), dtype=np.float32))
        prior.reset()
        prior_infos = prior.step(embeddings)[3]  # not bound to a model: the predicting model's table
        plain_infos = prior.step(np.asarray(embeddings))[3]  # plain embeddings: its own a-priori table, no warning
    expected = model.policy.action_representation.map_to_actions(np.asarray(embeddings)).tolist()
    assert [info["discrete_action"] for info in infos] == expected
    assert [info["discrete_action"] for info in prior_infos] == expected
    assert all(info["discrete_action"] == 0 for info in plain_infos)  # all its rows equal: the first


def test_warns_when_stepping_through_a_random_table_nobody_fitted_or_owns():
    lonely = VecActionEmbedding(maze_venv(4), embedding_dim=7)  # no policy of this layout exists
    lonely.reset()
    with pytest.warns(
        UnfittedTableWarning, match="never fitted and that no model holds or gave it.*sync_action_representation"
    ):
        lonely.step(np.zeros((2, 7), dtype=np.float32))  # plain embeddings: no policy named its table


class StartAtOneEnv(CounterEnv):
    """Discrete(4, start=1); reports the action it got, and ends its episodes on a NaN terminal observation if told."""

    def __init__(self, nan_terminal: bool = False):
        super().__init__(n_actions=4, length=2)
        self.action_space = spaces.Discrete(4, start=1)
        self.nan_terminal = nan_terminal

    def step(self, action):
        obs, reward, terminated, truncated, _ = super().step(action)
        if terminated and self.nan_terminal:
            obs = np.full(2, np.nan, dtype=np.float32)
        return obs, reward, terminated, truncated, {"received": int(action)}


def test_discrete_spaces_that_start_above_zero_get_their_own_ids():
    table = np.linspace(-1, 1, 8, dtype=np.float32).reshape(4, 2)
    env = VecActionEmbedding(DummyVecEnv([StartAtOneEnv]), initial_embeddings=table)
    env.reset()
    _, _, _, infos = env.step(table[[3]])  # the last row: table index 3, the env's action 4
    assert infos[0]["received"] == 4 and infos[0]["discrete_action"] == 4


def test_bad_batches_and_bad_observations_are_refused_with_the_cause(maze4_env):
    maze4_env.reset()
    with pytest.raises(ValueError, match=r"shape \(2, 2\), got \(2, 3\)"):
        maze4_env.step(np.zeros((2, 3), dtype=np.float32))
    env = VecActionEmbedding(DummyVecEnv([StartAtOneEnv] * 3), embedding_dim=2)
    env.reset()
    with pytest.raises(ValueError, match="transposed"):
        env.step(np.zeros((2, 3), dtype=np.float32))
    nan_env = VecActionEmbedding(DummyVecEnv([StartAtOneEnv, lambda: StartAtOneEnv(nan_terminal=True)]), embedding_dim=2)
    nan_env.action_representation.fitted.fill_(True)  # as after an initial phase: no warning about a random table
    nan_env.recording = True
    nan_env.reset()
    nan_env.step(np.zeros((2, 2), dtype=np.float32))
    with pytest.raises(ValueError, match=r"Sub-env\(s\) \[1\] returned NaN or inf observations"):
        nan_env.step(np.zeros((2, 2), dtype=np.float32))  # the terminal step: SB3 resets, the NaN is in terminal_observation


def test_a_non_finite_table_row_is_refused_before_it_maps(maze4_env):
    with th.no_grad():
        maze4_env.action_representation.raw_embeddings[5, 0] = float("nan")
    maze4_env.action_representation.invalidate_cache()
    with pytest.raises(ValueError, match=r"1 non-finite row\(s\) \(actions \[5\]\)"):
        maze4_env.embeddings_to_actions(np.zeros((2, 2), dtype=np.float32))


@pytest.mark.parametrize("vec_env_cls", [DummyVecEnv, SubprocVecEnv])
def test_the_env_moves_by_the_action_the_wrapper_reports_and_records(vec_env_cls):
    venv = make_vec_env("sb3_pgra:sb3_pgra/Maze4-v0", n_envs=2, seed=0, vec_env_cls=vec_env_cls,
                        env_kwargs=dict(noise_probability=0.0))  # fmt: skip
    table = action_displacements(4) / np.abs(action_displacements(4)).max()
    env = VecActionEmbedding(venv, initial_embeddings=table.astype(np.float32))
    env.recording = True
    obs = env.reset()
    rng = np.random.default_rng(0)
    full_moves = 0
    for _ in range(20):
        new_obs, _, dones, infos = env.step(rng.uniform(-1, 1, (2, 2)).astype(np.float32))
        for i, info in enumerate(infos):
            step = action_displacements(4)[info["discrete_action"]] * SUB_STEP
            moved = (info["terminal_observation"] if dones[i] else new_obs[i]) - obs[i]
            # Noise-free: the reported action's sub-steps, all of them or up to a wall or the border
            assert any(np.allclose(moved, k * step, atol=1e-5) for k in range(SUB_STEPS + 1)), (moved, step)
            full_moves += np.allclose(moved, SUB_STEPS * step, atol=1e-5) and np.abs(step).max() > 0
        obs = new_obs
    assert full_moves >= 10
    recorded = env.pop_recorded().transitions
    assert recorded.size == 40
    env.recording = False
    env.step(np.zeros((2, 2), dtype=np.float32))
    assert env.pop_recorded() is None  # nothing while recording is off
    env.close()


def test_the_wrappers_settings_reach_its_table_and_its_space():
    venv = maze_venv(4)
    default = VecActionEmbedding(venv)
    assert default.embedding_dim == 2 and float(default.action_space.high[0]) == 10.0  # the documented defaults
    env = VecActionEmbedding(venv, embedding_dim=3, g_net_arch=[16], temperature=1.0, metric="dot")
    table = env.action_representation
    assert (table.embedding_dim, table.g_net_arch, table.temperature, table.metric) == (3, (16,), 1.0, "dot")
    rebuilt = env.action_space.build_representation()  # what a policy loaded without this wrapper builds
    assert (rebuilt.g_net_arch, rebuilt.temperature, rebuilt.metric) == ((16,), 1.0, "dot")
    assert VecActionEmbedding(venv, initial_embeddings=np.zeros((16, 5))).embedding_dim == 5


@pytest.mark.parametrize("bound", [0.5, np.inf, np.nan])
def test_an_action_bound_inside_the_table_or_not_finite_is_refused(bound):
    with pytest.raises(ValueError, match="action_bound must be finite and >= 1"):
        VecActionEmbedding(maze_venv(4), action_bound=bound)


def test_a_shared_table_refuses_conflicting_settings():
    shared = VecActionEmbedding(maze_venv(4), embedding_dim=2).action_representation
    for conflict in (dict(g_net_arch=[16]), dict(temperature=1.0), dict(embedding_dim=3), dict(metric="dot")):
        with pytest.raises(ValueError, match=f"{next(iter(conflict))} conflict with the shared"):
            VecActionEmbedding(maze_venv(4), action_representation=shared, **conflict)
    # agreeing: each layout setting may repeat the shared table's own value
    VecActionEmbedding(
        maze_venv(4), action_representation=shared, embedding_dim=2, metric="euclidean", g_net_arch=[], temperature="learned"
    )
    with_inputs = ActionRepresentation(maze_venv(4).observation_space, 16, 2, g_inputs=[0, 1])
    VecActionEmbedding(maze_venv(4), action_representation=with_inputs, g_inputs=[0, 1])
    with pytest.raises(ValueError, match="g_inputs conflict with the shared"):
        VecActionEmbedding(maze_venv(4), action_representation=with_inputs, g_inputs=[0])


class ReusedBufferVecEnv(DummyVecEnv):
    """Returns the same observation array every step, overwritten in place (as some fast VecEnvs do)."""

    def reset(self):
        self.buffer = super().reset().copy()
        return self.buffer

    def step_wait(self):
        obs, rewards, dones, infos = super().step_wait()
        self.buffer[...] = obs
        return self.buffer, rewards, dones, infos


def test_recorded_observations_are_copies_even_of_a_reused_buffer():
    env = VecActionEmbedding(ReusedBufferVecEnv([lambda: CounterEnv(length=50)]), embedding_dim=2)
    env.recording = True
    env.reset()
    for _ in range(5):
        env.step(np.zeros((1, 2), dtype=np.float32))
    data = env.pop_recorded().transitions
    np.testing.assert_array_equal(data.observations[:, 1], [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(data.next_observations[:, 1], [1, 2, 3, 4, 5])


def test_an_unowned_table_warns_once_and_a_fitted_one_is_kept():
    env = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    env.reset()
    with pytest.warns(UserWarning, match="never fitted") as caught:
        for _ in range(3):
            env.step(np.zeros((2, 2), dtype=np.float32))
    assert len([w for w in caught if "never fitted" in str(w.message)]) == 1
    fitted = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    fitted.action_representation.fitted.fill_(True)  # e.g. a loaded wrapper's
    own = fitted.action_representation
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4), embedding_dim=2), n_steps=2)  # a live policy, same layout
    fitted.reset()
    fitted.step(np.zeros((2, 2), dtype=np.float32))
    assert fitted.action_representation is own and model.policy.action_representation is not own


def test_a_policy_of_another_layout_is_refused_by_name():
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(8), embedding_dim=2), n_steps=2)  # 256 actions
    env = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    embeddings, _ = model.predict(env.reset())
    with pytest.raises(ValueError, match="whose table has 256 rows of width 2, and this wrapper's env has 16 actions"):
        env.step(embeddings)


def test_a_new_wrapper_records_nothing_until_asked():
    env = VecActionEmbedding(maze_venv(4), embedding_dim=2)  # e.g. an evaluation env: no callback turns recording on
    env.reset()
    with pytest.warns(UserWarning, match="never fitted"):
        env.step(np.zeros((2, 2), dtype=np.float32))
    assert env.recording is False and env.pop_recorded() is None


def test_an_unwrapped_env_given_to_a_pgra_model_names_the_wrapper_and_the_fix():
    from sb3_contrib import MaskablePPO
    from stable_baselines3.common.evaluation import evaluate_policy

    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4), embedding_dim=2), n_steps=4)
    with pytest.raises(ValueError, match=r"acts on envs wrapped in VecActionEmbedding, e\.g\. VecActionEmbedding\(venv, "):
        model.set_env(maze_venv(4))
    with pytest.raises(ValueError, match=r"is a PG-RA model's embedding: step this env through VecActionEmbedding"):
        evaluate_policy(model, maze_venv(4, n_envs=1), n_eval_episodes=1)
    with pytest.raises(AssertionError, match="MaskablePPO needs Discrete actions: A2C, PPO and TRPO follow"):
        MaskablePPO("MlpPolicy", VecActionEmbedding(maze_venv(4), embedding_dim=2))
    mean, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=2)  # the README's evaluation line
    assert np.isfinite(mean)
    with pytest.raises(ValueError, match=r"Action 3\.5 is not in Discrete\(16\)\.$"):  # no embedding: no hint
        MazeEnv(n_actuators=4).step(3.5)


def test_training_on_an_unfitted_random_table_without_the_callback_warns_once():
    from sb3_pgra import ActionRepresentationCallback, UnfittedTableWarning

    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4), embedding_dim=2), n_steps=4)
    with pytest.warns(
        UnfittedTableWarning, match=r"callback=ActionRepresentationCallback\(\).*random-table baseline"
    ) as caught:
        model.learn(16)
    assert sum(issubclass(w.category, UnfittedTableWarning) for w in caught) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnfittedTableWarning)
        model.learn(16)  # warned once per wrapper
        for fitted in (
            A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4), embedding_dim=2), n_steps=4),
            A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4), initial_embeddings=action_displacements(4) / 2), n_steps=4),
        ):
            callback = (
                [ActionRepresentationCallback(initial_phase_steps=64, max_initial_epochs=1)]
                if fitted.policy.action_representation.random_table
                else []
            )
            fitted.learn(16, callback=callback)  # fitted by the callback, or a table the user gave: silent


def test_a_second_model_on_the_same_wrapper_shares_its_table_and_says_so():
    env = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    first = A2C(PGRAPolicy, env, n_steps=2, seed=0)
    with pytest.warns(UserWarning, match="takes a table another policy already holds"):
        second = A2C(PGRAPolicy, env, n_steps=2, seed=1)
    assert second.policy.action_representation is first.policy.action_representation


def test_a_model_bound_wrapper_keeps_its_table_for_another_models_predictions():
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4), embedding_dim=2), n_steps=2, seed=0)
    other = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4), embedding_dim=2), n_steps=2, seed=1)
    obs = model.get_env().reset()
    embeddings, _ = other.predict(obs)
    assert model.get_env().table_for(embeddings) is model.policy.action_representation  # bound: its own

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import CounterEnv, maze_venv
from gymnasium import spaces
from sb3_contrib import TRPO
from stable_baselines3 import A2C, DDPG, PPO, TD3
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_pgra import (
    ActionRepresentation,
    ActionRepresentationCallback,
    EmbeddingActorCriticPolicy,
    MultiInputPGRAPolicy,
    PGRAPolicy,
    PGRATD3Policy,
    UnfittedTableWarning,
    VecActionEmbedding,
    policies,
)
from sb3_pgra.policies import overall_mode


@pytest.mark.parametrize("algo", [A2C, PPO, TRPO])  # TRPO: sb3-contrib's, unchanged
def test_works_with_no_policy_kwargs_and_shares_one_table(algo, maze4_env):
    model = algo(PGRAPolicy, maze4_env, n_steps=8, **({} if algo is A2C else {"batch_size": 16}))
    assert PGRAPolicy is EmbeddingActorCriticPolicy
    assert model.policy.action_representation is maze4_env.action_representation
    table_before = model.policy.action_representation.action_embeddings().detach().clone()
    model.learn(64)
    # The RL loss never trains the table (no callback here): it is the supervised module's job.
    th.testing.assert_close(model.policy.action_representation.action_embeddings(), table_before)


def test_refuses_an_env_without_the_wrapper():
    with pytest.raises(TypeError, match=r"EmbeddingActorCriticPolicy acts in .* Wrap the env first: env = VecActionEmbedding"):
        A2C(PGRAPolicy, maze_venv(4))


def test_refuses_gsde_and_by_default_neither_squashes_the_mean_nor_fixes_the_std(maze4_env):
    with pytest.raises(ValueError, match="use_sde=True"):
        A2C(PGRAPolicy, maze4_env, use_sde=True)
    policy = A2C(PGRAPolicy, maze4_env).policy
    assert (policy.squash_mean, policy.learn_std) == (False, True)


def test_fixed_std_stays_fixed(maze4_env):
    model = A2C(PGRAPolicy, maze4_env, n_steps=8, policy_kwargs=dict(learn_std=False, log_std_init=0.25))
    model.learn(80)
    th.testing.assert_close(model.policy.log_std.detach(), th.full((2,), 0.25))


def test_squashed_mean_stays_inside_the_table(maze4_env):
    model = A2C(PGRAPolicy, maze4_env, policy_kwargs=dict(squash_mean=True))
    with th.no_grad():
        model.policy.action_net.bias.fill_(50.0)
    obs = th.as_tensor(np.random.default_rng(0).uniform(size=(10, 2)), dtype=th.float32)
    mean = model.policy.get_distribution(obs).distribution.mean
    assert mean.abs().max() <= 1.0


def build(algo, env, seed: int = 0):
    """``algo`` with a PG-RA policy on ``env``, non-default options and all, and the settings it needs here."""
    if algo in (A2C, PPO):
        kwargs = dict(n_steps=8) if algo is A2C else dict(n_steps=32, batch_size=32, n_epochs=2)
        return algo(PGRAPolicy, env, seed=seed, policy_kwargs=dict(squash_mean=True), **kwargs)
    noise = NormalActionNoise(np.zeros(2), np.full(2, 0.3))
    policy_kwargs = dict(net_arch=[32, 32], knn_k=3)
    return algo(PGRATD3Policy, env, seed=seed, learning_starts=16, action_noise=noise, policy_kwargs=policy_kwargs)


@pytest.mark.parametrize("algo", [A2C, PPO, DDPG, TD3])
def test_save_load_deploy_and_continue(algo, tmp_path):
    dpg = algo in (DDPG, TD3)
    wrap = dict(embedding_dim=2, action_bound=1.0) if dpg else dict(embedding_dim=2)  # DPG acts inside the box
    env = VecActionEmbedding(maze_venv(4), **wrap)
    model = build(algo, env)
    model.learn(320, callback=ActionRepresentationCallback(initial_phase_steps=2_000))
    observations = np.random.default_rng(0).uniform(size=(64, 2)).astype(np.float32)
    expected = model.policy.predict_discrete(observations)
    assert expected.shape == (64,) and expected.dtype.kind == "i"
    single = model.policy.predict_discrete(observations[0])
    assert np.ndim(single) == 0 and single == expected[0]  # one observation, one action id
    embeddings, _ = model.predict(observations[:2], deterministic=True)  # the env maps them the same way
    np.testing.assert_array_equal(env.embeddings_to_actions(embeddings), expected[:2])
    model.save(tmp_path / "model.zip")

    # Deploy without any training env: the same actions, the same options.
    loaded = algo.load(tmp_path / "model.zip")
    np.testing.assert_array_equal(loaded.policy.predict_discrete(observations), expected)
    assert loaded.policy.knn_k == 3 if dpg else loaded.policy.squash_mean
    model.policy.save(tmp_path / "policy.zip")
    policy_only = type(model.policy).load(tmp_path / "policy.zip")
    np.testing.assert_array_equal(policy_only.predict_discrete(observations), expected)

    # Continue on a fresh wrapper: the callback binds it to the loaded table, skips the initial
    # phase (the table is fitted) and keeps learning the table.
    fresh_env = VecActionEmbedding(maze_venv(4), **wrap)
    resumed = algo.load(tmp_path / "model.zip", env=fresh_env)
    table = resumed.policy.action_representation.action_embeddings().detach().clone()
    callback = ActionRepresentationCallback(initial_phase_steps=2_000, batch_size=32)
    resumed.learn(320, callback=callback, reset_num_timesteps=False)
    assert callback.initial_phase_stats == {}
    assert fresh_env.action_representation is resumed.policy.action_representation
    assert not th.allclose(resumed.policy.action_representation.action_embeddings(), table)
    assert resumed.num_timesteps >= 640


def test_dict_observations():
    class DictMaze(gym.ObservationWrapper):
        def __init__(self, env):
            super().__init__(env)
            self.observation_space = spaces.Dict({"position": env.observation_space, "flag": spaces.Discrete(2)})

        def observation(self, observation):
            return {"position": observation, "flag": int(observation[0] > 0.5)}

    venv = DummyVecEnv([lambda: DictMaze(gym.make("sb3_pgra/Maze4-v0"))] * 2)
    env = VecActionEmbedding(venv, embedding_dim=2)
    model = PPO(MultiInputPGRAPolicy, env, n_steps=16, batch_size=16)
    model.learn(64, callback=ActionRepresentationCallback(initial_phase_steps=500))
    obs = env.reset()
    assert model.policy.predict_discrete(obs).shape == (2,)


def test_under_vec_normalize_the_table_learns_from_raw_observations():
    env = VecNormalize(VecActionEmbedding(maze_venv(4), embedding_dim=2))
    model = A2C(PGRAPolicy, env, n_steps=8)
    callback = ActionRepresentationCallback(initial_phase_steps=1_000)
    model.learn(160, callback=callback)
    sample = callback.buffer.sample(256, np.random.default_rng(0))
    assert sample.observations.min() >= 0.0 and sample.observations.max() <= 1.0  # raw Maze positions


def test_options_survive_save_and_load_and_sampling_follows_deterministic(tmp_path):
    env = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    kwargs = dict(squash_mean=True, learn_std=False, log_std_init=1.0)
    model = A2C(PGRAPolicy, env, n_steps=8, seed=0, policy_kwargs=kwargs)
    model.learn(64)
    model.save(tmp_path / "model.zip")
    loaded = A2C.load(tmp_path / "model.zip")
    assert (loaded.policy.squash_mean, loaded.policy.learn_std) == (True, False)
    model.policy.save(tmp_path / "policy.zip")  # the policy alone keeps them too
    policy_only = PGRAPolicy.load(tmp_path / "policy.zip")
    assert (policy_only.squash_mean, policy_only.learn_std) == (True, False)
    assert not loaded.policy.log_std.requires_grad and th.allclose(loaded.policy.log_std, th.ones(2))
    observations = np.random.default_rng(0).uniform(size=(256, 2)).astype(np.float32)
    th.manual_seed(0)
    sampled = loaded.policy.predict_discrete(observations, deterministic=False)
    np.testing.assert_array_equal(loaded.policy.predict_discrete(observations), model.policy.predict_discrete(observations))
    # std e = 2.7 over a [-1, 1] table: samples land on other rows than the mean's, most of the time
    assert (sampled != loaded.policy.predict_discrete(observations)).mean() > 0.3


def test_the_policy_builds_outside_an_algorithm_with_positional_sb3_arguments(maze4_env):
    space = maze4_env.action_space
    policy = PGRAPolicy(maze4_env.observation_space, space, lambda _: 1e-3, [32])  # net_arch given by position
    assert policy.mlp_extractor.policy_net[0].out_features == 32
    assert policy.action_representation.n_actions == 16 and not policy.squash_mean


def test_a_new_policy_keeps_a_fitted_table_it_finds_on_the_wrapper(tmp_path):
    fitted = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    fitted.action_representation.fitted.fill_(True)  # as a saved-and-loaded wrapper's
    fitted.save(str(tmp_path / "wrapper.pkl"))
    env = VecActionEmbedding.load(str(tmp_path / "wrapper.pkl"), maze_venv(4))
    table = env.action_representation.action_embeddings().detach().clone()
    model = A2C(PGRAPolicy, env, n_steps=2, seed=123)  # not redrawn under the model's seed: it is fitted
    assert th.equal(model.policy.action_representation.action_embeddings(), table)


def test_the_std_learns_from_the_rl_loss():
    # requires_grad alone would not catch a log_std detached on its way into the distribution.
    model = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4), embedding_dim=2), n_steps=8, learning_rate=0.05, seed=0)
    before = model.policy.log_std.detach().clone()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnfittedTableWarning)  # the random table is beside the point here
        model.learn(64)
    assert not th.equal(model.policy.log_std.detach(), before)
    fixed = A2C(PGRAPolicy, VecActionEmbedding(maze_venv(4), embedding_dim=2), n_steps=8, seed=0,
                policy_kwargs=dict(learn_std=False))  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnfittedTableWarning)
        fixed.learn(64)
    assert th.equal(fixed.policy.log_std.detach(), th.zeros(2))


def one_dimensional_policy(mode_samples: int, mean: float, std: float) -> EmbeddingActorCriticPolicy:
    """A PG-RA policy over four rows at -1/3, 0, 1/3 and 1 whose Gaussian is ``N(mean, std²)`` in every state."""
    rows = np.array([[-1 / 3], [0.0], [1 / 3], [0.999]], dtype=np.float32)
    env = VecActionEmbedding(DummyVecEnv([lambda: CounterEnv(n_actions=4)]), embedding_dim=1, initial_embeddings=rows)
    policy = A2C(PGRAPolicy, env, seed=0, policy_kwargs=dict(mode_samples=mode_samples)).policy
    with th.no_grad():
        policy.action_net.weight.zero_()
        policy.action_net.bias.fill_(mean)
        policy.log_std.fill_(float(np.log(std)))
    return policy


def test_the_overall_mode_is_where_the_gaussians_mass_falls_not_the_means_nearest_row():
    # N(0.567, 1/3²): the mean's nearest row is 1/3 (action 2), whose cell (1/6, 2/3) holds 50% of the
    # mass; action 3's (2/3, inf) holds 38%. Masking action 2 splits its cell: action 3's (1/2, inf)
    # then holds 58%, action 1's (-1/6, 1/2) 41%: so the masked mode is action 3, not the nearest valid
    # row to action 2's (action 1).
    obs = np.zeros((3, 2), dtype=np.float32)
    mean_only, mode = one_dimensional_policy(0, 0.567, 1 / 3), one_dimensional_policy(2_000, 0.567, 1 / 3)
    np.testing.assert_array_equal(mean_only.predict_discrete(obs), [2, 2, 2])
    masks = np.array([True, True, False, True])
    np.testing.assert_array_equal(mean_only.predict_discrete(obs, action_masks=np.tile(masks, (3, 1))), [3, 3, 3])
    rng_state = th.get_rng_state()
    np.testing.assert_array_equal(mode.predict_discrete(obs), [2, 2, 2])
    np.testing.assert_array_equal(mode.predict_discrete(obs, action_masks=np.tile(masks, (3, 1))), [3, 3, 3])
    # N(0.1, 0.6²): the mean's nearest row is 0 (action 1), whose cell (-1/6, 1/6) holds 22% of the mass;
    # action 0's (-inf, -1/6) holds 33%, action 2's 28%, action 3's 17%.
    wide_mean, wide_mode = one_dimensional_policy(0, 0.1, 0.6), one_dimensional_policy(2_000, 0.1, 0.6)
    assert wide_mean.predict_discrete(obs[0]) == 1 and wide_mode.predict_discrete(obs[0]) == 0
    assert th.equal(th.get_rng_state(), rng_state)  # fixed draws of its own: the training's RNG is untouched
    # predict (the training wrapper's path) returns the mode's row, which the wrapper maps back to it
    embeddings, _ = wide_mode.predict(obs, deterministic=True)
    np.testing.assert_allclose(embeddings, np.full((3, 1), -1 / 3), rtol=1e-5)
    np.testing.assert_array_equal(wide_mode.predict_discrete(obs), wide_mode.predict_discrete(obs))
    # A value set on a loaded policy takes effect: one draw is that draw's nearest row, not the cached 2,000's mode
    wide_mode.mode_samples = 1
    draw = 0.1 + 0.6 * th.randn(1, generator=th.Generator().manual_seed(0)).item()
    nearest = int(np.argmin(np.abs(np.array([-1 / 3, 0.0, 1 / 3, 0.999]) - draw)))
    assert wide_mode.predict_discrete(obs[0]) == nearest


def test_mode_samples_is_checked_and_survives_save_and_load(tmp_path):
    env = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="mode_samples must be an int of at least 0"):
            A2C(PGRAPolicy, env, policy_kwargs=dict(mode_samples=bad))
    model = A2C(PGRAPolicy, env, seed=0, policy_kwargs=dict(mode_samples=32))
    model.save(tmp_path / "model.zip")
    assert A2C.load(tmp_path / "model.zip").policy.mode_samples == 32


def test_the_overall_mode_counts_each_states_draws_and_breaks_ties_to_the_smallest_id(monkeypatch):
    # Six rows at -1, -0.6, ..., 1 in 1-D; each draw, placed on a row (mean 0, std 1), maps to that row.
    positions = np.linspace(-1.0, 1.0, 6, dtype=np.float32)
    table = ActionRepresentation(spaces.Box(0, 1, (2,)), 6, 1, initial_embeddings=positions[:, None])
    rng = np.random.default_rng(0)
    for _ in range(100):
        ids = rng.integers(6, size=rng.integers(1, 40))
        draws = th.as_tensor(positions[ids][:, None])
        values, counts = np.unique(ids, return_counts=True)
        expected = values[counts == counts.max()].min()
        assert overall_mode(th.zeros(1, 1), th.ones(1), table, draws).item() == expected
    # A batch: each state's own Gaussian (here its mean moves the draws by one row's spacing per state)
    means = th.tensor([[0.0], [0.4], [-0.4]])
    draws = th.tensor([[-0.6], [-0.2], [-0.2], [0.6]])  # rows 1, 2, 2, 4 at mean 0
    np.testing.assert_array_equal(overall_mode(means, th.ones(1), table, draws).numpy(), [2, 3, 1])
    # Each state's own masks, also when the states are mapped a block at a time
    masks = np.ones((3, 6), dtype=bool)
    masks[1, 2:4], masks[2, 1:3] = False, False  # state 1: draws on rows 1, 4, 4, 5; state 2: rows 0, 0, 0, 3
    for queries, mask_bytes in ((64, 2**27), (4, 2**27), (64, 4 * 6)):  # one block; a block per state, by either cap
        monkeypatch.setattr(policies, "MODE_QUERIES", queries)
        monkeypatch.setattr(policies, "MODE_MASK_BYTES", mask_bytes)
        np.testing.assert_array_equal(overall_mode(means, th.ones(1), table, draws, masks).numpy(), [2, 4, 0])

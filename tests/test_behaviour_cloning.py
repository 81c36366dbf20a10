"""The warm start from logged behaviour: vanilla and PG-RA policies take the logged action, nothing else moves."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import maze_venv
from gymnasium import spaces
from stable_baselines3 import A2C, DDPG
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from sb3_pgra import ActionRepresentationCallback, BehaviourCloningCallback, PGRAPolicy, PGRATD3Policy, VecActionEmbedding
from sb3_pgra.transitions import Transitions, collect_random_transitions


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


class ChainEnv(gym.Env):
    """One-hot positions 0-5 from 0; action a moves to position a. The expert steps on: p -> p + 1."""

    def __init__(self):
        self.action_space = spaces.Discrete(6)
        self.observation_space = spaces.Box(0.0, 1.0, shape=(6,), dtype=np.float32)
        self.position, self.t = 0, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.position, self.t = 0, 0
        return np.eye(6, dtype=np.float32)[0], {}

    def step(self, action):
        self.position, self.t = int(action), self.t + 1
        return np.eye(6, dtype=np.float32)[self.position], 0.0, False, self.t >= 5, {}

    def expert_action(self) -> int:
        return (self.position + 1) % 6


def chain_log() -> Transitions:
    """The log saw position 0 only, where it stepped on to 1."""
    start = np.tile(np.eye(6, dtype=np.float32)[0], (64, 1))
    return Transitions(start, np.ones(64, dtype=np.int64), np.tile(np.eye(6, dtype=np.float32)[1], (64, 1)))


def chain_model(pgra: bool | str = False, action_bound: float = 1.0, **dpg_kwargs) -> A2C | DDPG:
    """
    :return: A2C on two chains, through a fixed random table of 2-D rows with ``pgra``; DDPG + PG-RA
        (DPG-RA) with ``pgra="dpg"``, training from its first step unless ``dpg_kwargs`` say otherwise
    """
    venv = make_vec_env(ChainEnv, n_envs=2, seed=0)
    if not pgra:
        return A2C("MlpPolicy", venv, n_steps=4, seed=0)
    rows = np.random.default_rng(1).uniform(-1, 1, (6, 2)).astype(np.float32)
    if pgra == "dpg":
        env = VecActionEmbedding(venv, initial_embeddings=rows, action_bound=action_bound)
        return DDPG(PGRATD3Policy, env, seed=0, **{"learning_starts": 0, "batch_size": 8, **dpg_kwargs})
    return A2C(PGRAPolicy, VecActionEmbedding(venv, initial_embeddings=rows), n_steps=4, seed=0)


def chain_path(model: A2C) -> list[int]:
    """:return: The positions the deterministic policy visits from a fresh episode, as deployed"""
    env, path = ChainEnv(), []
    obs, _ = env.reset()
    for _ in range(5):
        choose = getattr(model.policy, "predict_discrete", None)
        action = int(choose(obs)) if choose else int(model.predict(obs, deterministic=True)[0])
        obs = env.step(action)[0]
        path.append(env.position)
    return path


@pytest.mark.parametrize("pgra", [False, True, "dpg"])
def test_dagger_labels_the_states_the_policy_visits_and_the_log_never_had(pgra):
    paths, clonings = {}, {}
    for rounds in (0, 6):
        model = chain_model(pgra)
        expert = "expert_action" if rounds else None
        clonings[rounds] = BehaviourCloningCallback(
            chain_log(), epochs=100, learning_rate=3e-3, expert=expert, dagger_rounds=rounds, dagger_steps=12
        )
        model.learn(0, callback=clonings[rounds])
        paths[rounds] = chain_path(model)
        assert model.num_timesteps == 0  # DAgger's steps are not RL's
    assert paths[6] == [1, 2, 3, 4, 5]  # the expert's path, though the log saw its first step only
    assert paths[0] != [1, 2, 3, 4, 5] and paths[0][0] == 1  # the log's own state is cloned either way
    dagger = clonings[6]
    # each round's agreement is the policy's before that round's fit: it grows as the visited states do
    assert dagger.dagger_agreements[0] <= 0.5  # the log's state is 2 of the 6 visited in round 0
    assert dagger.dagger_agreements[-1] == 1.0
    assert dagger.stats["dagger_agreement"] == 1.0 and dagger.stats["dagger_env_steps"] == 6 * 12
    assert "dagger_agreement" not in clonings[0].stats


def test_dagger_restarts_the_episodes_for_rl_and_takes_a_callable_expert():
    model = chain_model()
    seen = []

    def expert(env):
        seen.append(np.array(env.get_attr("position")))
        return seen[-1] + 1

    cloning = BehaviourCloningCallback(chain_log(), epochs=5, expert=expert, dagger_rounds=2, dagger_steps=5)
    model.learn(0, callback=cloning)
    assert len(seen) == 2 * 3  # 5 steps over 2 envs: 3 a round, each labelling both envs
    np.testing.assert_array_equal(model._last_obs, np.tile(np.eye(6)[0], (2, 1)))  # RL starts from a reset
    assert cloning.stats["dagger_env_steps"] == 2 * 3 * 2


def test_daggers_steps_reach_no_buffer_and_a_vec_normalize_counts_them_as_any_step():
    venv = make_vec_env(ChainEnv, n_envs=2, seed=0)
    rows = np.random.default_rng(1).uniform(-1, 1, (6, 2)).astype(np.float32)
    embedding = VecActionEmbedding(venv, initial_embeddings=rows)
    env = VecNormalize(embedding)
    model = A2C(PGRAPolicy, env, n_steps=4, seed=0)
    pgra = ActionRepresentationCallback(initial_phase_steps=0)  # the a-priori rows, updated online
    cloning = BehaviourCloningCallback(chain_log(), epochs=5, expert="expert_action", dagger_rounds=3, dagger_steps=40)
    model.learn(8, callback=[pgra, cloning])  # one rollout of 4 steps on 2 envs
    assert len(pgra.buffer) == 8  # ĝ's buffer holds the rollout's tuples, none of DAgger's 120
    # learn()'s reset, each DAgger round's reset and 20 steps, RL's fresh reset and its 4 steps, 2 envs each
    assert env.obs_rms.count == pytest.approx(1e-4 + 2 * (1 + 3 * (1 + 20) + 1 + 4))


def test_dagger_refuses_bad_input():
    with pytest.raises(ValueError, match="DAgger needs an expert"):
        BehaviourCloningCallback(chain_log(), dagger_rounds=1)
    with pytest.raises(ValueError, match="dagger_rounds must be at least 0"):
        BehaviourCloningCallback(chain_log(), expert="expert_action", dagger_rounds=-1)
    model = chain_model()
    cloning = BehaviourCloningCallback(chain_log(), epochs=1, expert=lambda env: np.zeros(3), dagger_rounds=1)
    with pytest.raises(ValueError, match="The expert gave 3 actions for 2 envs"):
        model.learn(0, callback=cloning)


@pytest.mark.parametrize("pgra", [False, True])
def test_the_critic_warm_up_trains_the_value_head_alone_then_the_policy_too(pgra):
    model = chain_model(pgra)
    policy = model.policy
    actor = {name for name, param in policy.named_parameters() if param.requires_grad}
    not_actor = ("value_net", "mlp_extractor.value_net", "action_representation")  # the table: its own trainer's
    actor = {name for name in actor if not name.startswith(not_actor)}
    cloning = BehaviourCloningCallback(chain_log(), epochs=5, critic_warmup_steps=16)
    model.learn(0, callback=cloning)
    # between learn() calls the actor trains (saved, or trained on without the callback)
    assert actor and all(param.requires_grad for name, param in policy.named_parameters() if name in actor)
    cloned = {name: param.detach().clone() for name, param in policy.named_parameters()}
    value = {name for name in cloned if name.startswith(("value_net", "mlp_extractor.value_net"))}
    model.learn(16, callback=cloning, reset_num_timesteps=False)  # two updates, on rollouts within the warm-up
    moved = {name for name, param in policy.named_parameters() if not th.equal(param, cloned[name])}
    assert moved == value  # the value head alone
    model.learn(16, callback=cloning, reset_num_timesteps=False)  # past it
    moved = {name for name, param in policy.named_parameters() if not th.equal(param, cloned[name])}
    assert actor and actor <= moved
    assert all(param.requires_grad for name, param in policy.named_parameters() if name in actor)


def test_cloning_during_rl_goes_on_fitting_the_targets_between_updates_but_not_in_the_warm_up():
    def log_action_probability(**kwargs) -> tuple[float, float]:
        """:return: The chance of the log's action in the log's state after the warm start, and after 5 updates"""
        model = chain_model()
        cloning = BehaviourCloningCallback(chain_log(), epochs=1, learning_rate=3e-3, **kwargs)
        chances = []
        for steps in (0, 40):
            model.learn(steps, callback=cloning, reset_num_timesteps=False)
            with th.no_grad():
                chances.append(float(model.policy.get_distribution(th.eye(6)[:1]).distribution.probs[0, 1]))
        return chances[0], chances[1]

    warm, plain = log_action_probability()
    assert warm < 0.25 and plain < 0.25  # one minibatch of warm start barely moves it, nor does RL
    assert log_action_probability(cloning_during_rl=40)[1] > 0.9
    assert log_action_probability(cloning_during_rl=40, critic_warmup_steps=40) == (warm, warm)  # no cloning in it


def test_a_dpg_ra_actor_is_cloned_its_target_copied_and_its_critic_warms_up_alone_from_learning_starts():
    model = chain_model("dpg", learning_starts=6)
    policy = model.policy
    critic_before = [param.detach().clone() for param in policy.critic.parameters()]
    cloning = BehaviourCloningCallback(chain_log(), epochs=100, learning_rate=3e-3, critic_warmup_steps=8)
    model.learn(0, callback=cloning)
    assert chain_path(model)[0] == 1 and cloning.stats["agreement"] == 1.0  # the log's action, through the table
    assert all(th.equal(a, b) for a, b in zip(policy.actor.parameters(), policy.actor_target.parameters()))
    assert all(th.equal(a, b) for a, b in zip(critic_before, policy.critic.parameters()))  # RL's alone
    actor = [param.detach().clone() for param in policy.actor.parameters()]
    model.learn(6, callback=cloning, reset_num_timesteps=False)  # uniform actions, no update: learning_starts
    model.learn(8, callback=cloning, reset_num_timesteps=False)  # 4 updates within the warm-up that follows
    assert all(th.equal(a, b) for a, b in zip(actor, policy.actor.parameters()))
    assert not all(th.equal(a, b) for a, b in zip(critic_before, policy.critic.parameters()))
    model.learn(8, callback=cloning, reset_num_timesteps=False)  # past it
    assert not all(th.equal(a, b) for a, b in zip(actor, policy.actor.parameters()))


@pytest.mark.filterwarnings("ignore:EmbeddingTD3Policy rescales its tanh actor")  # a box of ±2 on purpose
def test_a_dpg_ra_clone_is_deployed_through_the_action_boxs_scale_and_the_critics_refinement():
    from sb3_pgra.behaviour_cloning import deterministic_actions

    for knn_k in (1, 3):
        model = chain_model("dpg", action_bound=2.0, policy_kwargs=dict(knn_k=knn_k))
        cloning = BehaviourCloningCallback(chain_log(), epochs=100, learning_rate=3e-3, expert="expert_action",
                                           dagger_rounds=6, dagger_steps=12)  # fmt: skip
        model.learn(0, callback=cloning)
        # what the agreement counts is what deployment does: through the box's scale and the critic's pick
        with th.no_grad():
            counted = deterministic_actions(model.policy, th.eye(6)).numpy()
        np.testing.assert_array_equal(counted, model.policy.predict_discrete(np.eye(6, dtype=np.float32)))
        if knn_k == 1:  # the actor's own choice: the expert's path (with k = 3 the untrained critic picks)
            assert chain_path(model) == [1, 2, 3, 4, 5] and cloning.stats["agreement"] == 1.0


@pytest.mark.filterwarnings("ignore:EmbeddingTD3Policy rescales its tanh actor")  # a box of ±2 on purpose
@pytest.mark.parametrize("pgra, action_bound", [(True, 1.0), ("dpg", 2.0)])
def test_fit_rows_separates_two_targets_whose_rows_coincide_which_the_regression_cannot(pgra, action_bound):
    # Rows 0 and 1 of the chain's table are one point: regressed onto it, the clone maps both
    # states to one action; fitted with the rows, it takes each state's own.
    log = Transitions(np.eye(6, dtype=np.float32)[[0, 1] * 64], np.tile([1, 0], 64), np.eye(6, dtype=np.float32)[[1, 0] * 64])
    for fit_rows in (False, True):
        model = chain_model(pgra, action_bound=action_bound)
        table = model.policy.action_representation
        with th.no_grad():
            table.raw_embeddings[1] = table.raw_embeddings[0]
            before = table.action_embeddings().clone()
        cloning = BehaviourCloningCallback(log, epochs=300, learning_rate=3e-3, fit_rows=fit_rows)
        model.learn(0, callback=cloning)
        moved = float((table.action_embeddings().detach() - before).abs().max())
        chosen = model.policy.predict_discrete(np.eye(6, dtype=np.float32)[:2])  # deployed, through the rows as they are now
        if not fit_rows:
            assert cloning.stats["agreement"] <= 0.5 and chosen[0] == chosen[1] and moved == 0.0
            continue
        assert cloning.stats["agreement"] == 1.0 and moved > 0.0
        np.testing.assert_array_equal(chosen, [1, 0])
        if pgra is True:  # A2C's mean is not squashed here: the penalty keeps it where the rows are
            with th.no_grad():
                assert float(model.policy.get_distribution(th.eye(6)[:2]).mode().abs().max()) < 1.25  # 9.7 without it


@pytest.mark.parametrize("metric", ["euclidean", "dot"])
def test_fit_rows_loss_is_the_cross_entropy_over_the_mappings_scores_plus_the_penalty_outside_the_box(metric):
    from sb3_pgra.behaviour_cloning import PolicyCloner

    table = chain_model(True).policy.action_representation
    table.metric = metric
    rows, targets = table.action_embeddings().detach(), th.tensor([3, 0, 5])
    points = th.tensor([[0.2, -0.4], [1.5, 0.0], [-0.3, -2.0]])
    scores = -(th.cdist(points, rows) ** 2) if metric == "euclidean" else points @ rows.T
    penalty = (0.5**2 + 1.0**2) / 3  # 1.5 and -2.0 lie 0.5 and 1.0 outside [-1, 1]
    loss = PolicyCloner._row_cross_entropy(table, points, rows, targets)
    th.testing.assert_close(loss, th.nn.functional.cross_entropy(scores, targets) + penalty)


def test_fit_rows_gives_rows_added_during_rl_their_own_optimiser_state():
    from sb3_pgra.behaviour_cloning import PolicyCloner

    model = chain_model(True)
    table = model.policy.action_representation
    cloner = PolicyCloner(model.policy, th.eye(6)[:2], th.tensor([1, 0]), batch_size=2, fit_rows=True)
    cloner.step(2)
    table.add_actions(2)  # a catalogue that grew between two rollouts
    cloner.step(2)
    assert cloner.optimizer.state[table.raw_embeddings]["exp_avg"].shape == (8, 2)


def test_fit_rows_is_refused_for_a_policy_without_a_table():
    with pytest.raises(ValueError, match=r"fit_rows fits a PG-RA table's rows, and .* has none"):
        chain_model().learn(0, callback=BehaviourCloningCallback(chain_log(), fit_rows=True))

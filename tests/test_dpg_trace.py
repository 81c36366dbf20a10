"""The DPG-RA trace: what the actor deploys on a pool of logged contexts, and how its critic ranks the items."""

import numpy as np
import pandas as pd
import pytest
import torch as th
from scipy.stats import spearmanr
from stable_baselines3 import A2C, DDPG
from stable_baselines3.common.vec_env import DummyVecEnv

from benchmarks.dpg_trace import CriticTrace, played, rank_correlation, trace
from benchmarks.network_bandit import context_pool
from benchmarks.references import evaluate_policy_returns
from sb3_pgra import NGramRecommenderEnv, PGRATD3Policy, VecActionEmbedding
from sb3_pgra.envs import BoostResponse, build_click_model

ROWS = np.array([[0.5, 0.0], [-0.5, 0.2], [0.1, 0.8], [0.0, -0.6]], dtype=np.float32)


def tiny_recommender() -> NGramRecommenderEnv:
    """Four items, logged as a-b and c-d, a 1-D observation (the last item's feature)."""
    log = pd.DataFrame({"session": [0, 0, 1, 1, 2, 2], "item": list("abcdab"), "t": [0, 1] * 3})
    features = {"a": [0.0], "b": [1.0], "c": [10.0], "d": [11.0]}
    model = build_click_model(log, order_col="t", n=2, min_clicks=0, features=features)
    return NGramRecommenderEnv(model, response=BoostResponse(3.0, 0.1), reward="followed")


def linear_model(actor_row: int, critic_weights: np.ndarray) -> DDPG:
    """
    :return: DDPG + PG-RA on the tiny recommender through ``ROWS``, in a box of half-width 2, with no
        hidden layer: its actor deploys ``ROWS[actor_row]`` in every context (its tanh output is
        that row over 2), its critic is ``critic_weights · a`` plus a term of the observation alone
    """
    env = VecActionEmbedding(DummyVecEnv([tiny_recommender]), initial_embeddings=ROWS, action_bound=2.0)
    model = DDPG(PGRATD3Policy, env, policy_kwargs={"net_arch": {"pi": [], "qf": []}}, seed=0)
    with th.no_grad():
        linear = model.policy.actor.mu[0]
        linear.weight.zero_()
        linear.bias.copy_(th.atanh(th.as_tensor(ROWS[actor_row] / 2)))
        q = model.policy.critic.q_networks[0][0]  # its input: the observation, then the action
        q.weight[0, -2:] = th.as_tensor(critic_weights)
    return model


def test_rank_correlation_is_spearmans_per_row():
    first, second = th.randn(2, 5, 30, generator=th.Generator().manual_seed(0))
    second[:, :20] = second[:, :20].round()  # ties, as a boost's floor makes them
    expected = [spearmanr(a, b).statistic for a, b in zip(first.numpy(), second.numpy())]
    np.testing.assert_allclose(rank_correlation(first, second), expected, rtol=1e-5)
    np.testing.assert_allclose(rank_correlation(first, -first), -np.ones(5), rtol=1e-6)
    assert np.isnan(rank_correlation(first[:1], th.zeros(1, 30))).all()  # nothing to rank


def test_the_trace_reads_the_deployed_item_and_the_critics_ranking_off_the_pool():
    weights = np.array([1.0, 2.0], dtype=np.float32)  # the critic values the rows as 0.5, -0.1, 1.7, -1.2
    model = linear_model(actor_row=0, critic_weights=weights)
    pool = context_pool(tiny_recommender(), 40, seed=0)
    traced = trace(model.policy, pool, critic_contexts=10)
    # every context gets item 0
    assert traced["top"] == 1.0 and traced["distinct"] == 1 / 40
    assert traced["deployed"] == pytest.approx(float(pool.values[:, 0].mean()))
    assert traced["acceptance"] == pytest.approx(float(pool.acceptance[:, 0].mean()))
    assert traced["best"] == pytest.approx(float((pool.values.argmax(1) == 0).float().mean()))
    # the critic's ranking is the same in every context: item 2, 0, 1, 3
    spearman = [spearmanr(ROWS @ weights, values).statistic for values in pool.values[:10].numpy()]
    assert traced["critic rank"] == pytest.approx(float(np.nanmean(spearman)), abs=1e-6)
    assert traced["critic's best"] == pytest.approx(float(pool.values[:10, 2].mean()))
    # the critic reads a row over the box's half-width, as the actor's output is: (1.7 - 0.5) / 2
    assert traced["gap"] == pytest.approx(0.6, abs=1e-5)  # the observation's term cancels
    assert traced["saturated"] == 0.0


def test_the_played_episodes_are_the_evaluations_own_read_in_the_contexts_the_policy_visits():
    weights = np.array([1.0, 2.0], dtype=np.float32)
    model = linear_model(actor_row=2, critic_weights=weights)
    visited = {}

    def constant(env):  # what the linear actor deploys everywhere
        visited.setdefault(tuple(env.context), env.acceptance_probabilities())
        return 2

    expected = evaluate_policy_returns(tiny_recommender(), constant, seed=3, episodes=5)
    traced = played(model.policy, tiny_recommender(), seed=3, episodes=5, critic_contexts=2)
    assert traced["played return"] == expected["return"] and traced["played followed"] == expected["followed"]
    assert len(visited) > 2 and traced["played contexts"] == pytest.approx(len(visited) / (expected["length"] * 5))
    assert traced["played best"] == pytest.approx(np.mean([chances.max() for chances in visited.values()]))
    first_two = list(visited.values())[:2]  # the critic's fields: the first 2 contexts visited
    spearman = [spearmanr(ROWS @ weights, chances).statistic for chances in first_two]
    assert traced["played critic rank"] == pytest.approx(float(np.nanmean(spearman)), abs=1e-6)
    assert traced["played critic's best"] == pytest.approx(float(np.mean([chances[2] for chances in first_two])))


def test_the_callback_traces_after_the_warm_start_and_every_interval_and_refuses_a_softmax(tmp_path):
    model = linear_model(actor_row=2, critic_weights=np.zeros(2, dtype=np.float32))
    model.learning_starts = 1_000  # no update: the linear actor stays where it was put
    pool = context_pool(tiny_recommender(), 20, seed=0)
    probe = CriticTrace(pool, every=8, csv_path=tmp_path / "trace.csv", recommender=tiny_recommender(), played_episodes=2)
    model.learn(20, callback=probe)
    traces = pd.read_csv(tmp_path / "trace.csv")
    assert traces["timesteps"].tolist() == [0, 8, 16] and (traces["top"] == 1.0).all()
    alone = played(model.policy, tiny_recommender(), seed=0, episodes=2, critic_contexts=64)["played return"]
    assert (traces["played return"] == alone).all()  # the same episodes each time, the same actor
    vanilla = A2C("MlpPolicy", DummyVecEnv([tiny_recommender]), n_steps=4)
    with pytest.raises(TypeError, match="CriticTrace traces a DPG-RA policy"):
        vanilla.learn(4, callback=CriticTrace(probe.pool, every=4, csv_path=tmp_path / "softmax.csv"))


def test_the_trace_draws_no_random_number_so_the_run_it_watches_is_the_one_without_it(tmp_path):
    pool = context_pool(tiny_recommender(), 20, seed=0)
    actors = []
    for probes in ([], [CriticTrace(pool, 16, tmp_path / "trace.csv", recommender=tiny_recommender(), played_episodes=2)]):
        env = VecActionEmbedding(DummyVecEnv([tiny_recommender]), initial_embeddings=ROWS, action_bound=1.0)
        model = DDPG(PGRATD3Policy, env, learning_starts=8, batch_size=8, seed=0)
        model.learn(64, callback=probes)
        actors.append(th.nn.utils.parameters_to_vector(model.policy.actor.parameters()))
    assert len(pd.read_csv(tmp_path / "trace.csv")) == 5  # at 0, 16, 32, 48 and 64 steps
    assert th.equal(actors[0], actors[1])

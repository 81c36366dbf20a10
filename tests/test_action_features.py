"""Rows computed from per-action features, rows = tanh(h(features)): actions never taken get meaningful rows."""

import copy as copy_module
import pickle

import numpy as np
import pytest
import torch as th
from conftest import random_obs_space
from stable_baselines3 import A2C
from stable_baselines3.common.env_util import make_vec_env

from sb3_pgra import ActionRepresentation, ActionRepresentationCallback, MazeEnv, PGRAPolicy, VecActionEmbedding, structure_r2
from sb3_pgra.envs.maze import actuator_subsets
from sb3_pgra.trainer import RepresentationTrainer
from sb3_pgra.transitions import collect_random_transitions


def maze(n_actuators: int, active: int | None = None, seed: int = 0):
    kwargs = dict(n_actuators=n_actuators, active_actuators=active, noise_probability=0.0)
    return make_vec_env(MazeEnv, n_envs=4, seed=seed, env_kwargs=kwargs)


def test_rows_are_the_feature_network_of_the_features():
    features = np.random.default_rng(0).normal(size=(30, 5)).astype(np.float32)
    rep = ActionRepresentation(random_obs_space(2), 30, 3, action_features=features, feature_net_arch=(16,))
    assert rep.raw_embeddings is None and rep.table_parameters() == list(rep.row_encoder.parameters())
    rows = rep.action_embeddings()
    th.testing.assert_close(rows, rep.row_encoder(th.as_tensor(features)))
    th.testing.assert_close(rep.rows(th.tensor([4, 2])), rows[[4, 2]])
    assert rep.map_to_actions(rows[[7, 11]].detach()).tolist() == [7, 11]
    # The mapping's cache follows h's weights: a step of any optimiser on h moves the rows.
    optimizer = th.optim.SGD(rep.row_encoder.parameters(), lr=0.5)
    (rep.action_embeddings() * th.randn(30, 3)).sum().backward()
    optimizer.step()
    moved = rep.action_embeddings().detach()
    assert not th.allclose(moved, rows.detach())
    queries = th.rand(50, 3) * 2 - 1
    th.testing.assert_close(rep.map_to_actions(queries), th.cdist(queries, moved).argmin(dim=1))


def test_a_feature_module_pickles_whole():
    rep = ActionRepresentation(random_obs_space(2), 5, 2, action_features=np.eye(5), feature_net_arch=(4,))
    for copy in (pickle.loads(pickle.dumps(rep)), copy_module.deepcopy(rep)):
        assert copy.raw_embeddings is None and copy.row_encoder is not None
        th.testing.assert_close(copy.action_embeddings(), rep.action_embeddings())


def test_sampled_loss_and_its_optimisers_with_features():
    rng = np.random.default_rng(0)
    features = rng.normal(size=(40, 4)).astype(np.float32)
    rep = ActionRepresentation(random_obs_space(2), 40, 2, action_features=features)
    trainer = RepresentationTrainer(rep, 1e-2, 16, 5, rng)
    assert [type(opt).__name__ for opt in trainer.optimizers] == ["Adam"]  # h's gradient is dense: no SparseAdam
    obs = rng.uniform(-1, 1, (16, 2)).astype(np.float32)
    actions = rng.integers(40, size=16)
    before = [p.detach().clone() for p in rep.row_encoder.parameters()]
    trainer.step(th.as_tensor(obs), th.as_tensor(actions), th.as_tensor(obs + 0.1))
    assert any(not th.equal(a, b) for a, b in zip(before, rep.row_encoder.parameters()))


def test_feature_settings_are_checked():
    space = random_obs_space(2)
    with pytest.raises(ValueError, match=r"action_features must have shape \(6, k\)"):
        ActionRepresentation(space, 6, 2, action_features=np.zeros((5, 3)))
    with pytest.raises(ValueError, match="NaN or inf"):
        ActionRepresentation(space, 2, 2, action_features=np.array([[0.0], [np.nan]]))
    with pytest.raises(ValueError, match="not both"):
        ActionRepresentation(space, 2, 2, action_features=np.zeros((2, 1)), initial_embeddings=np.zeros((2, 2)))
    rep = ActionRepresentation(space, 2, 2, action_features=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="pass the new actions' features"):
        rep.add_actions(1)
    with pytest.raises(ValueError, match=r"shape \(1, 3\)"):
        rep.add_actions(1, features=np.zeros((1, 4)))
    with pytest.raises(ValueError, match="no action_features"):
        ActionRepresentation(space, 2, 2).add_actions(1, features=np.zeros((1, 3)))


def test_held_out_actions_get_rows_near_their_structural_peers():
    """Fitted without a quarter of the actions: from their actuator bits h places them by effect; a free table cannot."""
    venv = maze(6)
    rng = np.random.default_rng(0)
    held = rng.choice(64, 16, replace=False)
    seen = np.setdiff1d(np.arange(64), held)
    data = collect_random_transitions(venv, 50 * 64, rng, actions=seen)
    truth = MazeEnv(6).action_displacements
    r2 = {}
    for name, kwargs in (("free", {}), ("features", {"action_features": actuator_subsets(6)})):
        th.manual_seed(0)
        rep = ActionRepresentation(venv.observation_space, 64, 2, **kwargs)
        trainer = RepresentationTrainer(rep, 1e-2, 512, None, np.random.default_rng(0))
        rep.transition_encoder.fit_input_normalization(*trainer.to_tensors(data)[::2])
        trainer.fit_until_plateau(data, 100, 2e-3, 3)
        table = rep.action_embeddings().detach().numpy()
        r2[name] = (structure_r2(table[seen], truth[seen]), structure_r2(table[held], truth[held]))
    # Measured: free 0.85 / 0.02, features 0.91 / 0.71 (seen / held out).
    assert r2["free"][0] > 0.7 and r2["features"][0] > 0.7
    assert r2["features"][1] > 0.5 > 0.2 > r2["free"][1]


def test_a_model_with_feature_rows_saves_loads_and_gains_actions(tmp_path):
    bits = actuator_subsets(12).astype(np.float32)  # the 12-actuator Maze's actions by their bits, in spread order
    env = VecActionEmbedding(maze(12, 3), embedding_dim=2, action_features=bits[:8], feature_net_arch=(8,))
    model = A2C(PGRAPolicy, env, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps=1000, freeze=True)
    model.learn(200, callback=callback)
    rep = model.policy.action_representation
    with pytest.raises(ValueError, match="need no fitting phase"):
        callback.add_actions(maze(12, 4), n_steps=100, features=bits[8:16])
    with pytest.raises(ValueError, match="not rows"):
        callback.add_actions(maze(12, 4), rows=np.zeros((8, 2), dtype=np.float32), features=bits[8:16])
    assert rep.n_actions == 8
    stats = callback.add_actions(maze(12, 4), features=bits[8:16])
    assert stats == {"actions": 8.0, "transitions": 0.0} and rep.n_actions == 16
    th.testing.assert_close(rep.action_features, th.as_tensor(bits[:16]))
    model.save(tmp_path / "model.zip")
    loaded = A2C.load(tmp_path / "model.zip", env=VecActionEmbedding(maze(12, 4), embedding_dim=2))
    loaded_rep = loaded.policy.action_representation
    th.testing.assert_close(loaded_rep.action_features, rep.action_features)  # restored from the weights
    th.testing.assert_close(loaded_rep.action_embeddings(), rep.action_embeddings())
    obs = np.array([[0.25, 0.1], [0.7, 0.6]], dtype=np.float32)
    np.testing.assert_array_equal(loaded.policy.predict_discrete(obs), model.policy.predict_discrete(obs))


def test_the_automatic_initial_phase_of_feature_rows_does_not_grow_with_the_action_set():
    venv = maze(10)  # 1,024 actions: a free table's "auto" would take 51,200 random steps
    env = VecActionEmbedding(venv, embedding_dim=2, action_features="actuator_bits")  # the env attribute that holds them
    model = A2C(PGRAPolicy, env, seed=0)
    callback = ActionRepresentationCallback(max_initial_epochs=1)
    model.learn(8, callback=callback)
    assert callback.initial_phase_stats["random_steps"] == 20_000
    np.testing.assert_array_equal(model.policy.action_representation.action_features.numpy(), actuator_subsets(10))


def test_features_named_by_an_env_attribute_that_does_not_exist_get_a_clear_error():
    with pytest.raises(ValueError, match="action_features='bits' names no attribute of the env"):
        VecActionEmbedding(maze(4), embedding_dim=2, action_features="bits")


def test_rows_from_features_without_a_graph_are_computed_in_chunks_and_equal_the_whole(monkeypatch):
    rep = ActionRepresentation(random_obs_space(2), 1000, 3, action_features=actuator_subsets(10)[:1000])
    whole = rep.action_embeddings().detach()
    monkeypatch.setattr("sb3_pgra.action_representation.ROW_CHUNK", 64)
    calls = []
    rep.row_encoder.register_forward_hook(lambda module, args, out: calls.append(len(args[0])))
    with th.no_grad():
        chunked = rep.action_embeddings()
    assert calls == [64] * 15 + [40]  # h never saw more than a chunk
    th.testing.assert_close(chunked, whole, rtol=0, atol=1e-6)
    assert rep.action_embeddings().requires_grad  # with autograd on: one differentiable pass

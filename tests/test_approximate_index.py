"""The approximate mapping: an inverted-file index proposes rows, the current table chooses among them."""

import sys

import numpy as np
import pytest
import torch as th
from conftest import maze_venv
from gymnasium import spaces
from stable_baselines3 import A2C

from sb3_pgra import ActionRepresentation, ActionRepresentationCallback, ApproximateIndex, PGRAPolicy, VecActionEmbedding
from sb3_pgra.approximate_index import default_lists, default_probes


def table(n_actions: int = 20_000, dim: int = 8, metric: str = "euclidean", seed: int = 0) -> ActionRepresentation:
    th.manual_seed(seed)
    return ActionRepresentation(spaces.Box(0, 1, (2,)), n_actions, dim, metric)


def near_rows(rep: ActionRepresentation, batch: int, seed: int = 1, noise: float = 0.05) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = rep.action_embeddings().detach().numpy()
    return (rows[rng.integers(len(rows), size=batch)] + rng.normal(0, noise, (batch, rows.shape[1]))).astype(np.float32)


def box_points(batch: int, dim: int, seed: int = 2) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (batch, dim)).astype(np.float32)


# k-means cells are Euclidean: the largest dot product is not always in the cell nearest the query.
@pytest.mark.parametrize(("metric", "recall"), [("euclidean", 0.99), ("dot", 0.95)])
def test_near_a_row_it_finds_the_exact_row(metric, recall):
    rep = table(metric=metric)
    queries = near_rows(rep, 500)
    exact = rep.map_to_actions(queries).numpy()
    approximate = rep.map_to_actions(queries, index=ApproximateIndex(n_probe=8)).numpy()
    assert (approximate == exact).mean() >= recall


def test_more_probes_find_more_exact_rows_and_every_probe_finds_them_all():
    rep = table()
    queries = box_points(500, 8)
    exact = rep.map_to_actions(queries).numpy()
    recall = [(rep.map_to_actions(queries, index=ApproximateIndex(n_probe=p)).numpy() == exact).mean() for p in (1, 8)]
    everything = ApproximateIndex(n_probe=default_lists(rep.n_actions), candidates=64)  # every cell, 64 by the codes
    assert recall[0] < recall[1] < 1.0
    np.testing.assert_array_equal(rep.map_to_actions(queries, index=everything).numpy(), exact)


def test_a_miss_is_still_a_near_row():
    rep = table()
    queries = box_points(500, 8)
    rows = rep.action_embeddings().detach().numpy()
    found = rep.map_to_actions(queries, index=ApproximateIndex(n_probe=4)).numpy()
    distances = ((queries[:, None, :] - rows[None]) ** 2).sum(axis=2)
    nearer = (distances < distances[np.arange(len(queries)), found][:, None]).sum(axis=1)  # rows nearer than the one found
    assert np.median(nearer) == 0 and nearer.max() < 0.01 * rep.n_actions  # misses land among the nearest 1% of rows


def test_masks_and_retired_actions_are_honoured():
    rep = table()
    queries = near_rows(rep, 64)
    rng = np.random.default_rng(3)
    masks = rng.random((64, rep.n_actions)) < 0.3
    index = ApproximateIndex()
    found = rep.map_to_actions(queries, masks, index).numpy()
    assert masks[np.arange(64), found].all()
    # The valid action nearest each query is usually among the candidates: mostly the exact masked row.
    assert (found == rep.map_to_actions(queries, masks).numpy()).mean() >= 0.9
    # One valid action per row, never among the candidates: the exact search's fallback takes it.
    only = np.zeros_like(masks)
    only[np.arange(64), rng.integers(rep.n_actions, size=64)] = True
    np.testing.assert_array_equal(rep.map_to_actions(queries, only, index).numpy(), only.argmax(axis=1))
    with pytest.raises(ValueError, match="Every action is masked"):
        rep.map_to_actions(queries[:2], np.zeros((2, rep.n_actions), dtype=bool), index)
    nearest = rep.map_to_actions(queries, index=index)
    rep.retire_actions(nearest)
    again = rep.map_to_actions(queries, index=index).numpy()
    assert not rep.retired[again].any()
    np.testing.assert_array_equal(again, rep.map_to_actions(queries).numpy())


def test_the_same_table_gives_the_same_index_whatever_the_threads():
    rep = table()
    queries = box_points(300, 8)
    one = rep.map_to_actions(queries, index=ApproximateIndex(n_probe=2, threads=1)).numpy()
    two = rep.map_to_actions(queries, index=ApproximateIndex(n_probe=2, threads=2)).numpy()
    np.testing.assert_array_equal(one, two)
    other_seed = rep.map_to_actions(queries, index=ApproximateIndex(n_probe=2, seed=1)).numpy()
    assert (other_seed != one).any()  # the seed is what fixes the cells


def test_a_stale_index_ranks_its_candidates_by_the_current_rows_and_rebuilds_on_schedule():
    rep = table(n_actions=5_000)
    index = ApproximateIndex(n_probe=1, rebuild_every=2)
    query = np.full((1, 8), 0.9, dtype=np.float32)
    first = rep.map_to_actions(query, index=index)
    assert index.builds == 1 and index.changes_since_build(rep) == 0
    far = int(rep.map_to_actions(-query))  # a row in the opposite corner, in another cell
    with th.no_grad():
        rep.raw_embeddings[far] = 5.0  # now the nearest row to the query, by far
    assert int(rep.map_to_actions(query)) == far
    # The index still files the moved row under its old cell: the query's cell proposes the old ones,
    # the current rows rank them, and the one that moved away wins only from the cell it left.
    stale = rep.map_to_actions(query, index=index)
    assert index.builds == 1 and index.changes_since_build(rep) == 1 and int(stale) == int(first)
    with th.no_grad():
        rep.raw_embeddings[0] += 0.0  # a second change: the schedule's
    assert int(rep.map_to_actions(query, index=index)) == far and index.builds == 2
    rep.add_actions(10)
    rep.map_to_actions(query, index=index)
    assert index.builds == 3  # a new size is always rebuilt
    never = ApproximateIndex(rebuild_every=None)
    rep.map_to_actions(query, index=never)
    with th.no_grad():
        rep.raw_embeddings[1] += 0.5
    rep.map_to_actions(query, index=never)
    assert never.builds == 1


@pytest.mark.parametrize("bad", [{"n_probe": 0}, {"candidates": 2.5}, {"rebuild_every": 0}, {"n_lists": -1}])
def test_bad_settings_are_refused(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        ApproximateIndex(**bad)


def test_more_lists_than_rows_is_refused():
    with pytest.raises(ValueError, match="n_lists=4096 exceeds"):
        table(n_actions=1000).map_to_actions(box_points(2, 8), index=ApproximateIndex(n_lists=4096))


def test_a_missing_faiss_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "faiss", None)
    with pytest.raises(ImportError, match=r'pip install "sb3-pgra\[ann\]"'):
        VecActionEmbedding(maze_venv(4), mapping="approximate")


def test_the_wrapper_checks_its_mapping_settings():
    with pytest.raises(ValueError, match='mapping must be "exact" or "approximate"'):
        VecActionEmbedding(maze_venv(4), mapping="faiss")
    with pytest.raises(ValueError, match='pass mapping="approximate"'):
        VecActionEmbedding(maze_venv(4), mapping_kwargs={"n_probe": 4})


@pytest.mark.filterwarnings("ignore::sb3_pgra.UnfittedTableWarning")  # a random table is enough here
def test_a_saved_wrapper_keeps_its_settings_and_rebuilds_the_same_index(tmp_path):
    wrapper = VecActionEmbedding(maze_venv(8, n_envs=4), embedding_dim=2, mapping="approximate",
                                 mapping_kwargs={"n_probe": 1, "n_lists": 4})  # fmt: skip
    queries = box_points(4, 2)
    before = wrapper.embeddings_to_actions(queries)
    wrapper.save(str(tmp_path / "wrapper.pkl"))
    loaded = VecActionEmbedding.load(str(tmp_path / "wrapper.pkl"), maze_venv(8, n_envs=4))
    assert loaded.mapping == "approximate" and loaded.approximate_index.n_probe == 1
    assert loaded.approximate_index._index is None  # not pickled
    np.testing.assert_array_equal(loaded.embeddings_to_actions(queries), before)


def test_a2c_trains_through_the_approximate_mapping_and_a_frozen_table_is_indexed_once():
    env = VecActionEmbedding(maze_venv(4, n_envs=4), embedding_dim=2, mapping="approximate",
                             mapping_kwargs={"n_lists": 2, "n_probe": 1})  # fmt: skip
    callback = ActionRepresentationCallback(initial_phase_steps=2_000, freeze=True, seed=0)
    model = A2C(PGRAPolicy, env, n_steps=8, seed=0)
    model.learn(2_000, callback=callback)
    index = env.approximate_index
    assert index.builds == 1 and index.changes_since_build(env.action_representation) == 0
    # Every step mapped through the index: its actions are the near-exact ones of the same embeddings.
    queries = box_points(256, 2)
    exact = env.action_representation.map_to_actions(queries).numpy()
    assert (env.embeddings_to_actions(queries) == exact).mean() >= 0.9


@pytest.mark.filterwarnings("ignore::sb3_pgra.UnfittedTableWarning")  # a random table is enough here
def test_the_deployed_policy_maps_through_the_index_it_is_given(monkeypatch):
    env = VecActionEmbedding(maze_venv(12, n_envs=2), embedding_dim=2, mapping="approximate",
                             mapping_kwargs={"n_lists": 64, "n_probe": 1})  # fmt: skip
    policy = A2C(PGRAPolicy, env, seed=0).policy
    embeddings = box_points(256, 2)
    monkeypatch.setattr(policy, "predict", lambda observation, deterministic: (embeddings, None))
    observations = np.zeros((256, 2), dtype=np.float32)
    through_index = policy.predict_discrete(observations, index=env.approximate_index)
    exact = policy.predict_discrete(observations)
    np.testing.assert_array_equal(through_index, env.embeddings_to_actions(embeddings))  # the map it trained through
    np.testing.assert_array_equal(exact, env.action_representation.map_to_actions(embeddings).numpy())
    assert (through_index != exact).any()  # one cell of 64 searched: the two maps differ here


@pytest.mark.parametrize(("dim", "kind"), [(2, "IndexIVFFlat"), (16, "IndexIVFPQFastScan")])
def test_rows_of_few_coordinates_are_stored_whole_and_both_layouts_find_the_rows(dim, kind):
    # 16 levels per coordinate cannot tell near rows apart in 2-D: codes there returned far rows
    rep = table(n_actions=50_000, dim=dim)
    queries = near_rows(rep, 300, noise=0.01)
    index = ApproximateIndex()
    found = rep.map_to_actions(queries, index=index).numpy()
    assert type(index._index).__name__ == kind
    assert (found == rep.map_to_actions(queries).numpy()).mean() >= 0.97


@pytest.mark.parametrize(("dim", "probes"), [(2, 4), (16, 32)])
def test_the_cells_searched_follow_the_rows_width_unless_set(dim, probes):
    rep = table(5_000, dim)
    index = ApproximateIndex()
    rep.map_to_actions(box_points(4, dim), index=index)
    assert index._index.nprobe == probes == default_probes(dim)
    chosen = ApproximateIndex(n_probe=3)
    rep.map_to_actions(box_points(4, dim), index=chosen)
    assert chosen._index.nprobe == 3

import pickle

import numpy as np
import pytest
import torch as th
from conftest import random_obs_space
from gymnasium import spaces

from sb3_pgra import ActionRepresentation, observation_view, row_search, score_matrix
from sb3_pgra.trainer import minimize, representation_optimizers


def brute_force_nearest(embeddings: np.ndarray, table: np.ndarray, metric: str) -> np.ndarray:
    emb, tab = embeddings.astype(np.float64), table.astype(np.float64)
    if metric == "dot":
        return np.argmax(emb @ tab.T, axis=1)
    distances = ((emb[:, None, :] - tab[None, :, :]) ** 2).sum(axis=2)
    return np.argmin(distances, axis=1)  # first minimum: lowest id on ties


def use_chunks(monkeypatch, chunk: int) -> None:
    """Score ``chunk`` actions at a time whatever the batch, to exercise the chunked path."""
    monkeypatch.setattr(row_search, "_MAPPING_CHUNK", chunk)
    monkeypatch.setattr(row_search, "_SCRATCH_SCORES", 0)


def test_chunks_shrink_as_the_batch_grows():
    assert row_search.mapping_chunk(16) == 2**18 and row_search.mapping_chunk(1) == 2**22
    assert row_search.mapping_chunk(10_000) == row_search._MAPPING_CHUNK  # bounded scratch, never below the floor


@pytest.mark.parametrize("metric", ["euclidean", "dot"])
@pytest.mark.parametrize("chunk", [None, 7])
def test_mapping_matches_brute_force(metric, chunk, monkeypatch):
    if chunk is not None:  # exercise the chunked path (used for very large action sets)
        use_chunks(monkeypatch, chunk)
    th.manual_seed(0)
    rep = ActionRepresentation(random_obs_space(), n_actions=300, embedding_dim=3, metric=metric)
    embeddings = np.random.default_rng(0).normal(scale=1.5, size=(500, 3)).astype(np.float32)
    table = rep.action_embeddings().detach().numpy()
    np.testing.assert_array_equal(rep.map_to_actions(embeddings).numpy(), brute_force_nearest(embeddings, table, metric))


@pytest.mark.parametrize("metric", ["euclidean", "dot"])
@pytest.mark.parametrize("chunk", [None, 7])
def test_k_nearest_actions_match_brute_force(metric, chunk, monkeypatch):
    if chunk is not None:
        use_chunks(monkeypatch, chunk)
    th.manual_seed(1)
    rep = ActionRepresentation(random_obs_space(), n_actions=300, embedding_dim=3, metric=metric)
    embeddings = np.random.default_rng(1).normal(scale=1.5, size=(200, 3)).astype(np.float32)
    table = rep.action_embeddings().detach().numpy().astype(np.float64)
    emb = embeddings.astype(np.float64)
    scores = emb @ table.T if metric == "dot" else -((emb[:, None, :] - table[None, :, :]) ** 2).sum(axis=2)
    expected = np.argsort(-scores, axis=1, kind="stable")[:, :10]
    found = rep.nearest_actions(embeddings, 10).numpy()
    np.testing.assert_array_equal(found[:, 0], rep.map_to_actions(embeddings).numpy())
    # Same neighbours, best first (compared by score: float32 vs float64 may swap near-equal ones).
    np.testing.assert_allclose(np.take_along_axis(scores, found, 1), np.take_along_axis(scores, expected, 1), atol=1e-5)
    assert all(len(set(row)) == 10 for row in found)
    with pytest.raises(ValueError, match="k must be between 1"):
        rep.nearest_actions(embeddings, 301)


@pytest.mark.parametrize("chunk", [None, 2])
def test_ties_go_to_lowest_action_id(chunk, monkeypatch):
    if chunk is not None:
        use_chunks(monkeypatch, chunk)
    table = np.array([[0.5, 0.5], [0.1, 0.1], [0.1, 0.1], [-0.5, 0.0], [0.1, 0.1]], dtype=np.float32)
    rep = ActionRepresentation(random_obs_space(), 5, 2, initial_embeddings=table)
    stored = rep.action_embeddings().detach().numpy()
    assert np.allclose(stored[1], stored[2]) and np.array_equal(stored[1], stored[4])
    ids = rep.map_to_actions(np.array([[0.1, 0.1], [0.12, 0.09], [0.5, 0.5]], dtype=np.float32))
    assert ids.tolist() == [1, 1, 0]


def test_initial_embeddings_are_kept_and_bounded():
    table = np.random.default_rng(1).uniform(-0.9, 0.9, size=(10, 4)).astype(np.float32)
    rep = ActionRepresentation(random_obs_space(), 10, 4, initial_embeddings=table)
    np.testing.assert_allclose(rep.action_embeddings().detach().numpy(), table, atol=1e-5)
    rep.raw_embeddings.data.mul_(100.0)
    assert rep.action_embeddings().abs().max() <= 1.0


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(n_actions=10, embedding_dim=0), "embedding_dim"),
        (dict(n_actions=10, embedding_dim=2, metric="cosine"), "metric"),
        (dict(n_actions=10, embedding_dim=2, initial_embeddings=np.zeros((9, 2))), r"shape \(n_actions, embedding_dim\)"),
        (dict(n_actions=10, embedding_dim=2, initial_embeddings=np.full((10, 2), 2.0)), r"\[-1, 1\]"),
        (dict(n_actions=10, embedding_dim=2, initial_embeddings=np.full((10, 2), np.nan)), "NaN"),
        (dict(n_actions=10, embedding_dim=2, temperature=0.0), "temperature must be a positive number"),
        (dict(n_actions=10, embedding_dim=2, temperature="auto"), "or 'learned', got 'auto'"),
    ],
)
def test_bad_construction_names_the_problem(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ActionRepresentation(random_obs_space(), **kwargs)


def test_nan_embeddings_raise_a_clear_error():
    rep = ActionRepresentation(random_obs_space(), 10, 2)
    with pytest.raises(ValueError, match=r"NaN or inf embeddings in row\(s\) \[1\]"):
        rep.map_to_actions(np.array([[0.0, 0.0], [np.nan, 0.0]], dtype=np.float32))
    with pytest.raises(ValueError, match=r"shape \(batch, 2\)"):
        rep.map_to_actions(np.zeros((3, 5), dtype=np.float32))


def test_mapping_follows_table_updates():
    rep = ActionRepresentation(random_obs_space(), 4, 2, initial_embeddings=np.eye(4, 2, dtype=np.float32) * 0.5)
    query = np.array([[0.5, 0.0]], dtype=np.float32)
    assert rep.map_to_actions(query).item() == 0
    with th.no_grad():
        rep.raw_embeddings[3] = th.atanh(th.tensor([0.5, 0.0]))
        rep.raw_embeddings[0] = th.atanh(th.tensor([-0.5, 0.0]))
    assert rep.map_to_actions(query).item() == 3  # the cached table was refreshed


def toy_problem(
    n_actions: int, size: int = 2048, temperature: float | str = "learned"
) -> tuple[ActionRepresentation, tuple[th.Tensor, ...], np.random.Generator]:
    """Action a moves a 2-D state by a fixed random vector; the module must recover a from (s, s')."""
    th.manual_seed(0)
    rng = np.random.default_rng(0)
    moves = rng.normal(size=(n_actions, 2)).astype(np.float32)
    obs = rng.uniform(-1, 1, size=(size, 2)).astype(np.float32)
    actions = rng.integers(n_actions, size=size)
    tensors = th.as_tensor(obs), th.as_tensor(actions), th.as_tensor(obs + 0.2 * moves[actions])
    rep = ActionRepresentation(spaces.Box(-2, 2, shape=(2,), dtype=np.float32), n_actions, 2, temperature=temperature)
    rep.transition_encoder.fit_input_normalization(tensors[0], tensors[2])
    return rep, tensors, rng


def test_supervised_loss_learns_which_action_caused_the_transition():
    rep, tensors, _ = toy_problem(8)
    optimizer = th.optim.Adam(rep.parameters(), lr=1e-2)
    first_loss, first_accuracy = rep.loss(*tensors), rep.accuracy(*tensors)
    for _ in range(400):
        loss = rep.loss(*tensors)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert first_loss.item() > np.log(8) - 0.3 and first_accuracy < 0.5
    assert rep.accuracy(*tensors) > 0.9
    # P̂ is a softmax over negative squared distances divided by τ: the logits agree with that definition.
    logits = rep.action_logits(tensors[0][:5], tensors[2][:5])
    g = rep.transition_encoder.encode(tensors[0][:5], tensors[2][:5])
    neg_dist = -(th.cdist(g, rep.action_embeddings()) ** 2) / rep.current_temperature()
    th.testing.assert_close(th.log_softmax(logits, 1), th.log_softmax(neg_dist, 1), atol=1e-4, rtol=1e-4)


def test_sampled_softmax_is_the_full_one_over_all_actions_and_learns_from_few():
    rep, tensors, rng = toy_problem(64)
    full = rep.loss(*tensors)
    every_action = rep.loss(*tensors, negatives=th.arange(64))  # the taken one is masked out
    th.testing.assert_close(every_action, full)
    optimizers = representation_optimizers(rep, 1e-2, sampled=True)
    for _ in range(600):
        minimize(optimizers, rep.loss(*tensors, negatives=th.as_tensor(rng.choice(64, 8, replace=False))))
    assert rep.loss(*tensors).item() < full.item() - 1.0 and rep.accuracy(*tensors) > 0.5


def test_a_sampled_step_moves_only_the_rows_it_scored():
    rep, tensors, _ = toy_problem(64)
    head = tuple(part[:4] for part in tensors)
    rep.loss(*head, negatives=th.tensor([3, 5])).backward()
    assert rep.raw_embeddings.grad.is_sparse
    rep.raw_embeddings.grad = None
    optimizers = representation_optimizers(rep, 1e-2, sampled=True)
    minimize(optimizers, rep.loss(*head, negatives=th.tensor([3, 5])))
    before = rep.raw_embeddings.detach().clone()
    # A second step scores other rows: lazy Adam leaves 3 and 5 alone (dense Adam's momentum would not).
    others = th.as_tensor(sorted(set(range(64)) - set(head[1].tolist()) - {3, 5})[:2])
    minimize(optimizers, rep.loss(*head, negatives=others))
    moved = th.nonzero((rep.raw_embeddings.detach() != before).any(dim=1)).flatten()
    assert set(moved.tolist()) == set(head[1].tolist()) | set(others.tolist())


def test_writes_through_data_need_invalidate_cache():
    rep = ActionRepresentation(random_obs_space(), 2, 1, initial_embeddings=np.array([[0.5], [-0.5]], dtype=np.float32))
    query = np.array([[0.4]], dtype=np.float32)
    assert rep.map_to_actions(query).item() == 0
    rep.raw_embeddings.data.neg_()  # bypasses autograd's version counter
    rep.invalidate_cache()
    assert rep.map_to_actions(query).item() == 1


def test_temperature_divides_the_logits_and_a_learned_one_is_trained_and_saved():
    th.manual_seed(0)
    rep, tensors, _ = toy_problem(64, temperature=1.0)
    hot = ActionRepresentation(rep.observation_space, 64, rep.embedding_dim, temperature=4.0)
    hot.load_state_dict(rep.state_dict())
    th.testing.assert_close(hot.action_logits(tensors[0], tensors[2]), rep.action_logits(tensors[0], tensors[2]) / 4.0)
    negatives = th.arange(10)
    sampled = [module.loss(*tensors, negatives=negatives) for module in (rep, hot)]
    assert not th.isclose(*sampled)  # the sampled softmax is scaled too
    learned = ActionRepresentation(rep.observation_space, 64, rep.embedding_dim)  # the default
    assert (
        learned.temperature == "learned" and learned.current_temperature() == 1.0 and "log_temperature" in learned.state_dict()
    )
    assert "log_temperature" not in rep.state_dict()  # a fixed τ is a setting, not state
    optimizers = representation_optimizers(learned, 1e-2, sampled=True)  # the scalar goes with ĝ's Adam
    for _ in range(200):
        minimize(optimizers, learned.loss(*tensors, negatives=negatives))
    assert learned.current_temperature() < 0.9  # separable toy data asks for a sharper softmax


def test_the_mappings_scratch_is_neither_pickled_nor_needed_in_an_old_pickle():
    import pickle

    representation = ActionRepresentation(spaces.Box(0, 1, (2,)), 5000, 4)
    before = len(pickle.dumps(representation))
    representation.map_to_actions(np.zeros((16, 4), dtype=np.float32))  # fills a 16 MiB scratch buffer
    assert len(pickle.dumps(representation)) < before + 10_000
    expected = representation.map_to_actions(np.ones((3, 4)))
    del representation.__dict__["_scratch"]  # as pickled before it existed
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(representation)).map_to_actions(np.ones((3, 4))), expected)


def test_a_fused_optimisers_step_reaches_the_mapping_once_the_cache_is_invalidated():
    # Adam(fused=True) writes the table without bumping its version counter, the mapping cache's key:
    # whoever steps such an optimiser calls invalidate_cache(), as the trainer does after each of its steps.
    representation = ActionRepresentation(spaces.Box(0, 1, (2,)), 8, 2)
    embeddings = th.as_tensor(representation.action_embeddings().detach()[:1] * 0.99)
    assert representation.map_to_actions(embeddings).item() == 0
    optimizer = th.optim.Adam([representation.raw_embeddings], lr=5.0, fused=True)
    (representation.raw_embeddings[0] - 3.0).pow(2).sum().backward()  # row 0 moves far away
    optimizer.step()
    assert representation.map_to_actions(embeddings).item() == 0  # the stale cache, as documented
    representation.invalidate_cache()
    assert representation.map_to_actions(embeddings).item() != 0


def test_the_trainer_invalidates_the_mapping_cache_after_its_steps():
    from sb3_pgra.trainer import RepresentationTrainer

    representation = ActionRepresentation(spaces.Box(0, 1, (2,)), 8, 2)
    trainer = RepresentationTrainer(representation, 1e-3, 4, None, np.random.default_rng(0))
    representation.map_to_actions(np.zeros((1, 2)))
    assert representation._score_cache.version is not None
    trainer.step(th.rand(4, 2), th.arange(4), th.rand(4, 2))
    assert representation._score_cache.version is None


def test_an_rl_step_that_leaves_the_table_alone_keeps_the_mapping_cache():
    representation = ActionRepresentation(spaces.Box(0, 1, (2,)), 8, 2)
    representation.map_to_actions(np.zeros((1, 2)))
    cached = representation._score_cache.matrix
    other = th.nn.Parameter(th.zeros(3))
    optimizer = th.optim.Adam([other, representation.raw_embeddings], lr=0.1, fused=True)  # as a policy's optimiser
    other.sum().backward()
    optimizer.step()
    representation.map_to_actions(np.zeros((1, 2)))
    assert representation._score_cache.matrix is cached  # not rebuilt: the table had no gradient


# --- behaviours the mutation run found untested (benchmarks/RESULTS-archive.md, "Mutation testing, continued") ---------------
def test_a_fixed_temperature_divides_dot_product_logits():
    rep = ActionRepresentation(random_obs_space(3), 8, 2, metric="dot", temperature=2.0)
    obs, next_obs = th.rand(5, 3), th.rand(5, 3)
    expected = rep.transition_encoder.encode(obs, next_obs) @ rep.action_embeddings().T / 2.0
    th.testing.assert_close(rep.action_logits(obs, next_obs), expected)
    assert rep.logit_scale() == 0.5 and rep.current_temperature() == 2.0


def test_encoder_inputs_are_standardised_and_deep_encoders_keep_every_layer():
    rep = ActionRepresentation(random_obs_space(3), 6, 2, g_net_arch=(16, 8))
    linears = [layer for layer in rep.transition_encoder if isinstance(layer, th.nn.Linear)]
    assert [(layer.in_features, layer.out_features) for layer in linears] == [(6, 16), (16, 8), (8, 2)]
    obs = th.rand(400, 3) + 5.0  # far from zero mean and unit scale
    next_obs = obs + 0.1 * th.randn(400, 3)
    rep.transition_encoder.fit_input_normalization(obs, next_obs)
    inputs = rep.transition_encoder.inputs(obs, next_obs)
    th.testing.assert_close(inputs.mean(dim=0), th.zeros(6), atol=1e-4, rtol=0)
    th.testing.assert_close(inputs.std(dim=0), th.ones(6), atol=1e-4, rtol=0)
    assert rep.transition_encoder.encode(obs, next_obs).shape == (400, 2)
    before_tanh = rep.transition_encoder[:-1]  # a slice is its layers, as a plain Sequential's
    th.testing.assert_close(th.tanh(before_tanh(inputs)), rep.transition_encoder.encode(obs, next_obs))


def test_table_initialisation_stays_in_its_bounds():
    raw = ActionRepresentation(random_obs_space(2), 500, 4).raw_embeddings
    assert raw.min() >= -1.0 and raw.max() <= 1.0 and raw.min() < -0.9 and raw.max() > 0.9  # U(-1, 1), pre-tanh
    table = np.array([[-1.0, 1.0], [0.5, 0.0]], dtype=np.float32)
    rep = ActionRepresentation(random_obs_space(2), 2, 2, initial_embeddings=table)
    assert th.isfinite(rep.raw_embeddings).all()  # ±1 clipped before atanh
    th.testing.assert_close(rep.action_embeddings(), th.tensor([[-0.999, 0.999], [0.5, 0.0]]), atol=1e-6, rtol=0)


def test_masked_chunked_mapping_grows_its_scratch_for_larger_batches(monkeypatch):
    use_chunks(monkeypatch, 7)
    rng = np.random.default_rng(0)
    rep = ActionRepresentation(random_obs_space(2), 300, 3)
    table = rep.action_embeddings().detach().numpy()
    for batch in (1, 5, 500):  # a larger batch after a smaller one needs a larger buffer
        queries = rng.uniform(-1, 1, (batch, 3)).astype(np.float32)
        masks = rng.random((batch, 300)) < 0.3
        masks[:, 299] = True  # in the last, narrower chunk
        distances = ((queries[:, None, :] - table[None]) ** 2).sum(axis=2)
        np.testing.assert_array_equal(rep.map_to_actions(queries, masks).numpy(), np.where(masks, distances, np.inf).argmin(1))
        np.testing.assert_array_equal(rep.map_to_actions(queries).numpy(), distances.argmin(axis=1))


def test_pickling_drops_the_holder_and_the_cache_and_old_pickles_map():
    import pickle

    rep = ActionRepresentation(random_obs_space(2), 10, 2)
    rep.held_by_policy = True
    rep.map_to_actions(np.zeros((1, 2)))  # fills the cache
    copy = pickle.loads(pickle.dumps(rep))
    assert not copy.held_by_policy and copy._score_cache.matrix is None and "_score_cache" not in rep.__getstate__()
    state = rep.__getstate__()
    del state["_scratch"], state["held_by_policy"]  # as pickled before they existed,
    state.update(_owner_ref=None, owned_since=3)  # when a weak reference named the owner,
    state.update(_cache_version=None, _cached_matrix=None, observation_view=None)  # and the cache had no class
    old = ActionRepresentation.__new__(ActionRepresentation)
    old.__setstate__(state)
    assert old.map_to_actions(rep.action_embeddings()[[3]].detach()).tolist() == [3]
    assert not old.held_by_policy and not hasattr(old, "_owner_ref") and not hasattr(old, "owned_since")


def test_a_pickle_from_before_feature_rows_and_retired_actions_loads_with_their_defaults():
    import pickle

    rep = ActionRepresentation(random_obs_space(2), 10, 2)
    state = pickle.loads(pickle.dumps(rep)).__dict__
    for name in ("row_encoder", "feature_net_arch"):
        del state[name]
    state["_buffers"] = {k: v for k, v in state["_buffers"].items() if k not in ("action_features", "retired")}
    old = ActionRepresentation.__new__(ActionRepresentation)
    old.__setstate__(state)
    assert old.row_encoder is None and old.feature_net_arch == (64,) and old.action_features is None
    assert old.retired.dtype == th.bool and old.retired.tolist() == [False] * 10
    old.retire_actions([3])
    assert old.map_to_actions(rep.action_embeddings()[[3]].detach()).tolist() != [3]


def test_images_are_scaled_to_the_unit_interval_when_flattened():
    space = spaces.Box(0, 255, (1, 4, 4), dtype=np.uint8)
    flat = observation_view.flatten_observation(th.full((2, 1, 4, 4), 255, dtype=th.uint8), space)
    assert flat.shape == (2, 16) and bool((flat == 1.0).all())


def test_g_inputs_name_the_parts_g_reads_by_key_or_column():
    space = spaces.Dict({"pos": spaces.Box(-1, 1, (2,)), "echo": spaces.Discrete(3)})  # sorted: echo, pos
    np.testing.assert_array_equal(observation_view.observation_columns(space, ["pos"]), [3, 4])
    np.testing.assert_array_equal(observation_view.observation_columns(space, ["pos", "echo"]), [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(observation_view.observation_columns(spaces.Box(-1, 1, (4,)), [3, 1, 1]), [1, 3])
    for bad, error, message in [
        (["speed"], ValueError, "not keys of the observation space"),
        ([5], ValueError, r"must lie in 0..4"),
        (["pos", 1], TypeError, "not a mix"),
        ([], ValueError, "names no part"),
    ]:
        with pytest.raises(error, match=message):
            observation_view.observation_columns(space, bad)
    with pytest.raises(ValueError, match="are Dict keys"):
        observation_view.observation_columns(spaces.Box(-1, 1, (4,)), ["pos"])

    rep = ActionRepresentation(space, n_actions=3, embedding_dim=2, g_inputs=["pos"])
    assert rep.transition_encoder[0].in_features == 4  # [s, s' - s] of the two "pos" columns
    obs = {"pos": th.rand(5, 2), "echo": th.tensor([0, 1, 2, 0, 1])}
    next_obs = {"pos": th.rand(5, 2), "echo": th.tensor([2, 2, 0, 1, 0])}
    other_echo = {"pos": next_obs["pos"], "echo": th.tensor([0, 0, 0, 0, 0])}
    th.testing.assert_close(rep.transition_encoder.encode(obs, next_obs), rep.transition_encoder.encode(obs, other_echo))
    # Keys left out are never flattened (an id's one-hot costs nothing): ĝ runs without them.
    only_pos = rep.transition_encoder.encode({"pos": obs["pos"]}, {"pos": next_obs["pos"]})
    th.testing.assert_close(only_pos, rep.transition_encoder.encode(obs, next_obs))
    by_column = ActionRepresentation(space, n_actions=3, embedding_dim=2, g_inputs=[3, 4])  # the same part, by index
    assert by_column.transition_encoder[0].in_features == 4
    full = ActionRepresentation(space, n_actions=3, embedding_dim=2)
    assert full.transition_encoder[0].in_features == 10
    assert not th.allclose(full.transition_encoder.encode(obs, next_obs), full.transition_encoder.encode(obs, other_echo))
    restored = pickle.loads(pickle.dumps(rep))
    assert restored.g_inputs == ("pos",)
    th.testing.assert_close(restored.transition_encoder.encode(obs, next_obs), rep.transition_encoder.encode(obs, next_obs))


def test_a_pickle_from_before_g_had_its_module_loads_into_it_with_its_inputs_and_mode():
    import pickle

    space = spaces.Dict({"pos": spaces.Box(-1, 1, (2,)), "echo": spaces.Discrete(3)})
    rep = ActionRepresentation(space, 10, 2, g_inputs=["pos"])
    rep.transition_encoder.input_std.fill_(2.0)
    rep.eval()
    state = pickle.loads(pickle.dumps(rep)).__dict__
    encoder = state["_modules"]["transition_encoder"]  # as pickled then: the layers, and the buffers on the table
    state["_modules"]["transition_encoder"] = th.nn.Sequential(*encoder).train(False)
    state["_buffers"].update(input_mean=encoder.input_mean, input_std=encoder.input_std)
    old = ActionRepresentation.__new__(ActionRepresentation)
    old.__setstate__(state)
    obs = {"pos": th.rand(4, 2), "echo": th.tensor([0, 1, 2, 0])}
    next_obs = {"pos": th.rand(4, 2), "echo": th.tensor([2, 2, 1, 0])}
    th.testing.assert_close(old.transition_encoder.encode(obs, next_obs), rep.transition_encoder.encode(obs, next_obs))
    assert not old.transition_encoder.training and old.transition_encoder.view.width == 2  # "pos" only
    assert set(old._buffers) == {"action_features", "fitted", "retired"}


@pytest.mark.parametrize("metric", ["euclidean", "dot"])
@pytest.mark.parametrize("rows_from", ["free", "features"])
def test_the_mapping_matrix_is_filled_a_block_of_rows_at_a_time_and_equals_the_whole(monkeypatch, metric, rows_from):
    features = np.random.default_rng(0).normal(size=(1000, 5)) if rows_from == "features" else None
    rep = ActionRepresentation(random_obs_space(2), 1000, 3, metric, action_features=features)
    whole = rep.score_matrix(rep.action_embeddings().detach())
    monkeypatch.setattr("sb3_pgra.action_representation.ROW_CHUNK", 64)
    blocks = []
    monkeypatch.setattr("sb3_pgra.score_matrix.write_scores", lambda block, *args, write=score_matrix.write_scores: (
        blocks.append(len(block)), write(block, *args)))  # fmt: skip
    rep.invalidate_cache()
    th.testing.assert_close(rep._mapping_matrix()[:, :1000], whole, rtol=0, atol=0)
    assert blocks == [64] * 15 + [40]
    if rows_from == "free":  # a bad row in two blocks: both named, none mapped to
        with th.no_grad():
            rep.raw_embeddings[[5, 70], 0] = float("nan")
        rep.invalidate_cache()
        with pytest.raises(ValueError, match=r"2 non-finite row\(s\) \(actions \[5, 70\]\)"):
            rep.map_to_actions(th.zeros(1, 3))

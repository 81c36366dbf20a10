"""The mapping's compiled first pass: each block's best score, against torch, and the mapping through it."""

import subprocess
import warnings
from importlib import resources

import numpy as np
import pytest
import torch as th
from conftest import random_obs_space

from sb3_pgra import ActionRepresentation, compiled_mapping, row_search

needs_compiler = pytest.mark.skipif(compiled_mapping.compiler() is None, reason="no C++ compiler to build the kernel")


def torch_block_maxima(
    matrix: th.Tensor, query: th.Tensor, block: int, n_actions: int, valid: th.Tensor | None = None
) -> th.Tensor:
    scores = query.double() @ matrix[:, :n_actions].double()
    if valid is not None:
        scores.masked_fill_(valid[:, :n_actions].logical_not(), -th.inf)
    return th.stack([scores[:, start : start + block].amax(dim=1) for start in range(0, n_actions, block)], dim=1)


@needs_compiler
@pytest.mark.parametrize("rows", [2, 3, 17, 33])
@pytest.mark.parametrize("batch", [8, 15, 16, 17, 40])
@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("masks", [None, "per row", "one row for all"])
# Blocks of 4 (shorter than one AVX2 tile of 8 actions), 12 (a tile and a tail) and 256 (the mapping's);
# the table's last block whole, or 5 actions long.
@pytest.mark.parametrize("block", [4, 12, 256])
@pytest.mark.parametrize("short_block", [0, 5])
def test_block_maxima_match_torch(rows, batch, threads, masks, block, short_block, monkeypatch):
    monkeypatch.setattr(th, "get_num_threads", lambda: threads)
    generator = th.Generator().manual_seed(rows * 100 + batch + block)
    n_actions = max(2, 296 // block) * block + short_block
    matrix = compiled_mapping.staggered_empty(rows, n_actions + 3, th.float32, th.device("cpu"))  # 3 actions left out
    matrix.copy_(th.randn(matrix.shape, generator=generator))
    query = th.randn(batch, rows, generator=generator)
    valid = None
    if masks is not None:
        valid = th.rand(batch if masks == "per row" else 1, matrix.shape[1], generator=generator) < 0.3
        valid[0, :block] = False  # a block with no valid action: -inf
        valid = valid.expand(batch, -1)  # "one row for all": a row stride of 0, as for retired actions
    maxima = compiled_mapping.block_maxima(matrix, query, block, n_actions, valid)
    assert maxima is not None and maxima.shape == (batch, -(-n_actions // block))
    expected = torch_block_maxima(matrix, query, block, n_actions, valid)
    th.testing.assert_close(maxima.double(), expected, rtol=1e-5, atol=1e-5)


@needs_compiler
@pytest.mark.parametrize("masks", [None, "per row", "one row for all"])
@pytest.mark.parametrize("n_actions", [1024, 1029])
def test_nearest_in_blocks_finds_each_querys_best_action_and_its_score(masks, n_actions):
    generator = th.Generator().manual_seed(n_actions)
    matrix = compiled_mapping.staggered_empty(5, n_actions, th.float32, th.device("cpu"))
    matrix.copy_(th.randn(matrix.shape, generator=generator))
    query = th.randn(20, 5, generator=generator)
    valid = None
    if masks is not None:
        valid = (th.rand(20 if masks == "per row" else 1, n_actions, generator=generator) < 0.5).expand(20, -1)
    found = compiled_mapping.nearest_in_blocks(matrix, query, 256, valid)
    assert found is not None
    scores = (query.double() @ matrix.double()).masked_fill(th.zeros(1, dtype=th.bool) if valid is None else ~valid, -th.inf)
    best, index = found
    assert th.equal(index, scores.argmax(dim=1))
    th.testing.assert_close(best.double(), scores.amax(dim=1), rtol=1e-5, atol=1e-5)


@needs_compiler
def test_nearest_in_blocks_breaks_ties_to_the_lowest_id_and_reports_a_row_with_no_valid_action():
    matrix = th.zeros(3, 600)
    matrix[:, [10, 300, 301]] = th.tensor([1.0, 1.0, 0.0])[:, None]  # equal best columns in blocks 0 and 1
    query = th.ones(16, 3)
    valid = th.ones(16, 600, dtype=th.bool)
    valid[1, 10] = False  # row 1: the tie in block 1, where 300 comes first
    valid[2] = False  # row 2: nothing valid
    best, index = compiled_mapping.nearest_in_blocks(matrix, query, 256, valid)
    assert index[0] == 10 and index[1] == 300 and index[2] == 600 and best[2] == -th.inf
    assert th.equal(index[3:], th.full((13,), 10))


@needs_compiler
@pytest.mark.parametrize("rows", [3, 17, 19, 33])
@pytest.mark.parametrize("n_actions", [512, 513, 1029])
def test_both_passes_give_an_action_the_same_score_wherever_it_sits(rows, n_actions):
    # Every column equal: every block, the short last one too, must score it alike (the lowest id wins), and
    # the second pass's score must be the first pass's maximum to the bit. Summed in another order or fused
    # another way, 1 in 3 of these rows went to a later block (d + 1 > 17).
    generator = th.Generator().manual_seed(rows * 7 + n_actions)
    matrix = th.randn(rows, 1, generator=generator).expand(rows, n_actions).contiguous()
    query = th.randn(32, rows, generator=generator)
    maxima = compiled_mapping.block_maxima(matrix, query, 256, n_actions)
    assert th.equal(maxima, maxima[:, :1].expand_as(maxima))
    assert th.equal(compiled_mapping.nearest_in_blocks(matrix, query, 256)[1], th.zeros(32, dtype=th.long))
    distinct = th.randn(rows, n_actions, generator=generator)
    best, _ = compiled_mapping.nearest_in_blocks(distinct, query, 256)
    assert th.equal(best, compiled_mapping.block_maxima(distinct, query, 256, n_actions).amax(dim=1))


@needs_compiler
def test_block_maxima_read_a_plain_contiguous_matrix_and_an_offset_view():
    matrix, query = th.randn(5, 4 * 64 + 4), th.randn(16, 5)
    for view in (matrix[:, : 4 * 64], matrix[:, 4:]):
        maxima = compiled_mapping.block_maxima(view, query, 64, 4 * 64)
        assert maxima is not None
        th.testing.assert_close(maxima.double(), torch_block_maxima(view, query, 64, 4 * 64), rtol=1e-5, atol=1e-5)


def test_staggered_rows_start_one_cache_line_past_4_kib():
    cpu = th.device("cpu")
    for n in (2**12, 1000, 2**20 - 16):
        matrix = compiled_mapping.staggered_empty(3, n, th.float32, cpu)
        assert matrix.shape == (3, n) and matrix.stride(0) * 4 % 4096 == 64 and 0 <= matrix.stride(0) - n < 1024


@pytest.mark.parametrize(
    "case",
    [
        "switched off",
        "few queries",
        "odd block",
        "large block",
        "float64",
        "float64 queries",
        "strided actions",
        "uint8 flags",
        "strided flags",
    ],
)
def test_the_kernel_declines_what_it_does_not_cover(case, monkeypatch):
    matrix, query, block, valid = th.randn(3, 2 * compiled_mapping.MAX_BLOCK), th.randn(16, 3), 8, None
    if case == "large block":
        block = 2 * compiled_mapping.MAX_BLOCK
    elif case == "uint8 flags":
        valid = th.ones(16, matrix.shape[1], dtype=th.uint8)
    elif case == "strided flags":
        valid = th.ones(matrix.shape[1], 16, dtype=th.bool).T
    elif case == "switched off":
        monkeypatch.setenv(compiled_mapping.SWITCH, "0")
    elif case == "few queries":
        query = query[: compiled_mapping.LANES // 2 - 1]
    elif case == "odd block":
        block = 7
    elif case == "float64":
        matrix, query = matrix.double(), query.double()
    elif case == "float64 queries":
        query = query.double()
    elif case == "strided actions":
        matrix = th.randn(matrix.shape[1], 3).T
    monkeypatch.setattr(compiled_mapping, "kernel", lambda rows: pytest.fail("the kernel was not to be built"))
    assert compiled_mapping.block_maxima(matrix, query, block, matrix.shape[1], valid) is None
    assert compiled_mapping.nearest_in_blocks(matrix, query, block, valid) is None


def test_block_maxima_refuse_operands_the_kernel_would_read_past():
    matrix, query = th.randn(3, 64), th.randn(16, 3)
    with pytest.raises(ValueError, match="queries of shape"):
        compiled_mapping.block_maxima(matrix, query[:, :2], 8, 64)
    with pytest.raises(ValueError, match="72 actions asked of a matrix of 64"):
        compiled_mapping.block_maxima(matrix, query, 8, 72)
    with pytest.raises(ValueError, match="flags of shape"):
        compiled_mapping.block_maxima(matrix, query, 8, 64, th.ones(15, 64, dtype=th.bool))
    with pytest.raises(ValueError, match="flags of shape"):
        compiled_mapping.nearest_in_blocks(matrix, query, 8, th.ones(16, 60, dtype=th.bool))


@needs_compiler
def test_block_maxima_are_float32_whatever_torchs_default_dtype():
    matrix, query = th.randn(3, 64), th.randn(16, 3)
    th.set_default_dtype(th.float64)
    try:
        maxima = compiled_mapping.block_maxima(matrix, query, 8, 64)
        nearest = compiled_mapping.nearest_in_blocks(matrix, query, 8)
    finally:
        th.set_default_dtype(th.float32)
    assert maxima is not None and maxima.dtype == th.float32
    assert nearest is not None and nearest[0].dtype == th.float32 and nearest[1].dtype == th.long
    th.testing.assert_close(maxima.double(), torch_block_maxima(matrix, query, 8, 64), rtol=1e-5, atol=1e-5)


def refuse_to_load(path):
    raise OSError(f"{path}: failed to map segment from shared object")  # as from a temp dir mounted noexec


@pytest.mark.parametrize("case", ["failing compiler", "no compiler", "unloadable library"])
def test_without_a_working_kernel_the_mapping_warns_once_and_declines(case, monkeypatch):
    if case == "unloadable library":
        if compiled_mapping.compiler() is None:
            pytest.skip("no C++ compiler to build the kernel")
        monkeypatch.setattr(compiled_mapping.ctypes, "CDLL", refuse_to_load)
    else:
        monkeypatch.setenv("CXX", "false" if case == "failing compiler" else "no-such-compiler-here")
    compiled_mapping.kernel.cache_clear()
    try:
        with pytest.warns(UserWarning, match="the exact mapping runs on torch alone"):
            assert compiled_mapping.kernel(3) is None
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the warning came once; the next call declines quietly
            assert compiled_mapping.block_maxima(th.randn(3, 64), th.randn(16, 3), 8, 64) is None
    finally:
        compiled_mapping.kernel.cache_clear()


def brute_force_nearest(embeddings: np.ndarray, table: np.ndarray) -> np.ndarray:
    emb, tab = embeddings.astype(np.float64), table.astype(np.float64)
    return np.argmin(((emb[:, None, :] - tab[None, :, :]) ** 2).sum(axis=2), axis=1)


@needs_compiler
@pytest.mark.parametrize("batch", [8, 16, 37])
def test_the_mapping_takes_the_kernel_for_large_tables_and_finds_the_nearest_rows(batch, monkeypatch):
    # 2,000 actions in chunks of 512: two passes with blocks of 256, and a short last block of 208.
    monkeypatch.setattr(row_search, "_MAPPING_CHUNK", 512)
    monkeypatch.setattr(row_search, "_SCRATCH_SCORES", 0)
    calls = []  # the first pass's maxima, whichever of the module's functions ran it
    real = compiled_mapping._first_pass
    monkeypatch.setattr(compiled_mapping, "_first_pass", lambda *args: calls.append(real(*args)) or calls[-1])
    th.manual_seed(batch)
    rep = ActionRepresentation(random_obs_space(), n_actions=2000, embedding_dim=4)
    embeddings = np.random.default_rng(batch).normal(size=(batch, 4)).astype(np.float32)
    found = rep.map_to_actions(embeddings).numpy()
    assert calls and calls[0].shape == (batch, -(-2000 // 256))
    np.testing.assert_array_equal(found, brute_force_nearest(embeddings, rep.action_embeddings().detach().numpy()))
    masks = np.random.default_rng(0).random((batch, 2000)) < 0.9  # most valid: the bounded search on the kernel's maxima
    table = rep.action_embeddings().detach().numpy().astype(np.float64)
    masked = rep.map_to_actions(embeddings, masks).numpy()
    assert masks[np.arange(batch), masked].all()
    distances = ((embeddings[:, None, :].astype(np.float64) - table[None]) ** 2).sum(axis=2)
    np.testing.assert_allclose(distances[np.arange(batch), masked], np.where(masks, distances, np.inf).min(axis=1), atol=1e-5)
    dense = np.random.default_rng(1).random((batch, 2000)) < 0.1  # mostly masked: the masked kernel over every block
    calls.clear()
    masked_dense = rep.map_to_actions(embeddings, dense).numpy()
    assert calls
    assert dense[np.arange(batch), masked_dense].all()
    np.testing.assert_allclose(
        distances[np.arange(batch), masked_dense], np.where(dense, distances, np.inf).min(axis=1), atol=1e-5
    )
    monkeypatch.setenv(compiled_mapping.SWITCH, "0")
    np.testing.assert_array_equal(rep.map_to_actions(embeddings).numpy(), found)
    np.testing.assert_array_equal(rep.map_to_actions(embeddings, masks).numpy(), masked)
    np.testing.assert_array_equal(rep.map_to_actions(embeddings, dense).numpy(), masked_dense)


@needs_compiler
def test_through_the_kernel_equal_rows_in_two_blocks_go_to_the_lowest_id(monkeypatch):
    monkeypatch.setattr(row_search, "_MAPPING_CHUNK", 512)
    monkeypatch.setattr(row_search, "_SCRATCH_SCORES", 0)
    rows = np.random.default_rng(3).uniform(-0.9, 0.9, size=(1024, 2))
    rows[900] = rows[100] = [0.5, 0.5]  # blocks 0 and 3, the later one first in no order
    rep = ActionRepresentation(random_obs_space(), n_actions=1024, embedding_dim=2, initial_embeddings=rows)
    assert rep.map_to_actions(np.full((16, 2), 0.5, dtype=np.float32)).tolist() == [100] * 16


def test_a_changed_table_is_rewritten_into_the_same_staggered_buffer():
    rep = ActionRepresentation(random_obs_space(), n_actions=300, embedding_dim=3)
    first = rep._mapping_matrix()
    pointer, stride = first.data_ptr(), first.stride()
    with th.no_grad():
        rep.raw_embeddings.add_(0.5)
    second = rep._mapping_matrix()
    assert (second.data_ptr(), second.stride()) == (pointer, stride) and stride[0] * 4 % 4096 == 64
    th.testing.assert_close(second, rep.score_matrix(rep.action_embeddings().detach()))
    rep.add_actions(5)  # a new shape: a new buffer
    assert rep._mapping_matrix().shape == (4, 305)


@pytest.mark.parametrize("compiled", [True, False])
def test_under_masks_an_exact_copy_of_the_nearest_row_in_a_later_block_never_wins(compiled, monkeypatch):
    # Rows 100 and 1900 are equal, in blocks 0 and 7, and nearest; a masked action sends the rows through
    # the bounded search. Its first round may take either tied block first (topk's order), and scores it
    # with another sum than the other's bound: a row may settle only beyond rounding, else 1900 won for 22
    # of these 640 queries.
    if not compiled:
        monkeypatch.setenv(compiled_mapping.SWITCH, "0")
    elif compiled_mapping.compiler() is None:
        pytest.skip("no C++ compiler to build the kernel")
    monkeypatch.setattr(row_search, "_MAPPING_CHUNK", 512)
    monkeypatch.setattr(row_search, "_SCRATCH_SCORES", 0)
    rows = np.random.default_rng(0).uniform(-0.9, 0.9, size=(2048, 16))
    rows[1900] = rows[100]
    rep = ActionRepresentation(random_obs_space(), n_actions=2048, embedding_dim=16, initial_embeddings=rows)
    table = rep.action_embeddings().detach()
    embeddings = (table[100] + 0.05 * th.randn(640, 16, generator=th.Generator().manual_seed(0))).numpy()
    masks = np.ones((640, 2048), dtype=bool)
    masks[:, 5] = False
    assert (rep.map_to_actions(embeddings, masks).numpy() == 100).all()


@needs_compiler
@pytest.mark.parametrize("isa", ["-mavx512f", "-mno-avx512f"])
def test_both_kernels_compile_whatever_this_machines_cpu(isa):
    # Only one of the two bodies runs here (the one -march=native selects); the other must still build
    # for the machines that take it.
    source = resources.files("sb3_pgra") / "kernels" / "block_maxima.cpp"
    with resources.as_file(source) as path:
        command = [compiled_mapping.compiler(), "-fsyntax-only", "-O3", "-fopenmp", isa, "-DSCORE_ROWS=17", str(path)]
        built = subprocess.run(command, capture_output=True, text=True)
    assert built.returncode == 0, built.stderr

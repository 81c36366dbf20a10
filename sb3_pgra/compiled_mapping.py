"""
The exact mapping's two passes as compiled loops (``kernels/block_maxima.cpp``): every block of
actions' best score (of the valid ones, given masks), computed without the ``(batch, chunk)`` score
matrices that a matmul writes and its max reads again; then each query's best block searched for its
best action. Compiled with the system's C++ compiler at
first use in a process (0.2-0.3 s); where there is none, or ``SB3_PGRA_COMPILED_MAPPING=0``, the
mapping runs on torch alone (measured in benchmarks/RESULTS.md, "The mapping's first pass compiled" and
"Masks in the compiled first pass").
"""

from __future__ import annotations

import ctypes
import functools
import os
import shutil
import subprocess
import tempfile
import warnings
from importlib import resources
from pathlib import Path

import torch as th

SWITCH = "SB3_PGRA_COMPILED_MAPPING"
# Queries scored at once: one AVX-512 register of float32 (kernels/block_maxima.cpp).
LANES = 16
# block_maxima(matrix, ld, n_actions, block, queries, groups, out, threads), masked_block_maxima(the
# same, valid, valid_ld, batch), and best_in_best_blocks(matrix, ld, n_actions, block, queries, maxima,
# blocks, batch, valid, valid_ld, best_score, best_index)
_POINTER, _LONG = ctypes.c_void_p, ctypes.c_long
_ARGTYPES = (_POINTER, _LONG, _LONG, _LONG, _POINTER, _LONG, _POINTER, ctypes.c_int)
_MASKED_ARGTYPES = (*_ARGTYPES, _POINTER, _LONG, _LONG)
_SECOND_PASS_ARGTYPES = (_POINTER, _LONG, _LONG, _LONG, _POINTER, _POINTER, _LONG, _LONG, _POINTER, _LONG, _POINTER, _POINTER)
# The masked kernel keeps a block's flags on the stack (kernels/block_maxima.cpp).
MAX_BLOCK = 4096
# -march=native first (the library is built for this machine only), then without it for compilers that
# lack it, then without OpenMP (Apple's clang): one thread, still faster than torch on one (RESULTS.md, "Large action sets").
_FLAG_SETS: tuple[list[str], ...] = (["-march=native", "-fopenmp"], ["-fopenmp"], [])


def enabled() -> bool:
    """:return: Whether the mapping may use the compiled kernel (``SB3_PGRA_COMPILED_MAPPING`` is not ``0``)."""
    return os.environ.get(SWITCH, "1") != "0"


def compiler() -> str | None:
    """:return: The C++ compiler's path: ``$CXX`` if set, else the first of c++, g++ and clang++ on the PATH."""
    if os.environ.get("CXX"):
        return shutil.which(os.environ["CXX"])
    return shutil.which("c++") or shutil.which("g++") or shutil.which("clang++")


@functools.cache
def kernel(score_rows: int) -> ctypes.CDLL | None:
    """
    :param score_rows: Rows of the score matrix (d + 1), fixed at compile time so the queries stay in registers
    :return: The library, built once per process and size, or ``None`` (with a warning) where it cannot be built
    """
    cxx = compiler()
    if cxx is None:
        problem = "No C++ compiler found ($CXX, c++, g++ or clang++). Install one (e.g. apt install g++)"
    else:
        try:
            return _build(cxx, score_rows)
        except (OSError, RuntimeError) as error:  # OSError: a compiler that cannot run, a temp dir mounted noexec
            problem = f"{cxx} could not build or load the mapping's kernel ({error})"
    warnings.warn(
        f"{problem}: the exact mapping runs on torch alone, about 2x slower at 10^6 actions "
        f'(benchmarks/RESULTS.md, "The mapping\'s first pass compiled"). Set {SWITCH}=0 to silence this.',
        stacklevel=3,
    )
    return None


def _build(cxx: str, score_rows: int) -> ctypes.CDLL:
    source = resources.files("sb3_pgra") / "kernels" / "block_maxima.cpp"
    with resources.as_file(source) as path, tempfile.TemporaryDirectory(prefix="sb3-pgra-") as directory:
        library = Path(directory) / f"block_maxima_{score_rows}.so"
        for flags in _FLAG_SETS:
            command = [cxx, "-O3", *flags, "-ffp-contract=fast", "-shared", "-fPIC", f"-DSCORE_ROWS={score_rows}"]
            built = subprocess.run([*command, str(path), "-o", str(library)], capture_output=True, text=True)
            if built.returncode == 0:
                break
        else:
            raise RuntimeError(built.stderr.strip()[-500:])
        loaded = ctypes.CDLL(str(library))  # stays mapped once the file is gone
    loaded.block_maxima.argtypes = _ARGTYPES
    loaded.masked_block_maxima.argtypes = _MASKED_ARGTYPES
    loaded.best_in_best_blocks.argtypes = _SECOND_PASS_ARGTYPES
    loaded.block_maxima.restype = loaded.masked_block_maxima.restype = loaded.best_in_best_blocks.restype = None
    return loaded


def block_maxima(
    matrix: th.Tensor, query: th.Tensor, block: int, n_actions: int, valid: th.Tensor | None = None
) -> th.Tensor | None:
    """
    :param matrix: ``(d + 1, n_actions)`` float32 score matrix on the CPU, unit stride along the actions
    :param query: ``(batch, d + 1)`` queries, as ``ActionRepresentation.query`` makes them
    :param block: Actions per block (the kernel scores four at a time, up to ``MAX_BLOCK``: other sizes
        return ``None``)
    :param n_actions: Actions to score: the first ``n_actions``, in blocks of ``block``, the last one
        shorter where ``block`` does not divide it
    :param valid: Optional ``(batch, >= n_actions)`` booleans, unit stride along the actions
        (a row stride of 0 repeats one row): each block's best is then over its valid actions, -inf if none
    :return: ``(batch, ceil(n_actions / block))``: each block's best score ``query @ matrix``, or
        ``None`` where the kernel does not apply (switched off, no compiler, not float32 on the CPU, a
        block size it does not take, fewer than ``LANES // 2`` queries)
    """
    library = _library_for(matrix, query, block, n_actions, valid)
    return None if library is None else _first_pass(library, matrix, _lanes(query), block, n_actions, valid, len(query))


def _first_pass(
    library: ctypes.CDLL, matrix: th.Tensor, lanes: th.Tensor, block: int, n_actions: int, valid: th.Tensor | None, batch: int
) -> th.Tensor:
    out = th.empty(len(lanes) * LANES, -(-n_actions // block), dtype=th.float32)
    threads = max(1, min(th.get_num_threads(), out.shape[1]))
    arguments = (matrix.data_ptr(), matrix.stride(0), n_actions, block, lanes.data_ptr(), len(lanes), out.data_ptr(), threads)
    if valid is None:
        library.block_maxima(*arguments)
    else:
        library.masked_block_maxima(*arguments, valid.data_ptr(), valid.stride(0), batch)
    return out[:batch]


def nearest_in_blocks(
    matrix: th.Tensor, query: th.Tensor, block: int, valid: th.Tensor | None = None
) -> tuple[th.Tensor, th.Tensor] | None:
    """
    Both passes over all of ``matrix``'s actions: :func:`block_maxima`, then each query's first block
    with the best maximum searched for its best (valid) action with the same arithmetic.

    :param matrix: As for :func:`block_maxima`, all of whose actions are searched
    :param query: As for :func:`block_maxima`
    :param block: As for :func:`block_maxima`
    :param valid: As for :func:`block_maxima`
    :return: Per query, the best (valid) score (-inf where no action is valid) and the lowest action
        id that holds it; ``None`` where the kernel does not apply (as :func:`block_maxima`)
    """
    n_actions = matrix.shape[1]
    library = _library_for(matrix, query, block, n_actions, valid)
    if library is None:
        return None
    lanes = _lanes(query)
    maxima = _first_pass(library, matrix, lanes, block, n_actions, valid, len(query))  # rows contiguous: out's first rows
    best_score = th.empty(len(query), dtype=th.float32)
    best_index = th.empty(len(query), dtype=th.long)
    flags = (None, 0) if valid is None else (valid.data_ptr(), valid.stride(0))
    library.best_in_best_blocks(
        matrix.data_ptr(), matrix.stride(0), n_actions, block, lanes.data_ptr(), maxima.data_ptr(), maxima.shape[1],
        len(query), *flags, best_score.data_ptr(), best_index.data_ptr(),
    )  # fmt: skip
    return best_score, best_index


def _library_for(
    matrix: th.Tensor, query: th.Tensor, block: int, n_actions: int, valid: th.Tensor | None
) -> ctypes.CDLL | None:
    """:return: The kernel for these operands, or ``None`` where it does not apply (as :func:`block_maxima`)"""
    _check_shapes(matrix, query, n_actions, valid)
    cpu_float32 = all(x.device.type == "cpu" and x.dtype == th.float32 for x in (matrix, query)) and matrix.stride(1) == 1
    flags_ok = valid is None or (valid.device.type == "cpu" and valid.dtype == th.bool and valid.stride(1) == 1)
    if not enabled() or not cpu_float32 or not flags_ok or block % 4 != 0 or block > MAX_BLOCK:
        return None
    if len(query) < LANES // 2:  # a pass costs the same for 1 query as for LANES: the matmul is cheaper here
        return None
    return kernel(matrix.shape[0])


def _lanes(query: th.Tensor) -> th.Tensor:
    """:return: ``(groups, d + 1, LANES)``: each group of LANES queries as the columns of a matrix, zero-padded"""
    batch, rows = query.shape
    groups = -(-batch // LANES)
    padded = query.new_zeros(groups * LANES, rows)
    padded[:batch] = query
    return padded.view(groups, LANES, rows).transpose(1, 2).contiguous()


def _check_shapes(matrix: th.Tensor, query: th.Tensor, actions: int, valid: th.Tensor | None) -> None:
    # The kernel reads through raw pointers: a short operand would be read past its end.
    problems = []
    if query.ndim != 2 or matrix.ndim != 2 or query.shape[1] != matrix.shape[0]:
        problems.append(f"queries of shape {tuple(query.shape)} for a matrix of shape {tuple(matrix.shape)}")
    if matrix.shape[-1] < actions:
        problems.append(f"{actions} actions asked of a matrix of {matrix.shape[-1]}")
    if valid is not None and (valid.ndim != 2 or valid.shape[0] != len(query) or valid.shape[1] < actions):
        problems.append(f"flags of shape {tuple(valid.shape)} for {len(query)} queries and {actions} actions")
    if problems:
        raise ValueError("block_maxima got " + "; ".join(problems) + ".")


def staggered_empty(rows: int, n: int, dtype: th.dtype, device: th.device) -> th.Tensor:
    """
    :param rows: Rows of the matrix
    :param n: Columns (actions)
    :param dtype: Its dtype
    :param device: Its device
    :return: An uninitialised ``(rows, n)`` view whose rows start one cache line apart
        modulo 4 KiB (a row stride of 16 floats past a multiple of 1024). The kernel streams every
        row at once, and rows a multiple of 4 KiB apart (n = 2^20) would share cache sets and evict
        each other.
    """
    return th.empty(rows, n + (16 - n) % 1024, dtype=dtype, device=device)[:, :n]

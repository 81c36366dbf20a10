"""
Speed and scale (``python -m benchmarks.speed``), in one process:

1. env steps/s of vanilla A2C and of A2C + PG-RA (table frozen, and table learning after every
   rollout) on the same Maze and number of envs, with the ratio to vanilla and the share of time
   spent mapping embeddings to actions and updating the representation;
2. the mapping's cost per call and its memory as |A| grows, for each embedding dimension;
3. the cost of one supervised update of f̂ and ĝ (an optimiser step on a 512-transition minibatch) as
   |A| grows: the paper's softmax over all actions against the sampled softmax.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import A2C
from stable_baselines3.common.env_util import make_vec_env

from sb3_pgra import ActionRepresentation, ActionRepresentationCallback, PGRAPolicy, VecActionEmbedding, compiled_mapping
from sb3_pgra.row_search import mapping_block, mapping_chunk
from sb3_pgra.trainer import RepresentationTrainer

SECTIONS = ("throughput", "mapping", "update")


class TimedMapping:
    """Wraps a wrapper's ``embeddings_to_actions`` and adds up the time spent in it."""

    def __init__(self, wrapper: VecActionEmbedding):
        self.seconds = 0.0
        self._inner = wrapper.embeddings_to_actions
        # An instance attribute shadows the method.
        wrapper.embeddings_to_actions = self  # type: ignore[method-assign, assignment]

    def __call__(self, embeddings: np.ndarray, action_masks: np.ndarray | None = None) -> np.ndarray:
        start = time.perf_counter()
        actions = self._inner(embeddings, action_masks)
        self.seconds += time.perf_counter() - start
        return actions


def throughput(n_actuators: int, n_envs: int, steps: int, seed: int = 0) -> list[dict]:
    rows: list[dict[str, Any]] = []
    for variant in ("vanilla A2C", "A2C + PG-RA (frozen)", "A2C + PG-RA (learning)"):
        venv = make_vec_env(f"sb3_pgra/Maze{n_actuators}-v0", n_envs=n_envs, seed=seed)
        mapping = callback = None
        if variant == "vanilla A2C":
            model = A2C("MlpPolicy", venv, seed=seed)
        else:
            env = VecActionEmbedding(venv, embedding_dim=2)
            mapping = TimedMapping(env)
            model = A2C(PGRAPolicy, env, seed=seed)
            callback = ActionRepresentationCallback(initial_phase_steps=0, freeze=variant.endswith("(frozen)"), verbose=0)
        start = time.perf_counter()
        model.learn(steps, callback=callback)
        total = time.perf_counter() - start
        update = callback.update_seconds if callback is not None else 0.0
        rows.append(
            {
                "variant": variant,
                "steps/s": steps / total,
                "mapping share": (mapping.seconds / total) if mapping else 0.0,
                "update share": update / total,
            }
        )
    base = rows[0]["steps/s"]
    for row in rows:
        row["ratio"] = row["steps/s"] / base
    return rows


def seconds_per_call(call: Callable[..., object], *inputs: Iterable[Any]) -> np.ndarray:
    """:return: The wall time of ``call(*x)`` for each ``x`` of ``zip(*inputs)``, in seconds."""
    return interleaved_seconds({"call": (call, list(zip(*inputs, strict=True)))})["call"]


def first_pass(representation: ActionRepresentation, batch: int) -> str:
    """:return: How the mapping finds each block's best score: compiled (SB3_PGRA_COMPILED_MAPPING=0 turns it off), or torch"""
    if representation.n_actions <= mapping_chunk(batch):
        return "torch, one pass"
    probe = th.zeros(batch, representation.embedding_dim + 1)
    block = mapping_block(mapping_chunk(batch))
    compiled = compiled_mapping.block_maxima(representation._mapping_matrix(), probe, block, block)
    return "torch" if compiled is None else "compiled"


def interleaved_seconds(calls: dict[str, tuple[Callable[..., object], list[tuple]]]) -> dict[str, np.ndarray]:
    """
    :param calls: Per name, a function and its argument tuples (as many for every name)
    :return: Per name, the wall time of each call, in seconds. The i-th call of every name runs
        before the (i + 1)-th of any, so that the machine's drift (noisy VMs) weighs on all alike
        and their ratios hold.
    """
    times: dict[str, list[float]] = {name: [] for name in calls}
    for round_inputs in zip(*(inputs for _, inputs in calls.values()), strict=True):
        for (name, (call, _)), x in zip(calls.items(), round_inputs, strict=True):
            start = time.perf_counter()
            call(*x)
            times[name].append(time.perf_counter() - start)
    return {name: np.array(seconds) for name, seconds in times.items()}


def mapping_cost(action_counts: list[int], dims: list[int], batch: int, calls: int) -> list[dict]:
    rows = []
    space = spaces.Box(0, 1, shape=(2,), dtype=np.float32)
    rng = np.random.default_rng(0)
    for n in action_counts:
        for d in dims:
            representation = ActionRepresentation(space, n, d)
            queries = rng.normal(size=(calls, batch, d)).astype(np.float32)
            representation.map_to_actions(queries[0])  # fill the table cache
            # Four action masks per share of masked actions, (batch, n) each, reused: most actions
            # valid (the bounded search's case) and most masked (the masked pass's)
            masks = {f"{share:.0%} masked": rng.random((4, batch, n)) >= share for share in (0.1, 0.9)}
            mapping = representation.map_to_actions
            variants: dict[str, tuple[Callable[..., object], list[tuple]]] = {"unmasked": (mapping, [(q,) for q in queries])}
            for name, four in masks.items():
                variants[name] = (mapping, [(query, four[i % 4]) for i, query in enumerate(queries)])
            # The floor: one read of the cached score matrix, all an exact mapping must touch. Read
            # back to back it stays warm in the cache; read between mapping calls, less so.
            matrix = representation._mapping_matrix()
            variants["floor"] = (th.Tensor.sum, [(matrix,)] * calls)
            timed = interleaved_seconds(variants)
            times, floor = timed["unmasked"], seconds_per_call(th.Tensor.sum, [matrix] * calls)
            start = time.perf_counter()
            with th.no_grad():
                representation.table_parameters()[0].add_(0.0)  # as after an update: the cache is rebuilt
            representation.map_to_actions(queries[0])
            refresh = time.perf_counter() - start
            table_bytes = (2 * d + 1) * n * 4  # W and the cached [tanh(W)ᵀ; -‖tanh(W)‖²], float32
            # One chunk's float32 scores and, when masked, its uint8 flags, kept between calls
            scratch_bytes = batch * min(n, mapping_chunk(batch)) * 5
            row = {
                "actions": n,
                "d": d,
                "batch": batch,
                "first pass": first_pass(representation, batch),
                "median ms/call": 1e3 * float(np.median(times)),
                "p95 ms/call": 1e3 * float(np.percentile(times, 95)),
            }
            for name in masks:
                row[f"median ms/call, {name}"] = 1e3 * float(np.median(timed[name]))
                row[f"{name} / unmasked"] = float(np.median(timed[name]) / np.median(times))
            row["floor ms (one read of the matrix)"] = 1e3 * float(np.median(floor))
            row["unmasked / floor"] = float(np.median(times) / np.median(floor))
            row["floor ms, read between calls"] = 1e3 * float(np.median(timed["floor"]))
            row["ms after a table update"] = 1e3 * refresh
            row["table + cache MiB"] = table_bytes / 2**20
            row["scratch MiB"] = scratch_bytes / 2**20
            rows.append(row)
    return rows


def median_step_ms(representation: ActionRepresentation, negatives: int | None, batch: int, steps: int) -> float:
    """:return: Median ms of one step of the callback's own trainer (its optimisers and negative draws)."""
    rng = np.random.default_rng(0)
    trainer = RepresentationTrainer(representation, 1e-2, batch, negatives, rng)
    obs, next_obs = th.rand(batch, 2), th.rand(batch, 2)
    actions = th.as_tensor(rng.integers(representation.n_actions, size=batch))
    return 1e3 * float(np.median(seconds_per_call(lambda _: trainer.step(obs, actions, next_obs), range(steps))))


def update_cost(action_counts: list[int], dims: list[int], batch: int, steps: int, negatives: int) -> list[dict]:
    rows = []
    space = spaces.Box(0, 1, shape=(2,), dtype=np.float32)
    for n in action_counts:
        for d in dims:
            # Above 2^16 the full softmax's (batch, |A|) scores and gradient alone take GiBs: not run.
            losses: dict[str, int | None] = {"full softmax": None} if n <= 2**16 else {}
            if negatives < n:
                losses[f"sampled, {negatives} negatives"] = negatives
            for name, k in losses.items():
                ms = median_step_ms(ActionRepresentation(space, n, d), k, batch, steps)
                rows.append({"actions": n, "d": d, "loss": name, "batch": batch, "median ms/step": ms})
    return rows


def markdown(rows: list[dict]) -> str:
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for row in rows:
        lines.append("| " + " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in row.values()) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog=f"python -m {__package__}.speed", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--maze", type=int, default=12, help="n_actuators of the throughput Maze")
    parser.add_argument("--n-envs", type=int, default=8)
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--actions", nargs="+", type=int, default=[10**3, 10**4, 10**5, 10**6])
    parser.add_argument("--dims", nargs="+", type=int, default=[2, 16])
    parser.add_argument("--batch", type=int, default=16, help="embeddings per mapping call (= n_envs)")
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--threads", type=int, default=2, help="torch threads for the mapping benchmark")
    parser.add_argument("--update-actions", nargs="+", type=int, default=[2**12, 2**16, 10**6])
    parser.add_argument("--update-steps", type=int, default=20, help="optimiser steps timed per setting")
    parser.add_argument("--negatives", type=int, default=1024, help="the sampled softmax's negatives")
    parser.add_argument("--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS))
    args = parser.parse_args(argv)
    if "throughput" in args.sections:
        th.set_num_threads(1)
        print(f"## Throughput: Maze 2^{args.maze}, {args.n_envs} envs, {args.steps} steps, 1 torch thread\n")
        print(markdown(throughput(args.maze, args.n_envs, args.steps)), flush=True)
    if "mapping" in args.sections:
        th.set_num_threads(args.threads)
        print(f"\n## Mapping cost, {args.threads} torch threads\n")
        print(markdown(mapping_cost(args.actions, args.dims, args.batch, args.calls)), flush=True)
    if "update" in args.sections:
        th.set_num_threads(1)
        print("\n## Supervised update cost, 1 torch thread (as in a benchmark run)\n")
        print(markdown(update_cost(args.update_actions, args.dims, 512, args.update_steps, args.negatives)))


if __name__ == "__main__":
    main()

"""
Where the initial phase's time goes (``python -m benchmarks.initial_phase``): for each env and
seed, the initial phase of :class:`~sb3_pgra.ActionRepresentationCallback` run alone (``learn(1)``)
at each ``--sizes`` (``initial_phase_steps``: ``"fixed"``, 50 steps per action, and ``"adaptive"``'s
rounds, which ``"auto"`` is for this A2C model),
its random env steps timed against the same env stepped bare, its fitting epochs and their cost,
and the table it leaves (R² against the true moves, loss against an untrained table's, and the
mean move a uniform point of the box picks, against the a-priori table's). The
envs: the Maze at 2^8, 2^12 and 2^16 actions and ``moves2000``, a user's own env of 2,000 random
2-D moves (``benchmarks.domains``).

``--curve N1 N2 ...``: the learning curve an adaptive phase would read instead. One collection of
random transitions per env; for each size N, a fresh table fitted on the first N of them, one
epoch at a time, until the loss on 10,000 held-out transitions (collected after them) stops
improving (< 0.2% better three epochs running, not counting epochs still at an untrained table's
loss); then its held-out and training loss, their gap against the gain over an untrained table, and R².
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch as th
from stable_baselines3 import A2C
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.utils import set_random_seed

from sb3_pgra import ActionRepresentation, ActionRepresentationCallback, PGRAPolicy, VecActionEmbedding, structure_r2
from sb3_pgra.initial_phase import PHASE_SIZES
from sb3_pgra.trainer import RepresentationTrainer
from sb3_pgra.transitions import Transitions, collect_random_transitions, select_rows

from .config import env_id_for, env_kwargs_for


def gym_actions(env_name: str) -> int:
    """:return: The number of actions of a benchmark env."""
    venv = make_vec_env(env_id_for(env_name), n_envs=1, env_kwargs=env_kwargs_for(env_name))
    return int(venv.action_space.n)


def bare_steps_per_second(env_name: str, steps: int, seed: int) -> float:
    """:return: Env steps per second of the same 8-env VecEnv, stepped with random actions and nothing else."""
    venv = make_vec_env(env_id_for(env_name), n_envs=8, seed=seed, env_kwargs=env_kwargs_for(env_name))
    rng = np.random.default_rng(seed)
    venv.reset()
    start = time.perf_counter()
    for _ in range(steps // 8):
        venv.step(rng.integers(venv.action_space.n, size=8))
    return steps / (time.perf_counter() - start)


def phase_row(env_name: str, seed: int, size: str = "auto") -> dict[str, float]:
    """:return: The initial phase's figures on one env and seed at ``initial_phase_steps=size`` (a named size)."""
    set_random_seed(seed)
    venv = make_vec_env(env_id_for(env_name), n_envs=8, seed=seed, env_kwargs=env_kwargs_for(env_name))
    model = A2C(PGRAPolicy, VecActionEmbedding(venv, embedding_dim=2), seed=seed)
    callback = ActionRepresentationCallback(initial_phase_steps=size, seed=seed, verbose=0)
    start = time.perf_counter()
    model.learn(1, callback=callback)
    stats = dict(callback.initial_phase_stats)
    stats["wall_s"] = time.perf_counter() - start
    stats["n_actions"] = float(venv.action_space.n)
    stats["negative_samples"] = float(callback.trainer.negative_count or 0)
    return stats


HELD_OUT = 10_000


def curve_rows(env_name: str, sizes: list[int], seed: int) -> list[dict[str, float]]:
    """:return: One row per training-set size: epochs, held-out and training loss, their gap, the gain, R², fit time."""
    venv = make_vec_env(env_id_for(env_name), n_envs=8, seed=seed, env_kwargs=env_kwargs_for(env_name))
    n_actions = int(venv.action_space.n)
    truth = venv.get_attr("action_displacements", [0])[0]
    data = collect_random_transitions(venv, max(sizes) + HELD_OUT, np.random.default_rng(seed))
    uniform = float(np.log(n_actions))
    rows = []
    for size in sizes:
        set_random_seed(seed)
        representation = ActionRepresentation(venv.observation_space, n_actions, 2)
        trainer = RepresentationTrainer(representation, 1e-2, 512, "auto", np.random.default_rng(seed))
        train = trainer.to_tensors(Transitions(*select_rows(data, slice(0, size))))
        held = trainer.to_tensors(Transitions(*select_rows(data, slice(max(sizes), None))))
        representation.transition_encoder.fit_input_normalization(train[0], train[2])
        start, best, flat, epochs = time.perf_counter(), np.inf, 0, 0
        while flat < 3 and epochs < 100:
            for rows_of_batch in th.split(th.as_tensor(trainer.rng.permutation(size)), trainer.batch_size):
                trainer.step(*select_rows(train, rows_of_batch))
            epochs += 1
            with th.no_grad():
                held_loss = float(representation.loss(*held))
            flat = flat + 1 if best * (1 - 2e-3) < held_loss < 0.99 * uniform else 0
            best = min(best, held_loss)
        fit_s = time.perf_counter() - start
        with th.no_grad():
            train_loss = float(representation.loss(*select_rows(train, slice(0, HELD_OUT))))
        gain = uniform - best
        rows.append({"size": size, "epochs": epochs, "held_out": best, "train": train_loss, "gain": gain,
                     "gap_share": (best - train_loss) / gain, "r2": structure_r2(representation.action_embeddings(), truth),
                     "fit_s": fit_s})  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog=f"python -m {__package__}.initial_phase", description=__doc__)
    parser.add_argument("--envs", nargs="+", default=["maze8", "maze12", "moves2000", "maze16"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--curve", nargs="+", type=int, default=None, metavar="N", help="training-set sizes (see above)")
    parser.add_argument("--sizes", nargs="+", choices=PHASE_SIZES, default=["fixed"], help="initial_phase_steps")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    if args.curve:
        print("| env | seed | transitions | per action | epochs | held-out loss | training loss | gain over untrained "
              "| gap / gain | R² | fit s |")  # fmt: skip
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for env_name in args.envs:
            for seed in args.seeds:
                n_actions = gym_actions(env_name)
                for row in curve_rows(env_name, sorted(args.curve), seed):
                    print(f"| {env_name} | {seed} | {row['size']:,} | {row['size'] / n_actions:.1f} | {row['epochs']} "
                          f"| {row['held_out']:.3f} | {row['train']:.3f} | {row['gain']:.3f} | {row['gap_share']:.3f} "
                          f"| {row['r2']:.3f} | {row['fit_s']:.1f} |", flush=True)  # fmt: skip
        return
    print("| env | actions | seed | initial_phase_steps | random steps | rounds | collect s | bare env steps/s "
          "| collecting steps/s | epochs | fit s | s per epoch | softmax classes | loss (uniform) | R² "
          "| box effect (a-priori table) | wall s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for env_name in args.envs:
        for seed in args.seeds:
            bare = bare_steps_per_second(env_name, 20_000, seed)
            for size in args.sizes:
                row = phase_row(env_name, seed, size)
                classes = int(row["negative_samples"]) + 1 if row["negative_samples"] else int(row["n_actions"])
                cells = [env_name, f"{row['n_actions']:,.0f}", seed, size, f"{row['random_steps']:,.0f}",
                         f"{row.get('rounds', 1):.0f}", f"{row['collect_time_s']:.1f}", f"{bare:,.0f}",
                         f"{row['random_steps'] / row['collect_time_s']:,.0f}", f"{row['epochs']:.0f}",
                         f"{row['fit_time_s']:.1f}", f"{row['fit_time_s'] / row['epochs']:.2f}", f"{classes:,}",
                         f"{row['loss']:.3f} ({row['uniform_loss']:.3f})", f"{row.get('structure_r2', float('nan')):.3f}",
                         f"{row.get('box_effect', float('nan')):.2f} ({row.get('box_effect_prior', float('nan')):.2f})",
                         f"{row['wall_s']:.1f}"]  # fmt: skip
                print("| " + " | ".join(map(str, cells)) + " |", flush=True)


if __name__ == "__main__":
    main()

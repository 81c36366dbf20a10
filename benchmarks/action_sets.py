"""
A changing action set, benchmarked the way Chandak et al. (2020, "Lifelong Learning with a
Changing Action Set") do: the Maze's agent gains actuators during training (2^8 -> 2^10 -> 2^12
actions by default, every ``--phase-steps`` RL steps), and each learner is scored by the RL steps
it takes after each change to reach >= 80% success again (evaluated at the change, then every
``--eval-freq`` steps: 0 means it was at 80% as the new phase began).

- ``pgra-continuing``: A2C + PG-RA, one model throughout; at each change
  ``ActionRepresentationCallback.add_actions`` adds the new actions' rows and fits them alone.
- ``pgra-restarted``: A2C + PG-RA built from scratch at each change (initial phase included).
- ``a2c-restarted``: vanilla A2C built from scratch at each change (its output layer has one unit
  per action, so it cannot keep its old policy).

The env is ``MazeEnv(n_actuators=12, active_actuators=k)``: its first 2^k actions are the same at
every k. Hyper-parameters are ``hyperparams.yml``'s for the Maze. Runs resume: a finished
(learner, seed) is read back, not run again.

``python -m benchmarks.action_sets --seeds 0 1 2 3 4 --workers 2 --output benchmark-results/action_sets``
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only, no display

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.env_util import make_vec_env

from sb3_pgra import ActionRepresentationCallback

from .config import resolve
from .runner import EvaluationCurve, build_model, evaluation_seed

LEARNERS = ("pgra-continuing", "pgra-restarted", "a2c-restarted")
ENV_ID = "sb3_pgra:sb3_pgra/Maze-v0"
N_ACTUATORS = 12
THRESHOLD = 0.8


def env_kwargs(active: int) -> dict[str, int]:
    """:return: The Maze with ``active`` of its 12 actuators working (2^active actions)."""
    return {"n_actuators": N_ACTUATORS, "active_actuators": active}


def _steps_to_threshold(rows: list[dict[str, float]], phase_start: int) -> int | None:
    hits = [row["timesteps"] - phase_start for row in rows if row["success_rate"] >= THRESHOLD]
    return int(hits[0]) if hits else None


def new_action_share(curve: EvaluationCurve, first_new: int, episodes: int) -> float:
    """:return: The share of deterministic evaluation steps taking an action of id >= ``first_new`` (added by the change)."""
    taken = []
    for episode in range(episodes):
        obs, _ = curve.eval_env.reset(seed=evaluation_seed(curve.seed, episode))
        done = False
        while not done:
            action = curve.act(obs)
            taken.append(action)
            obs, _, terminated, truncated, _ = curve.eval_env.step(action)
            done = terminated or truncated
    return float(np.mean(np.array(taken) >= first_new))


def run_learner(
    learner: str, seed: int, schedule: list[int], phase_steps: int, eval_freq: int, eval_episodes: int, out_dir: Path
) -> dict[str, Any]:
    """
    Train one learner through the whole schedule; :return: its per-phase results (also ``result.json``).
    """
    run_dir = out_dir / "runs" / f"{learner}__seed{seed}"
    result_path = run_dir / "result.json"
    if result_path.exists():
        return json.loads(result_path.read_text())
    if run_dir.exists():  # a killed attempt
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    th.set_num_threads(1)
    config = resolve("maze12", "a2c" if learner == "a2c-restarted" else "a2c-pgra")
    model: BaseAlgorithm | None = None
    callback: ActionRepresentationCallback | None = None
    phases = []
    for index, active in enumerate(schedule):
        start = time.perf_counter()
        random_steps = 0
        if model is None or learner != "pgra-continuing":
            model, callbacks = build_model(config, seed, run_dir / "tb", env_kwargs(active))
            callback = callbacks[0] if callbacks else None
        else:
            assert callback is not None
            venv = make_vec_env(config.env_id, n_envs=config.n_envs, seed=seed + index, env_kwargs=env_kwargs(active))
            random_steps = int(callback.add_actions(venv)["transitions"])
        phase_start = model.num_timesteps
        csv_path = run_dir / f"eval_{active}.csv"
        # Evaluated at the phase's start too: a learner may already be at >= 80% right after a change.
        curve = EvaluationCurve(ENV_ID, eval_freq, eval_episodes, csv_path, seed, env_kwargs(active), evaluate_at_start=True)
        model.learn(
            phase_steps,
            callback=[*([callback] if callback is not None else []), curve],
            reset_num_timesteps=phase_start == 0,
            tb_log_name=learner,
        )
        if callback is not None and phase_start == 0 and callback.initial_phase_stats:
            random_steps = int(callback.initial_phase_stats["random_steps"])
        phases.append(
            {
                "actions": 2**active,
                # Does the learner use what the change added? (the first phase's actions are all new)
                "new_action_share": new_action_share(curve, 2 ** schedule[index - 1] if index else 0, eval_episodes),
                "random_steps": random_steps,
                "steps_to_threshold": _steps_to_threshold(curve.rows, phase_start),
                "final_success_rate": curve.rows[-1]["success_rate"],
                "curve": [{**row, "timesteps": row["timesteps"] - phase_start} for row in curve.rows],
                "wall_time_s": time.perf_counter() - start,
            }
        )
    result = {"learner": learner, "seed": seed, "schedule": schedule, "phase_steps": phase_steps, "phases": phases}
    result_path.write_text(json.dumps(result, indent=2))
    return result


def summary_table(results: list[dict]) -> pd.DataFrame:
    """:return: Per learner and phase: seeds back at >= 80%, the steps it took (median, per seed), random steps, wall time."""
    rows = []
    for learner in LEARNERS:
        runs = sorted((r for r in results if r["learner"] == learner), key=lambda r: r["seed"])
        if not runs:
            continue
        for index, phase in enumerate(runs[0]["phases"]):
            steps = [run["phases"][index]["steps_to_threshold"] for run in runs]
            reached = [s for s in steps if s is not None]
            rows.append(
                {
                    "learner": learner,
                    "actions": phase["actions"],
                    f"seeds at >= {THRESHOLD:.0%}": f"{len(reached)}/{len(runs)}",
                    "RL steps to it (median)": float(np.median(reached)) if reached else None,
                    "per seed": ", ".join("never" if s is None else f"{s // 1000}k" for s in steps),
                    "final success (mean)": float(np.mean([run["phases"][index]["final_success_rate"] for run in runs])),
                    "random steps (mean)": float(np.mean([run["phases"][index]["random_steps"] for run in runs])),
                    "new actions' share of final eval steps (mean)": float(
                        np.mean([run["phases"][index].get("new_action_share", np.nan) for run in runs])
                    ),
                    "wall time s (median)": float(np.median([run["phases"][index]["wall_time_s"] for run in runs])),
                }
            )
    return pd.DataFrame(rows)


def plot_curves(results: list[dict], path: Path) -> Path:
    """Success against RL steps over the whole schedule, one colour per learner, a line per seed."""
    fig, ax = plt.subplots(figsize=(8, 4))
    for colour, learner in zip(("tab:blue", "tab:orange", "tab:grey"), LEARNERS):
        for number, run in enumerate(r for r in results if r["learner"] == learner):
            offset, xs, ys = 0, [], []
            for phase in run["phases"]:
                xs += [offset + row["timesteps"] for row in phase["curve"]]
                ys += [row["success_rate"] for row in phase["curve"]]
                offset += run["phase_steps"]
            ax.plot(xs, ys, color=colour, alpha=0.6, label=learner if number == 0 else None)
    if results:
        for change in range(1, len(results[0]["schedule"])):
            ax.axvline(change * results[0]["phase_steps"], color="black", linestyle=":")
    ax.set(xlabel="RL steps", ylabel="evaluation success rate", title="Maze gaining actuators (dotted: a change)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog=f"python -m {__package__}.action_sets", description=__doc__.split("\n\n")[0])
    parser.add_argument("--learners", nargs="+", default=list(LEARNERS), choices=LEARNERS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--schedule", nargs="+", type=int, default=[8, 10, 12], help="active actuators per phase")
    parser.add_argument("--phase-steps", type=int, default=150_000, help="RL steps per phase")
    parser.add_argument("--eval-freq", type=int, default=10_000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--output", type=Path, default=Path("benchmark-results/action_sets"))
    args = parser.parse_args(argv)
    if sorted(args.schedule) != args.schedule or len(set(args.schedule)) != len(args.schedule):
        parser.error("--schedule must grow: e.g. 8 10 12 active actuators")
    jobs = [(learner, seed) for seed in args.seeds for learner in args.learners]
    budget = (args.schedule, args.phase_steps, args.eval_freq, args.eval_episodes, args.output)
    with ProcessPoolExecutor(max_workers=args.workers, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(run_learner, learner, seed, *budget) for learner, seed in jobs]
        results = []
        for (learner, seed), future in zip(jobs, futures):
            results.append(future.result())
            print(f"done: {learner} seed {seed}", flush=True)
    table = summary_table(results)
    (args.output / "results.md").write_text(table.to_markdown(index=False) + "\n")
    print(table.to_markdown(index=False))
    print(f"figure: {plot_curves(results, args.output / 'success.png')}")


if __name__ == "__main__":
    main()

"""
An equal tuning budget per learner (``python -m benchmarks.tune``): for each (env, algorithm), an
Optuna study over rl-zoo3's own sampler for the base algorithm (``rl_zoo3.hyperparams_opt``, the
same search space for vanilla and PG-RA), the same number of trials of the same RL budget, each
trial a benchmark run (``benchmarks.runner.run_one``) on a tuning seed and scored by its final
deterministic evaluation; then the best trial's settings trained again on the evaluation seeds.
PG-RA's own settings (table, std, initial phase) stay the benchmark's. Studies live in SQLite under
``--output``: a killed study resumes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

try:
    import optuna
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_SAMPLER
except ImportError as error:  # the zoo extra
    raise ImportError('python -m benchmarks.tune needs rl-zoo3 and Optuna: pip install "sb3-pgra[benchmarks,zoo]"') from error

from .config import ALGORITHMS, RunConfig, resolve
from .report import aggregate_table
from .runner import run_one

ON_POLICY = ["a2c", "a2c-pgra", "ppo", "ppo-pgra", "trpo", "trpo-pgra"]  # rl-zoo3's samplers need no action space
TUNING_SEED = 1000  # trials train and evaluate on seed 1000's episodes, not on the evaluation seeds


def sampled_config(env: str, algorithm: str, trial: optuna.Trial | optuna.trial.FixedTrial) -> RunConfig:
    """
    :param trial: A trial of the study, or ``FixedTrial(params)`` to rebuild a finished one's settings
    :return: The benchmark's config with the settings rl-zoo3's sampler of the base algorithm
        draws from ``trial`` over it (the sampled ``policy_kwargs`` over the benchmark's, so PG-RA
        keeps its std and squashed mean)
    """
    config = resolve(env, algorithm)
    sampler = HYPERPARAMS_SAMPLER[ALGORITHMS[algorithm]]
    sampled = sampler(trial, n_actions=0, n_envs=config.n_envs, additional_args={})
    config.policy_kwargs.update(sampled.pop("policy_kwargs", {}))
    config.hyperparams.update(sampled)
    return config


def study_of(env: str, algorithm: str, out_dir: Path) -> optuna.Study:
    """:return: The (env, algorithm) study, loaded from ``out_dir`` if it exists"""
    out_dir.mkdir(parents=True, exist_ok=True)
    return optuna.create_study(
        study_name=f"{env}__{algorithm}",
        storage=f"sqlite:///{out_dir / 'studies.db'}",
        load_if_exists=True,
        direction="maximize",
        sampler=optuna.samplers.TPESampler(seed=0, n_startup_trials=5),
    )


def tune(env: str, algorithm: str, trials: int, steps: int, eval_episodes: int, out_dir: Path) -> optuna.Study:
    """Run the study until it holds ``trials`` finished trials."""
    study = study_of(env, algorithm, out_dir)

    def objective(trial: optuna.Trial) -> float:
        config = sampled_config(env, algorithm, trial)
        trial_dir = out_dir / "trials" / f"{env}__{algorithm}__{trial.number:03d}"
        result = run_one(config, TUNING_SEED, steps, steps, eval_episodes, trial_dir)
        return float(result["final_mean_return"])

    done = sum(trial.state == optuna.trial.TrialState.COMPLETE for trial in study.trials)
    if done < trials:
        study.optimize(objective, n_trials=trials - done)
    return study


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.tune", description=__doc__)
    parser.add_argument("--envs", nargs="+", default=["tutorials-choice-norepeat-sigma0"])
    parser.add_argument("--algos", nargs="+", default=["a2c", "a2c-pgra"], choices=ON_POLICY)
    parser.add_argument("--trials", type=int, default=12, help="finished trials per (env, algorithm)")
    parser.add_argument("--steps", type=int, default=100_000, help="RL steps per trial and per evaluation run")
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="seeds the best settings train on")
    parser.add_argument("--output", type=Path, default=Path("benchmark-results/tune"))
    args = parser.parse_args(argv)
    results = []
    for env in args.envs:
        for algorithm in args.algos:
            study = tune(env, algorithm, args.trials, args.steps, args.eval_episodes, args.output)
            best = study.best_trial
            print(f"{env} {algorithm}: best trial {best.number}, tuning return {best.value:.1f}, {best.params}")
            config = sampled_config(env, algorithm, optuna.trial.FixedTrial(best.params))
            for seed in args.seeds:
                results.append(run_one(config, seed, args.steps, args.steps // 10, args.eval_episodes, args.output / "best"))
    table = aggregate_table(results)
    (args.output / "tuned.md").write_text(table.to_markdown(index=False, floatfmt=".2f") + "\n")
    print(table.to_markdown(index=False, floatfmt=".2f"))


if __name__ == "__main__":
    main()

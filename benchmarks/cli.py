"""The benchmark CLI (``python -m benchmarks``, ``sb3-pgra-benchmark``): PG-RA against vanilla SB3 on a grid."""

from __future__ import annotations

import argparse
import json
import os
import sys
from concurrent.futures import FIRST_COMPLETED, wait
from pathlib import Path

from .cluster import local_processes, ray_tasks
from .config import ALGORITHMS, env_id_for, env_kwargs_for, parse_override, resolve
from .progress import GridProgress
from .references import reference_results
from .report import write_report

QUICK = dict(
    envs=["maze8"],
    algos=["a2c", "ppo", "a2c-pgra", "ppo-pgra"],
    seeds=[0, 1],
    steps=100_000,
    eval_freq=10_000,
    eval_episodes=10,
)


DESCRIPTION = (
    "PG-RA against vanilla SB3 on a grid of envs, algorithms and seeds. Every run writes TensorBoard logs and an "
    "evaluation curve under OUTPUT/runs; the grid ends with a results table and figures in OUTPUT. A killed grid "
    "resumes: finished runs are skipped."
)


CONSOLE_SCRIPT = "sb3-pgra-benchmark"


def program_name() -> str:
    """:return: How the user started the benchmark: the console script, or ``python -m`` of this package."""
    if Path(sys.argv[0]).name == CONSOLE_SCRIPT:
        return CONSOLE_SCRIPT
    return f"python -m {__package__}"  # benchmarks in the checkout, sb3_pgra_benchmarks installed


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=program_name(),
        description=DESCRIPTION,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="the README's main job: maze8, a2c/ppo with and without PG-RA, seeds 0 1, 100k steps, "
        "output benchmark-results/quick; flags given beside it override its values",
    )
    parser.add_argument(
        "--envs",
        nargs="+",
        default=["maze4", "maze8", "maze12"],
        help="maze4/8/12/16/20, tutorials, software, tutorials-choice[-sigma<σ>], software-choice[-sigma<σ>] (any "
        "recommender with -echo: its observation echoes the recommended id) or gymnasium ids",
    )
    parser.add_argument("--algos", nargs="+", default=list(ALGORITHMS), choices=ALGORITHMS, metavar="ALGO",
                        help=f"from: {', '.join(ALGORITHMS)}")  # fmt: skip
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4], help="one run per seed")
    parser.add_argument("--steps", type=int, default=1_000_000, help="RL env steps per run (the initial phase is extra)")
    parser.add_argument("--eval-freq", type=int, default=50_000, help="env steps between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=20, help="deterministic episodes per evaluation")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a default of benchmarks/hyperparams.yml, e.g. --set hyperparams.learning_rate=3e-4 "
        "--set embedding_dim=4",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help="parallel runs, one core each (default: this machine's %(default)s cores)",
    )
    parser.add_argument(
        "--cluster",
        choices=["local", "ray"],
        default="local",
        help="where the runs execute: local processes, or Ray tasks (the cluster extra), results shipped back to --output",
    )
    parser.add_argument(
        "--ray-address",
        default=None,
        help="with --cluster ray: a running cluster's address ('auto': the one `ray start` made here); "
        "none starts a local instance of --workers CPUs",
    )
    parser.add_argument("--output", type=Path, default=Path("benchmark-results"), help="folder; an existing one resumes")
    parser.add_argument("--report-only", action="store_true", help="run nothing: report every finished run in --output")
    parser.add_argument("--yes", action="store_true", help="run a grid started without any flag without asking")
    return parser


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.quick:  # its values become the defaults, so that explicit flags still win
        parser.set_defaults(**QUICK, output=Path("benchmark-results/quick"))
        args = parser.parse_args(argv)
    for name in ("steps", "eval_freq", "eval_episodes", "workers"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1")
    try:
        args.overrides = dict(parse_override(text) for text in args.overrides)
        args.configs = [resolve(env, algo, args.overrides) for env in args.envs for algo in args.algos]
    except ValueError as error:
        parser.error(str(error))
    return args


def confirm_grid(args: argparse.Namespace, argv: list[str]) -> None:
    """Print the grid's size; started with no flag at all (the full grid) on a terminal, ask first."""
    runs = len(args.configs) * len(args.seeds)
    print(
        f"{runs} runs: envs {' '.join(args.envs)} x {len(args.algos)} algorithms x seeds {' '.join(map(str, args.seeds))}, "
        f"{args.steps:,} RL steps each, {args.workers} at a time, into {args.output}"
    )
    if argv or args.yes or not sys.stdin.isatty():
        return
    answer = input("That is the full grid (hours on a laptop; --quick is the README's few-minute job). Run it? [y/N] ")
    if answer.strip().lower() not in ("y", "yes"):
        raise SystemExit("Not run.")


def finished_results(out_dir: Path) -> list[dict]:
    """:return: Every finished run's result under ``out_dir`` and the cached reference policies' results"""
    results = [json.loads(path.read_text()) for path in sorted(out_dir.glob("runs/*/result.json"))]
    if not results:
        raise SystemExit(f"No finished runs under {out_dir / 'runs'}.")
    for path in sorted(out_dir.glob("references/*.json")):
        results += json.loads(path.read_text())
    return results


def run_grid(argv: list[str] | None = None) -> list[dict]:
    """Run (or with ``--report-only``, report) the grid the arguments describe; :return: every result."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    if args.report_only:
        results = finished_results(args.output)
        print(f"Results: {write_report(args.output, results)}")
        return results
    confirm_grid(args, argv)
    args.output.mkdir(parents=True, exist_ok=True)
    # Seed-major: a grid stopped early has every algorithm on its first seeds, comparable.
    jobs = [(config, seed) for seed in args.seeds for config in args.configs]
    results = []
    workers = min(args.workers, len(jobs))
    executor = (
        ray_tasks(args.output, workers, args.ray_address) if args.cluster == "ray" else local_processes(args.output, workers)
    )
    with executor as (submit, status):
        pending = {submit(config, seed, args.steps, args.eval_freq, args.eval_episodes) for config, seed in jobs}
        progress = GridProgress(len(pending), status)
        try:
            while pending:
                done, pending = wait(pending, timeout=2.0, return_when=FIRST_COMPLETED)
                for future in done:
                    results.append(future.result())
                    progress.finished(results[-1])
                progress.tick()
        finally:
            progress.close()
    for env in args.envs:  # reference policies for envs with a known model (the recommenders)
        results += reference_results(env, env_id_for(env), args.seeds, args.eval_episodes, args.output, env_kwargs_for(env))
    report = write_report(args.output, results)
    print(f"Results: {report}\nTensorBoard: tensorboard --logdir {args.output / 'runs'}")
    return results


def main(argv: list[str] | None = None) -> None:
    """The console script ``sb3-pgra-benchmark`` and ``python -m benchmarks``: exit status 0 on success."""
    run_grid(argv)

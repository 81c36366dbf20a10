"""Grid reports: learning curves (Fig. 4), embedding plots (Fig. 3), and an rliable table."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from rliable import library as rly
from rliable import metrics

from .runner import MODE_FIELD, SAMPLED_FIELD, run_name

# The evaluations' other plays (eval_sampled, eval_mode_samples): the aggregate table's column for each.
EXTRA_FINALS = {"IQM return, sampled": f"final_{SAMPLED_FIELD}", "IQM return, mode": f"final_{MODE_FIELD}"}
REFERENCE_PREFIX = "ref: "  # results of reference policies (benchmarks.references), not of learners
# Drawn as horizontal lines on the learning curves.
CURVE_REFERENCES = ("ref: uniformly random", "ref: one-step greedy", "ref: planning optimum")


def is_reference(result: dict) -> bool:
    return result["algorithm"].startswith(REFERENCE_PREFIX)


def run_dir_of(out_dir: Path, result: dict) -> Path:
    """:return: The folder of the run ``result`` describes under ``out_dir``"""
    return out_dir / "runs" / run_name(result["env"], result["algorithm"], result["seed"])


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def with_extra_finals(out_dir: Path, result: dict) -> dict:
    """:return: ``result`` with its last evaluation's sampled and mode returns, where its curve has them"""
    if is_reference(result):
        return result
    last = pd.read_csv(run_dir_of(out_dir, result) / "eval.csv").iloc[-1]
    fields = (SAMPLED_FIELD, MODE_FIELD)
    return {**result, **{f"final_{field}": float(last[field]) for field in fields if field in last}}


def score_metric(runs: list[dict]) -> str:
    """
    :return: ``"success_rate"`` for an env whose episodes report ``is_success`` (the Maze), else
        ``"mean_return"`` (e.g. the recommender domains), for the given runs of one env
    """
    return "success_rate" if all(np.isfinite(run["final_success_rate"]) for run in runs) else "mean_return"


def plot_learning_curves(out_dir: Path, results: list[dict]) -> list[Path]:
    """One figure per env: evaluation success rate (or return) over env steps, mean ± std over seeds."""
    by_env: dict[str, dict[str, list[pd.DataFrame]]] = defaultdict(lambda: defaultdict(list))
    for result in results:
        curve = run_dir_of(out_dir, result) / "eval.csv"
        if curve.exists():
            by_env[result["env"]][result["algorithm"]].append(pd.read_csv(curve))
    paths = []
    for env, per_algo in sorted(by_env.items()):
        metric = score_metric([result for result in results if result["env"] == env])
        success = metric == "success_rate"
        fig, ax = plt.subplots(figsize=(6, 4))
        for algorithm, curves in sorted(per_algo.items()):
            length = min(len(curve) for curve in curves)
            steps = curves[0]["timesteps"].to_numpy()[:length]
            values = np.stack([curve[metric].to_numpy()[:length] for curve in curves])
            mean, std = values.mean(axis=0), values.std(axis=0)
            low, high = (np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1)) if success else (mean - std, mean + std)
            ax.plot(steps, mean, label=f"{algorithm} ({len(curves)} seeds)")
            ax.fill_between(steps, low, high, alpha=0.2)
        for offset, name in enumerate(CURVE_REFERENCES):
            finals = [r["final_mean_return"] for r in results if r["env"] == env and r["algorithm"] == name]
            if finals and not success:
                ax.axhline(np.mean(finals), color="k", linestyle=("--", "-.", ":")[offset], linewidth=1, label=name)
        ax.set(xlabel="env steps", ylabel=f"evaluation {metric.replace('_', ' ')}", title=env)
        if success:
            ax.set_ylim(-0.02, 1.02)
        ax.legend(loc="best", fontsize=8)
        paths.append(_save(fig, out_dir / f"curves_{env}.png"))
    return paths


_MAX_POINTS = 2**16  # per scatter plot of the table


def plot_embeddings(out_dir: Path, results: list[dict]) -> list[Path]:
    """For envs with known action structure: true displacements next to the learned table (Fig. 3)."""
    paths = []
    done = set()
    for result in sorted(results, key=lambda r: (r["env"], r["algorithm"], r["seed"])):
        run_dir = run_dir_of(out_dir, result)
        truth_path, table_path = run_dir / "true_displacements.npy", run_dir / "table.npy"
        if result["env"] in done or not truth_path.exists() or not table_path.exists():
            continue
        done.add(result["env"])
        truth, table = np.load(truth_path), np.load(table_path)
        n_actions = len(truth)
        if n_actions > _MAX_POINTS:  # a million dots are one blob: the same random subset on both sides
            shown = np.sort(np.random.default_rng(0).choice(n_actions, _MAX_POINTS, replace=False))
            truth, table = truth[shown], table[shown]
        span = truth.max(axis=0) - truth.min(axis=0)
        unit = (truth - truth.min(axis=0)) / np.where(span > 0, span, 1)
        colours = np.column_stack([unit[:, 0], unit[:, 1], np.full(len(unit), 0.5)])  # the paper's R, G, B
        fig, axes = plt.subplots(1, 2, figsize=(9, 4.2))
        axes[0].scatter(truth[:, 0], truth[:, 1], c=colours, s=6)
        axes[0].set(title="true displacements (Δx, Δy)", aspect="equal")
        learned = table[:, :2] if table.shape[1] >= 2 else np.column_stack([table[:, 0], np.zeros(len(table))])
        axes[1].scatter(learned[:, 0], learned[:, 1], c=colours, s=6)
        r2 = result.get("table_r2")
        axes[1].set(title=f"learned embeddings ({result['algorithm']}, seed {result['seed']}, R² {r2:.2f})", aspect="equal")
        shown_text = f" ({len(truth):,} shown)" if len(truth) < n_actions else ""
        fig.suptitle(f"{result['env']}: {n_actions:,} actions{shown_text}")
        paths.append(_save(fig, out_dir / f"embeddings_{result['env']}.png"))
    return paths


@contextmanager
def global_numpy_seed(seed: int) -> Iterator[None]:
    """
    Seed NumPy's global generator inside the block, and give the caller's state back after it:
    rliable's bootstrap (1.2, over arch 7.2) draws from it whatever ``random_state`` it is passed
    (measured: three calls with ``RandomState(0)`` gave three intervals).
    """
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def aggregate_table(results: list[dict], reps: int = 2000) -> pd.DataFrame:
    """
    Final score per (env, algorithm): success rate, or return where the env has no success
    signal (:func:`score_metric`); IQM with a 95% stratified-bootstrap CI (rliable).
    """
    rows = []
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for result in results:
        groups[(result["env"], result["algorithm"])].append(result)
    for (env, algorithm), runs in sorted(groups.items()):
        metric = score_metric([result for result in results if result["env"] == env])
        final = [run[f"final_{metric}"] for run in runs]
        with global_numpy_seed(0):  # one stream per row: a report of the same runs repeats to the digit
            point, interval = rly.get_interval_estimates(
                {algorithm: np.array(final)[:, None]},
                lambda x: np.array([metrics.aggregate_iqm(x)]),
                reps=reps,
                confidence_interval_size=0.95,
            )
        r2 = [run["table_r2"] for run in runs if "table_r2" in run]
        phases = [run.get("initial_phase", {}) for run in runs]
        rows.append(
            {
                "env": env,
                "algorithm": algorithm,
                "seeds": len(runs),
                "score": metric.replace("_", " "),
                "IQM": float(point[algorithm][0]),
                "95% CI": f"[{interval[algorithm][0, 0]:.2f}, {interval[algorithm][1, 0]:.2f}]",
                "median": float(np.median(final)),
                "final return (mean)": float(np.mean([run["final_mean_return"] for run in runs])),
                "table R² (mean)": float(np.mean(r2)) if r2 else float("nan"),
                "RL steps": int(np.median([run.get("timesteps", 0) for run in runs])),
                # random-action env steps (older results: all transitions were random ones)
                "initial-phase steps": int(
                    np.median([phase.get("random_steps", phase.get("transitions", 0)) for phase in phases])
                ),
                "logged transitions": int(np.median([phase.get("given_transitions", 0) for phase in phases])),
                "wall time s (median)": float(np.median([run.get("wall_time_s", np.nan) for run in runs])),
                **{
                    column: _iqm([run.get(key, np.nan) for run in runs])
                    for column, key in EXTRA_FINALS.items()
                    if any(key in result for result in results)
                },
            }
        )
    return pd.DataFrame(rows)


def _iqm(scores: list[float]) -> float:
    return float(metrics.aggregate_iqm(np.array(scores)[:, None])) if np.isfinite(scores).all() else float("nan")


def runs_table(out_dir: Path, results: list[dict], threshold: float = 0.8) -> pd.DataFrame:
    """
    One row per run: final success (or return) and the first evaluation at which success reached
    ``threshold`` (envs with a success signal only).
    """
    rows = []
    learners = [result for result in results if not is_reference(result)]
    for result in sorted(learners, key=lambda r: (r["env"], r["algorithm"], r["seed"])):
        curve = pd.read_csv(run_dir_of(out_dir, result) / "eval.csv")
        reached = curve.loc[curve["success_rate"] >= threshold, "timesteps"]
        has_success = np.isfinite(result["final_success_rate"])
        rows.append(
            {
                "env": result["env"],
                "algorithm": result["algorithm"],
                "seed": result["seed"],
                "final success": result["final_success_rate"],
                "final return": result["final_mean_return"],
                f"first eval with success >= {threshold:g}": (int(reached.iloc[0]) if len(reached) else "never")
                if has_success
                else "n/a",
                "table R²": result.get("table_r2", float("nan")),
                "wall time s": result["wall_time_s"],
                "peak memory MiB": result.get("peak_rss_mib", float("nan")),
            }
        )
    return pd.DataFrame(rows)


def write_report(out_dir: Path, results: list[dict]) -> Path:
    """Write ``results.csv``, ``results.md`` and the figures; :return: the Markdown path."""
    out_dir = Path(out_dir)
    results = [with_extra_finals(out_dir, result) for result in results]
    table = aggregate_table(results)
    table.to_csv(out_dir / "results.csv", index=False)
    figures = plot_learning_curves(out_dir, results) + plot_embeddings(out_dir, results)
    lines = [
        "# Benchmark results",
        "",
        "Final deterministic evaluation: success rate (return for envs without a success signal); "
        "IQM and 95% stratified-bootstrap CI over seeds (rliable). Rows `ref: ...` are reference "
        "policies that read the env's model, played on the same evaluation episodes."
        + (
            " `IQM return, sampled`: the same episodes' return played with the policy's own samples; `IQM return, "
            "mode`: a PG-RA policy deployed by π_o's most probable action (`eval_sampled`, `eval_mode_samples`; "
            "empty where a run has none)."
            if any(column in table for column in EXTRA_FINALS)
            else ""
        ),
        "",
        table.to_markdown(index=False, floatfmt=".2f"),
        "",
        "Per run:",
        "",
        runs_table(out_dir, results).to_markdown(index=False, floatfmt=".2f"),
        "",
        *[f"![{path.stem}]({path.name})" for path in figures],
        "",
    ]
    path = out_dir / "results.md"
    path.write_text("\n".join(lines))
    return path

"""
PG-RA against vanilla across the choice-model user's dial (``python -m benchmarks.choice_sweep``):
the recommender domains with a choice-model user at several per-item bias σ, and with Shani et al.'s
boost, every learner and the reference policies, then a table and a figure of PG-RA's return over
vanilla's against σ and against the neighbour-transfer diagnostic (``sb3_pgra.envs.neighbour_transfer``).
The grid is the benchmark's own (``python -m benchmarks``): a killed sweep resumes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

import sb3_pgra  # noqa: F401 (registers the envs)
from sb3_pgra.envs import neighbour_transfer

from .cli import finished_results, run_grid
from .config import env_id_for, env_kwargs_for
from .report import aggregate_table, is_reference, run_dir_of

DOMAINS = ("tutorials", "software")
# PG-RA learner, its vanilla counterpart; DPG-RA against vanilla A2C, as no DDPG acts on the items without a table
PAIRS = (("a2c-pgra", "a2c"), ("ppo-pgra", "ppo"), ("ddpg-pgra", "a2c"))
REWARDS = {"paper": "", "dense": "-dense", "followed": "-followed"}  # --rewards -> the env names' suffix


def env_names(sigmas: list[float], boost: bool, repeats: str = "choice", rewards: str = "paper") -> list[str]:
    """
    :param repeats: The choice model's ``repeats`` (``"log"``: the ``-choice-norepeat`` domains)
    :param rewards: ``"paper"`` (5% of the items), ``"dense"`` (every item, the ``-dense`` domains) or
        ``"followed"`` (1 per followed recommendation, the ``-followed`` domains)
    :return: The benchmark env names of the sweep: each domain with the boost (if asked) and at each σ
    """
    choice = "choice-norepeat" if repeats == "log" else "choice"
    suffix = REWARDS[rewards]
    names = []
    for domain in DOMAINS:
        names += [domain + suffix] if boost else []
        names += [f"{domain}-{choice}-sigma{sigma:g}{suffix}" for sigma in sigmas]
    return names


def user_of(env: str) -> str:
    """
    :return: ``"boost"``, ``"choice"`` or ``"choice-norepeat"``, the user model of a sweep env name,
        with ``", dense"`` where every item is rewarded, ``", followed"`` where following is
    """
    kwargs = env_kwargs_for(env)
    user = "boost" if "-choice" not in env else "choice-norepeat" if kwargs.get("repeats") == "log" else "choice"
    if kwargs.get("reward_fraction") == 1.0:
        return user + ", dense"
    return user + (", followed" if kwargs.get("reward") == "followed" else "")


def transfer_of(env: str, out_dir: Path, value: str = "chance") -> float:
    """
    :param value: What carries over (``neighbour_transfer``'s ``value``): the chance of a click, its expected
        reward, or Q* under the env's user model
    :return: The neighbour-transfer carry-over of the env's user model over the item features (cached in ``out_dir``)
    """
    path = out_dir / "transfer" / (f"{env}.json" if value == "chance" else f"{env}__{value}.json")
    if path.exists():
        return json.loads(path.read_text())["carry_over"]
    recommender = gym.make(env_id_for(env), **env_kwargs_for(env)).unwrapped
    transfer = neighbour_transfer(recommender.model, response=recommender.response, value=value, reward=recommender.reward)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(vars(transfer), indent=2))
    return transfer.carry_over


def sweep_table(results: list[dict], out_dir: Path) -> pd.DataFrame:
    """
    One row per env: σ, the carry-overs (of acceptance, of its expected reward, of Q*), every algorithm's IQM, the
    references, and PG-RA over vanilla.
    """
    scores = aggregate_table(results)
    rows = []
    for env, group in scores.groupby("env", sort=False):
        iqm = dict(zip(group["algorithm"], group["IQM"]))
        sigma = env_kwargs_for(env).get("item_bias_std", 0.0) if "-choice" in env else float("nan")
        row: dict = {"env": env, "user": user_of(env), "σ": sigma}
        row["carry-over"] = transfer_of(env, out_dir)
        row["carry-over of the reward"] = transfer_of(env, out_dir, "reward")
        row["carry-over of Q*"] = transfer_of(env, out_dir, "return")
        row.update(iqm)
        for learner, vanilla in PAIRS:
            if learner in iqm and vanilla in iqm:
                row[f"{learner} / {vanilla}"] = iqm[learner] / iqm[vanilla]
        rows.append(row)
    return pd.DataFrame(rows)


def rl_factors(results: list[dict], out_dir: Path) -> pd.DataFrame:
    """
    One row per env and algorithm whose runs were evaluated at step 0 (a warm start's own return,
    before any RL step): RL's factor, the final evaluation's return over the step-0 one's, each
    the mean over seeds, and each seed's best evaluation, in seed order. An empty table where no
    run was.
    """
    rows = []
    for result in sorted(results, key=lambda result: result["seed"]):
        if is_reference(result):
            continue
        curve = pd.read_csv(run_dir_of(out_dir, result) / "eval.csv")
        if curve.empty or curve["timesteps"].iloc[0] != 0:
            continue  # no warm start: the first evaluation comes after RL's first steps
        returns = curve["mean_return"]
        rows.append({"env": result["env"], "algorithm": result["algorithm"], "final": returns.iloc[-1],
                     "start": returns.iloc[0], "best": returns.max()})  # fmt: skip
    if not rows:
        return pd.DataFrame()
    grouped = pd.DataFrame(rows).groupby(["env", "algorithm"], sort=False)
    best = grouped["best"].agg(lambda values: " / ".join(f"{value:.1f}" for value in values))
    factor = grouped["final"].mean() / grouped["start"].mean()
    return pd.DataFrame({"RL's factor": factor, "best evaluation, per seed": best}).reset_index()


def plot_sweep(table: pd.DataFrame, out_dir: Path) -> Path:
    """
    PG-RA's IQM over vanilla's against σ (a line per domain and choice user; the boost as a dotted
    level) and against the carry-over of Q*, the value the policy gradient climbs.
    """
    fig, (by_sigma, by_transfer) = plt.subplots(1, 2, figsize=(11, 4))
    for domain, marker in zip(DOMAINS, ("o", "s")):
        domain_rows = table[table["env"].str.startswith(domain)]
        for learner, vanilla in PAIRS:
            column = f"{learner} / {vanilla}"
            if column not in domain_rows or domain_rows[column].isna().all():
                continue
            rewards = domain_rows["user"].str.partition(",")[2]  # "", " dense" or " followed": one boost level each
            for reward in rewards.unique():
                rows = domain_rows[rewards == reward]
                boost, line = rows[rows["user"].str.startswith("boost")], None
                for user in rows.loc[~rows["user"].str.startswith("boost"), "user"].unique():
                    choice = rows[rows["user"] == user].sort_values("σ")
                    label = f"{domain}, {user}: {column}"
                    line = by_sigma.plot(choice["σ"], choice[column], marker=marker, label=label)[0]
                    x = choice["carry-over of Q*"]
                    by_transfer.scatter(x, choice[column], marker=marker, color=line.get_color())
                if len(boost) and np.isfinite(boost[column]).all():
                    color = None if line is None else line.get_color()
                    by_sigma.axhline(float(boost[column].iloc[0]), color=color, linestyle=":", linewidth=1)
    for ax in (by_sigma, by_transfer):
        ax.axhline(1.0, color="k", linewidth=0.8)
        ax.set_ylabel("IQM return, PG-RA / vanilla")
    by_sigma.set(xlabel="σ, the choice model's per-item bias (dotted: Shani's boost)", title="against the dial")
    by_transfer.set(xlabel="carry-over of Q* to the 10 nearest items", title="against the diagnostic")
    by_sigma.legend(fontsize=7)
    fig.tight_layout()
    path = out_dir / "choice_sweep.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.choice_sweep", description=__doc__)
    parser.add_argument("--sigmas", nargs="+", type=float, default=[0.0, 2.0, 4.0, 8.0], help="the choice model's σ values")
    parser.add_argument("--no-boost", action="store_true", help="leave out the domains with Shani's boost")
    parser.add_argument(
        "--repeats",
        choices=["choice", "log"],
        default="choice",
        help="the choice model's response to recommending what the user just clicked: like any item, or the log's (-norepeat)",
    )
    parser.add_argument(
        "--rewards",
        choices=list(REWARDS),
        default="paper",
        help="the paper's 5%% of the items, every item (-dense), or 1 per followed recommendation (-followed)",
    )
    parser.add_argument("--algos", nargs="+", default=["a2c", "a2c-pgra", "ppo", "ppo-pgra", "ddpg-pgra"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--output", type=Path, default=Path("benchmark-results/choice_sweep"))
    parser.add_argument("--report-only", action="store_true", help="run nothing: report the finished runs in --output")
    # The table and figure always cover every finished run in --output, so sweeps run in parts add up.
    args = parser.parse_args(argv)
    if any(not sigma >= 0 for sigma in args.sigmas):
        parser.error(f"--sigmas must be numbers >= 0, got {args.sigmas}")
    envs = env_names(args.sigmas, not args.no_boost, args.repeats, args.rewards)
    grid = ["--envs", *envs, "--algos", *args.algos, "--seeds", *map(str, args.seeds)]
    grid += ["--steps", str(args.steps), "--eval-freq", str(args.steps // 10), "--eval-episodes", str(args.eval_episodes)]
    grid += ["--workers", str(args.workers), "--output", str(args.output), "--yes"]
    grid += [f"--set={override}" for override in args.overrides] + (["--report-only"] if args.report_only else [])
    run_grid(grid)
    results = finished_results(args.output)  # every run the folder holds, as --report-only reads it
    table, factors = sweep_table(results, args.output), rl_factors(results, args.output)
    report = table.to_markdown(index=False, floatfmt=".2f") + "\n"
    if not factors.empty:
        report += "\nFrom the warm start (step 0) on:\n\n" + factors.to_markdown(index=False, floatfmt=".2f") + "\n"
    (args.output / "choice_sweep.md").write_text(report)
    print(report)
    print(f"Figure: {plot_sweep(table, args.output)}")


if __name__ == "__main__":
    main()

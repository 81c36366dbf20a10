"""
Which parameterisation learns a context's best item from fewer samples (``python -m benchmarks.bandit_budget``):
a softmax over the items, as vanilla A2C recommends, or a Gaussian over a table's rows mapped to the
nearest one, as PG-RA does?

Every context drawn from the log is its own bandit, paid exactly Q*(c, r) under the env's known
user model (:func:`sb3_pgra.envs.context_values`), rescaled per context to 0 for the mean item and
1 for the best. No value is estimated, no state is confused with another and no credit is assigned
over time: what is left of learning is the score-function gradient itself. Both learners take the
same samples per context, with the same estimator (a per-context mean baseline) and optimiser
(Adam), from a start that prefers no item (uniform logits; the rows' centroid), each at the best of
the same learning rates. Where the Gaussian gets further at a small budget, a sample of one item
teaches it about that item's neighbours, which is PG-RA's premise; where the softmax does, the
table's geometry costs more than it shares.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th

import sb3_pgra  # noqa: F401 (registers the envs)
from sb3_pgra import NGramRecommenderEnv
from sb3_pgra.envs.click_model import ClickModel
from sb3_pgra.envs.transfer import checked_rows, context_values

from .carry_over import run_tables
from .config import env_id_for, env_kwargs_for
from .gaussian_reach import ascend, scaled_values, unsquashed

LEARNERS = ("softmax", "gaussian")
EXPECTED_SAMPLES = 256  # samples per context that estimate a Gaussian's expected value


def ascend_softmax(values: th.Tensor, steps: int, samples: int, lr: float) -> th.Tensor:
    """:return: Per-context logits after ``steps`` of Adam on E Q*, from uniform logits, ``samples`` per context and step"""
    logits = th.zeros_like(values, requires_grad=True)
    optimiser = th.optim.Adam([logits], lr=lr)
    for _ in range(steps):
        distribution = th.distributions.Categorical(logits=logits)
        actions = distribution.sample((samples,))  # (samples, contexts)
        sampled = values.gather(1, actions.T).T
        advantage = sampled - sampled.mean(0, keepdim=True)
        loss = -(advantage * distribution.log_prob(actions)).mean(0).sum()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return logits.detach()


def nearest(rows: th.Tensor):
    """:return: A map of ``(m, d)`` embeddings to the index of their nearest row (squared Euclidean)"""
    return lambda points: th.cdist(points, rows).argmin(1)


def learned(
    learner: str, values: th.Tensor, rows: th.Tensor, std: float, budget: int, batch: int, lr: float
) -> dict[str, float]:
    """:return: The deployed item's value (the softmax's mode; the mean's nearest row) and the policy's expected value"""
    steps = budget // batch
    if learner == "softmax":
        logits = ascend_softmax(values, steps, batch, lr)
        deployed = logits.argmax(1)
        expected = (th.softmax(logits, 1) * values).sum(1)
    else:
        to_items = nearest(rows)
        start = unsquashed(rows.mean(0)).expand(values.shape[0], -1).clone()
        mean = ascend(to_items, values, start, std, steps, batch, lr)
        n, d = mean.shape
        samples = to_items((mean[:, None] + std * th.randn(n, EXPECTED_SAMPLES, d)).reshape(-1, d))
        deployed = to_items(mean)
        expected = values.gather(1, samples.reshape(n, EXPECTED_SAMPLES)).mean(1)
    return {"deployed value": float(values.gather(1, deployed[:, None]).mean()), "expected value": float(expected.mean())}


def best_of(
    learner: str, values: th.Tensor, rows: th.Tensor, std: float, budget: int, batch: int, lrs: list[float], seed: int
) -> dict[str, float]:
    """:return: :func:`learned` at the learning rate whose policy's expected value is highest, and that rate"""
    if budget % batch:
        raise ValueError(f"The budget {budget} is not a whole number of batches of {batch}: pick a multiple of {batch}.")
    runs = []
    for lr in lrs:
        th.manual_seed(seed)
        runs.append({**learned(learner, values, rows, std, budget, batch, lr), "lr": lr})
    return max(runs, key=lambda run: run["expected value"])


def box_rows(features: np.ndarray) -> np.ndarray:
    """:return: The item features scaled into the table's box [-1, 1]^d by one factor, which keeps their geometry"""
    return features / np.abs(features).max()


def bandit_recommender(env: str) -> NGramRecommenderEnv:
    """:return: The benchmark's recommender env of that name, unwrapped"""
    return gym.make(env_id_for(env), **env_kwargs_for(env)).unwrapped


def bandit_tables(model: ClickModel, tables: list[tuple[str, np.ndarray]]) -> list[tuple[str, np.ndarray]]:
    """:return: The item features scaled into the box, then ``tables``; a wrong-sized table fails here, before Q* plans"""
    tables = [("item features, scaled into the box", box_rows(model.features)), *tables]
    for _, table in tables:
        checked_rows(table, model.ngram.n_items)
    return tables


def measure_env(
    env: str, tables: list[tuple[str, np.ndarray]], args: argparse.Namespace
) -> list[dict[str, float | str | int]]:
    """:return: One record per table and budget: both learners' best values"""
    recommender = bandit_recommender(env)
    model = recommender.model
    tables = bandit_tables(model, tables)
    q = context_values(
        model, recommender.response, n_contexts=args.contexts, seed=args.seed, value="return", reward=recommender.reward
    )
    values = scaled_values(q.values)
    records = []
    for name, table in tables:
        rows = th.as_tensor(table, dtype=th.float32)
        for budget in args.budgets:
            record: dict[str, float | str | int] = {"env": env, "table": name, "budget": budget}
            for learner in LEARNERS:
                best = best_of(learner, values, rows, args.std, budget, args.batch, args.lrs, args.seed)
                record.update({f"{learner} {key}": value for key, value in best.items()})
            records.append(record)
            print(report([record]).splitlines()[-1], flush=True)
    return records


def report(records: list[dict]) -> str:
    """:return: A markdown table: per env, table and budget, each learner's deployed and expected value (its learning rate)"""
    lines = [
        "| env | table | samples per context | softmax: deployed | softmax: expected (lr) | Gaussian: deployed "
        "| Gaussian: expected (lr) |",
        "|---|---|---|---|---|---|---|",
    ]
    for record in records:
        cells = [record["env"], record["table"], f"{record['budget']:,}"]
        for learner in LEARNERS:
            cells += [
                f"{record[f'{learner} deployed value']:.2f}",
                f"{record[f'{learner} expected value']:.2f} ({record[f'{learner} lr']:g})",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def add_bandit_arguments(parser: argparse.ArgumentParser, lrs: list[float], output: Path) -> None:
    """Adds the options every bandit command shares: envs, learned tables, Adam's rates, the std, the seed and the output"""
    parser.add_argument(
        "--envs",
        nargs="*",
        default=["tutorials-choice-norepeat-sigma0-followed", "software-choice-norepeat-sigma0-followed"],
    )
    parser.add_argument("--runs", nargs="*", type=Path, default=[], help="run folders whose learned tables to measure too")
    parser.add_argument("--lrs", nargs="+", type=float, default=lrs, help="Adam's rates")
    parser.add_argument("--std", type=float, default=0.5, help="the Gaussian's std (the benchmark's initial std)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=output)


def tables_by_env(args: argparse.Namespace) -> dict[str, list[tuple[str, np.ndarray]]]:
    """:return: Per env of ``--envs`` and of the ``--runs``, the runs' learned tables"""
    tables: dict[str, list[tuple[str, np.ndarray]]] = {env: [] for env in args.envs}
    for env, name, table in run_tables(args.runs):
        tables.setdefault(env, []).append((f"learned ({name})", table))
    return tables


def run_bandit(args: argparse.Namespace, measure: Callable, report: Callable[[list[dict]], str], name: str) -> None:
    """Measures every env's tables with ``measure(env, tables, args)``, writes ``name``.json and .md into ``--output``"""
    args.output.mkdir(parents=True, exist_ok=True)
    th.set_num_threads(1)
    records = [record for env, tables in tables_by_env(args).items() for record in measure(env, tables, args)]
    (args.output / f"{name}.json").write_text(json.dumps(records, indent=2))
    table = report(records)
    (args.output / f"{name}.md").write_text(table + "\n")
    print(table)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bandit_budget", description=__doc__)
    add_bandit_arguments(parser, lrs=[0.01, 0.03, 0.1, 0.3, 1.0, 3.0], output=Path("benchmark-results/bandit_budget"))
    parser.add_argument("--budgets", nargs="+", type=int, default=[64, 256, 1024, 4096], help="samples per context")
    parser.add_argument("--batch", type=int, default=8, help="samples per context and step")
    parser.add_argument("--contexts", type=int, default=200, help="contexts drawn from the log")
    args = parser.parse_args(argv)
    partial = [budget for budget in args.budgets if budget % args.batch]
    if partial:  # before Q* plans (minutes), not after
        parser.error(f"--budgets {partial} are not whole numbers of batches of --batch {args.batch}: pick multiples of it.")
    run_bandit(args, measure_env, report, "bandit_budget")


if __name__ == "__main__":
    main()

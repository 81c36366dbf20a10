"""
What a DPG-RA actor recommends as it trains, and whether its critic ranks the items as Q* does
(``python -m benchmarks.dpg_trace``): the benchmark's own run of ``ddpg-pgra`` (or ``td3-pgra``)
on a recommender, its evaluation curve included, traced every ``--eval-freq`` steps and once
after the warm start on a pool of contexts drawn from the log and paid Q* under the env's known
user model (:func:`benchmarks.network_bandit.context_pool`: 0 for the mean item, 1 for the best).

In each trace, of the items the deterministic actor deploys there (as the evaluation plays it:
its output's nearest row; with ``knn_k`` > 1, the critic's pick among the nearest): their mean
Q* (``deployed``), how often they are followed (``acceptance``), how often each is its context's
best item (``best``), how many distinct items are deployed per context (``distinct``) and the
most frequent one's share (``top``); the share of
the actor's output coordinates at the edge of its box (``saturated``, beyond 0.99). And the
critic's view of every item, its row as the action, in the pool's first ``--critic-contexts``
contexts: the rank correlation of its Q with Q* within each context (``critic rank``), the Q* of
the item it values most (``critic's best``: what the critic would deploy if it searched every
row), and how far the actor's own output lies below that item on the critic's scale (``gap``;
below 0 where the critic values the output, between the rows, above every row).
A policy that falls off where the critic still ranks well has an actor that lost the critic's
maximum; one whose critic ranks badly where the actor follows it has a critic that misleads it.

The log's contexts are not where the policy goes: a followed recommendation becomes the next
context. So each trace also plays the policy on the first ``--played-episodes`` of the
evaluation's own episodes (the same reset seeds) and reads, in the contexts it visits: its return
(``played return``), the share of its recommendations followed (``played followed``), the distinct
contexts per step (``played contexts``), the largest chance of any item there (``played best``),
the rank correlation of the critic's Q over every item with the chance each is followed there
(``played critic rank``; the reward of a ``-followed`` domain) and that chance for the item the
critic values most (``played critic's best``), in up to ``--critic-contexts`` of the distinct
visited contexts.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th
from gymnasium import spaces
from scipy.stats import rankdata

import sb3_pgra  # noqa: F401 (registers the envs)
from sb3_pgra import ApproximateIndex, NGramRecommenderEnv
from sb3_pgra.td3_policies import EmbeddingTD3Policy, action_scale

from .config import parse_override, resolve
from .network_bandit import ContextPool, context_pool
from .periodic import PeriodicRecorder
from .references import evaluate_policy_returns
from .runner import run_name, run_one

TRACE_FILE = "dpg_trace.csv"
POOL_FIELDS = ("deployed", "acceptance", "best", "distinct", "top", "saturated", "critic rank", "critic's best", "gap")
PLAYED_FIELDS = ("played return", "played followed", "played contexts", "played best")
PLAYED_FIELDS += ("played critic rank", "played critic's best")
FIELDS = POOL_FIELDS + PLAYED_FIELDS


def rank_correlation(first: th.Tensor, second: th.Tensor) -> np.ndarray:
    """
    :return: Spearman's correlation of each row of ``first`` with the same row of ``second``, tied
        values sharing their mean rank (a boost's unseen items all tie at its floor); NaN for a row
        of equal values
    """
    ranks = [rankdata(values.cpu().numpy(), axis=1) for values in (first, second)]
    centred = [rank - rank.mean(axis=1, keepdims=True) for rank in ranks]
    norms = np.linalg.norm(centred[0], axis=1) * np.linalg.norm(centred[1], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (centred[0] * centred[1]).sum(axis=1) / norms


def defined_mean(values: np.ndarray) -> float:
    """:return: The mean of the values that are not NaN; NaN if none is"""
    defined = values[~np.isnan(values)]
    return float(defined.mean()) if defined.size else float("nan")


@th.no_grad()
def critic_item_values(policy: EmbeddingTD3Policy, observations: th.Tensor) -> th.Tensor:
    """:return: ``(n, K)``: the critic's first Q-network at every item's row, in each observed context"""
    rows = policy.action_representation.action_embeddings()
    actions = rows / action_scale(policy, rows)  # the actor's [-1, 1] range, as the critic was trained on it
    critic = policy.critic
    return th.stack([critic.q1_forward(observation.expand(len(actions), -1), actions)[:, 0] for observation in observations])


@th.no_grad()
def trace(
    policy: EmbeddingTD3Policy, pool: ContextPool, critic_contexts: int, index: ApproximateIndex | None = None
) -> dict[str, float]:
    """
    :param index: The training wrapper's approximate index, to deploy as the evaluation does; ``None``: the exact mapping
    :return: One trace of ``policy`` on ``pool`` (the module's fields)
    """
    deployed = th.as_tensor(policy.predict_discrete(pool.observations.numpy(), deterministic=True, index=index))
    observations = pool.observations.to(policy.device)
    output = policy.actor(observations)
    counts = th.bincount(deployed, minlength=pool.values.shape[1])
    critic = critic_item_values(policy, observations[:critic_contexts]).cpu()
    values = pool.values[:critic_contexts]
    at_actor = policy.critic.q1_forward(observations[:critic_contexts], output[:critic_contexts])[:, 0].cpu()
    return {
        "deployed": float(pool.values.gather(1, deployed[:, None]).mean()),
        "acceptance": float(pool.acceptance.gather(1, deployed[:, None]).mean()),
        "best": float((deployed == pool.values.argmax(dim=1)).float().mean()),
        "distinct": float((counts > 0).sum()) / len(deployed),
        "top": float(counts.max()) / len(deployed),
        "saturated": float((output.abs() > 0.99).float().mean()),
        "critic rank": defined_mean(rank_correlation(critic, values)),
        "critic's best": float(values.gather(1, critic.argmax(dim=1, keepdim=True)).mean()),
        "gap": float((critic.max(dim=1).values - at_actor).mean()),
    }


@th.no_grad()
def played(
    policy: EmbeddingTD3Policy,
    recommender: NGramRecommenderEnv,
    seed: int,
    episodes: int,
    critic_contexts: int,
    index: ApproximateIndex | None = None,
) -> dict[str, float]:
    """
    :param index: As :func:`trace`'s
    :return: ``policy`` played on ``episodes`` of the evaluation's episodes of ``seed``: the module's
        played fields (``played best`` over every distinct visited context, the critic's over the
        first ``critic_contexts`` of them)
    """
    visited: dict[tuple[int, ...], np.ndarray] = {}  # each distinct context's acceptance, in visiting order
    steps = 0

    def act(env: NGramRecommenderEnv) -> int:
        nonlocal steps
        steps += 1
        context = tuple(env.context)
        if context not in visited:
            visited[context] = env.acceptance_probabilities()
        return int(policy.predict_discrete(env.model.observations(np.asarray(context)), deterministic=True, index=index))

    outcome = evaluate_policy_returns(recommender, act, seed, episodes)
    contexts = list(visited)[:critic_contexts]
    observations = th.as_tensor(recommender.model.observations(np.asarray(contexts)), dtype=th.float32)
    acceptance = th.as_tensor(np.stack([visited[context] for context in contexts]), dtype=th.float32)
    critic = critic_item_values(policy, observations.to(policy.device)).cpu()
    return {
        "played return": outcome["return"],
        "played followed": outcome["followed"],
        "played contexts": len(visited) / steps,
        "played best": float(np.mean([chances.max() for chances in visited.values()])),
        "played critic rank": defined_mean(rank_correlation(critic, acceptance)),
        "played critic's best": float(acceptance.gather(1, critic.argmax(dim=1, keepdim=True)).mean()),
    }


class CriticTrace(PeriodicRecorder):
    """
    :func:`trace` after the warm start (the callbacks before this one in the list) and every
    ``every`` env steps, and :func:`played` (with a ``recommender``), written to ``csv_path`` as it goes.

    :param pool: The contexts, paid Q*
    :param every: Env steps between traces
    :param csv_path: Where to write the traces, one row each
    :param critic_contexts: Contexts of the pool (and of the played episodes) whose every item the critic scores
    :param recommender: The env to play the evaluation's episodes on (its own instance); ``None``: the pool only
    :param seed: The evaluation's seed, whose episodes are played
    :param played_episodes: How many of them
    """

    def __init__(
        self,
        pool: ContextPool,
        every: int,
        csv_path: Path,
        critic_contexts: int = 64,
        recommender: NGramRecommenderEnv | None = None,
        seed: int = 0,
        played_episodes: int = 20,
    ):
        super().__init__(every, csv_path, at_start=True)
        self.pool, self.critic_contexts = pool, critic_contexts
        self.recommender, self.seed, self.played_episodes = recommender, seed, played_episodes

    def _on_training_start(self) -> None:
        policy = self.model.policy
        if not isinstance(policy, EmbeddingTD3Policy) or isinstance(policy.observation_space, spaces.Dict):
            name = type(policy).__name__
            raise TypeError(f"CriticTrace traces a DPG-RA policy of flat observations (ddpg-pgra, td3-pgra), got {name}.")
        super()._on_training_start()

    def record(self) -> dict[str, float]:
        """:return: One trace's row"""
        policy = self.model.policy
        assert isinstance(policy, EmbeddingTD3Policy)  # checked when training started
        training = policy.training
        policy.set_training_mode(False)
        try:
            index = getattr(self.model.get_env(), "approximate_index", None)  # as the evaluation deploys
            row = {"timesteps": float(self.num_timesteps), **trace(policy, self.pool, self.critic_contexts, index)}
            if self.recommender is not None:
                row |= played(policy, self.recommender, self.seed, self.played_episodes, self.critic_contexts, index)
        finally:
            policy.set_training_mode(training)
        return row


def traced_run(env: str, algorithm: str, seed: int, args: argparse.Namespace, overrides: dict) -> pd.DataFrame:
    """:return: The run's traces beside its evaluation's return at the same steps (``return``), run into ``args.output``"""
    config = resolve(env, algorithm, overrides)
    recommender = gym.make(config.env_id, **config.env_kwargs).unwrapped  # the env the run trains on, overrides too
    if not isinstance(recommender, NGramRecommenderEnv):
        raise ValueError(f"{env} is not a recommender: the trace reads the user model of NGramRecommenderEnv.")
    run_dir = Path(args.output) / "runs" / run_name(config.env, config.algorithm, seed)
    if (run_dir / "result.json").exists():  # run_one would skip it, untraced
        raise SystemExit(f"{run_dir} holds a finished run: trace into another --output.")
    pool = context_pool(recommender, args.contexts, seed)
    probe = CriticTrace(
        pool, args.eval_freq, run_dir / TRACE_FILE, args.critic_contexts, recommender, seed, args.played_episodes
    )
    run_one(config, seed, args.steps, args.eval_freq, args.eval_episodes, Path(args.output), probes=[probe])
    traces = pd.read_csv(run_dir / TRACE_FILE)
    curve = pd.read_csv(run_dir / "eval.csv")[["timesteps", "mean_return"]].rename(columns={"mean_return": "return"})
    return curve.merge(traces, on="timesteps", how="right").assign(env=env, algorithm=algorithm, seed=seed)


def report(frame: pd.DataFrame) -> str:
    """:return: A markdown table of every trace, one row per run and step"""
    columns = ["env", "algorithm", "seed", "timesteps", "return", *FIELDS]
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for _, row in frame[columns].iterrows():
        cells = [str(row[column]) if column in ("env", "algorithm", "seed") else f"{row[column]:.3g}" for column in columns]
        cells[3] = f"{int(row['timesteps']):,}"
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog=f"python -m {__package__}.dpg_trace", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--envs", nargs="+", default=["tutorials-choice-norepeat-sigma8-followed"])
    parser.add_argument("--algos", nargs="+", choices=["ddpg-pgra", "td3-pgra"], default=["ddpg-pgra"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--eval-freq", type=int, default=10_000, help="env steps between evaluations and traces")
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--contexts", type=int, default=1000, help="contexts of the pool, drawn from the log")
    parser.add_argument("--critic-contexts", type=int, default=64, help="contexts whose every item the critic scores")
    parser.add_argument("--played-episodes", type=int, default=20, help="of the evaluation's episodes, played per trace")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="a run setting, as the benchmark's --set")  # fmt: skip
    parser.add_argument("--output", type=Path, default=Path("benchmark-results/dpg_trace"))
    args = parser.parse_args(argv)
    if args.critic_contexts > args.contexts:
        parser.error(f"--critic-contexts ({args.critic_contexts}) must not exceed --contexts ({args.contexts}).")
    overrides = dict(parse_override(text) for text in args.overrides)
    frames = [traced_run(env, algo, seed, args, overrides) for env in args.envs for algo in args.algos for seed in args.seeds]
    table = report(pd.concat(frames, ignore_index=True))
    (args.output / "dpg_trace.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()

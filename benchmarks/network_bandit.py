"""
Across contexts, through one network (``python -m benchmarks.network_bandit``): does a Gaussian over
a table generalise from the contexts it sampled to others as well as a softmax over the items does?

:mod:`benchmarks.bandit_budget` gave every context its own parameters. Here both policies are the
benchmark's network of the context's observation (SB3's 64 × 64 tanh MLP, or ``--net-arch``'s
widths; its orthogonal initialisation), so that what one context's samples teach reaches other
contexts only through shared weights, as in A2C: a softmax head over the items (vanilla A2C), or a
tanh-squashed mean in the table's box with a fixed std, mapped to the nearest row (PG-RA). Contexts
are drawn from the log and paid exactly Q*(c, r) under the env's known user model, rescaled per
context to 0 for the mean item and 1 for the best: no value is estimated and no credit is assigned
over time. Each step draws a batch of training contexts and a few samples in each, with the same
estimator (a per-context mean baseline) and optimiser (Adam, at the best of the same rates by the
training contexts' expected value) for both. With ``--payment sampled`` a sample pays one response
of the user drawn from the env's model, followed or ignored, valued under the optimal continuation:
Q* in expectation, with the noise of a learner's single step but no error of a critic. With
``--payment reward`` (the ``-followed`` domains only) a sample pays the step's own reward instead, 1
if the drawn response follows the recommendation and 0 if not, unscaled: what A2C sees at γ = 0.
With ``--baseline critic`` the baseline is a value network of the context instead (SB3's separate
critic, of the policy's widths, trained beside the policy on the squared error to what each sample
was paid, weighted 0.5 as A2C's ``vf_coef``), so that one sample per context learns, as A2C sees
each state once. The deployed policy (the softmax's mode; the mean's nearest row) is scored on the
training contexts and on a held-out draw from the log, and played in the env itself on the first
``--episodes`` of the benchmark evaluation's episodes of ``--seed`` (those of RL runs with
``--eval-episodes`` as many), where the states are the ones the policy's own recommendations lead
to, not the log's. With ``--optimiser a2c`` both learn with A2C's own optimiser instead of Adam:
SB3's RMSprop (alpha 0.99, eps 1e-5) and the whole gradient clipped to norm 0.5.

Each parameterisation also has a supervised twin at the same steps: cross-entropy on each context's
best item, or the mean regressed onto the best item's row. With exact labels and no sampling
noise, it bounds what that head can represent through this network; the gap between a twin and
its policy gradient is what the sampled gradient costs.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn

import sb3_pgra  # noqa: F401 (registers the envs)
from sb3_pgra import NGramRecommenderEnv
from sb3_pgra.envs.planning import planned_outcome_values
from sb3_pgra.envs.responses import context_rows, logged_contexts, next_item_probabilities
from sb3_pgra.envs.transfer import RETURN_TOLERANCE

from .bandit_budget import (
    EXPECTED_SAMPLES,
    add_bandit_arguments,
    bandit_recommender,
    bandit_tables,
    nearest,
    run_bandit,
    tables_by_env,
)
from .gaussian_reach import scaled_values
from .references import evaluate_policy_returns, most_likely_next

LEARNERS = ("softmax", "gaussian")
TRAININGS = ("policy gradient", "supervised")
NET_ARCH = (64, 64)  # SB3's ActorCriticPolicy default, the benchmark's on the recommenders
BASELINES = ("context-mean", "critic")
VALUE_COEF = 0.5  # A2C's vf_coef
OPTIMISERS = ("adam", "a2c")
A2C_MAX_GRAD_NORM = 0.5  # A2C's max_grad_norm
RANKS = (1, 2, 5, 10, 20, 50)  # how far down each context's items a near miss still pays, on the held-out contexts


@dataclass
class ContextPool:
    """Contexts drawn from the log: their observations, scaled Q* and the log's most likely next item"""

    observations: th.Tensor  # (n, observation size)
    values: th.Tensor  # (n, K) scaled Q*
    modal: th.Tensor  # (n,)
    keys: list[tuple[int, ...]]  # the contexts' tokens, to tell held-out contexts never trained on
    followed: th.Tensor  # (n, K) a followed recommendation's value, on Q*'s scale (planned_outcome_values)
    ignored: th.Tensor  # (n, K) an ignored one's
    acceptance: th.Tensor  # (n, K)

    def take(self, index: th.Tensor | slice) -> ContextPool:
        """:return: The contexts ``index`` picks (a slice or a tensor of indices)"""
        keys = self.keys[index] if isinstance(index, slice) else [self.keys[i] for i in index.tolist()]
        tensors = (self.observations, self.values, self.modal)
        outcomes = (self.followed, self.ignored, self.acceptance)
        return ContextPool(*(tensor[index] for tensor in tensors), keys, *(tensor[index] for tensor in outcomes))

    def paid(self, actions: th.Tensor, payment: str) -> th.Tensor:
        """
        :param actions: ``(n, samples)`` items recommended in these contexts
        :param payment: ``"exact"``: Q*; ``"sampled"``: one response of the user drawn, its value under the
            optimal continuation (Q* in expectation, as a learner's single step sees it); ``"reward"``: that
            response's own reward under ``reward="followed"`` (1 if followed, else 0)
        """
        if payment == "exact":
            return self.values.gather(1, actions)
        followed = th.rand(actions.shape) < self.acceptance.gather(1, actions)
        if payment == "reward":
            return followed.float()
        return th.where(followed, self.followed.gather(1, actions), self.ignored.gather(1, actions))


def context_pool(recommender: NGramRecommenderEnv, n_contexts: int, seed: int) -> ContextPool:
    """:return: ``n_contexts`` contexts drawn from the log (with replacement, as the log's clicks see them), paid Q*"""
    model = recommender.model
    contexts = logged_contexts(model, n_contexts, np.random.default_rng(seed))
    outcomes = planned_outcome_values(recommender, contexts, recommender.gamma, RETURN_TOLERANCE)
    q = outcomes.acceptance * outcomes.followed + (1.0 - outcomes.acceptance) * outcomes.ignored
    modal = next_item_probabilities(model.ngram, context_rows(model.ngram, contexts)).argmax(axis=1)
    observations = th.as_tensor(model.observations(np.asarray(contexts)), dtype=th.float32)
    keys = [tuple(context) for context in contexts]
    followed, ignored = scaled_values(outcomes.followed, by=q), scaled_values(outcomes.ignored, by=q)
    acceptance = th.as_tensor(outcomes.acceptance, dtype=th.float32)
    return ContextPool(observations, scaled_values(q), th.as_tensor(modal), keys, followed, ignored, acceptance)


def policy_network(
    observation_size: int, outputs: int, head_gain: float = 0.01, net_arch: tuple[int, ...] = NET_ARCH
) -> nn.Sequential:
    """
    :param head_gain: The last layer's orthogonal gain: SB3's 0.01 for an action head, 1 for the value head
    :param net_arch: The hidden layers' widths
    :return: SB3's actor (or critic) network and its head: tanh MLP, orthogonal weights (gain √2)
    """
    network = nn.Sequential(*create_mlp(observation_size, outputs, list(net_arch), activation_fn=nn.Tanh))
    layers = [module for module in network if isinstance(module, nn.Linear)]
    for layer in layers[:-1]:
        ActorCriticPolicy.init_weights(layer, gain=np.sqrt(2))
    ActorCriticPolicy.init_weights(layers[-1], gain=head_gain)
    return network


def loss_of(
    learner: str,
    training: str,
    head: th.Tensor,
    batch: ContextPool,
    rows: th.Tensor | None,
    args: argparse.Namespace,
    critic: th.Tensor | None = None,
) -> th.Tensor:
    """
    :param rows: The table the Gaussian's mean maps through (``None`` for the softmax, which reads none)
    :param critic: ``(contexts,)`` the value network's predictions, the baseline (``None``: each context's
        mean of its samples)
    :return: One step's loss on a batch of contexts' head outputs (logits, or the pre-tanh means), with the
        critic's squared error where there is one
    """
    best, samples, std = batch.values.argmax(1), args.samples, args.std
    if learner == "softmax":
        if training == "supervised":
            return nn.functional.cross_entropy(head, best)
        distribution = th.distributions.Categorical(logits=head)
        actions = distribution.sample((samples,)).T  # (contexts, samples)
        log_prob = distribution.log_prob(actions.T).T
    else:
        mean = th.tanh(head)
        if training == "supervised":
            return ((mean - rows[best]) ** 2).sum(1).mean()
        embeddings = mean.detach()[:, None] + std * th.randn(*mean.shape[:1], samples, mean.shape[1])
        actions = nearest(rows)(embeddings.reshape(-1, rows.shape[1])).reshape(-1, samples)
        log_prob = th.distributions.Normal(mean[:, None], std).log_prob(embeddings).sum(-1)
    sampled = batch.paid(actions, args.payment)
    if critic is None:
        return -((sampled - sampled.mean(1, keepdim=True)) * log_prob).mean()
    advantage = sampled - critic.detach()[:, None]
    return -(advantage * log_prob).mean() + VALUE_COEF * ((sampled - critic[:, None]) ** 2).mean()


def trained_network(
    learner: str, training: str, pool: ContextPool, rows: th.Tensor | None, args: argparse.Namespace, steps: int, lr: float
) -> nn.Sequential:
    """:return: The policy network after ``steps`` of ``args.optimiser``, each on ``args.batch`` contexts from ``pool``"""
    th.manual_seed(args.seed)
    outputs = pool.values.shape[1] if learner == "softmax" else rows.shape[1]
    network = policy_network(pool.observations.shape[1], outputs, net_arch=tuple(args.net_arch))
    critic = None
    if training == "policy gradient" and args.baseline == "critic":
        critic = policy_network(pool.observations.shape[1], 1, head_gain=1.0, net_arch=tuple(args.net_arch))
    parameters = [*network.parameters(), *(critic.parameters() if critic is not None else ())]
    if args.optimiser == "a2c":  # A2C's defaults: RMSprop(alpha=0.99, eps=1e-5), as SB3's A2C builds it
        optimiser: th.optim.Optimizer = th.optim.RMSprop(parameters, lr=lr, alpha=0.99, eps=1e-5, weight_decay=0)
    else:
        optimiser = th.optim.Adam(parameters, lr=lr)
    for _ in range(steps):
        batch = pool.take(th.randint(len(pool.keys), (args.batch,)))
        predicted = None if critic is None else critic(batch.observations)[:, 0]
        loss = loss_of(learner, training, network(batch.observations), batch, rows, args, predicted)
        optimiser.zero_grad()
        loss.backward()
        if args.optimiser == "a2c":
            nn.utils.clip_grad_norm_(parameters, A2C_MAX_GRAD_NORM)
        optimiser.step()
    return network


def deployed_items(learner: str, head: th.Tensor, rows: th.Tensor | None) -> th.Tensor:
    """:return: ``(n,)`` the items a batch of head outputs deploys: the softmax's mode, or the tanh mean's nearest row"""
    return head.argmax(1) if learner == "softmax" else nearest(rows)(th.tanh(head))


@th.no_grad()
def scored(learner: str, network: nn.Sequential, pool: ContextPool, rows: th.Tensor | None, std: float) -> dict[str, float]:
    """
    :return: The deployed item's value (the mode; the mean's nearest row), the chance it is followed (``acceptance``)
        and the policy's expected value, each averaged over ``pool``
    """
    head = network(pool.observations)
    deployed = deployed_items(learner, head, rows)
    if learner == "softmax":
        expected = (th.softmax(head, 1) * pool.values).sum(1)
    else:
        mean = th.tanh(head)
        n, d = mean.shape
        samples = nearest(rows)((mean[:, None] + std * th.randn(n, EXPECTED_SAMPLES, d)).reshape(-1, d)).reshape(n, -1)
        expected = pool.values.gather(1, samples).mean(1)
    value, acceptance = (float(table.gather(1, deployed[:, None]).mean()) for table in (pool.values, pool.acceptance))
    return {"deployed": value, "acceptance": acceptance, "expected": float(expected.mean())}


@th.no_grad()
def played_in_env(
    learner: str,
    network: nn.Module,
    rows: th.Tensor | None,
    recommender: NGramRecommenderEnv,
    seen: set[tuple[int, ...]],
    seed: int,
    episodes: int,
) -> dict[str, float]:
    """
    :param seen: The training contexts
    :return: The deployed policy played in the env on the benchmark evaluation's episodes of ``seed``: its mean
        ``env return``; ``env followed``, the share of its recommendations followed; ``env best acceptance``, the
        mean over the states it visits of the largest chance any item is followed there; ``env unseen``, the share
        of those states that are not among ``seen``
    """
    visited, best = [], []

    def policy(env: NGramRecommenderEnv) -> int:
        visited.append(env.context)
        best.append(float(env.acceptance_probabilities().max()))
        observation = th.as_tensor(env.model.observations(np.asarray(env.context)), dtype=th.float32)
        return int(deployed_items(learner, network(observation[None]), rows)[0])

    played = evaluate_policy_returns(recommender, policy, seed, episodes)
    unseen = sum(context not in seen for context in visited) / len(visited)
    return {
        "env return": played["return"],
        "env followed": played["followed"],
        "env best acceptance": float(np.mean(best)),
        "env unseen": unseen,
    }


def best_network(
    learner: str,
    training: str,
    pools: tuple[ContextPool, ContextPool],
    rows: th.Tensor | None,
    args: argparse.Namespace,
    budget: int,
    recommender: NGramRecommenderEnv | None = None,
) -> dict[str, float]:
    """
    :param recommender: The env the chosen network plays ``args.episodes`` in (:func:`played_in_env`); ``None``: none
    :return: At the rate whose training contexts' expected value is highest: the deployed value on the training and
        held-out contexts, the held-out deployed item's acceptance, that rate and expected value, and where it was
        played, :func:`played_in_env`'s ``env ...`` keys
    """
    steps = budget // (args.batch * args.samples)
    training_pool, held_out = pools
    runs, networks = [], []
    for lr in args.lrs:
        network = trained_network(learner, training, training_pool, rows, args, steps, lr)
        on_training = scored(learner, network, training_pool, rows, args.std)
        on_held_out = scored(learner, network, held_out, rows, args.std)
        train, held = on_training["deployed"], on_held_out["deployed"]
        run = {"train": train, "held out": held, "held out acceptance": on_held_out["acceptance"], "lr": lr}
        runs.append(run | {"expected": on_training["expected"]})
        networks.append(network)
    chosen = max(range(len(runs)), key=lambda index: runs[index]["expected"])
    if recommender is None or not args.episodes:
        return runs[chosen]
    seen = set(training_pool.keys)
    return runs[chosen] | played_in_env(learner, networks[chosen], rows, recommender, seen, args.seed, args.episodes)


def ranked_items(pool: ContextPool, ranks: tuple[int, ...] = RANKS) -> dict[str, float]:
    """
    :return: For each ``k`` of ``ranks`` up to the number of items, the mean scaled Q* of the contexts' ``k``-th best
        items and their acceptance
    """
    order = pool.values.argsort(1, descending=True)
    ranked = {}
    for rank in (rank for rank in ranks if rank <= pool.values.shape[1]):
        items = order[:, rank - 1 : rank]
        ranked[f"rank {rank} value"] = float(pool.values.gather(1, items).mean())
        ranked[f"rank {rank} acceptance"] = float(pool.acceptance.gather(1, items).mean())
    return ranked


def modal_value(pool: ContextPool) -> float:
    """:return: The value of recommending the log's most likely next item, the log-only reference"""
    return float(pool.values.gather(1, pool.modal[:, None]).mean())


def measure_env(env: str, tables: list[tuple[str, np.ndarray]], args: argparse.Namespace) -> list[dict]:
    """:return: One record per table and budget: every learner's and training's scores, beside the log's reference"""
    recommender = bandit_recommender(env)
    tables = bandit_tables(recommender.model, tables)
    pool = context_pool(recommender, args.contexts + args.held_out, args.seed)
    pools = pool.take(slice(0, args.contexts)), pool.take(slice(args.contexts, args.contexts + args.held_out))
    seen = set(pools[0].keys)
    unseen = sum(key not in seen for key in pools[1].keys) / max(len(pools[1].keys), 1)
    references = {"modal train": modal_value(pools[0]), "modal held out": modal_value(pools[1]), "held out unseen": unseen}
    references |= {f"held out {key}": value for key, value in ranked_items(pools[1]).items()}
    if args.episodes:  # the log's most likely next item, played on the same episodes as the learners
        played = evaluate_policy_returns(recommender, most_likely_next, args.seed, args.episodes)
        references["modal env return"] = played["return"]
    settings = {
        "net arch": list(args.net_arch),
        "payment": args.payment,
        "baseline": args.baseline,
        "optimiser": args.optimiser,
        "samples per context": args.samples,
    }
    records = []
    softmax = {  # the softmax reads no table: trained once per budget, reported beside every table
        (budget, training): best_network("softmax", training, pools, None, args, budget, recommender)
        for budget in args.budgets
        for training in TRAININGS
    }
    for name, table in tables:
        rows = th.as_tensor(table, dtype=th.float32)
        for budget in args.budgets:
            record: dict = {"env": env, "table": name, "budget": budget, **settings, **references}
            for training in TRAININGS:
                gaussian = best_network("gaussian", training, pools, rows, args, budget, recommender)
                for learner, best in (("softmax", softmax[budget, training]), ("gaussian", gaussian)):
                    record.update({f"{learner} {training} {key}": value for key, value in best.items()})
            records.append(record)
            print(report([record]).splitlines()[-1], flush=True)
    return records


def report(records: list[dict]) -> str:
    """
    :return: A markdown table: per env, table and budget, each learner's deployed value on training / held-out contexts
        (its rate), and where it was played in the env, its return there
    """
    # each learner's cell: deployed value on training / held-out contexts, then "; env R" where it was played in the env
    header = ["env", "table", "payment", "baseline (samples per context), optimiser, network", "samples"]
    header += ["log's most likely next item", *(f"{learner} {training}" for learner in LEARNERS for training in TRAININGS)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for record in records:
        cells = [
            record["env"],
            record["table"],
            record["payment"],
            f"{record['baseline']} ({record['samples per context']}), {record['optimiser']}, "
            + "×".join(map(str, record["net arch"])),
        ]
        cells.append(f"{record['budget']:,}")
        cells.append(f"{record['modal train']:.2f} / {record['modal held out']:.2f}" + in_env(record, "modal"))
        for learner in LEARNERS:
            for training in TRAININGS:
                key = f"{learner} {training}"
                cell = f"{record[f'{key} train']:.2f} / {record[f'{key} held out']:.2f} ({record[f'{key} lr']:g})"
                cells.append(cell + in_env(record, key))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def in_env(record: dict, key: str) -> str:
    """:return: ``"; env R"``, the return of ``key``'s policy played in the env, or nothing where it was not played"""
    return f"; env {record[f'{key} env return']:.2f}" if f"{key} env return" in record else ""


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.network_bandit", description=__doc__)
    add_bandit_arguments(parser, lrs=[1e-3, 3e-3, 1e-2, 3e-2], output=Path("benchmark-results/network_bandit"))
    parser.add_argument("--budgets", nargs="+", type=int, default=[32768, 131072, 524288], help="samples in all")
    parser.add_argument("--batch", type=int, default=32, help="contexts per step")
    parser.add_argument("--samples", type=int, default=8, help="samples per context and step")
    parser.add_argument("--contexts", type=int, default=4096, help="training contexts drawn from the log")
    parser.add_argument("--held-out", type=int, default=1024, help="held-out contexts drawn from the log")
    parser.add_argument(
        "--net-arch", nargs="+", type=int, default=list(NET_ARCH), help="the policy's (and critic's) hidden widths"
    )
    parser.add_argument(
        "--episodes", type=int, default=100, help="the evaluation's episodes each chosen policy plays in the env (0: none)"
    )
    parser.add_argument(
        "--payment",
        choices=["exact", "sampled", "reward"],
        default="exact",
        help="Q*; one response of the user drawn per sample, valued by Q*; or that response's own reward (-followed only)",
    )
    parser.add_argument(
        "--optimiser", choices=OPTIMISERS, default="adam", help="Adam, or A2C's RMSprop with its gradient clipped to norm 0.5"
    )
    parser.add_argument(
        "--baseline", choices=BASELINES, default="context-mean", help="each context's mean of its samples, or a value network"
    )
    args = parser.parse_args(argv)
    if args.episodes < 0:
        parser.error(f"--episodes {args.episodes}: the episodes to play in the env, 0 or more (0 plays none).")
    if args.baseline == "context-mean" and args.samples < 2:  # one sample's mean is itself: every advantage 0
        parser.error(
            f"--baseline context-mean with --samples {args.samples} learns nothing: a context's mean of one sample is that"
            " sample, so every advantage is 0. Use --samples 2 or more, or --baseline critic."
        )
    per_step = args.batch * args.samples
    partial = [budget for budget in args.budgets if budget % per_step]
    if partial:  # before Q* plans (a minute), not after
        parser.error(f"--budgets {partial} are not whole numbers of steps of --batch × --samples = {per_step}.")
    if args.payment == "reward":  # every env before any Q* plans, not one after another's results
        paid_otherwise = {
            env: reward for env in tables_by_env(args) if (reward := bandit_recommender(env).reward) != "followed"
        }
        if paid_otherwise:
            parser.error(
                "--payment reward pays 1 for a followed recommendation and 0 otherwise, the reward of the -followed domains;"
                f" {', '.join(f'{env} pays reward={reward!r}' for env, reward in paid_otherwise.items())}."
                " Use --payment sampled there."
            )
    run_bandit(args, measure_env, report, "network_bandit")


if __name__ == "__main__":
    main()

"""
How closely a policy head can clone the log's mode (``python -m benchmarks.clone_capacity``): the
warm start's agreement with its own targets on a recommender's logged states, along a ladder of
heads from vanilla's softmax to PG-RA's Gaussian mean regressed onto the fitted table. Each head
is fitted as ``BehaviourCloningCallback(targets="mode")`` fits: the log's most frequent click in
each distinct logged state, a 64 x 64 tanh network, Adam at 1e-3, minibatches of 256.

- ``softmax``: the benchmark's ``a2c`` policy, through the callback itself, and ``softmax, by
  hand``: the same network built here (the control of the hand-built heads below);
- ``softmax, rank d``: the same body, its logits through a ``d``-unit linear layer (vanilla's head
  with PG-RA's bottleneck);
- ``distance to free rows, d``: logits ``-||tanh(mu) - tanh(w_a)||^2``, the rows fitted with the
  policy (PG-RA's geometry, with rows placed for the clone);
- ``PG-RA``: the benchmark's ``a2c-pgra`` policy after its initial phase, its mean regressed onto
  the fitted table's rows, through the callback itself; and ``PG-RA, rows fitted too``: the same
  policy fitted by ``BehaviourCloningCallback(fit_rows=True)``, the cross-entropy over its mean's
  distances to the rows, which moves the rows from where the initial phase put them.
"""

from __future__ import annotations

import argparse
import json
from functools import partial
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import cast

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from torch import nn

import sb3_pgra  # noqa: F401 (registers the envs)
from sb3_pgra.behaviour_cloning import BehaviourCloningCallback, agreement_with, modal_actions

from .config import resolve
from .runner import build_model

HIDDEN = 64  # SB3's default actor net_arch, the benchmark's for both learners
BATCH, LEARNING_RATE = 256, 1e-3  # BehaviourCloningCallback's defaults


class StopAtStart(BaseCallback):
    """
    Ends ``learn`` at its first env step (one step of each env), after the callbacks before it ran
    their training start: no RL update.
    """

    def _on_step(self) -> bool:
        return False


def callback_clone(
    env: str, algorithm: str, seed: int, logged: int, epochs: int, embedding_dim: int, fit_rows: bool = False
) -> tuple[dict, np.ndarray, np.ndarray, int]:
    """
    :return: The benchmark's ``algorithm`` cloned by its own ``BehaviourCloningCallback`` (after the
        initial phase, for PG-RA; with ``fit_rows``, its rows fitted too): its loss, agreement with
        the modal targets, their number of states and the RL updates before the measure (none); the
        targets' states and ids; and the number of actions
    """
    overrides = {
        "behaviour_cloning": logged,
        "behaviour_cloning_targets": "mode",
        "behaviour_cloning_epochs": epochs,
        "behaviour_cloning_fit_rows": fit_rows,
        "embedding_dim": embedding_dim,
        "pgra.logged_transitions": logged,  # the initial phase's too (a learner without a table ignores it)
    }
    config = resolve(env, algorithm, overrides)
    with TemporaryDirectory() as tensorboard:
        model, callbacks = build_model(config, seed, Path(tensorboard))
        model.learn(1, callback=[*callbacks, StopAtStart()])
        model.logger.close()
    cloning = next(callback for callback in callbacks if isinstance(callback, BehaviourCloningCallback))
    states, modes = modal_targets(cast(np.ndarray, cloning.transitions.observations), cloning.transitions.actions)
    policy = model.policy
    agreement = agreement_with(policy, th.as_tensor(states, device=policy.device), th.as_tensor(modes, device=policy.device))
    record = {"loss": cloning.stats["loss"], "agreement": agreement, "states": len(modes), "updates": model._n_updates}
    table = getattr(policy, "action_representation", None)
    n_actions = table.n_actions if table is not None else int(cast(spaces.Discrete, model.action_space).n)
    return record, states, modes, n_actions


def modal_targets(observations: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:return: :func:`~sb3_pgra.behaviour_cloning.modal_actions` as float32 states and int64 ids"""
    states, modes = modal_actions(np.asarray(observations), np.asarray(actions))
    return states.astype(np.float32), modes.astype(np.int64)


class CloneHead(nn.Module):
    """
    A 64 x 64 tanh body and one of two heads over ``n_actions`` logits: a softmax through a ``rank``-unit
    linear layer (none with ``rank=None``), or negative squared distances from ``tanh`` of a ``rank``-D
    output to free ``tanh`` rows. Initialised as SB3's ``ActorCriticPolicy`` (orthogonal, gain sqrt(2)
    in the body, 0.01 in the layer that outputs the action or the mean), so that the heads differ from
    the benchmark's policies in their head alone.

    :param n_inputs: Observation size
    :param n_actions: Number of actions
    :param rank: The bottleneck's width, or the rows' dimension
    :param distance: Distance logits (else a low-rank softmax)
    """

    def __init__(self, n_inputs: int, n_actions: int, rank: int | None, distance: bool):
        super().__init__()
        self.body = nn.Sequential(nn.Linear(n_inputs, HIDDEN), nn.Tanh(), nn.Linear(HIDDEN, HIDDEN), nn.Tanh())
        self.body.apply(partial(BasePolicy.init_weights, gain=np.sqrt(2)))
        self.distance = distance
        if distance:
            assert rank is not None
            self.mean = nn.Linear(HIDDEN, rank)
            BasePolicy.init_weights(self.mean, gain=0.01)
            self.raw_rows = nn.Parameter(th.randn(n_actions, rank) * 0.5)
        else:
            layers = [nn.Linear(HIDDEN, n_actions)] if rank is None else [nn.Linear(HIDDEN, rank), nn.Linear(rank, n_actions)]
            BasePolicy.init_weights(layers[-1], gain=0.01)
            self.logits = nn.Sequential(*layers)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        hidden = self.body(observations)
        if not self.distance:
            return self.logits(hidden)
        mean, rows = th.tanh(self.mean(hidden)), th.tanh(self.raw_rows)
        return 2 * mean @ rows.T - rows.pow(2).sum(1) - mean.pow(2).sum(1, keepdim=True)


def head_clone(
    states: np.ndarray, modes: np.ndarray, n_actions: int, rank: int | None, distance: bool, epochs: int, seed: int
) -> dict:
    """:return: A :class:`CloneHead` fitted by cross-entropy onto the modal targets: its last epoch's loss and agreement"""
    th.manual_seed(seed)
    head = CloneHead(states.shape[1], n_actions, rank, distance)
    optimizer = th.optim.Adam(head.parameters(), lr=LEARNING_RATE)
    observations, targets = th.as_tensor(states), th.as_tensor(modes)
    generator, losses = th.Generator().manual_seed(seed), list[float]()
    for _ in range(epochs):
        losses = []
        for batch in th.split(th.randperm(len(targets), generator=generator), BATCH):
            loss = F.cross_entropy(head(observations[batch]), targets[batch])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
    with th.no_grad():
        chosen = th.cat([head(observations[rows]).argmax(1) for rows in th.split(th.arange(len(targets)), 4096)])
    return {"loss": float(np.mean(losses)), "agreement": float((chosen == targets).float().mean())}


def ladder(env: str, seed: int, logged: int, epochs: int, dims: list[int]) -> list[dict]:
    """:return: One record per head of the module's ladder, on ``env``'s log"""
    softmax, states, modes, n_actions = callback_clone(env, "a2c", seed, logged, epochs, dims[0])
    # the heads fit the very targets the callback did
    by_hand = {
        "head": "softmax, by hand",
        "d": None,
        "states": len(modes),
        **head_clone(states, modes, n_actions, None, False, epochs, seed),
    }
    records = [{"head": "softmax", "d": None, **softmax}, by_hand]
    for d in dims:
        for distance, name in ((False, "softmax, rank d"), (True, "distance to free rows, d")):
            fitted = head_clone(states, modes, n_actions, d, distance, epochs, seed)
            records.append({"head": name, "d": d, "states": len(modes), **fitted})
        pgra, *_ = callback_clone(env, "a2c-pgra", seed, logged, epochs, d)
        records.append({"head": "PG-RA: mean regressed onto the fitted table", "d": d, **pgra})
        pgra_rows, *_ = callback_clone(env, "a2c-pgra", seed, logged, epochs, d, fit_rows=True)
        records.append({"head": "PG-RA, rows fitted too: cross-entropy over the table", "d": d, **pgra_rows})
    for record in records:
        record.update(env=env, seed=seed, epochs=epochs)
    return records


def markdown(records: list[dict]) -> str:
    """:return: The records as a markdown table"""
    lines = [
        "| env | seed | epochs | distinct states | head | d | loss (last epoch) | agreement with the log's mode |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        d = "" if r["d"] is None else r["d"]
        lines.append(
            f"| {r['env']} | {r['seed']} | {r['epochs']} | {r['states']:,} | {r['head']} | {d} | {r['loss']:.3f} "
            f"| {r['agreement']:.3f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.clone_capacity", description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=["tutorials-choice-norepeat-sigma0-followed"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--logged", type=int, default=100_000, help="logged transitions (the benchmark's behaviour_cloning)")
    parser.add_argument("--epochs", type=int, default=40)
    parser.add_argument("--dims", nargs="+", type=int, default=[16, 64], help="the bottleneck widths and table dimensions")
    parser.add_argument("--output", type=Path, default=Path("benchmark-results/clone_capacity"))
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    args.output.mkdir(parents=True, exist_ok=True)
    records = [
        record for env in args.envs for seed in args.seeds for record in ladder(env, seed, args.logged, args.epochs, args.dims)
    ]
    (args.output / "clone_capacity.json").write_text(json.dumps(records, indent=2))
    (args.output / "clone_capacity.md").write_text(markdown(records))
    print(markdown(records))


if __name__ == "__main__":
    main()

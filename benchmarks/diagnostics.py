"""
Measurements behind the defaults (``python -m benchmarks.diagnostics table|obstruction|exploration|box|recommender...``):

- ``table``: quality of the table after the initial phase alone (R² against the Maze's true
  displacements), loss, epochs and time, per Maze size and seed.
- ``obstruction``: the share of random-action transitions that do not show their action (blocked
  by a wall or the border, or moved off by the dynamics' noise), and the table fitted on all of
  them against on the others only.
- ``exploration``: where A2C + PG-RA goes before it has ever seen the goal: Maze cells visited per
  10k steps and goals reached, with raw positions vs the Fourier basis as state features; and
  how often undirected exploration (uniform actions, a zero-mean Gaussian in the embedding
  space) reaches the goal.
- ``box``: DDPG's exploration in the table's box (uniform warm-up, then clipped Gaussian noise),
  through the learned table vs the true displacements: the size of the actions it picks, how often
  such a random walk reaches the goal and how many Maze cells it visits.
- ``recommender``: returns of reference policies that read the user model (random, most likely
  next item, one-step greedy, planning optimum) on the recommender domains, to place the
  learners' returns (``benchmarks.references``), and how much of each return comes from
  recommending the item just clicked again.
- ``recommender-table``: the recommender table after the initial phase, from random actions (all
  transitions, or only the followed recommendations) or from the click log's transitions, and
  after online updates on all transitions vs the followed ones: loss, accuracy on held-out
  logged transitions, and how well the rows recover the synthetic items' structure.
- ``choice``: the choice-model user's calibration along its dial σ (b, β, how often random items
  and the most likely next item are followed) and the neighbour-transfer carry-over of each σ.
- ``echo``: the recommender table after the initial phase on the click log, on the plain env, on
  its ``echo_recommendation`` variant (the observation echoes the recommended id) and on that
  variant with ĝ reading the context only (``g_inputs``), with :func:`sb3_pgra.diagnostics.action_echo`'s
  verdict; and the tables that finished benchmark runs saved, against the items' latent structure.
- ``recommender-probe``: does a recommendation's value generalise to its neighbours in the learned
  table, as PG-RA assumes? The acceptance probability of the most likely next item, of its 10
  nearest rows and of random items. And can the policies express a good recommender: A2C + PG-RA's
  Gaussian mean regressed to the row of a reference policy's item (``--teacher``: the most likely
  next item, or one-step greedy), vanilla A2C's softmax fitted by cross-entropy (behaviour
  cloning, no RL), then played deterministically and sampled.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import A2C
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.utils import obs_as_tensor, set_random_seed

from sb3_pgra import (
    ActionRepresentation,
    ActionRepresentationCallback,
    FourierFeaturesExtractor,
    MultiInputPGRAPolicy,
    PGRAPolicy,
    VecActionEmbedding,
    neighbour_agreement,
    structure_r2,
)
from sb3_pgra.behaviour_cloning import clone_policy
from sb3_pgra.diagnostics import action_echo, nearest_rows
from sb3_pgra.envs.click_logs import DOMAINS, synthetic_item_structure
from sb3_pgra.envs.maze import SUB_STEP, SUB_STEPS
from sb3_pgra.envs.responses import logged_context_rows, next_item_probabilities
from sb3_pgra.envs.transfer import neighbour_transfer
from sb3_pgra.initial_phase import auto_initial_phase_steps
from sb3_pgra.trainer import RepresentationTrainer
from sb3_pgra.transitions import Transitions, collect_random_transitions, select_rows

from .config import RECOMMENDERS, env_id_for, env_kwargs_for, split_env_name
from .references import evaluate_policy_returns, most_likely_next, one_step_greedy, planned_policies, reference_policies


def fitted_model(
    n_actuators: int,
    seed: int,
    transitions: int | str = "fixed",
    temperature: float | str = 1.0,
    g_net_arch: tuple[int, ...] = (),
    given: Transitions | None = None,
    bit_rows: bool = False,
) -> tuple[A2C, ActionRepresentationCallback]:
    """
    :param bit_rows: Rows computed from the actions' actuator bits (``action_features``), not free
    :return: A2C + PG-RA on the Maze right after the initial phase (on ``given`` transitions instead, if any)
    """
    venv = make_vec_env(f"sb3_pgra/Maze{n_actuators}-v0", n_envs=8, seed=seed)
    features = venv.get_attr("actuator_bits", [0])[0] if bit_rows else None
    wrapper = VecActionEmbedding(
        venv, embedding_dim=2, temperature=temperature, g_net_arch=g_net_arch, action_features=features
    )
    model = A2C(PGRAPolicy, wrapper, seed=seed)
    steps = transitions if given is None else 0
    callback = ActionRepresentationCallback(
        initial_phase_steps=steps, initial_transitions=given, freeze=True, seed=seed, verbose=0
    )
    model.learn(1, callback=callback)
    return model, callback


def table_report(
    mazes: list[int],
    seeds: list[int],
    transitions: int | str,
    temperatures: list[float | str],
    g_net_arch: tuple[int, ...],
    bit_rows: bool = False,
) -> None:
    """
    Per Maze size, seed and softmax temperature: the initial phase's loss and time, the table's R²,
    its saturation (rows with a coordinate beyond ±0.95) and the mean displacement that uniform
    points of the box pick through it against through the true table (:func:`table_geometry`,
    from the callback's ``initial_phase_stats``; 20k points).
    """
    print("| actions | seed | τ | final τ | transitions | epochs | loss (uniform) | R² | rows beyond ±0.95 "
          "| box point's displacement: learned / true table | collect s | fit s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n in mazes:
        for seed in seeds:
            for temperature in temperatures:
                model, callback = fitted_model(n, seed, transitions, temperature, g_net_arch, bit_rows=bit_rows)
                print(table_row(f"2^{n}", seed, temperature, callback, model), flush=True)


def table_row(size: str, seed: int, temperature: float | str, callback: ActionRepresentationCallback, model: A2C) -> str:
    """:return: One row of the ``table`` report."""
    stats, representation = callback.initial_phase_stats, model.policy.action_representation
    final = representation.current_temperature()
    cells = [size, seed, temperature, f"{final:.3f}", int(stats["transitions"]), int(stats["epochs"]),
             f"{stats['loss']:.3f} ({stats['uniform_loss']:.3f})", f"{stats['structure_r2']:.3f}",
             f"{stats['rows_saturated']:.2f}", f"{stats['box_effect']:.2f} / {stats['box_effect_prior']:.2f}",
             f"{stats['collect_time_s']:.1f}", f"{stats['fit_time_s']:.1f}"]  # fmt: skip
    return "| " + " | ".join(map(str, cells)) + " |"


def obstruction_report(mazes: list[int], seeds: list[int], g_net_arch: tuple[int, ...]) -> None:
    """
    How many of the initial phase's random-action transitions do not show their action: they end
    more than 10% of the largest move away from where the action's displacement leads (a wall or
    the border in the way, or the dynamics' noise). "Did not move" counts the transitions with
    s' = s, including actions whose actuators cancel out. Then the table fitted with the learned
    τ on all of them against on those that show their action only.
    """
    print("| actions | seed | did not move | off the action's displacement | fitted on | τ | final τ | transitions | epochs "
          "| loss (uniform) | R² | rows beyond ±0.95 | box point's displacement: learned / true table "
          "| collect s | fit s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n in mazes:
        for seed in seeds:
            venv = make_vec_env(f"sb3_pgra/Maze{n}-v0", n_envs=8, seed=seed)
            data = collect_random_transitions(venv, auto_initial_phase_steps(2**n), np.random.default_rng(seed))
            nominal = venv.get_attr("action_displacements", [0])[0][data.actions] * SUB_STEP * SUB_STEPS
            moved = data.next_observations - data.observations
            shown = np.linalg.norm(moved - nominal, axis=1) <= 0.1 * SUB_STEP * SUB_STEPS
            still = float((np.abs(moved).max(axis=1) == 0).mean())
            for name, keep in (("all", np.ones_like(shown)), ("those showing it", shown)):
                given = Transitions(data.observations[keep], data.actions[keep], data.next_observations[keep])
                model, callback = fitted_model(n, seed, temperature="learned", g_net_arch=g_net_arch, given=given)
                row = table_row(f"2^{n}", seed, "learned", callback, model)
                print(
                    f"| 2^{n} | {seed} | {still:.3f} | {1 - shown.mean():.3f} | {name} " + row[row.index("| learned") :],
                    flush=True,
                )


class CoverageProbe(BaseCallback):
    """Counts distinct 0.1 × 0.1 Maze cells visited per ``window`` env steps, and goals reached."""

    def __init__(self, window: int = 10_000):
        super().__init__()
        self.window = window
        self.windows: list[tuple[int, int]] = []
        self._cells: set[tuple[int, int]] = set()
        self._goals = 0

    def _on_step(self) -> bool:
        self._cells.update((int(x * 10), int(y * 10)) for x, y in self.locals["new_obs"])
        self._goals += sum(bool(info.get("is_success")) for info in self.locals["infos"])
        if self.num_timesteps % self.window < self.training_env.num_envs:
            self.windows.append((len(self._cells), self._goals))
            self._cells = set()
        return True


def random_walk(n_actuators: int, sample_action: Callable[[], int], episodes: int) -> tuple[float, int]:
    """
    :return: The fraction of Maze episodes in which i.i.d. actions from ``sample_action`` reach the
        goal, and the number of distinct 0.1 × 0.1 cells (of 100) the episodes visit together
    """
    env = gym.make(f"sb3_pgra/Maze{n_actuators}-v0")
    successes, cells = 0, set()
    for episode in range(episodes):
        env.reset(seed=episode)
        terminated = truncated = False
        while not (terminated or truncated):
            (x, y), _, terminated, truncated, _ = env.step(sample_action())
            cells.add((int(x * 10), int(y * 10)))
        successes += terminated
    return successes / episodes, len(cells)


def undirected_success(n_actuators: int, sampler_name: str, episodes: int, seed: int) -> float:
    model, _ = fitted_model(n_actuators, seed)
    representation = model.policy.action_representation
    rng = np.random.default_rng(seed)
    samplers = {
        "uniform actions": lambda: int(rng.integers(2**n_actuators)),
        "N(0, 1.27²) embeddings": lambda: int(representation.map_to_actions(rng.normal(0, 1.27, (1, 2)))[0]),
    }
    return random_walk(n_actuators, samplers[sampler_name], episodes)[0]


def walk_through_table(
    table: ActionRepresentation, truth: np.ndarray, draw: Callable[[np.random.Generator], np.ndarray], seed: int, episodes: int
) -> tuple[float, float, int]:
    """
    :param table: The table embeddings are mapped through
    :param truth: The Maze's true displacements, one row per action
    :param draw: Draws one ``(1, 2)`` embedding
    :return: The mean true displacement of the actions that ``draw``'s embeddings pick, and
        :func:`random_walk`'s success and cells for episodes of them
    """
    n_actuators = int(np.log2(len(truth)))
    rng = np.random.default_rng(seed)
    chosen = table.map_to_actions(np.concatenate([draw(rng) for _ in range(5_000)])).numpy()
    success, cells = random_walk(n_actuators, lambda: int(table.map_to_actions(draw(rng))[0]), episodes)
    return float(np.linalg.norm(truth[chosen], axis=1).mean()), success, cells


def box_report(mazes: list[int], seeds: list[int], episodes: int) -> None:
    """
    DDPG explores inside the table's box ``[-1, 1]^2``: uniformly during its warm-up, then with
    Gaussian noise around the actor's output (near 0 at first), clipped to the box. Which actions
    does that reach through the learned table (after the initial phase) and through the
    true-displacement table (the ``ddpg-prior`` baseline), and how far do such random walks go?
    """
    samplers = {
        "uniform in the box": lambda rng: rng.uniform(-1, 1, (1, 2)),
        "N(0, 0.2²), clipped": lambda rng: np.clip(rng.normal(0, 0.2, (1, 2)), -1, 1),
        "N(0, 0.5²), clipped": lambda rng: np.clip(rng.normal(0, 0.5, (1, 2)), -1, 1),
    }
    print("| actions | table | seed | embeddings | mean displacement of the actions | random-walk success | cells (of 100) |")
    print("|---|---|---|---|---|---|---|")
    for n in mazes:
        for seed in seeds:
            model, _ = fitted_model(n, seed)
            truth = model.get_env().get_attr("action_displacements", [0])[0]
            learned = model.policy.action_representation
            prior = ActionRepresentation(learned.observation_space, 2**n, 2, initial_embeddings=truth / np.abs(truth).max())
            for name, table in (("learned", learned), ("true displacements", prior)):
                for embeddings, draw in samplers.items():
                    displacement, success, cells = walk_through_table(table, truth, draw, seed, episodes)
                    row = f"| 2^{n} | {name} | {seed} | {embeddings} | {displacement:.2f} | {success:.3f} | {cells} |"
                    print(row, flush=True)


def exploration_report(n_actuators: int, steps: int, seeds: list[int], episodes: int) -> None:
    print(f"Undirected exploration on 2^{n_actuators} actions ({episodes} episodes):")
    for name in ("uniform actions", "N(0, 1.27²) embeddings"):
        print(f"- {name}: success {undirected_success(n_actuators, name, episodes, seeds[0]):.3f}", flush=True)
    print(f"\nA2C + PG-RA (squash_mean, std 1.27), cells visited per 10k steps (of 100) and cumulative goals, {steps} steps:")
    for name, extra in (("raw position", {}), ("Fourier basis", {"features_extractor_class": FourierFeaturesExtractor})):
        for seed in seeds:
            set_random_seed(seed)
            venv = make_vec_env(f"sb3_pgra/Maze{n_actuators}-v0", n_envs=8, seed=seed)
            policy_kwargs = dict(log_std_init=0.239, squash_mean=True, **extra)
            model = A2C(PGRAPolicy, VecActionEmbedding(venv, embedding_dim=2), seed=seed, policy_kwargs=policy_kwargs)
            probe = CoverageProbe()
            model.learn(
                steps,
                callback=[ActionRepresentationCallback(initial_phase_steps="fixed", freeze=True, seed=seed, verbose=0), probe],
            )
            print(f"- {name}, seed {seed}: " + " ".join(f"{cells}/{goals}" for cells, goals in probe.windows), flush=True)


def recommender_report(envs: list[str], episodes: int, seed: int) -> None:
    """The reference policies on benchmark env names (``tutorials-choice-sigma0``) or gymnasium ids."""
    print(f"| env | policy | mean return ({episodes} episodes) | recommendations followed | mean episode length "
          "| recommends the item just clicked | return from followed repeats |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for name_of_env in envs:
        env = gym.make(env_id_for(name_of_env), **env_kwargs_for(name_of_env)).unwrapped
        for name, policy in {**reference_policies(env, seed), **planned_policies(env)[0]}.items():
            row = evaluate_policy_returns(env, policy, seed, episodes)
            cells = [name_of_env, name, f"{row['return']:.1f}", f"{row['followed']:.3f}", f"{row['length']:.1f}",
                     f"{row['repeated']:.3f}", f"{row['repeat_return']:.3f}"]  # fmt: skip
            print("| " + " | ".join(cells) + " |", flush=True)


RECOMMENDER_DOMAINS = {"sb3_pgra/Tutorials-v0": "Tutorials", "sb3_pgra/SoftwareTools-v0": "SoftwareTools"}


def latent_structure(domain_name: str) -> tuple[np.ndarray, np.ndarray]:
    """:return: A synthetic domain's items' latent (depth, position of the group on its ring) and their groups"""
    domain = DOMAINS[domain_name]
    structure = synthetic_item_structure(domain.n_items, domain.n_groups, domain.seed)
    angle = 2 * np.pi * structure["group"].to_numpy() / domain.n_groups
    reference = np.column_stack([structure["depth"].to_numpy() / structure["depth"].max(), np.cos(angle), np.sin(angle)])
    return reference, structure["group"].to_numpy()


def latent_fit(table: np.ndarray, domain_name: str) -> dict[str, float]:
    """:return: A table's R² against its domain's latent structure and its group agreement (10 nearest rows)"""
    reference, groups = latent_structure(domain_name)
    return {"r2": structure_r2(table, reference), "agreement": neighbour_agreement(table, groups)}


def table_structure(model: A2C, domain_name: str, held_out) -> dict[str, float]:
    """
    :return: A recommender table's ``accuracy`` on held-out logged transitions and its :func:`latent_fit`
    """
    representation = model.policy.action_representation
    table = representation.action_embeddings().detach().numpy()
    obs, actions, next_obs = held_out
    accuracy = representation.accuracy(obs_as_tensor(obs, "cpu"), th.as_tensor(actions), obs_as_tensor(next_obs, "cpu"))
    return {"accuracy": accuracy, **latent_fit(table, domain_name)}


def recommender_table_report(env_ids: list[str], seeds: list[int], logged: int, online_steps: int) -> None:
    """The table from each initial-phase source, then after online updates on all vs followed transitions."""
    sources = {
        "random actions, all transitions": dict(initial_phase_steps="fixed", transition_filter=None),
        "random actions, followed only": dict(initial_phase_steps="fixed", transition_filter="accepted"),
        f"click log ({logged} transitions)": dict(initial_phase_steps=0, logged=logged),
    }
    print("| env | seed | initial phase | online updates | transitions fitted | epochs | loss (uniform) "
          "| held-out accuracy | R² (depth, ring) | neighbour agreement | fit s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for env_id in env_ids:
        for seed in seeds:
            for source, options in sources.items():
                filters = ("none", "all", "followed only") if options.get("logged") and online_steps else ("none",)
                for online in filters:
                    set_random_seed(seed)
                    venv = make_vec_env(env_id, n_envs=8, seed=seed)
                    click_model = venv.get_attr("model", [0])[0]
                    held_out = click_model.logged_transitions(max_transitions=4096, seed=seed + 1000)
                    kwargs = dict(options)
                    if kwargs.pop("logged", None):
                        kwargs["initial_transitions"] = click_model.logged_transitions(max_transitions=logged, seed=seed)
                    if online != "none":
                        kwargs["transition_filter"] = None if online == "all" else "accepted"
                    model = A2C(PGRAPolicy, VecActionEmbedding(venv, embedding_dim=16), gamma=0.9, seed=seed,
                                policy_kwargs=dict(squash_mean=True))  # fmt: skip
                    callback = ActionRepresentationCallback(seed=seed, verbose=0, **kwargs)
                    model.learn(online_steps if online != "none" else 1, callback=callback)
                    stats = callback.initial_phase_stats
                    quality = table_structure(model, RECOMMENDER_DOMAINS[env_id], held_out)
                    updates = online if online == "none" else f"{online_steps} steps, {online}"
                    cells = [env_id, seed, source, updates, int(stats["transitions"]), int(stats["epochs"]),
                             f"{stats['loss']:.3f} ({stats['uniform_loss']:.3f})", f"{quality['accuracy']:.3f}",
                             f"{quality['r2']:.3f}", f"{quality['agreement']:.3f}", f"{stats['fit_time_s']:.1f}"]  # fmt: skip
                    print(
                        "| " + " | ".join(map(str, cells)) + " |",
                        flush=True,
                    )


def held_out_items_report(env_ids: list[str], seeds: list[int], logged: int, held_fraction: float) -> None:
    """
    Rows for items the initial phase never saw: the click log's transitions of a random
    ``held_fraction`` of the items are left out of the fitting. A free table cannot place them
    (their rows stay random); rows computed from the items' features (``action_features``, the
    env's item descriptors) can. Scored on held-out logged transitions of the held-out items:
    accuracy over all items (top-1, top-10), and their rows' R² against the items' latent structure.
    """
    print("| env | seed | rows | fitted on | held-out items: top-1 accuracy | top-10 | R² of their rows "
          "| seen items: top-1 | R² of all rows | fit s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for env_id in env_ids:
        for seed in seeds:
            venv = make_vec_env(env_id, n_envs=1, seed=seed)
            click_model, features = venv.get_attr("model", [0])[0], venv.get_attr("action_features", [0])[0]
            n_items = len(features)
            held = np.random.default_rng(seed).random(n_items) < held_fraction
            data = click_model.logged_transitions(max_transitions=logged, seed=seed)
            test = click_model.logged_transitions(max_transitions=20_000, seed=seed + 1000)
            domain = DOMAINS[RECOMMENDER_DOMAINS[env_id]]
            structure = synthetic_item_structure(domain.n_items, domain.n_groups, domain.seed)
            angle = 2 * np.pi * structure["group"].to_numpy() / domain.n_groups
            reference = np.column_stack(
                [structure["depth"].to_numpy() / structure["depth"].max(), np.cos(angle), np.sin(angle)]
            )
            for rows, kwargs in (("free table", {}), ("h(item features)", {"action_features": features})):
                for fitted_on, keep in (("all items", np.ones(data.size, bool)), ("seen items only", ~held[data.actions])):
                    set_random_seed(seed)
                    rep = ActionRepresentation(venv.observation_space, n_items, 16, **kwargs)
                    trainer = RepresentationTrainer(rep, 1e-2, 512, None, np.random.default_rng(seed))
                    fit = Transitions(*select_rows(data, keep))
                    start = time.perf_counter()
                    rep.transition_encoder.fit_input_normalization(*trainer.to_tensors(fit)[::2])
                    trainer.fit_until_plateau(fit, 100, 2e-3, 3)
                    fit_time = time.perf_counter() - start
                    table = rep.action_embeddings().detach().numpy()
                    cells = [env_id, seed, rows, fitted_on]
                    for items in (held, ~held):
                        obs, actions, next_obs = select_rows(trainer.to_tensors(test), th.as_tensor(items[test.actions]))
                        queries = rep.transition_encoder.encode(obs, next_obs).detach()
                        top10 = (rep.nearest_actions(queries, 10) == actions[:, None]).any(dim=1).float().mean().item()
                        accuracy = rep.accuracy(obs, actions, next_obs)
                        cells += (
                            [f"{accuracy:.3f}", f"{top10:.3f}", f"{structure_r2(table[items], reference[items]):.3f}"]
                            if (items is held)
                            else [f"{accuracy:.3f}"]
                        )
                    cells += [f"{structure_r2(table, reference):.3f}", f"{fit_time:.1f}"]
                    print("| " + " | ".join(map(str, cells)) + " |", flush=True)


def make_recommender(env: str) -> gym.Env:
    """:return: The unwrapped env of a benchmark env name (``tutorials-choice-norepeat-sigma0``) or gymnasium id"""
    return gym.make(env_id_for(env), **env_kwargs_for(env)).unwrapped


def logged_pgra_model(env_id: str, seed: int, logged: int) -> A2C:
    """:return: A2C + PG-RA (the benchmark's recommender setting) right after an initial phase on the click log."""
    set_random_seed(seed)
    venv = make_vec_env(env_id_for(env_id), n_envs=8, seed=seed, env_kwargs=env_kwargs_for(env_id))
    transitions = venv.env_method("logged_transitions", logged, seed, indices=[0])[0]
    model = A2C(PGRAPolicy, VecActionEmbedding(venv, embedding_dim=16), gamma=0.9, seed=seed,
                policy_kwargs=dict(squash_mean=True))  # fmt: skip
    model.learn(1, callback=ActionRepresentationCallback(initial_transitions=transitions, seed=seed, verbose=0))
    return model


TEACHERS = {"most-likely": most_likely_next, "greedy": one_step_greedy}


def demonstrations(env_id: str, states: int, seed: int, teacher: str = "most-likely") -> tuple[th.Tensor, th.Tensor]:
    """:return: The observations a reference policy (``TEACHERS``) visits and its choices there."""
    env = make_recommender(env_id)
    observations, targets = [], []
    env.reset(seed=seed)
    for _ in range(states):
        target = TEACHERS[teacher](env)
        observations.append(env._observation())
        targets.append(target)
        _, _, terminated, truncated, _ = env.step(target)
        if terminated or truncated:
            env.reset()
    return th.as_tensor(np.array(observations)), th.as_tensor(targets)


def neighbour_acceptance(env_id: str, table: np.ndarray, seed: int, contexts: int = 1000, k: int = 10) -> str:
    """
    :return: A line: in the contexts the most-likely-next-item policy visits, the mean acceptance
        probability of that item, of its ``k`` nearest rows of ``table``, and of ``k`` random items
    """
    env = make_recommender(env_id)
    nearest = nearest_rows(table, k)
    rng = np.random.default_rng(seed)
    rates = {"target": [], "nearest": [], "random": []}
    env.reset(seed=seed)
    for _ in range(contexts):
        target = most_likely_next(env)
        groups = {"target": [target], "nearest": nearest[target], "random": rng.integers(len(table), size=k)}
        for name, items in groups.items():
            rates[name].append(np.mean([env.acceptance_probability(item) for item in items]))
        _, _, terminated, truncated, _ = env.step(target)
        if terminated or truncated:
            env.reset()
    mean = {name: float(np.mean(values)) for name, values in rates.items()}
    return (f"{env_id}: acceptance of the most likely next item {mean['target']:.3f}, of its {k} nearest rows "
            f"{mean['nearest']:.3f}, of {k} random items {mean['random']:.3f} ({contexts} contexts)")  # fmt: skip


def recommender_probe(env_ids: list[str], seed: int, states: int, epochs: int, episodes: int, teacher: str) -> None:
    print("| env | teacher | policy | fitted by | epochs | target item chosen (demo states) "
          "| deterministic return (followed) | sampled (followed) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for env_id in env_ids:
        obs, targets = demonstrations(env_id, states, seed, teacher)
        pgra = logged_pgra_model(env_id, seed, logged=100_000).policy
        table = pgra.action_representation.action_embeddings().detach()
        vanilla_env = make_vec_env(env_id_for(env_id), n_envs=1, seed=seed, env_kwargs=env_kwargs_for(env_id))
        vanilla = A2C("MlpPolicy", vanilla_env, gamma=0.9, seed=seed).policy

        clone_policy(pgra, obs, targets, epochs, seed=seed)  # the mean regressed onto the target's row
        clone_policy(vanilla, obs, targets, epochs, seed=seed)  # cross-entropy
        print(neighbour_acceptance(env_id, table.numpy(), seed), flush=True)
        probes = {
            ("A2C + PG-RA (Gaussian mean, std 1)", "regression to the target's row"): pgra.predict_discrete,
            ("vanilla A2C (softmax)", "cross-entropy"): lambda o, d, p=vanilla: p.predict(o, deterministic=d)[0],
        }
        env = make_recommender(env_id)
        for (name, fitted_by), act in probes.items():
            with th.no_grad():
                hit = float((th.as_tensor(act(obs.numpy(), True)) == targets).float().mean())
            played = [
                evaluate_policy_returns(env, lambda e, d=deterministic, a=act: int(a(e._observation(), d)), seed, episodes)
                for deterministic in (True, False)
            ]
            cells = [f"{row['return']:.1f} ({row['followed']:.2f})" for row in played]
            row = [env_id, teacher, name, fitted_by, str(epochs), f"{hit:.3f}", *cells]
            print("| " + " | ".join(row) + " |", flush=True)


def choice_report(domains: list[str], sigmas: list[float], contexts: int, seed: int) -> None:
    """
    The choice-model user's calibration along its dial: b and β, how often random items and the most
    likely next item are followed, and the neighbour-transfer carry-over (acceptance, and the log's
    next-click mass), on contexts other than the calibration's.
    """
    print("| domain | σ | b | β | random item followed | most likely next item | best item | its 10 nearest rows "
          "| carry-over (acceptance) | carry-over (log only) | feature share |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for domain in domains:
        for sigma in sigmas:
            env = gym.make(f"sb3_pgra/{domain}Choice-v0", item_bias_std=sigma).unwrapped
            model, choice = env.model, env.response
            rows = logged_context_rows(model, contexts, np.random.default_rng([seed, 29]))
            accept = choice.acceptance_table(model.ngram, rows)
            likely = next_item_probabilities(model.ngram, rows).argmax(axis=1)
            transfer = neighbour_transfer(model, response=choice, n_contexts=contexts, seed=seed)
            log_only = neighbour_transfer(model, n_contexts=contexts, seed=seed)
            print(f"| {domain} | {sigma:g} | {choice.intercept:.2f} | {choice.slope:.2f} | {accept.mean():.4f} "
                  f"| {accept[np.arange(len(rows)), likely].mean():.3f} | {transfer.best:.3f} | {transfer.neighbours:.3f} "
                  f"| {transfer.carry_over:.2f} | {log_only.carry_over:.2f} | {choice.feature_share(rows):.2f} |",
                  flush=True)  # fmt: skip


ECHO_VARIANTS = {
    "plain": ({}, None),
    "echo": ({"echo_recommendation": True}, None),
    "echo, ĝ reads the context only": ({"echo_recommendation": True}, ["context"]),
}


def echo_report(domains: list[str], seeds: list[int], logged: int, runs: list[Path]) -> None:
    """The initial phase's table with and without the echo, then the tables of finished runs."""
    if domains:
        initial_echo_tables(domains, seeds, logged)
    if runs:
        run_tables(runs)


def initial_echo_tables(domains: list[str], seeds: list[int], logged: int) -> None:
    """The initial phase's table on the plain env, on its echo variant, and there with ĝ reading the context only."""
    print("| domain | seed | observation | echo found | epochs | loss (uniform) | held-out accuracy | R² (depth, ring) "
          "| group agreement | fit s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for domain in domains:
        for seed in seeds:
            for variant, (env_kwargs, g_inputs) in ECHO_VARIANTS.items():
                set_random_seed(seed)
                venv = make_vec_env(f"sb3_pgra/{domain}Choice-v0", n_envs=8, seed=seed, env_kwargs=env_kwargs)
                log_of = venv.get_attr("logged_transitions", [0])[0]
                env = VecActionEmbedding(venv, embedding_dim=16, g_inputs=g_inputs)
                policy = MultiInputPGRAPolicy if env_kwargs else PGRAPolicy
                model = A2C(policy, env, gamma=0.9, seed=seed, policy_kwargs=dict(squash_mean=True))
                data = log_of(logged, seed=seed)
                callback = ActionRepresentationCallback(seed=seed, initial_transitions=data, verbose=0)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # the verdict is a column of its own
                    model.learn(1, callback=callback)
                echo = action_echo(venv.observation_space, data, g_inputs, seed=seed)
                stats = callback.initial_phase_stats
                quality = table_structure(model, domain, log_of(4096, seed=seed + 1000))
                cells = [domain, seed, variant, "yes" if echo.decodes_actions else "no", int(stats["epochs"]),
                         f"{stats['loss']:.3f} ({stats['uniform_loss']:.3f})", f"{quality['accuracy']:.3f}",
                         f"{quality['r2']:.3f}", f"{quality['agreement']:.3f}", f"{stats['fit_time_s']:.0f}"]  # fmt: skip
                print("| " + " | ".join(map(str, cells)) + " |", flush=True)


def run_tables(runs: list[Path]) -> None:
    """The tables finished PG-RA runs saved (``table.npy``), against their domain's latent structure."""
    print("\n| run | R² (depth, ring) | group agreement |")
    print("|---|---|---|")
    for run in runs:
        config = json.loads((run / "result.json").read_text())["config"]
        domain = RECOMMENDERS[split_env_name(config["env"])[0]].removesuffix("Choice")
        quality = latent_fit(np.load(run / "table.npy"), domain)
        print(f"| {run.name} | {quality['r2']:.3f} | {quality['agreement']:.3f} |", flush=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog=f"python -m {__package__}.diagnostics", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    sub = parser.add_subparsers(dest="command", required=True)
    table = sub.add_parser("table")
    table.add_argument("--mazes", nargs="+", type=int, default=[4, 8, 12])
    table.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    table.add_argument(
        "--transitions", type=int, default=None, help="initial-phase size (default: the fixed size, 50 per action)"
    )
    table.add_argument("--temperatures", nargs="+", type=lambda t: t if t == "learned" else float(t), default=[1.0],
                       help="softmax temperatures τ: numbers or 'learned'")  # fmt: skip
    table.add_argument("--g-net-arch", nargs="*", type=int, default=[], help="hidden layers of ĝ (default: none)")
    table.add_argument("--bit-rows", action="store_true", help="rows computed from the actions' actuator bits")
    obstruction = sub.add_parser("obstruction")
    obstruction.add_argument("--mazes", nargs="+", type=int, default=[8, 12])
    obstruction.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    obstruction.add_argument("--g-net-arch", nargs="*", type=int, default=[], help="hidden layers of ĝ (default: none)")
    exploration = sub.add_parser("exploration")
    exploration.add_argument("--maze", type=int, default=8)
    exploration.add_argument("--steps", type=int, default=60_000)
    exploration.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    exploration.add_argument("--episodes", type=int, default=200)
    box = sub.add_parser("box")
    box.add_argument("--mazes", nargs="+", type=int, default=[8, 12])
    box.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    box.add_argument("--episodes", type=int, default=300)
    recommender = sub.add_parser("recommender")
    recommender.add_argument("--envs", nargs="+", default=["tutorials", "software"], help="benchmark env names or ids")
    recommender.add_argument("--episodes", type=int, default=1000)
    recommender.add_argument("--seed", type=int, default=0)
    recommender_table = sub.add_parser("recommender-table")
    recommender_table.add_argument("--envs", nargs="+", default=list(RECOMMENDER_DOMAINS))
    recommender_table.add_argument("--seeds", nargs="+", type=int, default=[0])
    recommender_table.add_argument("--logged", type=int, default=100_000, help="logged transitions in the initial phase")
    recommender_table.add_argument("--online-steps", type=int, default=50_000, help="A2C steps of online updates")
    held_out = sub.add_parser("held-out-items")
    held_out.add_argument("--envs", nargs="+", default=list(RECOMMENDER_DOMAINS))
    held_out.add_argument("--seeds", nargs="+", type=int, default=[0])
    held_out.add_argument("--logged", type=int, default=100_000, help="logged transitions to fit on (before holding out)")
    held_out.add_argument("--held-fraction", type=float, default=0.2, help="share of the items left out of the fitting")
    probe = sub.add_parser("recommender-probe")
    probe.add_argument("--envs", nargs="+", default=list(RECOMMENDER_DOMAINS))
    probe.add_argument("--seed", type=int, default=0)
    probe.add_argument("--states", type=int, default=20_000)
    probe.add_argument("--epochs", type=int, default=30)
    probe.add_argument("--episodes", type=int, default=100)
    probe.add_argument("--teacher", choices=list(TEACHERS), default="most-likely", help="the reference policy cloned")
    choice = sub.add_parser("choice")
    choice.add_argument("--domains", nargs="+", default=list(RECOMMENDER_DOMAINS.values()))
    choice.add_argument("--sigmas", nargs="+", type=float, default=[0.0, 1.0, 2.0, 4.0, 8.0])
    choice.add_argument("--contexts", type=int, default=2000)
    choice.add_argument("--seed", type=int, default=7)
    echo = sub.add_parser("echo")
    echo.add_argument("--domains", nargs="*", default=list(RECOMMENDER_DOMAINS.values()), help="none: the --runs only")
    echo.add_argument("--seeds", nargs="+", type=int, default=[0])
    echo.add_argument("--logged", type=int, default=100_000, help="logged transitions in the initial phase")
    echo.add_argument("--runs", nargs="*", type=Path, default=[], help="finished PG-RA runs' folders (their table.npy)")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    if args.command == "table":
        transitions = args.transitions or "fixed"
        table_report(args.mazes, args.seeds, transitions, args.temperatures, tuple(args.g_net_arch), args.bit_rows)
    elif args.command == "obstruction":
        obstruction_report(args.mazes, args.seeds, tuple(args.g_net_arch))
    elif args.command == "box":
        box_report(args.mazes, args.seeds, args.episodes)
    elif args.command == "recommender":
        recommender_report(args.envs, args.episodes, args.seed)
    elif args.command == "recommender-probe":
        recommender_probe(args.envs, args.seed, args.states, args.epochs, args.episodes, args.teacher)
    elif args.command == "held-out-items":
        held_out_items_report(args.envs, args.seeds, args.logged, args.held_fraction)
    elif args.command == "echo":
        echo_report(args.domains, args.seeds, args.logged, args.runs)
    elif args.command == "choice":
        choice_report(args.domains, args.sigmas, args.contexts, args.seed)
    elif args.command == "recommender-table":
        recommender_table_report(args.envs, args.seeds, args.logged, args.online_steps)
    else:
        exploration_report(args.maze, args.steps, args.seeds, args.episodes)


if __name__ == "__main__":
    main()

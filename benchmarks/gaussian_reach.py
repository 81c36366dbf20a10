"""
What a Gaussian over the learned table can reach on a recommender (``python -m benchmarks.gaussian_reach``).

Trains A2C + PG-RA as the benchmark does, then, in the states its deterministic policy visits on
evaluation episodes, scores every item by its long-run value Q*(s, r) under the env's known user
model (:func:`sb3_pgra.envs.planning.planned_action_values`), rescaled per state to 0 for the mean
item and 1 for the best. PG-RA's policy gradient climbs J(μ) = E Q*(s, f̂(μ + std·ε)), so for each
std this ascends J in every state separately, with many samples (the score-function gradient with
a per-state baseline, Adam on a tanh-squashed mean, as the benchmark's policy parameterises it), from the
policy's own mean, from the rows' centroid and from the best item's row, and reports where it ends:
the value of the mean's nearest row (how the agent is deployed) and of the Gaussian's samples. If
the ascent stops short of 1 from the policy's mean or the centroid, J has local optima at that std:
exact per-state gradients stop there, so better gradient estimates alone would too.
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
from sb3_pgra.envs.planning import planned_action_values

from .config import parse_override, resolve
from .runner import build_model, evaluation_seed

STARTS = ("policy mean", "rows' centroid", "best item's row")


def deployed_actions(model, observations: np.ndarray) -> np.ndarray:
    """:return: The deployed (deterministic) policy's item ids: through the table for PG-RA, the softmax's mode otherwise"""
    if hasattr(model.policy, "predict_discrete"):
        return np.asarray(model.policy.predict_discrete(observations, deterministic=True))
    return np.asarray(model.predict(observations, deterministic=True)[0])


def visited_states(model, env: NGramRecommenderEnv, seed: int, episodes: int) -> tuple[np.ndarray, list[list[int]]]:
    """:return: Observations and contexts of the states the deployed policy visits"""
    observations, contexts = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=evaluation_seed(seed, episode))
        done = False
        while not done:
            observations.append(obs)
            contexts.append(list(env.context))
            obs, _, terminated, truncated, _ = env.step(int(deployed_actions(model, obs[None])[0]))
            done = terminated or truncated
    return np.stack(observations), contexts


def scaled_values(q: np.ndarray, by: np.ndarray | None = None) -> th.Tensor:
    """
    :param by: Q* whose scale to apply (default ``q``): values of the same states on Q*'s scale
    :return: ``q`` per state rescaled to 0 for the mean item's Q* and 1 for the best's
    """
    by = q if by is None else by
    low, high = by.mean(axis=1, keepdims=True), by.max(axis=1, keepdims=True)
    return th.as_tensor((q - low) / np.maximum(high - low, 1e-12), dtype=th.float32)


def ascend(
    to_items: Callable[[th.Tensor], th.Tensor],
    values: th.Tensor,
    start: th.Tensor,
    std: float,
    steps: int,
    samples: int,
    lr: float = 0.05,
) -> th.Tensor:
    """
    :param to_items: Maps ``(m, d)`` embeddings to their items (the nearest rows)
    :param samples: Samples per state and step
    :return: The squashed means after ``steps`` of Adam on J, from the pre-tanh ``start`` of every state
    """
    pre = start.clone().requires_grad_(True)
    optimiser = th.optim.Adam([pre], lr=lr)
    n, d = start.shape
    for _ in range(steps):
        mean = th.tanh(pre)
        noise = th.randn(n, samples, d)
        with th.no_grad():
            actions = to_items((mean.detach()[:, None] + std * noise).reshape(-1, d)).reshape(n, samples)
            sampled = values.gather(1, actions)
            gradient = ((sampled - sampled.mean(1, keepdim=True))[..., None] * noise).mean(1) / std
        optimiser.zero_grad()
        mean.backward(-gradient)
        optimiser.step()
    return th.tanh(pre).detach()


def reach(representation, values: th.Tensor, mean: th.Tensor, std: float, best: th.Tensor) -> dict[str, float]:
    """:return: The deployed value (the mean's nearest row), the samples' value and how often the mean maps to the best item"""
    with th.no_grad():
        deployed = representation.map_to_actions(mean)
        n, d = mean.shape
        sampled = representation.map_to_actions((mean[:, None] + std * th.randn(n, 256, d)).reshape(-1, d)).reshape(n, 256)
    return {
        "deployed value": float(values.gather(1, deployed[:, None]).mean()),
        "sampled value": float(values.gather(1, sampled).mean()),
        "maps to the best item": float((deployed == best).float().mean()),
    }


def unsquashed(points: th.Tensor) -> th.Tensor:
    """:return: The pre-tanh parameters of points of the table's box (clamped inside it)"""
    return th.atanh(points.clamp(-0.999, 0.999))


def trained(algorithm: str, env_name: str, seed: int, steps: int, overrides: dict, out_dir: Path):
    """:return: A model of ``algorithm`` trained as the benchmark trains it, and its config"""
    config = resolve(env_name, algorithm, overrides)
    model, callbacks = build_model(config, seed, out_dir / "tb")
    model.learn(steps, callback=callbacks)
    return model, config


def vanilla_reach(env_name: str, seed: int, steps: int, overrides: dict, episodes: int, out_dir: Path) -> dict:
    """Train vanilla A2C alike and score its deployed recommendations on the states it visits, on the same scale."""
    model, config = trained("a2c", env_name, seed, steps, overrides, out_dir)
    env = gym.make(config.env_id, **config.env_kwargs).unwrapped
    observations, contexts = visited_states(model, env, seed, episodes)
    values = scaled_values(planned_action_values(env, contexts, NGramRecommenderEnv.gamma))
    deployed = th.as_tensor(deployed_actions(model, observations), dtype=th.int64)
    return {
        "env": env_name,
        "seed": seed,
        "steps": model.num_timesteps,
        "states": len(contexts),
        "deployed value": float(values.gather(1, deployed[:, None]).mean()),
        "maps to the best item": float((deployed == values.argmax(1)).float().mean()),
    }


def measure(
    env_name: str, seed: int, steps: int, overrides: dict, stds: list[float], ascent_steps: int, episodes: int, out_dir: Path
) -> dict:
    """Train one A2C + PG-RA run (TensorBoard logs in ``out_dir``), then measure the policy and the per-state ascent."""
    if resolve(env_name, "a2c-pgra", overrides).wrapper.get("mapping", "exact") != "exact":
        raise ValueError("gaussian_reach ascends through the exact nearest row: drop --set wrapper.mapping=approximate.")
    model, config = trained("a2c-pgra", env_name, seed, steps, overrides, out_dir)
    env = gym.make(config.env_id, **config.env_kwargs).unwrapped
    observations, contexts = visited_states(model, env, seed, episodes)
    values = scaled_values(planned_action_values(env, contexts, NGramRecommenderEnv.gamma))
    policy, representation = model.policy, model.policy.action_representation
    with th.no_grad():
        obs = th.as_tensor(observations, dtype=th.float32)
        mean = policy.get_distribution(obs).distribution.mean  # squashed or not, as the policy is configured
        rows = representation.action_embeddings()
    own_std = float(th.exp(policy.log_std.detach()).mean())
    best = values.argmax(1)
    starts = {
        "policy mean": unsquashed(mean),
        "rows' centroid": unsquashed(rows.mean(0)).expand_as(mean).clone(),
        "best item's row": unsquashed(rows[best]),
    }
    th.manual_seed(seed)
    result = {"env": env_name, "seed": seed, "steps": model.num_timesteps, "states": len(contexts), "policy std": own_std}
    result["policy"] = reach(representation, values, mean, own_std, best)
    result["ascent"] = {
        f"{std:g}": {
            name: reach(
                representation, values, ascend(representation.map_to_actions, values, start, std, ascent_steps, 256), std, best
            )
            for name, start in starts.items()
        }
        for std in stds
    }
    return result


def report(results: list[dict], vanilla: list[dict]) -> str:
    """:return: A markdown table: per env, seed and std, where the ascent ends from each start; vanilla A2C's deployed value"""
    lines = [
        "| env | seed | std | from | deployed value | sampled value | maps to the best item |",
        "|---|---|---|---|---|---|---|",
    ]
    for result in vanilla:
        lines.append(
            f"| {result['env']} | {result['seed']} | – | vanilla A2C, the states it visits | {result['deployed value']:.2f} "
            f"| – | {result['maps to the best item']:.2f} |"
        )
    for result in results:
        policy = result["policy"]
        lines.append(
            f"| {result['env']} | {result['seed']} | {result['policy std']:.2f} | the trained policy, no ascent "
            f"| {policy['deployed value']:.2f} | {policy['sampled value']:.2f} | {policy['maps to the best item']:.2f} |"
        )
        for std, by_start in result["ascent"].items():
            for name in STARTS:
                cell = by_start[name]
                lines.append(
                    f"| {result['env']} | {result['seed']} | {std} | {name} | {cell['deployed value']:.2f} "
                    f"| {cell['sampled value']:.2f} | {cell['maps to the best item']:.2f} |"
                )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.gaussian_reach", description=__doc__)
    parser.add_argument("--envs", nargs="+", default=["tutorials-choice-norepeat-sigma0", "software-choice-norepeat-sigma0"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--steps", type=int, default=100_000, help="RL steps of the A2C + PG-RA run measured")
    parser.add_argument("--stds", nargs="+", type=float, default=[0.25, 0.5, 0.7, 1.0, 1.5])
    parser.add_argument("--ascent-steps", type=int, default=300, help="Adam steps of the per-state ascent")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes whose states are measured")
    parser.add_argument("--vanilla", action="store_true", help="also train vanilla A2C alike and score what it deploys")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--output", type=Path, default=Path("benchmark-results/gaussian_reach"))
    args = parser.parse_args(argv)
    overrides = dict(parse_override(text) for text in args.overrides)
    args.output.mkdir(parents=True, exist_ok=True)
    th.set_num_threads(1)
    results, vanilla = [], []
    for env_name in args.envs:
        for seed in args.seeds:
            path = args.output / f"{env_name}__seed{seed}.json"
            if not path.exists():  # a killed measurement resumes
                result = measure(
                    env_name, seed, args.steps, overrides, args.stds, args.ascent_steps, args.episodes, args.output
                )
                path.write_text(json.dumps(result, indent=2))
            results.append(json.loads(path.read_text()))
            path = args.output / f"{env_name}__seed{seed}__a2c.json"
            if args.vanilla and not path.exists():
                path.write_text(json.dumps(vanilla_reach(env_name, seed, args.steps, overrides, args.episodes, args.output)))
            if path.exists():
                vanilla.append(json.loads(path.read_text()))
    table = report(results, vanilla)
    (args.output / "gaussian_reach.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()

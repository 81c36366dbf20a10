"""
Reference policies that read a recommender env's user model, evaluated like the learners, to
place their returns: uniformly random, the most likely next item, one-step greedy, the best
constant recommendation, and the planning optimum (dynamic programming on the known model).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np

from sb3_pgra import NGramRecommenderEnv
from sb3_pgra.envs.planning import PlannedPolicy, plan_recommender

from .runner import evaluation_seed

Policy = Callable[[NGramRecommenderEnv], int]
# Past this many items only the references that cost O(K) a step are run: the planner keeps a dense
# (states, K) acceptance (10^12 entries for the 10^6-item catalogue), and "one item for everyone"
# plays 20 episodes per rewarded item (50,000 of them there; every item where every item pays, as under
# reward="followed": 1,498 and 1,843 on the synthetic domains, minutes a seed).
LARGEST_PLANNED_CATALOGUE = 20_000
SELECTION_SEED = 10_000  # offsets the episodes a reference policy is chosen on from the evaluation's


def most_likely_next(env: NGramRecommenderEnv) -> int:
    """Recommend the item the user is most likely to click next anyway."""
    return env.most_likely_next_item()


def one_step_greedy(env: NGramRecommenderEnv) -> int:
    """
    Recommend the item of the largest reward if followed: acceptance probability × (the item's
    reward + what following pays; under ``reward="followed"``, the most likely followed item). Not
    the exact one-step rule: the reward of the item clicked when the recommendation is ignored is
    left out (``"one-step optimum"`` in :func:`planned_policies` is the exact rule).
    """
    return int(np.argmax(env.acceptance_probabilities() * (env.click_rewards + env.follow_reward)))


def one_item_for_everyone(env: NGramRecommenderEnv, seed: int, episodes: int = 20) -> Policy:
    """
    The best constant recommendation: every rewarded item (every item, where following pays)
    recommended at every step, on ``episodes``
    episodes of their own (not the evaluation's), and the one of the largest mean return kept. Where
    a few items are followed almost anywhere (a choice-model user's large per-item bias), this one
    item earns much of the optimum without reading the state.
    """
    rewarded = np.flatnonzero(env.click_rewards + env.follow_reward > 0)
    returns = [
        evaluate_policy_returns(env, lambda e, r=int(r): r, SELECTION_SEED + seed, episodes)["return"] for r in rewarded
    ]
    best = int(rewarded[int(np.argmax(returns))])
    return lambda e: best


def planned_policies(env: NGramRecommenderEnv) -> tuple[dict[str, Policy], float]:
    """
    :return: Name -> policy, and the first one's exact expected return from a reset.
        ``"planning optimum"`` is the time-dependent policy that maximises the expected
        undiscounted return over ``max_steps`` clicks (the score reported), by backward induction;
        ``"planning optimum (γ-discounted)"`` maximises the γ = 0.9 discounted return the learners
        optimise (value iteration); ``"one-step optimum"`` maximises the expected reward of the next
        click, followed or not (a horizon-1 plan, applied at every step)
    """
    horizon_plan = plan_recommender(env, gamma=1.0, horizon=env.max_steps)
    discounted_plan = plan_recommender(env, gamma=NGramRecommenderEnv.gamma)
    one_step_plan = plan_recommender(env, gamma=1.0, horizon=1)
    policies = {
        "planning optimum": PlannedPolicy(horizon_plan),
        "planning optimum (γ-discounted)": PlannedPolicy(discounted_plan),
        "one-step optimum": lambda e: one_step_plan.action(list(e.context), 0),
    }
    return policies, horizon_plan.start_value


def reference_policies(env: NGramRecommenderEnv, seed: int, constant: bool = True) -> dict[str, Policy]:
    """
    :param constant: Include "one item for everyone" (its choice plays episodes per rewarded item)
    :return: Name -> policy: uniformly random (seeded), most likely next item, one-step greedy, one item for everyone.
    """
    rng = np.random.default_rng(seed)
    policies: dict[str, Policy] = {
        "uniformly random": lambda e: int(rng.integers(e.action_space.n)),
        "most likely next item": most_likely_next,
        "one-step greedy": one_step_greedy,
    }
    if constant:
        policies["one item for everyone"] = one_item_for_everyone(env, seed)
    return policies


def evaluate_policy_returns(env: NGramRecommenderEnv, policy: Policy, seed: int, episodes: int) -> dict[str, float]:
    """
    :return: Mean undiscounted ``return`` over the episodes the learners' evaluation of ``seed``
        plays (same reset seeds), the fraction of recommendations ``followed``, the mean
        ``length``, the fraction of recommendations that are the item just clicked (``repeated``)
        and the share of the return those earned when followed (``repeat_return``)
    """
    totals, followed, repeated, repeat_reward = [], [], [], 0.0
    for episode in range(episodes):
        env.reset(seed=evaluation_seed(seed, episode))
        total, done, last = 0.0, False, None
        while not done:
            action = policy(env)
            _, reward, terminated, truncated, info = env.step(action)
            total += reward
            followed.append(info["accepted"])
            repeated.append(action == last)
            repeat_reward += reward if info["accepted"] and action == last else 0.0
            last, done = info["clicked"], terminated or truncated
        totals.append(total)
    return {
        "return": float(np.mean(totals)),
        "followed": float(np.mean(followed)),
        "length": len(followed) / episodes,
        "repeated": float(np.mean(repeated)),
        "repeat_return": repeat_reward / max(float(np.sum(totals)), 1e-12),
    }


def reference_results(
    env_name: str, env_id: str, seeds: list[int], episodes: int, out_dir: Path, env_kwargs: dict | None = None
) -> list[dict]:
    """
    The reference policies' results for one env, one per policy and seed, shaped like the
    learners' ``result.json`` (``algorithm`` prefixed ``ref:``); cached in ``<out_dir>/references``.
    Empty for envs that are not :class:`~sb3_pgra.NGramRecommenderEnv`; past
    ``LARGEST_PLANNED_CATALOGUE`` items, without the planner's and "one item for everyone".

    :param env_kwargs: Keyword arguments of the env's constructor (``gym.make``'s); the cache is
        named by ``env_name``, so a name must stand for one set of them (the benchmark's names
        carry them, e.g. ``tutorials-choice-sigma2``)
    """
    path = Path(out_dir) / "references" / f"{env_name}__seeds{'-'.join(map(str, seeds))}__episodes{episodes}.json"
    if path.exists():  # written for recommenders only; read before building the env (minutes at 10^7 items)
        return json.loads(path.read_text())
    env = gym.make(env_id, **(env_kwargs or {})).unwrapped
    if not isinstance(env, NGramRecommenderEnv):
        return []
    results = []
    small = env.action_space.n <= LARGEST_PLANNED_CATALOGUE
    planned, optimum = planned_policies(env) if small else ({}, float("nan"))  # the same for every seed
    for seed in seeds:
        for name, policy in {**reference_policies(env, seed, small), **planned}.items():
            stats = evaluate_policy_returns(env, policy, seed, episodes)
            result = {
                "env": env_name,
                "algorithm": f"ref: {name}",
                "seed": seed,
                "final_success_rate": float("nan"),
                "final_mean_return": stats["return"],
                "followed": stats["followed"],
                "episode_length": stats["length"],
            }
            if name == "planning optimum":
                result["expected_return"] = optimum  # exact, where the mean return above is a sample of it
            results.append(result)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2))
    return results

"""The benchmark's defaults (``hyperparams.yml``) resolved for one env and algorithm."""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

CONFIG_PATH = Path(__file__).with_name("hyperparams.yml")
# Name -> SB3 algorithm. "-pgra": a learned table; "ddpg": DDPG acting through a fixed random
# table, "ddpg-prior" through the env's a-priori action features (Dulac-Arnold et al., 2015);
# "td3-pgra": DPG-RA with TD3 (Fujimoto et al., 2018) in place of DDPG; "trpo": sb3-contrib's TRPO.
ALGORITHMS = {
    "a2c": "a2c",
    "ppo": "ppo",
    "a2c-pgra": "a2c",
    "ppo-pgra": "ppo",
    "trpo": "trpo",
    "trpo-pgra": "trpo",
    "ddpg": "ddpg",
    "ddpg-prior": "ddpg",
    "ddpg-pgra": "ddpg",
    "td3-pgra": "td3",
}
FIXED_EMBEDDINGS = {"ddpg": "random", "ddpg-prior": "prior"}
MAZES = {"maze4": 4, "maze8": 8, "maze12": 12, "maze16": 16, "maze20": 20, "maze24": 24}
# "-choice": the same logs with a choice-model user (sb3_pgra.envs.responses.ChoiceResponse); a name
# may end in "-sigma<σ>", its per-item bias (e.g. tutorials-choice-sigma4), 0 without it. Any
# recommender's name may end in "-echo": its observation echoes the recommended item's id
# (NGramRecommenderEnv's echo_recommendation, a Dict observation; e.g. tutorials-choice-sigma0-echo).
# "-choice-norepeat": a choice-model user whom recommending what they just clicked does not sway
# (ChoiceResponse's repeats="log"; e.g. tutorials-choice-norepeat-sigma0). A Tutorials or SoftwareTools
# name may end in "-dense" (before any "-echo"): every item rewarded by the domain's rule, not the paper's
# 5% (reward_fraction=1; e.g. tutorials-choice-norepeat-sigma0-dense); or in "-followed" (before any
# "-echo"): 1 for every followed recommendation, the item rewards unused (NGramRecommenderEnv's
# reward="followed"; e.g. software-choice-norepeat-sigma0-followed).
RECOMMENDERS = {
    "tutorials": "Tutorials",
    "software": "SoftwareTools",
    "tutorials-choice": "TutorialsChoice",
    "software-choice": "SoftwareToolsChoice",
    "tutorials-choice-norepeat": "TutorialsChoice",
    "software-choice-norepeat": "SoftwareToolsChoice",
}
_SIGMA = re.compile(r"^(?P<base>(tutorials|software)-choice(-norepeat)?)-sigma(?P<sigma>.*)$")
_NOREPEAT = "-norepeat"
_ECHO = "-echo"
_DENSE = "-dense"
_FOLLOWED = "-followed"
# "moves<n>": a user's own env of n actions, each a fixed random 2-D move (benchmarks.domains).
_MOVES = re.compile(r"^moves(?P<n>[0-9]+)$")
# "catalogue<n>": the synthetic catalogue of n items (sb3_pgra/Catalogue-v0), e.g. catalogue1000000;
# a recommender, with the recommenders' defaults.
_CATALOGUE = re.compile(r"^catalogue(?P<n>[0-9]+)$")


@dataclass
class RunConfig:
    """Everything one run needs, after defaults and overrides."""

    env: str
    algorithm: str
    env_id: str
    n_envs: int
    features: str
    embedding_dim: int
    hyperparams: dict[str, Any] = field(default_factory=dict)
    policy_kwargs: dict[str, Any] = field(default_factory=dict)
    pgra: dict[str, Any] = field(default_factory=dict)
    wrapper: dict[str, Any] = field(default_factory=dict)
    action_noise_std: float | None = None
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    normalize_reward: bool = False
    behaviour_cloning: int = 0  # logged transitions the policy is warm-started on (BehaviourCloningCallback); 0: none
    behaviour_cloning_targets: str = "logged"  # BehaviourCloningCallback's targets: "logged" or "mode"
    behaviour_cloning_epochs: int = 10
    # DAgger after the fit on the log, labelled by the log's own mode in each visited state (the
    # recommenders' most_likely_next_item): rounds (0: none) and env steps per round
    behaviour_cloning_dagger_rounds: int = 0
    behaviour_cloning_dagger_steps: int = 4096
    behaviour_cloning_critic_warmup: int = 0  # RL's first steps train the value head only (critic_warmup_steps)
    behaviour_cloning_during_rl: int = 0  # cloning minibatches after each rollout (cloning_during_rl)
    behaviour_cloning_fit_rows: bool = False  # a PG-RA clone fits the rows too (fit_rows); vanilla ignores it
    eval_sampled: bool = False  # each evaluation also plays the policy's samples (eval.csv's mean_return_sampled)
    eval_mode_samples: int = 0  # PG-RA: each evaluation also plays π_o's mode from n draws (eval.csv's mean_return_mode)

    @property
    def uses_pgra(self) -> bool:
        """A table learned by ``ActionRepresentationCallback``."""
        return self.algorithm.endswith("-pgra")

    @property
    def fixed_embeddings(self) -> str | None:
        """``"random"`` or ``"prior"`` for the fixed-table baselines, else ``None``."""
        return FIXED_EMBEDDINGS.get(self.algorithm)

    @property
    def uses_embeddings(self) -> bool:
        """Acts through ``VecActionEmbedding`` (learned or fixed table)."""
        return self.uses_pgra or self.fixed_embeddings is not None

    @property
    def base_algorithm(self) -> str:
        return ALGORITHMS[self.algorithm]


def split_env_name(env: str) -> tuple[str, dict[str, Any]]:
    """:return: A benchmark env name without its ``-sigma<σ>``, reward and ``-echo`` suffixes, and the kwargs they set"""
    suffixes: dict[str, Any] = {}
    if env.endswith(_ECHO) and _is_recommender(env[: -len(_ECHO)].removesuffix(_FOLLOWED).removesuffix(_DENSE)):
        env, suffixes = env[: -len(_ECHO)], {"echo_recommendation": True}
    if env.endswith(_FOLLOWED) and _is_recommender(env[: -len(_FOLLOWED)]):
        env, suffixes = env[: -len(_FOLLOWED)], {"reward": "followed", **suffixes}
    elif env.endswith(_DENSE) and _is_recommender(env[: -len(_DENSE)]):
        env, suffixes = env[: -len(_DENSE)], {"reward_fraction": 1.0, **suffixes}
    moves = _MOVES.match(env)
    if moves:
        return "moves", {"n_actions": int(moves["n"])}
    catalogue = _CATALOGUE.match(env)
    if catalogue:
        return "catalogue", {"n_items": int(catalogue["n"])}
    match = _SIGMA.match(env)
    if match:
        try:
            sigma = float(match["sigma"])
        except ValueError:
            sigma = float("nan")
        if not sigma >= 0:  # NaN too
            raise ValueError(f"{env!r}: the choice domains take -sigma<σ> with a number σ >= 0, e.g. {match['base']}-sigma2.")
        env, suffixes = match["base"], {"item_bias_std": sigma, **suffixes}
    return env, ({"repeats": "log"} if env.endswith(_NOREPEAT) else {}) | suffixes


def _is_recommender(env: str) -> bool:
    """:return: Whether ``env`` names a Tutorials or SoftwareTools domain (its ``-sigma<σ>`` included)"""
    return env in RECOMMENDERS or _SIGMA.match(env) is not None


def env_id_for(env: str) -> str:
    """:return: The gymnasium id of a benchmark env name (``maze8``, ``tutorials``) or the name itself (any id)."""
    # "module:" so that subprocesses register the built-in envs
    env = split_env_name(env)[0]
    if env in MAZES:
        return f"sb3_pgra:sb3_pgra/Maze{MAZES[env]}-v0"
    if env in RECOMMENDERS:
        return f"sb3_pgra:sb3_pgra/{RECOMMENDERS[env]}-v0"
    if env == "moves":
        return f"{__package__}.domains:sb3_pgra_benchmarks/RandomMoves-v0"
    if env == "catalogue":
        return "sb3_pgra:sb3_pgra/Catalogue-v0"
    return env


def env_kwargs_for(env: str) -> dict[str, Any]:
    """:return: The env constructor's keyword arguments that a benchmark env name sets (``-sigma<σ>``, ``-dense``...)"""
    return split_env_name(env)[1]


def family_of(env: str) -> str:
    """:return: The section of ``hyperparams.yml`` that holds an env's defaults."""
    env = split_env_name(env)[0]
    if env in MAZES:
        return "maze"
    if env == "moves":
        return "moves"
    return "recommender" if env in RECOMMENDERS or env == "catalogue" else "default"


def resolve(env: str, algorithm: str, overrides: dict[str, Any] | None = None, path: Path = CONFIG_PATH) -> RunConfig:
    """
    :param env: Benchmark env name (``MAZES``, ``RECOMMENDERS``) or gymnasium id
    :param algorithm: One of ``ALGORITHMS``
    :param overrides: Dotted keys, e.g. ``{"hyperparams.learning_rate": 3e-4, "embedding_dim": 4}``
    :param path: The YAML file
    """
    if algorithm not in ALGORITHMS:
        raise ValueError(f"Unknown algorithm {algorithm!r}: choose from {', '.join(ALGORITHMS)}.")
    with open(path) as file:
        table = yaml.safe_load(file)
    family = copy.deepcopy(table[family_of(env)])
    algo = family.pop("algorithms")[algorithm]
    merged: dict[str, Any] = {
        "n_envs": family["n_envs"],
        "features": family["features"],
        "embedding_dim": family["embedding_dim"],
        "hyperparams": algo.get("hyperparams", {}),
        "policy_kwargs": algo.get("policy_kwargs", {}),
        "pgra": algo.get("pgra", {}),
        "wrapper": algo.get("wrapper", {}),
        "action_noise_std": algo.get("action_noise_std"),
        "env_kwargs": env_kwargs_for(env),
        "normalize_reward": family.get("normalize_reward", False),
        "behaviour_cloning": family.get("behaviour_cloning", 0),
        "behaviour_cloning_targets": family.get("behaviour_cloning_targets", "logged"),
        "behaviour_cloning_epochs": family.get("behaviour_cloning_epochs", 10),
        "behaviour_cloning_dagger_rounds": family.get("behaviour_cloning_dagger_rounds", 0),
        "behaviour_cloning_dagger_steps": family.get("behaviour_cloning_dagger_steps", 4096),
        "behaviour_cloning_critic_warmup": family.get("behaviour_cloning_critic_warmup", 0),
        "behaviour_cloning_during_rl": family.get("behaviour_cloning_during_rl", 0),
        "behaviour_cloning_fit_rows": family.get("behaviour_cloning_fit_rows", False),
        "eval_sampled": family.get("eval_sampled", False),
        "eval_mode_samples": family.get("eval_mode_samples", 0),
    }
    for dotted, value in (overrides or {}).items():
        head, _, tail = dotted.partition(".")
        if head not in merged or (tail and not isinstance(merged[head], dict)) or "." in tail:
            plain = ", ".join(key for key, known in merged.items() if not isinstance(known, dict))
            nested = "/".join(f"{key}." for key, known in merged.items() if isinstance(known, dict))
            raise ValueError(f"Unknown setting {dotted!r}: use {plain} or {nested}")
        if tail:
            merged[head][tail] = value
        else:
            merged[head] = value
    return RunConfig(env=env, algorithm=algorithm, env_id=env_id_for(env), **merged)


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``key=value`` with a YAML value (numbers, booleans, lists...)."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise ValueError(f"--set takes key=value, got {text!r}.")
    return key.strip(), yaml.safe_load(value)

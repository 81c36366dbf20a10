"""One benchmark run: train an agent on an env with periodic deterministic evaluation."""

from __future__ import annotations

import json
import shutil
import sys
import time
import warnings
from collections.abc import MutableMapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib import TRPO
from stable_baselines3 import A2C, DDPG, PPO, TD3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import VecNormalize

from sb3_pgra import (
    ActionRepresentationCallback,
    BehaviourCloningCallback,
    FourierFeaturesExtractor,
    MultiInputPGRAPolicy,
    MultiInputPGRATD3Policy,
    PGRAPolicy,
    PGRATD3Policy,
    UnfittedTableWarning,
    VecActionEmbedding,
    structure_r2,
)

from .config import RunConfig
from .periodic import PeriodicRecorder
from .progress import RunProgress

ALGORITHM_CLASSES: dict[str, type[BaseAlgorithm]] = {"a2c": A2C, "ppo": PPO, "trpo": TRPO, "ddpg": DDPG, "td3": TD3}
SAMPLED_FIELD = "mean_return_sampled"  # with ``eval_sampled``: the return of the policy's own samples
MODE_FIELD = "mean_return_mode"  # with ``eval_mode_samples``: a PG-RA policy deployed by π_o's mode


def run_name(env: str, algorithm: str, seed: int) -> str:
    """:return: The folder name of one run under ``<output>/runs``."""
    return f"{env.replace('/', '_').replace(':', '_')}__{algorithm}__seed{seed}"


def evaluation_seed(seed: int, episode: int) -> int:
    """:return: The reset seed of evaluation episode ``episode`` of a run with ``seed`` (the same for every algorithm)."""
    return seed * 100_003 + episode


class EvaluationCurve(PeriodicRecorder):
    """
    Every ``eval_freq`` env steps, ``n_episodes`` deterministic episodes on a fresh, un-wrapped
    env: discrete actions from ``predict_discrete`` for PG-RA (how the agent is deployed, through the
    training wrapper's mapping), from
    ``predict`` otherwise. Success is the last step's ``info["is_success"]`` (missing: a failure;
    NaN if no episode reports it). Logs ``eval/...`` and appends a row to a CSV file.

    :param env_id: Gymnasium id of the evaluation env
    :param eval_freq: Env steps between evaluations
    :param n_episodes: Episodes per evaluation
    :param csv_path: Where the rows go
    :param seed: Seeds of the evaluation episodes start here
    :param env_kwargs: Keyword arguments of the env's constructor (``gym.make``'s)
    :param evaluate_at_start: Also evaluate when ``learn()`` starts (after the PG-RA callback's
        initial phase, if it comes first in the callback list)
    :param sampled: Also play the same episodes with actions sampled from the policy (PG-RA: the
        Gaussian's sample through the table), into ``mean_return_sampled``; torch's random state is
        restored afterwards, so training goes on exactly as without it
    :param mode_samples: With a PG-RA policy and ``n > 0``, also play the same episodes deployed by
        π_o's most probable action (the policy's ``mode_samples`` set to ``n`` for them, then put
        back), into ``mean_return_mode``; its draws are its own, so training goes on exactly as
        without it
    """

    def __init__(
        self,
        env_id: str,
        eval_freq: int,
        n_episodes: int,
        csv_path: Path,
        seed: int,
        env_kwargs: dict | None = None,
        evaluate_at_start: bool = False,
        sampled: bool = False,
        mode_samples: int = 0,
    ):
        super().__init__(eval_freq, csv_path, at_start=evaluate_at_start)
        if isinstance(mode_samples, bool) or not isinstance(mode_samples, int) or mode_samples < 0:
            raise ValueError(f"eval_mode_samples must be an int of at least 0, got {mode_samples!r}.")
        self.sampled = sampled
        self.mode_samples = mode_samples
        self.eval_env = gym.make(env_id, **(env_kwargs or {}))
        self.n_episodes = n_episodes
        self.seed = seed
        self._start = time.perf_counter()

    def last_score(self) -> str:
        """:return: The last evaluation's success rate (return where there is none) as text, "" before the first."""
        if not self.rows:
            return ""
        row = self.rows[-1]
        return (
            f"success {row['success_rate']:.2f}" if not np.isnan(row["success_rate"]) else f"return {row['mean_return']:.1f}"
        )

    def act(self, obs: np.ndarray, deterministic: bool = True) -> int:
        """:return: The deployed agent's discrete action for one observation."""
        policy = self.model.policy
        if hasattr(policy, "predict_discrete"):  # through the training wrapper's mapping, exact or approximate
            index = getattr(self.model.get_env(), "approximate_index", None)
            return int(policy.predict_discrete(obs, deterministic=deterministic, index=index))
        return int(self.model.predict(obs, deterministic=deterministic)[0])

    def play(self, deterministic: bool = True) -> tuple[list[float], list[Any]]:
        """:return: Each evaluation episode's return and its last ``info["is_success"]`` (``None`` if missing)"""
        successes, returns = [], []
        for episode in range(self.n_episodes):
            obs, _ = self.eval_env.reset(seed=evaluation_seed(self.seed, episode))
            total, done, info = 0.0, False, {}
            while not done:
                obs, reward, terminated, truncated, info = self.eval_env.step(self.act(obs, deterministic))
                total += float(reward)
                done = terminated or truncated
            successes.append(info.get("is_success"))
            returns.append(total)
        return returns, successes

    def record(self) -> dict[str, float]:
        """:return: One evaluation's row, logged as ``eval/...``"""
        returns, successes = self.play()
        reported = [float(success) for success in successes if success is not None]
        row = {
            "timesteps": float(self.num_timesteps),
            # NaN only for an env that never reports success; an unreported episode end is a failure
            "success_rate": float(np.sum(reported) / len(successes)) if reported else float("nan"),
            "mean_return": float(np.mean(returns)),
            "wall_time_s": time.perf_counter() - self._start,
        }
        if self.sampled:
            state = th.random.get_rng_state()
            try:
                row[SAMPLED_FIELD] = float(np.mean(self.play(deterministic=False)[0]))
            finally:
                th.random.set_rng_state(state)
            self.logger.record("eval/mean_return_sampled", row[SAMPLED_FIELD])
        if self._plays_mode:
            policy = self.model.policy
            deployed, policy.mode_samples = policy.mode_samples, self.mode_samples
            try:
                row[MODE_FIELD] = float(np.mean(self.play()[0]))
            finally:
                policy.mode_samples = deployed
            self.logger.record("eval/mean_return_mode", row[MODE_FIELD])
        self.logger.record("eval/success_rate", row["success_rate"])
        self.logger.record("eval/mean_return", row["mean_return"])
        return row

    @property
    def _plays_mode(self) -> bool:
        return self.mode_samples > 0 and hasattr(self.model.policy, "mode_samples")


def class_name(value: Any) -> str:
    """:return: ``module.Name`` of a class in a run's settings, for its ``result.json``"""
    if not isinstance(value, type):
        raise TypeError(f"{value!r} in a run's result is not JSON-serialisable")
    return f"{value.__module__}.{value.__qualname__}"


def peak_memory_mib() -> float:
    """:return: This process's peak resident memory so far, in MiB (NaN where the OS does not say: Windows)."""
    try:
        import resource
    except ImportError:
        return float("nan")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10  # bytes on macOS, KiB on Linux


def prior_embeddings(env_id: str, env_kwargs: dict | None = None) -> np.ndarray:
    """The env's a-priori ``action_features`` (one row per action), scaled into the table's ``[-1, 1]``."""
    env = gym.make(env_id, **(env_kwargs or {})).unwrapped
    features = getattr(env, "action_features", None)
    if features is None:
        raise ValueError(f"{env_id} exposes no a-priori action features (action_features): use 'ddpg' (random) instead.")
    features = np.asarray(features, dtype=np.float32)
    return features / max(float(np.abs(features).max()), 1e-8)


def build_model(
    config: RunConfig, seed: int, tensorboard_dir: Path, env_kwargs: dict | None = None
) -> tuple[BaseAlgorithm, list[BaseCallback]]:
    """
    :param env_kwargs: Keyword arguments of the env's constructor (e.g. the Maze's ``active_actuators``),
        over the config's own
    :return: The model for ``config`` and its callbacks: the PG-RA callback (if the table is learned)
        first, then the behaviour-cloning warm start (if ``config.behaviour_cloning``)
    """
    set_random_seed(seed)  # the wrapper draws its initial table before the model seeds torch
    env_kwargs = {**config.env_kwargs, **(env_kwargs or {})}
    venv = make_vec_env(config.env_id, n_envs=config.n_envs, seed=seed, env_kwargs=env_kwargs)
    if config.normalize_reward:  # rewards scaled by the running std of the discounted return; observations as they are
        venv = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=config.hyperparams.get("gamma", 0.99))
    policy_kwargs: dict[str, Any] = dict(config.policy_kwargs)
    if config.features == "fourier":
        policy_kwargs["features_extractor_class"] = FourierFeaturesExtractor
    algorithm = ALGORITHM_CLASSES[config.base_algorithm]
    common = dict(seed=seed, tensorboard_log=str(tensorboard_dir), policy_kwargs=policy_kwargs, **config.hyperparams)
    dict_observations = isinstance(venv.observation_space, spaces.Dict)  # e.g. a recommender's -echo variant
    cloning: list[BaseCallback] = []
    if config.behaviour_cloning:  # after the PG-RA callback: a PG-RA policy is cloned onto the fitted table
        logged = venv.env_method("logged_transitions", config.behaviour_cloning, seed, indices=[0])[0]
        settings = dict(
            targets=config.behaviour_cloning_targets,
            epochs=config.behaviour_cloning_epochs,
            seed=seed,
            expert="most_likely_next_item" if config.behaviour_cloning_dagger_rounds else None,  # the log's mode
            dagger_rounds=config.behaviour_cloning_dagger_rounds,
            dagger_steps=config.behaviour_cloning_dagger_steps,
            critic_warmup_steps=config.behaviour_cloning_critic_warmup,
            cloning_during_rl=config.behaviour_cloning_during_rl,
            fit_rows=config.behaviour_cloning_fit_rows and config.uses_embeddings,
        )
        cloning.append(BehaviourCloningCallback(logged, **settings))
    if not config.uses_embeddings:
        return algorithm("MultiInputPolicy" if dict_observations else "MlpPolicy", venv, **common), cloning
    if config.fixed_embeddings == "prior":
        table = prior_embeddings(config.env_id, env_kwargs)
        env = VecActionEmbedding(venv, embedding_dim=table.shape[1], initial_embeddings=table, **config.wrapper)
    else:
        env = VecActionEmbedding(venv, embedding_dim=config.embedding_dim, **config.wrapper)
    if config.action_noise_std is not None:
        noise = np.full(env.embedding_dim, config.action_noise_std)
        common["action_noise"] = NormalActionNoise(np.zeros_like(noise), noise)
    if config.base_algorithm in ("ddpg", "td3"):
        policy = MultiInputPGRATD3Policy if dict_observations else PGRATD3Policy
    else:
        policy = MultiInputPGRAPolicy if dict_observations else PGRAPolicy
    model = algorithm(policy, env, **common)
    if not config.uses_pgra:
        return model, cloning
    pgra = dict(config.pgra)
    logged = pgra.pop("logged_transitions", None)
    if logged:  # the initial phase fits on the env's logged behaviour (a recommender's click log)
        pgra["initial_transitions"] = venv.env_method("logged_transitions", logged, seed, indices=[0])[0]
    return model, [ActionRepresentationCallback(seed=seed, **{"verbose": 0, **pgra}), *cloning]  # the grid shows progress


def run_one(
    config: RunConfig,
    seed: int,
    total_steps: int,
    eval_freq: int,
    eval_episodes: int,
    out_dir: Path,
    status: MutableMapping[str, str] | None = None,
    probes: Sequence[BaseCallback] = (),
) -> dict:
    """
    Train and evaluate one (env, algorithm, seed); skip it if its result already exists (resume).

    :param status: Where to report live progress (:class:`~benchmarks.progress.RunProgress`), if anywhere
    :param probes: Callbacks that measure the run as it goes (e.g. :class:`~benchmarks.dpg_trace.CriticTrace`),
        after the evaluation's: they must draw no random number, so that the run stays the one the grid runs
    :return: The run's summary, also written to ``result.json`` in its folder
    """
    run_dir = Path(out_dir) / "runs" / run_name(config.env, config.algorithm, seed)
    result_path = run_dir / "result.json"
    if result_path.exists():
        return json.loads(result_path.read_text())
    if run_dir.exists():  # a killed attempt: start clean, so TensorBoard shows one curve per run
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    th.set_num_threads(1)  # one core per worker
    start = time.perf_counter()
    model, callbacks = build_model(config, seed, run_dir / "tb")
    # A warm-started run's first row is the warm start's own return, before any RL step.
    warm = bool(config.behaviour_cloning)
    curve = EvaluationCurve(
        config.env_id,
        eval_freq,
        eval_episodes,
        run_dir / "eval.csv",
        seed,
        config.env_kwargs,
        warm,
        config.eval_sampled,
        config.eval_mode_samples,
    )
    watchers: list[BaseCallback] = [curve, *probes]
    if status is not None:
        name = f"{config.env} {config.algorithm} s{seed}"
        status[name] = "initial phase" if config.uses_pgra else "starting"
        watchers.append(RunProgress(status, name, total_steps, curve.last_score))
    with warnings.catch_warnings():
        if config.fixed_embeddings == "random":  # the random-table baseline: its arbitrary actions are the point
            warnings.simplefilter("ignore", UnfittedTableWarning)
        model.learn(total_steps, callback=[*callbacks, *watchers], tb_log_name=config.algorithm)
    final = curve.rows[-1] if curve.rows and curve.rows[-1]["timesteps"] >= model.num_timesteps else curve.add_row()
    result: dict[str, Any] = {
        "env": config.env,
        "algorithm": config.algorithm,
        "seed": seed,
        "timesteps": model.num_timesteps,
        "final_success_rate": final["success_rate"],
        "final_mean_return": final["mean_return"],
        "wall_time_s": time.perf_counter() - start,
        "peak_rss_mib": peak_memory_mib(),  # one process per run (cluster.local_processes)
        "config": vars(config),
    }
    for callback in callbacks:
        if isinstance(callback, BehaviourCloningCallback):
            result["behaviour_cloning"] = callback.stats
    if config.uses_pgra:
        stats = callbacks[0].initial_phase_stats
        result["initial_phase"] = stats
        with th.no_grad():  # rows from features are computed in chunks without a graph
            table = model.policy.action_representation.action_embeddings().cpu().numpy()
        np.save(run_dir / "table.npy", table)
        truth = getattr(curve.eval_env.unwrapped, "action_displacements", None)
        if truth is not None:
            np.save(run_dir / "true_displacements.npy", truth)
            result["table_r2"] = structure_r2(table, truth)
    result_path.write_text(json.dumps(result, indent=2, default=class_name))  # e.g. a tuned activation_fn
    return result

"""Training f̂ and ĝ by supervised learning, alongside any SB3 algorithm."""

from __future__ import annotations

import time
from contextlib import AbstractContextManager
from typing import Any, Literal, cast

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv, unwrap_vec_wrapper

from sb3_pgra.action_representation import ActionRepresentation
from sb3_pgra.action_set_growth import collect_on_new_actions, grow_action_set, new_action_count
from sb3_pgra.initial_phase import (
    PHASE_SIZES,
    AdaptiveSize,
    announcement,
    fit_in_rounds,
    phase_size,
    prepare_first_fit,
    progress,
    rounds_statistics,
    summary,
    warn_if_nothing_learned,
)
from sb3_pgra.table_logging import geometry_of, log_exploration, log_table_picture, log_table_statistics
from sb3_pgra.trainer import RepresentationTrainer, negative_count
from sb3_pgra.transitions import (
    TransitionBuffer,
    Transitions,
    collect_random_transitions,
    concatenate_transitions,
    select_rows,
)
from sb3_pgra.vec_action_embedding import VecActionEmbedding

# An env attribute naming the info entry that marks its informative transitions (transition_filter="auto").
INFORMATIVE_TRANSITION_ATTR = "informative_transition_key"


class ActionRepresentationCallback(BaseCallback):
    """
    PG-RA's supervised learning of the action representation (f̂ and ĝ), for any SB3 algorithm
    trained on a :class:`~sb3_pgra.VecActionEmbedding`-wrapped env.

    1. Initial phase, unless the module is already fitted (e.g. loaded from a trained model):
       ``initial_phase_steps`` uniformly random discrete actions and/or the ``initial_transitions``
       given (e.g. a recommender's click log,
       :meth:`~sb3_pgra.envs.click_model.ClickModel.logged_transitions`), then full passes over
       those transitions until the loss plateaus; the env is then reset so the algorithm's first
       observation is valid.
    2. Afterwards, unless ``freeze``: after every rollout, the new (s, a, s') tuples join a buffer
       of the ``replay_size`` most recent ones, and the module takes ``n_epochs * new / batch_size``
       gradient steps (the fraction carried over to the next rollout) on minibatches drawn from it.

    Only the transitions that reveal their action train f̂/ĝ when the env says which do
    (``transition_filter``): in a recommender, a recommendation the user ignored leaves s' as it
    would have been without it.

    The same holds for off-policy algorithms (DDPG/TD3 with :class:`~sb3_pgra.PGRATD3Policy`),
    whose "rollouts" are ``train_freq`` steps: the tuples come from the wrapper, not the replay
    buffer (which holds embeddings, not the actions they were mapped to), and the update
    frequency is one gradient step per ``batch_size / n_epochs`` new transitions either way.

    Logs ``pgra/...`` metrics (loss, action-prediction accuracy, table and exploration statistics,
    time spent) through the SB3 logger. The accuracy is over all actions, measured after the
    updates: on up to 4,096 initial transitions after the initial phase, on 64 transitions of
    the last minibatch after each later update.

    :param initial_phase_steps: Random-action env steps for the initial phase, or a named size
        (:func:`~sb3_pgra.initial_phase.phase_size`, 0 when ``initial_transitions`` are given):
        ``"fixed"``, 50 per action and at least 20k for a free table, 20k for rows from
        ``action_features`` (:func:`~sb3_pgra.initial_phase.auto_initial_phase_steps`);
        ``"adaptive"``, for a free table, rounds until the table generalises to held-out steps, at
        most the fixed size (:class:`~sb3_pgra.initial_phase.AdaptiveSize`, with what it was
        measured to cost and give); ``"auto"`` (the default): adaptive for on-policy learners
        (A2C, PPO, TRPO), fixed for off-policy ones (DDPG, TD3); 0 and no ``initial_transitions``
        skips the phase
    :param initial_transitions: (s, a, s') transitions to fit the initial phase on, in the
        env's own observation encoding, besides (or instead of) random ones
    :param transition_filter: Name of a boolean ``info`` entry: only transitions where it is true
        train f̂/ĝ (random ones of the initial phase included), e.g. ``"accepted"`` for
        :class:`~sb3_pgra.NGramRecommenderEnv`; ``None``: all; ``"auto"``: the env's
        ``informative_transition_key`` attribute if it has one, else ``None``
    :param freeze: Keep the table fixed after the initial phase (the paper on the Maze)
    :param learning_rate: Learning rate of f̂ and ĝ (Adam; the table's is SparseAdam with the sampled softmax)
    :param batch_size: Minibatch size
    :param n_epochs: Gradient steps per ``batch_size`` new transitions after the initial phase
    :param replay_size: How many recent transitions the post-initial updates sample from
    :param max_initial_epochs: Cap on the initial phase's passes
    :param plateau_tolerance: Relative loss improvement below which an initial epoch counts as flat
    :param plateau_patience: Flat epochs in a row that end the initial phase
    :param negative_samples: ``None``: the paper's softmax over all actions; an int ``K``: a sampled
        softmax over the taken action and ``K`` uniformly drawn others per minibatch, so no
        (batch, |A|) score matrix, and the table is trained by ``SparseAdam`` (lazy Adam: only the
        rows scored move); ``"auto"``: :func:`~sb3_pgra.trainer.auto_negative_samples`. With it, the loss is over
        K + 1 classes: its uniform value is ln(K + 1), not ln |A|
    :param table_image_every: Log the table's picture (:func:`~sb3_pgra.diagnostics.table_image`,
        TensorBoard image ``pgra/table``) after the initial phase and every this many later
        updates (0: after the initial phase only)
    :param projector: Also write the table, at the same times, to TensorBoard's embedding
        projector in the logger's folder, each row labelled by the env's ``item_ids`` if it has
        them (the recommenders' raw item ids), else by its action id
    :param seed: Seed for the random actions and minibatches (default: the model's seed)
    :param verbose: 1 (the default, as SB3's ``EvalCallback``): a line when the initial phase
        starts (its size) and its summary when it ends; 0: silent

    The initial phase runs before any RL step, so SB3's ``time/fps`` and ``time/time_elapsed``
    leave it out; its own ``pgra/initial_*`` keys (sizes, loss, ``collect_time_s``,
    ``fit_time_s``) are written at the step it ran at (0 for a fresh model).
    """

    def __init__(
        self,
        initial_phase_steps: int | str = "auto",
        initial_transitions: Transitions | None = None,
        transition_filter: str | None = "auto",
        freeze: bool = False,
        learning_rate: float = 1e-2,
        batch_size: int = 512,
        n_epochs: int = 1,
        replay_size: int = 50_000,
        max_initial_epochs: int = 100,
        plateau_tolerance: float = 2e-3,
        plateau_patience: int = 3,
        negative_samples: int | Literal["auto"] | None = "auto",
        table_image_every: int = 1000,
        projector: bool = False,
        seed: int | None = None,
        verbose: int = 1,
    ):
        super().__init__(verbose)
        if initial_phase_steps not in PHASE_SIZES and (not isinstance(initial_phase_steps, int) or initial_phase_steps < 0):
            raise ValueError(
                f"initial_phase_steps must be 'auto', 'adaptive', 'fixed' or an int >= 0, got {initial_phase_steps!r}."
            )
        if negative_samples not in ("auto", None) and (not isinstance(negative_samples, int) or negative_samples < 1):
            raise ValueError(f"negative_samples must be 'auto', None or an int >= 1, got {negative_samples!r}.")
        if not n_epochs > 0:
            raise ValueError(f"n_epochs must be > 0 (gradient steps per batch_size new transitions), got {n_epochs}.")
        sizes = {
            "batch_size": batch_size,
            "replay_size": replay_size,
            "max_initial_epochs": max_initial_epochs,
            "plateau_patience": plateau_patience,
        }
        for name, value in sizes.items():
            if value < 1:
                raise ValueError(f"{name} must be at least 1, got {value}.")
        if table_image_every < 0:
            raise ValueError(f"table_image_every must be >= 0 (0: after the initial phase only), got {table_image_every}.")
        if initial_transitions is not None and not isinstance(initial_transitions, Transitions):
            raise TypeError(
                f"initial_transitions must be sb3_pgra.Transitions(observations, actions, next_observations), "
                f"got {type(initial_transitions).__name__}."
            )
        self.initial_phase_steps = initial_phase_steps
        self.initial_transitions = initial_transitions
        self.transition_filter = transition_filter
        self.freeze = freeze
        self.learning_rate = learning_rate
        self.batch_size = batch_size
        self.n_epochs = n_epochs
        self.replay_size = replay_size
        self.max_initial_epochs = max_initial_epochs
        self.plateau_tolerance = plateau_tolerance
        self.plateau_patience = plateau_patience
        self.negative_samples = negative_samples
        self.table_image_every = table_image_every
        self.projector = projector
        self.n_updates = 0  # post-initial updates of f̂/ĝ
        self.seed = seed
        self.wrapper: VecActionEmbedding | None = None
        self.buffer = TransitionBuffer(replay_size)
        self.initial_phase_stats: dict[str, float] = {}
        self.added_actions_stats: list[dict[str, float]] = []  # one entry per add_actions()
        self.update_seconds = 0.0  # total time in post-initial representation updates
        self._pending_steps = 0.0
        self._trainer: RepresentationTrainer | None = None
        self._rng = np.random.default_rng(seed)
        self._rng_from_model = False

    @property
    def representation(self) -> ActionRepresentation:
        # A policy attribute SB3's BasePolicy does not declare (checked in _init_callback).
        return cast(ActionRepresentation, self.model.policy.action_representation)

    @property
    def trainer(self) -> RepresentationTrainer:
        """The supervised trainer of f̂ and ĝ (its optimisers), built when the callback is bound to a model."""
        if self._trainer is None:
            raise RuntimeError("The callback has no trainer before learn() binds it to a model.")
        return self._trainer

    # --- SB3 hooks ---------------------------------------------------------------------------------
    def _init_callback(self) -> None:
        env = self.model.get_env()
        wrapper = None if env is None else unwrap_vec_wrapper(env, VecActionEmbedding)
        if wrapper is None:
            raise ValueError(
                "ActionRepresentationCallback needs the training env wrapped in VecActionEmbedding "
                "(env = VecActionEmbedding(venv, embedding_dim=2)), and a PG-RA policy such as PGRAPolicy."
            )
        if not isinstance(getattr(self.model.policy, "action_representation", None), ActionRepresentation):
            raise ValueError(
                f"{type(self.model.policy).__name__} has no action_representation: use PGRAPolicy "
                "(or another sb3_pgra policy) with ActionRepresentationCallback."
            )
        # After A2C.load(path, env=...), the env's wrapper still holds its own table: use the model's.
        if wrapper.action_representation is not self.representation:
            wrapper.set_action_representation(self.representation)
            wrapper.publish_action_space(self.model)  # the model and the wrappers above carry the new table's space
        self.wrapper = wrapper
        wrapper.informative_key = self._informative_key()
        if self.seed is None and self.model.seed is not None and not self._rng_from_model:
            self._rng = np.random.default_rng(self.model.seed)  # once: later learn() calls go on with it
            self._rng_from_model = True
        # A new table (a loaded model) or a new loss (negative_samples changed) needs new optimisers.
        if self._trainer is None or not self._trainer.trains(self.representation, self.negative_samples):
            self._trainer = RepresentationTrainer(
                self.representation, self.learning_rate, self.batch_size, self.negative_samples, self._rng
            )
        else:  # the same optimisers go on; settings changed between learn() calls apply
            self._trainer.batch_size, self._trainer.negative_samples = self.batch_size, self.negative_samples
            self._trainer.rng = self._rng

    def _informative_key(self) -> str | None:
        if self.transition_filter != "auto":
            return self.transition_filter
        assert self.wrapper is not None
        venv = self.wrapper.venv
        return venv.get_attr(INFORMATIVE_TRANSITION_ATTR, [0])[0] if venv.has_attr(INFORMATIVE_TRANSITION_ATTR) else None

    def _on_training_start(self) -> None:
        # A module loaded from a trained model is already fitted (the flag is saved with it).
        if not bool(self.representation.fitted):
            n_steps = self._initial_phase_size()
            random_steps = isinstance(n_steps, AdaptiveSize) or n_steps > 0
            if random_steps or self.initial_transitions is not None:
                self.run_initial_phase(n_steps, progress_bar=bool(self.locals.get("progress_bar", False)))
            if random_steps:
                self._restart_episodes()

    def _on_rollout_start(self) -> None:
        # Recording starts with RL's first rollout, not here: a callback that steps the envs before
        # it (BehaviourCloningCallback's DAgger rounds) adds no tuple to ĝ's buffer.
        self._set_recording()

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        assert self.wrapper is not None
        recorded = self.wrapper.pop_recorded()
        if recorded is None:
            return
        transitions, embeddings, informative = recorded
        log_exploration(self.logger, transitions, embeddings)
        if self.wrapper.informative_key is not None:
            self.logger.record_mean("pgra/informative_fraction", float(informative.mean()))
            transitions = Transitions(*select_rows(transitions, informative))
        if self.freeze or transitions.size == 0:
            return
        start = time.perf_counter()
        self.buffer.add(transitions)
        if len(self.buffer) < self.batch_size:
            return  # too few transitions yet: minibatches would repeat the same few
        if not bool(self.representation.fitted):  # no initial phase: standardise ĝ's inputs now
            self.representation.transition_encoder.fit_input_normalization(
                *self.trainer.to_tensors(self.buffer.sample(len(self.buffer), self._rng))[::2]
            )
            self.representation.fitted.fill_(True)
        # n_epochs passes' worth of gradient steps per new transition, carried over between
        # rollouts: A2C's rollouts (40 transitions) are far smaller than a minibatch.
        self._pending_steps += self.n_epochs * transitions.size / self.batch_size
        n_steps = int(self._pending_steps)
        self._pending_steps -= n_steps
        if n_steps > 0:
            loss, accuracy = self.trainer.train_steps(self.buffer, n_steps)
            self.logger.record_mean("pgra/loss", loss)
            self.logger.record_mean("pgra/accuracy", accuracy)
            log_table_statistics(self.logger, self.representation)
            self.n_updates += 1
            if self.table_image_every and self.n_updates % self.table_image_every == 0:
                self._log_table_picture()
        elapsed = time.perf_counter() - start
        self.update_seconds += elapsed
        self.logger.record_mean("pgra/update_time_s", elapsed)

    def _on_training_end(self) -> None:
        if self.wrapper is not None:
            self.wrapper.recording = False
            self.wrapper.pop_recorded()  # a rollout cut short must not leak into the next learn()

    # --- the initial phase ------------------------------------------------------------------------
    def _initial_phase_size(self) -> int | AdaptiveSize:
        representation = self.representation
        return phase_size(
            self.initial_phase_steps,
            representation.n_actions,
            feature_rows=representation.action_features is not None,
            full_softmax=negative_count(self.negative_samples, representation.n_actions) is None,
            given=self.initial_transitions is not None,
            on_policy=isinstance(self.model, OnPolicyAlgorithm),
        )

    def run_initial_phase(self, n_steps: int | AdaptiveSize, progress_bar: bool = False) -> dict[str, float]:
        """
        Collect random-action transitions (those ``transition_filter`` keeps), add the
        ``initial_transitions``, and fit the module on them until the loss plateaus. Fills and
        returns ``initial_phase_stats``.

        :param n_steps: Number of random-action env steps, or the rule that takes them in rounds
            until the table generalises (:class:`~sb3_pgra.initial_phase.AdaptiveSize`:
            :func:`~sb3_pgra.initial_phase.phase_size` of ``initial_phase_steps``)
        :param progress_bar: Show a bar for the random steps and one for the fitting epochs (with
            the loss), as SB3's ``learn(progress_bar=True)`` does for training, which turns them on
        """
        wrapper = self.wrapper
        assert wrapper is not None
        start, collect_time = time.perf_counter(), 0.0
        given = 0 if self.initial_transitions is None else self.initial_transitions.size
        if self.verbose >= 1:
            print(announcement(n_steps, self.representation.n_actions, given, self.max_initial_epochs), flush=True)

        def collect(steps: int) -> Transitions:
            nonlocal collect_time
            began = time.perf_counter()
            with progress(progress_bar, total=steps, desc="PG-RA initial phase: random steps", unit="step") as bar:
                venv, key = wrapper.venv, wrapper.informative_key
                data = collect_random_transitions(venv, steps, self._rng, key, None if bar is None else bar.update)
            collect_time += time.perf_counter() - began
            return data

        def epoch_bar() -> AbstractContextManager[Any]:
            return progress(progress_bar, total=self.max_initial_epochs, desc="PG-RA initial phase: fitting", unit="epoch")

        if isinstance(n_steps, AdaptiveSize):
            data, rounds = fit_in_rounds(n_steps, self.trainer, collect, self._prepare_fit, self.max_initial_epochs, epoch_bar)
            fit, classes = rounds_statistics(rounds), self.representation.n_actions  # the rounds' losses are over all
        else:
            parts = [] if self.initial_transitions is None else [self.initial_transitions]
            parts += [collect(n_steps)] if n_steps > 0 else []
            data = self._prepare_fit(concatenate_transitions(parts) if parts else None)
            with epoch_bar() as bar:
                epochs, loss, accuracy = self.trainer.fit_until_plateau(
                    data, self.max_initial_epochs, self.plateau_tolerance, self.plateau_patience, bar
                )
            fit = {"random_steps": float(n_steps), "epochs": float(epochs), "loss": loss, "accuracy": accuracy}
            classes = self.trainer.loss_classes
        self.buffer.add(data)
        self.representation.fitted.fill_(True)
        self.initial_phase_stats = {
            "transitions": float(data.size),
            "random_steps": fit.pop("random_steps"),
            "given_transitions": float(given),
            "epochs": fit.pop("epochs"),
            "loss": fit.pop("loss"),
            "uniform_loss": float(np.log(classes)),  # an unlearned table's loss, to compare with
            "accuracy": fit.pop("accuracy"),
            "collect_time_s": collect_time,
            "fit_time_s": time.perf_counter() - start - collect_time,
            **fit,  # the rounds' own figures
            **geometry_of(self.representation, wrapper.venv),
        }
        self._log_table_picture()
        for key, value in self.initial_phase_stats.items():
            self.logger.record(f"pgra/initial_{key}", value)
        log_table_statistics(self.logger, self.representation)
        self.logger.dump(step=self.num_timesteps)  # at the step the phase ran at, before the first rollout's keys
        warn_if_nothing_learned(self.initial_phase_stats)
        if self.verbose >= 1:
            print(summary(self.initial_phase_stats, self.representation.n_actions))
        # SB3's fps and time_elapsed count from learn()'s start: leave the phase out of them.
        self.model.start_time += int((time.perf_counter() - start) * 1e9)
        return self.initial_phase_stats

    # --- a growing action set ---------------------------------------------------------------------
    def add_actions(
        self,
        venv: VecEnv,
        n_steps: int | str = "auto",
        rows: np.ndarray | None = None,
        features: np.ndarray | None = None,
        progress_bar: bool = False,
    ) -> dict[str, float]:
        """
        Continue on an env that has gained actions (a catalogue's new items, an agent's new
        actuators), between two ``learn()`` calls: the policy is kept as it is (it acts in the
        embedding space), and the table grows by one row per new action. A free table's new rows
        are fitted on ``n_steps`` transitions that take them (uniformly random new actions) with
        ĝ, τ and the old rows fixed, so the actions the policy already uses stay where they were;
        rows computed from ``action_features`` come from the new actions' ``features`` at once.
        Later updates (unless ``freeze``) then train the whole module, new actions included.

        :param venv: The env to go on with, as the training env's :class:`~sb3_pgra.VecActionEmbedding`
            wraps it (what the wrapper's ``venv`` was): the same observations and its first
            ``n_actions`` actions the same; the actions past them are the new ones
        :param n_steps: Random-action env steps on the new actions (free table); ``"auto"``: 50
            per new action (as :func:`~sb3_pgra.initial_phase.auto_initial_phase_steps`, whose 20k floor is for a whole table)
        :param rows: Optional a-priori rows for the new actions (``(n_new, d)``, in ``[-1, 1]``)
            to start their fitting from; random otherwise
        :param features: The new actions' features, ``(n_new, k)``: required for rows from
            ``action_features``, refused for a free table
        :param progress_bar: Show bars for the random steps and the fitting, as the initial phase does
        :return: The phase's statistics (also logged as ``pgra/added_...``)
        """
        if self.wrapper is None:
            raise RuntimeError("add_actions() needs a callback bound to its model: call it after a first learn().")
        representation = self.representation
        n_before = representation.n_actions
        n_new = new_action_count(representation, self.wrapper, venv, n_steps)
        stats = {"actions": float(n_new), "transitions": 0.0}
        data = None
        if representation.row_encoder is None:  # collected first: a failure leaves the model as it was
            steps = 50 * n_new if n_steps == "auto" else int(n_steps)
            new_ids = np.arange(n_before, n_before + n_new)
            data, collect_stats = collect_on_new_actions(
                venv, new_ids, steps, self._rng, self.wrapper.informative_key, progress_bar
            )
            stats.update(collect_stats)
        grow_action_set(self.model, self.wrapper, self.trainer, venv, rows, features)
        self._init_callback()  # a loss that is now sampled (more actions) gets its optimisers
        if data is not None:
            stats.update(self._fit_new_rows(data, n_before, progress_bar))
        self._restart_episodes()
        for key, value in stats.items():
            self.logger.record(f"pgra/added_{key}", value)
        log_table_statistics(self.logger, self.representation)
        self.added_actions_stats.append(stats)
        return stats

    def _fit_new_rows(self, data: Transitions, first: int, progress_bar: bool) -> dict[str, float]:
        start = time.perf_counter()
        with progress(progress_bar, total=self.max_initial_epochs, desc="PG-RA new actions: fitting", unit="epoch") as bar:
            epochs, loss, accuracy = self.trainer.fit_new_rows(
                data, first, self.max_initial_epochs, self.plateau_tolerance, self.plateau_patience, bar
            )
        self.buffer.add(data)
        # The accuracy is of the new actions' transitions, over all actions.
        return {"epochs": float(epochs), "loss": loss, "accuracy": accuracy, "fit_time_s": time.perf_counter() - start}

    def _prepare_fit(self, data: Transitions | None) -> Transitions:
        assert self.wrapper is not None
        return prepare_first_fit(self.trainer, data, self.wrapper.informative_key, self.seed or 0)

    def _restart_episodes(self) -> None:
        restart_episodes(self.model)  # the random phase stepped the envs

    # --- updates ---------------------------------------------------------------------------------
    def _set_recording(self) -> None:
        assert self.wrapper is not None
        self.wrapper.recording = True  # also when frozen: the exploration statistics need the tuples

    # --- logging ---------------------------------------------------------------------------------
    def _log_table_picture(self) -> None:
        assert self.wrapper is not None
        log_table_picture(self.logger, self.representation, self.wrapper.venv, self.projector, self.n_updates)


def restart_episodes(model: BaseAlgorithm) -> None:
    """
    Start RL from a fresh reset of ``model``'s envs, through every wrapper, after something other
    than the algorithm stepped them (the initial phase's random steps, DAgger's rounds).
    """
    env = model.env
    if env is None:
        raise ValueError("The model has no env to restart: pass one to its constructor or set_env().")
    # SB3 types _last_obs without VecEnvObs's tuple observations, and ignores this same assignment itself.
    model._last_obs = env.reset()  # type: ignore[assignment]
    model._last_episode_starts = np.ones((env.num_envs,), dtype=bool)
    vec_normalize = getattr(model, "_vec_normalize_env", None)
    if vec_normalize is not None and hasattr(model, "_last_original_obs"):
        model._last_original_obs = vec_normalize.get_original_obs()

"""A warm start for the policy from logged behaviour (a recommender's click log), before any RL step."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from functools import partial
from typing import cast

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.td3.policies import TD3Policy

from sb3_pgra.action_representation import ActionRepresentation
from sb3_pgra.callbacks import restart_episodes
from sb3_pgra.td3_policies import action_scale
from sb3_pgra.trainer import grow_optimizer_state
from sb3_pgra.transitions import Transitions

Expert = Callable[[VecEnv], np.ndarray]
ClonablePolicy = ActorCriticPolicy | TD3Policy


class BehaviourCloningCallback(BaseCallback):
    """
    Fit an actor-critic policy (A2C, PPO, TRPO) or a DPG-RA actor (DDPG, TD3 with
    :class:`~sb3_pgra.PGRATD3Policy`) to logged behaviour when training starts, once: the logged
    action becomes the policy's deterministic choice in the logged state. A PG-RA policy's
    Gaussian mean, or a DPG-RA actor's output, is regressed onto the logged action's row of the
    table (so put this callback after :class:`~sb3_pgra.ActionRepresentationCallback`, whose
    initial phase fits the table first); a discrete policy's softmax is fitted by cross-entropy.
    A DPG-RA actor's target starts as its clone, and its critic is left to RL. DDPG and TD3 act
    uniformly at random until ``learning_starts``: the clone acts from then on (set it low to
    collect with the clone from the start). Measured on the recommenders'
    click logs (RESULTS, "A warm start from the click log": 1,498 and 1,844 rows in 16-D, about 26k distinct states), the
    deterministic PG-RA policy then took the logged action in 4-6% of the logged states, a softmax
    in 13-31%, with logged or modal targets alike; a cross-entropy through the fixed table's softmax
    did no better. Cloning closer (256 x 256 networks, 160 epochs: agreement 2-3x) halved both
    learners' returns after RL ("A closer warm start"), and RL's updates undo a close clone unless
    cloning goes on between them (below). The same log warm-starts vanilla and PG-RA alike. The
    table, the std and the value head's own layers are left as they are (a features extractor the
    two heads share moves with the policy), and the policy's own optimiser is not stepped.

    With an ``expert``, DAgger (Ross et al., 2011) follows the fit on the log: the policy's
    deterministic choice is played in the training envs, every state it visits is labelled with the
    expert's action there, and the policy is fitted again on the log's targets and every labelled
    state so far, ``dagger_rounds`` times. A clone of the log alone is fitted on the log's states,
    but deployed in the states its own choices lead to (on the recommenders, 51-77% of them never
    in the log: RESULTS, "The bandit's policies played in the env"). These steps are not RL's: they
    do not count in ``num_timesteps``, no reward is read, no tuple reaches ĝ's buffer (its
    callback records from RL's first rollout on; a ``VecNormalize`` does count them, as any step of
    the training env), and RL starts from a fresh reset. (The ``imitation`` library's DAgger
    fits the log-likelihood, the std included; a PG-RA mean needs its regression onto the rows, the
    std left to RL.)

    With ``critic_warmup_steps``, RL's first updates fit the value head alone, the policy left as
    cloned: the critic is untrained until then, and its advantages could move the policy off its
    clone. Measured on the recommenders (RESULTS §56, seed 0), that did not keep the clone: after
    25k steps of the value head alone, the policy fell off its clone as soon as it trained too.

    With ``cloning_during_rl``, RL's updates alternate with cloning steps on every target (the log's
    and DAgger's), as DAPG (Rajeswaran et al., 2018) adds the cloning loss to the policy gradient:
    the clone stays an anchor, not only a start. Measured on the recommenders (RESULTS §56,
    `-followed`, 3 seeds, 100k steps after 4 rounds of DAgger on the log's mode): vanilla A2C's
    clone returned 0.85-0.99 of that mode on Tutorials before RL. Without cloning steps, RL lost a
    third of it within 25k steps. With one cloning minibatch per update, it ended at 0.92-0.99 of
    one-step greedy, and as high with RL's learning rate at 0: the cloning steps earned it.

    With ``fit_rows``, a PG-RA mean (a DPG-RA actor's output) is fitted by cross-entropy over its
    similarity to every row, the mapping's metric at τ = 1, and the table's rows are fitted with it
    (:class:`PolicyCloner`): the regression cannot separate two targets whose rows lie close, and
    the rows the initial phase placed for ĝ need not be where the clone's means can reach. With the
    table as the initial phase left it, the regression took the log's mode in 4% (Tutorials) and 8%
    (SoftwareTools) of the logged states, against 38% and 22% for a softmax (RESULTS §60); with the
    rows fitted too, 10% and 18%, and A2C + PG-RA then returned 1.53x as much on Tutorials and as
    much on SoftwareTools (§61). The table then holds the clone's rows.
    :class:`~sb3_pgra.ActionRepresentationCallback`'s online updates (unless ``freeze``) go on
    moving them by ĝ's loss, and ``cloning_during_rl`` by the clone's, under ``freeze`` too.

    Logs ``pgra/cloning_loss`` (the last epoch's mean) and ``pgra/cloning_agreement`` (the share of
    logged states whose logged action the policy's deterministic choice now is) at the step it ran at;
    with DAgger, ``pgra/cloning_dagger_agreement`` (the share of the last round's visited states
    where the policy, before that round's fit, chose the expert's action) and
    ``pgra/cloning_dagger_env_steps``; with ``cloning_during_rl``, ``pgra/cloning_during_rl_loss``
    after each rollout.

    :param transitions: Logged (s, a, s') transitions in the policy's observation encoding (the
        env's own; under ``VecNormalize(norm_obs=True)``, normalise them first) and action ids (e.g.
        ``NGramRecommenderEnv.logged_transitions``); ``s'`` is not used
    :param targets: ``"logged"``: every logged action is a target; ``"mode"``: each distinct
        logged state (compared exactly; a recommender's n-gram contexts repeat) has one target, its
        most frequent logged action, so a PG-RA mean is regressed onto one row per state
    :param epochs: Passes over the transitions (over the distinct states with ``"mode"``)
    :param batch_size: Minibatch size
    :param learning_rate: Adam's learning rate
    :param seed: Seed of the minibatch order
    :param expert: DAgger's labeller: the name of a method of the env that returns the expert's
        action in the env's current state, called on every env through ``env_method`` (e.g.
        ``"most_likely_next_item"`` of :class:`~sb3_pgra.envs.NGramRecommenderEnv`: the log's own
        most frequent next click in that context, no reward read), or a callable that takes the
        training VecEnv and returns one action per env. ``None``: the log only
    :param dagger_rounds: Rounds of DAgger after the fit on the log (with an ``expert`` only)
    :param dagger_steps: Env steps per round, over all the training envs
    :param critic_warmup_steps: RL steps (these count in ``num_timesteps``) whose updates train the
        value head only: every other parameter of the policy but a PG-RA table's (a DPG-RA policy's
        actor) is frozen until a rollout ends past them (counted from ``learning_starts`` for DDPG
        and TD3, whose first update comes then), in this callback's ``learn()`` calls only: between
        them (a model saved, or trained on without the callback) every parameter trains. 0: none
    :param cloning_during_rl: Cloning minibatches after each rollout (an off-policy algorithm's:
        each ``train_freq`` collection), before RL's update on it (none during the critic's
        warm-up); 0: the warm start only
    :param fit_rows: Fit a PG-RA or DPG-RA policy by cross-entropy over the rows, the rows too
        (above); ``False``: regress its mean onto the target's row, the table left as it is
    :param verbose: 1: a line when it is done
    """

    def __init__(
        self,
        transitions: Transitions,
        targets: str = "logged",
        epochs: int = 10,
        batch_size: int = 256,
        learning_rate: float = 1e-3,
        seed: int = 0,
        expert: str | Expert | None = None,
        dagger_rounds: int = 0,
        dagger_steps: int = 4096,
        critic_warmup_steps: int = 0,
        cloning_during_rl: int = 0,
        fit_rows: bool = False,
        verbose: int = 0,
    ):
        super().__init__(verbose)
        if not isinstance(transitions, Transitions) or transitions.size == 0:
            raise ValueError("BehaviourCloningCallback needs logged sb3_pgra.Transitions, at least one.")
        if targets not in ("logged", "mode"):
            raise ValueError(f"targets must be 'logged' or 'mode', got {targets!r}.")
        if targets == "mode" and isinstance(transitions.observations, dict):
            raise ValueError("targets='mode' compares flat observations: Dict observations need targets='logged'.")
        if epochs < 1 or batch_size < 1:
            raise ValueError(f"epochs and batch_size must be at least 1, got {epochs} and {batch_size}.")
        if dagger_rounds < 0 or dagger_steps < 1:
            raise ValueError(f"dagger_rounds must be at least 0 and dagger_steps 1, got {dagger_rounds} and {dagger_steps}.")
        if critic_warmup_steps < 0 or cloning_during_rl < 0:
            raise ValueError(
                "critic_warmup_steps and cloning_during_rl must be at least 0, "
                f"got {critic_warmup_steps} and {cloning_during_rl}."
            )
        if dagger_rounds > 0 and expert is None:
            raise ValueError("DAgger needs an expert to label the visited states: pass expert= (an env method or a callable).")
        if dagger_rounds > 0 and isinstance(transitions.observations, dict):
            raise ValueError("DAgger stacks flat observations: Dict observations need dagger_rounds=0.")
        self.transitions = transitions
        self.targets = targets
        self.epochs = epochs
        self.batch_size = batch_size
        self.learning_rate = learning_rate
        self.seed = seed
        self.expert = expert
        self.dagger_rounds = dagger_rounds
        self.dagger_steps = dagger_steps
        self.dagger_agreements: list[float] = []
        self.critic_warmup_steps = critic_warmup_steps
        self._frozen: list[th.nn.Parameter] = []
        self._warmup_end = 0
        self.cloning_during_rl = cloning_during_rl
        self.fit_rows = fit_rows
        self._cloner: PolicyCloner | None = None
        self.done = False
        self.stats: dict[str, float] = {}

    def _on_training_start(self) -> None:
        if self.done:  # a later learn() goes on from the policy as RL left it, in the warm-up if it is not over
            self._set_frozen(True)
            return
        policy = self.model.policy
        table = getattr(policy, "action_representation", None)
        if not isinstance(policy, ActorCriticPolicy) and not (isinstance(policy, TD3Policy) and table is not None):
            raise TypeError(
                "BehaviourCloningCallback fits actor-critic policies (A2C, PPO, TRPO) and DPG-RA's (DDPG, TD3 with "
                f"PGRATD3Policy), got {type(policy).__name__}."
            )
        if table is not None and not bool(table.fitted) and getattr(table, "random_table", True):
            warnings.warn(
                "BehaviourCloningCallback fits a PG-RA policy onto a table that was never fitted: put it after "
                "ActionRepresentationCallback in the callback list, whose initial phase fits the table first.",
                stacklevel=3,
            )
        logged_obs = obs_as_tensor(self.transitions.observations, policy.device)
        logged_actions = th.as_tensor(self.transitions.actions, dtype=th.long, device=policy.device)
        observations, actions = logged_obs, logged_actions
        if self.targets == "mode":
            states, modes = modal_actions(np.asarray(self.transitions.observations), np.asarray(self.transitions.actions))
            observations = obs_as_tensor(states, policy.device)
            actions = th.as_tensor(modes, dtype=th.long, device=policy.device)
        cloner = partial(
            PolicyCloner, policy, batch_size=self.batch_size, learning_rate=self.learning_rate, fit_rows=self.fit_rows
        )
        loss = cloner(observations, actions, seed=self.seed).fit(self.epochs)
        for round_ in range(self.dagger_rounds):
            visited, labels = self._visit(policy.device)
            self.dagger_agreements.append(agreement_with(policy, visited, labels))
            # DAgger refuses Dict observations: these are tensors
            observations, actions = th.cat([cast(th.Tensor, observations), visited]), th.cat([actions, labels])
            loss = cloner(observations, actions, seed=self.seed + 1 + round_).fit(self.epochs)
        if isinstance(policy, TD3Policy):  # its target actor starts as the clone, as SB3 starts it as the actor
            policy.actor_target.load_state_dict(policy.actor.state_dict())
        # on the log itself, whatever the targets
        self.stats = {"loss": loss, "agreement": agreement_with(policy, logged_obs, logged_actions)}
        if self.dagger_rounds:
            self.stats.update(dagger_agreement=self.dagger_agreements[-1], dagger_env_steps=float(self._steps_taken))
            restart_episodes(self.model)
        for key, value in self.stats.items():
            self.logger.record(f"pgra/cloning_{key}", value)
        if self.verbose >= 1:
            print(f"Behaviour cloning: {len(actions):,} targets ({self.targets}), {self.epochs} epochs, "
                  f"the logged action chosen in {self.stats['agreement']:.1%} of the logged states")  # fmt: skip
            if self.dagger_rounds:
                steps = self._steps_per_env * self.training_env.num_envs
                print(f"DAgger: {self.dagger_rounds} rounds of {steps:,} steps, the expert's action "
                      f"chosen in {self.stats['dagger_agreement']:.1%} of the last round's states")  # fmt: skip
        if self.cloning_during_rl:  # before the warm-up freezes the actor: its Adam keeps every parameter
            self._cloner = cloner(observations, actions, seed=self.seed)
        if self.critic_warmup_steps:
            self._frozen = [param for param in actor_parameters(policy) if param.requires_grad]
            self._set_frozen(True)
            # an off-policy algorithm acts uniformly and trains nothing until learning_starts
            first_update = max(self.num_timesteps, getattr(self.model, "learning_starts", 0))
            self._warmup_end = first_update + self.critic_warmup_steps
        self.done = True

    def _on_training_end(self) -> None:
        # the freeze holds within this callback's learn() calls only: a model saved, or trained on
        # without the callback, before the warm-up's end has an actor that trains
        self._set_frozen(False)

    def _set_frozen(self, frozen: bool) -> None:
        for param in self._frozen:
            param.requires_grad_(not frozen)

    def _on_rollout_end(self) -> None:
        # before the update on this rollout: past the warm-up, the policy trains too
        if self._frozen and self.num_timesteps > self._warmup_end:
            self._set_frozen(False)
            self._frozen = []
        if self._cloner is not None and not self._frozen:
            self.logger.record("pgra/cloning_during_rl_loss", self._cloner.step(self.cloning_during_rl))

    def _on_step(self) -> bool:
        return True

    @property
    def _steps_taken(self) -> int:
        return self.dagger_rounds * self._steps_per_env * self.training_env.num_envs

    @property
    def _steps_per_env(self) -> int:
        return math.ceil(self.dagger_steps / self.training_env.num_envs)

    def _expert_actions(self, env: VecEnv) -> np.ndarray:
        assert self.expert is not None  # DAgger has one
        labels = env.env_method(self.expert) if isinstance(self.expert, str) else self.expert(env)
        labels = np.asarray(labels).reshape(-1)
        if labels.shape != (env.num_envs,):
            raise ValueError(f"The expert gave {labels.size} actions for {env.num_envs} envs: it must give one per env.")
        return labels

    def _visit(self, device: th.device) -> tuple[th.Tensor, th.Tensor]:
        """:return: The states the policy's deterministic choice visits in the training envs, the expert's action in each"""
        env = self.model.get_env()
        assert env is not None  # learn() has an env
        states, labels = [], []
        obs = cast(np.ndarray, env.reset())  # flat: DAgger refuses Dict observations
        for _ in range(self._steps_per_env):
            states.append(np.asarray(obs))
            labels.append(self._expert_actions(env))
            actions, _ = self.model.predict(obs, deterministic=True)
            obs = cast(np.ndarray, env.step(actions)[0])
        observations = th.as_tensor(np.concatenate(states).astype(np.float32), device=device)
        return observations, th.as_tensor(np.concatenate(labels), dtype=th.long, device=device)


def actor_parameters(policy: ClonablePolicy) -> list[th.nn.Parameter]:
    """
    :return: The policy's parameters but the value head's own (its layers, and its features
        extractor if not shared) and a PG-RA table's; a DPG-RA policy's actor's (not its target's)
    """
    if isinstance(policy, TD3Policy):
        return list(policy.actor.parameters())
    critic = [policy.mlp_extractor.value_net, policy.value_net]
    if not policy.share_features_extractor:
        critic.append(policy.vf_features_extractor)
    table = getattr(policy, "action_representation", None)
    kept = {id(param) for module in [*critic, *([table] if table is not None else [])] for param in module.parameters()}
    return [param for param in policy.parameters() if id(param) not in kept]


def _rows(observations: PyTorchObs, rows: th.Tensor) -> PyTorchObs:
    if isinstance(observations, dict):
        return {key: value[rows] for key, value in observations.items()}
    return observations[rows]


class PolicyCloner:
    """
    Minibatch steps of behaviour cloning of ``actions`` in ``observations`` (tensors on the policy's
    device), with an Adam of its own over the policy's parameters but a PG-RA table's (a DPG-RA
    policy's: its actor's): cross-entropy for a softmax, the squared distance to the action's row
    of a PG-RA policy's Gaussian mean or a DPG-RA actor's output (the rows read once per epoch or
    :meth:`step`, as the table is then: it moves between RL's updates, not within them). No
    gradient is left behind.

    With ``fit_rows``, that mean or output (scaled to the table's space, as the mapping scores it)
    is fitted by cross-entropy over its similarity to every row, the mapping's metric at τ = 1,
    ``batch_size`` times ``n_actions`` scores per step, and the table's rows are among the
    parameters. Every row is scored, retired ones too, as in ĝ's loss. That cross-entropy falls
    without bound as the point moves away along its target row's direction, so a squared penalty
    on how far the point lies outside ``[-1, 1]^d``, where the rows are, keeps it among them
    (an unsquashed mean would otherwise leave the table: its Gaussian's samples then all map to
    the edge rows).

    :param policy: The policy to fit
    :param observations: The states
    :param actions: The action id to take in each
    :param batch_size: Minibatch size
    :param learning_rate: Adam's learning rate
    :param seed: Seed of the minibatch order
    :param fit_rows: Fit the table's rows too, by the cross-entropy over them (a PG-RA or DPG-RA policy)
    """

    def __init__(
        self,
        policy: ClonablePolicy,
        observations: PyTorchObs,
        actions: th.Tensor,
        batch_size: int = 256,
        learning_rate: float = 1e-3,
        seed: int = 0,
        fit_rows: bool = False,
    ):
        self.policy, self.observations, self.actions, self.batch_size = policy, observations, actions, batch_size
        self.table: ActionRepresentation | None = getattr(policy, "action_representation", None)
        if fit_rows and self.table is None:
            raise ValueError(
                f"fit_rows fits a PG-RA table's rows, and {type(policy).__name__} has none: use PGRAPolicy or PGRATD3Policy, "
                "or fit_rows=False for a softmax policy."
            )
        self.fitted_table = self.table if fit_rows else None  # the table whose rows this cloner fits
        frozen = set() if self.table is None else {id(param) for param in self.table.parameters()}
        fitted = policy.actor if isinstance(policy, TD3Policy) else policy  # DPG-RA: the critic is RL's alone
        parameters = [param for param in fitted.parameters() if param.requires_grad and id(param) not in frozen]
        if self.fitted_table is not None:  # dense gradients through tanh(W): Adam, not SparseAdam
            parameters += self.fitted_table.table_parameters()
        self.optimizer = th.optim.Adam(parameters, lr=learning_rate)
        self.generator = th.Generator().manual_seed(seed)
        self._rows_held = 0 if self.fitted_table is None else self.fitted_table.n_actions

    def _loss(self, observations: PyTorchObs, targets: th.Tensor, rows: th.Tensor | None) -> th.Tensor:
        if isinstance(self.policy, TD3Policy):  # its tanh actor spans the symmetric action box, scaled to [-1, 1]
            assert rows is not None  # DPG-RA's policies hold a table
            scale, output = action_scale(self.policy, rows), self.policy.actor(observations)
            if self.fitted_table is not None:
                return self._row_cross_entropy(self.fitted_table, output * scale, rows, targets)
            return ((output - rows[targets] / scale) ** 2).sum(dim=1).mean()
        distribution = self.policy.get_distribution(observations)
        if rows is None:
            return -distribution.log_prob(targets).mean()
        if self.fitted_table is not None:
            return self._row_cross_entropy(self.fitted_table, distribution.mode(), rows, targets)
        return ((distribution.mode() - rows[targets]) ** 2).sum(dim=1).mean()

    @staticmethod
    def _row_cross_entropy(table: ActionRepresentation, points: th.Tensor, rows: th.Tensor, targets: th.Tensor) -> th.Tensor:
        outside = (points.abs() - 1.0).clamp(min=0.0).pow(2).sum(dim=1).mean()
        return F.cross_entropy(table.query(points) @ table.score_matrix(rows), targets) + outside

    def fit(self, epochs: int) -> float:
        """:return: The last epoch's mean loss, after ``epochs`` passes over the targets"""
        losses: list[float] = []
        for _ in range(epochs):
            order = th.randperm(len(self.actions), generator=self.generator)
            losses = self._steps(th.split(order, self.batch_size))
        return float(np.mean(losses))

    def step(self, minibatches: int) -> float:
        """:return: The mean loss of ``minibatches`` minibatches drawn at random from the targets"""
        draws = th.randint(len(self.actions), (minibatches, self.batch_size), generator=self.generator)
        return float(np.mean(self._steps(list(draws))))

    def _steps(self, batches: list[th.Tensor] | tuple[th.Tensor, ...]) -> list[float]:
        table_rows = None
        if self.fitted_table is not None:
            self._grow_with(self.fitted_table)
        elif self.table is not None:
            with th.no_grad():  # all K rows once, not per minibatch (rows from features recompute them)
                table_rows = self.table.action_embeddings()
        losses = []
        for rows in batches:
            if self.fitted_table is not None:  # the rows as they are now, through autograd
                table_rows = self.fitted_table.action_embeddings()
            loss = self._loss(_rows(self.observations, rows), self.actions[rows], table_rows)
            self.optimizer.zero_grad()
            loss.backward()
            self.optimizer.step()
            losses.append(loss.item())
        self.policy.zero_grad()  # leave no gradient for the next RL update
        return losses

    def _grow_with(self, table: ActionRepresentation) -> None:
        """Give rows appended to a free table since the last step (a catalogue that grew) their own Adam state."""
        if table.raw_embeddings is not None and table.n_actions != self._rows_held:
            grow_optimizer_state(self.optimizer, table.raw_embeddings, self._rows_held)
        self._rows_held = table.n_actions


def clone_policy(
    policy: ClonablePolicy,
    observations: PyTorchObs,
    actions: th.Tensor,
    epochs: int,
    batch_size: int = 256,
    learning_rate: float = 1e-3,
    seed: int = 0,
) -> float:
    """
    Behaviour cloning of ``actions`` in ``observations`` for ``epochs`` passes, with a fresh
    :class:`PolicyCloner`.

    :return: The last epoch's mean loss
    """
    return PolicyCloner(policy, observations, actions, batch_size, learning_rate, seed).fit(epochs)


def agreement_with(policy: BasePolicy, observations: PyTorchObs, actions: th.Tensor) -> float:
    """:return: The share of ``observations`` where the policy's deterministic choice is ``actions``"""
    with th.no_grad():
        chosen = [deterministic_actions(policy, _rows(observations, rows)) for rows in th.split(th.arange(len(actions)), 4096)]
    return float((th.cat(chosen) == actions).float().mean())


def deterministic_actions(policy: BasePolicy, observations: PyTorchObs) -> th.Tensor:
    """:return: The policy's deterministic action ids in ``observations``, through a PG-RA table (as deployed)"""
    choice = policy._predict(observations, deterministic=True)  # a PG-RA policy's mode_samples, a DPG-RA's k-NN too
    table = getattr(policy, "action_representation", None)
    if table is None:
        return choice.flatten()
    if policy.squash_output:  # a tanh actor's [-1, 1], scaled to the symmetric action box
        choice = choice * action_scale(policy, choice)
    return table.map_to_actions(choice)


def modal_actions(observations: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:return: The distinct observations (rows compared exactly) and each one's most frequent action (smallest id on ties)"""
    states, state_of = np.unique(observations.reshape(len(observations), -1), axis=0, return_inverse=True)
    state_of = state_of.reshape(-1)
    pairs, counts = np.unique(np.stack([state_of, actions]), axis=1, return_counts=True)
    # Per state, the pair of the largest count: sort by (state, -count, action) and keep each state's first.
    order = np.lexsort((pairs[1], -counts, pairs[0]))
    first = order[np.r_[True, pairs[0][order][1:] != pairs[0][order][:-1]]]
    return states.reshape(len(states), *observations.shape[1:]), pairs[1][first]

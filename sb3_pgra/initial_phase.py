"""
How many random transitions the initial phase takes (:func:`phase_size`), and, when it is
``"adaptive"``, how long it fits them: rounds of random steps, doubling, each fitted until the
loss on held-out steps stops improving, until the table predicts held-out steps about as well as
those it was fitted on.

Measured (``benchmarks/RESULTS.md``, "A user's first hour"): a fixed 50 transitions per action
spent most of the phase fitting data the table did not need. At 16 per action, Maze-2^8 and 2^12
reached the R² of 50 per action against the true displacements (0.868 against 0.870, 0.884
against 0.886), and a 2,000-action env of random 2-D moves peaked at 8 per action (0.956 against
0.871 at 50). The held-out loss alone does not say when to stop collecting (on the 2,000 moves it
kept improving while R² fell), but the generalisation gap does: (held-out loss − training loss) /
(untrained loss − held-out loss) fell below 0.15 at 16, 16 and 8 per action on those three envs,
where their R² was already within 0.02 of the best.

Between 1,024 and 8,192 actions, where the later updates use the full softmax, the rounds fit a
sampled one (255 negatives): on Maze-2^12 at 32,768 transitions it reached the full softmax's R²
(0.866 against 0.868 after 20 epochs) at a fifth of its time per epoch. The losses the rounds
compare are always measured over all actions.

Its effect against the fixed phase (``python -m benchmarks.initial_phase --sizes fixed
adaptive``, 2 seeds): R² as high or higher on Maze-2^8, 2^12 and the 2,000 moves, in 0.53-0.61,
0.32-0.39 and 0.13-0.21 of the wall time; but rows less spread over the box on Maze-2^8 (a
uniform box point picks a move of mean length 0.44 against 0.55-0.57). So it is the default
(``"auto"``) for on-policy learners, which explore from their Gaussian's mean (A2C and PPO
solved every Maze-2^8 and 2^12 seed with it), not for DDPG and TD3, whose uniform warm-up reads
that spread (:func:`phase_size`).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass
from typing import Any

import numpy as np
from stable_baselines3.common import callbacks as sb3_callbacks

from sb3_pgra.diagnostics import action_echo
from sb3_pgra.trainer import RepresentationTrainer
from sb3_pgra.transitions import Transitions, concatenate_transitions, select_rows

FIRST_ROUND_PER_ACTION = 8  # random steps per action in the first round
MIN_FIRST_ROUND = 2048  # ... and at least this many
HELD_OUT_SHARE = 0.25  # held-out steps per round, as a share of the first round's (at least MIN_HELD_OUT)
MIN_HELD_OUT = 2048
GAP_SHARE = 0.15  # the table generalises once its held-out gap is below this share of its gain
MIN_GAIN_SHARE = 0.01  # an epoch that improves the held-out loss by less than this share of the gain is flat
MEASURED_ROWS = 4096  # training transitions the gap's training loss is measured on, at most
PHASE_NEGATIVES = 255  # the rounds' sampled softmax ...
PHASE_SAMPLED_ABOVE = 1024  # ... above this many actions (up to the full softmax's limit, SAMPLED_SOFTMAX_ABOVE)


def auto_initial_phase_steps(n_actions: int, feature_rows: bool = False) -> int:
    """
    Default size of the random-action phase. A free table: enough transitions to see every action
    ~50 times (measured on the Maze: its structure needs tens of samples per action), at least 20k.
    Rows computed from ``action_features``: 20k whatever |A|, as their parameters do not grow with
    it (measured on the Maze, rows from actuator bits: R² 0.94-0.97 from 20k at 2^12 to 2^20
    actions, benchmarks/RESULTS.md, "A million actions").

    :param n_actions: |A|
    :param feature_rows: The rows come from ``action_features``
    """
    return 20_000 if feature_rows else max(20_000, 50 * int(n_actions))


PHASE_SIZES = ("auto", "adaptive", "fixed")  # initial_phase_steps' named sizes


def phase_size(
    setting: int | str, n_actions: int, feature_rows: bool, full_softmax: bool, given: bool, on_policy: bool
) -> int | AdaptiveSize:
    """
    The initial phase's random steps for ``initial_phase_steps=setting``: an int as it is; a named
    size (:data:`PHASE_SIZES`) 0 when transitions are given. ``"fixed"``:
    :func:`auto_initial_phase_steps`. ``"adaptive"``: rounds until the table generalises
    (:class:`AdaptiveSize`), for a free table (rows from features take the fixed 20k).
    ``"auto"``: ``"adaptive"`` for an on-policy learner (A2C, PPO, TRPO), whose Gaussian explores
    from its own mean, and ``"fixed"`` for an off-policy one (DDPG, TD3), whose uniform warm-up
    explores through the table's spread over the box, which the adaptive rule's earlier stop
    narrows (measured: ``benchmarks/RESULTS.md``, "A user's first hour").

    :param n_actions: |A|
    :param feature_rows: The rows come from ``action_features``
    :param full_softmax: The later updates use the full softmax
    :param given: ``initial_transitions`` are given
    :param on_policy: The learner is on-policy (SB3's ``OnPolicyAlgorithm``)
    """
    if not isinstance(setting, str):
        return int(setting)
    if given:
        return 0
    cap = auto_initial_phase_steps(n_actions, feature_rows)
    rounds = setting == "adaptive" or (setting == "auto" and on_policy)
    if feature_rows or not rounds:
        return cap
    return AdaptiveSize.for_actions(n_actions, cap, full_softmax)


@contextmanager
def progress(enabled: bool, **bar_kwargs: Any) -> Iterator[Any]:
    """:return: A progress bar like SB3's ``learn(progress_bar=True)`` (tqdm.rich), closed on exit; ``None`` if disabled."""
    if not enabled:
        yield None
        return
    if sb3_callbacks.tqdm is None:
        raise ImportError("The initial phase's progress bar needs tqdm and rich, as SB3's: pip install tqdm rich.")
    bar = sb3_callbacks.tqdm(**bar_kwargs)
    try:
        yield bar
    finally:
        bar.close()


@dataclass(frozen=True)
class AdaptiveSize:
    """
    The rule of an ``"adaptive"`` initial phase: a first round of ``first_round`` random steps and
    ``held_out`` more that it is not fitted on; epochs until the held-out loss improves by less
    than ``min_gain_share`` of its gain over an untrained table (``patience`` epochs in a row);
    then, unless the gap between the held-out and the training loss is below ``gap_share`` of that
    gain, another round that doubles the steps so far (the held-out ones join the training data)
    with new held-out steps, until ``max_steps`` are taken. Every transition ends in the replay
    buffer.

    :param max_steps: Cap on the random steps, held-out ones included
        (:func:`auto_initial_phase_steps`)
    :param first_round: Random steps of the first round
    :param held_out: Random steps held out in each round
    :param gap_share: The stopping threshold on (held-out − training loss) / (untrained − held-out loss)
    :param min_gain_share: An epoch's held-out improvement below this share of the gain is flat
    :param patience: Flat epochs in a row that end a round's fit
    :param negative_samples: The rounds' loss: ``None`` for the later updates' own, or K of a
        sampled softmax (a trainer of its own)
    """

    max_steps: int
    first_round: int
    held_out: int
    gap_share: float = GAP_SHARE
    min_gain_share: float = MIN_GAIN_SHARE
    patience: int = 2
    negative_samples: int | None = None

    @classmethod
    def for_actions(cls, n_actions: int, max_steps: int, full_softmax: bool = True) -> AdaptiveSize:
        """
        :param full_softmax: The later updates use the full softmax (a sampled one is then used
            above 1,024 actions)
        :return: The default rule for ``n_actions`` actions, capped at ``max_steps``
        """
        first = max(MIN_FIRST_ROUND, FIRST_ROUND_PER_ACTION * int(n_actions))
        held_out = max(MIN_HELD_OUT, int(HELD_OUT_SHARE * first))
        if first + held_out > max_steps:  # a small cap: the same shares of it
            held_out = max(1, int(max_steps * HELD_OUT_SHARE / (1 + HELD_OUT_SHARE)))
            first = max(1, int(max_steps) - held_out)
        sampled = PHASE_NEGATIVES if full_softmax and n_actions > PHASE_SAMPLED_ABOVE else None
        return cls(int(max_steps), first, held_out, negative_samples=sampled)


@dataclass(frozen=True)
class RoundRecord:
    """
    One round of an adaptive phase.

    :param random_steps: Random steps taken so far, this round's held-out ones included
    :param transitions: Transitions the round fitted on
    :param epochs: Its fitting epochs
    :param training_loss: Loss on up to 4,096 of them after the fit
    :param held_out_loss: Loss on (up to 4,096 of) its held-out transitions
    :param gap_share: (held-out − training loss) / (untrained − held-out loss)
    :param accuracy: Accuracy on the held-out transitions
    """

    random_steps: int
    transitions: int
    epochs: int
    training_loss: float
    held_out_loss: float
    gap_share: float
    accuracy: float


def fit_in_rounds(
    rule: AdaptiveSize,
    trainer: RepresentationTrainer,
    collect: Callable[[int], Transitions],
    prepare: Callable[[Transitions], object],
    max_epochs: int,
    epoch_bar: Callable[[], AbstractContextManager[Any]] = nullcontext,
) -> tuple[Transitions, list[RoundRecord]]:
    """
    Run the rounds of ``rule``.

    :param trainer: The later updates' trainer (the rounds use its settings, and its loss unless
        the rule names another)
    :param collect: Takes that many random env steps and returns the transitions kept
    :param prepare: Called once with the first round's transitions before any fit (ĝ's input
        normalisation, the echo check)
    :param max_epochs: Cap on each round's epochs
    :param epoch_bar: Makes a context manager of a progress bar for a round's epochs (or of ``None``)
    :return: Every transition collected, and one record per round
    """
    uniform = float(np.log(trainer.representation.n_actions))
    rng = np.random.default_rng(trainer.rng.integers(2**63))
    if rule.negative_samples is not None and rule.negative_samples != trainer.negative_count:
        trainer = RepresentationTrainer(
            trainer.representation, trainer.learning_rate, trainer.batch_size, rule.negative_samples, trainer.rng
        )
    steps = rule.first_round
    train = collect(steps)
    prepare(train)
    records: list[RoundRecord] = []
    while True:
        held = collect(rule.held_out)
        steps += rule.held_out
        if held.size == 0:  # a filter kept none: nothing to stop on, so the cap's size with a plain fit
            raise ValueError(
                "The initial phase's held-out random steps kept no transition to measure the table on: pass "
                "initial_phase_steps=<a number> (or initial_transitions) so that it fits without measuring."
            )
        with epoch_bar() as bar:
            epochs, held_loss, accuracy = trainer.fit_until_held_out_plateau(
                train, held, max_epochs, rule.min_gain_share, rule.patience, bar
            )
        sample = rng.permutation(train.size)[:MEASURED_ROWS]
        train_loss = trainer.measured_loss(Transitions(*select_rows(train, sample)))
        share = (held_loss - train_loss) / max(uniform - held_loss, 1e-12)
        records.append(RoundRecord(steps, train.size, epochs, train_loss, held_loss, share, accuracy))
        more = min(steps, rule.max_steps - steps - rule.held_out)  # double the steps so far, within the cap
        if share < rule.gap_share or more <= 0:
            return concatenate_transitions([train, held]), records
        train = concatenate_transitions([train, held, collect(more)])
        steps += more


def prepare_first_fit(
    trainer: RepresentationTrainer, data: Transitions | None, informative_key: str | None, seed: int
) -> Transitions:
    """
    Before a table's first fit: refuse an empty phase, warn if the observations echo the action
    (:func:`~sb3_pgra.diagnostics.action_echo`), standardise ĝ's inputs.

    :param trainer: The table's trainer
    :param data: The phase's transitions
    :param informative_key: The filter the random steps were kept by (named in the error)
    :param seed: The echo check's seed
    :return: ``data``
    """
    if data is None or data.size == 0:
        raise ValueError(
            "The initial phase has no transition to fit: its random steps kept none under "
            f"transition_filter={informative_key!r}. Take more steps, or pass initial_transitions."
        )
    representation = trainer.representation
    echo = action_echo(representation.observation_space, data, representation.g_inputs, seed=seed)
    if echo.decodes_actions:
        warnings.warn(f"PG-RA's initial phase: {echo.describe()}", stacklevel=4)
    representation.transition_encoder.fit_input_normalization(*trainer.to_tensors(data)[::2])
    return data


def rounds_statistics(rounds: list[RoundRecord]) -> dict[str, float]:
    """:return: An adaptive phase's figures: its random steps, epochs, rounds, and the last round's losses and accuracy"""
    last = rounds[-1]
    return {
        "random_steps": float(last.random_steps),
        "epochs": float(sum(record.epochs for record in rounds)),
        "loss": last.training_loss,
        "accuracy": last.accuracy,
        "rounds": float(len(rounds)),
        "held_out_loss": last.held_out_loss,
        "gap_share": last.gap_share,
    }


# A phase whose loss is less than 1% below the untrained table's has learned nothing.
NO_GAIN_SHARE = 0.01


def announcement(n_steps: int | AdaptiveSize, n_actions: int, given: int, max_epochs: int) -> str:
    """:return: The line printed when the phase starts: its size, and how to see or silence it"""
    if isinstance(n_steps, AdaptiveSize):
        sources = [
            f"random env steps in rounds, {n_steps.first_round:,} ({n_steps.first_round / n_actions:.0f} per action "
            f"of {n_actions:,}) doubling up to {n_steps.max_steps:,} until the table predicts held-out steps about "
            "as well as the ones it fits"
        ]
    else:
        per_action = n_steps / n_actions
        sources = [f"{n_steps:,} random env steps ({per_action:.0f} per action of {n_actions:,})"] if n_steps else []
    sources += [f"{given:,} given transitions"] if given else []
    return (
        f"PG-RA initial phase: {' and '.join(sources)}, then up to {max_epochs} fitting epochs of f̂/ĝ, "
        "before the first RL step (progress_bar=True shows its bars; verbose=0 silences this)"
    )


def warn_if_nothing_learned(stats: dict[str, float]) -> None:
    """Warn, with the remedies, if the phase's loss ended less than ``NO_GAIN_SHARE`` below an untrained table's."""
    if stats["uniform_loss"] - stats["loss"] < NO_GAIN_SHARE * stats["uniform_loss"]:
        warnings.warn(
            f"PG-RA's initial phase ended with loss {stats['loss']:.3f}, no better than an untrained table's "
            f"{stats['uniform_loss']:.3f}: the table has learned nothing about the actions. Check that actions change "
            "the next observation (ĝ sees only s and s'); give it more transitions (initial_phase_steps, or "
            "initial_transitions from logged behaviour); if most transitions say nothing about the action, set "
            "transition_filter; or change learning_rate (default 1e-2) or max_initial_epochs.",
            stacklevel=3,
        )


def summary(stats: dict[str, float], n_actions: int) -> str:
    """:return: The lines printed when the phase ends: its sizes and times, loss, accuracy and, if known, R²"""
    gain = stats["uniform_loss"] - stats["loss"]
    rounds = f" in {stats['rounds']:.0f} rounds" if "rounds" in stats else ""
    lines = [
        f"PG-RA initial phase: {stats['transitions']:.0f} transitions ({stats['random_steps']:.0f} random steps{rounds}), "
        f"{stats['epochs']:.0f} epochs, {stats['collect_time_s']:.1f}s collecting, {stats['fit_time_s']:.1f}s fitting",
        f"  loss {stats['loss']:.3f}: {gain:.3f} nats below an untrained table's {stats['uniform_loss']:.3f}",
        f"  accuracy {stats['accuracy']:.3f} over all {n_actions} actions ({stats['accuracy'] * n_actions:.0f}x chance; "
        "actions with near-identical effects cannot be told apart)",
    ]
    if "structure_r2" in stats:
        lines.append(
            f"  against the env's action_features: R² {stats['structure_r2']:.2f}; a uniform point of the box picks an "
            f"action of mean effect {stats['box_effect']:.2f} (a-priori table: {stats['box_effect_prior']:.2f})"
        )
    return "\n".join(lines)

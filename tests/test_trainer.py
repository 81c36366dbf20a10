"""The supervised trainer of f̂ and ĝ, on its own: steps, plateaus, optimisers."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_pgra import ActionRepresentation, Transitions
from sb3_pgra.trainer import RepresentationTrainer
from sb3_pgra.transitions import TransitionBuffer


def shift_transitions(n_actions: int = 8, size: int = 2048, seed: int = 0) -> Transitions:
    """Action a moves a point by its own displacement, plus noise: learnable from (s, s'), never exactly."""
    rng = np.random.default_rng(seed)
    moves = rng.uniform(-0.2, 0.2, size=(n_actions, 2)).astype(np.float32)
    obs = rng.uniform(0.3, 0.7, size=(size, 2)).astype(np.float32)
    actions = rng.integers(n_actions, size=size)
    noise = rng.normal(scale=0.02, size=(size, 2)).astype(np.float32)
    return Transitions(obs, actions, obs + moves[actions] + noise)


def trainer_for(n_actions: int = 8, negative_samples=None, batch_size: int = 128, seed: int = 0) -> RepresentationTrainer:
    th.manual_seed(seed)
    space = spaces.Box(0.0, 1.0, shape=(2,), dtype=np.float32)
    rng = np.random.default_rng(seed)
    return RepresentationTrainer(ActionRepresentation(space, n_actions, 2), 1e-2, batch_size, negative_samples, rng)


def test_fitting_learns_which_action_moved_the_point_and_stops_on_a_plateau():
    trainer, data = trainer_for(), shift_transitions()
    epochs, loss, accuracy = trainer.fit_until_plateau(data, max_epochs=200, tolerance=2e-3, patience=3)
    assert 3 < epochs < 200  # ended by the plateau, not the cap
    assert loss < np.log(8) - 1.0 and accuracy > 0.6  # uniform: ln 8 and 1/8; measured (seeds 0-2) 0.29-0.69, 0.68-0.86


def test_a_fit_on_held_out_steps_stops_when_they_stop_improving_and_measures_over_all_actions():
    both = shift_transitions(size=2560)  # the same moves: 2048 to fit, 512 held out
    data, held = (Transitions(*(part[rows] for part in both)) for rows in (slice(0, 2048), slice(2048, None)))
    trainer = trainer_for()
    assert trainer.measured_loss(held) == pytest.approx(np.log(8), abs=0.2)  # untrained: near uniform over all 8
    epochs, loss, accuracy = trainer.fit_until_held_out_plateau(data, held, 200, min_gain_share=0.01, patience=2)
    assert 2 < epochs < 200 and loss == pytest.approx(trainer.measured_loss(held))
    assert loss < np.log(8) - 1.0 and accuracy > 0.6
    with th.no_grad():  # the chunked measurement is the loss of the whole batch
        assert loss == pytest.approx(float(trainer.representation.loss(*trainer.to_tensors(held))), rel=1e-5)
    assert trainer.fit_until_held_out_plateau(data, held, 3, min_gain_share=0.0, patience=100)[0] == 3


def test_fitting_stops_at_the_cap():
    epochs, _, _ = trainer_for().fit_until_plateau(shift_transitions(), max_epochs=2, tolerance=0.0, patience=100)
    assert epochs == 2


def test_steps_on_a_buffer_lower_the_loss():
    trainer, buffer = trainer_for(), TransitionBuffer(10_000)
    buffer.add(shift_transitions())
    first, _ = trainer.train_steps(buffer, 1)
    later, accuracy = trainer.train_steps(buffer, 300)
    assert later < first - 0.5 and 0.0 <= accuracy <= 1.0


@pytest.mark.parametrize("negative_samples, classes", [(None, 64), (7, 8), ("auto", 64), (64, 64)])
def test_the_loss_is_over_all_actions_or_the_sampled_ones(negative_samples, classes):
    trainer = trainer_for(64, negative_samples)
    assert trainer.loss_classes == classes
    sampled = classes < 64
    assert isinstance(trainer.optimizers[0], th.optim.SparseAdam) == sampled  # lazy Adam for a sampled table


def test_its_optimisers_fit_only_the_table_and_the_loss_they_were_built_for():
    trainer = trainer_for(64, None)
    assert trainer.trains(trainer.representation, None) and trainer.trains(trainer.representation, "auto")
    assert not trainer.trains(trainer.representation, 8)  # sampled now: SparseAdam needed
    assert not trainer.trains(trainer_for(64, None).representation, None)  # another table


def test_the_sampled_softmax_starts_above_8192_actions():
    from sb3_pgra.trainer import auto_negative_samples

    assert auto_negative_samples(8192) is None and auto_negative_samples(8193) == 1024


@pytest.mark.parametrize("patience", [1, 3])
def test_a_flat_loss_ends_the_fit_after_patience_flat_passes(patience):
    trainer = trainer_for()
    for group in trainer.optimizers[0].param_groups:
        group["lr"] = 0.0  # nothing learns: every pass after the first is flat
    epochs, _, _ = trainer.fit_until_plateau(shift_transitions(size=1024), max_epochs=50, tolerance=1e-3, patience=patience)
    assert epochs == 1 + patience


def test_the_fit_shows_its_loss_and_the_uniform_baseline_on_a_bar():
    class Bar:
        total, updates, postfix = None, 0, {}

        def set_postfix(self, **values):
            self.postfix = values

        def update(self):
            self.updates += 1

    bar = Bar()
    epochs, loss, _ = trainer_for().fit_until_plateau(shift_transitions(), max_epochs=3, tolerance=0.0, patience=99, bar=bar)
    assert bar.updates == epochs == bar.total == 3
    assert bar.postfix["loss"] == f"{loss:.3f}" and bar.postfix["uniform"] == f"{np.log(8):.3f}"


def test_each_step_scores_k_distinct_sampled_actions():
    trainer = trainer_for(64, negative_samples=60)
    drawn = []
    loss = trainer.representation.loss

    def recording_loss(*args):
        drawn.append(args[-1])
        return loss(*args)

    trainer.representation.loss = recording_loss
    for _ in range(20):
        trainer.step(*trainer.to_tensors(shift_transitions(64, size=32)))
    assert all(len(set(negatives.tolist())) == 60 for negatives in drawn)

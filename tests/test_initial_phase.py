import numpy as np
import pytest
from stable_baselines3 import A2C, DDPG
from stable_baselines3.common.utils import set_random_seed

from sb3_pgra import (
    ActionRepresentation,
    ActionRepresentationCallback,
    PGRAPolicy,
    PGRATD3Policy,
    VecActionEmbedding,
    structure_r2,
)
from sb3_pgra.initial_phase import AdaptiveSize, fit_in_rounds, phase_size
from sb3_pgra.trainer import RepresentationTrainer
from sb3_pgra.transitions import collect_random_transitions
from tests.conftest import maze_venv


def test_the_adaptive_rule_scales_its_rounds_with_the_actions_and_keeps_to_its_cap():
    small = AdaptiveSize.for_actions(256, 20_000)
    assert (small.first_round, small.held_out, small.negative_samples) == (2048, 2048, None)
    moves = AdaptiveSize.for_actions(2000, 100_000)
    assert (moves.first_round, moves.held_out, moves.negative_samples) == (16_000, 4000, 255)
    assert AdaptiveSize.for_actions(4096, 204_800, full_softmax=False).negative_samples is None  # the user's own loss
    tight = AdaptiveSize.for_actions(256, 4000)  # a cap below a first round and its held-out steps
    assert tight.first_round + tight.held_out == 4000 and tight.held_out == 800
    exact = AdaptiveSize.for_actions(256, 4096)  # a cap that a first round and its held-out steps just fill
    assert (exact.first_round, exact.held_out) == (2048, 2048)
    tiny = AdaptiveSize.for_actions(256, 2)
    assert (tiny.first_round, tiny.held_out) == (1, 1)
    # the rounds' sampled softmax starts above 1,024 actions
    assert AdaptiveSize.for_actions(1024, 51_200).negative_samples is None
    assert AdaptiveSize.for_actions(1025, 51_250).negative_samples == 255


def rounds_on_maze(rule: AdaptiveSize, seed: int = 0):
    set_random_seed(seed)
    venv = maze_venv(4, n_envs=8, seed=seed)
    representation = ActionRepresentation(venv.observation_space, 16, 2)
    trainer = RepresentationTrainer(representation, 1e-2, 512, "auto", np.random.default_rng(seed))
    taken: list[int] = []

    def collect(steps: int):
        taken.append(steps)
        return collect_random_transitions(venv, steps, np.random.default_rng(len(taken)))

    def prepare(data):
        representation.transition_encoder.fit_input_normalization(*trainer.to_tensors(data)[::2])

    data, records = fit_in_rounds(rule, trainer, collect, prepare, max_epochs=100)
    return venv, representation, data, records, taken


def test_rounds_double_until_the_cap_when_the_gap_never_closes():
    rule = AdaptiveSize(max_steps=10_240, first_round=1024, held_out=512, gap_share=-np.inf)
    _, _, data, records, taken = rounds_on_maze(rule)
    # 1024 + 512 held out; doubling the 1536 so far, + 512; the 3584 so far, + 512; then the cap leaves
    # 2048 (of the 7680 doubling asks) and the held-out 512
    assert taken == [1024, 512, 1536, 512, 3584, 512, 2048, 512]
    assert sum(taken) == rule.max_steps and data.size == rule.max_steps
    assert [record.random_steps for record in records] == [1536, 3584, 7680, 10_240]
    assert [record.transitions for record in records] == [1024, 3072, 7168, 9728]
    assert all(record.epochs >= 1 and np.isfinite(record.gap_share) for record in records)


def test_rounds_stop_once_the_table_predicts_held_out_steps_as_well_as_its_own():
    rule = AdaptiveSize(max_steps=20_000, first_round=2048, held_out=2048)
    venv, representation, data, records, taken = rounds_on_maze(rule)
    last = records[-1]
    assert last.gap_share < rule.gap_share and sum(taken) < rule.max_steps and data.size == sum(taken)
    assert all(record.gap_share >= rule.gap_share for record in records[:-1])
    assert last.held_out_loss < np.log(16) - 0.5 and last.training_loss <= last.held_out_loss + 0.05
    table = representation.action_embeddings().detach().numpy()
    assert structure_r2(table, venv.envs[0].unwrapped.action_displacements) > 0.8


def test_the_callbacks_adaptive_phase_fits_a_maze_table_from_fewer_steps(capsys):
    set_random_seed(0)
    venv = maze_venv(8, n_envs=8, seed=0)
    model = A2C(PGRAPolicy, VecActionEmbedding(venv, embedding_dim=2), n_steps=5, seed=0)
    callback = ActionRepresentationCallback(initial_phase_steps="adaptive", freeze=True, seed=0)
    model.learn(1, callback=callback)
    stats = callback.initial_phase_stats
    assert stats["rounds"] >= 1 and stats["random_steps"] < 20_000  # the "auto" size
    assert stats["transitions"] == stats["random_steps"] == len(callback.buffer)
    assert stats["gap_share"] < 0.15 and stats["loss"] < stats["uniform_loss"] - 1.0
    assert stats["loss"] <= stats["held_out_loss"] < stats["uniform_loss"] - 1.0  # the last round's held-out steps
    assert stats["structure_r2"] > 0.82  # measured 0.85-0.88; the default's 0.86
    out = capsys.readouterr().out
    assert "in rounds, 2,048 (8 per action of 256) doubling up to 20,000" in out and "rounds)" in out
    with pytest.raises(ValueError, match="'auto', 'adaptive', 'fixed' or an int"):
        ActionRepresentationCallback(initial_phase_steps="sometimes")


def test_each_named_size_gives_its_phase():
    def size(setting, on_policy=True, feature_rows=False, given=False):
        return phase_size(setting, 2000, feature_rows, full_softmax=True, given=given, on_policy=on_policy)

    rounds = AdaptiveSize.for_actions(2000, 100_000)
    assert size("auto") == size("adaptive") == size("adaptive", on_policy=False) == rounds
    assert size("auto", on_policy=False) == size("fixed") == size("fixed", on_policy=False) == 100_000
    assert size("auto", feature_rows=True) == size("adaptive", feature_rows=True) == 20_000  # no rounds for h
    assert size("auto", given=True) == size("fixed", given=True) == 0 and size(3000, given=True) == 3000


@pytest.mark.parametrize("algorithm", ["a2c", "ddpg"])
def test_the_default_phase_takes_rounds_for_on_policy_learners_and_the_fixed_size_for_off_policy_ones(algorithm):
    set_random_seed(0)
    env = VecActionEmbedding(maze_venv(4, n_envs=8, seed=0), embedding_dim=2)
    if algorithm == "a2c":
        model = A2C(PGRAPolicy, env, n_steps=5, seed=0)
    else:
        model = DDPG(PGRATD3Policy, env, learning_starts=10, seed=0)
    callback = ActionRepresentationCallback(freeze=True, seed=0, verbose=0)
    model.learn(1, callback=callback)
    stats = callback.initial_phase_stats
    if algorithm == "a2c":
        assert stats["rounds"] >= 1 and stats["random_steps"] < 20_000
    else:  # the uniform warm-up explores through the table's spread: the full phase
        assert "rounds" not in stats and stats["random_steps"] == 20_000

"""rl-zoo3 trains, evaluates and saves A2C/PPO + PG-RA from the shipped hyper-parameter files."""

import subprocess
import sys

import numpy as np
import pytest
from stable_baselines3 import A2C

from benchmarks.config import resolve
from benchmarks.zoo.a2c import hyperparams


def test_the_zoo_files_are_the_benchmarks_settings():
    maze8 = hyperparams["sb3_pgra/Maze8-v0"]
    config = resolve("maze8", "a2c-pgra")
    assert maze8["policy_kwargs"]["log_std_init"] == config.policy_kwargs["log_std_init"]
    assert maze8["callback"] == [{"sb3_pgra.ActionRepresentationCallback": config.pgra}]
    assert set(hyperparams) == {f"sb3_pgra/Maze{n}-v0" for n in (4, 8, 12, 16, 20)}
    # Maze-2^20's rows come from the env's actuator bits, named: the settings file holds no array.
    maze20 = hyperparams["sb3_pgra/Maze20-v0"]
    assert maze20["vec_env_wrapper"][0]["sb3_pgra.VecActionEmbedding"]["action_features"] == "actuator_bits"
    assert maze20["callback"][0]["sb3_pgra.ActionRepresentationCallback"]["initial_phase_steps"] == 200_000


@pytest.mark.integration
def test_rl_zoo3_trains_and_saves_a2c_with_pgra(tmp_path):
    command = [sys.executable, "-m", "rl_zoo3.train", "--algo", "a2c", "--env", "sb3_pgra/Maze4-v0", "--gym-packages",
               "sb3_pgra", "--conf-file", "benchmarks.zoo.a2c", "-n", "2000", "--eval-freq", "1000", "--eval-episodes", "2",
               "-f", str(tmp_path), "--seed", "0"]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "Eval num_timesteps=2000" in done.stdout
    assert "UnfittedTableWarning" not in done.stderr  # the eval env mapped the model's predictions through its table
    model = A2C.load(tmp_path / "a2c" / "sb3_pgra-Maze4-v0_1" / "sb3_pgra-Maze4-v0.zip")
    representation = model.policy.action_representation
    assert bool(representation.fitted) and representation.temperature == "learned"
    actions = model.policy.predict_discrete(np.random.default_rng(0).uniform(size=(8, 2)).astype(np.float32))
    assert actions.shape == (8,) and (actions < 16).all()

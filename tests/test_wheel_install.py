"""
The built wheel in a fresh venv, away from the checkout, as a user gets it: the console script runs a tiny
grid and rl-zoo3 trains from the shipped hyper-parameter file. Minutes of installing: marked
``integration`` (``.ci/run`` runs it after the fast suite).
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest
from test_packaging import built_wheel

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def fresh_venv(tmp_path_factory) -> Path:
    venv = tmp_path_factory.mktemp("fresh") / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "-q"]
    # torch first, pinned: the CPU wheel on our machines' disk (an unpinned torch would be a CUDA build).
    subprocess.run([*pip, f"torch=={torch_version()}"], check=True)
    wheel = built_wheel(tmp_path_factory.mktemp("wheel"))
    subprocess.run([*pip, f"{wheel}[benchmarks,zoo]"], check=True)
    return venv


def torch_version() -> str:
    import torch

    return torch.__version__.split("+")[0]


def run(command: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    return subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=900)


def test_the_installed_package_is_the_wheels_and_owns_no_top_level_benchmarks(fresh_venv, tmp_path):
    probe = (
        "import importlib.util, sb3_pgra, sb3_pgra_benchmarks; "
        "print(sb3_pgra.__file__); print(importlib.util.find_spec('benchmarks'))"
    )
    done = run([str(fresh_venv / "bin" / "python"), "-c", probe], tmp_path)
    assert done.returncode == 0, done.stderr
    location, benchmarks = done.stdout.split()
    assert location.startswith(str(fresh_venv)) and benchmarks == "None"


def test_the_mapping_kernel_compiles_from_the_wheels_source(fresh_venv, tmp_path):
    probe = "import warnings; warnings.simplefilter('error'); from sb3_pgra import compiled_mapping as c; print(c.kernel(17))"
    done = run([str(fresh_venv / "bin" / "python"), "-c", probe], tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "CDLL" in done.stdout


def test_the_console_script_runs_a_tiny_grid_from_the_wheel(fresh_venv, tmp_path):
    grid = ["--envs", "maze4", "--algos", "a2c", "a2c-pgra", "--seeds", "0", "--steps", "2000", "--eval-freq", "1000",
            "--eval-episodes", "2", "--workers", "1", "--set", "pgra.initial_phase_steps=1000", "--output", "out"]  # fmt: skip
    done = run([str(fresh_venv / "bin" / "sb3-pgra-benchmark"), *grid], tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    out = tmp_path / "out"
    assert (out / "results.md").read_text().count("maze4") >= 2
    assert list(out.rglob("events.out.tfevents.*")) and list(out.glob("*.png"))


def test_rl_zoo3_trains_from_the_wheels_hyperparameter_file(fresh_venv, tmp_path):
    command = [str(fresh_venv / "bin" / "python"), "-m", "rl_zoo3.train", "--algo", "a2c", "--env", "sb3_pgra/Maze4-v0",
               "--gym-packages", "sb3_pgra", "--conf-file", "sb3_pgra_benchmarks.zoo.a2c", "-n", "2000", "--eval-freq",
               "1000", "--eval-episodes", "2", "-f", "logs", "--seed", "0"]  # fmt: skip
    done = run(command, tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (tmp_path / "logs" / "a2c" / "sb3_pgra-Maze4-v0_1" / "sb3_pgra-Maze4-v0.zip").exists()

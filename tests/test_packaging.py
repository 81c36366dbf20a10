"""What ``pip install`` of the built wheel gives users: the data files and a console script that exits 0."""

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from benchmarks import cli

ROOT = Path(__file__).resolve().parents[1]


def built_wheel(out: Path) -> Path:
    """Build the wheel into ``out`` from a copy of the files a release is made of (no build/ left in the checkout)."""
    source = out / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE", "sb3_pgra", "benchmarks"):
        copy = shutil.copytree if (ROOT / name).is_dir() else shutil.copy
        copy(
            ROOT / name,
            source / name,
            **({"ignore": shutil.ignore_patterns("__pycache__")} if copy is shutil.copytree else {}),
        )
    command = [sys.executable, "-m", "pip", "wheel", str(source), "--no-deps", "--no-build-isolation", "-q", "-w", str(out)]
    subprocess.run(command, check=True, capture_output=True)
    return next(out.glob("sb3_pgra-*.whl"))


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    return built_wheel(tmp_path_factory.mktemp("wheel"))


def test_the_wheel_carries_the_benchmark_defaults_and_the_console_script(wheel):
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
        entry_points = next(archive.read(name).decode() for name in names if name.endswith("entry_points.txt"))
    assert "sb3_pgra_benchmarks/hyperparams.yml" in names  # the benchmarks' config reads it at run time
    assert "sb3-pgra-benchmark = sb3_pgra_benchmarks.cli:main" in entry_points
    assert "sb3_pgra/py.typed" in names
    assert "sb3_pgra/kernels/block_maxima.cpp" in names  # the mapping's kernel, compiled at first use
    # Every module of the checkout, under the wheel's names (benchmarks/ installs as sb3_pgra_benchmarks/).
    modules = {str(path.relative_to(ROOT)) for folder in ("sb3_pgra", "benchmarks") for path in (ROOT / folder).rglob("*.py")}
    assert {module.replace("benchmarks/", "sb3_pgra_benchmarks/", 1) for module in modules} <= set(names)
    assert not any(name.startswith("benchmarks/") for name in names)
    import sb3_pgra

    assert wheel.name.startswith(f"sb3_pgra-{sb3_pgra.__version__}-")  # one version source


def test_maze_users_do_not_import_pandas_or_scipy():
    probe = "import sys, sb3_pgra; print(sorted({'pandas', 'scipy'} & set(sys.modules))); sb3_pgra.NGramRecommenderEnv"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"


@pytest.mark.integration  # the console command in fresh processes: 12 s
def test_the_benchmark_command_exits_zero_on_success_and_nonzero_with_a_message(tmp_path, capsys):
    grid = ["--envs", "maze4", "--algos", "a2c", "--seeds", "0", "--steps", "100", "--eval-freq", "100",
            "--eval-episodes", "1", "--workers", "1", "--output", str(tmp_path)]  # fmt: skip
    done = subprocess.run([sys.executable, "-m", "benchmarks", *grid], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "Results:" in done.stdout and (tmp_path / "results.md").exists()
    cli.main(["--report-only", "--output", str(tmp_path)])  # in this process: the exit plumbing is checked above and below
    assert capsys.readouterr().err.count("\n") <= 2  # no result list dumped to stderr
    missing = subprocess.run([sys.executable, "-m", "benchmarks", "--report-only", "--output", str(tmp_path / "none")],
                             cwd=ROOT, capture_output=True, text=True)  # fmt: skip
    assert missing.returncode == 1 and "No finished runs" in missing.stderr

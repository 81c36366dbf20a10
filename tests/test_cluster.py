"""The grid on a local Ray instance gives what local processes give, and resumes the same way."""

import json

import pytest

from benchmarks.cli import run_grid

pytestmark = pytest.mark.integration

GRID = ["--envs", "maze4", "--algos", "a2c", "a2c-pgra", "--seeds", "0", "--steps", "2000", "--eval-freq", "1000",
        "--eval-episodes", "2", "--workers", "2", "--set", "pgra.initial_phase_steps=1000"]  # fmt: skip
RUNS = ("maze4__a2c__seed0", "maze4__a2c-pgra__seed0")


def outcome(results: list[dict]) -> list[tuple]:
    return sorted((r["algorithm"], r["timesteps"], r["final_success_rate"], r["final_mean_return"]) for r in results)


def test_ray_runs_match_local_runs_and_land_whole_in_the_output_folder(tmp_path):
    local = run_grid([*GRID, "--output", str(tmp_path / "local")])
    killed = tmp_path / "ray" / "runs" / RUNS[1]
    killed.mkdir(parents=True)
    (killed / "left-by-a-killed-attempt").touch()
    on_ray = run_grid([*GRID, "--cluster", "ray", "--output", str(tmp_path / "ray")])
    assert outcome(on_ray) == outcome(local)  # seeded runs: the same wherever they ran
    for run in RUNS:
        ray_dir, local_dir = tmp_path / "ray" / "runs" / run, tmp_path / "local" / "runs" / run
        assert sorted(p.name for p in ray_dir.iterdir()) == sorted(p.name for p in local_dir.iterdir())
        ray_curve = [line.split(",")[:3] for line in (ray_dir / "eval.csv").read_text().splitlines()]
        assert ray_curve == [line.split(",")[:3] for line in (local_dir / "eval.csv").read_text().splitlines()]
        assert list(ray_dir.rglob("events.out.tfevents.*"))
    assert (tmp_path / "ray" / "results.md").exists()


def test_ray_resumes_finished_runs_without_running_them_again(tmp_path):
    first = run_grid([*GRID, "--algos", "a2c", "--cluster", "ray", "--output", str(tmp_path)])
    result = tmp_path / "runs" / RUNS[0] / "result.json"
    written = result.stat().st_mtime_ns
    again = run_grid([*GRID, "--cluster", "ray", "--output", str(tmp_path)])  # one run done, one new
    assert result.stat().st_mtime_ns == written
    assert json.loads(result.read_text())["wall_time_s"] == first[0]["wall_time_s"]
    assert sorted(r["algorithm"] for r in again) == ["a2c", "a2c-pgra"]

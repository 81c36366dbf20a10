import json
import os

import numpy as np
import pandas as pd
import pytest
import torch as th
from stable_baselines3 import DDPG, TD3
from stable_baselines3.common.vec_env import VecNormalize

from benchmarks import choice_sweep, cli, clone_capacity, speed
from benchmarks.config import resolve
from benchmarks.report import write_report
from benchmarks.runner import build_model, prior_embeddings, run_one
from sb3_pgra import BehaviourCloningCallback, MultiInputPGRAPolicy, PGRATD3Policy, compiled_mapping
from sb3_pgra.envs.maze import action_displacements, actuator_subsets
from sb3_pgra.envs.transfer import context_values


def test_config_resolves_defaults_and_overrides():
    config = resolve("maze12", "a2c-pgra", {"hyperparams.learning_rate": 3e-4, "embedding_dim": 4})
    assert config.env_id == "sb3_pgra:sb3_pgra/Maze12-v0"
    assert config.features == "fourier" and config.embedding_dim == 4
    assert config.hyperparams["learning_rate"] == 3e-4
    assert config.pgra["freeze"] is True and config.uses_pgra and config.base_algorithm == "a2c"
    assert resolve("CartPole-v1", "ppo").features == "none"
    with pytest.raises(ValueError, match="Unknown setting"):
        resolve("maze4", "a2c", {"bogus": 1})
    with pytest.raises(ValueError, match="Unknown algorithm"):
        resolve("maze4", "dqn")


@pytest.mark.parametrize("algorithm", ["ddpg", "ddpg-prior", "ddpg-pgra", "td3-pgra"])
def test_ddpg_variants_build_the_table_they_name(algorithm, tmp_path):
    config = resolve("maze4", algorithm)
    assert config.hyperparams["tau"] == 0.001 and config.wrapper == {"action_bound": 1.0}
    model, callbacks = build_model(config, seed=0, tensorboard_dir=tmp_path)
    assert isinstance(model.policy, PGRATD3Policy) and model.action_noise is not None
    assert type(model) is (TD3 if algorithm == "td3-pgra" else DDPG)
    assert len(callbacks) == algorithm.endswith("-pgra")
    table = model.policy.action_representation.action_embeddings().detach().numpy()
    truth = action_displacements(4) / abs(action_displacements(4)).max()
    assert np.allclose(table, truth, atol=1e-3) == (algorithm == "ddpg-prior")
    np.testing.assert_allclose(prior_embeddings("sb3_pgra/Maze4-v0"), truth, rtol=1e-6)
    with pytest.raises(ValueError, match="no a-priori action features"):
        prior_embeddings("CartPole-v1")


def test_argument_errors(capsys):
    with pytest.raises(SystemExit):
        cli.parse_args(["--steps", "0"])
    with pytest.raises(SystemExit):
        cli.parse_args(["--set", "no-equals-sign"])
    args = cli.parse_args(["--quick"])
    assert args.envs == ["maze8"] and args.seeds == [0, 1] and str(args.output).endswith("quick")
    # Flags given beside --quick win over its values; the rest stay --quick's.
    args = cli.parse_args(["--quick", "--seeds", "0", "--steps", "5000", "--envs", "maze4"])
    assert (args.envs, args.seeds, args.steps, args.eval_freq) == (["maze4"], [0], 5000, 10_000)
    assert args.algos == ["a2c", "ppo", "a2c-pgra", "ppo-pgra"] and str(args.output).endswith("quick")


def test_help_shows_the_defaults(capsys):
    with pytest.raises(SystemExit):
        cli.parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: 1000000)" in text and "(default: [0, 1, 2, 3, 4])" in text and "``" not in text
    workers = text[text.index("--workers WORKERS parallel") :].split("--cluster")[0]
    assert workers.count("default") == 1 and f"{os.cpu_count()} cores" in workers
    assert text.startswith("usage: python -m benchmarks")


def test_help_names_the_console_script_it_was_started_as(monkeypatch, capsys):
    monkeypatch.setattr("sys.argv", ["/usr/local/bin/sb3-pgra-benchmark", "--help"])
    with pytest.raises(SystemExit):
        cli.parse_args(["--help"])
    assert capsys.readouterr().out.startswith("usage: sb3-pgra-benchmark [-h]")


def test_a_grid_started_without_flags_says_its_size_and_asks(monkeypatch, capsys):
    monkeypatch.setattr("sys.stdin.isatty", lambda: True)
    monkeypatch.setattr("builtins.input", lambda prompt: "n")
    with pytest.raises(SystemExit, match="Not run"):
        cli.run_grid([])
    assert f"{3 * 10 * 5} runs: envs maze4 maze8 maze12 x 10 algorithms" in capsys.readouterr().out


@pytest.mark.integration  # a whole grid in spawned processes: 12 s
def test_tiny_grid_writes_reports_and_resumes(tmp_path):
    argv = ["--envs", "maze4", "--algos", "a2c", "a2c-pgra", "--seeds", "0", "--steps", "400",
            "--eval-freq", "200", "--eval-episodes", "1", "--workers", "2", "--output", str(tmp_path),
            "--set", "pgra.initial_phase_steps=500"]  # fmt: skip
    results = cli.run_grid(argv)
    assert {r["algorithm"] for r in results} == {"a2c", "a2c-pgra"}
    for name in ("results.md", "results.csv", "curves_maze4.png", "embeddings_maze4.png"):
        assert (tmp_path / name).stat().st_size > 0
    run = tmp_path / "runs" / "maze4__a2c-pgra__seed0"
    assert (run / "eval.csv").read_text().count("\n") == 3  # header + evaluations at 200 and 400 steps
    assert any((run / "tb").rglob("events.out.tfevents.*"))
    assert "table_r2" in json.loads((run / "result.json").read_text())
    assert "| maze4 | a2c-pgra" in (tmp_path / "results.md").read_text()

    stamp = (run / "result.json").stat().st_mtime_ns
    # A killed attempt of the other run: its folder holds events but no result.
    killed = tmp_path / "runs" / "maze4__a2c__seed0"
    (killed / "result.json").unlink()
    (killed / "tb" / "a2c_1" / "events.out.tfevents.killed").parent.mkdir(parents=True, exist_ok=True)
    (killed / "tb" / "a2c_1" / "events.out.tfevents.killed").write_bytes(b"")
    cli.run_grid(argv)  # resume: finished runs are not run again, the killed one restarts clean
    assert (run / "result.json").stat().st_mtime_ns == stamp
    assert len(list((killed / "tb").rglob("events.out.tfevents.*"))) == 1 and (killed / "result.json").exists()
    (tmp_path / "results.md").unlink()
    assert len(cli.run_grid(["--report-only", "--output", str(tmp_path)])) == 2
    assert (tmp_path / "results.md").exists() and (run / "result.json").stat().st_mtime_ns == stamp
    with pytest.raises(SystemExit, match="No finished runs"):
        cli.run_grid(["--report-only", "--output", str(tmp_path / "empty")])


@pytest.mark.integration  # a whole grid in spawned processes, references included: 18 s
def test_recommenders_use_the_paper_gamma_and_are_scored_by_return(tmp_path):
    assert resolve("software", "a2c-pgra").hyperparams["gamma"] == 0.9
    assert resolve("tutorials", "ddpg-pgra").hyperparams["gamma"] == 0.9
    # PG-RA and the fixed-table baseline: vanilla A2C runs in the Maze grid above.
    argv = ["--envs", "tutorials", "--algos", "a2c-pgra", "ddpg-prior", "--seeds", "0", "--steps", "200",
            "--eval-freq", "200", "--eval-episodes", "2", "--workers", "2", "--output", str(tmp_path),
            "--set", "pgra.logged_transitions=500"]  # fmt: skip
    results = cli.run_grid(argv)
    assert all(np.isnan(result["final_success_rate"]) for result in results)  # no is_success in its infos
    pgra = next(result for result in results if result["algorithm"] == "a2c-pgra")["initial_phase"]
    assert pgra["given_transitions"] == pgra["transitions"] == 500 and pgra["random_steps"] == 0  # the click log's
    report = (tmp_path / "results.md").read_text()
    assert "| tutorials | ddpg-prior" in report and "mean return" in report and "n/a" in report
    assert "| tutorials | ref: planning optimum" in report and "| tutorials | ref: uniformly random" in report


def test_speed_update_cost_compares_the_full_and_sampled_softmax_where_both_fit():
    rows = speed.update_cost([64, 2**17], dims=[2], batch=16, steps=2, negatives=8)
    assert [(row["actions"], row["loss"]) for row in rows] == [
        (64, "full softmax"),
        (64, "sampled, 8 negatives"),
        (2**17, "sampled, 8 negatives"),  # no (batch, |A|) scores above 2^16
    ]
    assert all(row["median ms/step"] > 0 for row in rows)


def test_speed_throughput_times_the_mapping_inside_the_wrapper():
    rows = speed.throughput(n_actuators=4, n_envs=2, steps=600)  # past the first supervised update
    assert [row["variant"] for row in rows] == ["vanilla A2C", "A2C + PG-RA (frozen)", "A2C + PG-RA (learning)"]
    assert rows[0]["mapping share"] == 0 and all(0 < row["mapping share"] < 1 for row in rows[1:])
    assert rows[1]["update share"] == 0 < rows[2]["update share"] and rows[0]["ratio"] == 1


def test_interleaved_timings_run_round_by_round():
    order = []
    times = speed.interleaved_seconds({"a": (order.append, [("a0",), ("a1",)]), "b": (order.append, [("b0",), ("b1",)])})
    assert order == ["a0", "b0", "a1", "b1"] and all(len(seconds) == 2 for seconds in times.values())


def test_speed_mapping_cost_names_the_first_pass_and_the_floor(monkeypatch):
    from sb3_pgra import row_search

    small = speed.mapping_cost([300], dims=[2], batch=8, calls=2)[0]
    monkeypatch.setattr(row_search, "_MAPPING_CHUNK", 256)  # 300 actions past one chunk: two passes
    monkeypatch.setattr(row_search, "_SCRATCH_SCORES", 0)
    large = speed.mapping_cost([300], dims=[2], batch=8, calls=2)[0]
    expected = "compiled" if compiled_mapping.compiler() else "torch"
    assert (small["first pass"], large["first pass"]) == ("torch, one pass", expected)
    for row in (small, large):
        assert row["floor ms (one read of the matrix)"] > 0 and row["floor ms, read between calls"] > 0
        assert row["10% masked / unmasked"] > 0 and row["90% masked / unmasked"] > 0


def test_the_table_reports_the_interquartile_mean_of_the_final_scores():
    from benchmarks.report import aggregate_table

    finals = [0.0, 0.1, 0.5, 0.9, 1.0, 1.0, 0.2, 0.6]  # IQM by hand: mean of the middle half, 0.55
    results = [{"env": "maze4", "algorithm": "a2c", "seed": seed, "final_success_rate": value,
                "final_mean_return": 10.0 * seed, "timesteps": 100} for seed, value in enumerate(finals)]  # fmt: skip
    row = aggregate_table(results, reps=200).iloc[0]
    assert row["IQM"] == pytest.approx(0.55) and row["median"] == pytest.approx(0.55)
    low, high = (float(bound) for bound in row["95% CI"].strip("[]").split(","))
    assert low < 0.55 < high and row["final return (mean)"] == pytest.approx(35.0) and row["seeds"] == 8
    # the bootstrap is seeded per row: the same runs give the same interval, whatever else the report holds
    others = [{**result, "algorithm": "ppo"} for result in results]
    assert aggregate_table(others + results, reps=200).set_index("algorithm").loc["a2c", "95% CI"] == row["95% CI"]


def test_the_table_adds_the_sampled_and_mode_plays_iqm_where_the_curves_have_them(tmp_path):
    from benchmarks.report import aggregate_table, with_extra_finals
    from benchmarks.runner import run_name

    sampled = [0.0, 0.1, 0.5, 0.9, 1.0, 1.0, 0.2, 0.6]  # IQM 0.55, as above
    results = []
    for seed, value in enumerate(sampled):
        result = {"env": "tutorials", "algorithm": "a2c-pgra", "seed": seed, "final_success_rate": float("nan"),
                  "final_mean_return": 1.0, "timesteps": 100}  # fmt: skip
        run_dir = tmp_path / "runs" / run_name("tutorials", "a2c-pgra", seed)
        run_dir.mkdir(parents=True)
        curve = {"timesteps": [50, 100], "mean_return": [0.0, 1.0], "mean_return_sampled": [9.0, value]}
        if seed:  # one run without the mode's play: no IQM of it
            curve["mean_return_mode"] = [9.0, 2.0]
        pd.DataFrame(curve).to_csv(run_dir / "eval.csv", index=False)
        results.append(with_extra_finals(tmp_path, result))
    row = aggregate_table(results, reps=200).iloc[0]
    assert row["IQM return, sampled"] == pytest.approx(0.55) and np.isnan(row["IQM return, mode"])
    plain = [{key: value for key, value in result.items() if not key.startswith("final_mean_return_")} for result in results]
    assert "IQM return, sampled" not in aggregate_table(plain, reps=200)  # runs without those plays: no such columns


def test_a_named_env_attribute_gives_the_rows_their_features(tmp_path):
    config = resolve("maze4", "a2c-pgra", {"wrapper.action_features": "actuator_bits"})
    model, _ = build_model(config, seed=0, tensorboard_dir=tmp_path)
    features = model.policy.action_representation.action_features
    np.testing.assert_array_equal(features.numpy(), actuator_subsets(4))
    assert config.wrapper["action_features"] == "actuator_bits"  # the result's config keeps the name, not 16 rows


def test_grid_progress_names_the_running_runs_in_plain_lines_off_a_terminal(tmp_path):
    import io

    from benchmarks.progress import GridProgress
    from benchmarks.runner import run_one

    status: dict[str, str] = {}
    config = resolve("maze4", "a2c-pgra", {"pgra.initial_phase_steps": 500})
    result = run_one(config, 0, 3000, 1000, 1, tmp_path, status)
    assert result["peak_rss_mib"] > 100  # this process's, with torch loaded
    assert status == {"maze4 a2c-pgra s0": "3k/3k, eval success " + f"{result['final_success_rate']:.2f}"}
    stream = io.StringIO()  # not a terminal: plain lines
    progress = GridProgress(2, status, stream=stream, log_every=0.0)
    progress.tick()
    progress.finished(result)
    progress.tick()  # nothing left running: no line
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2 and "0/2 runs done; running maze4 a2c-pgra s0: 3k/3k, eval success" in lines[0]
    assert "1/2 runs done; finished maze4 a2c-pgra s0: success" in lines[1] and status == {}


def test_the_index_comparison_scores_a_search_against_the_exact_rows():
    from benchmarks.approximate_index import agreement, query_batches

    table = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]], dtype=np.float32)
    queries = np.array([[0.1, 0.0], [0.9, 0.0]], dtype=np.float32)
    rows = table.__getitem__
    same, as_near, mean_ratio, worst = agreement(np.array([0, 0]), np.array([0, 1]), rows, queries)  # the second: row 0
    assert same == as_near == 0.5 and worst == pytest.approx(9.0) and mean_ratio == pytest.approx(5.0)  # 0.9 away, not 0.1
    tie = np.array([[0.5, 0.0]], dtype=np.float32)  # as near to row 1 as to row 0
    assert agreement(np.array([1]), np.array([0]), rows, tie)[:2] == (0.0, 1.0)
    near = query_batches(table.__getitem__, 3, 2, batch=4, calls=3, kind="near", seed=0)
    assert len(near) == 3 and all(np.abs(batch[:, None] - table[None]).sum(axis=2).min(axis=1).max() < 0.5 for batch in near)


def test_the_index_comparison_writes_a_row_per_search_batch_and_query_kind(tmp_path):
    from benchmarks.approximate_index import main

    main(["--actions", "5000", "--dims", "2", "--batches", "1", "4", "--calls", "2", "--queries", "8", "--n-probes", "1", "64",
          "--threads", "1", "--output", str(tmp_path)])  # fmt: skip
    rows = pd.read_csv(tmp_path / "approximate_index.csv")
    assert len(rows) == 3 * 2 * 2 and set(rows["queries"]) == {"box", "near"}
    exact = rows[rows["search"] == "exact (sb3-pgra)"]
    assert (exact["recall@1"] == 1.0).all() and (exact["worst distance ratio"] == 1.0).all()
    every_cell = rows[rows["search"].str.endswith("n_probe 64")]  # 5000 rows make 64 cells: all searched
    assert (every_cell["recall@1"] == 1.0).all() and (every_cell["build s"] > 0).all()


def test_the_staleness_probe_compares_a_stale_index_with_a_fresh_one(tmp_path):
    from benchmarks.index_staleness import main

    index = "wrapper.mapping_kwargs={rebuild_every: null, n_lists: 4, n_probe: 1}"
    main(["--env", "maze8", "--steps", "800", "--every", "10", "--set", "pgra.initial_phase_steps=2000",
          "--set", index, "--output", str(tmp_path)])  # fmt: skip
    rows = pd.read_csv(tmp_path / "maze8__a2c-pgra__seed0.csv")
    assert list(rows["queries"].unique()) == ["rollout", "box"] and len(rows) == 2 * (800 // 40 // 10)
    assert rows["recall fresh"].between(0, 1).all() and rows["table changes since build"].is_monotonic_increasing
    assert rows["table changes since build"].iloc[-1] > 0  # the table learned online; the index was never rebuilt


def test_choice_domains_carry_their_sigma_and_share_the_recommender_defaults(tmp_path):
    config = resolve("software-choice-sigma2.5", "a2c-pgra")
    assert config.env_id == "sb3_pgra:sb3_pgra/SoftwareToolsChoice-v0" and config.env_kwargs == {"item_bias_std": 2.5}
    assert config.hyperparams["gamma"] == 0.9 and config.normalize_reward and config.policy_kwargs["log_std_init"] < 0
    assert resolve("tutorials-choice", "a2c").env_kwargs == {} and resolve("tutorials", "a2c").normalize_reward
    assert not resolve("maze4", "a2c").normalize_reward
    for bad in ("tutorials-choice-sigma-1", "software-choice-sigmax"):
        with pytest.raises(ValueError, match="take -sigma<σ> with a number σ >= 0"):
            resolve(bad, "a2c")
    assert resolve("tutorials-choice-sigma1e-05", "a2c").env_kwargs == {"item_bias_std": 1e-5}
    echo = resolve("tutorials-choice-sigma2-echo", "a2c")
    assert echo.env_kwargs == {"item_bias_std": 2.0, "echo_recommendation": True} and echo.normalize_reward
    assert resolve("software-echo", "a2c").env_kwargs == {"echo_recommendation": True}
    assert resolve("maze4-echo", "a2c").env_id == "maze4-echo"  # not a recommender: no suffix to read
    fresh = resolve("software-choice-norepeat-sigma2-echo", "a2c-pgra")
    assert fresh.env_id == "sb3_pgra:sb3_pgra/SoftwareToolsChoice-v0" and fresh.normalize_reward
    assert fresh.env_kwargs == {"repeats": "log", "item_bias_std": 2.0, "echo_recommendation": True}
    assert resolve("tutorials-choice-norepeat", "a2c").env_kwargs == {"repeats": "log"}
    model, _ = build_model(resolve("tutorials-choice-sigma4", "a2c"), seed=0, tensorboard_dir=tmp_path)
    venv = model.get_env()
    assert isinstance(venv, VecNormalize) and not venv.norm_obs and venv.gamma == 0.9  # rewards scaled, obs as they are
    assert venv.get_attr("response")[0].item_bias_std == 4.0
    vanilla, _ = build_model(resolve("tutorials-echo", "a2c"), seed=0, tensorboard_dir=tmp_path)
    assert type(vanilla.policy).__name__ == "MultiInputActorCriticPolicy"  # the echo's Dict observation
    overrides = {"wrapper.g_inputs": ["context"], "pgra.logged_transitions": 100}
    pgra, callbacks = build_model(resolve("tutorials-echo", "a2c-pgra", overrides), seed=0, tensorboard_dir=tmp_path)
    assert isinstance(pgra.policy, MultiInputPGRAPolicy) and pgra.policy.action_representation.g_inputs == ("context",)
    assert set(callbacks[0].initial_transitions.observations) == {"context", "recommended"}
    assert choice_sweep.env_names([0.0, 2.0], boost=True) == [
        "tutorials", "tutorials-choice-sigma0", "tutorials-choice-sigma2",
        "software", "software-choice-sigma0", "software-choice-sigma2",
    ]  # fmt: skip
    assert choice_sweep.env_names([0.0], boost=False, repeats="log") == [
        "tutorials-choice-norepeat-sigma0", "software-choice-norepeat-sigma0",
    ]  # fmt: skip
    assert choice_sweep.env_names([0.0], boost=False, rewards="followed") == [
        "tutorials-choice-sigma0-followed", "software-choice-sigma0-followed",
    ]  # fmt: skip
    assert choice_sweep.env_names([0.0], boost=True, repeats="log", rewards="dense") == [
        "tutorials-dense", "tutorials-choice-norepeat-sigma0-dense", "software-dense", "software-choice-norepeat-sigma0-dense",
    ]  # fmt: skip
    users = ("software", "software-choice-sigma2", "tutorials-choice-norepeat-sigma0", "software-choice-norepeat-sigma0-dense")
    assert [choice_sweep.user_of(env) for env in users] == ["boost", "choice", "choice-norepeat", "choice-norepeat, dense"]
    assert choice_sweep.user_of("tutorials-dense") == "boost, dense"
    assert choice_sweep.user_of("software-choice-norepeat-sigma2-followed-echo") == "choice-norepeat, followed"


def test_dense_names_reward_every_item_and_come_before_the_echo():
    dense = resolve("tutorials-choice-norepeat-sigma0-dense", "a2c-pgra")
    assert dense.env_id == "sb3_pgra:sb3_pgra/TutorialsChoice-v0" and dense.normalize_reward and dense.pgra
    assert dense.env_kwargs == {"repeats": "log", "item_bias_std": 0.0, "reward_fraction": 1.0}
    followed = resolve("software-choice-norepeat-sigma2-followed-echo", "a2c")
    assert followed.env_kwargs == {"repeats": "log", "item_bias_std": 2.0, "reward": "followed", "echo_recommendation": True}
    assert resolve("tutorials-followed", "a2c").env_kwargs == {"reward": "followed"}
    both = resolve("software-choice-sigma2-dense-echo", "a2c")
    assert both.env_kwargs == {"item_bias_std": 2.0, "reward_fraction": 1.0, "echo_recommendation": True}
    assert resolve("software-dense", "a2c").env_kwargs == {"reward_fraction": 1.0}
    assert resolve("tutorials-dense-echo", "a2c").env_kwargs == {"reward_fraction": 1.0, "echo_recommendation": True}
    assert resolve("software-choice-norepeat-followed-echo", "a2c").env_kwargs == {
        "repeats": "log", "reward": "followed", "echo_recommendation": True,
    }  # fmt: skip
    for other in ("maze4-dense", "catalogue1000-dense"):  # not a Tutorials or SoftwareTools name: no suffix to read
        assert resolve(other, "a2c").env_id == other


def test_carry_over_plans_once_per_env_and_reads_every_table(monkeypatch):
    import gymnasium as gym
    import pandas as pd

    from benchmarks import carry_over
    from sb3_pgra import NGramRecommenderEnv
    from sb3_pgra.envs import BoostResponse, build_click_model, neighbour_transfer

    log = pd.DataFrame({"session": [0, 0, 1, 1, 2, 2], "item": list("abcdab"), "t": [0, 1] * 3})
    features = {"a": [0.0], "b": [1.0], "c": [10.0], "d": [11.0]}
    model = build_click_model(log, order_col="t", n=2, min_clicks=0, features=features, rewards={"b": 10.0})
    response = BoostResponse(3.0, 0.1)
    gym.register("sb3_pgra_tests/FourItems-v0", entry_point=lambda: NGramRecommenderEnv(model, response=response))
    computed = []

    def counted(*args, **kwargs):
        computed.append(kwargs["value"])
        return context_values(*args, **kwargs)

    monkeypatch.setattr(carry_over, "context_values", counted)
    flipped = np.array([[0.0], [5.0], [0.5], [9.0]])  # a-c and b-c nearest, where the features pair a-b and c-d
    tables = [("item features", None), ("learned", flipped)]
    lines = carry_over.carry_over_rows("sb3_pgra_tests/FourItems-v0", tables, contexts=500, seed=1, k=1)
    assert computed == ["chance", "reward", "return"]  # one Q* plan for both tables
    for line, (name, table) in zip(lines, tables):
        cells = [cell.strip() for cell in line.strip("|").split("|")]
        assert cells[:2] == ["sb3_pgra_tests/FourItems-v0", name]
        alone = {
            value: neighbour_transfer(model, table, response, k=1, n_contexts=500, seed=1, value=value)
            for value in ("chance", "reward", "return")
        }
        assert cells[2:5] == [f"{each.carry_over:.2f}" for each in alone.values()]
        q = alone["return"]
        assert cells[5:] == [f"{q.best:.1f}", f"{q.neighbours:.1f}", f"{q.random:.1f}"]
    assert lines[0].split("|")[3:6] != lines[1].split("|")[3:6]
    computed.clear()
    with pytest.raises(ValueError, match="3 rows but the log has 4 items"):
        carry_over.carry_over_rows("sb3_pgra_tests/FourItems-v0", [("short", flipped[:3])], contexts=500, seed=1)
    assert computed == []  # refused before any value was computed


def test_rls_factor_is_the_final_return_over_the_warm_starts_and_the_best_evaluation_is_each_seeds(tmp_path):
    curves = {("a2c", 0): [2.0, 5.0, 3.0], ("a2c", 1): [4.0, 4.5, 9.0], ("ppo", 0): [1.0, 2.0]}
    for (algorithm, seed), returns in curves.items():
        run = tmp_path / "runs" / f"tutorials__{algorithm}__seed{seed}"
        run.mkdir(parents=True)
        steps = [0, 10_000, 20_000][: len(returns)] if algorithm == "a2c" else [10_000, 20_000]  # ppo: no warm start
        pd.DataFrame({"timesteps": steps, "mean_return": returns}).to_csv(run / "eval.csv", index=False)
    results = [{"env": "tutorials", "algorithm": algorithm, "seed": seed} for algorithm, seed in curves]
    results.append({"env": "tutorials", "algorithm": "ref: one-step greedy", "seed": 0})  # no run folder
    factors = choice_sweep.rl_factors(results[::-1], tmp_path)  # in seed order, whatever the results' order
    assert factors["algorithm"].tolist() == ["a2c"]
    assert factors["RL's factor"].tolist() == pytest.approx([(3.0 + 9.0) / (2.0 + 4.0)])  # the means' ratio
    assert factors["best evaluation, per seed"].tolist() == ["5.0 / 9.0"]
    assert choice_sweep.rl_factors(results[2:3], tmp_path).empty


def test_the_sweep_table_divides_pgra_by_vanilla_and_reads_the_carry_over(tmp_path):
    results = [
        {"env": env, "algorithm": algorithm, "seed": seed, "final_success_rate": float("nan"), "final_mean_return": value}
        for env, scale in (("tutorials", 1.0), ("tutorials-choice-sigma4", 3.0))
        for algorithm, base in (("a2c", 10.0), ("a2c-pgra", 20.0), ("ddpg-pgra", 5.0))
        for seed, value in enumerate(np.array([1.0, 1.0, 1.0]) * base * scale)
    ]
    (tmp_path / "transfer").mkdir()
    for env, carry in (("tutorials", 0.01), ("tutorials-choice-sigma4", 0.44)):  # cached: the sweep reads, not measures
        (tmp_path / "transfer" / f"{env}.json").write_text(json.dumps({"carry_over": carry}))
        (tmp_path / "transfer" / f"{env}__reward.json").write_text(json.dumps({"carry_over": carry / 4}))
        (tmp_path / "transfer" / f"{env}__return.json").write_text(json.dumps({"carry_over": carry / 2}))
    table = choice_sweep.sweep_table(results, tmp_path)
    assert table["a2c-pgra / a2c"].tolist() == pytest.approx([2.0, 2.0])
    assert table["ddpg-pgra / a2c"].tolist() == pytest.approx([0.5, 0.5]) and "ppo-pgra / ppo" not in table
    assert table["σ"].tolist()[1] == 4.0 and np.isnan(table["σ"].tolist()[0]) and table["carry-over"].tolist() == [0.01, 0.44]
    assert table["carry-over of the reward"].tolist() == [0.0025, 0.11] and table["carry-over of Q*"].tolist() == [0.005, 0.22]
    assert choice_sweep.plot_sweep(table, tmp_path).exists()


def test_the_moves_domain_is_a_fixed_random_move_per_action_with_a_reward_at_the_target():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    from benchmarks import domains

    config = resolve("moves2000", "a2c-pgra")
    assert config.env_kwargs == {"n_actions": 2000} and config.embedding_dim == 2 and config.pgra == {}
    env = gym.make(config.env_id, **config.env_kwargs)
    check_env(env.unwrapped, skip_render_check=True)
    moves = env.unwrapped.moves
    assert moves.shape == (2000, 2) and np.linalg.norm(moves, axis=1).max() <= 0.1
    np.testing.assert_array_equal(moves, domains.RandomMovesEnv(2000).moves)  # fixed by moves_seed, not by reset
    obs, _ = env.reset(seed=3)
    total, steps, terminated, truncated = 0.0, 0, False, False
    while not (terminated or truncated):  # the best move towards the target, every step
        direction = np.subtract(domains.TARGET, obs)
        obs, reward, terminated, truncated, info = env.step(int(np.argmax(moves @ direction)))
        total, steps = total + reward, steps + 1
    assert terminated and info["is_success"] and steps == 11 and total == pytest.approx(9.9)
    env.reset(seed=0)
    for _ in range(domains.MAX_EPISODE_STEPS):
        *_, terminated, truncated, _ = env.step(0)
    assert truncated or terminated


def test_the_initial_phase_measurement_prints_its_tables(capsys):
    from benchmarks import initial_phase

    initial_phase.main(["--envs", "maze4", "--seeds", "0", "--curve", "500", "1000"])
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| maze4")]
    assert [row.split(" | ")[2] for row in rows] == ["500", "1,000"]
    row = initial_phase.phase_row("maze4", seed=0, size="fixed")  # max(20k, 50 per action) random steps
    assert row["random_steps"] == 20_000 and row["n_actions"] == 16 and row["loss"] < row["uniform_loss"]


def test_tuning_samples_over_the_benchmarks_settings_and_resumes(tmp_path):
    from benchmarks import tune

    params = {"n_steps": 64, "one_minus_gamma": 0.01, "one_minus_gae_lambda": 0.05, "learning_rate": 1e-3,
              "max_grad_norm": 0.5, "ent_coef": 0.01, "net_arch": "small", "activation_fn": "tanh"}  # fmt: skip
    config = tune.sampled_config("tutorials-choice-norepeat-sigma0", "a2c-pgra", tune.optuna.trial.FixedTrial(params))
    assert config.hyperparams["n_steps"] == 64 and config.hyperparams["gamma"] == pytest.approx(0.99)
    assert config.policy_kwargs["log_std_init"] == -0.693 and config.policy_kwargs["squash_mean"]  # PG-RA's own kept
    assert config.policy_kwargs["net_arch"] == {"pi": [64, 64], "vf": [64, 64]} and config.normalize_reward
    tune.main(["--envs", "maze4", "--algos", "a2c", "--trials", "2", "--steps", "256", "--eval-episodes", "1",
               "--seeds", "0", "--output", str(tmp_path)])  # fmt: skip
    trial = json.loads(next((tmp_path / "trials").glob("*__000/runs/*/result.json")).read_text())
    assert trial["seed"] == tune.TUNING_SEED and trial["config"]["policy_kwargs"]["activation_fn"].startswith("torch.nn")
    row = [cell.strip() for cell in (tmp_path / "tuned.md").read_text().splitlines()[2].split("|")]
    assert row[1:4] == ["maze4", "a2c", "1"]  # env, algorithm, seeds: the best trial trained again
    assert len(tune.study_of("maze4", "a2c", tmp_path).trials) == 2
    tune.tune("maze4", "a2c", 2, 256, 1, tmp_path)  # finished: no new trial
    assert len(tune.study_of("maze4", "a2c", tmp_path).trials) == 2


def test_catalogue_names_resolve_to_the_catalogue_with_the_recommenders_defaults(tmp_path, monkeypatch):
    from benchmarks import references

    config = resolve("catalogue3000", "a2c-pgra")
    assert config.env_id == "sb3_pgra:sb3_pgra/Catalogue-v0" and config.env_kwargs == {"n_items": 3000}
    assert config.pgra == resolve("tutorials", "a2c-pgra").pgra  # the logged initial phase, a learning table
    # Past LARGEST_PLANNED_CATALOGUE items only the O(K)-a-step references run.
    monkeypatch.setattr(references, "LARGEST_PLANNED_CATALOGUE", 1000)
    results = references.reference_results("catalogue3000", "sb3_pgra/Catalogue-v0", [0], 2, tmp_path, {"n_items": 3000})
    names = {result["algorithm"] for result in results}
    assert names == {"ref: uniformly random", "ref: most likely next item", "ref: one-step greedy"}


def test_the_catalogue_cost_rows_name_their_size_and_memory_from_a_process_of_their_own():
    from benchmarks.recommender_speed import catalogue_rows

    (row,) = catalogue_rows([2500], steps=200)
    assert "n_items=2,500" in row["env"] and row["build s"] > 0 and row["steps/s"] > 0
    assert 0.05 < row["peak GiB"] < 4 and row["n-gram rows"] > 1  # GiB, not KiB or bytes


def test_the_per_state_ascent_climbs_the_gaussian_objective_to_a_better_row():
    from gymnasium import spaces

    from benchmarks.gaussian_reach import ascend, reach, scaled_values
    from sb3_pgra import ActionRepresentation

    # Three 1-D rows; in state 0 the right row is best, in state 1 the left one. Both means start in the middle row's
    # cell, which is worth nothing: a std wide enough to sample both neighbours leads the ascent out of it.
    rows = np.array([[-0.8], [0.0], [0.8]], dtype=np.float32)
    table = ActionRepresentation(spaces.Box(-1, 1, (1,)), 3, 1, initial_embeddings=rows)
    values = scaled_values(np.array([[0.0, 0.1, 1.0], [1.0, 0.1, 0.0]]))
    assert values.max(1).values.tolist() == [1.0, 1.0] and values.mean(1).abs().max() < 1e-6  # best 1, the mean item 0
    th.manual_seed(0)
    start = th.full((2, 1), 0.05)
    best = th.tensor([2, 0])
    assert reach(table, values, th.tanh(start), 0.3, best)["maps to the best item"] == 0.0
    climbed = ascend(table.map_to_actions, values, start, std=0.3, steps=100, samples=64)
    assert reach(table, values, climbed, 0.3, best) == pytest.approx(
        {"deployed value": 1.0, "sampled value": 1.0, "maps to the best item": 1.0}, abs=0.15
    )
    assert climbed[0, 0] > 0.4 and climbed[1, 0] < -0.4


def test_the_reach_report_has_a_row_per_start_and_std_and_one_for_vanilla():
    from benchmarks.gaussian_reach import STARTS, report

    cell = {"deployed value": 0.5, "sampled value": 0.25, "maps to the best item": 0.125}
    result = {"env": "e", "seed": 0, "policy std": 0.45, "policy": cell, "ascent": {"0.5": dict.fromkeys(STARTS, cell)}}
    vanilla = {"env": "e", "seed": 0, "deployed value": 0.75, "maps to the best item": 0.5}
    lines = report([result], [vanilla]).splitlines()
    assert len(lines) == 2 + 1 + 1 + len(STARTS)
    assert lines[2] == "| e | 0 | – | vanilla A2C, the states it visits | 0.75 | – | 0.50 |"
    assert lines[3] == "| e | 0 | 0.45 | the trained policy, no ascent | 0.50 | 0.25 | 0.12 |"
    assert lines[-1] == "| e | 0 | 0.5 | best item's row | 0.50 | 0.25 | 0.12 |"


def test_the_reach_refuses_the_approximate_mapping_before_training(tmp_path):
    from benchmarks.gaussian_reach import measure

    with pytest.raises(ValueError, match=r"exact nearest row: drop --set wrapper\.mapping=approximate"):
        measure("tutorials-choice-norepeat-sigma0", 0, 10, {"wrapper.mapping": "approximate"}, [0.5], 1, 1, tmp_path)
    assert not (tmp_path / "tb").exists()


def test_the_softmax_bandit_finds_each_contexts_best_item():

    from benchmarks.bandit_budget import ascend_softmax
    from benchmarks.gaussian_reach import scaled_values

    values = scaled_values(np.array([[0.0, 0.2, 1.0, 0.1], [1.0, 0.0, 0.3, 0.2]]))
    th.manual_seed(0)
    logits = ascend_softmax(values, steps=100, samples=8, lr=0.1)
    assert logits.argmax(1).tolist() == [2, 0]
    assert (th.softmax(logits, 1) * values).sum(1).min() > 0.9


def test_at_a_small_budget_the_gaussian_shares_what_one_sample_teaches_with_its_neighbours():

    from benchmarks.bandit_budget import best_of

    # 60 items on a line, worth more the further right: a sample of one item tells the Gaussian about its neighbours,
    # the softmax about that item alone.
    rows = th.linspace(-1, 1, 60)[:, None]
    values = th.linspace(-1, 1, 60).expand(3, -1).clone()
    gaussian = best_of("gaussian", values, rows, std=0.5, budget=64, batch=8, lrs=[0.1, 0.3], seed=0)
    softmax = best_of("softmax", values, rows, std=0.5, budget=64, batch=8, lrs=[0.1, 0.3], seed=0)
    assert gaussian["expected value"] > 0.6 > softmax["expected value"]
    assert gaussian["deployed value"] > 0.9


def test_the_bandit_picks_the_best_rate_and_refuses_a_budget_of_partial_batches():

    from benchmarks.bandit_budget import best_of, learned, report

    rows = th.linspace(-1, 1, 5)[:, None]
    values = th.tensor([[0.0, 0.1, 0.2, 0.5, 1.0]])  # the start, the centroid, is the middle row
    best = best_of("gaussian", values, rows, std=0.5, budget=32, batch=8, lrs=[0.001, 0.3], seed=1)
    th.manual_seed(1)
    slow = learned("gaussian", values, rows, std=0.5, budget=32, batch=8, lr=0.001)
    assert best["lr"] == 0.3 and best["expected value"] >= slow["expected value"]
    with pytest.raises(ValueError, match="budget 30 is not a whole number of batches of 8"):
        best_of("softmax", values, rows, std=0.5, budget=30, batch=8, lrs=[0.1], seed=0)
    record = {"env": "e", "table": "t", "budget": 1024}
    record |= {f"{learner} {key}": 0.5 for learner in ("softmax", "gaussian") for key in ("deployed value", "expected value")}
    record |= {"softmax lr": 0.3, "gaussian lr": 0.1}
    assert report([record]).splitlines()[-1] == "| e | t | 1,024 | 0.50 | 0.50 (0.3) | 0.50 | 0.50 (0.1) |"


def test_the_bandit_command_refuses_partial_batches_before_it_plans(tmp_path, capsys):
    from benchmarks.bandit_budget import main

    with pytest.raises(SystemExit):
        main(["--budgets", "64", "30", "--batch", "8", "--output", str(tmp_path / "out")])
    assert "--budgets [30] are not whole numbers of batches of --batch 8" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_the_network_bandits_pool_pays_each_logged_context_with_its_scaled_q_and_names_the_logs_mode():
    import pandas as pd

    from benchmarks.network_bandit import context_pool
    from sb3_pgra import NGramRecommenderEnv
    from sb3_pgra.envs import BoostResponse, build_click_model

    log = pd.DataFrame({"session": [0, 0, 1, 1, 2, 2], "item": list("abcdab"), "t": [0, 1] * 3})
    features = {"a": [0.0], "b": [1.0], "c": [10.0], "d": [11.0]}
    model = build_click_model(log, order_col="t", n=2, min_clicks=0, features=features)
    env = NGramRecommenderEnv(model, response=BoostResponse(3.0, 0.1), reward="followed")
    pool = context_pool(env, 60, seed=0)
    assert pool.values.shape == (60, 4) and pool.observations.shape == (60, 1)
    assert np.allclose(pool.values.max(1).values, 1.0) and np.allclose(pool.values.mean(1), 0.0, atol=1e-6)
    item = {raw: index for index, raw in enumerate(model.item_ids)}
    start = model.ngram.n_items
    follows = {(start,): item["a"], (item["a"],): item["b"], (item["c"],): item["d"]}  # the log: ab, cd, ab
    drawn = set(pool.keys)
    assert {(start,), (item["a"],), (item["c"],)} <= drawn
    for key, modal, observation in zip(pool.keys, pool.modal.tolist(), pool.observations[:, 0].tolist()):
        assert modal == follows[key]
        assert observation == (0.0 if key == (start,) else features[model.item_ids[key[0]]][0])
        assert key[0] in (start, item["a"], item["c"])  # contexts as the log's clicks see them


def synthetic_pool(n: int, seed: int):
    """Contexts x on [-1, 1], items on a line: each context's best item is the row nearest to it."""

    from benchmarks.gaussian_reach import scaled_values
    from benchmarks.network_bandit import ContextPool

    rows = th.linspace(-1, 1, 9)[:, None]
    x = th.rand(n, 1, generator=th.Generator().manual_seed(seed)) * 2 - 1
    q = -((x - rows.T) ** 2).numpy()
    values = scaled_values(q)
    acceptance = th.full(values.shape, 0.5)  # a fair coin between Q* + 1 and Q* - 1
    followed, ignored = scaled_values(q + 1, by=q), scaled_values(q - 1, by=q)
    return ContextPool(x, values, values.argmax(1), [(i,) for i in range(n)], followed, ignored, acceptance), rows


@pytest.mark.parametrize("learner", ["softmax", "gaussian"])
@pytest.mark.parametrize(
    ("training", "payment", "baseline", "samples", "optimiser"),
    [
        ("policy gradient", "exact", "context-mean", 8, "adam"),
        ("policy gradient", "sampled", "context-mean", 8, "adam"),
        ("policy gradient", "sampled", "critic", 1, "adam"),
        ("policy gradient", "sampled", "critic", 1, "a2c"),
        ("supervised", "exact", "context-mean", 8, "adam"),
    ],
)
def test_both_heads_learn_each_contexts_best_item_and_carry_it_to_held_out_contexts(
    learner, training, payment, baseline, samples, optimiser
):
    import argparse

    from benchmarks.network_bandit import scored, trained_network

    pool, rows = synthetic_pool(256, seed=0)
    held_out, _ = synthetic_pool(128, seed=1)
    args = argparse.Namespace(seed=0, batch=256 // samples, samples=samples, std=0.3, payment=payment, baseline=baseline)
    args.optimiser, args.net_arch = optimiser, [64, 64]
    lr = 3e-3 if optimiser == "a2c" else 1e-2  # RMSprop's steps at 1e-2 overshoot the softmax here (0.87 deployed)
    untrained = trained_network(learner, training, pool, rows, args, steps=0, lr=lr)
    network = trained_network(learner, training, pool, rows, args, steps=300, lr=lr)
    held_out.acceptance = 1 - held_out.values  # a table that disagrees with the values: the best item least followed
    before = scored(learner, untrained, held_out, rows, args.std)
    after = scored(learner, network, held_out, rows, args.std)
    assert before["deployed"] < 0.7 < 0.9 < after["deployed"]  # a flipped advantage or a lost gradient stays below
    assert after["acceptance"] == pytest.approx(1 - after["deployed"], abs=1e-5)  # read at the deployed items
    assert before["acceptance"] > 0.3
    assert after["expected"] > before["expected"] + 0.2


def test_the_network_bandit_reports_train_and_held_out_and_refuses_partial_steps(tmp_path, capsys):
    from benchmarks.network_bandit import LEARNERS, TRAININGS, main, report

    record = {"env": "e", "table": "t", "payment": "exact", "baseline": "critic", "samples per context": 1, "budget": 4096}
    record |= {"optimiser": "a2c", "net arch": [64, 64], "modal train": 0.9, "modal held out": 0.8}
    for learner in LEARNERS:
        for training in TRAININGS:
            name = f"{learner} {training}"
            record |= {f"{name} train": 0.5, f"{name} held out": 0.5, f"{name} lr": 1e-3}
    expected = "| e | t | exact | critic (1), a2c, 64×64 | 4,096 | 0.90 / 0.80 |" + " 0.50 / 0.50 (0.001) |" * 4
    assert report([record]).splitlines()[-1] == expected
    with pytest.raises(SystemExit):
        main(["--budgets", "4096", "1000", "--output", str(tmp_path / "out")])
    assert "--budgets [1000] are not whole numbers of steps of --batch × --samples = 256" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--samples", "1", "--output", str(tmp_path / "out")])
    assert "a context's mean of one sample is that sample" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--episodes", "-1", "--output", str(tmp_path / "out")])
    assert "--episodes -1: the episodes to play in the env, 0 or more" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_ranked_items_read_each_contexts_kth_best_value_and_its_acceptance():

    from benchmarks.network_bandit import ranked_items

    pool, _ = synthetic_pool(64, seed=0)
    pool.acceptance = th.arange(9.0).repeat(64, 1) / 8  # item i followed with chance i / 8
    ranked = ranked_items(pool, ranks=(1, 9))
    assert ranked["rank 1 value"] == pytest.approx(1.0) and ranked["rank 9 value"] < 0
    best, worst = pool.values.argmax(1), pool.values.argmin(1)
    assert ranked["rank 1 acceptance"] == pytest.approx(float(best.float().mean() / 8))
    assert ranked["rank 9 acceptance"] == pytest.approx(float(worst.float().mean() / 8))


def test_a_sampled_payment_is_one_of_the_two_responses_and_q_star_on_average():

    pool, _ = synthetic_pool(4, seed=0)
    actions = th.tensor([[0, 8]] * 4).repeat_interleave(2000, dim=1)
    th.manual_seed(0)
    paid = pool.paid(actions, "sampled")
    assert th.equal(pool.paid(actions, "exact"), pool.values.gather(1, actions))
    followed, ignored = pool.followed.gather(1, actions), pool.ignored.gather(1, actions)
    assert bool(((paid == followed) | (paid == ignored)).all()) and 0.45 < float((paid == followed).float().mean()) < 0.55
    assert th.allclose(paid.mean(1), pool.values.gather(1, actions).mean(1), atol=0.1)
    th.manual_seed(0)
    reward = pool.paid(actions, "reward")  # the step's own reward: 1 where that same draw followed
    assert th.equal(reward, (paid == followed).float())


def test_the_network_bandit_command_measures_every_table_beside_one_softmax_and_writes_its_report(tmp_path):
    import json

    import gymnasium as gym
    import pandas as pd

    from benchmarks.network_bandit import LEARNERS, TRAININGS, main
    from sb3_pgra import NGramRecommenderEnv
    from sb3_pgra.envs import BoostResponse, build_click_model

    log = pd.DataFrame({"session": np.repeat(np.arange(6), 2), "item": list("abcdabcdabab"), "t": [0, 1] * 6})
    features = {"a": [0.0], "b": [1.0], "c": [10.0], "d": [11.0]}
    model = build_click_model(log, order_col="t", n=2, min_clicks=0, features=features)
    response = BoostResponse(3.0, 0.1)
    env_id = "sb3_pgra_tests/FourItemsFollowed-v0"
    gym.register(env_id, entry_point=lambda: NGramRecommenderEnv(model, response=response, reward="followed"))
    run = tmp_path / "run"
    run.mkdir()
    (run / "result.json").write_text(json.dumps({"env": env_id}))
    np.save(run / "table.npy", np.array([[-1.0], [-0.9], [0.9], [1.0]]))
    out = tmp_path / "out"
    argv = ["--envs", "--runs", str(run), "--contexts", "64", "--held-out", "32", "--budgets", "256", "512", "--episodes", "9"]
    main(
        [
            *argv,
            "--batch",
            "8",
            "--samples",
            "4",
            "--lrs",
            "0.01",
            "--payment",
            "sampled",
            "--net-arch",
            "32",
            "32",
            "--output",
            str(out),
        ]
    )
    records = json.loads((out / "network_bandit.json").read_text())
    for record in records:  # every chosen policy played in the env, beside the log's mode on the same episodes
        assert 0 < record["softmax supervised held out acceptance"] <= 1
        assert record["modal env return"] > 0 and 0 < record["gaussian policy gradient env followed"] <= 1
        assert all(0 <= record[f"{learner} {training} env unseen"] < 1 for learner in LEARNERS for training in TRAININGS)
    assert [(r["table"], r["budget"]) for r in records] == [
        ("item features, scaled into the box", 256),
        ("item features, scaled into the box", 512),
        ("learned (run)", 256),
        ("learned (run)", 512),
    ]
    by_budget = {r["budget"]: r for r in records[:2]}
    for record in records[2:]:  # the softmax reads no table: the same runs beside each
        assert all(record[key] == by_budget[record["budget"]][key] for key in record if key.startswith("softmax"))
        assert record["payment"] == "sampled" and record["modal train"] > 0.9  # a 2-gram log: its mode is Q*'s best
    lines = (out / "network_bandit.md").read_text().splitlines()
    assert len(lines) == 2 + len(records) and lines[-1].startswith(
        f"| {env_id} | learned (run) | sampled | context-mean (4), adam, 32×32 | 512 |"
    )
    assert lines[-1].count("; env ") == 5  # the log's mode and each of the four policies


@pytest.mark.parametrize("learner", ["softmax", "gaussian"])
def test_a_policy_played_in_the_env_scores_its_own_episodes_and_counts_the_states_training_never_saw(learner):
    import pandas as pd

    from benchmarks.network_bandit import played_in_env
    from benchmarks.references import evaluate_policy_returns
    from benchmarks.runner import evaluation_seed
    from sb3_pgra import NGramRecommenderEnv
    from sb3_pgra.envs import BoostResponse, build_click_model

    log = pd.DataFrame({"session": np.repeat(np.arange(6), 2), "item": list("abcdabcdabab"), "t": [0, 1] * 6})
    model = build_click_model(log, order_col="t", n=2, min_clicks=0, features={k: [float(i)] for i, k in enumerate("abcd")})
    env = NGramRecommenderEnv(model, response=BoostResponse(3.0, 0.1), reward="followed")
    rows = th.tensor([[-1.0], [-0.3], [0.3], [1.0]])
    network = th.nn.Linear(1, 4 if learner == "softmax" else 1)  # reads the last click's feature x (0 at the start)
    with (
        th.no_grad()
    ):  # x = 0: b (logits 0, 5, 0, 0; tanh(-0.2) nearest row 1); x >= 1: c (10x > 5; tanh(0.3x - 0.2) near row 2)
        network.weight.copy_(th.tensor([[0.0], [0.0], [10.0], [0.0]]) if learner == "softmax" else th.tensor([[0.3]]))
        network.bias.copy_(th.tensor([0.0, 5.0, 0.0, 0.0]) if learner == "softmax" else th.tensor([-0.2]))
    start = (model.ngram.n_items,)

    def rule(e) -> int:  # the same policy, read off the context by hand: b after the start or a, else c
        return 1 if e.context[-1] in (start[0], 0) else 2

    played = played_in_env(learner, network, rows, env, seen={start}, seed=3, episodes=40)
    alone = evaluate_policy_returns(env, rule, seed=3, episodes=40)
    assert played["env return"] == alone["return"] and played["env followed"] == alone["followed"]
    assert played["env unseen"] == pytest.approx(1 - 1 / alone["length"])  # every episode's first state is the start
    best = []
    for episode in range(40):  # the visited states' best acceptance, by hand
        env.reset(seed=evaluation_seed(3, episode))
        done = False
        while not done:
            best.append(env.acceptance_probabilities().max())
            _, _, terminated, truncated, _ = env.step(rule(env))
            done = terminated or truncated
    assert played["env best acceptance"] == pytest.approx(np.mean(best))


def test_the_network_bandit_refuses_to_pay_the_step_reward_on_a_domain_that_pays_items(tmp_path, capsys):
    import gymnasium as gym
    import pandas as pd

    from benchmarks.network_bandit import main
    from sb3_pgra import NGramRecommenderEnv
    from sb3_pgra.envs import build_click_model

    log = pd.DataFrame({"session": np.repeat(np.arange(4), 2), "item": list("abbaabba"), "t": [0, 1] * 4})
    model = build_click_model(log, order_col="t", n=2, min_clicks=0)
    gym.register("sb3_pgra_tests/TwoItemsPaid-v0", entry_point=lambda: NGramRecommenderEnv(model, reward="item"))
    with pytest.raises(SystemExit):
        main(["--envs", "sb3_pgra_tests/TwoItemsPaid-v0", "--payment", "reward", "--output", str(tmp_path / "out")])
    assert "sb3_pgra_tests/TwoItemsPaid-v0 pays reward='item'. Use --payment sampled there" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_learned_tables_are_named_by_their_run_folder_and_by_its_path_where_two_share_a_name(tmp_path):
    import json

    from benchmarks.carry_over import run_tables

    runs = [tmp_path / "free" / "runs" / "env__a2c-pgra__seed0", tmp_path / "features" / "runs" / "env__a2c-pgra__seed0"]
    runs.append(tmp_path / "free" / "runs" / "env__a2c-pgra__seed1")
    for i, run in enumerate(runs):
        run.mkdir(parents=True)
        (run / "result.json").write_text(json.dumps({"env": "env"}))
        np.save(run / "table.npy", np.full((2, 1), float(i)))
    names = [name for _, name, _ in run_tables(runs)]
    assert names == [str(runs[0]), str(runs[1]), "env__a2c-pgra__seed1"]
    assert [float(table[0, 0]) for _, _, table in run_tables(runs)] == [0.0, 1.0, 2.0]


def test_a_dagger_warm_start_is_labelled_by_the_logs_mode_and_evaluated_before_rl(tmp_path):
    overrides = {"behaviour_cloning": 200, "behaviour_cloning_dagger_rounds": 2, "behaviour_cloning_dagger_steps": 16}
    overrides.update(behaviour_cloning_critic_warmup=24, behaviour_cloning_during_rl=3)
    config = resolve("tutorials-choice-norepeat-sigma0-followed", "a2c", overrides)
    _, callbacks = build_model(config, seed=0, tensorboard_dir=tmp_path)
    (cloning,) = callbacks
    assert isinstance(cloning, BehaviourCloningCallback) and cloning.expert == "most_likely_next_item"
    assert (cloning.dagger_rounds, cloning.dagger_steps) == (2, 16)
    assert (cloning.critic_warmup_steps, cloning.cloning_during_rl) == (24, 3)
    result = run_one(config, seed=0, total_steps=40, eval_freq=40, eval_episodes=2, out_dir=tmp_path)
    curve = pd.read_csv(next(tmp_path.glob("runs/*/eval.csv")))
    assert list(curve["timesteps"]) == [0, 40]  # the warm start's own return first
    assert result["behaviour_cloning"]["dagger_env_steps"] == 2 * 16
    with pytest.raises(ValueError, match="Unknown setting 'behaviour_cloning_dagger'"):
        resolve("tutorials", "a2c", {"behaviour_cloning_dagger": 1})


@pytest.mark.parametrize("algorithm", ["a2c", "a2c-pgra"])
def test_a_sampled_evaluation_adds_its_column_and_leaves_training_as_it_was(algorithm, tmp_path):
    curves = {}
    for sampled in (False, True):
        overrides = {"eval_sampled": sampled, "pgra.logged_transitions": 2000}
        config = resolve("tutorials-choice-norepeat-sigma0-followed", algorithm, overrides)
        run_one(config, seed=0, total_steps=160, eval_freq=80, eval_episodes=12, out_dir=tmp_path / str(sampled))
        curves[sampled] = pd.read_csv(next((tmp_path / str(sampled)).glob("runs/*/eval.csv")))
    assert "mean_return_sampled" not in curves[False] and curves[True]["mean_return_sampled"].notna().all()
    pd.testing.assert_series_equal(curves[True]["mean_return"], curves[False]["mean_return"])  # training unchanged
    assert (curves[True]["mean_return_sampled"] != curves[True]["mean_return"]).any()  # samples, not the mode


@pytest.mark.parametrize("algorithm", ["a2c", "a2c-pgra"])
def test_an_evaluation_by_the_overall_mode_adds_its_column_for_pgra_and_leaves_training_as_it_was(algorithm, tmp_path):
    curves, results = {}, {}
    for mode_samples in (0, 64):
        overrides = {"eval_mode_samples": mode_samples, "pgra.logged_transitions": 2000}
        config = resolve("tutorials-choice-norepeat-sigma0-followed", algorithm, overrides)
        out = tmp_path / str(mode_samples)
        results[mode_samples] = run_one(config, seed=0, total_steps=160, eval_freq=80, eval_episodes=12, out_dir=out)
        curves[mode_samples] = pd.read_csv(next(out.glob("runs/*/eval.csv")))
    pd.testing.assert_series_equal(curves[64]["mean_return"], curves[0]["mean_return"])  # training unchanged
    assert "mean_return_mode" not in curves[0]
    if algorithm == "a2c":  # a softmax's deterministic action is its mode already: no column
        assert "mean_return_mode" not in curves[64]
    else:
        assert curves[64]["mean_return_mode"].notna().all() and len(curves[64]) == 2
        assert (curves[64]["mean_return_mode"] != curves[64]["mean_return"]).any()  # the mode, not the mean's row
        write_report(tmp_path / "64", [results[64]])
        table = pd.read_csv(tmp_path / "64" / "results.csv")
        assert table["IQM return, mode"].iloc[0] == pytest.approx(curves[64]["mean_return_mode"].iloc[-1])


def test_a_clone_heads_agreement_is_its_argmax_on_its_targets():
    # 20 one-hot states, each its own target: a full-rank softmax memorises them; a rank-1 bottleneck, at this budget, does not
    states, modes = np.eye(20, dtype=np.float32), np.random.default_rng(0).permutation(20).astype(np.int64)
    full = clone_capacity.head_clone(states, modes, 20, rank=None, distance=False, epochs=300, seed=0)
    assert full["agreement"] == 1.0 and full["loss"] < 0.05
    assert clone_capacity.head_clone(states, modes, 20, rank=1, distance=False, epochs=300, seed=0)["agreement"] < 0.5
    rows = clone_capacity.CloneHead(20, 20, rank=2, distance=True)
    logits = rows(th.as_tensor(states))
    mean, table = th.tanh(rows.mean(rows.body(th.as_tensor(states)))), th.tanh(rows.raw_rows)
    th.testing.assert_close(logits, -(th.cdist(mean, table) ** 2), atol=1e-5, rtol=1e-5)


def test_the_clone_capacity_ladder_fits_every_head_on_the_logs_modal_targets(tmp_path):
    clone_capacity.main(["--logged", "2000", "--epochs", "1", "--dims", "2", "--output", str(tmp_path)])
    records = json.loads((tmp_path / "clone_capacity.json").read_text())
    assert [record["head"] for record in records] == [
        "softmax", "softmax, by hand", "softmax, rank d", "distance to free rows, d",
        "PG-RA: mean regressed onto the fitted table", "PG-RA, rows fitted too: cross-entropy over the table",
    ]  # fmt: skip
    assert [record.get("updates") for record in records] == [0, None, None, None, 0, 0]  # cloned, measured, no RL update
    assert len({record["states"] for record in records}) == 1 and 1000 < records[0]["states"] <= 2000
    assert all(0.0 <= record["agreement"] <= 1.0 and record["loss"] > 0 for record in records)
    assert "| PG-RA: mean regressed onto the fitted table | 2 |" in (tmp_path / "clone_capacity.md").read_text()

import csv

from stable_baselines3 import A2C

from benchmarks.periodic import PeriodicRecorder


class StepRecorder(PeriodicRecorder):
    def record(self) -> dict[str, float]:
        return {"timesteps": float(self.num_timesteps)}


def test_rows_fall_on_a_fixed_grid_from_where_each_learn_starts_and_the_file_holds_them_all(tmp_path):
    model = A2C("MlpPolicy", "CartPole-v1", n_steps=5, seed=0)  # 1 env: 5 steps a rollout
    recorder = StepRecorder(every=12, csv_path=tmp_path / "rows.csv", at_start=True)
    model.learn(40, callback=recorder)
    assert [row["timesteps"] for row in recorder.rows] == [0, 12, 24, 36]
    model.learn(20, callback=recorder, reset_num_timesteps=False)  # goes on from step 40: its grid starts there
    assert [row["timesteps"] for row in recorder.rows] == [0, 12, 24, 36, 40, 52]
    with (tmp_path / "rows.csv").open() as handle:
        assert [float(row["timesteps"]) for row in csv.DictReader(handle)] == [0, 12, 24, 36, 40, 52]


def test_without_at_start_the_first_row_comes_after_every_steps(tmp_path):
    recorder = StepRecorder(every=12, csv_path=tmp_path / "rows.csv")
    A2C("MlpPolicy", "CartPole-v1", n_steps=5, seed=0).learn(30, callback=recorder)
    assert [row["timesteps"] for row in recorder.rows] == [12, 24]
    assert recorder.add_row()["timesteps"] == 30  # an extra row on demand, as the run's final evaluation
    assert len((tmp_path / "rows.csv").read_text().splitlines()) == 4  # the header and three rows

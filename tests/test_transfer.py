import gymnasium as gym
import numpy as np
import pandas as pd
import pytest

from sb3_pgra.envs import neighbour_transfer
from sb3_pgra.envs.click_model import build_click_model


class FixedResponse:
    """The same acceptance of every item in every context."""

    def __init__(self, values):
        self.values = np.asarray(values, dtype=float)

    def acceptance(self, ngram, row, item):
        return float(self.values[item])

    def acceptance_table(self, ngram, rows):
        return np.tile(self.values, (len(rows), 1))


def small_model():
    log = pd.DataFrame({"session": [0, 0, 1, 1, 2, 2], "item": list("abcdab"), "t": [0, 1] * 3})
    features = {"a": [0.0], "b": [1.0], "c": [10.0], "d": [11.0]}
    return build_click_model(log, order_col="t", n=2, min_clicks=0, features=features)


def test_carry_over_by_hand():
    model = small_model()
    # Nearest rows (k = 1): a <-> b, c <-> d. Best item a (0.9), its neighbour b (0.6), random 0.45.
    transfer = neighbour_transfer(model, response=FixedResponse([0.9, 0.6, 0.1, 0.2]), k=1, n_contexts=50)
    assert (transfer.best, transfer.neighbours, transfer.random) == pytest.approx((0.9, 0.6, 0.45))
    assert transfer.carry_over == pytest.approx(1 / 3) and transfer.value == "acceptance"
    # Another table reverses the neighbourhoods: a's nearest row is now c (0.1), below random
    table = np.array([[0.0], [5.0], [0.5], [9.0]])
    flipped = neighbour_transfer(model, table=table, response=FixedResponse([0.9, 0.6, 0.1, 0.2]), k=1)
    assert flipped.carry_over == pytest.approx((0.1 - 0.45) / (0.9 - 0.45))
    assert "carry-over -0.78" in str(flipped)


def test_next_click_mass_by_hand():
    # n = 2: contexts start (a twice, c once next), a (b always), c (d always), b and d (the end).
    model = small_model()
    transfer = neighbour_transfer(model, k=1, n_contexts=4000, seed=1)
    # Drawn clicks: half are first clicks (context start: best a 2/3, its neighbour b 0, mean 1/4),
    # half second clicks after a (2/3: best b 1, neighbour a 0, mean 1/4) or c (1/3: best d, neighbour c 0).
    assert transfer.best == pytest.approx(0.5 * 2 / 3 + 0.5 * 1.0, abs=0.02)
    assert transfer.neighbours == 0.0 and transfer.random == pytest.approx(0.25)
    assert transfer.value == "next-click mass"


def test_the_choice_model_carries_value_over_and_the_boost_does_not():
    boost = gym.make("sb3_pgra/Tutorials-v0").unwrapped
    smooth = gym.make("sb3_pgra/TutorialsChoice-v0").unwrapped
    specific = gym.make("sb3_pgra/TutorialsChoice-v0", item_bias_std=8.0).unwrapped
    envs = (boost, smooth, specific)
    carry = [neighbour_transfer(env.model, response=env.response, n_contexts=300).carry_over for env in envs]
    assert carry[0] < 0.1 and carry[1] > 0.7 and 0.1 < carry[2] < carry[1] - 0.3


def test_a_table_of_the_wrong_size_is_refused():
    with pytest.raises(ValueError, match="The table has 3 rows but the log has 4 items"):
        neighbour_transfer(small_model(), table=np.zeros((3, 2)))

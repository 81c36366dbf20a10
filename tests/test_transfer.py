import gymnasium as gym
import numpy as np
import pandas as pd
import pytest

from sb3_pgra import NGramRecommenderEnv
from sb3_pgra.envs import neighbour_transfer, transfer
from sb3_pgra.envs.click_model import build_click_model
from sb3_pgra.envs.planning import planned_action_values
from sb3_pgra.envs.responses import BoostResponse
from sb3_pgra.envs.transfer import context_values, table_carry_over


class FixedResponse:
    """The same acceptance of every item in every context."""

    def __init__(self, values):
        self.values = np.asarray(values, dtype=float)

    def acceptance(self, ngram, row, item):
        return float(self.values[item])

    def acceptance_table(self, ngram, rows):
        return np.tile(self.values, (len(rows), 1))


def small_model(rewards=None):
    log = pd.DataFrame({"session": [0, 0, 1, 1, 2, 2], "item": list("abcdab"), "t": [0, 1] * 3})
    features = {"a": [0.0], "b": [1.0], "c": [10.0], "d": [11.0]}
    return build_click_model(log, order_col="t", n=2, min_clicks=0, features=features, rewards=rewards)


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


def test_expected_reward_by_hand():
    # Acceptance × reward: a 0.9·0, b 0.6·10, c 0.1·0, d 0.2·5 = (0, 6, 0, 1). Best b, its neighbour a (0), random 7/4.
    model = small_model(rewards={"b": 10.0, "d": 5.0})
    transfer = neighbour_transfer(model, response=FixedResponse([0.9, 0.6, 0.1, 0.2]), k=1, value="reward")
    assert (transfer.best, transfer.neighbours, transfer.random) == pytest.approx((6.0, 0.0, 1.75))
    assert transfer.carry_over == pytest.approx(-1.75 / 4.25) and transfer.value == "acceptance × reward"
    # Acceptance alone carries over (b's neighbour a is the most accepted item): the reward is what does not
    assert neighbour_transfer(model, response=FixedResponse([0.9, 0.6, 0.1, 0.2]), k=1).carry_over > 0


def test_long_run_value_by_hand():
    # n = 2, γ = 0.5, only b rewarded (10), the boost p = min(1, 0.1 + 3·P(r|c)). After b or d the session
    # ends unless a recommendation is followed (p = 0.1): V(b) = V(d) = 0.1·(10 + 0.5·V(b)) = 1/0.95 (recommend b).
    # In a the user clicks b anyway: V(a) = 10 + 0.5·V(b) = 10.526; in c, d anyway: V(c) = 0.1·10.526 + 0.9·0.526 = 1.526.
    # Q* at the start (a 2/3, c 1/3 under the log): a 0.5·V(a) = 5.263 (p = 1), b 0.1·10.526 + 0.9·B with
    # B = (2/3)·5.263 + (1/3)·0.763 = 3.763: 4.439; c 0.763 (p = 1); d 0.1·0.526 + 0.9·B = 3.439.
    model = small_model(rewards={"b": 10.0})
    response = BoostResponse(3.0, 0.1)
    env = NGramRecommenderEnv(model, response=response)
    q = planned_action_values(env, [[model.ngram.end], [0], [2]], gamma=0.5)
    assert q[0] == pytest.approx([5.263158, 4.439474, 0.763158, 3.439474], abs=1e-6)
    assert q[1] == pytest.approx([10.0, 10.526316, 9.55, 9.526316], abs=1e-6)  # in a
    assert q[2] == pytest.approx([1.0, 1.526316, 0.55, 0.526316], abs=1e-6)  # in c
    # Clicks drawn from the log see the start 1/2, a 1/3, c 1/6 of the time; k = 1 pairs a-b and c-d.
    transfer = neighbour_transfer(model, response=response, k=1, n_contexts=4000, seed=1, value="return", gamma=0.5)
    assert transfer.best == pytest.approx(5.263158 / 2 + 10.526316 / 3 + 1.526316 / 6, abs=0.05)
    assert transfer.neighbours == pytest.approx(4.439474 / 2 + 10.0 / 3 + 1.0 / 6, abs=0.05)
    assert transfer.random == pytest.approx(3.476316 / 2 + 9.900658 / 3 + 0.900658 / 6, abs=0.05)
    assert transfer.value == "Q* (γ 0.5)"


def test_long_run_value_of_followed_recommendations_by_hand():
    # The log and boost above, 1 per followed recommendation (reward="followed"), γ = 0.5. After b or d the
    # session ends unless one is followed (p = 0.1): V(b) = V(d) = 0.1·(1 + 0.5·M), M = max V. In a,
    # recommending b is followed (p = 1): V(a) = 1 + 0.5·V(b), likewise V(c). So V(a) = 1.05 / 0.975 = 1.076923 = M
    # and V(b) = 0.153846. At the start a and c are followed (p = 1): 1 + 0.5·V(a) = 1.538462; b and d at p = 0.1:
    # 0.1·(1 + 0.5·V(b)) + 0.9·0.5·(2/3·V(a) + 1/3·V(c)) = 0.592308.
    model = small_model(rewards={"b": 10.0})  # the item rewards go unpaid
    response = BoostResponse(3.0, 0.1)
    env = NGramRecommenderEnv(model, response=response, reward="followed")
    q = planned_action_values(env, [[model.ngram.end], [0], [1]], gamma=0.5)
    assert q[0] == pytest.approx([1.538462, 0.592308, 1.538462, 0.592308], abs=1e-6)
    # In a: b 1.076923; a or c at p = 0.1: 0.1·(1 + 0.5·V(a)) + 0.9·0.5·V(b) = 0.223077; d: 0.1·(1 + 0.5·V(d)) + 0.069231
    assert q[1] == pytest.approx([0.223077, 1.076923, 0.223077, 0.176923], abs=1e-6)
    assert q[2] == pytest.approx([0.153846, 0.107692, 0.153846, 0.107692], abs=1e-6)  # in b: 0.1·(1 + 0.5·V(r))
    # What a followed recommendation pays is its chance: the reward value is acceptance itself
    fixed = FixedResponse([0.9, 0.6, 0.1, 0.2])
    paid = neighbour_transfer(model, response=fixed, k=1, value="reward", reward="followed")
    chance = neighbour_transfer(model, response=fixed, k=1)
    assert (paid.best, paid.neighbours, paid.random) == pytest.approx((chance.best, chance.neighbours, chance.random))
    with pytest.raises(ValueError, match=r"reward must be one of \('item', 'followed'\), got 'clicks'"):
        neighbour_transfer(model, response=fixed, reward="clicks")


def test_value_choices_are_checked():
    with pytest.raises(ValueError, match=r"value must be one of \('chance', 'reward', 'return'\), got 'q'"):
        neighbour_transfer(small_model(), value="q")
    with pytest.raises(ValueError, match=r'value="return" plans under the user.s response.*pass response='):
        neighbour_transfer(small_model(), value="return")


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


def test_a_table_of_the_wrong_size_is_refused(monkeypatch):
    with pytest.raises(ValueError, match="The table has 3 rows but the log has 4 items"):
        neighbour_transfer(small_model(), table=np.zeros((3, 2)))
    values = context_values(small_model(), FixedResponse([0.9, 0.6, 0.1, 0.2]))
    with pytest.raises(ValueError, match="The table has 3 rows but the log has 4 items"):
        table_carry_over(values, np.zeros((3, 2)))

    def no_planning(*args, **kwargs):
        raise AssertionError("planned before the table was checked")

    monkeypatch.setattr(transfer, "planned_action_values", no_planning)
    with pytest.raises(ValueError, match="The table has 3 rows"):  # before the plan, which takes a minute at 1,500 items
        neighbour_transfer(small_model(), table=np.zeros((3, 2)), response=BoostResponse(3.0, 0.1), value="return")


def test_values_computed_once_serve_every_table():
    model, response = small_model(rewards={"b": 10.0}), BoostResponse(3.0, 0.1)
    values = context_values(model, response, n_contexts=4000, seed=1, value="return", gamma=0.5)
    assert values.values.shape == (4000, 4) and values.name == "Q* (γ 0.5)"
    tables = (model.features, np.array([[0.0], [5.0], [0.5], [9.0]]))  # a-b, c-d; then a-c, b-c
    carry = [table_carry_over(values, table, k=1) for table in tables]
    for table, each in zip(tables, carry):
        assert each == neighbour_transfer(model, table, response, k=1, n_contexts=4000, seed=1, value="return", gamma=0.5)
    assert carry[0].carry_over != carry[1].carry_over

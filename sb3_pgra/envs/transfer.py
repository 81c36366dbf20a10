"""
Will PG-RA help on my log? How much of the value of recommending the best item in a context carries
over to the items nearest it in a table (the item features, or a learned table). PG-RA's policy
gradient moves the embedding it recommends through, so what it learns about one item reaches the
items whose rows lie near it: that pays only where those items are nearly as good.

"Good" has three readings, from what the user does to what the learner is paid: the chance that
the item is clicked (``value="chance"``), that chance times the item's reward (``"reward"``), and
the long-run value of recommending it, ``Q*`` under the known user model (``"return"``). Where
only a few items carry a reward, an item's neighbours can be clicked as readily and still be
worth nothing: read the last two before expecting a gain.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sb3_pgra.diagnostics import as_array, nearest_rows
from sb3_pgra.envs.click_model import ClickModel
from sb3_pgra.envs.planning import planned_action_values
from sb3_pgra.envs.recommender import NGramRecommenderEnv
from sb3_pgra.envs.responses import ResponseModel, context_rows, logged_contexts, next_item_probabilities

VALUES = ("chance", "reward", "return")
# Q* to within this of its fixed point is plenty for a ratio of value differences, and takes half the sweeps of 1e-8.
RETURN_TOLERANCE = 1e-4


@dataclass(frozen=True)
class NeighbourTransfer:
    """
    The result of :func:`neighbour_transfer`, means over the contexts.

    :param best: Value of the best item of each context
    :param neighbours: Value of that item's ``k`` nearest rows
    :param random: Value of a uniformly random item
    :param carry_over: ``(neighbours - random) / (best - random)``: 1 where the nearest rows are as
        good as the best item, 0 where they are no better than random items
    :param value: What was measured: ``"next-click mass"`` (the log's P̂(item | context)),
        ``"acceptance"`` (the response model's chance to follow a recommendation), either
        ``"... × reward"``, or ``"Q* (γ ...)"`` (the long-run value under the known user model)
    :param k: Neighbours per item
    :param contexts: Contexts measured
    """

    best: float
    neighbours: float
    random: float
    carry_over: float
    value: str
    k: int
    contexts: int

    def __str__(self) -> str:
        return (
            f"{self.value}: best item {self.best:.3f}, its {self.k} nearest rows {self.neighbours:.3f}, a random item "
            f"{self.random:.3f}; carry-over {self.carry_over:.2f} ({self.contexts} contexts)"
        )


@dataclass(frozen=True)
class ContextValues:
    """
    The value of recommending every item in contexts drawn from the log (:func:`context_values`),
    which :func:`table_carry_over` reads over any number of tables.

    :param values: ``(contexts, K)`` the value of every item in every context
    :param name: What the values are (:class:`NeighbourTransfer`'s ``value``)
    """

    values: np.ndarray
    name: str


def context_values(
    model: ClickModel,
    response: ResponseModel | None = None,
    n_contexts: int = 1000,
    seed: int = 0,
    value: str = "chance",
    gamma: float = NGramRecommenderEnv.gamma,
    reward: str = "item",
) -> ContextValues:
    """
    The values :func:`neighbour_transfer` compares, in contexts drawn as the log's clicks see them;
    computed once, they serve every table of the same model (``value="return"`` plans, seconds to a
    minute on the 1,500-item domains).

    :param model: The click model
    :param response: The user's response to recommendations; ``None``: the log's next-click mass
    :param n_contexts: Contexts drawn from the log
    :param seed: Seeds the contexts
    :param value: ``"chance"``, ``"reward"`` or ``"return"`` (:func:`neighbour_transfer`)
    :param gamma: Discount of ``value="return"``
    :param reward: What a step pays (:class:`~sb3_pgra.envs.recommender.NGramRecommenderEnv`'s
        ``reward``): the clicked item's reward, or 1 for a followed recommendation
    """
    if value not in VALUES:
        raise ValueError(f"value must be one of {VALUES}, got {value!r}.")
    if value == "return" and response is None:
        raise ValueError(
            'value="return" plans under the user\'s response to recommendations: pass response= (e.g. env.response).'
        )
    # The env is built for its reward rule (and the planner's API), before the contexts are drawn: it checks `reward`.
    recommender = NGramRecommenderEnv(model, response=response, reward=reward)
    contexts = logged_contexts(model, n_contexts, np.random.default_rng(seed))
    if value == "return":
        return ContextValues(planned_action_values(recommender, contexts, gamma, RETURN_TOLERANCE), f"Q* (γ {gamma:g})")
    rows_of_contexts = context_rows(model.ngram, contexts)
    if response is None:
        values, name = next_item_probabilities(model.ngram, rows_of_contexts), "next-click mass"
    else:
        values, name = response.acceptance_table(model.ngram, rows_of_contexts), "acceptance"
    if value == "reward":
        values, name = values * (recommender.click_rewards + recommender.follow_reward), f"{name} × reward"
    return ContextValues(values, name)


def table_carry_over(values: ContextValues, table: np.ndarray, k: int = 10) -> NeighbourTransfer:
    """
    :param values: The items' values in each context (:func:`context_values`)
    :param table: ``(K, d)`` rows whose neighbourhoods are measured
    :param k: Neighbours per item
    :return: How much of the best item's value its ``k`` nearest rows in ``table`` keep, means over the contexts
    """
    n_contexts, n_items = values.values.shape
    rows = checked_rows(table, n_items)
    best = values.values.argmax(axis=1)
    best_value = float(values.values[np.arange(n_contexts), best].mean())
    neighbour_value = float(np.take_along_axis(values.values, nearest_rows(rows, k)[best], axis=1).mean())
    random_value = float(values.values.mean())
    spread = best_value - random_value
    carry_over = (neighbour_value - random_value) / spread if spread > 0 else float("nan")
    return NeighbourTransfer(best_value, neighbour_value, random_value, carry_over, values.name, k, n_contexts)


def neighbour_transfer(
    model: ClickModel,
    table: np.ndarray | None = None,
    response: ResponseModel | None = None,
    k: int = 10,
    n_contexts: int = 1000,
    seed: int = 0,
    value: str = "chance",
    gamma: float = NGramRecommenderEnv.gamma,
    reward: str = "item",
) -> NeighbourTransfer:
    """
    In contexts drawn as the log's clicks see them, compare the best item's value with that of its
    ``k`` nearest rows in ``table`` and of a uniformly random item.

    Without ``response`` the value is the log's next-click mass P̂(item | context): do users click
    items near the one they click most, in the same context? That is all a log of organic clicks
    can say. Under Shani et al.'s boost the chance to follow a recommendation grows with that mass,
    so it answers the question; a user who takes recommendations by their features
    (:class:`~sb3_pgra.envs.responses.ChoiceResponse`) may follow neighbours the log never shows
    clicked, which only logged responses to recommendations (or a simulator's ``response``) reveal.
    With ``response`` the value is its acceptance probability.

    ``value="reward"`` weighs that chance by the item's reward (``model.rewards``; 1 under
    ``reward="followed"``): the expected reward of the next click, as far as the recommended
    item's own click pays. ``value="return"``
    is ``Q*(c, r)``: recommending r, then acting optimally, under ``response`` (needed) and the
    n-gram model (:func:`~sb3_pgra.envs.planning.planned_action_values`; n ≤ 3). It is the value
    the policy gradient climbs, and the carry-over PG-RA's premise is about.

    It is :func:`table_carry_over` of :func:`context_values`: to measure several tables of one
    model, compute the values once and call that per table.

    :param model: The click model (from :func:`~sb3_pgra.envs.click_model.build_click_model`)
    :param table: ``(K, d)`` rows whose neighbourhoods are measured: a learned table
        (``policy.action_representation.action_embeddings()``) or the item features (``None``)
    :param response: Measure acceptance under this response model instead of the next-click mass
    :param k: Neighbours per item
    :param n_contexts: Contexts drawn from the log
    :param seed: Seeds the contexts
    :param value: ``"chance"``, ``"reward"`` or ``"return"`` (above)
    :param gamma: Discount of ``value="return"``
    :param reward: What a step pays (:func:`context_values`)
    """
    rows = checked_rows(model.features if table is None else table, model.ngram.n_items)  # before planning: fail fast
    return table_carry_over(context_values(model, response, n_contexts, seed, value, gamma, reward), rows, k)


def checked_rows(table: np.ndarray, n_items: int) -> np.ndarray:
    """:return: ``table`` as float64 rows, once it is known to hold one row per item"""
    rows = np.asarray(as_array(table), dtype=np.float64)
    if rows.shape[0] != n_items:
        raise ValueError(f"The table has {rows.shape[0]} rows but the log has {n_items} items: one row per item.")
    return rows

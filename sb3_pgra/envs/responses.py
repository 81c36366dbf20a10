"""
How the simulated user of :class:`~sb3_pgra.envs.recommender.NGramRecommenderEnv` responds to a
recommendation: the chance ``p(c, r)`` that recommending item r in context c makes the user click r.
When the user does not follow it, the env draws the next event from the log's n-gram row without r,
whatever the response model.

- :class:`BoostResponse` (Shani et al., 2005; the paper's domains): ``p = min(1, ε + α·P̂(r|c))``.
  Only items the log saw after this very context are followed more often than at the floor ε:
  acceptance is item-specific by construction.
- :class:`ChoiceResponse` (after RecSim's choice models over user-document affinity, Ie et al. 2019,
  and RecSim NG's multinomial logit over user-document distance; RecoGym's per-item bias, Rohde et
  al. 2018): the user takes the recommendation with a logistic chance of the affinity between the
  context's interest and r's features, plus a per-item bias ``μ_r ~ N(0, σ²)``. ``σ = 0`` makes
  acceptance smooth in the features; a large σ makes it item-specific. With ``repeats="log"`` an
  item the user has just clicked gains nothing from being recommended again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Protocol

import numpy as np
from scipy import optimize, sparse
from scipy.special import expit, ndtri

from sb3_pgra.envs.ngrams import NGramModel

if TYPE_CHECKING:
    from sb3_pgra.envs.click_model import ClickModel

RESPONSES = ("boost", "choice")
BIAS_SCOPES = ("item", "context")
REPEATS = ("choice", "log")
RANDOM_FOLLOW_RATE = 0.02  # the boost's floor ε; random recommendations were followed 2.1-2.4% of the time there
LIKELY_FOLLOW_RATE = 0.85  # "the most likely next item at a high rate" (the boost: 0.98); measured: on the
# synthetic domains the rate saturates near 0.9-0.92 as β grows, so 0.9 would leave β ill-determined
CALIBRATION_CONTEXTS = 1000


class ResponseModel(Protocol):
    """The chance that a recommendation is followed, per n-gram row (the env's backed-off context) and item."""

    def acceptance(self, ngram: NGramModel, row: int, item: int) -> float:
        """:return: p(c, r) for the context whose n-gram row is ``row``"""
        ...

    def acceptance_table(self, ngram: NGramModel, rows: np.ndarray) -> np.ndarray:
        """:return: ``(len(rows), K)`` float64, p(c, r) of every item in the contexts of ``rows``"""
        ...


def next_item_probabilities(ngram: NGramModel, rows: np.ndarray) -> np.ndarray:
    """:return: ``(len(rows), K)`` dense P̂(item | row), the end event left out (rows sum to 1 - P̂(end))."""
    rows = np.asarray(rows, dtype=np.int64)
    lengths = ngram.indptr[rows + 1] - ngram.indptr[rows]
    offsets = np.arange(int(lengths.sum())) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    positions = np.repeat(ngram.indptr[rows], lengths) + offsets
    owner = np.repeat(np.arange(len(rows)), lengths)
    tokens = ngram.next_tokens[positions]
    totals = ngram.cum_counts[ngram.indptr[rows + 1] - 1]
    dense = np.zeros((len(rows), ngram.n_items + 1))
    dense[owner, tokens] = ngram.counts[positions] / totals[owner]
    return dense[:, : ngram.n_items]


def _probability(ngram: NGramModel, row: int, item: int) -> float:
    count, _ = ngram.count(row, item)
    return count / ngram.total(row)


@dataclass(frozen=True)
class BoostResponse:
    """
    Shani et al.'s (2005) boosted acceptance: ``p = min(1, ε + α·P̂(r|c))``.

    :param boost: α ≥ 1, the factor on P̂(r|c) of the recommended item (a recommendation never
        makes an item less likely)
    :param floor: ε, the chance to follow a recommendation the log never saw in this context
    """

    boost: float = 3.0
    floor: float = RANDOM_FOLLOW_RATE

    def __post_init__(self) -> None:
        if self.boost < 1.0:
            raise ValueError(
                f"acceptance_boost must be >= 1 (a recommendation never lowers a click's odds), got {self.boost}."
            )
        if not 0.0 <= self.floor <= 1.0:
            raise ValueError(f"acceptance_floor must be in [0, 1], got {self.floor}.")

    def acceptance(self, ngram: NGramModel, row: int, item: int) -> float:
        return min(1.0, self.floor + self.boost * _probability(ngram, row, item))

    def acceptance_table(self, ngram: NGramModel, rows: np.ndarray) -> np.ndarray:
        return np.minimum(1.0, self.floor + self.boost * next_item_probabilities(ngram, rows))


@dataclass(frozen=True, eq=False)  # array fields: compared and hashed by identity
class ChoiceResponse:
    """
    A choice-model user. In context c the user takes recommendation r with chance

        q(c, r) = sigmoid(b - β·‖u_c - φ_r‖² + μ_r),   μ_r ~ N(0, σ²)

    and otherwise clicks as the log says, which may still be r: ``p = q + (1 - q)·P̂(r|c)``. So a
    recommendation never lowers an item's click chance (as the boost's α ≥ 1), an item the log never
    saw here is followed with chance q, and two items with the same features and the same P̂(r|c)
    are followed equally often when σ = 0. ``u_c`` is the context's interest: the mean feature
    vector of its next click under the log, ``Σ_x P̂(x|c)·φ_x / Σ_x P̂(x|c)`` over items x.

    μ is the item's own appeal, RecoGym's per-item bias: one draw per item, shared by all contexts
    (``bias_scope="item"``, the default). With ``bias_scope="context"`` it is drawn anew for every
    (n-gram row, item) pair instead, so nothing about an item's appeal carries over to other
    contexts either, as with the boost. The draws are deterministic in ``bias_seed`` (a hash of the
    item, or of the pair: no table is stored).

    Repeats: the items of the context itself (the n-1 clicks just made) lie close to its interest
    on most logs, so with ``repeats="choice"`` (the default, the v0 domains) the user takes a
    recommendation to click again what they just clicked as readily as any other close item.
    Measured on the synthetic domains at σ = 0 (``benchmarks/RESULTS.md``, "the repeat loop"), 65-70%
    of the planning optimum's return then came from recommending the item just clicked, again
    and again. With ``repeats="log"`` (:attr:`recent_items` set) the user clicks an item of the
    context only as the log says, ``p = P̂(r|c)``: recommending it again changes nothing, as
    recommenders that filter what was just consumed assume. A backed-off n-gram row knows only
    its last tokens, so only those count as the context there.

    Build it with :meth:`calibrate`, which solves for b and β.

    :param interests: ``(n_rows, d)`` u of every n-gram row (zeros for a row that only ends sessions)
    :param features: ``(K, d)`` φ, the item features
    :param intercept: b
    :param slope: β ≥ 0
    :param item_bias_std: σ ≥ 0
    :param bias_seed: Seeds μ
    :param bias_scope: ``"item"`` (μ_r) or ``"context"`` (μ_{c,r})
    :param recent_items: ``(n_rows, n - 1)`` the tokens of every row's context
        (:meth:`~sb3_pgra.envs.ngrams.NGramModel.context_tokens`; ``K`` for none), whose
        recommendation adds nothing (``repeats="log"``); ``None``: no such items
    """

    interests: np.ndarray
    features: np.ndarray
    intercept: float
    slope: float
    item_bias_std: float = 0.0
    bias_seed: int = 0
    bias_scope: str = "item"
    recent_items: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.bias_scope not in BIAS_SCOPES:
            raise ValueError(f"bias_scope must be one of {list(BIAS_SCOPES)}, got {self.bias_scope!r}.")
        if self.recent_items is not None and self.recent_items.shape[0] != self.interests.shape[0]:
            raise ValueError(
                f"recent_items has {self.recent_items.shape[0]} rows but interests {self.interests.shape[0]}: one row per "
                "n-gram row (NGramModel.context_tokens())."
            )

    @property
    def repeats(self) -> str:
        """``"log"`` if an item of the context is clicked only as the log says, else ``"choice"``"""
        return "choice" if self.recent_items is None else "log"

    def _is_recent(self, row: int, item: int) -> bool:
        return self.recent_items is not None and item in self.recent_items[row]

    def recent_mask(self, rows: np.ndarray) -> np.ndarray:
        """:return: ``(len(rows), K)`` bool, True for the items of each row's context when ``repeats="log"``"""
        rows = np.asarray(rows, dtype=np.int64)
        mask = np.zeros((len(rows), len(self.features)), dtype=bool)
        if self.recent_items is not None:
            tokens = self.recent_items[rows]
            owner = np.repeat(np.arange(len(rows)), tokens.shape[1])
            items = tokens.ravel()
            kept = items < len(self.features)  # K: no token there
            mask[owner[kept], items[kept]] = True
        return mask

    @cached_property
    def _shared_biases(self) -> np.ndarray:
        """``(K,)`` μ_r of the item scope, drawn once (every step reads it)."""
        return self.item_bias_std * pair_normals(np.zeros(1, dtype=np.int64), len(self.features), self.bias_seed)[0]

    def item_biases(self, rows: np.ndarray) -> np.ndarray:
        """:return: ``(len(rows), K)`` μ of every item in the contexts of ``rows``"""
        rows = np.asarray(rows, dtype=np.int64)
        if self.item_bias_std == 0:
            return np.zeros((len(rows), len(self.features)))
        if self.bias_scope == "item":
            return np.broadcast_to(self._shared_biases, (len(rows), len(self.features)))
        return self.item_bias_std * pair_normals(rows, len(self.features), self.bias_seed)

    def _item_bias(self, row: int, item: int) -> float:
        if self.item_bias_std == 0:
            return 0.0
        if self.bias_scope == "item":
            return float(self._shared_biases[item])
        return self.item_bias_std * float(pair_normals(np.array([row]), len(self.features), self.bias_seed, item)[0, 0])

    def follow_logits(self, rows: np.ndarray) -> np.ndarray:
        """:return: ``(len(rows), K)`` the logits of q"""
        distances = squared_distances(self.interests[np.asarray(rows, dtype=np.int64)], self.features)
        return self.intercept - self.slope * distances + self.item_biases(rows)

    def follow_probabilities(self, rows: np.ndarray) -> np.ndarray:
        """:return: ``(len(rows), K)`` q, the chance to take each recommendation, whatever the log says (0 for a repeat)"""
        q = expit(self.follow_logits(rows))
        q[self.recent_mask(rows)] = 0.0
        return q

    def acceptance(self, ngram: NGramModel, row: int, item: int) -> float:
        if self._is_recent(row, item):
            return _probability(ngram, row, item)
        difference = self.interests[row] - self.features[item]
        logit = self.intercept - self.slope * float(difference @ difference) + self._item_bias(row, item)
        q = 1.0 / (1.0 + math.exp(-logit)) if logit > -700 else 0.0  # exp overflows below -709
        return q + (1.0 - q) * _probability(ngram, row, item)

    def acceptance_table(self, ngram: NGramModel, rows: np.ndarray) -> np.ndarray:
        q = self.follow_probabilities(rows)
        return q + (1.0 - q) * next_item_probabilities(ngram, rows)

    def feature_share(self, rows: np.ndarray) -> float:
        """:return: Share of the follow logits' variance over (row, item) pairs that the features explain, not μ"""
        explained = float((self.slope**2) * squared_distances(self.interests[rows], self.features).var())
        return explained / max(explained + self.item_bias_std**2, 1e-12)

    @classmethod
    def calibrate(
        cls,
        model: ClickModel,
        item_bias_std: float = 0.0,
        random_rate: float = RANDOM_FOLLOW_RATE,
        likely_rate: float = LIKELY_FOLLOW_RATE,
        seed: int = 0,
        n_contexts: int = CALIBRATION_CONTEXTS,
        bias_scope: str = "item",
        repeats: str = "choice",
    ) -> ChoiceResponse:
        """
        Solve for b and β with σ = 0 so that, over contexts drawn as the log's clicks see them, a
        uniformly random recommendation is followed at ``random_rate`` and the most likely next item
        at ``likely_rate`` on average (each a rate of p, what the env reports as
        ``info["accepted"]``). Then draw ``μ ~ N(0, σ²)`` and solve b again, β kept, so that random
        recommendations are still followed at ``random_rate``. σ is then the dial: the features'
        scale stays, and a growing share of each item's acceptance is its own in that context (the
        most likely next item is followed less often as σ grows, since its μ is as random as any
        item's).

        :param model: The click model (its features are φ)
        :param item_bias_std: σ ≥ 0
        :param random_rate: Mean p of a uniformly random item
        :param likely_rate: Mean p of the most likely next item
        :param seed: Seeds μ (``bias_seed``) and the calibration contexts
        :param n_contexts: Contexts drawn from the log for the two averages
        :param bias_scope: ``"item"`` (μ_r) or ``"context"`` (μ_{c,r})
        :param repeats: ``"choice"``, or ``"log"``: an item of the context is clicked only as the
            log says (see the class). b and β are solved as for ``"choice"``, so the two models
            differ only there
        """
        if repeats not in REPEATS:
            raise ValueError(f"repeats must be one of {list(REPEATS)}, got {repeats!r}.")
        if item_bias_std < 0 or not np.isfinite(item_bias_std):
            raise ValueError(f"item_bias_std (σ) must be a finite number >= 0, got {item_bias_std}.")
        if not 0.0 < random_rate < likely_rate < 1.0:
            raise ValueError(f"Need 0 < random_rate < likely_rate < 1, got {random_rate} and {likely_rate}.")
        ngram = model.ngram
        features = np.asarray(model.features, dtype=np.float64)
        rng = np.random.default_rng([seed, 25])
        interests = context_interests(ngram, features)
        rows = logged_context_rows(model, n_contexts, rng)
        probabilities = next_item_probabilities(ngram, rows)
        likely = probabilities.argmax(axis=1)
        distances = squared_distances(interests[rows], features)

        biases = np.zeros_like(distances)

        def rates(intercept: float, slope: float) -> tuple[float, float]:
            q = expit(intercept - slope * distances + biases)
            p = q + (1.0 - q) * probabilities
            return float(p.mean()), float(p[np.arange(len(rows)), likely].mean())

        floor = rates(-200.0, 0.0)[0]  # the organic clicks alone
        if floor >= random_rate:
            raise ValueError(
                f"Random items are clicked at {floor:.3g} on average without any recommendation, so no choice model "
                f"follows them at random_rate={random_rate}: raise random_rate (a small catalogue) above that."
            )

        def intercept_for(slope: float) -> float:
            return optimize.brentq(lambda b: rates(b, slope)[0] - random_rate, -200.0, 200.0, xtol=1e-10)

        def likely_gap(slope: float) -> float:
            return rates(intercept_for(slope), slope)[1] - likely_rate

        low, high = 0.0, 1.0
        while likely_gap(high) < 0:
            low, high = high, 2.0 * high
            if high > 1e4:
                raise ValueError(
                    f"No choice model follows random items at {random_rate} and the most likely next item at "
                    f"{likely_rate}: the features do not set those items apart. Lower likely_rate, or give the "
                    "items features that describe what follows them."
                )
        slope = optimize.brentq(likely_gap, low, high, xtol=1e-8) if likely_gap(low) < 0 else low
        biases = cls(interests, features, 0.0, slope, float(item_bias_std), seed, bias_scope).item_biases(rows)
        recent = ngram.context_tokens() if repeats == "log" else None
        return cls(interests, features, intercept_for(slope), float(slope), float(item_bias_std), seed, bias_scope, recent)


def pair_normals(rows: np.ndarray, n_items: int, seed: int, item: int | None = None) -> np.ndarray:
    """
    Standard normal draws that depend only on (seed, row, item): splitmix64 of the pair's index,
    turned into a normal by the inverse CDF.

    :param item: Only this item (a ``(len(rows), 1)`` result); ``None``: all ``n_items``
    :return: ``(len(rows), n_items)`` (or ``(len(rows), 1)``) float64
    """
    items = np.arange(n_items, dtype=np.uint64) if item is None else np.array([item], dtype=np.uint64)
    with np.errstate(over="ignore"):  # uint64 arithmetic wraps, as the hash wants
        state = (np.asarray(rows, dtype=np.uint64)[:, None] * np.uint64(n_items) + items[None, :]) + np.uint64(
            (int(seed) * 0x9E3779B97F4A7C15 + 0x632BE59BD9B4E019) % 2**64
        )
        state = (state ^ (state >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        state = (state ^ (state >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        state = state ^ (state >> np.uint64(31))
    uniform = ((state >> np.uint64(11)).astype(np.float64) + 0.5) * 2.0**-53
    return ndtri(uniform)


def squared_distances(points: np.ndarray, features: np.ndarray) -> np.ndarray:
    """:return: ``(len(points), K)`` ‖point - φ_r‖² for every point and item"""
    norms = (points * points).sum(axis=1)[:, None] + (features * features).sum(axis=1)[None, :]
    return np.maximum(norms - 2.0 * points @ features.T, 0.0)


def context_interests(ngram: NGramModel, features: np.ndarray) -> np.ndarray:
    """:return: ``(n_rows, d)`` the mean feature vector of every n-gram row's next click (items only; zeros if none)"""
    n_rows = len(ngram.indptr) - 1
    counts = sparse.csr_matrix((ngram.counts, ngram.next_tokens, ngram.indptr), shape=(n_rows, ngram.n_items + 1))
    items = counts[:, : ngram.n_items]
    mass = np.asarray(items.sum(axis=1)).ravel()
    return np.asarray(items @ features) / np.maximum(mass, 1.0)[:, None]


def logged_contexts(model: ClickModel, n_contexts: int, rng: np.random.Generator) -> list[list[int]]:
    """
    :return: The contexts (the last n-1 tokens, oldest first, padded with the start token) of
        ``n_contexts`` clicks drawn uniformly from the log (with replacement)
    """
    ngram, pad = model.ngram, model.ngram.n - 1
    positions = rng.integers(0, len(model.clicks), n_contexts)
    session_of = np.searchsorted(model.session_starts, positions, side="right") - 1
    offset = positions - model.session_starts[session_of]
    contexts = []
    for position, depth in zip(positions.tolist(), offset.tolist()):
        history = model.clicks[max(position - pad, position - depth) : position].tolist()
        contexts.append([ngram.end] * (pad - len(history)) + history)
    return contexts


def context_rows(ngram: NGramModel, contexts: list[list[int]]) -> np.ndarray:
    """:return: The n-gram row of every context (its longest suffix seen in the log)"""
    return np.asarray([ngram.row(context) for context in contexts], dtype=np.int64)


def logged_context_rows(model: ClickModel, n_contexts: int, rng: np.random.Generator) -> np.ndarray:
    """:return: The n-gram rows of :func:`logged_contexts`"""
    return context_rows(model.ngram, logged_contexts(model, n_contexts, rng))


def make_response(
    model: ClickModel,
    response: str | ResponseModel = "boost",
    *,
    acceptance_boost: float = 3.0,
    acceptance_floor: float = RANDOM_FOLLOW_RATE,
    item_bias_std: float = 0.0,
    seed: int = 0,
    random_rate: float = RANDOM_FOLLOW_RATE,
    likely_rate: float = LIKELY_FOLLOW_RATE,
    bias_scope: str = "item",
    n_contexts: int = CALIBRATION_CONTEXTS,
    repeats: str = "choice",
) -> ResponseModel:
    """
    :param response: ``"boost"`` (:class:`BoostResponse` of ``acceptance_boost`` and
        ``acceptance_floor``), ``"choice"`` (:meth:`ChoiceResponse.calibrate` with
        ``item_bias_std``, ``seed``, ``random_rate``, ``likely_rate``, ``bias_scope``,
        ``n_contexts`` and ``repeats``), or a response model, returned as it is
    """
    if not isinstance(response, str):
        return response
    if response == "boost":
        return BoostResponse(acceptance_boost, acceptance_floor)
    if response == "choice":
        return ChoiceResponse.calibrate(model, item_bias_std, random_rate, likely_rate, seed, n_contexts, bias_scope, repeats)
    raise ValueError(f"Unknown response model {response!r}: use one of {list(RESPONSES)} or a ResponseModel instance.")

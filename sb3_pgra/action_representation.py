"""The action-representation module: the table f̂ (rows, growth, retired actions, the mapping's entry) and the loss with ĝ."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn
from torch.nn import functional as F

from sb3_pgra import row_search, score_matrix
from sb3_pgra.observation_view import ObservationView  # noqa: F401  (unpickles models saved when it lived here)
from sb3_pgra.score_matrix import CachedScoreMatrix
from sb3_pgra.table_spec import (
    validate_action_features,
    validate_embeddings,
    validate_initial_embeddings,
    validate_table_spec,
    validate_temperature,
)
from sb3_pgra.transition_encoder import TransitionEncoder, mlp_layers

if TYPE_CHECKING:
    from sb3_pgra.approximate_index import ApproximateIndex

# Actions per block of rows computed without a graph (the mapping's score matrix is filled a block at a time).
ROW_CHUNK = 2**18


class ActionRepresentation(nn.Module):
    """
    PG-RA's action-representation module (Chandak et al., 2019, Sec. 4.2 and Appendix D).

    - f̂: a learnable table ``W`` of shape ``(n_actions, embedding_dim)``; rows are bounded in
      ``[-1, 1]`` by ``tanh``. An embedding is mapped to the action whose row is the most similar
      (smallest squared Euclidean distance by default, largest dot product as an option).
    - ĝ(s, s'), ``transition_encoder`` (:class:`~sb3_pgra.transition_encoder.TransitionEncoder`):
      the flattened features of ``s`` and ``s'`` (or the parts ``g_inputs`` names) as
      ``[s, s' - s]``, standardised, then an MLP (``g_net_arch``; the paper's single layer by
      default) and ``tanh``.

    Both are trained by minimising ``-log P̂(a | s, s')`` with ``P̂`` a softmax over the
    similarities between ĝ(s, s') and every row divided by a temperature τ (the paper fixes τ = 1;
    here it is learned by default, see ``temperature``).

    :param observation_space: Observation space of the environment (raw, before any normalisation)
    :param n_actions: Number of discrete actions |A|
    :param embedding_dim: Dimension d of the embedding space
    :param metric: ``"euclidean"`` (squared Euclidean distance, the paper's best) or ``"dot"``
    :param g_net_arch: Hidden layer sizes of ĝ before its output layer (empty: one layer)
    :param g_inputs: The parts of the observation ĝ reads: keys of a Dict space, or column indices
        into the flattened observation; ``None`` (the default): all of it. Leave out a part that is
        a function of the action alone (a recommender's echo of the recommended id): ĝ would read
        the action off it and the table learn nothing (:func:`~sb3_pgra.diagnostics.action_echo`)
    :param initial_embeddings: Optional a-priori table, shape ``(n_actions, embedding_dim)``,
        entries in ``[-1, 1]``; otherwise ``tanh`` of uniform ``[-1, 1]`` draws (torch's global RNG)
    :param action_features: Optional per-action features, shape ``(n_actions, k)`` (a catalogue
        item's metadata, a Maze action's actuator bits): the rows are then computed by a small
        network, ``tanh(h(features))``, instead of being one free parameter each, so an action never
        taken (a new item) still gets a meaningful row. An int ``k``: zero features of that width,
        a placeholder to load saved weights into. ``None`` (the default): the free table
    :param feature_net_arch: Hidden layer sizes of h (with ``action_features``)
    :param temperature: τ of the softmax: ``"learned"`` (the default): ``log τ`` is a parameter
        trained with ĝ, starting at τ = 1; or a fixed positive number (the paper's 1.0). Inside the
        ``[-1, 1]^d`` box distances are bounded, so a fixed τ = 1 can only sharpen the softmax by
        pushing rows onto the box's edge (tanh saturation); a learned τ sharpens it instead.
        Measured on the Maze (``benchmarks/RESULTS.md``, the Maze sections' runs "with the learned
        temperature"): no saturated rows, table R² 0.77-0.89 → 0.86-0.94, and more seeds solved by
        DDPG (2^8, 2^12), A2C (2^8, 2^16) and PPO (2^12)
    """

    # Buffers registered in __init__ (nn.Module's __getattr__ would type them as Tensor | Module).
    fitted: th.Tensor
    retired: th.Tensor
    action_features: th.Tensor | None

    def __init__(
        self,
        observation_space: spaces.Space,
        n_actions: int,
        embedding_dim: int,
        metric: str = "euclidean",
        g_net_arch: Sequence[int] = (),
        initial_embeddings: np.ndarray | None = None,
        temperature: float | str = "learned",
        action_features: np.ndarray | int | None = None,
        feature_net_arch: Sequence[int] = (64,),
        g_inputs: Sequence[str] | Sequence[int] | None = None,
    ):
        super().__init__()
        validate_table_spec(n_actions, embedding_dim, metric)
        if action_features is not None and initial_embeddings is not None:
            raise ValueError(
                "Pass initial_embeddings (a free table's start) or action_features (rows from features), not both."
            )
        self.temperature = validate_temperature(temperature)
        self.observation_space = observation_space
        self.n_actions = int(n_actions)
        self.embedding_dim = int(embedding_dim)
        self.metric = metric
        self.g_net_arch = tuple(int(width) for width in g_net_arch)

        self.random_table = initial_embeddings is None
        self.feature_net_arch = tuple(int(width) for width in feature_net_arch)
        features = None if action_features is None else validate_action_features(action_features, self.n_actions)
        self.register_buffer("action_features", features)
        if self.action_features is not None:  # rows = tanh(h(features)): no free table
            self.raw_embeddings = None
            self.row_encoder: nn.Sequential | None = nn.Sequential(
                *mlp_layers(self.action_features.shape[1], self.feature_net_arch, self.embedding_dim)
            )
        else:
            if initial_embeddings is None:
                raw = th.empty(self.n_actions, self.embedding_dim).uniform_(-1.0, 1.0)
            else:
                raw = raw_rows(validate_initial_embeddings(initial_embeddings, self.n_actions, self.embedding_dim))
            self.raw_embeddings = nn.Parameter(raw)
            self.row_encoder = None

        # A tuple of keys or of indices (checked by observation_columns below).
        self.g_inputs = None if g_inputs is None else cast("tuple[str, ...] | tuple[int, ...]", tuple(g_inputs))
        # Saved with the weights: a loaded, already fitted module skips the random initial phase.
        self.register_buffer("fitted", th.tensor(False))
        # Per action, True: never mapped to (retire_actions); saved with the weights.
        self.register_buffer("retired", th.zeros(self.n_actions, dtype=th.bool))
        self.transition_encoder = TransitionEncoder(observation_space, self.embedding_dim, self.g_net_arch, self.g_inputs)
        # Only a learned τ is state (saved with the weights); a fixed one is a setting.
        if self.temperature == "learned":
            self.log_temperature = nn.Parameter(th.zeros(()))

        self._score_cache = CachedScoreMatrix()  # the mapping's, not pickled
        # One chunk's scores (and masked flags) by dtype, kept between calls: a fresh 16 MiB tensor
        # per chunk cost more than the matmul that fills it (page faults; RESULTS-archive.md, "The mapping's scratch buffer").
        self._scratch: dict[th.dtype, th.Tensor] = {}
        self._retired_key: tuple[int, int] | None = None  # what _any_retired last looked at
        self._retired_any = False
        # Set by the policy that takes this module (sb3_pgra.policies.attach_action_representation).
        self.held_by_policy = False

    @th.no_grad()
    def redraw(self) -> None:
        """
        Draw the random parts again from torch's global RNG: the table (unless it was given as
        ``initial_embeddings``) and ĝ's layers, as the constructor does. A policy calls this when it
        takes an unfitted module, so that the model's ``seed`` (applied after the wrapper was
        built) fixes them.
        """
        if self.raw_embeddings is not None and getattr(self, "random_table", True):  # pickled before it existed: drawn
            self.raw_embeddings.uniform_(-1.0, 1.0)
        for layer in [*self.transition_encoder, *(self.row_encoder or ())]:
            if isinstance(layer, nn.Linear):
                layer.reset_parameters()
        self.invalidate_cache()

    @property
    def device(self) -> th.device:
        """The device the module's tensors live on."""
        return self.fitted.device

    def table_parameters(self) -> list[nn.Parameter]:
        """:return: What the rows are made of: the free table ``W``, or the feature network h's weights."""
        return (
            [self.raw_embeddings] if self.raw_embeddings is not None else list(cast(nn.Module, self.row_encoder).parameters())
        )

    @th.no_grad()
    def add_actions(self, n_new: int, rows: np.ndarray | None = None, features: np.ndarray | None = None) -> th.Tensor:
        """
        Append ``n_new`` actions to the table (a catalogue that gained items, an agent that gained
        actuators); the existing rows, ĝ and τ are untouched. The table stays the same
        ``nn.Parameter``, so optimisers that hold it keep it; their per-row state must grow with
        it (:func:`~sb3_pgra.trainer.grow_optimizer_state`). Fit the new rows on transitions that
        take them: :meth:`~sb3_pgra.ActionRepresentationCallback.add_actions` does all of this.

        :param n_new: How many actions to add, at least 1; they get the ids ``n_actions, ...``.
            Call it with no autograd graph of the table alive (between updates): a graph built on
            the smaller table cannot back-propagate into the grown one
        :param rows: Optional a-priori rows, shape ``(n_new, embedding_dim)``, entries in
            ``[-1, 1]``; otherwise drawn as the constructor draws them (torch's global RNG)
        :param features: With ``action_features``: the new actions' features, ``(n_new, k)``
            (required; their rows are h of them, at once meaningful)
        :return: The new actions' ids
        """
        if int(n_new) < 1:
            raise ValueError(f"n_new must be at least 1, got {n_new}.")
        first = self.n_actions
        if self.action_features is not None:  # rows from features: the new actions' features are their rows
            if features is None or rows is not None:
                raise ValueError("Rows come from action_features here: pass the new actions' features, not rows.")
            added = validate_action_features(features, int(n_new), self.action_features.shape[1]).to(self.device)
            self.action_features = th.cat([self.action_features, added])
        else:
            if features is not None:
                raise ValueError("This table has one free row per action, no action_features: pass rows or nothing.")
            if rows is None:
                raw = th.empty(int(n_new), self.embedding_dim).uniform_(-1.0, 1.0)
            else:
                raw = raw_rows(validate_initial_embeddings(rows, int(n_new), self.embedding_dim))
            param = cast(nn.Parameter, self.raw_embeddings)
            param.data = th.cat([param.data, raw.to(param.device)])
        self.retired = th.cat([self.retired, self.retired.new_zeros(int(n_new))])
        self._retired_key = None  # a new tensor: its address may be a freed one's
        self.n_actions = first + int(n_new)
        self.invalidate_cache()
        return th.arange(first, self.n_actions)

    @th.no_grad()
    def retire_actions(self, action_ids: Sequence[int] | np.ndarray | th.Tensor) -> None:
        """
        Never map to these actions again (items gone from a catalogue), in every state, on top of
        any ``action_masks``: in every wrapper that maps through this module and in
        ``predict_discrete``. Their rows stay, so :meth:`restore_actions` brings them back where
        they were. Saved with the weights.

        :param action_ids: Table rows (``0..n_actions-1``, whatever the env's ``start``)
        """
        self._set_retired(action_ids, True)

    @th.no_grad()
    def restore_actions(self, action_ids: Sequence[int] | np.ndarray | th.Tensor) -> None:
        """:param action_ids: Retired actions to map to again."""
        self._set_retired(action_ids, False)

    def _set_retired(self, action_ids: Sequence[int] | np.ndarray | th.Tensor, value: bool) -> None:
        ids = th.as_tensor(np.asarray(action_ids, dtype=np.int64).reshape(-1))
        if len(ids) and (int(ids.min()) < 0 or int(ids.max()) >= self.n_actions):
            raise ValueError(f"Action ids must be table rows 0..{self.n_actions - 1}, got {int(ids.min())}..{int(ids.max())}.")
        retired = self.retired.clone()
        retired[ids.to(retired.device)] = value
        if bool(retired.all()):
            raise ValueError("Retiring these actions would leave none to map to: keep at least one action available.")
        self.retired.copy_(retired)

    def _any_retired(self) -> bool:
        # Every mapping asks; any() over 10^6 flags costs 0.6 ms, so it is kept until the flags change.
        key = (self.retired.data_ptr(), self.retired._version)
        if getattr(self, "_retired_key", None) != key:
            self._retired_key, self._retired_any = key, bool(self.retired.any())
        return self._retired_any

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
        # Models saved before actions could be retired: none is.
        state_dict.setdefault(prefix + "retired", th.zeros(self.n_actions, dtype=th.bool))
        for name in ("input_mean", "input_std"):  # saved when ĝ's standardisation was the table's
            if prefix + name in state_dict:
                state_dict.setdefault(f"{prefix}transition_encoder.{name}", state_dict.pop(prefix + name))
        super()._load_from_state_dict(state_dict, prefix, *args)

    # --- pickling ----------------------------------------------------------------------------
    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        if self.__dict__.get("_scratch") is None:  # pickled before it existed, or as one tensor
            self._scratch = {}
        if "row_encoder" not in self._modules:  # a plain None would shadow a pickled submodule
            self.__dict__.setdefault("row_encoder", None)
        self.__dict__.setdefault("feature_net_arch", (64,))
        self.__dict__.setdefault("g_inputs", None)
        self.__dict__.pop("observation_view", None)  # ĝ's now
        if not isinstance(self.transition_encoder, TransitionEncoder):  # pickled when ĝ was a plain Sequential
            self._upgrade_transition_encoder()
        self._score_cache = CachedScoreMatrix()
        for old in ("_cache_version", "_cached_matrix"):  # the cache's fields, pickled before it had its own class
            self.__dict__.pop(old, None)
        self._buffers.setdefault("action_features", None)
        self._buffers.setdefault("retired", th.zeros(self.n_actions, dtype=th.bool))
        self.__dict__.pop("_owner_ref", None)  # pickled when a weak reference named the owning policy
        self.__dict__.pop("owned_since", None)
        self.__dict__.setdefault("held_by_policy", False)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        # A copy is no policy's until one takes it; the cache is rebuilt on first use.
        state.update(held_by_policy=False, _scratch={}, _retired_key=None)
        state.pop("_score_cache")
        return state

    def _upgrade_transition_encoder(self) -> None:
        layers = self._modules.pop("transition_encoder")
        assert isinstance(layers, nn.Sequential)
        mean, std = self._buffers.pop("input_mean"), self._buffers.pop("input_std")
        assert mean is not None and std is not None  # registered with ĝ's layers
        self.transition_encoder = TransitionEncoder.from_layers(layers, self.observation_space, self.g_inputs, mean, std)

    # --- f̂ -----------------------------------------------------------------------------------
    def action_embeddings(self) -> th.Tensor:
        """
        :return: The rows, ``tanh(W)`` or ``tanh(h(features))``, shape ``(n_actions, embedding_dim)``,
            differentiable where autograd is on (without it, h runs over the features in chunks)
        """
        if self.row_encoder is None:
            return th.tanh(cast(nn.Parameter, self.raw_embeddings))
        if th.is_grad_enabled():
            return self.row_encoder(self.action_features)
        return th.cat(list(self.row_blocks()))

    def row_blocks(self) -> Iterator[th.Tensor]:
        """:return: The rows, :meth:`action_embeddings`, ``ROW_CHUNK`` actions at a time, without a graph."""
        for begin in range(0, self.n_actions, ROW_CHUNK):
            block = slice(begin, begin + ROW_CHUNK)
            with th.no_grad():  # not held across the yield: the caller's own grad mode stays its own
                if self.row_encoder is None:
                    rows = th.tanh(cast(nn.Parameter, self.raw_embeddings)[block])
                else:  # h's activations for every action at once: (|A|, width) floats, 4.3 GB at 2^24 and width 64
                    rows = self.row_encoder(cast(th.Tensor, self.action_features)[block])
            yield rows

    def rows(self, action_ids: th.Tensor) -> th.Tensor:
        """:return: The rows of these actions, differentiable; a sparse gradient for the free table."""
        if self.row_encoder is not None:
            return self.row_encoder(cast(th.Tensor, self.action_features)[action_ids])
        return th.tanh(F.embedding(action_ids, cast(nn.Parameter, self.raw_embeddings), sparse=True))

    def score_matrix(self, table: th.Tensor) -> th.Tensor:
        """:return: :func:`sb3_pgra.score_matrix.score_matrix` of ``table`` under this module's metric."""
        return score_matrix.score_matrix(table, self.metric)

    def query(self, emb: th.Tensor) -> th.Tensor:
        """:return: ``[2e, 1]`` (Euclidean) or ``[e, 1]`` (dot), the left factor of :meth:`score_matrix`."""
        return score_matrix.query(emb, self.metric)

    def _row_sources(self) -> list[th.Tensor]:
        return self.table_parameters() + ([] if self.action_features is None else [self.action_features])

    def invalidate_cache(self) -> None:
        """
        Rebuild the mapping's cached table on next use. The cache follows the rows' version
        counters, which in-place edits and most optimisers bump; call this after writes through
        ``.data`` and after stepping an optimiser of your own over the table that may write past
        the counter (a fused one, ``Adam(fused=True)``). The callback's trainer does so itself.
        """
        self._score_cache.invalidate()

    def _mapping_matrix(self) -> th.Tensor:
        # The mapping runs every env step: keep score_matrix(tanh(W)) until W changes.
        return self._score_cache.get(self._row_sources(), self.row_blocks, self.n_actions, self.metric)

    def _checked_valid(self, action_masks: th.Tensor | np.ndarray | None, batch: int) -> th.Tensor | None:
        """:return: ``(batch, n_actions)`` booleans, false where an action is masked or retired, or ``None`` if none is."""
        retired = self.retired if self._any_retired() else None
        if action_masks is None:
            return None if retired is None else retired.logical_not().expand(batch, -1)
        # The caller's flags themselves, not a copy (inverted chunk by chunk while scoring).
        valid = th.as_tensor(np.asarray(action_masks, dtype=bool), device=self.device).reshape(batch, -1)
        if valid.shape[1] != self.n_actions:
            raise ValueError(
                f"action_masks need one flag per action ({self.n_actions}) for each of the {batch} rows, got {valid.shape[1]}."
            )
        return valid if retired is None else valid & retired.logical_not()

    @th.no_grad()
    def map_to_actions(
        self,
        embeddings: th.Tensor | np.ndarray,
        action_masks: th.Tensor | np.ndarray | None = None,
        index: ApproximateIndex | None = None,
    ) -> th.Tensor:
        """
        Map a batch of embeddings to action ids: the most similar row of the table (of the valid
        ones, with ``action_masks``). Ties (equal float32 scores) go to the lowest action id. Not
        thread-safe: calls share scratch buffers and the cached matrix, rewritten in place.

        :param embeddings: Shape ``(batch, embedding_dim)``
        :param action_masks: Optional ``(batch, n_actions)`` booleans, true for the valid actions
            (sb3-contrib's convention); every row needs one
        :param index: An approximate index over this table: the most similar valid row among the
            ones it proposes, the exact search where it proposes none that is valid
        :return: Long tensor of shape ``(batch,)``
        """
        emb = validate_embeddings(embeddings, self.embedding_dim, self.device)
        valid = self._checked_valid(action_masks, len(emb))
        query, matrix = self.query(emb), self._mapping_matrix()
        if index is None:
            return self._exact_rows(matrix, query, valid)
        best_score, best_index = row_search.best_of_candidates(matrix, query, index.propose(self, matrix, emb), valid)
        unmatched = th.nonzero(best_score == -th.inf).flatten()
        if len(unmatched):  # every candidate masked, retired or missing
            best_index[unmatched] = self._exact_rows(matrix, query[unmatched], None if valid is None else valid[unmatched])
        return best_index

    def _exact_rows(self, matrix: th.Tensor, query: th.Tensor, valid: th.Tensor | None) -> th.Tensor:
        return row_search.nearest_rows(
            matrix, query, valid, lambda: score_matrix.rounding_slack(query, self.metric), self._scratch
        )

    @property
    def changes_seen(self) -> int:
        """How many times the mapping found the rows changed (its cached matrix rebuilt): an approximate index's clock."""
        return self._score_cache.rebuilds

    @th.no_grad()
    def nearest_actions(
        self, embeddings: th.Tensor | np.ndarray, k: int, action_masks: th.Tensor | np.ndarray | None = None
    ) -> th.Tensor:
        """
        The ``k`` most similar rows of every embedding, most similar first (the candidate set of
        Dulac-Arnold et al.'s k-nearest-neighbour refinement). Chunked like :meth:`map_to_actions`.

        :param embeddings: Shape ``(batch, embedding_dim)``
        :param k: Number of neighbours, at most ``n_actions``
        :param action_masks: As for :meth:`map_to_actions`; with fewer than ``k`` valid actions
            the list ends with masked ones, which a caller must not take
        :return: Long tensor of shape ``(batch, k)``
        """
        if not 1 <= k <= self.n_actions:
            raise ValueError(f"k must be between 1 and the number of actions ({self.n_actions}), got {k}.")
        emb = validate_embeddings(embeddings, self.embedding_dim, self.device)
        valid = self._checked_valid(action_masks, len(emb))
        return row_search.k_nearest_rows(self._mapping_matrix(), self.query(emb), k, valid, self._scratch)

    # --- the supervised loss -------------------------------------------------------------------
    def logit_scale(self) -> th.Tensor | float:
        """:return: ``1 / τ``, differentiable when τ is learned."""
        return th.exp(-self.log_temperature) if self.temperature == "learned" else 1.0 / self.temperature

    def current_temperature(self) -> float:
        """:return: τ now: the fixed one, or the learned one's current value."""
        return float(self.log_temperature.detach().exp()) if self.temperature == "learned" else self.temperature

    def action_logits(self, obs: th.Tensor | dict[str, th.Tensor], next_obs: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        """:return: Logits of P̂(a | s, s') over all actions (similarities / τ), shape ``(batch, n_actions)``."""
        # 1/τ scales the (batch, d + 1) query, not the (batch, |A|) result: one pass over the logits fewer each way.
        return self.scaled_query(obs, next_obs) @ self.score_matrix(self.action_embeddings())

    def scaled_query(self, obs: th.Tensor | dict[str, th.Tensor], next_obs: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        """:return: :meth:`query` of ĝ(s, s') times 1/τ: its product with :meth:`score_matrix` gives the logits."""
        return self.query(self.transition_encoder.encode(obs, next_obs)) * self.logit_scale()

    def loss(
        self,
        obs: th.Tensor | dict[str, th.Tensor],
        actions: th.Tensor,
        next_obs: th.Tensor | dict[str, th.Tensor],
        negatives: th.Tensor | None = None,
    ) -> th.Tensor:
        """
        The supervised loss ``-log P̂(a | s, s')``, mean over the batch, differentiable.

        :param obs: Observations s
        :param actions: The actions taken
        :param next_obs: Next observations s'
        :param negatives: ``None`` for the paper's softmax over all actions; otherwise a sampled
            softmax over each taken action and these action ids (drawn uniformly, so no
            correction term: the same for every class), for action sets too large to score whole.
            Its gradient for the table is then sparse (only the rows scored): train the table
            with ``torch.optim.SparseAdam``
        """
        actions = actions.long().reshape(-1)
        if negatives is None:
            return F.cross_entropy(self.action_logits(obs, next_obs), actions)
        query = self.scaled_query(obs, next_obs)
        rows = self.rows(th.cat([actions, negatives]))
        positive = (query * self.score_matrix(rows[: len(actions)]).T).sum(dim=1, keepdim=True)
        negative = query @ self.score_matrix(rows[len(actions) :])
        # The taken action, drawn again, is masked after scaling (-inf times a learned τ has a NaN gradient).
        negative = negative.masked_fill(negatives[None, :] == actions[:, None], -th.inf)
        return F.cross_entropy(th.cat([positive, negative], dim=1), actions.new_zeros(len(actions)))

    @th.no_grad()
    def accuracy(
        self, obs: th.Tensor | dict[str, th.Tensor], actions: th.Tensor, next_obs: th.Tensor | dict[str, th.Tensor]
    ) -> float:
        """
        Top-1 accuracy of predicting the taken action over *all* actions: ĝ(s, s') mapped through
        the table, chunked like :meth:`map_to_actions`. Its cost is a rebuild of the mapping's
        cache after every table update, so callers measure it once per phase or update, not per step.

        :param obs: Observations s
        :param actions: The actions taken
        :param next_obs: Next observations s'
        :return: The share of transitions whose action is recovered, in ``[0, 1]``
        """
        predicted = self.map_to_actions(self.transition_encoder.encode(obs, next_obs))
        return (predicted == actions.long().reshape(-1)).float().mean().item()


def raw_rows(table: np.ndarray) -> th.Tensor:
    """:return: The pre-tanh parameters of a table of rows in ``[-1, 1]``."""
    # Clipped away from ±1 so atanh stays finite and gradients do not vanish.
    return th.atanh(th.as_tensor(np.clip(table, -0.999, 0.999), dtype=th.float32))

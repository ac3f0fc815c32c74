"""One beam search (Algorithm 1 of the WSTS paper) with pluggable ``score`` and ``filter``, for ONE context.

Each planning step ``k = 0 .. H-1`` follows TT's ``beam_plan``:

1. tile the ``B`` beams ``E`` times (``M = B * E`` candidates);
2. sample the ``act_dim`` action tokens one by one (cdf filter, optional top-k, temperature);
3. reward and value tokens greedy, their mean and variance over bin centres from the unfiltered softmax;
4. score the candidates and keep ``B`` of them (EM-BS: top ``B`` by expected return; WSTS: ``B`` draws with
   replacement from the mean-variance portfolio weights);
5. unless ``k = H - 1``: crop the window (TT's rule), re-encode it and decode the next observation greedily.

The window is re-encoded once per transition (one forward over the ``C + 1 - T`` slots the crop can leave filled;
the last block only at the last token, see :func:`~wsts_jax.model.decode.encode`): that is what keeps
the KV cache exact under TT's crop, where positions restart at the window start. Everything has a fixed shape;
``lax.scan`` runs over horizon steps and over the tokens of a transition. Callers vmap over contexts.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from wsts_jax.configs import PlannerConfig
from wsts_jax.data.discretizer import bin_mean, bin_moments, bin_semivariance
from wsts_jax.planning import portfolio
from wsts_jax.planning.decoder import Decoder, crop_window
from wsts_jax.planning.filters import sample_token
from wsts_jax.types import TokenLayout


@struct.dataclass
class BeamState:
    """The B beams between planning steps (leading axis B, or M after tiling).

    Attributes:
      tokens: ``[B, C + 1]`` window tokens of every beam (shared length ``length``).
      length: ``[]`` valid tokens in every beam's window.
      logits: ``[B, K]`` logits predicting each beam's next token.
      cache: decoder state of every beam (``[B, ...]`` pytree; during expansion the B beams' states, shared
        read-only by their candidates).
      plan: ``[B, H, T]`` raw tokens of the planned transitions.
      reward_mean: ``[B, H + 1]`` TT's ``rewards`` array: ``E[r_0..r_k]`` then ``E[V_k]`` at ``k + 1``.
      reward_var: ``[B, H + 1]`` the matching variances (semivariances with ``risk="semivariance"``).
      lineage: ``[B, H]`` int32, the beam's ancestry: at ``[b, i]`` the index (in ``0 .. M-1``) of the step-``i``
        candidate it descends from (written at each expansion; what the tree covariance compares).
      branch: during expansion, every candidate's own decoder branch state (``[M, ...]``), else ``None``.
    """

    tokens: jax.Array
    length: jax.Array
    logits: jax.Array
    cache: Any
    plan: jax.Array
    reward_mean: jax.Array
    reward_var: jax.Array
    lineage: jax.Array
    branch: Any = None

    def map_beams(self, fn: Callable[[jax.Array], jax.Array]) -> BeamState:
        """Apply ``fn`` to every per-beam leaf (leading axis B); the shared ``length`` is left alone."""
        per_beam = {f: jax.tree_util.tree_map(fn, getattr(self, f))
                    for f in ("tokens", "logits", "cache", "plan", "reward_mean", "reward_var", "lineage", "branch")}
        return self.replace(**per_beam)


@struct.dataclass
class PlanInfo:
    """What a plan exposes (for one context).

    Attributes:
      plan: ``[H, T]`` raw tokens of the executed trajectory (``PlannerConfig.execute`` picks it).
      predicted_return: ``[]`` its mean ``mu`` (discounted rewards plus discounted terminal value).
      predicted_std: ``[]`` its risk-scaled standard deviation ``sigma`` (WSTS's variance model).
      weights: ``[M]`` selection probabilities of the final step's candidates (EM-BS: ``1/B`` on each of the
        top B, 0 elsewhere).
      mu: ``[M]`` final-step candidate means; var: ``[M]`` their variances.
      n_distinct: ``[H]`` distinct candidates kept at each step (the practical beam width).
    """

    plan: jax.Array
    predicted_return: jax.Array
    predicted_std: jax.Array
    weights: jax.Array
    mu: jax.Array
    var: jax.Array
    n_distinct: jax.Array


# ----------------------------------------------------------------------------------------------------------------
# score + filter pairs: (key, mu [M], var [M], cov [M, M] or None, n_keep) -> (kept indices [n_keep],
# weights [M], rank score [M]); cov is the tree covariance, computed only for covariance="tree"

SelectFn = Callable[[jax.Array, jax.Array, jax.Array, Any, int], tuple[jax.Array, jax.Array, jax.Array]]


def select_top_b(key: jax.Array, mu: jax.Array, var: jax.Array, cov: Any, n_keep: int):
    """EM-BS: keep the ``n_keep`` candidates of highest expected return, deterministically (TT's topk)."""
    del key, var, cov
    _, idx = jax.lax.top_k(mu, n_keep)
    weights = jnp.zeros_like(mu).at[idx].add(1.0 / n_keep)
    return idx.astype(jnp.int32), weights, mu


#: WSTS's covariance models (``PlannerConfig.covariance``).
COVARIANCES = ("diagonal", "qp", "tree")


def make_select_wsts(delta: float | jax.Array, covariance: str = "diagonal") -> SelectFn:
    """WSTS: mean-variance weights on the simplex, then ``n_keep`` draws with replacement from them.

    ``covariance``: ``"diagonal"`` (the closed form), ``"qp"`` (the full-covariance solver on the same diagonal
    problem, the cross-check; its variances floored as the closed form floors them) or ``"tree"`` (the
    full-covariance solver on the ``cov`` the beam search passes, see :meth:`BeamSearch.candidate_covariance`)."""
    if covariance not in COVARIANCES:
        raise ValueError(f"covariance must be one of {COVARIANCES}, got {covariance!r}")

    def select(key, mu, var, cov, n_keep):
        if covariance == "diagonal":
            weights = portfolio.mean_variance_weights(mu, var, delta)
        elif covariance == "qp":
            weights = portfolio.mean_variance_weights_cov(mu, jnp.diag(portfolio.clamp_variance(var)), delta)
        else:
            weights = portfolio.mean_variance_weights_cov(mu, cov, delta)
        idx = portfolio.sample_beams(key, weights, n_keep)
        return idx, weights, weights

    return select


# ----------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class BeamSearch:
    """Static description of one beam search; :meth:`__call__` plans for a single context."""

    layout: TokenLayout
    config: PlannerConfig
    decoder: Decoder
    centers: jax.Array  # [T, N] bin centres of every column (the discretizer's decode table)
    select: SelectFn
    unroll: int | bool = 1  # lax.scan unroll of the per-token loops (True: fully unrolled)

    # ---- helpers over one candidate ------------------------------------------------------------------------
    def _moments(self, logits: jax.Array, column: int) -> tuple[jax.Array, jax.Array]:
        """Mean and risk (``config.risk``: variance or lower semivariance) of a column's value under the
        unfiltered softmax; the stop class is dropped without renormalising (TT's ``value_expectation``).
        logits ``[K]`` -> ``([], [])``."""
        probs = jax.nn.softmax(logits)[: self.layout.n_bins]
        if self.config.risk == "semivariance":
            return bin_mean(probs, self.centers[column]), bin_semivariance(probs, self.centers[column])
        return bin_moments(probs, self.centers[column])

    def _append(self, params, cache, token, position):
        """Decode one token for one beam: (cache, token [], position []) -> (logits [K], cache)."""
        return self.decoder.decode(params, token, position, cache)

    def _append_branch(self, params, base, branch, token, position):
        """Decode one token for every candidate over its beam's shared state.

        base ``[B, ...]``, branch ``[M, ...]`` (candidate ``e * B + b`` of beam ``b``), token ``[M]`` ->
        (logits ``[M, K]``, branch). The window tokens are the caller's to write.
        """
        n_cand, n_beams = token.shape[0], jax.tree_util.tree_leaves(base)[0].shape[0]
        split = lambda x: x.reshape((n_cand // n_beams, n_beams) + x.shape[1:])  # noqa: E731  [M] -> [E, B]
        merge = lambda x: x.reshape((n_cand,) + x.shape[2:])  # noqa: E731
        step = lambda tok, st, br: self.decoder.step_branch(params, tok, position, st, br)  # noqa: E731
        logits, branch = jax.vmap(jax.vmap(step), in_axes=(0, None, 0))(
            split(token), base, jax.tree_util.tree_map(split, branch))
        return merge(logits), jax.tree_util.tree_map(merge, branch)

    @staticmethod
    def _write(state: BeamState, new: jax.Array, step: jax.Array, column: int) -> BeamState:
        """Write ``new [M, n]``, the tokens a phase decoded, into every window at ``length`` and into the plan's
        transition ``step`` from ``column``: two writes per phase rather than two per token. A phase always fits
        its window (TT's crop leaves at most ``C + 1 - T`` tokens before the next transition's ``T``); a write past
        the end would be clamped by ``dynamic_update_slice``, not dropped."""
        tokens = jax.lax.dynamic_update_slice(state.tokens, new, (0, state.length))
        plan = jax.lax.dynamic_update_slice(state.plan, new[:, None, :], (0, step, column))
        return state.replace(tokens=tokens, plan=plan)

    # ---- the step's phases, over all candidates --------------------------------------------------------------
    def _sample_actions(self, params, state: BeamState, key: jax.Array, step: jax.Array) -> BeamState:
        cfg, lay = self.config, self.layout
        n_cand = state.tokens.shape[0]

        def one_token(carry, key_i):
            logits, branch, length = carry
            keys = jax.random.split(key_i, n_cand)
            token = jax.vmap(lambda k, lg: sample_token(k, lg, cfg.cdf_act, cfg.k_act, cfg.temperature))(
                keys, logits)
            logits, branch = self._append_branch(params, state.cache, branch, token, length)
            return (logits, branch, length + 1), token

        keys = jax.random.split(key, lay.act_dim)
        (logits, branch, length), new = jax.lax.scan(
            one_token, (state.logits, state.branch, state.length), keys, unroll=self.unroll)
        state = self._write(state, new.T, step, lay.obs_dim)
        return state.replace(logits=logits, branch=branch, length=length)

    def _reward_and_value(self, params, state: BeamState, step: jax.Array) -> BeamState:
        """Greedy reward then value token; record their moments. The value token is only written: as a key it
        is hidden from every query, and its own query is recomputed by the next window re-encode."""
        lay = self.layout
        r_mean, r_var = jax.vmap(self._moments, in_axes=(0, None))(state.logits, lay.reward_col)
        r_token = jnp.argmax(state.logits, axis=-1).astype(jnp.int32)
        logits, branch = self._append_branch(params, state.cache, state.branch, r_token, state.length)
        v_mean, v_var = jax.vmap(self._moments, in_axes=(0, None))(logits, lay.value_col)
        v_token = jnp.argmax(logits, axis=-1).astype(jnp.int32)
        state = self._write(state, jnp.stack([r_token, v_token], axis=1), step, lay.reward_col)  # value_col next
        # TT's rewards array: E[r_k] at k, E[V_k] at k + 1 (overwritten by E[r_(k+1)] at the next step)
        moments = lambda old, r, v: jax.lax.dynamic_update_slice(old, jnp.stack([r, v], axis=1), (0, step))  # noqa: E731
        return state.replace(logits=logits, branch=branch, length=state.length + 2,
                             reward_mean=moments(state.reward_mean, r_mean, v_mean),
                             reward_var=moments(state.reward_var, r_var, v_var))

    def candidate_moments(self, state: BeamState, step: jax.Array) -> tuple[jax.Array, jax.Array]:
        """WSTS's asset model for every candidate after step ``k``:

        ``mu_j = sum_{i<=k} g^i E[r_i] + g^(k+1) E[V_k]`` (TT's score) and
        ``sigma_j^2 = sum_{i<=k} g^(-2i) Var[r_i] + g^(-2(k+1)) Var[V_k]`` (variance scaled *up* with depth).
        Entries past ``k + 1`` are zero. Returns ``(mu [M], var [M])``.

        The index starts at 0, as TT's discounts do; the paper writes ``t = 1..T``. Counting from 1 instead would
        multiply every ``mu`` by ``g`` and every ``sigma^2`` by ``g^-2``, which is the same as running with
        ``delta * g^-3`` (about ``1.03 delta`` at ``g = 0.99``): the weights are those of a 3% larger delta.
        """
        horizon = self.config.horizon
        i = jnp.arange(horizon + 1)
        gamma = jnp.asarray(self.config.discount, jnp.float32)
        live = i <= step + 1
        mu = jnp.sum(jnp.where(live, gamma**i * state.reward_mean, 0.0), axis=-1)
        var = jnp.sum(jnp.where(live, gamma ** (-2.0 * i) * state.reward_var, 0.0), axis=-1)
        return mu, var

    def candidate_covariance(self, state: BeamState, step: jax.Array) -> jax.Array:
        """The tree covariance of the candidates' returns after step ``k`` (beyond the paper): ``[M, M]``.

        Two candidates that descend from the same step-``i`` candidate share its predicted reward, so they share
        that reward's risk: ``Sigma_jl = sum_{i<k} [anc_i(j) = anc_i(l)] g^(-2i) Var[r_i] + [j = l] (g^(-2k)
        Var[r_k] + g^(-2(k+1)) Var[V_k])``, every shared term scaled as in :meth:`candidate_moments` (the step-k
        reward and the value belong to a candidate alone). Its diagonal is :meth:`candidate_moments`' variance.
        PSD: a sum over steps of block-constant matrices (one block per ancestor) with nonnegative entries.
        """
        horizon = self.config.horizon
        i = jnp.arange(horizon)
        gamma = jnp.asarray(self.config.discount, jnp.float32)
        scaled = jnp.where(i <= step, gamma ** (-2.0 * i) * state.reward_var[:, :horizon], 0.0)  # [M, H]
        same = state.lineage[:, None, :] == state.lineage[None, :, :]  # [M, M, H]; at step k: j = l only
        shared = 0.5 * (scaled[:, None, :] + scaled[None, :, :])  # equal wherever ``same`` (one ancestor's moments)
        cov = jnp.sum(jnp.where(same, shared, 0.0), axis=-1)
        value = gamma ** (-2.0 * (step + 1)) * jnp.take_along_axis(state.reward_var, (step + 1)[None, None], axis=1)
        return cov + jnp.diag(value[:, 0])

    def _advance_observation(self, params, state: BeamState, step: jax.Array) -> BeamState:
        """Crop + re-encode every beam's window, then decode the next observation greedily (TT: k_obs = 1)."""
        lay = self.layout
        tokens, length = jax.vmap(crop_window, in_axes=(None, 0, None))(lay, state.tokens, state.length)
        length = length[0]
        # TT's crop leaves at most C + 1 - T tokens: only those slots are encoded.
        n_tokens = tokens.shape[-1] - lay.transition_dim
        encode = lambda p, t, n: self.decoder.encode_within(p, t, n, n_tokens)  # noqa: E731
        logits, cache = jax.vmap(encode, in_axes=(None, 0, None))(params, tokens, length)

        def one_token(carry, _):
            logits, cache, length = carry
            token = jnp.argmax(logits, axis=-1).astype(jnp.int32)
            logits, cache = jax.vmap(self._append, in_axes=(None, 0, 0, None))(params, cache, token, length)
            return (logits, cache, length + 1), token

        (logits, cache, _), new = jax.lax.scan(one_token, (logits, cache, length), None, length=lay.obs_dim,
                                               unroll=self.unroll)
        state = self._write(state.replace(tokens=tokens, length=length), new.T, step + 1, 0)
        return state.replace(logits=logits, cache=cache, length=length + lay.obs_dim)

    def _expand_and_select(self, params, state: BeamState, key: jax.Array, step: jax.Array):
        cfg = self.config
        key_action, key_select = jax.random.split(key)
        # [B, ...] -> [B * E, ...]: the whole block of beams repeated E times, as torch's x.repeat(E, 1). The
        # beams' decoder states are not tiled: candidates share them and keep only their own branch states.
        tile = lambda x: jnp.tile(x, (cfg.n_expand,) + (1,) * (x.ndim - 1))  # noqa: E731
        branch = jax.vmap(self.decoder.make_branch, in_axes=(0, None))(state.cache, state.length)
        cand = state.replace(cache=None).map_beams(tile).replace(
            cache=state.cache, branch=jax.tree_util.tree_map(tile, branch))
        n_cand = cand.tokens.shape[0]
        cand = cand.replace(lineage=cand.lineage.at[:, step].set(jnp.arange(n_cand, dtype=jnp.int32)))
        cand = self._sample_actions(params, cand, key_action, step)
        cand = self._reward_and_value(params, cand, step)
        mu, var = self.candidate_moments(cand, step)
        cov = self.candidate_covariance(cand, step) if cfg.covariance == "tree" else None
        idx, weights, rank = self.select(key_select, mu, var, cov, cfg.beam_width)
        # The kept beams' caches are rebuilt by the next window re-encode, so neither the caches nor the branches
        # are gathered; the old beams' states only keep the carry's shape.
        kept = cand.replace(cache=None, branch=None).map_beams(lambda x: x[idx]).replace(cache=state.cache)
        n_distinct = portfolio.count_distinct(idx, mu.shape[0])
        return kept, (cand, mu, var, weights, rank, n_distinct)

    # ---- the whole plan --------------------------------------------------------------------------------------
    def __call__(self, params, tokens: jax.Array, length: jax.Array, key: jax.Array):
        """Plan from one context window.

        Args:
          params: model parameters, passed through the decoder's ``prepare`` once, then to its callbacks.
          tokens: ``[C + 1]`` window from :func:`~wsts_jax.planning.decoder.make_window`.
          length: ``[]`` valid tokens (the prefix ends with the current observation).
          key: PRNG key.

        Returns:
          (first action tokens ``[act_dim]``, :class:`PlanInfo`). The executed trajectory is a final-step
          candidate (of all ``M``, before the last filter: Algorithm 1's ``C.max()``): with ``execute="mean"``
          the highest expected return (TT's argmax; EM-BS always executes this one), with ``"weight"`` the
          largest WSTS portfolio weight, the candidate the portfolio invests most in (weight proportional to
          ``(mu_j - lambda) / var_j``, so it favours a low variance over a high mean; for ``delta = 0`` the
          highest mean).
        """
        cfg, lay = self.config, self.layout
        H, B, T = cfg.horizon, cfg.beam_width, lay.transition_dim
        params = self.decoder.prepared(params)
        logits, cache = self.decoder.encode(params, tokens, length)
        obs_tokens = jax.lax.dynamic_slice(tokens, (length - lay.obs_dim,), (lay.obs_dim,))
        plan = jnp.zeros((H, T), jnp.int32).at[0, lay.obs_slice].set(obs_tokens)
        broadcast = lambda x: jnp.broadcast_to(x, (B,) + x.shape)  # noqa: E731  one stream -> B identical beams
        state = BeamState(
            tokens=broadcast(tokens), length=length, logits=broadcast(logits),
            cache=jax.tree_util.tree_map(broadcast, cache), plan=broadcast(plan),
            reward_mean=jnp.zeros((B, H + 1)), reward_var=jnp.zeros((B, H + 1)),
            lineage=jnp.zeros((B, H), jnp.int32),
        )
        keys = jax.random.split(key, H)

        def body(state, inputs):
            key_k, step = inputs
            state, (_, _, _, _, _, n_distinct) = self._expand_and_select(params, state, key_k, step)
            state = self._advance_observation(params, state, step)
            return state, n_distinct

        state, n_distinct = jax.lax.scan(body, state, (keys[:-1], jnp.arange(H - 1)))
        _, (cand, mu, var, weights, rank, last_distinct) = self._expand_and_select(
            params, state, keys[-1], jnp.asarray(H - 1))
        best = jnp.argmax(mu if cfg.execute == "mean" else rank)
        info = PlanInfo(
            plan=cand.plan[best], predicted_return=mu[best], predicted_std=jnp.sqrt(var[best]),
            weights=weights, mu=mu, var=var, n_distinct=jnp.append(n_distinct, last_distinct),
        )
        return cand.plan[best, 0, lay.act_slice], info

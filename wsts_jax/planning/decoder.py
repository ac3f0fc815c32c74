"""The planner's view of a sequence model: a window of tokens and two callbacks.

The planner never calls the GPT directly. It sees a :class:`Decoder`:

* ``encode(params, tokens [C], length) -> (logits [K], state)``: run the model over the first ``length``
  tokens of a transition-aligned window (positions count from the window start) and return the logits that
  predict token ``length`` plus a decode state (a KV cache for the GPT);
* ``decode(params, token, position, state) -> (logits [K], state)``: append ``token`` at window ``position``
  and return the logits predicting ``position + 1``.

* ``branch(state, start) -> branch_state`` and
  ``decode_branch(params, token, position, state, branch_state) -> (logits [K], branch_state)``: decoding
  for a candidate that branched off a beam at window position ``start``. The beam's ``state`` is only read,
  so the ``E`` candidates of one beam share it; each keeps its own small branch state. The default (no
  branch callbacks) copies the whole state into each branch.
* ``encode_prefix(params, tokens [S], length, capacity) -> (logits [K], state)``: ``encode`` of a window whose
  valid tokens all lie in its first ``S`` slots, returning a state of ``capacity`` slots (the planner's
  re-encode after TT's crop, which leaves at most ``C + 1 - T`` tokens). Default (``encode_prefix=None``):
  ``encode`` over the whole window.
* ``prepare(params) -> params``: run once per plan, outside the planner's loops; what it returns is the
  ``params`` the other callbacks get (default: the parameters unchanged).

All are single-stream; the planner vmaps them over candidates. Logits are divided by the model's calibrated
temperature inside the decoder, so every consumer (sampling, expectations, variances) sees calibrated ones.

TT's window rule (``search/sampling.py``): the model is fed at most ``context_transitions * T - 1`` tokens; a
longer sequence is cropped from the left by whole transitions and positions restart at the crop. Two decoders
are provided: :func:`gpt_decoder` (KV cache) and :func:`naive_decoder` (a full forward for every token, the slow
obvious twin used in tests and benchmarks).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from wsts_jax.configs import ModelConfig
from wsts_jax.model import decode as kv
from wsts_jax.model.gpt import GPT
from wsts_jax.types import TokenLayout


class Decoder(NamedTuple):
    """Model callbacks for the planner (see module docstring)."""

    encode: Callable[[Any, jax.Array, jax.Array], tuple[jax.Array, Any]]
    decode: Callable[[Any, jax.Array, jax.Array, Any], tuple[jax.Array, Any]]
    branch: Callable[[Any, jax.Array], Any] | None = None
    decode_branch: Callable[[Any, jax.Array, jax.Array, Any, Any], tuple[jax.Array, Any]] | None = None
    prepare: Callable[[Any], Any] | None = None
    encode_prefix: Callable[[Any, jax.Array, jax.Array, int], tuple[jax.Array, Any]] | None = None

    def encode_within(self, params: Any, tokens: jax.Array, length: jax.Array, n_tokens: int):
        """Encode a window ``tokens [S]`` (the planner's ``[C + 1]``) whose ``length`` is at most ``n_tokens``
        (static): with ``encode_prefix`` over the first ``n_tokens`` slots only, else with ``encode`` over all
        of them. The state has ``S`` slots either way. ``length`` is not checked (it is traced): a longer one
        gives wrong logits, silently."""
        if self.encode_prefix is None or not 0 < n_tokens < tokens.shape[-1]:
            return self.encode(params, tokens, length)
        return self.encode_prefix(params, tokens[..., :n_tokens], length, tokens.shape[-1])

    def prepared(self, params: Any) -> Any:
        """``params`` as the other callbacks take them (see ``prepare``)."""
        return params if self.prepare is None else self.prepare(params)

    def make_branch(self, state: Any, start: jax.Array) -> Any:
        """A candidate's branch state off ``state`` at window position ``start`` (default: the state itself)."""
        return state if self.branch is None else self.branch(state, start)

    def step_branch(self, params, token, position, state, branch_state):
        """Decode one token of a branch (default: an ordinary decode of the copied state)."""
        if self.decode_branch is None:
            return self.decode(params, token, position, branch_state)
        return self.decode_branch(params, token, position, state, branch_state)


def default_attention() -> str:
    """The decode attention kernel for the default backend: ``"reduce"`` on GPU, ``"dot"`` elsewhere
    (measured in ``benchmarks/RESULTS.md``)."""
    return "reduce" if jax.default_backend() == "gpu" else "dot"


def default_share_prefix() -> bool:
    """Whether candidates share their beam's KV cache by default: not on GPU, where a full copy per candidate
    measured slightly faster (H100, hopper, 15 contexts: 249 vs 261 ms), yes elsewhere (2-core CPU, one
    context: 6.3 vs 8.6 s). Either way the plans are the same (``benchmarks/RESULTS.md``)."""
    return jax.default_backend() != "gpu"


def resolve_share_prefix(share_prefix: bool | None, attention: str | None) -> bool:
    """Whether candidates will share their beam's cache: ``share_prefix``, or the backend's default
    (:func:`default_share_prefix`) when ``None``."""
    return default_share_prefix() if share_prefix is None else share_prefix


def gpt_decoder(config: ModelConfig, temperature: float | jax.Array = 1.0, branch_slots: int = 0,
                attention: str | None = None, cache_dtype: str | None = None, fold_weights: bool = True) -> Decoder:
    """KV-cached decoding with the GPT (:mod:`wsts_jax.model.decode`): ``prepare`` makes the
    :class:`~wsts_jax.model.decode.DecodeWeights` once per plan, ``encode`` is one forward of the window,
    ``decode`` one token.

    Args:
      branch_slots: with ``> 0``, candidates branch off their beam's cache with a
        :class:`~wsts_jax.model.decode.BranchCache` of this many slots (the tokens a candidate adds before
        selection) instead of a full copy of it.
      attention: ``"dot"`` or ``"reduce"`` decode attention. ``None`` picks :func:`default_attention`.
      cache_dtype: storage type of the KV cache (e.g. ``"bfloat16"``: half the bytes every decoded token reads);
        the model computes in its own dtype. ``"reduce"`` attention computes in float32 over the stored keys
        and values; ``"dot"`` multiplies in the cache's dtype (the query and the attention weights rounded to
        it) and accumulates in float32.
        ``None``: the model's dtype.
      fold_weights: decode with the LayerNorms folded into the matmuls after them (fewer kernels per token, the
        same function up to rounding; ``DecodeWeights.fold``). ``False``: the LayerNorms and matmuls themselves,
        the reference to check them against.
    """
    attention = default_attention() if attention is None else attention
    store = (lambda x: x) if cache_dtype is None else (lambda x: x.astype(jnp.dtype(cache_dtype)))  # noqa: E731

    def prepare(params):  # fused QKV and folded LayerNorm weights, made once per plan, not once per token
        return kv.prepare_decode(params, config, fold=fold_weights)

    def encode_prefix(weights, tokens, length, capacity):
        logits, cache = kv.encode(weights, tokens, length, capacity)
        return logits / temperature, jax.tree_util.tree_map(store, cache)

    def encode(weights, tokens, length):
        return encode_prefix(weights, tokens, length, tokens.shape[-1])

    def decode(weights, token, position, cache):
        logits, cache = kv.decode(weights, token, position, cache, attention)
        return logits / temperature, cache

    if branch_slots <= 0:
        return Decoder(encode=encode, decode=decode, encode_prefix=encode_prefix, prepare=prepare)

    def branch(cache, start):
        return kv.new_branch(cache, start, branch_slots)

    def decode_branch(weights, token, position, cache, branch_cache):
        logits, branch_cache = kv.decode_branch(weights, token, position, cache, branch_cache, attention)
        return logits / temperature, branch_cache

    return Decoder(encode=encode, decode=decode, branch=branch, decode_branch=decode_branch,
                   encode_prefix=encode_prefix, prepare=prepare)


def naive_decoder(config: ModelConfig, temperature: float | jax.Array = 1.0) -> Decoder:
    """No cache: the state is the window itself and every token reruns the full forward over it."""
    model = GPT(config)

    def logits_at(params, tokens, position):
        return model.apply({"params": params}, tokens)[position] / temperature

    def encode(params, tokens, length):
        return logits_at(params, tokens, length - 1), tokens

    def decode(params, token, position, tokens):
        tokens = tokens.at[position].set(token)
        return logits_at(params, tokens, position), tokens

    return Decoder(encode=encode, decode=decode)


def make_window(layout: TokenLayout, context_transitions: int, past: jax.Array, n_past: jax.Array,
                obs_tokens: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Build TT's cropped planning prefix as a fixed-capacity window.

    Args:
      past: ``[K, T]`` raw tokens of the last real transitions, oldest first; rows ``>= n_past`` are unused.
      n_past: ``[]`` number of valid rows.
      obs_tokens: ``[obs_dim]`` tokens of the current observation.

    Returns:
      (tokens ``[C + 1]`` with ``C = context_transitions * T - 1``, length ``[]``): the prefix
      ``past[:n_past] ++ obs`` cropped from the left by whole transitions until it fits ``C`` (TT's rule);
      slots ``>= length`` are zero. The spare slot ``C`` holds a token that overflows the window for one
      step before :func:`crop_window` drops the oldest transition.
    """
    T = layout.transition_dim
    capacity = layout.max_window(context_transitions)
    prefix_len = n_past * T + layout.obs_dim
    n_drop = jnp.maximum(0, -(-(prefix_len - capacity) // T))  # ceil((P - C) / T), at least 0
    first = n_drop  # first past row kept
    slots = jnp.arange(capacity + 1)
    n_ctx_tokens = (n_past - first) * T
    past_row = jnp.clip(first + slots // T, 0, past.shape[0] - 1)
    from_past = past[past_row, slots % T]
    from_obs = obs_tokens[jnp.clip(slots - n_ctx_tokens, 0, layout.obs_dim - 1)]
    length = n_ctx_tokens + layout.obs_dim
    tokens = jnp.where(slots < n_ctx_tokens, from_past, jnp.where(slots < length, from_obs, 0))
    return tokens.astype(jnp.int32), length.astype(jnp.int32)


def crop_window(layout: TokenLayout, tokens: jax.Array, length: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Drop the oldest transition if ``length`` exceeds the capacity (TT's crop for a one-token overflow).

    tokens ``[C + 1]`` (one spare slot), length ``[]`` at most ``C + 1``.
    Returns (tokens ``[C + 1]``, length ``<= C``), positions renumbered from the new window start.
    """
    T = layout.transition_dim
    capacity = tokens.shape[-1] - 1  # one spare slot holds the overflowing token
    shift = jnp.where(length > capacity, T, 0)
    slots = jnp.arange(tokens.shape[-1])
    shifted = tokens[jnp.clip(slots + shift, 0, tokens.shape[-1] - 1)]
    shifted = jnp.where(slots + shift < tokens.shape[-1], shifted, 0)
    return shifted, length - shift

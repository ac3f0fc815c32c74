"""Planner factories: EM-BS (TT's beam search) and WSTS from one beam search.

``make_planner(config, layout, centers, decoder)`` returns ``plan(params, tokens, length, key) ->
(action [act_dim], PlanInfo)`` for one context window; vmap it over environments, seeds and deltas. Jit it
where it is used (the MPC rollout compiles it inside its scan).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from wsts_jax.configs import ModelConfig, PlannerConfig
from wsts_jax.data.discretizer import decode_bins
from wsts_jax.errors import InputError
from wsts_jax.planning.beam_search import BeamSearch, PlanInfo, make_select_wsts, select_top_b
from wsts_jax.planning.decoder import Decoder, gpt_decoder, naive_decoder, resolve_share_prefix
from wsts_jax.types import TokenLayout

PlanFn = Callable[..., tuple[jax.Array, PlanInfo]]


def decode_tokens(centers: jax.Array, tokens: jax.Array, columns: slice | jax.Array) -> jax.Array:
    """Raw tokens of ``columns`` -> bin centres; a (sampled) stop token decodes as the last bin, as TT clips.

    centers ``[T, N]``, tokens ``[n]`` for the ``n`` columns selected by ``columns``.
    """
    return decode_bins(centers[columns], tokens, centers.shape[1])


def make_planner(config: PlannerConfig, layout: TokenLayout, centers: jax.Array, decoder: Decoder,
                 delta: float | jax.Array | None = None, unroll: int | bool | None = None) -> PlanFn:
    """Build ``plan(params, tokens [C+1], length [], key) -> (action [act_dim] float32, PlanInfo)``.

    Args:
      config: planning hyper-parameters; ``config.method`` picks EM-BS or WSTS.
      layout: the token layout.
      centers: ``[T, N]`` bin centres of every column (``Discretizer.centers``).
      decoder: the model callbacks (:func:`gpt_decoder` or :func:`naive_decoder`).
      delta: WSTS risk aversion, overriding ``config.delta``; may be traced (vmap over deltas).
      unroll: ``lax.scan`` unroll of the per-token loops (fewer, larger kernels against a longer compile),
        overriding ``config.unroll``; 0, as there, or ``True``: fully unrolled.
    """
    if config.horizon > 1 and config.context_transitions < 2:
        raise InputError(f"context_transitions={config.context_transitions} with horizon {config.horizon}: TT's "
                         "crop would leave an empty window after the first planned transition; use >= 2")
    if config.method == "embs":
        select = select_top_b
    elif config.method == "wsts":
        select = make_select_wsts(config.delta if delta is None else delta, config.covariance)
    else:
        raise InputError(f"unknown planner method {config.method!r}: expected 'embs' or 'wsts'")
    unroll = config.unroll if unroll is None else unroll
    search = BeamSearch(layout=layout, config=config, decoder=decoder, centers=jnp.asarray(centers),
                        select=select, unroll=True if type(unroll) is int and unroll == 0 else unroll)

    def plan(params, tokens, length, key):
        action_tokens, info = search(params, tokens, length, key)
        return decode_tokens(search.centers, action_tokens, layout.act_slice), info

    return plan


def make_gpt_planner(config: PlannerConfig, model_config: ModelConfig, centers: jax.Array,
                     temperature: float | jax.Array = 1.0, naive: bool = False,
                     delta: float | jax.Array | None = None, share_prefix: bool | None = None,
                     attention: str | None = None, unroll: int | bool | None = None,
                     cache_dtype: str | None = None, compute_dtype: str | None = None,
                     fold_weights: bool = True) -> PlanFn:
    """A planner over the GPT, KV-cached (default) or with a full forward per token (``naive=True``).

    Args:
      share_prefix: the ``E`` candidates of a beam read its KV cache and keep only their own ``act_dim + 1``
        new keys/values (:class:`~wsts_jax.model.decode.BranchCache`) instead of a full copy each; same plans.
        ``None``: the backend's default (:func:`~wsts_jax.planning.decoder.default_share_prefix`).
      attention: decode attention kernel, ``"dot"`` / ``"reduce"``, overriding ``config.attention``. Both
        ``None``: the backend's default. The naive planner rejects it.
      unroll: see :func:`make_planner`.
      cache_dtype: KV-cache storage type, overriding ``config.cache_dtype`` (both ``None``: the compute dtype;
        see :func:`~wsts_jax.planning.decoder.gpt_decoder`). The naive planner has no cache and rejects it.
      compute_dtype: the model's compute dtype while planning (``"bfloat16"``: a float32-trained model's
        activations and matmuls in bf16, its weights kept in float32), overriding ``config.compute_dtype`` (both
        ``None``: ``model_config.dtype``). The KV cache follows it unless ``cache_dtype`` says otherwise.
      fold_weights: see :func:`~wsts_jax.planning.decoder.gpt_decoder` (the naive planner always uses the
        model's own weights).
    """
    cache_dtype = config.cache_dtype if cache_dtype is None else cache_dtype
    compute_dtype = config.compute_dtype if compute_dtype is None else compute_dtype
    if compute_dtype is not None:
        model_config = dataclasses.replace(model_config, dtype=compute_dtype)  # validated by ModelConfig
    attention = config.attention if attention is None else attention
    if naive and cache_dtype is not None:
        raise InputError(f"naive=True keeps no KV cache: cache_dtype={cache_dtype!r} does not apply")
    if naive and attention is not None:
        raise InputError(f"naive=True decodes by a full forward per token: attention={attention!r} does not apply")
    layout = TokenLayout(model_config.obs_dim, model_config.act_dim, model_config.n_bins)
    if layout.max_window(config.context_transitions) + 1 > model_config.block_size:
        raise InputError(
            f"a {config.context_transitions}-transition window ({layout.max_window(config.context_transitions)} "
            f"tokens + 1 spare) exceeds the model's block size {model_config.block_size} "
            f"({model_config.seq_transitions} transitions of {layout.transition_dim} tokens, less one): plan with "
            f"fewer context_transitions (--plan-context-transitions) or train with more seq_transitions")
    share_prefix = resolve_share_prefix(share_prefix, attention)
    if naive:
        decoder = naive_decoder(model_config, temperature)
    else:
        decoder = gpt_decoder(model_config, temperature, branch_slots=layout.act_dim + 1 if share_prefix else 0,
                              attention=attention, cache_dtype=cache_dtype, fold_weights=fold_weights)
    return make_planner(config, layout, centers, decoder, delta=delta, unroll=unroll)

"""Logit filters and token sampling for one distribution (callers vmap).

All functions take logits ``[K]`` over the ``K = n_bins + 1`` classes of one column (stop included, as TT).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

#: TT fills filtered logits with -1000 rather than -inf (softmax stays finite); exp(-1000) underflows to 0.
FILTERED_LOGIT = -1000.0


def cdf_filter(logits: jax.Array, threshold: float) -> jax.Array:
    """TT's ``filter_cdf``: drop the least likely classes whose ascending cumulative mass is below ``threshold``.

    With probabilities sorted ascending, ``p_(1) <= ... <= p_(K)`` and cumulative sums ``c_i``, let ``m`` be the
    largest index with ``c_m < threshold`` (0 if there is none); every class with ``p <= p_(m)`` is filtered.
    Like TT, when no prefix is below the threshold the least likely class(es) are still dropped.

    One departure from TT: the most likely class(es) are never dropped. TT relies on ``c_K = 1 >= threshold``
    for that, which fails when float rounding leaves ``c_K`` just under a threshold of 1, or when the top
    classes tie (0.5, 0.5 at 0.6): TT then drops every class, and sampling from all ``-1000`` logits is uniform
    over every class, stop included. Wherever TT keeps a class the two agree.
    """
    probs = jax.nn.softmax(logits)
    sorted_probs = jnp.sort(probs)
    below = jnp.cumsum(sorted_probs) < threshold
    last_below = jnp.argmax(below * jnp.arange(probs.shape[-1]))
    drop = (probs <= sorted_probs[last_below]) & (probs < sorted_probs[-1])
    return jnp.where(drop, FILTERED_LOGIT, logits)


def top_k_filter(logits: jax.Array, k: int) -> jax.Array:
    """Keep the ``k`` largest logits (ties with the k-th kept), the rest to -inf."""
    kth = jax.lax.top_k(logits, k)[0][-1]
    return jnp.where(logits < kth, -jnp.inf, logits)


def filter_logits(logits: jax.Array, cdf: float | None, top_k: int | None) -> jax.Array:
    """Apply TT's filters in TT's order: cdf first, then top-k."""
    if cdf is not None:
        logits = cdf_filter(logits, cdf)
    if top_k is not None:
        logits = top_k_filter(logits, top_k)
    return logits


def sample_token(key: jax.Array, logits: jax.Array, cdf: float | None, top_k: int | None,
                 temperature: float = 1.0) -> jax.Array:
    """Draw one class from ``softmax(filter(logits / temperature))``; int32 ``[]``."""
    filtered = filter_logits(logits / temperature, cdf, top_k)
    return jax.random.categorical(key, filtered).astype(jnp.int32)

"""The Trajectory-Transformer GPT in Flax: the full forward, for training and as the decode's reference.

Architecture (Janner et al. 2021): per-column token offsets with one shared stop id, learned absolute
positions counted from the window start, pre-LayerNorm blocks ``x + attn(ln1(x))``, ``x + mlp(ln2(x))`` with
exact-erf GELU, a causal mask that also hides every value column from all queries, and one output head per
transition column: the logits at window position ``p`` (which predict token ``p + 1``) come from
``head[p mod T]``.

The KV-cached decode the planner runs is :mod:`wsts_jax.model.decode`, on the same parameters.

Shapes: ``L`` window length (<= block size), ``D`` width, ``H`` heads, ``Dh = D / H``, ``K = n_bins + 1`` classes
per head.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import linen as nn

from wsts_jax.configs import ModelConfig
from wsts_jax.types import TokenLayout

_INIT = nn.initializers.normal(stddev=0.02)


def layout_of(config: ModelConfig) -> TokenLayout:
    return TokenLayout(obs_dim=config.obs_dim, act_dim=config.act_dim, n_bins=config.n_bins)


def attention_mask(layout: TokenLayout, n_queries: int, n_keys: int, query_offset: int = 0) -> jax.Array:
    """Boolean ``[n_queries, n_keys]``: key ``j`` is visible to query ``i`` iff ``j <= i`` and ``j`` is no
    value column. Positions count from an aligned window start; queries start at ``query_offset``."""
    q = jnp.arange(n_queries)[:, None] + query_offset
    k = jnp.arange(n_keys)[None, :]
    return (k <= q) & ~layout.is_value_position(k)


LN_EPS = 1e-5  # every LayerNorm's epsilon, TT's (also in the decode's folded LayerNorm matmuls)


def attend(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array, dropout=None) -> jax.Array:
    """Causal self-attention of a window: q ``[..., Q, H, Dh]``, k/v ``[..., S, H, Dh]``, mask ``[..., Q, S]`` ->
    ``[..., Q, D]``; ``dropout`` (training) is applied to the attention weights."""
    scale = 1.0 / jnp.sqrt(jnp.asarray(q.shape[-1], jnp.float32)).astype(q.dtype)
    scores = jnp.einsum("...qhd,...khd->...hqk", q * scale, k)
    scores = jnp.where(mask[..., None, :, :], scores.astype(jnp.float32), jnp.finfo(jnp.float32).min)
    probs = jax.nn.softmax(scores, axis=-1).astype(v.dtype)
    if dropout is not None:
        probs = dropout(probs)
    out = jnp.einsum("...hqk,...khd->...qhd", probs, v)
    return out.reshape(*out.shape[:-2], -1)


class Block(nn.Module):
    """One pre-LayerNorm transformer block."""

    config: ModelConfig

    def setup(self):
        cfg = self.config
        dtype = jnp.dtype(cfg.dtype)
        dense = lambda n: nn.Dense(n, kernel_init=_INIT, dtype=dtype)  # noqa: E731
        self.ln1 = nn.LayerNorm(epsilon=LN_EPS, dtype=dtype)
        self.ln2 = nn.LayerNorm(epsilon=LN_EPS, dtype=dtype)
        self.query, self.key, self.value, self.proj = (dense(cfg.n_embd) for _ in range(4))
        self.fc = dense(4 * cfg.n_embd)
        self.fc_out = dense(cfg.n_embd)
        self.attn_drop = nn.Dropout(cfg.dropout)
        self.resid_drop = nn.Dropout(cfg.dropout)

    def _heads(self, x: jax.Array) -> jax.Array:
        """``[..., D] -> [..., H, Dh]``."""
        return x.reshape(*x.shape[:-1], self.config.n_head, -1)

    def __call__(self, x: jax.Array, mask: jax.Array, deterministic: bool = True):
        """Full forward. x ``[..., L, D]``, mask ``[L, L]`` -> (x ``[..., L, D]``, k, v ``[..., L, H, Dh]``)."""
        h = self.ln1(x)
        q, k, v = (self._heads(f(h)) for f in (self.query, self.key, self.value))
        drop = lambda p: self.attn_drop(p, deterministic=deterministic)  # noqa: E731
        attn = self.proj(attend(q, k, v, mask, drop))
        x = x + self.resid_drop(attn, deterministic=deterministic)
        h = self.fc_out(nn.gelu(self.fc(self.ln2(x)), approximate=False))
        return x + self.resid_drop(h, deterministic=deterministic), k, v


class GPT(nn.Module):
    """TT's GPT over raw per-column bin ids (``0 .. n_bins``; ``n_bins`` = stop).

    The full forward, for training and as the reference; planning decodes with :mod:`wsts_jax.model.decode`
    (KV-cached, on the same parameters)."""

    config: ModelConfig

    def setup(self):
        cfg = self.config
        self.layout = layout_of(cfg)
        self.tok_emb = nn.Embed(self.layout.vocab_size, cfg.n_embd, embedding_init=_INIT)
        self.pos_emb = self.param("pos_emb", _INIT, (cfg.block_size, cfg.n_embd))
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = [Block(cfg, name=f"block_{i}") for i in range(cfg.n_layer)]
        self.ln_f = nn.LayerNorm(epsilon=LN_EPS, dtype=jnp.dtype(cfg.dtype))
        self.head = self.param(
            "head", _INIT, (self.layout.transition_dim, cfg.n_embd, self.layout.n_classes)
        )

    def _embed(self, tokens: jax.Array, positions: jax.Array) -> jax.Array:
        """tokens ``[..., L]`` raw ids at window ``positions [L]`` -> ``[..., L, D]``."""
        ids = jnp.where(
            tokens == self.layout.stop_token,
            self.layout.vocab_size - 1,
            tokens + self.layout.column_of(positions) * self.layout.n_bins,
        )
        x = self.tok_emb(ids) + self.pos_emb[positions]
        return x.astype(jnp.dtype(self.config.dtype))

    def _logits(self, x: jax.Array, positions: jax.Array) -> jax.Array:
        """x ``[..., L, D]`` -> float32 logits ``[..., L, K]`` with the head of each position's column."""
        heads = self.head[self.layout.column_of(positions)].astype(x.dtype)  # [L, D, K]
        return jnp.einsum("...ld,ldk->...lk", self.ln_f(x), heads).astype(jnp.float32)

    def forward(self, tokens: jax.Array, deterministic: bool = True):
        """Full forward. tokens ``[..., L]`` -> (logits ``[..., L, K]``, keys, values: one ``[..., L, H, Dh]``
        per layer; :func:`wsts_jax.model.decode.cache_from_layers` makes them a decode cache)."""
        length = tokens.shape[-1]
        if length > self.config.block_size:
            raise ValueError(f"window of {length} tokens exceeds the block size {self.config.block_size}")
        positions = jnp.arange(length)
        mask = attention_mask(self.layout, length, length)
        x = self.drop(self._embed(tokens, positions), deterministic=deterministic)
        ks, vs = [], []
        for block in self.blocks:
            x, k, v = block(x, mask, deterministic)
            ks.append(k)
            vs.append(v)
        return self._logits(x, positions), ks, vs

    def __call__(self, tokens: jax.Array, deterministic: bool = True) -> jax.Array:
        """tokens ``[..., L]`` raw ids -> logits ``[..., L, K]`` (training and reference path)."""
        return self.forward(tokens, deterministic)[0]


def init_params(config: ModelConfig, key: jax.Array):
    """Random parameters for ``config`` (a dummy window of the block size)."""
    model = GPT(config)
    tokens = jnp.zeros((1, config.block_size), jnp.int32)
    return model.init({"params": key}, tokens)["params"]

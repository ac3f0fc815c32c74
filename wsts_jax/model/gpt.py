"""The Trajectory-Transformer GPT in Flax: full forward for training, KV-cached decode for planning.

Architecture (Janner et al. 2021): per-column token offsets with one shared stop id, learned absolute
positions counted from the window start, pre-LayerNorm blocks ``x + attn(ln1(x))``, ``x + mlp(ln2(x))`` with
exact-erf GELU, a causal mask that also hides every value column from all queries, and one output head per
transition column: the logits at window position ``p`` (which predict token ``p + 1``) come from
``head[p mod T]``.

Shapes: ``L`` window length (<= block size), ``D`` width, ``H`` heads, ``Dh = D / H``, ``C`` cache capacity,
``K = n_bins + 1`` classes per head.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import linen as nn
from flax import struct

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


@struct.dataclass
class DecodeCache:
    """Keys and values of every layer for one stream's window.

    Attributes:
      k: ``[n_layer, C, H, Dh]`` keys, slot ``j`` holds window position ``j``.
      v: ``[n_layer, C, H, Dh]`` values.
    """

    k: jax.Array
    v: jax.Array


class Block(nn.Module):
    """One pre-LayerNorm transformer block."""

    config: ModelConfig

    def setup(self):
        cfg = self.config
        dtype = jnp.dtype(cfg.dtype)
        dense = lambda n: nn.Dense(n, kernel_init=_INIT, dtype=dtype)  # noqa: E731
        self.ln1 = nn.LayerNorm(epsilon=1e-5, dtype=dtype)
        self.ln2 = nn.LayerNorm(epsilon=1e-5, dtype=dtype)
        self.query, self.key, self.value, self.proj = (dense(cfg.n_embd) for _ in range(4))
        self.fc = dense(4 * cfg.n_embd)
        self.fc_out = dense(cfg.n_embd)
        self.attn_drop = nn.Dropout(cfg.dropout)
        self.resid_drop = nn.Dropout(cfg.dropout)

    def _heads(self, x: jax.Array) -> jax.Array:
        """``[..., D] -> [..., H, Dh]``."""
        return x.reshape(*x.shape[:-1], self.config.n_head, -1)

    def _attend(self, q, k, v, mask, deterministic: bool) -> jax.Array:
        """q ``[..., Q, H, Dh]``, k/v ``[..., S, H, Dh]``, mask ``[..., Q, S]`` -> ``[..., Q, D]``."""
        scale = 1.0 / jnp.sqrt(jnp.asarray(q.shape[-1], jnp.float32)).astype(q.dtype)
        scores = jnp.einsum("...qhd,...khd->...hqk", q * scale, k)
        scores = jnp.where(mask[..., None, :, :], scores.astype(jnp.float32), jnp.finfo(jnp.float32).min)
        probs = jax.nn.softmax(scores, axis=-1).astype(v.dtype)
        probs = self.attn_drop(probs, deterministic=deterministic)
        out = jnp.einsum("...hqk,...khd->...qhd", probs, v)
        return out.reshape(*out.shape[:-2], -1)

    def _mlp(self, x: jax.Array, deterministic: bool) -> jax.Array:
        h = self.fc_out(nn.gelu(self.fc(self.ln2(x)), approximate=False))
        return x + self.resid_drop(h, deterministic=deterministic)

    def __call__(self, x: jax.Array, mask: jax.Array, deterministic: bool = True):
        """Full forward. x ``[..., L, D]``, mask ``[L, L]`` -> (x ``[..., L, D]``, k, v ``[..., L, H, Dh]``)."""
        h = self.ln1(x)
        q, k, v = (self._heads(f(h)) for f in (self.query, self.key, self.value))
        attn = self.proj(self._attend(q, k, v, mask, deterministic))
        x = x + self.resid_drop(attn, deterministic=deterministic)
        return self._mlp(x, deterministic), k, v

    def decode(self, x: jax.Array, position: jax.Array, k_cache: jax.Array, v_cache: jax.Array,
               key_mask: jax.Array):
        """One token. x ``[D]`` at window ``position``; caches ``[C, H, Dh]``; key_mask ``[C]``.

        Writes this token's key/value into slot ``position`` and attends over the visible slots.
        Returns (x ``[D]``, k_cache, v_cache).
        """
        h = self.ln1(x)
        q, k, v = (self._heads(f(h)) for f in (self.query, self.key, self.value))  # [H, Dh] each
        k_cache = jax.lax.dynamic_update_slice(k_cache, k[None].astype(k_cache.dtype), (position, 0, 0))
        v_cache = jax.lax.dynamic_update_slice(v_cache, v[None].astype(v_cache.dtype), (position, 0, 0))
        attn = self._attend(q[None], k_cache, v_cache, key_mask[None], deterministic=True)[0]
        x = x + self.proj(attn)
        return self._mlp(x, deterministic=True), k_cache, v_cache


class GPT(nn.Module):
    """TT's GPT over raw per-column bin ids (``0 .. n_bins``; ``n_bins`` = stop)."""

    config: ModelConfig

    def setup(self):
        cfg = self.config
        self.layout = layout_of(cfg)
        self.tok_emb = nn.Embed(self.layout.vocab_size, cfg.n_embd, embedding_init=_INIT)
        self.pos_emb = self.param("pos_emb", _INIT, (cfg.block_size, cfg.n_embd))
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = [Block(cfg, name=f"block_{i}") for i in range(cfg.n_layer)]
        self.ln_f = nn.LayerNorm(epsilon=1e-5, dtype=jnp.dtype(cfg.dtype))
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
        """Full forward. tokens ``[..., L]`` -> (logits ``[..., L, K]``, DecodeCache with ``C = L``)."""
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
        # [..., L, H, Dh] per layer -> [..., n_layer, L, H, Dh]
        cache = DecodeCache(k=jnp.stack(ks, axis=-4), v=jnp.stack(vs, axis=-4))
        return self._logits(x, positions), cache

    def __call__(self, tokens: jax.Array, deterministic: bool = True) -> jax.Array:
        """tokens ``[..., L]`` raw ids -> logits ``[..., L, K]`` (training and reference path)."""
        return self.forward(tokens, deterministic)[0]

    def decode(self, token: jax.Array, position: jax.Array, cache: DecodeCache):
        """Append one raw token at window ``position`` of a single stream.

        token ``[]`` int, position ``[]`` int (< cache capacity C), cache ``[n_layer, C, H, Dh]``.
        Returns (logits ``[K]`` predicting the token at ``position + 1``, updated cache).
        """
        capacity = cache.k.shape[-3]
        slots = jnp.arange(capacity)
        key_mask = (slots <= position) & ~self.layout.is_value_position(slots)
        x = self._embed(token[None], position[None])[0]
        ks, vs = [], []
        for i, block in enumerate(self.blocks):
            x, k, v = block.decode(x, position, cache.k[i], cache.v[i], key_mask)
            ks.append(k)
            vs.append(v)
        logits = self._logits(x[None], position[None])[0]
        return logits, DecodeCache(k=jnp.stack(ks), v=jnp.stack(vs))


def init_params(config: ModelConfig, key: jax.Array):
    """Random parameters for ``config`` (a dummy window of the block size)."""
    model = GPT(config)
    tokens = jnp.zeros((1, config.block_size), jnp.int32)
    return model.init({"params": key}, tokens)["params"]

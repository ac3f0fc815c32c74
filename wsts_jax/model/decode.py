"""The GPT's KV-cached decode, for planning: explicit decode weights, a window's encode, one token's decode.

:func:`prepare_decode` turns the GPT's parameters into :class:`DecodeWeights` once per plan (the planner's
``Decoder.prepare``); :func:`encode`, :func:`decode` and :func:`decode_branch` are pure functions of them. They
compute what :class:`~wsts_jax.model.gpt.GPT`'s full forward computes, one stream at a time (vmap for more): the
same flax layers applied to the same weights, the same mask (the slow twin in ``tests/test_model.py``). The
weights also hold two forms of the matmuls for speed (one QKV matmul; each LayerNorm folded into the matmul after
it, :func:`folded_norm_dense`); ``DecodeWeights.fold`` says whether the decode uses the folded form.

Shapes: ``L`` window length (<= block size), ``D`` width, ``H`` heads, ``Dh = D / H``, ``C`` cache capacity,
``K = n_bins + 1`` classes per head, ``T`` columns of a transition, ``V`` the vocabulary.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import linen as nn
from flax import struct

from wsts_jax.configs import ModelConfig
from wsts_jax.model.gpt import LN_EPS, attend, attention_mask, layout_of


class Dense(NamedTuple):
    """``x @ kernel + bias``: kernel ``[I, O]``, bias ``[O]``."""

    kernel: jax.Array
    bias: jax.Array


class Norm(NamedTuple):
    """A LayerNorm's ``scale`` and ``bias``, ``[D]`` each."""

    scale: jax.Array
    bias: jax.Array


class FoldedNorm(NamedTuple):
    """``LayerNorm(x) @ W + b`` as one matmul (:func:`folded_norm_dense`), for a LayerNorm of ``scale``,
    ``bias_ln``: kernel ``[D, O]`` = ``diag(scale) W``, colsum ``[O]`` = ``1ᵀ kernel``, bias ``[O]`` =
    ``bias_ln W + b``."""

    kernel: jax.Array
    colsum: jax.Array
    bias: jax.Array


@struct.dataclass
class BlockWeights:
    """One transformer block's weights for the decode.

    Attributes:
      ln1: Norm ``[D]`` before the attention.
      qkv: Dense ``[D, 3D]``, the query, key and value projections side by side (columns ``[q | k | v]``).
      ln1_qkv: FoldedNorm ``[D, 3D]``, ``ln1`` folded into ``qkv``.
      proj: Dense ``[D, D]``, the attention's output projection.
      ln2: Norm ``[D]`` before the MLP.
      fc: Dense ``[D, 4D]``, the MLP's first matmul.
      ln2_fc: FoldedNorm ``[D, 4D]``, ``ln2`` folded into ``fc``.
      fc_out: Dense ``[4D, D]``, the MLP's second matmul.
    """

    ln1: Norm
    qkv: Dense
    ln1_qkv: FoldedNorm
    proj: Dense
    ln2: Norm
    fc: Dense
    ln2_fc: FoldedNorm
    fc_out: Dense


@struct.dataclass
class DecodeWeights:
    """Everything the decode reads of a GPT, made by :func:`prepare_decode`.

    Attributes:
      tok_emb: ``[V, D]`` token embeddings (model ids, ``TokenLayout.to_model_ids``).
      pos_emb: ``[block_size, D]`` position embeddings, counted from the window start.
      blocks: ``n_layer`` :class:`BlockWeights`, first block first.
      ln_f: Norm ``[D]``, the final LayerNorm.
      head: ``[T, D, K]`` one output head per transition column.
      config: (static) the model's sizes and compute dtype.
      fold: (static) the one-token decode and every MLP use the folded LayerNorm matmuls (``ln1_qkv``,
        ``ln2_fc``; fewer kernels per token); ``False``: the LayerNorms and matmuls themselves, the same function
        up to rounding (the reference the fold is checked against).
    """

    tok_emb: jax.Array
    pos_emb: jax.Array
    blocks: tuple[BlockWeights, ...]
    ln_f: Norm
    head: jax.Array
    config: ModelConfig = struct.field(pytree_node=False)
    fold: bool = struct.field(pytree_node=False, default=True)


@struct.dataclass
class DecodeCache:
    """Keys and values of every layer for one stream's window.

    Head-major, so that a single query attends with plain batched matmuls over (head) with no transposed copy
    of the cache, and a token's write is one in-place dynamic update of the stacked buffer.

    Attributes:
      k: ``[n_layer, H, C, Dh]`` keys, slot ``j`` holds window position ``j``.
      v: ``[n_layer, H, C, Dh]`` values.
    """

    k: jax.Array
    v: jax.Array


@struct.dataclass
class BranchCache:
    """The few tokens a candidate adds on top of its beam's (shared, read-only) :class:`DecodeCache`.

    During expansion ``E`` candidates share one beam's window; each keeps only its own new keys/values.

    Attributes:
      k: ``[n_layer, H, S, Dh]`` keys; slot ``j`` holds window position ``start + j``.
      v: ``[n_layer, H, S, Dh]`` values.
      start: ``[]`` int, the window position of slot 0 (the beam's length when the branch was made).
    """

    k: jax.Array
    v: jax.Array
    start: jax.Array


def prepare_decode(params, config: ModelConfig, fold: bool = True) -> DecodeWeights:
    """The GPT's parameters (the flax tree of :func:`~wsts_jax.model.gpt.init_params`) as :class:`DecodeWeights`;
    the fused QKV and folded LayerNorm weights are made here. Run it once per plan, outside the planner's loops
    (the decoder's ``prepare``); ``params`` is not modified."""
    blocks = []
    for i in range(config.n_layer):
        p = params[f"block_{i}"]
        dense = lambda name, p=p: Dense(p[name]["kernel"], p[name]["bias"])  # noqa: E731
        norm = lambda name, p=p: Norm(p[name]["scale"], p[name]["bias"])  # noqa: E731
        parts = [p[name] for name in ("query", "key", "value")]
        qkv = Dense(jnp.concatenate([q["kernel"] for q in parts], axis=-1),
                    jnp.concatenate([q["bias"] for q in parts], axis=-1))
        ln1, ln2, fc = norm("ln1"), norm("ln2"), dense("fc")
        blocks.append(BlockWeights(ln1=ln1, qkv=qkv, ln1_qkv=fold_norm(ln1, qkv), proj=dense("proj"), ln2=ln2,
                                   fc=fc, ln2_fc=fold_norm(ln2, fc), fc_out=dense("fc_out")))
    return DecodeWeights(tok_emb=params["tok_emb"]["embedding"], pos_emb=params["pos_emb"], blocks=tuple(blocks),
                         ln_f=Norm(params["ln_f"]["scale"], params["ln_f"]["bias"]), head=params["head"],
                         config=config, fold=fold)


def fold_norm(norm: Norm, dense: Dense) -> FoldedNorm:
    """``LayerNorm(x) @ W + b`` as :class:`FoldedNorm` weights: ``W' = diag(scale) W``, ``c = 1ᵀW'``,
    ``b' = bias_ln W + b``."""
    folded = norm.scale[:, None] * dense.kernel
    return FoldedNorm(kernel=folded, colsum=folded.sum(axis=0), bias=norm.bias @ dense.kernel + dense.bias)


def folded_norm_dense(w: FoldedNorm, x: jax.Array) -> jax.Array:
    """``LayerNorm(x) @ W + b`` with the LayerNorm folded into the matmul: x ``[..., D]`` -> ``[..., O]``.

    ``LN(x) W + b = rsqrt(var + eps) * (x W' - mean * c) + b'`` (:func:`fold_norm`). The normalisation becomes an
    epilogue of the matmul that XLA fuses with it, instead of a kernel of its own before it. The same function up
    to rounding: the subtraction after the matmul loses ``~|mean| / std`` times more relative precision. So the
    matmul, the statistics and the epilogue run in float32 whatever the model's dtype (a bf16 model's input is
    exact in float32, and only the output is rounded to bf16; a bf16 matmul of the uncentred input would lose
    too much to the subtraction). Where the device runs float32 matmuls in TF32 (GPUs, by default) the weights
    are rounded to 10 bits there, for float32 and bf16 models alike.
    """
    f32 = jnp.float32
    xf = x.astype(f32)  # statistics and epilogue in float32, as flax's LayerNorm computes its statistics
    mean = jnp.mean(xf, axis=-1, keepdims=True)
    var = jnp.maximum(jnp.mean(jnp.square(xf), axis=-1, keepdims=True) - jnp.square(mean), 0.0)
    y = jnp.matmul(xf, w.kernel.astype(f32)) - mean * w.colsum
    out = jax.lax.rsqrt(var + LN_EPS) * y + w.bias
    return out.astype(x.dtype)


# ---- the layers, as the full forward's flax layers compute them ------------------------------------------------


def _dtype(w: DecodeWeights):
    return jnp.dtype(w.config.dtype)


def _norm(w: DecodeWeights, p: Norm, x: jax.Array) -> jax.Array:
    """Flax's LayerNorm of the GPT (its epsilon and compute dtype) with the weights ``p``."""
    return nn.LayerNorm(epsilon=LN_EPS, dtype=_dtype(w)).apply({"params": p._asdict()}, x)


def _dense(w: DecodeWeights, p: Dense, x: jax.Array) -> jax.Array:
    """Flax's Dense of the GPT (its compute dtype) with the weights ``p``."""
    return nn.Dense(p.kernel.shape[-1], dtype=_dtype(w)).apply({"params": p._asdict()}, x)


def _heads(w: DecodeWeights, x: jax.Array) -> jax.Array:
    """``[..., D] -> [..., H, Dh]``."""
    return x.reshape(*x.shape[:-1], w.config.n_head, -1)


def _split_qkv(w: DecodeWeights, qkv: jax.Array):
    """``[..., 3D]`` (columns ``[q | k | v]``) -> q, k, v ``[..., H, Dh]``."""
    return tuple(_heads(w, t) for t in jnp.split(qkv, 3, axis=-1))


def _qkv_part(p: Dense, part: int) -> Dense:
    """The query (0), key (1) or value (2) projection of a fused QKV Dense ``[D, 3D]``: ``[D, D]``."""
    d = p.kernel.shape[0]
    return Dense(p.kernel[:, part * d:(part + 1) * d], p.bias[part * d:(part + 1) * d])


def _qkv_one(w: DecodeWeights, b: BlockWeights, x: jax.Array):
    """One token's q, k, v ``[H, Dh]`` from x ``[D]``: one (folded) matmul."""
    if w.fold:
        return _split_qkv(w, folded_norm_dense(b.ln1_qkv, x))
    return _split_qkv(w, _fused(b.qkv, _norm(w, b.ln1, x)))


def _fused(p: Dense, h: jax.Array) -> jax.Array:
    """``h @ kernel + bias`` in ``h``'s dtype: h ``[..., D]`` -> ``[..., O]``."""
    return h @ p.kernel.astype(h.dtype) + p.bias.astype(h.dtype)


def _mlp(w: DecodeWeights, b: BlockWeights, x: jax.Array) -> jax.Array:
    """``x + fc_out(gelu(fc(ln2(x))))``: x ``[..., D]`` -> ``[..., D]``."""
    hidden = folded_norm_dense(b.ln2_fc, x) if w.fold else _dense(w, b.fc, _norm(w, b.ln2, x))
    return x + _dense(w, b.fc_out, nn.gelu(hidden, approximate=False))


def _finish(w: DecodeWeights, b: BlockWeights, x: jax.Array, attn: jax.Array) -> jax.Array:
    """The rest of a block after the attention: x ``[..., D]``, attn ``[..., D]`` -> ``[..., D]``."""
    return _mlp(w, b, x + _dense(w, b.proj, attn.astype(x.dtype)))


def _block(w: DecodeWeights, b: BlockWeights, x: jax.Array, mask: jax.Array):
    """A block over a whole window (no dropout). x ``[L, D]``, mask ``[L, L]`` -> (x ``[L, D]``, k, v
    ``[L, H, Dh]``)."""
    q, k, v = _split_qkv(w, _fused(b.qkv, _norm(w, b.ln1, x)))
    return _mlp(w, b, x + _dense(w, b.proj, attend(q, k, v, mask))), k, v


def _block_last_query(w: DecodeWeights, b: BlockWeights, x: jax.Array, index: jax.Array, mask: jax.Array):
    """A block's keys and values over the whole window, but its output only at row ``index``: what an encode
    needs of the last block (every key/value for the cache, one row for the logits).

    x ``[S, D]``, index ``[]``, mask ``[S, S]`` -> (x ``[D]`` at ``index``, k, v ``[S, H, Dh]``).
    """
    h = _norm(w, b.ln1, x)
    k, v = (_heads(w, _dense(w, _qkv_part(b.qkv, i), h)) for i in (1, 2))
    q = _heads(w, _dense(w, _qkv_part(b.qkv, 0), jax.lax.dynamic_index_in_dim(h, index, keepdims=False)))
    row_mask = jax.lax.dynamic_index_in_dim(mask, index, keepdims=False)
    attn = attend_one(q, [(jnp.swapaxes(k, 0, 1), jnp.swapaxes(v, 0, 1), row_mask)], "dot")
    return _finish(w, b, jax.lax.dynamic_index_in_dim(x, index, keepdims=False), attn), k, v


def _embed(w: DecodeWeights, tokens: jax.Array, positions: jax.Array) -> jax.Array:
    """Raw tokens ``[L]`` at window ``positions [L]`` -> ``[L, D]`` (as the GPT embeds them)."""
    layout = layout_of(w.config)
    ids = jnp.where(tokens == layout.stop_token, layout.vocab_size - 1,
                    tokens + layout.column_of(positions) * layout.n_bins)
    x = jnp.take(w.tok_emb, ids, axis=0) + w.pos_emb[positions]
    return x.astype(_dtype(w))


def _logits(w: DecodeWeights, x: jax.Array, positions: jax.Array) -> jax.Array:
    """x ``[L, D]`` -> float32 logits ``[L, K]`` with the head of each position's column."""
    heads = w.head[layout_of(w.config).column_of(positions)].astype(x.dtype)  # [L, D, K]
    return jnp.einsum("...ld,ldk->...lk", _norm(w, w.ln_f, x), heads).astype(jnp.float32)


# ---- attention of one query --------------------------------------------------------------------------------


class OwnKey(NamedTuple):
    """The decoded token's own key and value, and where it attends to them.

    Attributes:
      k, v: ``[H, Dh]`` this token's key and value (not yet in any cache).
      segment: which segment's slot ``slot`` the token will be written to.
      slot: ``[]`` int, that slot (its stale contents are never read).
      visible: ``[]`` bool, whether the token attends to itself (not for a value column).
    """

    k: jax.Array
    v: jax.Array
    segment: int
    slot: jax.Array
    visible: jax.Array


def attend_one(q: jax.Array, segments, attention: str, own: OwnKey | None = None) -> jax.Array:
    """Attention of one query over key/value segments that share one softmax.

    q ``[H, Dh]``; segments: ``(k [H, S_i, Dh], v [H, S_i, Dh], mask [S_i])`` tuples; ``own``: the token's own
    key and value, attended to as if already written to its slot. ``attention="dot"`` uses batched matmuls
    (float32 accumulation) and a one-slot segment of its own for ``own``; ``"reduce"`` multiply-reduce passes in
    float32, with ``own`` selected into its slot on the fly (no extra segment: XLA keeps the whole attention in
    one fusion). Returns float32 ``[H * Dh]``.
    """
    if attention not in ("dot", "reduce"):
        raise ValueError(f"unknown decode attention {attention!r}: expected 'dot' or 'reduce'")
    f32 = jnp.float32
    q = q.astype(f32) / jnp.sqrt(jnp.asarray(q.shape[-1], f32))
    segments = list(segments)
    if own is not None and attention == "dot":
        segments.append((own.k[:, None], own.v[:, None], own.visible[None]))
    elif own is not None:
        k, v, mask = segments[own.segment]
        here = jnp.arange(k.shape[-2]) == own.slot  # [S]
        k = jnp.where(here[None, :, None], own.k[:, None, :].astype(f32), k.astype(f32))
        v = jnp.where(here[None, :, None], own.v[:, None, :].astype(f32), v.astype(f32))
        segments[own.segment] = (k, v, jnp.where(here, own.visible, mask))
    scores = []
    for k, _, mask in segments:
        if attention == "dot" and k.shape[-2] > 1:
            s = jnp.einsum("hd,hsd->hs", q.astype(k.dtype), k, preferred_element_type=f32)
        else:
            s = jnp.sum(q[:, None, :] * k.astype(f32), axis=-1)
        scores.append(jnp.where(mask[None, :], s, jnp.finfo(f32).min))
    probs = jax.nn.softmax(jnp.concatenate(scores, axis=-1), axis=-1)  # [H, sum S_i]
    out, offset = 0.0, 0
    for _, v, _ in segments:
        p = probs[:, offset: offset + v.shape[-2]]
        offset += v.shape[-2]
        if attention == "dot" and v.shape[-2] > 1:
            out = out + jnp.einsum("hs,hsd->hd", p.astype(v.dtype), v, preferred_element_type=f32)
        else:
            out = out + jnp.sum(p[..., None] * v.astype(f32), axis=-2)
    return out.reshape(-1)


# ---- caches --------------------------------------------------------------------------------------------------


def cache_from_layers(ks: list[jax.Array], vs: list[jax.Array], capacity: int | None = None) -> DecodeCache:
    """Every layer's keys and values ``[..., S, H, Dh]`` (the full forward's, ``GPT.forward``) -> a
    :class:`DecodeCache` ``[..., n_layer, H, capacity, Dh]`` (default ``capacity = S``; slots past ``S`` zero)."""

    def head_major(xs):
        out = jnp.swapaxes(jnp.stack(xs, axis=-4), -3, -2)
        extra = (capacity or out.shape[-2]) - out.shape[-2]
        return jnp.pad(out, [(0, 0)] * (out.ndim - 2) + [(0, extra), (0, 0)]) if extra else out

    return DecodeCache(k=head_major(ks), v=head_major(vs))


def new_branch(cache: DecodeCache, start: jax.Array, n_slots: int) -> BranchCache:
    """An empty :class:`BranchCache` of ``n_slots`` slots over ``cache`` (single stream), starting at window
    position ``start``."""
    shape = cache.k.shape[:-2] + (n_slots, cache.k.shape[-1])
    zeros = jnp.zeros(shape, cache.k.dtype)
    return BranchCache(k=zeros, v=zeros, start=jnp.asarray(start, jnp.int32))


def _write_token(cache, k: jax.Array, v: jax.Array, slot: jax.Array):
    """Write one token's keys and values of every layer, ``[n_layer, H, Dh]`` each, into slot ``slot`` of a
    :class:`DecodeCache` or :class:`BranchCache` (``[n_layer, H, S, Dh]``): one in-place update per tensor."""
    write = lambda buf, new: jax.lax.dynamic_update_slice(  # noqa: E731
        buf, new[:, :, None].astype(buf.dtype), (0, 0, slot, 0))
    return cache.replace(k=write(cache.k, k), v=write(cache.v, v))


# ---- the decode ----------------------------------------------------------------------------------------------


def encode(w: DecodeWeights, tokens: jax.Array, length: jax.Array, capacity: int | None = None):
    """What a planner needs from a window: the logits predicting token ``length`` and the KV cache.

    The full forward's logits at row ``length - 1`` and its keys and values, for less work: the last block
    computes its keys and values for every position but its attention and MLP only at ``length - 1``.

    tokens ``[S]`` one stream (vmap for more), length ``[]`` in ``1..S`` (traced, so not checked: outside
    that range the logits are wrong, silently); ``capacity`` (``>= S``, default ``S``): slots of the returned
    cache, those past ``S`` zero. Returns (logits ``[K]``, DecodeCache ``[n_layer, H, capacity, Dh]``).
    """
    size = tokens.shape[-1]
    capacity = size if capacity is None else capacity
    if tokens.ndim != 1:
        raise ValueError(f"encode takes one stream of tokens [S], got shape {tokens.shape}: vmap it")
    if not 0 < size <= w.config.block_size or capacity < size:
        raise ValueError(f"encode of {size} tokens into {capacity} slots: need 1 <= tokens <= capacity and "
                         f"tokens <= the block size {w.config.block_size}")
    positions = jnp.arange(size)
    mask = attention_mask(layout_of(w.config), size, size)
    x = _embed(w, tokens, positions)
    ks, vs = [], []
    for b in w.blocks[:-1]:
        x, k, v = _block(w, b, x, mask)
        ks.append(k)
        vs.append(v)
    last = jnp.asarray(length, jnp.int32) - 1
    x, k, v = _block_last_query(w, w.blocks[-1], x, last, mask)
    ks.append(k)
    vs.append(v)
    return _logits(w, x[None], last[None])[0], cache_from_layers(ks, vs, capacity)


def decode(w: DecodeWeights, token: jax.Array, position: jax.Array, cache: DecodeCache, attention: str = "dot"):
    """Append one raw token at window ``position`` of a single stream.

    token ``[]`` int, position ``[]`` int (< cache capacity C), cache ``[n_layer, H, C, Dh]``; ``attention``
    picks the decode attention kernel (:func:`attend_one`). Every block attends over the cache's earlier slots
    plus the token's own key (unless ``position`` is a value column), under one softmax; the keys and values of
    all layers are then written into slot ``position`` at once (one in-place update per tensor, not one per
    layer). Returns (logits ``[K]`` predicting the token at ``position + 1``, updated cache).
    """
    layout = layout_of(w.config)
    slots = jnp.arange(cache.k.shape[-2])
    key_mask = (slots < position) & ~layout.is_value_position(slots)
    self_visible = ~layout.is_value_position(position)
    x = _embed(w, token[None], position[None])[0]
    ks, vs = [], []
    for i, b in enumerate(w.blocks):
        q, k, v = _qkv_one(w, b, x)
        own = OwnKey(k, v, 0, position, self_visible)
        x = _finish(w, b, x, attend_one(q, [(cache.k[i], cache.v[i], key_mask)], attention, own))
        ks.append(k)
        vs.append(v)
    cache = _write_token(cache, jnp.stack(ks), jnp.stack(vs), position)
    return _logits(w, x[None], position[None])[0], cache


def decode_branch(w: DecodeWeights, token: jax.Array, position: jax.Array, base: DecodeCache, branch: BranchCache,
                  attention: str = "dot"):
    """Append one raw token at window ``position`` of a candidate that branched off ``base``.

    The base cache holds the beam's window up to ``branch.start`` and is only read; the branch holds the
    candidate's tokens from ``branch.start`` on. Every block attends over the base slots before
    ``branch.start``, the branch's earlier slots and (unless ``position`` is a value column) the token's own key,
    as if already in its branch slot, under one softmax; all layers are written at once. The same result as
    :func:`decode` on the merged cache. Returns (logits ``[K]``, updated branch).
    """
    layout = layout_of(w.config)
    base_slots = jnp.arange(base.k.shape[-2])
    base_mask = (base_slots < branch.start) & ~layout.is_value_position(base_slots)
    branch_pos = branch.start + jnp.arange(branch.k.shape[-2])
    branch_mask = (branch_pos < position) & ~layout.is_value_position(branch_pos)
    self_visible = ~layout.is_value_position(position)
    x = _embed(w, token[None], position[None])[0]
    ks, vs = [], []
    slot = position - branch.start  # this token's branch slot
    for i, b in enumerate(w.blocks):
        q, k, v = _qkv_one(w, b, x)
        own = OwnKey(k, v, 1, slot, self_visible)
        segments = [(base.k[i], base.v[i], base_mask), (branch.k[i], branch.v[i], branch_mask)]
        x = _finish(w, b, x, attend_one(q, segments, attention, own))
        ks.append(k)
        vs.append(v)
    branch = _write_token(branch, jnp.stack(ks), jnp.stack(vs), slot)
    return _logits(w, x[None], position[None])[0], branch

"""One fused kernel for a KV-cached decode step through every transformer block (Pallas, Triton backend).

The XLA decode launches a dozen small kernels per block and token (layer norms, the q/k/v/proj/MLP matmuls,
attention, residuals). At planning batch sizes those kernels are tiny, so a planning call is bound by launches
rather than by flops or bytes. :func:`fused_blocks` runs all ``n_layer`` blocks of one token in a single
kernel: each program takes ``ROWS`` streams, keeps their residual stream in registers from the first block to
the last, and attends over its rows' caches with an online softmax over chunks of ``SLOT_CHUNK`` slots (masked
loads skip the slots past each row's position).

The new token's keys and values are returned rather than written: the caller writes them into its cache
(:meth:`wsts_jax.model.gpt.GPT.decode_fused` does one in-place update for all layers), and the kernel takes
the token's own key/value term from registers.

Single-stream API, vmapped by the caller: :func:`fused_blocks` works on one stream and carries a
``custom_vmap`` rule, so any stack of vmaps (candidates, contexts, seeds) becomes one kernel launch over the
flattened rows. Off GPU the kernel runs in Pallas' interpreter (slow; for tests).

Measured (``benchmarks/RESULTS.md``, H100): it compiles in about a second but is slower than XLA's decode in
the planner (101.6 against 49.2 ms for one hopper context). Each program runs its rows through the blocks'
~100 small matmuls and ~160 cache-tile loads one after another, and a context has only 256 / ``ROWS``
programs, so the kernel is latency-bound at planning sizes. It is therefore an option, not the default.

:func:`layered_rows` (``kernel="layers"``) is the other split: two kernels per block, each over many more
programs. The attention kernel's program owns ``ROWS`` streams and one head (their q/k/v, the attention over
their cache rows, and the head's share of the output projection); the MLP kernel's owns ``ROWS`` streams and one
chunk of ``MLP_CHUNK`` hidden units. Each writes partial sums (per head, per chunk) that the next kernel adds to
the residual stream, so no program waits on another: ``2 L`` launches a token, ``H`` (or ``4 D / MLP_CHUNK``)
times the programs of :func:`fused_rows`, each with a few matmuls instead of ~100.

Both are built on Pallas' Triton backend, which jax 0.11 deprecates (it warns at every lowering: "will be
removed in a future JAX version"; its successor is the Mosaic GPU backend). Porting them is future work.

Shapes: ``D`` width, ``L`` layers, ``H`` heads, ``Dh = D / H``, ``C`` cache slots, ``N`` rows (streams),
``P`` partial sums.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import math

import jax
import jax.numpy as jnp
from flax import struct
from jax.custom_batching import custom_vmap
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

ROWS = 16  # streams per program (Triton's dot needs at least 16 rows)
SLOT_CHUNK = 16  # cache slots per online-softmax step
MLP_CHUNK = 128  # MLP hidden units per step (a [D, 128] float32 tile is 64 KB of shared memory at D = 128)
_NEG = -1e30
_EPS = 1e-5  # TT's (torch's) LayerNorm epsilon


@struct.dataclass
class BlockWeights:
    """Every block's parameters stacked on a leading layer axis (``[L, ...]``), matmul weights in the compute
    dtype, vectors in float32."""

    ln1_scale: jax.Array  # [L, D]
    ln1_bias: jax.Array
    wq: jax.Array  # [L, D, D]
    bq: jax.Array  # [L, D]
    wk: jax.Array
    bk: jax.Array
    wv: jax.Array
    bv: jax.Array
    wo: jax.Array
    bo: jax.Array
    ln2_scale: jax.Array
    ln2_bias: jax.Array
    w1: jax.Array  # [L, D, 4D]
    b1: jax.Array  # [L, 4D]
    w2: jax.Array  # [L, 4D, D]
    b2: jax.Array  # [L, D]


def stack_weights(params: dict, n_layer: int, dtype) -> BlockWeights:
    """The GPT's ``block_i`` parameters as :class:`BlockWeights` (matmul weights cast to ``dtype``)."""
    blocks = [params[f"block_{i}"] for i in range(n_layer)]
    f32 = jnp.float32

    def stack(module, leaf, cast):
        return jnp.stack([b[module][leaf] for b in blocks]).astype(cast)

    return BlockWeights(
        ln1_scale=stack("ln1", "scale", f32), ln1_bias=stack("ln1", "bias", f32),
        wq=stack("query", "kernel", dtype), bq=stack("query", "bias", f32),
        wk=stack("key", "kernel", dtype), bk=stack("key", "bias", f32),
        wv=stack("value", "kernel", dtype), bv=stack("value", "bias", f32),
        wo=stack("proj", "kernel", dtype), bo=stack("proj", "bias", f32),
        ln2_scale=stack("ln2", "scale", f32), ln2_bias=stack("ln2", "bias", f32),
        w1=stack("fc", "kernel", dtype), b1=stack("fc", "bias", f32),
        w2=stack("fc_out", "kernel", dtype), b2=stack("fc_out", "bias", f32),
    )


def check_supported(n_embd: int, n_head: int, n_slots: int, hidden: int | None = None, gpu: bool = True, *,
                    mlp_chunk: int = MLP_CHUNK, rows: int = ROWS) -> None:
    """Raise ``ValueError`` unless the kernel can be built for these sizes: at least ``SLOT_CHUNK`` cache slots,
    an MLP width (``hidden``, when given) that is a multiple of ``mlp_chunk`` or below it, and for the GPU
    (``gpu``) a power-of-two width and head size of at least 16, a power-of-two number of MLP chunks of at least
    16 units, and a power-of-two number of ``rows`` per program, at least 16 (Triton's block shapes)."""
    head = n_embd // n_head
    pow2 = lambda n: n > 0 and (n & (n - 1)) == 0  # noqa: E731
    problems = []
    if n_slots < SLOT_CHUNK:
        problems.append(f"at least {SLOT_CHUNK} cache slots (got {n_slots})")
    if mlp_chunk < 1 or rows < 1:
        problems.append(f"a positive MLP chunk and rows per program (got mlp_chunk={mlp_chunk}, rows={rows})")
    elif hidden is not None and hidden % min(mlp_chunk, hidden):
        problems.append(f"an MLP width that is a multiple of mlp_chunk={mlp_chunk} or below it (got {hidden})")
    elif gpu and hidden is not None and not pow2(hidden // min(mlp_chunk, hidden)):
        problems.append(f"a power-of-two number of {mlp_chunk}-unit MLP chunks on GPU "
                        f"(got {hidden // min(mlp_chunk, hidden)})")
    elif gpu and hidden is not None and min(mlp_chunk, hidden) < 16:
        problems.append(f"MLP chunks of at least 16 units on GPU (got mlp_chunk={mlp_chunk})")
    if gpu and not (pow2(rows) and rows >= 16):
        problems.append(f"a power-of-two number of rows per program >= 16 on GPU (got {rows})")
    if gpu and not (pow2(n_embd) and pow2(head) and head >= 16):
        problems.append(f"a power-of-two width and head size >= 16 on GPU (got n_embd={n_embd}, n_head={n_head}, "
                        f"head size {head})")
    if problems:
        raise ValueError("the fused decode kernel needs " + "; ".join(problems))


_INTERPRET: contextvars.ContextVar[bool | None] = contextvars.ContextVar("wsts_fused_interpret", default=None)


def default_interpret() -> bool:
    """Whether the kernels run in Pallas' interpreter when not told: everywhere but on a GPU backend, unless
    :func:`interpret_mode` says otherwise."""
    forced = _INTERPRET.get()
    return jax.default_backend() != "gpu" if forced is None else forced


@contextlib.contextmanager
def interpret_mode(interpret: bool | None):
    """Within the block, kernels traced without an explicit ``interpret`` use this one: ``False`` lowers them
    for a GPU target from a host without a GPU (the compile-only kernel count, ``benchmarks/aot_kernels.py``);
    ``None``: the backend's default. It is read when a kernel is traced, and JAX's trace caches do not know it:
    a function already traced (jitted) outside the block keeps the mode it was traced with. Trace and compile
    a fresh function inside the block."""
    if interpret is not None and not isinstance(interpret, bool):
        raise TypeError(f"interpret_mode takes True, False or None, got {interpret!r}")
    token = _INTERPRET.set(interpret)
    try:
        yield
    finally:
        _INTERPRET.reset(token)


def _layer_norm(x, scale, bias):
    mean = jnp.mean(x, axis=-1, keepdims=True)
    centred = x - mean
    var = jnp.mean(centred * centred, axis=-1, keepdims=True)
    return centred * jax.lax.rsqrt(var + _EPS) * scale + bias


def _erf(x):
    """erf from Abramowitz & Stegun 7.1.26 (bound 1.5e-7; 5.6e-7 from exact in float32): Pallas' Triton
    lowering has no erf."""
    a = jnp.abs(x)
    t = 1.0 / (1.0 + 0.3275911 * a)
    poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))))
    y = 1.0 - poly * jnp.exp(-a * a)
    return jnp.where(x < 0, -y, y)


def _gelu(x):
    return 0.5 * x * (1.0 + _erf(x * (1.0 / math.sqrt(2.0))))


def _dot(a, b):
    return jnp.dot(a.astype(b.dtype), b, preferred_element_type=jnp.float32)


def _attend(ck_ref, cv_ref, layer, hd, pos, q, k, v, *, transition_dim, value_col):
    """One head's attention for a program's ``R`` rows: an online softmax over the cache slots before ``pos``
    (``ck_ref``/``cv_ref [R, L, H, C, Dh]``, layer ``layer``, head ``hd``) plus the token's own key (not in the
    cache yet); value columns are hidden from every query. pos ``[R]``, q, k, v ``[R, Dh]`` -> ``[R, Dh]``.

    Slot ``pos`` itself is never read: :func:`layered_rows` ``in_place`` stores the token there while other
    programs attend (on a GPU the aliased caches are one buffer; Pallas' interpreter keeps them apart, so a
    read of that slot would pass on the CPU and race on the GPU)."""
    n_slots = ck_ref.shape[3]
    self_visible = (pos % transition_dim) != value_col  # [R]

    def chunk(c, carry):
        m_i, l_i, acc = carry
        # Chunk c covers slots [c * S, (c + 1) * S); the last one is shifted back to end at C and its overlap
        # with the previous chunk is masked, so no load leaves the cache.
        start = jnp.minimum(c * SLOT_CHUNK, n_slots - SLOT_CHUNK)
        slots = start + jax.lax.broadcasted_iota(jnp.int32, (1, SLOT_CHUNK), 1)  # [1, S]
        visible = ((slots < pos[:, None]) & (slots % transition_dim != value_col)
                   & (slots >= c * SLOT_CHUNK))  # [R, S]
        idx = (slice(None), layer, hd, pl.ds(start, SLOT_CHUNK), slice(None))
        kc = plgpu.load(ck_ref.at[idx], mask=visible[:, :, None], other=0.0).astype(jnp.float32)
        s = jnp.where(visible, jnp.sum(q[:, None, :] * kc, axis=-1), _NEG)  # [R, S]
        m_new = jnp.maximum(m_i, jnp.max(s, axis=-1))
        alpha = jnp.exp(m_i - m_new)
        p = jnp.where(visible, jnp.exp(s - m_new[:, None]), 0.0)
        vc = plgpu.load(cv_ref.at[idx], mask=visible[:, :, None], other=0.0).astype(jnp.float32)
        acc = acc * alpha[:, None] + jnp.sum(p[:, :, None] * vc, axis=1)
        return m_new, l_i * alpha + jnp.sum(p, axis=-1), acc

    init = (jnp.where(self_visible, jnp.sum(q * k, axis=-1), _NEG),  # running max [R]
            jnp.where(self_visible, 1.0, 0.0),  # running normaliser [R]
            jnp.where(self_visible[:, None], v, 0.0))  # running numerator [R, Dh]
    _, l_i, acc = jax.lax.fori_loop(0, -(-n_slots // SLOT_CHUNK), chunk, init)
    return acc / jnp.maximum(l_i, 1e-30)[:, None]


def _kernel(x_ref, pos_ref, ck_ref, cv_ref, ln1s, ln1b, wq, bq, wk, bk, wv, bv, wo, bo, ln2s, ln2b, w1, b1, w2,
            b2, out_x_ref, out_k_ref, out_v_ref, *, transition_dim, value_col, mlp_chunk):
    """One program: ``R`` rows through every block, ``mlp_chunk`` hidden units per MLP step.

    Refs: ``x_ref [R, D]``, ``pos_ref [R]``, ``ck_ref``/``cv_ref [R, L, H, C, Dh]``, the :class:`BlockWeights`
    leaves (whole arrays), ``out_x_ref [R, D]``, ``out_k_ref``/``out_v_ref [R, L, H, Dh]``. Layers, heads, cache
    chunks and MLP chunks are loops in the kernel (not unrolled), which keeps the Triton program small. Dots use
    the default precision (TF32 for float32 on a GPU, as XLA's default)."""
    _, n_layer, n_head, n_slots, head = ck_ref.shape
    hidden = w1.shape[-1]
    mlp_step = min(mlp_chunk, hidden)
    scale = 1.0 / math.sqrt(head)
    pos = pos_ref[...]  # [R]

    def attend(layer, hd, q, k, v):
        return _attend(ck_ref, cv_ref, layer, hd, pos, q, k, v, transition_dim=transition_dim, value_col=value_col)

    def block(layer, x):
        h = _layer_norm(x, ln1s[layer, :], ln1b[layer, :])

        def one_head(hd, attn):
            cols = pl.ds(hd * head, head)
            q = (_dot(h, wq[layer, :, cols]) + bq[layer, cols]) * scale  # [R, Dh]
            k = _dot(h, wk[layer, :, cols]) + bk[layer, cols]
            v = _dot(h, wv[layer, :, cols]) + bv[layer, cols]
            out_k_ref[:, layer, hd, :] = k.astype(out_k_ref.dtype)
            out_v_ref[:, layer, hd, :] = v.astype(out_v_ref.dtype)
            return attn + _dot(attend(layer, hd, q, k, v), wo[layer, cols, :])

        x = x + jax.lax.fori_loop(0, n_head, one_head, jnp.zeros_like(x)) + bo[layer, :]
        h = _layer_norm(x, ln2s[layer, :], ln2b[layer, :])

        def mlp_part(c, out):  # hidden units in chunks: each weight tile fits shared memory
            cols = pl.ds(c * mlp_step, mlp_step)
            return out + _dot(_gelu(_dot(h, w1[layer, :, cols]) + b1[layer, cols]), w2[layer, cols, :])

        return x + jax.lax.fori_loop(0, hidden // mlp_step, mlp_part, jnp.zeros_like(x)) + b2[layer, :]

    x = jax.lax.fori_loop(0, n_layer, block, x_ref[...].astype(jnp.float32))  # [R, D]
    out_x_ref[...] = x.astype(out_x_ref.dtype)


def fused_rows(x, position, cache_k, cache_v, weights: BlockWeights, *, transition_dim: int, value_col: int,
               interpret: bool | None = None, num_warps: int = 8, rows: int = ROWS, mlp_chunk: int = MLP_CHUNK):
    """All blocks for ``N`` streams in one kernel.

    Args:
      x: ``[N, D]`` the token's embedding per stream.
      position: ``[N]`` int window position of the token.
      cache_k, cache_v: ``[N, L, H, C, Dh]`` with ``C >= SLOT_CHUNK``; the slots before ``position`` that are
        not value columns are read, the rest ignored. Nothing is written: the caller stores the returned k/v.
      weights: :class:`BlockWeights`.
      interpret: run in Pallas' interpreter (default: everywhere but on GPU).
      num_warps: Triton warps per program (8: the fewest spills in an offline compile, ``benchmarks/RESULTS.md``).
      rows: streams per program (``R``); mlp_chunk: MLP hidden units per step (the tuning knobs of
        ``benchmarks/time_fused_step.py``).

    ``N`` that is not a multiple of ``rows`` is padded, which copies the caches: keep it a multiple where speed
    matters (the planner's beams and candidates are).

    Returns:
      (x ``[N, D]`` after the last block, k and v ``[N, L, H, Dh]`` of the token).
    """
    n, width = x.shape
    _, n_layer, n_head, n_slots, head = cache_k.shape
    if interpret is None:
        interpret = default_interpret()
    check_supported(width, n_head, n_slots, hidden=weights.w1.shape[-1], gpu=not interpret, mlp_chunk=mlp_chunk,
                    rows=rows)
    if n == 0:  # an empty vmap: nothing to launch
        return x, cache_k[:, :, :, 0], cache_v[:, :, :, 0]
    pad = (-n) % rows
    if pad:
        grow = lambda a: jnp.pad(a, [(0, pad)] + [(0, 0)] * (a.ndim - 1))  # noqa: E731
        x, position, cache_k, cache_v = map(grow, (x, position, cache_k, cache_v))
    n_rows = n + pad
    kernel = functools.partial(_kernel, transition_dim=transition_dim, value_col=value_col, mlp_chunk=mlp_chunk)
    row_block = lambda *shape: pl.BlockSpec((rows,) + shape, lambda i: (i,) + (0,) * len(shape))  # noqa: E731
    whole = lambda a: pl.BlockSpec(a.shape, lambda i: (0,) * a.ndim)  # noqa: E731
    leaves = jax.tree_util.tree_leaves(weights)
    new_k = jax.ShapeDtypeStruct((n_rows, n_layer, n_head, head), cache_k.dtype)
    new_v = jax.ShapeDtypeStruct((n_rows, n_layer, n_head, head), cache_v.dtype)
    params = None
    if not interpret:
        params = plgpu.CompilerParams(num_warps=num_warps, num_stages=1)
    out_x, out_k, out_v = pl.pallas_call(
        kernel,
        out_shape=(jax.ShapeDtypeStruct((n_rows, width), x.dtype), new_k, new_v),
        grid=(n_rows // rows,),
        in_specs=[row_block(width), row_block(), row_block(n_layer, n_head, n_slots, head),
                  row_block(n_layer, n_head, n_slots, head)] + [whole(a) for a in leaves],
        out_specs=(row_block(width), row_block(n_layer, n_head, head), row_block(n_layer, n_head, head)),
        interpret=interpret,
        compiler_params=params,
        name="wsts_fused_decode",
    )(x, position.astype(jnp.int32), cache_k, cache_v, *leaves)
    return out_x[:n], out_k[:n], out_v[:n]


def _residual(x_ref, part_ref, bias_ref, layer):
    """A program's rows of the residual stream: ``x_ref [R, D]`` plus the previous kernel's partial sums
    ``part_ref [P, R, D]`` and their bias ``bias_ref[layer]`` (``part_ref`` None: ``x_ref`` alone)."""
    x = x_ref[...].astype(jnp.float32)
    if part_ref is None:
        return x
    return x + jnp.sum(part_ref[...], axis=0) + bias_ref[layer, :]


def _write_slot(cache_ref, layer, hd, pos, value):
    """Store ``value [R, Dh]`` into slot ``pos [R]`` (one per row) of ``cache_ref [R, L, H, C, Dh]``'s layer and
    head: a masked store per ``SLOT_CHUNK`` slots, chunks placed as :func:`_attend` places them."""
    rows, n_slots, head = value.shape[0], cache_ref.shape[3], value.shape[1]
    for c in range(-(-n_slots // SLOT_CHUNK)):
        start = min(c * SLOT_CHUNK, n_slots - SLOT_CHUNK)
        slots = start + jax.lax.broadcasted_iota(jnp.int32, (1, SLOT_CHUNK), 1)  # [1, S]
        hit = (slots == pos[:, None]) & (slots >= c * SLOT_CHUNK)  # [R, S]
        tile = jnp.broadcast_to(value[:, None, :], (rows, SLOT_CHUNK, head)).astype(cache_ref.dtype)
        plgpu.store(cache_ref.at[:, layer, hd, pl.ds(start, SLOT_CHUNK), :], tile, mask=hit[:, :, None])


def _attention_kernel(*refs, layer, has_partials, in_place, transition_dim, value_col):
    """Program ``(i, h)`` of block ``layer``'s attention: rows ``i``, head ``h``.

    Refs: ``x_ref [R, D]``, (``part_ref [P, R, D]``, ``bias_ref [L, D]``: the previous MLP's partial sums and its
    output bias, when ``has_partials``), ``pos_ref [R]``, ``ck_ref``/``cv_ref [R, L, H, C, Dh]``, the layer
    norm and q/k/v/proj weights (``[L, ...]``, whole); outputs ``out_x_ref [R, D]`` (the residual stream before
    the block, written by head 0), ``out_k_ref``/``out_v_ref`` and ``out_part_ref [H, R, D]`` (this head's
    share of the output projection, in its slice). ``out_k_ref``/``out_v_ref`` are ``[R, H, Dh]`` (the token's
    keys and values; this head's slice is written) or, ``in_place``, the caches themselves (``[R, L, H, C, Dh]``,
    aliased to ``ck_ref``/``cv_ref``: this head's keys and values are written into slot ``pos``). The attention
    reads only slots before ``pos``, so the write cannot race with it."""
    if has_partials:
        x_ref, part_ref, bias_ref, *refs = refs
    else:
        (x_ref, *refs), part_ref, bias_ref = refs, None, None
    pos_ref, ck_ref, cv_ref, ln1s, ln1b, wq, bq, wk, bk, wv, bv, wo, out_x_ref, out_k_ref, out_v_ref, out_part_ref \
        = refs
    head = ck_ref.shape[-1]
    hd = pl.program_id(1)
    x = _residual(x_ref, part_ref, bias_ref, layer - 1)

    @pl.when(hd == 0)
    def _():
        out_x_ref[...] = x

    h = _layer_norm(x, ln1s[layer, :], ln1b[layer, :])
    cols = pl.ds(hd * head, head)
    q = (_dot(h, wq[layer, :, cols]) + bq[layer, cols]) * (1.0 / math.sqrt(head))  # [R, Dh]
    k = _dot(h, wk[layer, :, cols]) + bk[layer, cols]
    v = _dot(h, wv[layer, :, cols]) + bv[layer, cols]
    layer_index, pos = jnp.int32(layer), pos_ref[...]  # (Pallas' interpreter wants an array index)
    if in_place:
        _write_slot(out_k_ref, layer_index, hd, pos, k)
        _write_slot(out_v_ref, layer_index, hd, pos, v)
    else:
        out_k_ref[:, hd, :] = k.astype(out_k_ref.dtype)
        out_v_ref[:, hd, :] = v.astype(out_v_ref.dtype)
    a = _attend(ck_ref, cv_ref, layer_index, hd, pos, q, k, v, transition_dim=transition_dim, value_col=value_col)
    out_part_ref[hd, :, :] = _dot(a, wo[layer, cols, :])


def _mlp_kernel(x_ref, part_ref, bo, ln2s, ln2b, w1, b1, w2, out_x_ref, out_part_ref, *, layer):
    """Program ``(i, c)`` of block ``layer``'s MLP: rows ``i``, hidden units ``[c * U, (c + 1) * U)``.

    Refs: ``x_ref [R, D]`` and ``part_ref [H, R, D]`` (the attention kernel's outputs), the output projection's
    bias, the layer norm and MLP weights (``[L, ...]``, whole); outputs ``out_x_ref [R, D]`` (the residual
    stream after attention, written by chunk 0) and ``out_part_ref [P, R, D]`` (this chunk's share of the
    MLP's output, in its slice)."""
    c = pl.program_id(1)
    step = w1.shape[-1] // out_part_ref.shape[0]  # hidden units per chunk
    x = _residual(x_ref, part_ref, bo, layer)

    @pl.when(c == 0)
    def _():
        out_x_ref[...] = x

    h = _layer_norm(x, ln2s[layer, :], ln2b[layer, :])
    cols = pl.ds(c * step, step)
    out_part_ref[c, :, :] = _dot(_gelu(_dot(h, w1[layer, :, cols]) + b1[layer, cols]), w2[layer, cols, :])


def layered_rows(x, position, cache_k, cache_v, weights: BlockWeights, *, transition_dim: int, value_col: int,
                 interpret: bool | None = None, num_warps: int = 4, rows: int = ROWS, mlp_chunk: int = MLP_CHUNK,
                 in_place: bool = False):
    """:func:`fused_rows` as two kernels per block over ``N / rows x H`` and ``N / rows x 4D / mlp_chunk``
    programs (see the module docstring); same arguments and results. ``num_warps``: Triton warps per
    program of both kernels (not tuned on a GPU yet).

    ``in_place``: return the caches with the token's keys and values written into slot ``position`` instead of
    the keys and values (``(x, cache_k, cache_v)``): each attention kernel writes its layer's slot itself, into
    the cache it reads (aliased), so the decode needs no cache update of its own."""
    n, width = x.shape
    _, n_layer, n_head, n_slots, head = cache_k.shape
    hidden = weights.w1.shape[-1]
    if interpret is None:
        interpret = default_interpret()
    check_supported(width, n_head, n_slots, hidden=hidden, gpu=not interpret, mlp_chunk=mlp_chunk, rows=rows)
    if n == 0:
        return (x, cache_k, cache_v) if in_place else (x, cache_k[:, :, :, 0], cache_v[:, :, :, 0])
    pad = (-n) % rows
    if pad:
        grow = lambda a: jnp.pad(a, [(0, pad)] + [(0, 0)] * (a.ndim - 1))  # noqa: E731
        x, position, cache_k, cache_v = map(grow, (x, position, cache_k, cache_v))
    n_rows = n + pad
    n_chunks = hidden // min(mlp_chunk, hidden)
    f32 = jnp.float32
    rows_of = lambda *shape: pl.BlockSpec((rows,) + shape, lambda i, j: (i,) + (0,) * len(shape))  # noqa: E731
    parts_of = lambda p: pl.BlockSpec((p, rows, width), lambda i, j: (0, i, 0))  # noqa: E731
    whole = lambda a: pl.BlockSpec(a.shape, lambda i, j: (0,) * a.ndim)  # noqa: E731
    w = weights
    params = None if interpret else plgpu.CompilerParams(num_warps=num_warps, num_stages=1)
    call = functools.partial(pl.pallas_call, interpret=interpret, compiler_params=params)
    position = position.astype(jnp.int32)
    in_dtype, x = x.dtype, x.astype(f32)
    cache_spec = rows_of(n_layer, n_head, n_slots, head)
    if in_place:  # the kernels' k/v outputs are the caches themselves
        kv_specs = (cache_spec, cache_spec)
        kv_shapes = (jax.ShapeDtypeStruct(cache_k.shape, cache_k.dtype),
                     jax.ShapeDtypeStruct(cache_v.shape, cache_v.dtype))
    else:
        kv_specs = (rows_of(n_head, head), rows_of(n_head, head))
        kv_shapes = (jax.ShapeDtypeStruct((n_rows, n_head, head), cache_k.dtype),
                     jax.ShapeDtypeStruct((n_rows, n_head, head), cache_v.dtype))
    part, ks, vs = None, [], []
    for layer in range(n_layer):
        att_in = [x] + ([part, w.b2] if part is not None else []) + [position, cache_k, cache_v, w.ln1_scale,
                                                                     w.ln1_bias, w.wq, w.bq, w.wk, w.bk, w.wv, w.bv,
                                                                     w.wo]
        att_specs = [rows_of(width)] + ([parts_of(n_chunks), whole(w.b2)] if part is not None else []) + [
            rows_of(), cache_spec, cache_spec] + [whole(a) for a in att_in[-9:]]
        first_cache = len(att_in) - 11  # the index of cache_k among the inputs
        kernel = functools.partial(_attention_kernel, layer=layer, has_partials=part is not None, in_place=in_place,
                                   transition_dim=transition_dim, value_col=value_col)
        x, k, v, part = call(
            kernel, grid=(n_rows // rows, n_head), in_specs=att_specs,
            out_specs=(rows_of(width), *kv_specs, parts_of(n_head)),
            out_shape=(jax.ShapeDtypeStruct((n_rows, width), f32), *kv_shapes,
                       jax.ShapeDtypeStruct((n_head, n_rows, width), f32)),
            input_output_aliases={first_cache: 1, first_cache + 1: 2} if in_place else {},
            name=f"wsts_decode_attention_{layer}")(*att_in)
        if in_place:
            cache_k, cache_v = k, v
        else:
            ks.append(k)
            vs.append(v)
        mlp_in = [x, part, w.bo, w.ln2_scale, w.ln2_bias, w.w1, w.b1, w.w2]
        x, part = call(
            functools.partial(_mlp_kernel, layer=layer), grid=(n_rows // rows, n_chunks),
            in_specs=[rows_of(width), parts_of(n_head)] + [whole(a) for a in mlp_in[2:]],
            out_specs=(rows_of(width), parts_of(n_chunks)),
            out_shape=(jax.ShapeDtypeStruct((n_rows, width), f32),
                       jax.ShapeDtypeStruct((n_chunks, n_rows, width), f32)),
            name=f"wsts_decode_mlp_{layer}")(*mlp_in)
    x = (x + jnp.sum(part, axis=0) + w.b2[n_layer - 1])[:n].astype(in_dtype)
    if in_place:
        return x, cache_k[:n], cache_v[:n]
    return x, jnp.stack(ks, 1)[:n], jnp.stack(vs, 1)[:n]


# fused_blocks' kernels -> their multi-row launch; "layers_in_place" (decode_in_place's) returns the caches
KERNELS = {"blocks": fused_rows, "layers": layered_rows,
           "layers_in_place": functools.partial(layered_rows, in_place=True)}


def _broadcast_batched(axis_size, in_batched, args):
    """Give every unbatched array a leading ``axis_size`` axis (the batched ones have it already)."""
    return [a if b else jnp.broadcast_to(a, (axis_size,) + a.shape) for a, b in zip(args, in_batched, strict=True)]


def _check_shared_weights(weights_batched) -> None:
    if any(jax.tree_util.tree_leaves(weights_batched)):
        raise NotImplementedError("fused decode: the weights must be shared across the vmapped streams")


def _no_derivatives(fn):
    """``fn`` with a JVP rule that raises a clear error (the kernel has none; use ``GPT.decode`` to differentiate)."""
    wrapped = jax.custom_jvp(fn)

    @wrapped.defjvp
    def _jvp(primals, tangents):
        raise NotImplementedError("the fused decode kernel has no derivatives; differentiate GPT.decode instead")

    return wrapped


@functools.cache
def _single_stream(transition_dim: int, value_col: int, interpret: bool | None, kernel: str):
    """The single-stream function and its vmap rules, for one set of static arguments."""
    impl = KERNELS[kernel]

    @custom_vmap
    def flat_rows(x, position, cache_k, cache_v, weights):
        return impl(x, position, cache_k, cache_v, weights, transition_dim=transition_dim, value_col=value_col,
                    interpret=interpret)

    @flat_rows.def_vmap
    def flat_rows_vmap(axis_size, in_batched, x, position, cache_k, cache_v, weights):
        # An outer vmap over already-batched rows: flatten [V, N, ...] to [V * N, ...].
        _check_shared_weights(in_batched[4])
        x, position, cache_k, cache_v = _broadcast_batched(axis_size, in_batched[:4],
                                                           (x, position, cache_k, cache_v))
        inner = x.shape[1]
        flat = lambda a: a.reshape((-1,) + a.shape[2:])  # noqa: E731
        out = flat_rows(flat(x), flat(position), flat(cache_k), flat(cache_v), weights)
        return tuple(o.reshape((axis_size, inner) + o.shape[1:]) for o in out), (True, True, True)

    @custom_vmap
    def one(x, position, cache_k, cache_v, weights):
        out = flat_rows(x[None], position[None], cache_k[None], cache_v[None], weights)
        return tuple(o[0] for o in out)

    @one.def_vmap
    def one_vmap(axis_size, in_batched, x, position, cache_k, cache_v, weights):
        # The innermost vmap: the streams become the kernel's rows.
        _check_shared_weights(in_batched[4])
        args = _broadcast_batched(axis_size, in_batched[:4], (x, position, cache_k, cache_v))
        return flat_rows(*args, weights), (True, True, True)

    return _no_derivatives(one)


def _check_one_stream(x, position, cache_k, cache_v) -> None:
    if x.ndim != 1 or position.ndim != 0 or cache_k.ndim != 4 or cache_v.shape != cache_k.shape:
        raise ValueError(
            f"the fused decode works on one stream (vmap it for more): expected x [D], position [], caches "
            f"[L, H, C, Dh]; got x {x.shape}, position {position.shape}, caches {cache_k.shape} / {cache_v.shape}")


def fused_blocks(x, position, cache_k, cache_v, weights: BlockWeights, *, transition_dim: int, value_col: int,
                 interpret: bool | None = None, kernel: str = "blocks"):
    """One stream: x ``[D]``, position ``[]``, caches ``[L, H, C, Dh]`` -> (x ``[D]``, k, v ``[L, H, Dh]``).

    vmap it over any of x, position and the caches, nested as deep as needed: every vmap becomes rows of the
    kernel's launch: of :func:`fused_rows` (``kernel="blocks"``, one kernel for all blocks) or
    of :func:`layered_rows` (``"layers"``, two kernels per block). The weights must not be vmapped
    (``NotImplementedError``). No derivatives.
    """
    position = jnp.asarray(position, jnp.int32)
    _check_one_stream(x, position, cache_k, cache_v)
    if kernel not in ("blocks", "layers"):
        raise ValueError(f"fused_blocks: kernel must be 'blocks' or 'layers', got {kernel!r}")
    return _single_stream(transition_dim, value_col, interpret, kernel)(x, position, cache_k, cache_v, weights)


def decode_in_place(x, position, cache_k, cache_v, weights: BlockWeights, *, transition_dim: int, value_col: int,
                    interpret: bool | None = None):
    """:func:`fused_blocks` with ``kernel="layers"`` that also writes the token's keys and values of every layer
    into slot ``position`` of the caches, inside the attention kernels (:func:`layered_rows` ``in_place``).

    One stream: x ``[D]``, position ``[]``, caches ``[L, H, C, Dh]`` -> (x ``[D]``, the updated caches), vmapped
    like :func:`fused_blocks`. Where the caches are not needed afterwards (a loop carry), XLA updates them in
    place; otherwise it copies them first."""
    position = jnp.asarray(position, jnp.int32)
    _check_one_stream(x, position, cache_k, cache_v)
    return _single_stream(transition_dim, value_col, interpret, "layers_in_place")(x, position, cache_k, cache_v,
                                                                                   weights)


"""GPT: the KV-cached decode equals the full forward; the mask hides value columns."""

import dataclasses
import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.common import perturbed
from tests.jaxprs import all_eqns
from wsts_jax.configs import ModelConfig
from wsts_jax.model.gpt import (
    GPT,
    Block,
    DecodeCache,
    attention_mask,
    init_params,
    layout_of,
    new_branch,
    prepare_decode,
)

# Tiny layout: obs 2, act 1 -> T = 5; window of 4 transitions.
CFG = ModelConfig(obs_dim=2, act_dim=1, n_bins=7, seq_transitions=4, n_layer=2, n_head=2, n_embd=16, dropout=0.1)


@pytest.fixture(scope="module")
def params():
    return init_params(CFG, jax.random.PRNGKey(0))


def _random_tokens(key, shape, with_stop=True):
    hi = CFG.n_bins + 1 if with_stop else CFG.n_bins
    return jax.random.randint(key, shape, 0, hi)


def test_mask_hides_value_columns():
    layout = layout_of(CFG)
    mask = np.asarray(attention_mask(layout, 12, 12))
    # T = 5: value column 4 and 9 invisible to every query, incl. themselves.
    assert not mask[:, 4].any() and not mask[:, 9].any()
    assert mask[11, 8] and not mask[3, 5]  # causal
    assert mask.sum(axis=1).min() >= 1  # no query attends to nothing


def test_value_token_changes_no_other_logit(params):
    """A value token is a key to nobody: changing it moves only its own position's logits."""
    model = GPT(CFG)
    tokens = _random_tokens(jax.random.PRNGKey(1), (1, 15), with_stop=False)
    changed = tokens.at[0, 4].set((tokens[0, 4] + 3) % CFG.n_bins)
    a = model.apply({"params": params}, tokens)
    b = model.apply({"params": params}, changed)
    diff = np.abs(np.asarray(a - b)).max(axis=-1)[0]
    assert diff[4] > 1e-4
    np.testing.assert_allclose(np.delete(diff, 4), 0.0, atol=1e-6)


@pytest.mark.parametrize("attention", ["dot", "reduce"])
def test_cached_decode_matches_full_forward(params, attention):
    """Encode a prefix, then decode token by token: every logit equals the full forward's (value columns
    included: a value token attends to nothing of its own, whichever way the attention folds it in)."""
    model = GPT(CFG)
    length, prefix = 19, 7
    tokens = _random_tokens(jax.random.PRNGKey(2), (length,))
    full = model.apply({"params": params}, tokens)
    capacity = 19
    padded = jnp.zeros((capacity,), jnp.int32).at[:prefix].set(tokens[:prefix])
    logits, cache = model.apply({"params": params}, padded, method=GPT.forward)
    np.testing.assert_allclose(logits[:prefix], full[:prefix], atol=2e-5)

    def step(cache, pos):
        out, cache = model.apply({"params": params}, tokens[pos], pos, cache, attention, method=GPT.decode)
        return cache, out

    _, decoded = jax.lax.scan(step, cache, jnp.arange(prefix, length))
    np.testing.assert_allclose(decoded, full[prefix:], atol=2e-5)


def _with_random_layernorms(params, key):
    """``params`` with every block's LayerNorm scale and bias random (freshly initialised ones are exactly 1 and
    0, under which a fold that forgot either would go unnoticed)."""
    out = dict(params)
    for i, k in enumerate(jax.random.split(key, CFG.n_layer)):
        block = dict(params[f"block_{i}"])
        for ln, kk in zip(("ln1", "ln2"), jax.random.split(k), strict=True):
            ks, kb = jax.random.split(kk)
            block[ln] = {"scale": 1.0 + 0.5 * jax.random.normal(ks, (CFG.n_embd,)),
                         "bias": 0.5 * jax.random.normal(kb, (CFG.n_embd,))}
        out[f"block_{i}"] = block
    return out


@pytest.mark.parametrize("attention", ["dot", "reduce"])
def test_prepared_decode_params_give_the_same_model(params, attention):
    """With :func:`prepare_decode`'s fused QKV and folded LayerNorms, the full forward and the cached decode
    equal the plain model's full forward (with non-trivial LayerNorm weights); and the blocks really read each
    prepared weight."""
    model = GPT(CFG)
    params = _with_random_layernorms(params, jax.random.PRNGKey(21))
    prepared = prepare_decode(params, CFG.n_layer)
    assert prepared["block_0"]["qkv_kernel"].shape == (CFG.n_embd, 3 * CFG.n_embd)
    assert prepared["block_0"]["ln2_fc_kernel"].shape == (CFG.n_embd, 4 * CFG.n_embd)
    assert "qkv_kernel" not in params["block_0"]  # the input is not modified
    length, prefix = 19, 7
    tokens = _random_tokens(jax.random.PRNGKey(12), (length,))
    full = model.apply({"params": params}, tokens)

    def decode_all(p):
        padded = jnp.zeros((length,), jnp.int32).at[:prefix].set(tokens[:prefix])
        _, cache = model.apply({"params": p}, padded, method=GPT.forward)
        out = []
        for pos in range(prefix, length):
            logits, cache = model.apply({"params": p}, tokens[pos], jnp.int32(pos), cache, attention,
                                        method=GPT.decode)
            out.append(logits)
        return jnp.stack(out)

    np.testing.assert_allclose(model.apply({"params": prepared}, tokens), full, atol=2e-5)
    np.testing.assert_allclose(decode_all(prepared), full[prefix:], atol=2e-5)
    for name in ("qkv_kernel", "ln1_qkv_kernel", "ln1_qkv_colsum", "ln2_fc_kernel", "ln2_fc_bias"):
        block = prepared["block_1"]
        noise = 0.5 * jax.random.normal(jax.random.PRNGKey(7), block[name].shape)  # a constant would not show
        broken = {**prepared, "block_1": {**block, name: block[name] + noise}}
        moved = decode_all(broken) if name.startswith("ln1") else model.apply({"params": broken}, tokens)
        reference = full[prefix:] if name.startswith("ln1") else full
        assert not np.allclose(moved, reference, atol=1e-3), name


# The two matmuls a LayerNorm is folded into, computed the plain way: name -> (block, x) -> LN(x) @ W + b.
PLAIN_LN_MATMULS = (
    ("ln2_fc", lambda m, x: m.fc(m.ln2(x))),
    ("ln1_qkv", lambda m, x: jnp.concatenate([f(m.ln1(x)) for f in (m.query, m.key, m.value)], axis=-1)),
)


def test_folded_layernorm_matmul_with_a_large_mean(params):
    """The folded LayerNorm matmul is the plain one up to rounding, also for inputs whose mean is far from 0
    (the case where the fold's subtraction after the matmul loses precision): within 1e-4 at mean 30 std."""
    block = Block(CFG)
    params = _with_random_layernorms(params, jax.random.PRNGKey(22))
    prepared = prepare_decode(params, CFG.n_layer)["block_0"]
    key = jax.random.PRNGKey(3)
    for mean in (0.0, 3.0, 30.0):
        x = mean + jax.random.normal(key, (64, CFG.n_embd))
        for name, plain in PLAIN_LN_MATMULS:
            want = block.apply({"params": params["block_0"]}, x, method=plain)
            got = block.apply({"params": prepared}, x, method=lambda m, x, name=name: m._ln_matmul(x, name))
            scale = float(jnp.abs(want).max())
            np.testing.assert_allclose(got, want, atol=1e-4 * scale, err_msg=f"{name}, mean {mean}")


def test_bfloat16_models_fold_their_layernorms_in_float32(params):
    """A bf16 model's decoder folds its LayerNorms too, with the fold's matmul in float32: against the float32
    LayerNorm matmul it is at least as close as the plain bf16 path, also at mean 30 std (where a bf16 matmul of
    the uncentred input lost everything to the fold's subtraction), and the whole model decodes like the plain one."""
    from wsts_jax.planning.decoder import gpt_decoder

    cfg = dataclasses.replace(CFG, dtype="bfloat16")
    params = _with_random_layernorms(params, jax.random.PRNGKey(24))
    prepared = gpt_decoder(cfg).prepared(params)
    assert {"qkv_kernel", "ln1_qkv_kernel", "ln2_fc_kernel"} <= set(prepared["block_0"])
    exact, half = Block(CFG), Block(cfg)
    for (name, plain), mean in itertools.product(PLAIN_LN_MATMULS, (0.0, 3.0, 30.0)):
        x = (mean + jax.random.normal(jax.random.PRNGKey(4), (64, CFG.n_embd))).astype(jnp.bfloat16)
        want = exact.apply({"params": params["block_0"]}, x.astype(jnp.float32), method=plain)
        got = half.apply({"params": prepared["block_0"]}, x, method=lambda m, x, name=name: m._ln_matmul(x, name))
        ref = half.apply({"params": params["block_0"]}, x, method=plain)
        assert got.dtype == jnp.bfloat16
        err, ref_err = (float(jnp.abs(a.astype(jnp.float32) - want).max()) for a in (got, ref))
        assert err <= ref_err + 1e-6, (name, mean, err, ref_err)
        assert err <= 1e-2 * float(jnp.abs(want).max()), (name, mean, err)
    tokens = _random_tokens(jax.random.PRNGKey(23), (12,))
    model = GPT(cfg)
    np.testing.assert_allclose(model.apply({"params": prepared}, tokens), model.apply({"params": params}, tokens),
                               atol=2e-2)


@pytest.mark.parametrize("length", [1, 4, 5, 9, 12])
def test_encode_equals_full_forward(params, length):
    """GPT.encode (the last block only at ``length - 1``) gives the full forward's logits at ``length - 1``
    and its keys/values in the first ``S`` slots, zeros after; decoding on from it matches the forward too."""
    model = GPT(CFG)
    size, capacity, total = 12, 19, 16
    tokens = _random_tokens(jax.random.PRNGKey(length), (total,))
    window = jnp.where(jnp.arange(size) < length, tokens[:size], 0)
    logits, cache = model.apply({"params": params}, window, method=GPT.forward)
    enc_logits, enc = jax.jit(lambda t, n: model.apply({"params": params}, t, n, capacity, method=GPT.encode))(
        window, jnp.int32(length))
    np.testing.assert_allclose(enc_logits, logits[length - 1], atol=2e-5)
    for got, want in ((enc.k, cache.k), (enc.v, cache.v)):
        assert got.shape == (CFG.n_layer, CFG.n_head, capacity, CFG.n_embd // CFG.n_head)
        np.testing.assert_allclose(got[:, :, :size], want, atol=2e-5)
        np.testing.assert_array_equal(got[:, :, size:], 0.0)

    full = model.apply({"params": params}, tokens)

    def step(cache, pos):
        out, cache = model.apply({"params": params}, tokens[pos], pos, cache, method=GPT.decode)
        return cache, out

    _, decoded = jax.lax.scan(step, enc, jnp.arange(length, total))
    np.testing.assert_allclose(decoded, full[length:], atol=2e-5)


def test_encode_rejects_bad_sizes(params):
    model = GPT(CFG)
    with pytest.raises(ValueError, match="one stream of tokens"):
        model.apply({"params": params}, jnp.zeros((2, 5), jnp.int32), 3, method=GPT.encode)
    with pytest.raises(ValueError, match="8 tokens into 6 slots"):
        model.apply({"params": params}, jnp.zeros((8,), jnp.int32), 3, 6, method=GPT.encode)


@pytest.mark.parametrize("attention", ["dot", "reduce"])
def test_branch_decode_matches_full_forward(params, attention):
    """A candidate branching off a shared cache (read-only) and keeping its own few keys/values gets the full
    forward's logits, and the base cache is left as it was; both attention kernels agree."""
    model = GPT(CFG)
    length, prefix, capacity = 13, 8, 19
    tokens = _random_tokens(jax.random.PRNGKey(5), (length,))
    full = model.apply({"params": params}, tokens)
    padded = jnp.zeros((capacity,), jnp.int32).at[:prefix].set(tokens[:prefix])
    _, base = model.apply({"params": params}, padded, method=GPT.forward)
    branch = new_branch(base, jnp.int32(prefix), length - prefix)

    def step(branch, pos):
        out, branch = model.apply({"params": params}, tokens[pos], pos, base, branch, attention,
                                  method=GPT.decode_branch)
        return branch, out

    _, decoded = jax.jit(lambda b: jax.lax.scan(step, b, jnp.arange(prefix, length)))(branch)
    np.testing.assert_allclose(decoded, full[prefix:], atol=2e-5)

    def plain(cache, pos):
        out, cache = model.apply({"params": params}, tokens[pos], pos, cache, method=GPT.decode)
        return cache, out

    _, plain_out = jax.lax.scan(plain, base, jnp.arange(prefix, length))
    np.testing.assert_allclose(plain_out, full[prefix:], atol=2e-5)


def test_unknown_decode_attention_is_an_error(params):
    model = GPT(CFG)
    _, cache = model.apply({"params": params}, jnp.zeros((10,), jnp.int32), method=GPT.forward)
    with pytest.raises(ValueError, match="decode attention 'flash'"):
        model.apply({"params": params}, jnp.int32(1), jnp.int32(3), cache, "flash", method=GPT.decode)


def test_decode_jit_and_batched_forward(params):
    """Leading batch dims broadcast; decode from an empty cache under jit equals a one-token forward."""
    model = GPT(CFG)
    tokens = _random_tokens(jax.random.PRNGKey(3), (3, 10))
    batched = model.apply({"params": params}, tokens)
    single = jax.vmap(lambda t: model.apply({"params": params}, t))(tokens)
    np.testing.assert_allclose(batched, single, atol=1e-5)
    assert batched.shape == (3, 10, CFG.n_bins + 1)
    dh = CFG.n_embd // CFG.n_head
    cache = DecodeCache(k=jnp.full((2, 2, 10, dh), 7.0), v=jnp.full((2, 2, 10, dh), -7.0))  # poisoned slots
    decode = jax.jit(lambda p, t, i, c: model.apply({"params": p}, t, i, c, method=GPT.decode))
    out, _ = decode(params, tokens[0, 0], jnp.int32(0), cache)
    assert out.shape == (CFG.n_bins + 1,) and out.dtype == jnp.float32
    np.testing.assert_allclose(out, batched[0, 0], atol=2e-5)


def test_dropout_is_active_in_training_mode(params):
    model = GPT(CFG)
    tokens = _random_tokens(jax.random.PRNGKey(4), (2, 10))
    a = model.apply({"params": params}, tokens, deterministic=False, rngs={"dropout": jax.random.PRNGKey(0)})
    b = model.apply({"params": params}, tokens, deterministic=False, rngs={"dropout": jax.random.PRNGKey(1)})
    assert np.abs(np.asarray(a - b)).max() > 1e-4


def test_window_longer_than_block_is_an_error(params):
    model = GPT(CFG)
    with pytest.raises(ValueError, match="block size"):
        model.apply({"params": params}, jnp.zeros((1, CFG.block_size + 1), jnp.int32))


FUSED_KERNELS = ("blocks", "layers")  # fused_decode's kernels: all blocks in one, two per block


@pytest.mark.parametrize("kernel", FUSED_KERNELS)
def test_fused_decode_matches_full_forward(params, kernel):
    """The fused Pallas decodes (Pallas' interpreter on CPU), token by token over value columns and crops of the
    visible slots, give the full forward's logits and the XLA decode's cache."""
    model = GPT(CFG)
    params = perturbed(params, jax.random.PRNGKey(31))
    length, prefix = 19, 4
    tokens = _random_tokens(jax.random.PRNGKey(7), (length,))
    full = model.apply({"params": params}, tokens)
    padded = jnp.zeros((length,), jnp.int32).at[:prefix].set(tokens[:prefix])
    _, cache = model.apply({"params": params}, padded, method=GPT.forward)

    def step(method, *extra):
        def body(cache, pos):
            out, cache = model.apply({"params": params}, tokens[pos], pos, cache, *extra, method=method)
            return cache, out
        return body

    fused_cache, fused = jax.lax.scan(step(GPT.decode_fused, None, kernel), cache, jnp.arange(prefix, length))
    xla_cache, _ = jax.lax.scan(step(GPT.decode), cache, jnp.arange(prefix, length))
    np.testing.assert_allclose(fused, full[prefix:], atol=2e-5)
    np.testing.assert_allclose(fused_cache.k, xla_cache.k, atol=2e-5)
    np.testing.assert_allclose(fused_cache.v, xla_cache.v, atol=2e-5)


@pytest.mark.parametrize("kernel", FUSED_KERNELS)
@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_fused_decode_under_nested_vmap(params, dtype, kernel):
    """vmap over vmap (contexts x candidates) with a different position per stream: one kernel launch over the
    flattened rows, equal to the XLA decode (bf16: to bf16 rounding)."""
    cfg = dataclasses.replace(CFG, dtype=dtype)
    model = GPT(cfg)
    params = perturbed(params, jax.random.PRNGKey(32))
    tokens = _random_tokens(jax.random.PRNGKey(8), (2, 3, cfg.block_size))
    _, cache = jax.vmap(jax.vmap(lambda t: model.apply({"params": params}, t, method=GPT.forward)))(tokens)
    pos = jnp.array([[5, 9, 12], [14, 4, 18]])  # 9 and 14 are value columns (T = 5)
    # Not the token the cache was built from: its slot must be rewritten (a missing write would show).
    tok = (jnp.take_along_axis(tokens, pos[..., None], axis=-1)[..., 0] + 1) % cfg.n_bins

    def run(method, *extra):
        one = lambda t, p, c: model.apply({"params": params}, t, p, c, *extra, method=method)  # noqa: E731
        return jax.jit(jax.vmap(jax.vmap(one)))(tok, pos, cache)

    (ref, ref_cache), (got, got_cache) = run(GPT.decode), run(GPT.decode_fused, None, kernel)
    atol = 2e-5 if dtype == "float32" else 5e-2
    np.testing.assert_allclose(got, ref, atol=atol)
    for got_buf, ref_buf in ((got_cache.k, ref_cache.k), (got_cache.v, ref_cache.v)):
        np.testing.assert_allclose(np.asarray(got_buf, np.float32), np.asarray(ref_buf, np.float32), atol=atol)


@pytest.mark.parametrize("kernel", FUSED_KERNELS)
def test_fused_decode_with_unbatched_arguments(params, kernel):
    """vmap with a shared (unbatched) position in the inner vmap and a shared cache in the outer one."""
    model = GPT(CFG)
    params = perturbed(params, jax.random.PRNGKey(33))
    tokens = _random_tokens(jax.random.PRNGKey(9), (3, CFG.block_size))
    _, cache = jax.vmap(lambda t: model.apply({"params": params}, t, method=GPT.forward))(tokens)
    tok = (tokens[:, 11] + 1) % CFG.n_bins  # not the cached token: slots 11 and 12 must be rewritten

    def run(method, *extra):
        one = lambda t, p, c: model.apply({"params": params}, t, p, c, *extra, method=method)  # noqa: E731
        inner = jax.vmap(one, in_axes=(0, None, 0))  # streams share the position
        return jax.jit(jax.vmap(inner, in_axes=(None, 0, None)))(tok, jnp.array([11, 12]), cache)

    (ref, ref_cache), (got, got_cache) = run(GPT.decode), run(GPT.decode_fused, None, kernel)
    np.testing.assert_allclose(got, ref, atol=2e-5)
    np.testing.assert_allclose(got_cache.k, ref_cache.k, atol=2e-5)
    np.testing.assert_allclose(got_cache.v, ref_cache.v, atol=2e-5)


def _pallas_calls(fn, *args):
    """``(name, grid, scan lengths inside the kernel)`` of every Pallas call ``fn(*args)`` traces."""
    eqns = jax.make_jaxpr(fn)(*args).jaxpr.eqns
    return [(e.params["name"], e.params["grid_mapping"].grid,
             [inner.params["length"] for inner in all_eqns(e.params["jaxpr"]) if inner.primitive.name == "scan"])
            for e in eqns if e.primitive.name == "pallas_call"]


def test_layered_kernels_sum_their_partials(params):
    """The two-kernels-per-block decode over several MLP chunks and a padded last row block (37 rows, 8 and 16
    per program): each program's partial sums add up to the one-kernel decode's residual stream."""
    from wsts_jax.model import fused_decode

    tiles = dict(mlp_chunk=CFG.n_embd, interpret=True)  # 4 chunks of the 4 D hidden units
    weights = fused_decode.stack_weights(perturbed(params, jax.random.PRNGKey(34)), CFG.n_layer, jnp.float32)
    T, head, n = CFG.transition_dim, CFG.n_embd // CFG.n_head, 37
    keys = jax.random.split(jax.random.PRNGKey(11), 4)
    x = jax.random.normal(keys[0], (n, CFG.n_embd))
    pos = jax.random.randint(keys[1], (n,), 0, 20)
    ck, cv = (jax.random.normal(k, (n, CFG.n_layer, CFG.n_head, 20, head)) for k in keys[2:])
    ref = fused_decode.fused_rows(x, pos, ck, cv, weights, transition_dim=T, value_col=T - 1, **tiles)
    got = fused_decode.layered_rows(x, pos, ck, cv, weights, transition_dim=T, value_col=T - 1, rows=8, **tiles)
    for a, b in zip(got, ref, strict=True):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, atol=2e-5)
    # In place: the same residual stream, and the caches with exactly those keys and values in each row's slot.
    x_in, k_in, v_in = fused_decode.layered_rows(x, pos, ck, cv, weights, transition_dim=T, value_col=T - 1,
                                                 in_place=True, **tiles)
    np.testing.assert_allclose(x_in, ref[0], atol=2e-5)
    rows = jnp.arange(n)
    for cache, new, written in ((ck, got[1], k_in), (cv, got[2], v_in)):
        np.testing.assert_array_equal(written, cache.at[rows, :, :, pos].set(new))
    with pytest.raises(ValueError, match="kernel must be 'blocks' or 'layers'"):
        fused_decode.fused_blocks(x[0], pos[0], ck[0], cv[0], weights, transition_dim=T, value_col=T - 1,
                                  kernel="rows")
    # The tiling asked for is the one launched: 37 rows in 5 programs of 8 (3 of the default 16), 4 MLP chunks.
    static = dict(transition_dim=T, value_col=T - 1, **tiles)
    layered = _pallas_calls(functools.partial(fused_decode.layered_rows, rows=8, **static), x, pos, ck, cv, weights)
    assert [grid for _, grid, _ in layered] == [(5, CFG.n_head), (5, 4)] * CFG.n_layer
    (_, grid, loops), = _pallas_calls(functools.partial(fused_decode.fused_rows, **static), x, pos, ck, cv, weights)
    assert grid == (3,) and loops[-1] == 4  # the last loop in the kernel: the MLP's chunks


def test_fused_decode_rejects_what_it_cannot_build():
    from wsts_jax.model import fused_decode

    cfg = dataclasses.replace(CFG, n_embd=48)  # MLP width 192: not a multiple of the kernel's 128-unit chunks
    params48 = init_params(cfg, jax.random.PRNGKey(0))
    _, cache = GPT(cfg).apply({"params": params48}, jnp.zeros((cfg.block_size,), jnp.int32), method=GPT.forward)
    with pytest.raises(ValueError, match=r"MLP width .*\(got 192\)"):
        GPT(cfg).apply({"params": params48}, jnp.int32(1), jnp.int32(5), cache, method=GPT.decode_fused)

    with pytest.raises(ValueError, match="head size"):
        fused_decode.check_supported(n_embd=48, n_head=4, n_slots=80)
    with pytest.raises(ValueError, match="cache slots"):
        fused_decode.check_supported(n_embd=128, n_head=4, n_slots=8)
    with pytest.raises(ValueError, match=r"rows per program >= 16 on GPU \(got 8\)"):
        fused_decode.check_supported(n_embd=128, n_head=4, n_slots=80, rows=8)
    with pytest.raises(ValueError, match=r"power-of-two number of 192-unit MLP chunks on GPU \(got 3\)"):
        fused_decode.check_supported(n_embd=128, n_head=4, n_slots=80, hidden=576, mlp_chunk=192)
    fused_decode.check_supported(n_embd=128, n_head=4, n_slots=80, hidden=512, mlp_chunk=64, rows=32)


def test_fused_decode_errors_and_empty_batches(params):
    from wsts_jax.model import fused_decode

    weights = fused_decode.stack_weights(params, CFG.n_layer, jnp.float32)
    T = CFG.transition_dim
    head = CFG.n_embd // CFG.n_head
    cache = jnp.zeros((CFG.n_layer, CFG.n_head, 20, head))

    def f(x, pos, k, v):
        return fused_decode.fused_blocks(x, pos, k, v, weights, transition_dim=T, value_col=T - 1)

    x = jnp.ones((CFG.n_embd,))
    empty = jax.vmap(f)(jnp.zeros((0, CFG.n_embd)), jnp.zeros((0,), jnp.int32), cache[None][:0], cache[None][:0])
    kv_shape = (0, CFG.n_layer, CFG.n_head, head)
    assert [a.shape for a in empty] == [(0, CFG.n_embd), kv_shape, kv_shape]
    for outer, inner in ((0, 3), (2, 0)):  # an empty axis of a nested vmap, outer or inner
        nested = jax.vmap(jax.vmap(f))(jnp.zeros((outer, inner, CFG.n_embd)), jnp.zeros((outer, inner), jnp.int32),
                                       jnp.zeros((outer, inner) + cache.shape), jnp.zeros((outer, inner) + cache.shape))
        assert [a.shape for a in nested] == [(outer, inner, CFG.n_embd)] + [(outer, inner) + kv_shape[1:]] * 2
    with pytest.raises(ValueError, match=r"one stream .* got x \(3, 16\)"):
        f(jnp.zeros((3, CFG.n_embd)), 3, cache, cache)
    in_place = lambda x, pos, k, v: fused_decode.decode_in_place(  # noqa: E731
        x, pos, k, v, weights, transition_dim=T, value_col=T - 1)
    empty = jax.vmap(in_place)(jnp.zeros((0, CFG.n_embd)), jnp.zeros((0,), jnp.int32), cache[None][:0],
                               cache[None][:0])
    assert [a.shape for a in empty] == [(0, CFG.n_embd), (0,) + cache.shape, (0,) + cache.shape]
    with pytest.raises(ValueError, match="one stream"):
        in_place(jnp.zeros((3, CFG.n_embd)), 3, cache, cache)
    with pytest.raises(NotImplementedError, match="no derivatives"):
        jax.grad(lambda x: f(x, 3, cache, cache)[0].sum())(x)
    with pytest.raises(NotImplementedError, match="no derivatives"):
        jax.jvp(lambda x: f(x, 3, cache, cache)[0], (x,), (x,))


def test_interpret_mode_overrides_the_backend_default_within_its_block(params):
    from wsts_jax.model import fused_decode

    weights = fused_decode.stack_weights(params, CFG.n_layer, jnp.float32)
    T, head = CFG.transition_dim, CFG.n_embd // CFG.n_head
    args = (jnp.zeros((16, CFG.n_embd)), jnp.zeros((16,), jnp.int32),
            jnp.zeros((16, CFG.n_layer, CFG.n_head, 20, head)), jnp.zeros((16, CFG.n_layer, CFG.n_head, 20, head)),
            weights)
    def kernel():  # a fresh function each time: JAX's trace cache does not know the mode (see its docstring)
        return functools.partial(fused_decode.layered_rows, transition_dim=T, value_col=T - 1)

    with fused_decode.interpret_mode(True):  # a kernel traced in the block takes its mode
        assert all(e.params["interpret"] for e in jax.make_jaxpr(kernel())(*args).jaxpr.eqns
                   if e.primitive.name == "pallas_call")
    with pytest.raises(ValueError, match="on GPU"), fused_decode.interpret_mode(False):
        jax.make_jaxpr(kernel())(*args)  # lowered for a GPU: the test model's head size 8 is refused
    with pytest.raises(TypeError, match="True, False or None"):
        with fused_decode.interpret_mode(0):
            pass
    backend_default = jax.default_backend() != "gpu"
    assert fused_decode.default_interpret() is backend_default
    with fused_decode.interpret_mode(not backend_default):
        assert fused_decode.default_interpret() is (not backend_default)
        with fused_decode.interpret_mode(backend_default):  # nested blocks restore their outer value
            assert fused_decode.default_interpret() is backend_default
        assert fused_decode.default_interpret() is (not backend_default)
    assert fused_decode.default_interpret() is backend_default

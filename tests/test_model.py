"""GPT and its decode: the KV-cached decode equals the full forward; the mask hides value columns."""

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wsts_jax.configs import ModelConfig
from wsts_jax.model.decode import (
    DecodeCache,
    DecodeWeights,
    cache_from_layers,
    decode,
    decode_branch,
    encode,
    folded_norm_dense,
    new_branch,
    prepare_decode,
)
from wsts_jax.model.gpt import GPT, Block, attention_mask, init_params, layout_of

# Tiny layout: obs 2, act 1 -> T = 5; window of 4 transitions.
CFG = ModelConfig(obs_dim=2, act_dim=1, n_bins=7, seq_transitions=4, n_layer=2, n_head=2, n_embd=16, dropout=0.1)


@pytest.fixture(scope="module")
def params():
    return init_params(CFG, jax.random.PRNGKey(0))


def _forward_cache(model, params, tokens):
    """The full forward's logits ``[L, K]`` and its keys and values as a :class:`DecodeCache` of ``L`` slots."""
    logits, ks, vs = model.apply({"params": params}, tokens, method=GPT.forward)
    return logits, cache_from_layers(ks, vs)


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
    logits, cache = _forward_cache(model, params, padded)
    np.testing.assert_allclose(logits[:prefix], full[:prefix], atol=2e-5)
    weights = prepare_decode(params, CFG, fold=False)  # the LayerNorms and matmuls themselves

    def step(cache, pos):
        out, cache = decode(weights, tokens[pos], pos, cache, attention)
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
def test_folded_decode_weights_give_the_same_model(params, attention):
    """With :func:`prepare_decode`'s fused QKV and folded LayerNorms, the encode and the cached decode equal the
    full forward (with non-trivial LayerNorm weights); and the decode really reads each of those weights."""
    model = GPT(CFG)
    params = _with_random_layernorms(params, jax.random.PRNGKey(21))
    weights = prepare_decode(params, CFG)
    assert isinstance(weights, DecodeWeights) and weights.fold and len(weights.blocks) == CFG.n_layer
    d = CFG.n_embd
    block = weights.blocks[0]
    assert block.qkv.kernel.shape == block.ln1_qkv.kernel.shape == (d, 3 * d) and block.ln1_qkv.colsum.shape == (3 * d,)
    assert block.ln2_fc.kernel.shape == (d, 4 * d) and block.ln2_fc.bias.shape == (4 * d,)
    length, prefix = 19, 7
    tokens = _random_tokens(jax.random.PRNGKey(12), (length,))
    full = model.apply({"params": params}, tokens)

    @jax.jit
    def decode_all(w):  # the encode of the first ``prefix`` tokens, then a decode of each further token
        padded = jnp.zeros((length,), jnp.int32).at[:prefix].set(tokens[:prefix])
        first, cache = encode(w, padded, jnp.int32(prefix))
        out = [first]
        for pos in range(prefix, length - 1):
            logits, cache = decode(w, tokens[pos], jnp.int32(pos), cache, attention)
            out.append(logits)
        return jnp.stack(out)

    np.testing.assert_allclose(decode_all(weights), full[prefix - 1:-1], atol=2e-5)
    last = weights.blocks[-1]  # the encode's last block reads qkv itself; the decode reads the folded ones
    for name, leaf in (("qkv.kernel", last.qkv.kernel), ("ln1_qkv.kernel", last.ln1_qkv.kernel),
                       ("ln1_qkv.colsum", last.ln1_qkv.colsum), ("ln2_fc.kernel", last.ln2_fc.kernel),
                       ("ln2_fc.bias", last.ln2_fc.bias)):
        noise = 0.5 * jax.random.normal(jax.random.PRNGKey(7), leaf.shape)  # a constant would not show
        field, part = name.split(".")
        moved = getattr(last, field)._replace(**{part: leaf + noise})
        broken = weights.replace(blocks=(*weights.blocks[:-1], last.replace(**{field: moved})))
        assert not np.allclose(decode_all(broken), full[prefix - 1:-1], atol=1e-3), name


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
    prepared = prepare_decode(params, CFG).blocks[0]
    key = jax.random.PRNGKey(3)
    for mean in (0.0, 3.0, 30.0):
        x = mean + jax.random.normal(key, (64, CFG.n_embd))
        for name, plain in PLAIN_LN_MATMULS:
            want = block.apply({"params": params["block_0"]}, x, method=plain)
            got = folded_norm_dense(getattr(prepared, name), x)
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
    assert prepared.fold and prepared.config == cfg
    exact, half = Block(CFG), Block(cfg)
    for (name, plain), mean in itertools.product(PLAIN_LN_MATMULS, (0.0, 3.0, 30.0)):
        x = (mean + jax.random.normal(jax.random.PRNGKey(4), (64, CFG.n_embd))).astype(jnp.bfloat16)
        want = exact.apply({"params": params["block_0"]}, x.astype(jnp.float32), method=plain)
        got = folded_norm_dense(getattr(prepared.blocks[0], name), x)
        ref = half.apply({"params": params["block_0"]}, x, method=plain)
        assert got.dtype == jnp.bfloat16
        err, ref_err = (float(jnp.abs(a.astype(jnp.float32) - want).max()) for a in (got, ref))
        assert err <= ref_err + 1e-6, (name, mean, err, ref_err)
        assert err <= 1e-2 * float(jnp.abs(want).max()), (name, mean, err)
    tokens = _random_tokens(jax.random.PRNGKey(23), (12,))
    plain = prepare_decode(params, cfg, fold=False)
    for w in (prepared, plain):
        logits, cache = encode(w, tokens, jnp.int32(8))
        np.testing.assert_allclose(logits, GPT(cfg).apply({"params": params}, tokens)[7], atol=2e-2)
    np.testing.assert_allclose(decode(prepared, tokens[8], jnp.int32(8), encode(prepared, tokens, 8)[1])[0],
                               decode(plain, tokens[8], jnp.int32(8), encode(plain, tokens, 8)[1])[0], atol=2e-2)


@pytest.mark.parametrize("length", [1, 4, 5, 9, 12])
def test_encode_equals_full_forward(params, length):
    """decode.encode (the last block only at ``length - 1``) gives the full forward's logits at ``length - 1``
    and its keys/values in the first ``S`` slots, zeros after; decoding on from it matches the forward too."""
    model = GPT(CFG)
    size, capacity, total = 12, 19, 16
    tokens = _random_tokens(jax.random.PRNGKey(length), (total,))
    window = jnp.where(jnp.arange(size) < length, tokens[:size], 0)
    logits, cache = _forward_cache(model, params, window)
    weights = prepare_decode(params, CFG)
    enc_logits, enc = jax.jit(lambda t, n: encode(weights, t, n, capacity))(window, jnp.int32(length))
    np.testing.assert_allclose(enc_logits, logits[length - 1], atol=2e-5)
    for got, want in ((enc.k, cache.k), (enc.v, cache.v)):
        assert got.shape == (CFG.n_layer, CFG.n_head, capacity, CFG.n_embd // CFG.n_head)
        np.testing.assert_allclose(got[:, :, :size], want, atol=2e-5)
        np.testing.assert_array_equal(got[:, :, size:], 0.0)

    full = model.apply({"params": params}, tokens)

    def step(cache, pos):
        out, cache = decode(weights, tokens[pos], pos, cache)
        return cache, out

    _, decoded = jax.lax.scan(step, enc, jnp.arange(length, total))
    np.testing.assert_allclose(decoded, full[length:], atol=2e-5)


def test_encode_rejects_bad_sizes(params):
    weights = prepare_decode(params, CFG)
    with pytest.raises(ValueError, match="one stream of tokens"):
        encode(weights, jnp.zeros((2, 5), jnp.int32), 3)
    with pytest.raises(ValueError, match="8 tokens into 6 slots"):
        encode(weights, jnp.zeros((8,), jnp.int32), 3, 6)


@pytest.mark.parametrize("attention", ["dot", "reduce"])
def test_branch_decode_matches_full_forward(params, attention):
    """A candidate branching off a shared cache (read-only) and keeping its own few keys/values gets the full
    forward's logits, and the base cache is left as it was; both attention kernels agree."""
    model = GPT(CFG)
    length, prefix, capacity = 13, 8, 19
    tokens = _random_tokens(jax.random.PRNGKey(5), (length,))
    full = model.apply({"params": params}, tokens)
    padded = jnp.zeros((capacity,), jnp.int32).at[:prefix].set(tokens[:prefix])
    _, base = _forward_cache(model, params, padded)
    branch = new_branch(base, jnp.int32(prefix), length - prefix)
    weights = prepare_decode(params, CFG)

    def step(branch, pos):
        out, branch = decode_branch(weights, tokens[pos], pos, base, branch, attention)
        return branch, out

    _, decoded = jax.jit(lambda b: jax.lax.scan(step, b, jnp.arange(prefix, length)))(branch)
    np.testing.assert_allclose(decoded, full[prefix:], atol=2e-5)

    def plain(cache, pos):
        out, cache = decode(weights, tokens[pos], pos, cache)
        return cache, out

    _, plain_out = jax.lax.scan(plain, base, jnp.arange(prefix, length))
    np.testing.assert_allclose(plain_out, full[prefix:], atol=2e-5)


def test_unknown_decode_attention_is_an_error(params):
    _, cache = _forward_cache(GPT(CFG), params, jnp.zeros((10,), jnp.int32))
    with pytest.raises(ValueError, match="decode attention 'flash'"):
        decode(prepare_decode(params, CFG), jnp.int32(1), jnp.int32(3), cache, "flash")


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
    step = jax.jit(lambda p, t, i, c: decode(prepare_decode(p, CFG), t, i, c))
    out, _ = step(params, tokens[0, 0], jnp.int32(0), cache)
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

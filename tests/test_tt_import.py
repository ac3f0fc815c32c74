"""Import of TT checkpoints: a random TT-layout state_dict, a tiny D4RL file, an independent numpy reference.

Tiny config: obs 3, act 2 -> T 7; N 10 bins; 2 layers, 2 heads, width 16 (args.json n_embd 8 per head);
block size 10 * 7 - 1 = 69.
"""

from __future__ import annotations

import json
import math
import os
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from wsts_jax.data import OfflineDataset, load_dataset, save_d4rl_hdf5  # noqa: E402
from wsts_jax.model import tt_import  # noqa: E402
from wsts_jax.model.checkpoint import load_model  # noqa: E402

OBS, ACT, N, LAYERS, HEADS, WIDTH, SEQ = 3, 2, 10, 2, 2, 16, 10
T = OBS + ACT + 2
BLOCK = SEQ * T - 1
ARGS = {
    "dataset": "tiny-medium-v2", "N": N, "n_layer": LAYERS, "n_head": HEADS, "n_embd": WIDTH // HEADS,
    "discount": 0.9, "termination_penalty": -100, "subsampled_sequence_length": SEQ, "step": 1,
    "discretizer": "QuantileDiscretizer", "embd_pdrop": 0.1, "resid_pdrop": 0.1, "attn_pdrop": 0.1,
}


# --------------------------------------------------------------------------------------------------------------
# Fixtures: a TT release directory and a D4RL file.


def tt_mask() -> torch.Tensor:
    """TT's buffer, built as TT describes it: tril of ones, then every value column zeroed; [1, 1, S, S]."""
    mask = torch.tril(torch.ones(BLOCK, BLOCK))
    mask[:, T - 1 :: T] = 0
    return mask.view(1, 1, BLOCK, BLOCK)


def random_state_dict(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    rand = lambda *shape, scale=0.3: torch.randn(*shape, generator=g) * scale  # noqa: E731
    d = WIDTH
    state = {"tok_emb.weight": rand(N * T + 1, d, scale=1.0), "pos_emb": rand(1, BLOCK, d, scale=0.5)}
    for i in range(LAYERS):
        p = f"blocks.{i}."
        for ln in ("ln1", "ln2"):
            state[p + ln + ".weight"] = 1.0 + rand(d, scale=0.2)
            state[p + ln + ".bias"] = rand(d, scale=0.2)
        for name in ("query", "key", "value", "proj"):
            state[p + f"attn.{name}.weight"] = rand(d, d)
            state[p + f"attn.{name}.bias"] = rand(d, scale=0.1)
        state[p + "attn.mask"] = tt_mask()
        state[p + "mlp.0.weight"] = rand(4 * d, d)
        state[p + "mlp.0.bias"] = rand(4 * d, scale=0.1)
        state[p + "mlp.2.weight"] = rand(d, 4 * d)
        state[p + "mlp.2.bias"] = rand(d, scale=0.1)
    state["ln_f.weight"] = 1.0 + rand(d, scale=0.2)
    state["ln_f.bias"] = rand(d, scale=0.2)
    state["head.weight"] = rand(T, N + 1, d)
    return state


def write_release(directory, state, epochs=(0,), args=ARGS) -> str:
    os.makedirs(directory, exist_ok=True)
    for epoch in epochs:
        torch.save(state, os.path.join(directory, f"state_{epoch}.pt"))
    with open(os.path.join(directory, "args.json"), "w") as f:
        json.dump(args, f)
    return str(directory)


def tiny_dataset(seed: int = 1, n: int = 300) -> OfflineDataset:
    """Episodes ending in terminals and timeouts, and an unflagged tail (as TT's loader leaves behind)."""
    rng = np.random.default_rng(seed)
    terminals = np.zeros(n, bool)
    timeouts = np.zeros(n, bool)
    terminals[[40, 151]] = True
    timeouts[[99, 230]] = True
    return OfflineDataset.from_arrays(
        rng.normal(size=(n, OBS)), rng.uniform(-1, 1, size=(n, ACT)), rng.normal(1.0, 0.5, size=n),
        terminals, timeouts, env_name="tiny-medium-v2")


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    root = tmp_path_factory.mktemp("tt")
    state = random_state_dict()
    ckpt = write_release(root / "pretrained", state)
    data = save_d4rl_hdf5(str(root / "tiny.hdf5"), tiny_dataset())
    model = tt_import.import_tt(ckpt, data, str(root / "out"))
    return dict(root=root, ckpt=ckpt, data=data, out=str(root / "out"), state=state, model=model)


# --------------------------------------------------------------------------------------------------------------
# Independent references, written from TT's description (numpy float64, no Flax, no wsts_jax model code).


def _layer_norm(x, w, b, eps=1e-5):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w + b


_erf = np.vectorize(math.erf)


def _gelu(x):
    return 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0)))


def _softmax(x):
    x = x - x.max(-1, keepdims=True)
    e = np.exp(x)
    return e / e.sum(-1, keepdims=True)


def reference_logits(state: dict[str, torch.Tensor], ids: np.ndarray) -> np.ndarray:
    """TT's GPT forward on raw ids ``[B, L]`` -> logits ``[B, L, N+1]`` in float64."""
    sd = {k: v.double().numpy() for k, v in state.items()}
    b, length = ids.shape
    column = np.arange(length) % T
    offset_ids = np.where(ids == N, N * T, ids + column * N)  # [B, L]
    x = sd["tok_emb.weight"][offset_ids] + sd["pos_emb"][0, :length]  # [B, L, D]
    linear = lambda h, name: h @ sd[name + ".weight"].T + sd[name + ".bias"]  # noqa: E731  torch: x W^T + b
    dh = WIDTH // HEADS
    for i in range(LAYERS):
        p = f"blocks.{i}."
        visible = sd[p + "attn.mask"][0, 0, :length, :length] != 0  # [L, L]
        h = _layer_norm(x, sd[p + "ln1.weight"], sd[p + "ln1.bias"])
        q, k, v = (linear(h, p + f"attn.{n}").reshape(b, length, HEADS, dh).transpose(0, 2, 1, 3)
                   for n in ("query", "key", "value"))  # [B, H, L, dh]
        att = q @ k.transpose(0, 1, 3, 2) / math.sqrt(dh)  # [B, H, L, L]
        att = _softmax(np.where(visible, att, -np.inf))
        y = (att @ v).transpose(0, 2, 1, 3).reshape(b, length, WIDTH)
        x = x + linear(y, p + "attn.proj")
        h = _layer_norm(x, sd[p + "ln2.weight"], sd[p + "ln2.bias"])
        x = x + linear(_gelu(linear(h, p + "mlp.0")), p + "mlp.2")
    x = _layer_norm(x, sd["ln_f.weight"], sd["ln_f.bias"])
    head = sd["head.weight"][column]  # [L, N+1, D]: position p uses head[p mod T]
    return np.einsum("lkd,bld->blk", head, x)


def reference_tt_rows(dataset: OfflineDataset, discount: float, penalty: float) -> np.ndarray:
    """TT's ``joined_raw`` by a plain loop: rows 0..n-2, split after terminal|timeout, trailing part kept,
    reward := penalty at terminals, V_t = sum_{k>t} gamma^(k-t-1) r_k within the segment."""
    n = dataset.n_transitions - 1
    rewards = dataset.rewards[:n].astype(np.float64).copy()
    rewards[dataset.terminals[:n]] = penalty
    rows, start = [], 0
    for i in range(n):
        if dataset.terminals[i] or dataset.timeouts[i] or i == n - 1:
            r = rewards[start : i + 1]
            values = [sum(discount ** (k - t - 1) * r[k] for k in range(t + 1, len(r))) for t in range(len(r))]
            rows.append(np.concatenate([
                dataset.observations[start : i + 1], dataset.actions[start : i + 1], r[:, None],
                np.asarray(values)[:, None]], axis=1))
            start = i + 1
    return np.concatenate(rows)


def reference_quantile_edges(rows: np.ndarray, n_bins: int) -> np.ndarray:
    """Every ceil(n/N)-th sorted value per column plus the max (padded with the max to N+1), ``[T, N+1]``."""
    ordered = np.sort(rows, axis=0)
    step = math.ceil(len(rows) / n_bins)
    edges = np.concatenate([ordered[::step], ordered[-1:]])
    edges = np.concatenate([edges, np.repeat(ordered[-1:], n_bins + 1 - len(edges), axis=0)])
    return edges.T


# --------------------------------------------------------------------------------------------------------------
# Tests.


def random_ids(seed: int, batch: int, length: int) -> np.ndarray:
    """Raw ids 0..N with ~15% stop tokens and one window that ends in a run of stops."""
    rng = np.random.default_rng(seed)
    ids = rng.integers(0, N, size=(batch, length))
    ids[rng.random((batch, length)) < 0.15] = N
    ids[0, length // 2 :] = N
    return ids


@pytest.mark.parametrize("length", [BLOCK, 2 * T - 1, 1, 23])
def test_logits_match_numpy_reference(release, length):
    model = load_model(release["out"])
    ids = random_ids(length, 4, length)
    got = np.asarray(model.logits(ids), np.float64)
    want = reference_logits(release["state"], ids)
    assert got.shape == (4, length, N + 1)
    np.testing.assert_allclose(got, want, atol=1e-4, rtol=0)


def test_saved_model_metadata(release):
    model = load_model(release["out"])
    c = model.config
    assert (c.obs_dim, c.act_dim, c.n_bins, c.n_layer, c.n_head, c.n_embd, c.block_size) == (
        OBS, ACT, N, LAYERS, HEADS, WIDTH, BLOCK)
    assert model.temperature == 1.0
    meta = model.metadata
    assert meta["imported"] is True and meta["source"] == "trajectory-transformer"
    assert meta["epoch"] == 0 and meta["state_file"] == "state_0.pt"
    assert meta["checkpoint_dir"] == os.path.abspath(release["ckpt"])
    assert meta["dataset_path"] == os.path.abspath(release["data"])
    # The returned model is the one read back from disk.
    np.testing.assert_array_equal(release["model"].discretizer.edges, model.discretizer.edges)


def test_discretizer_is_tt_refit_of_the_file(release):
    """Edges equal an independent TT-style fit of the same file (last row dropped, tail kept)."""
    dataset = load_dataset(release["data"])
    rows = reference_tt_rows(dataset, ARGS["discount"], ARGS["termination_penalty"])
    assert rows.shape == (dataset.n_transitions - 1, T)
    want = reference_quantile_edges(rows.astype(np.float32), N)
    got = load_model(release["out"]).discretizer.edges
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    # And the module's own row builder gives TT's rows (same order).
    np.testing.assert_allclose(tt_import.tt_discretizer_episodes(dataset, ARGS).rows, rows, rtol=1e-5, atol=1e-4)


def test_newest_epoch_by_default_and_explicit_epoch(tmp_path):
    state = random_state_dict(3)
    ckpt = write_release(tmp_path / "ckpt", state, epochs=(0, 5, 12))
    data = save_d4rl_hdf5(str(tmp_path / "d.hdf5"), tiny_dataset())
    assert tt_import.find_state_file(ckpt) == (os.path.join(ckpt, "state_12.pt"), 12)
    assert tt_import.import_tt(ckpt, data, str(tmp_path / "o"), epoch=5).metadata["epoch"] == 5
    with pytest.raises(FileNotFoundError, match=r"state_7\.pt.*\[0, 5, 12\]"):
        tt_import.find_state_file(ckpt, 7)


def _import_with(tmp_path, state, args=ARGS):
    ckpt = write_release(tmp_path / "ckpt", state, args=args)
    data = save_d4rl_hdf5(str(tmp_path / "d.hdf5"), tiny_dataset())
    return tt_import.import_tt(ckpt, data, str(tmp_path / "o"))


def test_shape_mismatch_names_key_and_shapes(tmp_path):
    state = random_state_dict()
    state["blocks.1.attn.key.weight"] = state["blocks.1.attn.key.weight"][:, :15]
    with pytest.raises(ValueError, match=r"'blocks\.1\.attn\.key\.weight'.*expected shape \[16, 16\].*got \[16, 15\]"):
        _import_with(tmp_path, state)


def test_head_of_wrong_transition_dim_is_named(tmp_path):
    state = random_state_dict()
    state["head.weight"] = torch.zeros(T + 1, N + 1, WIDTH)
    with pytest.raises(ValueError, match=r"'head\.weight'.*\[7, 11, 16\].*got \[8, 11, 16\]"):
        _import_with(tmp_path, state)


def test_missing_and_unexpected_keys_are_named(tmp_path):
    state = random_state_dict()
    del state["blocks.0.mlp.2.bias"]
    state["blocks.0.extra.weight"] = torch.zeros(3)
    with pytest.raises(ValueError, match=r"missing keys \['blocks\.0\.mlp\.2\.bias'\].*"
                                         r"unexpected keys \['blocks\.0\.extra\.weight'\]"):
        _import_with(tmp_path, state)


def test_wrong_mask_buffer_is_an_error(tmp_path):
    state = random_state_dict()
    causal_only = torch.tril(torch.ones(BLOCK, BLOCK)).view(1, 1, BLOCK, BLOCK)  # value columns not hidden
    state["blocks.1.attn.mask"] = causal_only
    with pytest.raises(ValueError, match=r"'blocks\.1\.attn\.mask'.*differs.*query 6, key 6"):
        _import_with(tmp_path, state)


def test_width_is_per_head_in_args(tmp_path):
    """args.json n_embd = 16 (read as per head -> width 32) does not fit a width-16 state_dict."""
    with pytest.raises(ValueError, match=r"'tok_emb\.weight'.*expected shape \[71, 32\].*got \[71, 16\]"):
        _import_with(tmp_path, random_state_dict(), args={**ARGS, "n_embd": WIDTH})


def test_args_json_missing_key(tmp_path):
    args = {k: v for k, v in ARGS.items() if k != "discount"}
    with pytest.raises(ValueError, match=r"missing keys \['discount'\]"):
        _import_with(tmp_path, random_state_dict(), args=args)


def test_clear_error_without_torch(monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)
    with pytest.raises(ImportError, match=r"wsts-jax\[torch\]"):
        tt_import.require_torch()

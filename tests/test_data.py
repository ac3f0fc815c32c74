"""Tests of wsts_jax.data: loaders and their errors, episodes and values, discretizers, token windows.

Every file used is written here under ``tmp_path``; everything runs on CPU in a few seconds.
"""

from __future__ import annotations

import json
import math
import os

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wsts_jax.configs import DataConfig
from wsts_jax.data import (
    DatasetError,
    Discretizer,
    OfflineDataset,
    episode_returns,
    episodes_from_config,
    fit_quantile,
    fit_uniform,
    gather_windows,
    load_dataset,
    make_token_store,
    sample_batch,
    save_d4rl_hdf5,
    split_episodes,
    split_holdout,
)
from wsts_jax.data.discretizer import from_edges
from wsts_jax.errors import InputError
from wsts_jax.types import TokenLayout

# --------------------------------------------------------------------------------------------------------------
# Toy data.


def toy_arrays(obs_dim: int = 2, act_dim: int = 1) -> dict[str, np.ndarray]:
    """Two episodes: A = rows 0..2 (rewards 1, 2, 3; ends at a true terminal), B = rows 3..4 (rewards 4, 5;
    ends at a timeout). Observation column 0 is the row index, so every row is distinct."""
    n = 5
    obs = np.zeros((n, obs_dim), np.float32)
    obs[:, 0] = np.arange(n)
    obs[:, 1:] = 0.5 * np.arange(n)[:, None]
    act = np.linspace(-1, 1, n * act_dim, dtype=np.float32).reshape(n, act_dim)
    return dict(
        observations=obs,
        actions=act,
        rewards=np.array([1, 2, 3, 4, 5], np.float32),
        terminals=np.array([0, 0, 1, 0, 0], bool),
        timeouts=np.array([0, 0, 0, 0, 1], bool),
        next_observations=obs + 1,
    )


def toy_dataset(**overrides) -> OfflineDataset:
    arrays = toy_arrays()
    arrays.update(overrides)
    return OfflineDataset.from_arrays(**arrays)


def write_h5(path, arrays: dict, attrs: dict | None = None) -> str:
    """Write arrays verbatim (no checks), so malformed files can be made."""
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f.create_dataset(key, data=value)
        for key, value in (attrs or {}).items():
            f.attrs[key] = value
    return str(path)


def random_d4rl_arrays(n: int = 400, obs_dim: int = 3, act_dim: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    timeouts = np.zeros(n, bool)
    timeouts[np.arange(49, n, 50)] = True
    terminals = np.zeros(n, bool)
    terminals[[20, 130]] = True
    return dict(
        observations=rng.normal(size=(n, obs_dim)).astype(np.float32),
        actions=rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
        rewards=rng.normal(size=n).astype(np.float32),
        terminals=terminals,
        timeouts=timeouts,
    )


def write_minari(root, dataset: OfflineDataset, dataset_id: str = "toy/point/medium-v0") -> str:
    """Minari layout: ``root/data/main_data.hdf5`` with episode_<i> groups (T+1 observations each) and
    ``root/data/metadata.json``."""
    data_dir = os.path.join(root, "data")
    os.makedirs(data_dir, exist_ok=True)
    ends = np.flatnonzero(dataset.terminals | dataset.timeouts)
    begins = np.concatenate([[0], ends[:-1] + 1])
    with h5py.File(os.path.join(data_dir, "main_data.hdf5"), "w") as f:
        for i, (b, e) in enumerate(zip(begins, ends, strict=True)):
            g = f.create_group(f"episode_{i}")
            obs = np.concatenate([dataset.observations[b : e + 1], dataset.next_observations[e : e + 1]])
            g.create_dataset("observations", data=obs.astype(np.float64))
            g.create_dataset("actions", data=dataset.actions[b : e + 1])
            g.create_dataset("rewards", data=dataset.rewards[b : e + 1].astype(np.float64))
            g.create_dataset("terminations", data=dataset.terminals[b : e + 1])
            g.create_dataset("truncations", data=dataset.timeouts[b : e + 1])
    with open(os.path.join(data_dir, "metadata.json"), "w") as fh:
        json.dump({"dataset_id": dataset_id, "total_episodes": len(ends)}, fh)
    return str(root)


# --------------------------------------------------------------------------------------------------------------
# Episodes, penalty and values.


def test_values_and_penalty_hand_computed():
    # gamma = 0.5, penalty -100.
    # Episode A (terminal at its last step): rewards 1, 2, 3 -> penalised 1, 2, -100.
    #   V_2 = 0 (last step), V_1 = r_2 = -100, V_0 = r_1 + 0.5 * r_2 = 2 - 50 = -48.
    # Episode B (timeout, no penalty, no bootstrap): rewards 4, 5.  V_1 = 0, V_0 = r_1 = 5.
    ep = split_episodes(toy_dataset(), discount=0.5, termination_penalty=-100.0)
    layout = TokenLayout(2, 1)
    np.testing.assert_array_equal(ep.starts, [0, 3])
    np.testing.assert_array_equal(ep.lengths, [3, 2])
    np.testing.assert_array_equal(ep.terminated, [True, False])
    assert ep.rows.shape == (5, layout.transition_dim) and ep.rows.dtype == np.float32
    np.testing.assert_allclose(ep.rows[:, layout.reward_col], [1, 2, -100, 4, 5])
    np.testing.assert_allclose(ep.rows[:, layout.value_col], [-48, -100, 0, 5, 0])
    np.testing.assert_array_equal(ep.rows[:, layout.obs_slice], toy_arrays()["observations"])
    np.testing.assert_array_equal(ep.rows[:, layout.act_slice], toy_arrays()["actions"])


def test_values_default_config_gamma_099():
    # DataConfig: gamma 0.99, penalty -100.  A: V_0 = 2 + 0.99 * (-100) = -97, V_1 = -100, V_2 = 0.  B: 5, 0.
    ep = episodes_from_config(toy_dataset(), DataConfig())
    np.testing.assert_allclose(ep.rows[:, -1], [-97, -100, 0, 5, 0], rtol=1e-6)


def test_values_longer_episode_sum():
    # One 4-step timeout episode, rewards 1, 1, 1, 1, gamma 0.5:
    #   V_3 = 0, V_2 = 1, V_1 = 1 + 0.5 = 1.5, V_0 = 1 + 0.5 + 0.25 = 1.75.
    n = 4
    ds = OfflineDataset.from_arrays(
        np.zeros((n, 1)), np.zeros((n, 1)), np.ones(n), np.zeros(n), [0, 0, 0, 1]
    )
    ep = split_episodes(ds, discount=0.5)
    np.testing.assert_allclose(ep.rows[:, -1], [1.75, 1.5, 1.0, 0.0])


def test_timeouts_vs_terminals():
    # Same rewards, but episode A now ends by a timeout: no penalty, V_A = [2 + 0.5 * 3, 3, 0] = [3.5, 3, 0].
    ds = toy_dataset(terminals=np.zeros(5, bool), timeouts=np.array([0, 0, 1, 0, 1], bool))
    ep = split_episodes(ds, discount=0.5, termination_penalty=-100.0)
    np.testing.assert_allclose(ep.rows[:, -2], [1, 2, 3, 4, 5])
    np.testing.assert_allclose(ep.rows[:, -1], [3.5, 3, 0, 5, 0])
    assert not ep.terminated.any()
    # A row flagged as both terminal and timeout is a true terminal: penalised.
    both = toy_dataset(timeouts=np.array([0, 0, 1, 0, 1], bool))
    ep = split_episodes(both, discount=0.5, termination_penalty=-100.0)
    np.testing.assert_allclose(ep.rows[:, -2], [1, 2, -100, 4, 5])


def test_penalty_disabled_by_none_or_zero():
    for penalty in (None, 0.0):
        ep = split_episodes(toy_dataset(), discount=0.5, termination_penalty=penalty)
        np.testing.assert_allclose(ep.rows[:, -2], [1, 2, 3, 4, 5])


def test_trailing_incomplete_segment_dropped_with_warning():
    ds = toy_dataset(timeouts=np.zeros(5, bool))  # rows 3, 4 have no flag
    with pytest.warns(UserWarning, match="trailing incomplete segment of 2 transitions"):
        ep = split_episodes(ds, discount=0.5)
    assert ep.n_episodes == 1 and ep.n_transitions == 3
    assert ds.n_episodes == 1 and ds.n_trailing == 2


def test_split_holdout_whole_episodes():
    ds = OfflineDataset.from_arrays(**random_d4rl_arrays())
    ep = split_episodes(ds)
    train, hold = split_holdout(ep, 0.05, seed=3)
    assert hold.n_episodes >= 1 and train.n_episodes + hold.n_episodes == ep.n_episodes
    assert train.n_transitions + hold.n_transitions == ep.n_transitions
    # Each held-out episode is an episode of the original, whole.
    originals = {ep.episode(i).tobytes() for i in range(ep.n_episodes)}
    for part in (train, hold):
        np.testing.assert_array_equal(part.starts, np.concatenate([[0], np.cumsum(part.lengths)[:-1]]))
        for i in range(part.n_episodes):
            assert part.episode(i).tobytes() in originals
    # Same seed, same split; fraction 0 gives an empty holdout.
    again = split_holdout(ep, 0.05, seed=3)[1]
    np.testing.assert_array_equal(again.rows, hold.rows)
    train0, hold0 = split_holdout(ep, 0.0)
    assert hold0.n_episodes == 0 and hold0.rows.shape == (0, ep.transition_dim)
    assert train0.n_transitions == ep.n_transitions


# --------------------------------------------------------------------------------------------------------------
# Loading: good inputs.


def test_save_and_load_d4rl_roundtrip(tmp_path):
    ds = toy_dataset()
    path = save_d4rl_hdf5(tmp_path / "toy.hdf5", ds, attrs={"note": "hello"})
    assert sorted(os.listdir(tmp_path)) == ["toy.hdf5"]  # no temporary file left behind
    back = load_dataset(path)
    for key in ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations"):
        np.testing.assert_array_equal(getattr(back, key), getattr(ds, key))
    assert back.source == "d4rl-hdf5" and back.path == path
    assert back.metadata["attrs"]["note"] == "hello"
    assert (back.obs_dim, back.act_dim, back.n_transitions, back.n_episodes) == (2, 1, 5, 2)
    assert "episodes 2 (1 terminal, 1 timeout)" in back.summary()
    generated = OfflineDataset.from_arrays(**toy_arrays(), source="generated", env_name="hopper-gen")
    back = load_dataset(save_d4rl_hdf5(tmp_path / "gen.hdf5", generated))
    assert back.source == "generated" and back.env_name == "hopper-gen"


def test_float64_and_float_flags_accepted(tmp_path):
    arrays = random_d4rl_arrays()
    arrays = dict(
        observations=arrays["observations"].astype(np.float64),
        actions=arrays["actions"].astype(np.float64),
        rewards=arrays["rewards"].astype(np.float64)[:, None],  # [N, 1] is squeezed
        terminals=arrays["terminals"].astype(np.float32),
        timeouts=arrays["timeouts"].astype(np.float64),
    )
    path = write_h5(tmp_path / "hopper_medium-v2.hdf5", {**arrays, "infos/qpos": np.zeros((400, 4))})
    ds = load_dataset(path)
    assert ds.observations.dtype == np.float32 and ds.rewards.shape == (400,)
    assert ds.terminals.dtype == np.bool_ and ds.timeouts.dtype == np.bool_
    np.testing.assert_array_equal(ds.terminals, arrays["terminals"] == 1)
    assert ds.next_observations is None
    assert ds.metadata["extra_keys"] == ["infos/qpos"]
    assert ds.metadata["dtypes"]["observations"] == "float64"
    assert ds.env_name == "hopper-medium-v2"


def test_minari_directory_roundtrip(tmp_path):
    arrays = random_d4rl_arrays()
    # Inside an episode o'_t = o_{t+1}; after an episode's last step comes a state seen nowhere else.
    ends = np.flatnonzero(arrays["terminals"] | arrays["timeouts"])
    next_obs = np.roll(arrays["observations"], -1, axis=0)
    next_obs[ends] = arrays["observations"][ends] + 0.25
    ref = OfflineDataset.from_arrays(**arrays, next_observations=next_obs)
    root = write_minari(tmp_path / "medium-v0", ref)
    main = os.path.join(root, "data", "main_data.hdf5")
    for given in (root, os.path.join(root, "data"), main):
        ds = load_dataset(given)
        assert ds.source == "minari" and ds.env_name == "toy/point/medium-v0"
        assert ds.path == main
        for key in ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations"):
            np.testing.assert_array_equal(getattr(ds, key), getattr(ref, key), err_msg=key)
        assert ds.metadata["forced_timeouts"] == 0
    # Same data through both sources gives the same episodes.
    d4rl = load_dataset(save_d4rl_hdf5(tmp_path / "same.hdf5", ref))
    np.testing.assert_array_equal(split_episodes(d4rl).rows, split_episodes(load_dataset(root)).rows)


# --------------------------------------------------------------------------------------------------------------
# Loading: bad inputs, each message naming the file and the key.


def load_error(path) -> str:
    with pytest.raises(DatasetError) as info:
        load_dataset(path)
    return str(info.value)


def test_error_missing_path(tmp_path):
    msg = load_error(tmp_path / "nowhere.hdf5")
    assert "nowhere.hdf5" in msg and "does not exist" in msg


def test_error_not_hdf5(tmp_path):
    path = tmp_path / "notes.hdf5"
    path.write_text("observations,actions\n1,2\n")
    msg = load_error(path)
    assert "notes.hdf5" in msg and "not an HDF5 file" in msg


def test_error_truncated_file(tmp_path):
    path = write_h5(tmp_path / "cut.hdf5", random_d4rl_arrays(n=2000))
    data = open(path, "rb").read()
    with open(path, "wb") as fh:
        fh.write(data[: len(data) // 2])
    msg = load_error(path)
    assert "cut.hdf5" in msg and ("truncated" in msg or "could not read" in msg)


def test_error_missing_key(tmp_path):
    arrays = random_d4rl_arrays()
    del arrays["timeouts"]
    msg = load_error(write_h5(tmp_path / "nokey.hdf5", arrays))
    assert "nokey.hdf5" in msg and "missing key 'timeouts'" in msg


def test_error_unequal_lengths(tmp_path):
    arrays = random_d4rl_arrays()
    arrays["actions"] = arrays["actions"][:-3]
    msg = load_error(write_h5(tmp_path / "short.hdf5", arrays))
    assert "short.hdf5" in msg and "'actions'" in msg and "unequal lengths" in msg and "397" in msg


def test_error_wrong_rank(tmp_path):
    arrays = random_d4rl_arrays()
    arrays["observations"] = arrays["observations"][:, 0]
    msg = load_error(write_h5(tmp_path / "rank.hdf5", arrays))
    assert "rank.hdf5" in msg and "'observations'" in msg and "expected rank 2" in msg
    arrays = random_d4rl_arrays()
    arrays["rewards"] = np.zeros((400, 2))
    msg = load_error(write_h5(tmp_path / "rank2.hdf5", arrays))
    assert "rank2.hdf5" in msg and "'rewards'" in msg and "expected rank 1" in msg


def test_error_nan(tmp_path):
    arrays = random_d4rl_arrays()
    arrays["observations"][7, 1] = np.nan
    arrays["observations"][9, 0] = np.nan
    msg = load_error(write_h5(tmp_path / "nan.hdf5", arrays))
    assert "nan.hdf5" in msg and "'observations'" in msg and "2 NaN" in msg and "(7, 1)" in msg


def test_error_inf(tmp_path):
    arrays = random_d4rl_arrays()
    arrays["rewards"][11] = -np.inf
    msg = load_error(write_h5(tmp_path / "inf.hdf5", arrays))
    assert "inf.hdf5" in msg and "'rewards'" in msg and "1 Inf" in msg and "index 11" in msg


def test_error_no_complete_episode(tmp_path):
    arrays = random_d4rl_arrays()
    arrays["terminals"][:] = False
    arrays["timeouts"][:] = False
    msg = load_error(write_h5(tmp_path / "open.hdf5", arrays))
    assert "open.hdf5" in msg and "'terminals'" in msg and "no complete episode" in msg


def test_error_bad_flag_values(tmp_path):
    arrays = random_d4rl_arrays()
    arrays["terminals"] = arrays["terminals"].astype(np.float32)
    arrays["terminals"][5] = 0.5
    msg = load_error(write_h5(tmp_path / "flags.hdf5", arrays))
    assert "flags.hdf5" in msg and "'terminals'" in msg and "0/1" in msg


def test_error_minari_bad_episode(tmp_path):
    ds = toy_dataset()
    root = write_minari(tmp_path / "mini", ds)
    main = os.path.join(root, "data", "main_data.hdf5")
    with h5py.File(main, "a") as f:
        del f["episode_1/truncations"]
    msg = load_error(root)
    assert "main_data.hdf5" in msg and "episode_1/truncations" in msg
    with h5py.File(main, "a") as f:
        f["episode_1"].create_dataset("truncations", data=[False, True])
        del f["episode_0/observations"]
        f["episode_0"].create_dataset("observations", data=np.zeros((3, 2)))  # T = 3 needs 4
    msg = load_error(root)
    assert "episode_0/observations" in msg and "expected 4 rows" in msg


def test_error_minari_flag_before_the_last_step(tmp_path):
    """A Minari episode ends at its last step: an earlier termination would split it (and give its first part
    the terminal penalty) silently."""
    root = write_minari(tmp_path / "mini", toy_dataset())
    main = os.path.join(root, "data", "main_data.hdf5")
    with h5py.File(main, "a") as f:
        steps = f["episode_0/actions"].shape[0]
        flags = np.zeros(steps, bool)
        flags[0] = True
        del f["episode_0/terminations"]
        f["episode_0"].create_dataset("terminations", data=flags)
    msg = load_error(root)
    assert "episode_0/terminations" in msg and "index 0" in msg and f"last step only (index {steps - 1})" in msg


def test_error_values_beyond_float32(tmp_path):
    arrays = random_d4rl_arrays()
    arrays["observations"] = arrays["observations"].astype(np.float64)
    arrays["observations"][3, 1] = 1e39  # finite in the file, inf once stored as float32
    msg = load_error(write_h5(tmp_path / "big.hdf5", arrays))
    assert "big.hdf5" in msg and "'observations'" in msg and "float32's range" in msg and "(3, 1)" in msg


def test_error_not_a_minari_directory(tmp_path):
    (tmp_path / "empty").mkdir()
    msg = load_error(tmp_path / "empty")
    assert "empty" in msg and "main_data.hdf5" in msg


def test_error_in_memory_validation():
    with pytest.raises(DatasetError, match="<memory>: key 'actions'"):
        toy_dataset(actions=np.zeros((4, 1)))
    with pytest.raises(DatasetError, match="expected dtype float32"):
        OfflineDataset(**{**toy_arrays(), "rewards": np.zeros(5)})  # float64 without from_arrays


# --------------------------------------------------------------------------------------------------------------
# Discretizer.


def numpy_quantile_edges(x: np.ndarray, n_bins: int) -> np.ndarray:
    """Independent per-column reimplementation of TT's rule, padded by repeating the max."""
    out = []
    for col in x.T:
        step = math.ceil(len(col) / n_bins)
        e = list(np.sort(col)[::step]) + [col.max()]
        e += [col.max()] * (n_bins + 1 - len(e))
        out.append(e)
    return np.array(out, np.float32)


def brute_force_bins(edges: np.ndarray, x: np.ndarray) -> np.ndarray:
    """TT's rule by enumeration: the largest i with x >= edges[d, i] (-1 if none), clipped to [0, N-1]."""
    n_bins = edges.shape[1] - 1
    ge = x[..., None] >= edges  # [..., T, N+1]
    idx = np.where(ge.any(-1), edges.shape[1] - 1 - np.argmax(ge[..., ::-1], axis=-1), -1)
    return np.clip(idx, 0, n_bins - 1)


@pytest.mark.parametrize("n", [1000, 1037, 250])
def test_quantile_edges_match_numpy(n):
    rows = np.random.default_rng(n).normal(size=(n, 4)).astype(np.float32)
    disc = fit_quantile(rows, 100)
    assert disc.edges.shape == (4, 101) and disc.edges.dtype == np.float32 and disc.kind == "quantile"
    np.testing.assert_array_equal(disc.edges, numpy_quantile_edges(rows, 100))
    if n == 1000:  # multiple of N: every 10th sorted value, then the max, no padding
        np.testing.assert_array_equal(disc.edges[:, 100], rows.max(0))
        assert (np.diff(disc.edges, axis=1) > 0).all()


def test_encode_matches_tt_rule_numpy_and_jnp():
    rng = np.random.default_rng(0)
    rows = rng.normal(size=(500, 3)).astype(np.float32)
    disc = fit_quantile(rows, 20)
    x = np.concatenate([rows[:50], rng.normal(scale=3.0, size=(50, 3)).astype(np.float32), disc.edges.T])
    expected = brute_force_bins(disc.edges, x)
    tok = disc.encode(x)
    assert isinstance(tok, np.ndarray) and tok.dtype == np.int32
    np.testing.assert_array_equal(tok, expected)
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda d, v: d.encode(v))(disc, jnp.asarray(x))), expected)
    # Batched shapes and a column slice.
    np.testing.assert_array_equal(disc.encode(x.reshape(11, 11, 3)), expected.reshape(11, 11, 3))
    np.testing.assert_array_equal(disc.encode(x[:, 1:], start=1), expected[:, 1:])
    np.testing.assert_array_equal(disc.encode_column(x[:, 2], 2), expected[:, 2])
    np.testing.assert_array_equal(np.asarray(disc.encode_column(jnp.asarray(x[:, 2]), 2)), expected[:, 2])


def test_decode_midpoints_and_round_trip():
    rows = np.random.default_rng(1).normal(size=(2000, 5)).astype(np.float32)
    for disc in (fit_quantile(rows, 100), fit_uniform(rows, 100)):
        tokens = np.random.default_rng(2).integers(0, 100, size=(64, 5)).astype(np.int32)
        values = disc.decode(tokens)
        cols = np.arange(5)
        np.testing.assert_array_equal(values, (disc.edges[cols, tokens] + disc.edges[cols, tokens + 1]) / 2)
        np.testing.assert_array_equal(disc.encode(values), tokens)  # encode(decode(tok)) == tok
        jitted = jax.jit(lambda d, t: d.encode(d.decode(t)))(disc, jnp.asarray(tokens))
        np.testing.assert_array_equal(np.asarray(jitted), tokens)
        assert disc.centers.shape == (5, 100)
        np.testing.assert_array_equal(disc.decode_column(tokens[:, 3], 3), values[:, 3])
        # The stop token (N) is clipped into range rather than indexing out of bounds.
        assert disc.decode(np.full((1, 5), 100)).shape == (1, 5)


def test_uniform_edges_and_constant_column():
    rows = np.stack([np.linspace(-2, 2, 50), np.full(50, 3.0)], axis=1).astype(np.float32)
    disc = fit_uniform(rows, 8)
    np.testing.assert_allclose(disc.edges[0], np.linspace(-2, 2, 9), rtol=1e-6)
    np.testing.assert_array_equal(disc.edges[1], np.full(9, 3.0, np.float32))
    tok = disc.encode(rows)
    assert tok[:, 1].tolist() == [7] * 50 and tok[0, 0] == 0 and tok[-1, 0] == 7
    np.testing.assert_array_equal(disc.decode(tok)[:, 1], rows[:, 1])  # the constant decodes exactly


def test_expectation_and_variance_vs_numpy():
    rows = np.random.default_rng(3).normal(size=(1000, 4)).astype(np.float32)
    disc = fit_quantile(rows, 10)
    logits = np.random.default_rng(4).normal(size=(6, 11)).astype(np.float32)  # N + 1 classes (stop last)
    probs = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    c = disc.centers[2].astype(np.float64)
    p = probs[:, :10].astype(np.float64)  # stop dropped, not renormalised
    mean = (p * c).sum(-1)
    # the variable both moments describe: the bin centre, or 0 for the stop token, over all N + 1 classes
    values, q = np.append(c, 0.0), probs.astype(np.float64)
    assert np.allclose((q * values).sum(-1), mean)
    var = (q * (values - mean[:, None]) ** 2).sum(-1)
    assert np.all(var > (p * (c - mean[:, None]) ** 2).sum(-1))  # the stop mass adds s E^2
    np.testing.assert_allclose(disc.expectation(probs, 2), mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(disc.variance(probs, 2), var, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(disc.expectation(probs[:, :10], 2), mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(disc.variance(probs[:, :10], 2), var, rtol=1e-5, atol=1e-6)
    full = p / p.sum(-1, keepdims=True)  # no stop mass: the plain variance
    plain = (full * (c - (full * c).sum(-1, keepdims=True)) ** 2).sum(-1)
    np.testing.assert_allclose(disc.variance(full.astype(np.float32), 2), plain, rtol=1e-5, atol=1e-6)
    moments = jax.jit(lambda d, q: (d.expectation(q, 2), d.variance(q, 2)))(disc, jnp.asarray(probs))
    np.testing.assert_allclose(moments[0], mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(moments[1], var, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="10 or 11 classes"):
        disc.expectation(probs[:, :5], 2)


def test_discretizer_save_load(tmp_path):
    rows = np.random.default_rng(5).normal(size=(300, 3)).astype(np.float32)
    disc = fit_uniform(rows, 16)
    disc.save(tmp_path / "disc")
    assert sorted(os.listdir(tmp_path / "disc")) == ["discretizer.json", "discretizer.npz"]
    header = json.loads((tmp_path / "disc" / "discretizer.json").read_text())
    assert header["kind"] == "uniform" and header["n_bins"] == 16 and header["transition_dim"] == 3
    back = Discretizer.load(tmp_path / "disc")
    assert back.kind == "uniform"
    np.testing.assert_array_equal(back.edges, disc.edges)
    with pytest.raises(ValueError, match="non-decreasing"):
        from_edges(disc.edges[:, ::-1])


@pytest.mark.parametrize("header", ['[1, 2]', '{"kind": "quantile", "n_bins": "16", "transition_dim": 3}',
                                    '{"kind": "other", "n_bins": 16, "transition_dim": 3}',
                                    '{"kind": "uniform", "n_bins": 8, "transition_dim": 3}'])
def test_discretizer_bad_header_names_the_file(tmp_path, header):
    fit_uniform(np.random.default_rng(5).normal(size=(300, 3)).astype(np.float32), 16).save(tmp_path / "disc")
    (tmp_path / "disc" / "discretizer.json").write_text(header)
    with pytest.raises(InputError, match="discretizer"):
        Discretizer.load(tmp_path / "disc")


# --------------------------------------------------------------------------------------------------------------
# Token store and windows.


def toy_store(seq_transitions: int = 3):
    ep = split_episodes(toy_dataset(), discount=0.5)
    disc = fit_uniform(ep.rows, 10)
    return ep, disc, make_token_store(ep, disc, seq_transitions)


def test_token_store_layout_and_stop_padding():
    ep, disc, store = toy_store(seq_transitions=3)
    # Episodes of 3 and 2 steps, each followed by seq - 1 = 2 stop rows: R = 3 + 2 + 2 + 2 = 9.
    assert store.tokens.shape == (9, 5) and store.tokens.dtype == jnp.uint8
    np.testing.assert_array_equal(store.starts, [0, 1, 2, 5, 6])
    tokens = np.asarray(store.tokens)
    np.testing.assert_array_equal(tokens[[0, 1, 2, 5, 6]], disc.encode(ep.rows))
    assert (tokens[[3, 4, 7, 8]] == 10).all()  # stop token = n_bins
    assert store.n_windows == 5 and store.window_tokens == 15 and store.stop_token == 10


def test_windows_shapes_shift_and_end_of_episode():
    ep, disc, store = toy_store(seq_transitions=3)
    inputs, targets, mask = gather_windows(store, jnp.arange(store.n_windows))
    assert inputs.shape == targets.shape == mask.shape == (5, 3 * 5 - 1) and inputs.dtype == jnp.int32
    assert bool(mask.all())  # no max_path_length: every position counts
    inputs, targets = np.asarray(inputs), np.asarray(targets)
    np.testing.assert_array_equal(inputs[:, 1:], targets[:, :-1])  # targets = inputs shifted by one
    tok = disc.encode(ep.rows)
    # Window at the last step of episode A (row 2): that row, then two stop rows (never episode B).
    full = np.concatenate([inputs[2], targets[2, -1:]])
    np.testing.assert_array_equal(full[:5], tok[2])
    assert (full[5:] == 10).all()
    # Window at the first step of episode B: its two rows then one stop row.
    full = np.concatenate([inputs[3], targets[3, -1:]])
    np.testing.assert_array_equal(full[:10], tok[3:5].reshape(-1))
    assert (full[10:] == 10).all()


def test_loss_mask_is_tts_max_path_length_rule():
    """TT's DiscretizedDataset: a window starting at episode step ``t`` masks, over its flattened inputs, every
    token of a row at step ``t + r > max_path_length - 1``. Checked against that rule written out for every window
    of episodes of 3 and 2 steps with max_path_length 3 (the first episode is 'timed out' at the limit)."""
    ep = split_episodes(toy_dataset(), discount=0.5)
    disc = fit_uniform(ep.rows, 10)
    seq, T, limit = 3, 5, 3
    store = make_token_store(ep, disc, seq, max_path_length=limit)
    _, _, mask = gather_windows(store, jnp.arange(store.n_windows))
    steps = [0, 1, 2, 0, 1]  # each window's start step within its episode
    for w, t in enumerate(steps):
        row_ok = np.array([t + r <= limit - 1 for r in range(seq)])
        expected = np.repeat(row_ok, T)[:-1]  # TT: mask = mask.view(-1)[:-1], aligned with the inputs
        np.testing.assert_array_equal(np.asarray(mask[w]), expected, err_msg=f"window {w} (start step {t})")
    assert not bool(mask.all()) and bool(mask[3].all())  # the 2-step episode's padding (steps 2, 3) counts
    # The loss counts masked positions as zeros in the mean, as TT's (loss * mask).mean().
    from wsts_jax.training.core import token_loss

    logits = jax.random.normal(jax.random.PRNGKey(0), (5, seq * T - 1, 11))
    inputs, targets, mask = gather_windows(store, jnp.arange(5))
    ce = -np.take_along_axis(np.asarray(jax.nn.log_softmax(logits)), np.asarray(targets)[..., None], -1)[..., 0]
    weights = jnp.asarray([1.0, 2.0, 3.0, 4.0, 5.0])
    expected = np.mean(ce * np.asarray(weights)[(np.arange(seq * T - 1) + 1) % T] * np.asarray(mask))
    np.testing.assert_allclose(token_loss(logits, targets, weights, mask), expected, rtol=1e-5)


def test_sample_batch_every_start_reachable_under_jit():
    _, _, store = toy_store(seq_transitions=2)
    all_inputs, _, _ = gather_windows(store, jnp.arange(store.n_windows))
    every = {tuple(row) for row in np.asarray(all_inputs)}
    assert len(every) == store.n_windows  # distinct windows

    @jax.jit
    def epoch(store, key):
        def step(carry, k):
            x, y, _ = sample_batch(store, k, 64)
            return carry + (x == y).sum(), (x, y)

        return jax.lax.scan(step, jnp.zeros((), jnp.int32), jax.random.split(key, 8))

    _, (xs, ys) = epoch(store, jax.random.PRNGKey(0))
    assert xs.shape == ys.shape == (8, 64, 2 * 5 - 1)
    sampled = {tuple(row) for row in np.asarray(xs).reshape(-1, 9)}
    assert sampled == every
    np.testing.assert_array_equal(np.asarray(xs)[..., 1:], np.asarray(ys)[..., :-1])
    # New-style typed keys work too.
    x, _, _ = jax.jit(sample_batch, static_argnums=2)(store, jax.random.key(1), 4)
    assert x.shape == (4, 9)


def test_token_store_int32_for_many_bins():
    ep = split_episodes(toy_dataset(), discount=0.5)
    store = make_token_store(ep, fit_uniform(ep.rows, 300), 2)
    assert store.tokens.dtype == jnp.int32 and int(np.asarray(store.tokens).max()) == 300


def test_episode_returns_matches_a_python_loop():
    rng = np.random.default_rng(3)
    rewards = rng.normal(size=200).astype(np.float32)
    ends = rng.random(200) < 0.07
    ends[150:] = False  # a trailing incomplete segment belongs to no episode
    expected, total = [], 0.0
    for r, end in zip(rewards, ends, strict=True):
        total += float(r)
        if end:
            expected.append(total)
            total = 0.0
    got = episode_returns(rewards, ends)
    assert got.shape == (int(ends.sum()),)
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-9)
    assert episode_returns(rewards, np.zeros(200, bool)).shape == (0,)

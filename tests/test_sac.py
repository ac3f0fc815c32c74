"""The resumable SAC loop (``wsts_jax.behavior.sac``, issue 33): a run cut by its time budget or killed, then
called again, ends with exactly the parameters, optimiser states, buffer and keys of the same run uninterrupted;
the run folder stays readable by ``load_run`` and by Brax's own checkpoint loader; a resume with other settings
and bad keyword arguments are refused, naming them; a state cut mid-write leaves the previous one in force; the
state files split at ``max_file_bytes``; the buffer's compact rows round-trip.

All on CPU with the pure-JAX toy (``PointMass``, 20-step episodes) and 8x8 networks.
"""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest

from wsts_jax.behavior import sac, train_behavior_policy
from wsts_jax.behavior.train import load_run
from wsts_jax.envs import make_env
from wsts_jax.errors import InputError

NETWORK = dict(hidden_layer_sizes=[8, 8], activation="relu")
KWARGS = dict(num_timesteps=200, num_envs=4, batch_size=8, min_replay_size=32, max_replay_size=1024,
              grad_updates_per_step=1, num_eval_envs=4, learning_rate=1e-3, discounting=0.97)
NUM_EVALS = 4  # the initial evaluation, then 3 epochs


@pytest.fixture(scope="module")
def toy():
    return make_env("toy", max_steps=20)


def run(toy, run_dir, log=lambda *_: None, budget_s=None, stop_return=None, **extra):
    return train_behavior_policy("toy", None, "sac", {**KWARGS, **extra}, num_evals=NUM_EVALS, network=NETWORK,
                                 env=toy, log=log, run_dir=str(run_dir), budget_s=budget_s, stop_return=stop_return)


def progress(run_dir) -> list[dict]:
    with open(os.path.join(run_dir, "progress.jsonl"), encoding="utf-8") as f:
        return [json.loads(line) for line in f]


def assert_trees_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# ---- resume ---------------------------------------------------------------------------------------------------
def test_a_run_cut_by_its_budget_and_killed_resumes_to_the_uninterrupted_result(toy, tmp_path):
    """One test (one set of compiles): the uninterrupted run; the same run cut by its budget, killed, resumed;
    the run folder read by load_run and Brax; a resume with other settings refused."""
    whole_dir = tmp_path / "whole"
    whole = run(toy, whole_dir)
    steps = [s.step for s in whole.snapshots]
    assert len(steps) == NUM_EVALS - 1 and not whole.stopped_by_budget
    run_dir = tmp_path / "cut"

    # 1. the budget ends the first call after its first epoch (its state saved)
    first = run(toy, run_dir, budget_s=0.0)
    assert first.stopped_by_budget and [s.step for s in first.snapshots] == steps[:1]
    assert sac.saved_step(str(run_dir)) == steps[0]

    # 2. a call killed after epoch 2's checkpoint and progress line, before its state
    def log(line):
        if f"step {steps[1]:>10d}" in line:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(toy, run_dir, log=log)
    assert sac.saved_step(str(run_dir)) == steps[0]
    assert [r["step"] for r in progress(run_dir)] == [0, steps[0], steps[1]]
    assert sorted(os.listdir(run_dir / "checkpoints")) == [f"{s:012d}" for s in steps[:2]]

    # 3. the next call goes on from epoch 1's state: the killed call's line and checkpoint are dropped (seen by
    # the first evaluation of the call), epochs 2 and 3 redone
    lines, seen = [], []

    def log(line):
        if not seen:
            seen.append((sorted(os.listdir(run_dir / "checkpoints")), [r["step"] for r in progress(run_dir)]))
        lines.append(line)

    final = run(toy, run_dir, log=log)
    assert seen[0] == ([f"{steps[0]:012d}"], [0, steps[0]])
    assert any(f"resuming from env step {steps[0]}" in line and "env states restored" in line for line in lines)
    assert not final.stopped_by_budget and [s.step for s in final.snapshots] == steps
    for a, b in zip(final.snapshots, whole.snapshots, strict=True):  # bitwise: policy, normaliser, eval returns
        assert_trees_equal(a.tree, b.tree)
        assert a.eval_return == b.eval_return and a.eval_return_std == b.eval_return_std
    assert [r["step"] for r in progress(run_dir)] == [0, *steps]
    # the whole state: Q, target Q, Adam states, log-alpha, keys, buffer, env states
    cut_state = sac.read_state(str(run_dir / "state")).arrays()
    whole_state = sac.read_state(str(whole_dir / "state")).arrays()
    assert sorted(cut_state) == sorted(whole_state)
    assert any(k.startswith("train/target_q_params/") for k in cut_state) and "train/log_alpha" in cut_state
    for name in whole_state:
        np.testing.assert_array_equal(cut_state[name], whole_state[name], err_msg=name)

    # 4. load_run reads the resumed run; a call on a finished run trains nothing and returns the same
    loaded = load_run(str(run_dir))
    assert [s.step for s in loaded.snapshots] == steps
    np.testing.assert_array_equal(loaded.returns, whole.returns)
    again = run(toy, run_dir, log=lines.append)
    assert "the run is complete" in lines[-1] and [s.step for s in again.snapshots] == steps

    # 5. the checkpoints are Brax's SAC format: its own loader rebuilds the policy; the state files fit 16 MiB each
    from brax.training.agents.sac import checkpoint as brax_sac_checkpoint

    policy = brax_sac_checkpoint.load_policy(str(run_dir / "checkpoints" / f"{steps[-1]:012d}"), deterministic=True)
    action, _ = policy(np.array([0.05, -0.02], np.float32), jax.random.PRNGKey(0))
    assert action.shape == (1,)
    files = sac.state_files(str(run_dir))
    assert files[0].endswith("LATEST.json") and all(os.path.getsize(f) <= 16 * 2**20 for f in files)

    # 6. a resume with other settings is refused before anything is written
    before = (run_dir / "run.json").read_text()
    with pytest.raises(InputError, match=r"other hyperparameters \(learning_rate: saved 0.001, now 0.0003\)"):
        run(toy, run_dir, learning_rate=3e-4)
    with pytest.raises(InputError, match=r"of other settings \(config: saved"):  # the network: run.json's config
        train_behavior_policy("toy", None, "sac", KWARGS, num_evals=NUM_EVALS, env=toy, run_dir=str(run_dir),
                              network=dict(hidden_layer_sizes=[16, 16], activation="relu"))
    assert (run_dir / "run.json").read_text() == before


def test_a_run_stops_at_its_target_return_with_its_state_saved_and_goes_on_later(toy, tmp_path):
    run_dir = tmp_path / "run"
    lines = []
    first = run(toy, run_dir, log=lines.append, stop_return=float(np.finfo(np.float32).min))
    assert first.stopped_by_budget and len(first.snapshots) == 1  # stopped after the first epoch's evaluation
    step = first.snapshots[0].step
    assert sac.saved_step(str(run_dir)) == step and any(f"at env step {step}: stopping" in x for x in lines)
    # a target above every return stops nothing; the run goes on from the saved state to its end
    final = run(toy, run_dir, log=lines.append, stop_return=1e9)
    assert not final.stopped_by_budget and len(final.snapshots) == NUM_EVALS - 1
    assert final.snapshots[0].step == step


def test_state_options_may_change_between_calls_and_trade_exactness_for_size(toy, tmp_path):
    """buffer_keep / buffer_dtype / save_env_state: the first call saves 40 float16 transitions and no env
    states; the resumed call restores that buffer, resets its envs, and runs to the end. (Before that: a call
    killed before its first state leaves nothing to resume; its progress line is dropped by the next call.)"""
    run_dir = tmp_path / "small"

    def killed_at_step_0(line):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):  # a call killed before its first state: the next one starts over
        run(toy, run_dir, log=killed_at_step_0)
    assert [r["step"] for r in progress(run_dir)] == [0] and sac.saved_step(str(run_dir)) is None
    run(toy, run_dir, budget_s=0.0, buffer_keep=40, buffer_dtype="float16", save_env_state=False)
    assert [r["step"] for r in progress(run_dir)] == [0, 88]
    state = sac.read_state(str(run_dir / "state"))
    arrays = state.arrays()
    assert state.meta["buffer"] == {"filled": 32 + 4 * 14, "saved": 40, "dtype": "float16"}
    assert arrays["buffer/observation"].shape == (40, 2) and arrays["buffer/observation"].dtype == np.float16
    assert arrays["buffer/discount"].dtype == np.uint8 and not any(k.startswith("env/") for k in arrays)
    lines = []
    final = run(toy, run_dir, log=lines.append)  # the options are free to change: default ones now
    assert any("buffer 40 of 88 transitions, float16; env states reset afresh" in line for line in lines)
    assert len(final.snapshots) == NUM_EVALS - 1 and np.all(np.isfinite(final.returns))
    meta = sac.read_state(str(run_dir / "state")).meta
    assert meta["buffer"] == {"filled": 40 + 2 * 4 * 14, "saved": 40 + 2 * 4 * 14, "dtype": "float32"}


def test_a_reduced_state_keeps_the_train_state_and_the_buffer_tail_and_resumes(toy, tmp_path):
    """reduce_state (what a device call sends on when the full state is too big to travel): the train state and
    keys exactly, the last 40 transitions (float16 observations and actions, next observations renumbered), no
    env states; a run folder holding it resumes and runs to the end."""
    import shutil

    run_dir = tmp_path / "full"
    run(toy, run_dir, budget_s=0.0)  # stops after its first epoch, the full float32 state saved
    full = sac.read_state(str(run_dir / "state"))
    reduced_dir = tmp_path / "reduced"
    shutil.copytree(run_dir, reduced_dir, ignore=shutil.ignore_patterns("state"))
    small = sac.reduce_state(str(run_dir), str(reduced_dir / "state"), buffer_keep=40)
    a, b = full.arrays(), small.arrays()
    assert small.step == full.step and small.meta["buffer"] == {**full.meta["buffer"], "saved": 40,
                                                                "dtype": "float16"}
    assert not small.meta["env_state_saved"] and not any(k.startswith("env/") for k in b)
    for name in a:
        if name.startswith(("train/", "key/")) or name == "buffer/key":
            np.testing.assert_array_equal(b[name], a[name], err_msg=name)
    columns = {"observation": (0, 2), "action": (2, 3), "reward": (3, 4), "discount": (4, 5),
               "next_observation": (5, 7), "extras/state_extras/truncation": (7, 8)}
    strip = lambda arrays: {k.removeprefix("buffer/"): v for k, v in arrays.items()  # noqa: E731
                            if k.startswith("buffer/")}
    rows_full = sac.expand_rows(strip(a), columns, KWARGS["num_envs"])
    rows_small = sac.expand_rows(strip(b), columns, KWARGS["num_envs"])
    np.testing.assert_allclose(rows_small, rows_full[-40:], rtol=2**-11, atol=1e-7)
    lines = []
    final = run(toy, reduced_dir, log=lines.append)
    assert any("buffer 40 of 88 transitions, float16; env states reset afresh" in line for line in lines)
    assert len(final.snapshots) == NUM_EVALS - 1 and np.all(np.isfinite(final.returns))
    with pytest.raises(InputError, match="no saved SAC state"):
        sac.reduce_state(str(tmp_path / "nothing"), str(tmp_path / "out"))


def test_bad_keyword_arguments_are_named(toy, tmp_path):
    with pytest.raises(InputError, match=r"unknown keyword argument\(s\) \['batchsize', 'num_timestep'\]"):
        train_behavior_policy("toy", None, "sac", {"num_timestep": 100, "batchsize": 8}, env=toy,
                              run_dir=str(tmp_path / "bad"))
    assert not (tmp_path / "bad").exists()  # refused before anything is written
    with pytest.raises(InputError, match="buffer_dtype 'bfloat16'"):
        sac.resolve_kwargs({"num_timesteps": 100, "buffer_dtype": "bfloat16"})
    with pytest.raises(InputError, match="min_replay_size 100 >= num_timesteps 100"):
        sac.resolve_kwargs({"num_timesteps": 100, "min_replay_size": 100})
    with pytest.raises(InputError, match="num_timesteps is required"):
        sac.train(toy.brax_env, episode_length=20)


# ---- the state store ------------------------------------------------------------------------------------------
def arrays_of(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"big": rng.normal(size=(3000, 17)).astype(np.float32), "scalar": np.asarray(seed, np.int32),
            "keys": np.arange(2, dtype=np.uint32) + seed, "half": rng.normal(size=(500, 3)).astype(np.float16),
            "empty": np.zeros((0, 4), np.float32)}


def test_state_files_split_at_max_file_bytes(tmp_path):
    arrays = arrays_of(0)  # "big" is 204 kB: four files of at most 64 KiB
    folder = sac.write_state(str(tmp_path), arrays, {"env_steps": 5}, max_file_bytes=64 * 1024)
    parts = sorted(f for f in os.listdir(folder) if f.startswith("part-"))
    assert len(parts) >= 4 and all(os.path.getsize(os.path.join(folder, f)) <= 64 * 1024 for f in parts)
    state = sac.read_state(str(tmp_path))
    assert state.step == 5 and state.meta == {"env_steps": 5}
    back = state.arrays()
    assert sorted(back) == sorted(arrays)
    for name, value in arrays.items():
        assert back[name].dtype == value.dtype and back[name].shape == value.shape
        np.testing.assert_array_equal(back[name], value)


def test_a_state_cut_mid_write_leaves_the_previous_one_in_force(tmp_path, monkeypatch):
    sac.write_state(str(tmp_path), arrays_of(1), {"env_steps": 10}, max_file_bytes=64 * 1024)
    real_write = sac._write_npz
    calls = []

    def dies_on_the_second_file(path, members):
        calls.append(path)
        if len(calls) == 2:
            with open(path, "wb") as f:  # half a file, then the kill
                f.write(b"PK\x03\x04 half")
            raise KeyboardInterrupt
        real_write(path, members)

    monkeypatch.setattr(sac, "_write_npz", dies_on_the_second_file)
    with pytest.raises(KeyboardInterrupt):
        sac.write_state(str(tmp_path), arrays_of(2), {"env_steps": 20}, max_file_bytes=64 * 1024)
    monkeypatch.setattr(sac, "_write_npz", real_write)
    state = sac.read_state(str(tmp_path))  # still the first: LATEST.json was not replaced
    assert state.step == 10
    np.testing.assert_array_equal(state.arrays()["big"], arrays_of(1)["big"])
    assert len([e for e in os.listdir(tmp_path) if e[0].isdigit()]) == 2  # the cut folder is still there
    # the next complete write takes effect and clears the old state and the cut folder
    folder = sac.write_state(str(tmp_path), arrays_of(3), {"env_steps": 30})
    assert sorted(os.listdir(tmp_path)) == sorted(["LATEST.json", os.path.basename(folder)])
    assert sac.read_state(str(tmp_path)).step == 30
    # a state damaged after it was written (a part file cut) is refused, not silently replaced
    part = os.path.join(folder, "part-000.npz")
    with open(part, "r+b") as f:
        f.truncate(100)
    with pytest.raises(InputError, match="damaged: part-000.npz is 100 bytes"):
        sac.read_state(str(tmp_path))
    assert sac.read_state(str(tmp_path / "none")) is None


def test_buffer_rows_round_trip_compactly():
    """Rows as Brax's buffer holds them: 3 envs a step, next_observation = the same env's next observation
    except at a resume (row 7's env was reset) and in the last step."""
    columns = {"observation": (0, 2), "action": (2, 3), "reward": (3, 4), "discount": (4, 5),
               "next_observation": (5, 7), "extras/state_extras/truncation": (7, 8)}
    rng = np.random.default_rng(0)
    stride, steps = 3, 6
    obs = rng.normal(size=(steps + 1, stride, 2)).astype(np.float32) * 30
    rows = np.zeros((steps * stride, 8), np.float32)
    rows[:, 0:2] = obs[:-1].reshape(-1, 2)
    rows[:, 5:7] = obs[1:].reshape(-1, 2)
    rows[7, 5:7] = [9.0, 9.0]  # this env's episode was cut here
    rows[:, 2] = rng.uniform(-1, 1, size=len(rows))
    rows[:, 3] = rng.normal(size=len(rows))
    rows[:, 4] = rng.integers(0, 2, size=len(rows))
    compact = sac.compact_rows(rows, columns, stride)
    assert compact["next_observation/rows"].tolist() == [7, 15, 16, 17]
    assert compact["discount"].dtype == np.uint8 and compact["extras/state_extras/truncation"].dtype == np.uint8
    assert compact["reward"].dtype == np.float32
    np.testing.assert_array_equal(sac.expand_rows(compact, columns, stride), rows)
    half = sac.compact_rows(rows, columns, stride, "float16")
    assert half["observation"].dtype == np.float16
    np.testing.assert_allclose(sac.expand_rows(half, columns, stride), rows, rtol=2**-11, atol=0)


def test_pytrees_round_trip_through_named_arrays():
    """Env states may hold typed PRNG keys; a template of ShapeDtypeStructs (what a resume has) rebuilds them."""
    tree = {"keys": jax.random.split(jax.random.key(3, impl="rbg"), 4), "x": np.arange(3, dtype=np.float32)}
    arrays = sac.tree_to_arrays(tree, "env/")
    assert arrays["env/keys"].dtype == np.uint32 and arrays["env/keys"].shape == (4, 4)
    for template in (tree, jax.eval_shape(lambda: tree)):
        back = sac.tree_from_arrays(template, arrays, "env/", "the test state")
        assert back["keys"].dtype == tree["keys"].dtype
        np.testing.assert_array_equal(jax.random.key_data(back["keys"]), jax.random.key_data(tree["keys"]))
        np.testing.assert_array_equal(back["x"], tree["x"])
    with pytest.raises(InputError, match=r"the test state does not fit this run: env/x: saved float32\[3\], "
                                         r"expected float32\[4\]"):
        sac.tree_from_arrays({"x": np.zeros(4, np.float32)}, arrays, "env/", "the test state")

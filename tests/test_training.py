"""Training: schedule, decay mask, loss weights, a tiny run that learns, checkpoint round trip and resume."""

import dataclasses
import json
import math
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wsts_jax.cli import parse_export_at
from wsts_jax.configs import DataConfig, ModelConfig, TrainConfig
from wsts_jax.data import OfflineDataset
from wsts_jax.errors import InputError
from wsts_jax.model.checkpoint import load_model, load_params, save_params
from wsts_jax.model.gpt import init_params
from wsts_jax.training import calibration
from wsts_jax.training.core import column_weights, decay_mask, learning_rate_schedule, schedule_steps, token_loss
from wsts_jax.training.loop import _export_step, _trim_metrics, train

TINY_MODEL = ModelConfig(n_layer=1, n_head=2, n_embd=32, dropout=0.0)
TINY_DATA = DataConfig(n_bins=10, seq_transitions=3, holdout_fraction=0.2)


def learnable_dataset(n_episodes=12, length=40, seed=0) -> OfflineDataset:
    """A deterministic 2-D system: x' = 0.9 x + 0.1 a, a = -x (a fixed policy), reward = -|x|."""
    rng = np.random.default_rng(seed)
    obs, act, rew, term, tout = [], [], [], [], []
    for _ in range(n_episodes):
        x = rng.uniform(-1, 1, size=2)
        for t in range(length):
            a = -x[:1]
            obs.append(x.copy())
            act.append(a)
            rew.append(-np.abs(x).sum())
            term.append(False)
            tout.append(t == length - 1)
            x = 0.9 * x + 0.1 * a
    return OfflineDataset.from_arrays(np.array(obs), np.array(act), np.array(rew), np.array(term), np.array(tout),
                                      source="memory", env_name="learnable")


def test_schedule_warmup_and_cosine_floor():
    cfg = TrainConfig(batch_size=10, learning_rate=1.0, warmup_epochs=1, final_epochs=3, n_epochs=5)
    warmup, final, total = schedule_steps(cfg, n_windows=100)  # 10 steps per epoch
    assert (warmup, final, total) == (10, 30, 50)
    steps = [0, 5, 10, 20, 30, 45, 50, 60, 70]
    # TT's trainer (trajectory/utils/training.py), written out: progress is not clipped past final_tokens
    tt = [s / 10 if s < 10 else max(0.1, 0.5 * (1 + math.cos(math.pi * (s - 10) / 20))) for s in steps]
    np.testing.assert_allclose(tt[:5], [0, 0.5, 1.0, 0.5, 0.1], atol=1e-6)
    assert tt[6] == 1.0 and tt[8] == 0.1  # back to the peak at 2 final - warm-up, the floor again at 70
    lr = learning_rate_schedule(cfg, 100)
    np.testing.assert_allclose([lr(s) for s in steps], tt, atol=1e-6)
    hold = learning_rate_schedule(dataclasses.replace(cfg, lr_after_final="hold"), 100)
    np.testing.assert_allclose([hold(s) for s in steps], tt[:5] + [0.1] * 4, atol=1e-6)
    with pytest.raises(ValueError, match=r"TrainConfig.lr_after_final = 'flat': expected one of \('cycle', 'hold'\)"):
        TrainConfig(lr_after_final="flat")


def test_decay_mask_only_matmul_weights():
    cfg = ModelConfig(obs_dim=2, act_dim=1, n_bins=5, seq_transitions=2, n_layer=1, n_head=1, n_embd=8)
    mask = decay_mask(init_params(cfg, jax.random.PRNGKey(0)))
    flat = {"/".join(str(getattr(k, "key", k)) for k in path): v
            for path, v in jax.tree_util.tree_flatten_with_path(mask)[0]}
    assert flat["head"] and flat["block_0/query/kernel"] and flat["block_0/fc/kernel"]
    assert not flat["pos_emb"] and not flat["tok_emb/embedding"] and not flat["block_0/query/bias"]
    assert not flat["block_0/ln1/scale"] and not flat["ln_f/bias"]


def test_loss_weights_by_target_column():
    cfg = ModelConfig(obs_dim=2, act_dim=1, n_bins=3)
    w = column_weights(cfg, TrainConfig())
    np.testing.assert_allclose(w, [1, 1, 5, 1, 1])
    # Uniform logits: CE = log K everywhere, so the loss is log K times the mean weight of target columns.
    # 9 targets at positions 0..8 hold columns 1,2,3,4,0,1,2,3,4 -> weights 1,5,1,1,1,1,5,1,1 (mean 17/9).
    loss = token_loss(jnp.zeros((1, 9, 4)), jnp.zeros((1, 9), jnp.int32), w)
    np.testing.assert_allclose(loss, np.log(4) * 17 / 9, rtol=1e-6)
    # A different cross-entropy at every position, so that weighting by the input's column (off by one) or by
    # the position's own index gives another loss: the target class's logit is p at position p.
    logits = jnp.zeros((1, 9, 4)).at[0, :, 0].set(jnp.arange(9.0))
    ce = np.log(np.exp(np.arange(9.0)) + 3) - np.arange(9.0)
    target_columns = (np.arange(9) + 1) % 5
    expected = np.mean(ce * np.asarray(w)[target_columns])
    loss = token_loss(logits, jnp.zeros((1, 9), jnp.int32), w)
    np.testing.assert_allclose(loss, expected, rtol=1e-5)
    for wrong in (np.arange(9) % 5, (np.arange(9) + 2) % 5):  # the input's column, two ahead
        assert abs(float(loss) - np.mean(ce * np.asarray(w)[wrong])) > 1e-3


def test_temperature_scaling_recovers_a_known_temperature():
    key1, key2 = jax.random.split(jax.random.PRNGKey(0))
    true_logits = jax.random.normal(key1, (4000, 6)) * 2.0
    targets = jax.random.categorical(key2, true_logits)
    overconfident = true_logits * 3.0  # a model whose logits are 3x too sharp: tau* = 3
    tau = calibration.fit_temperature(overconfident, targets)
    assert 2.6 < float(tau) < 3.4
    report = calibration.calibration_report(overconfident, targets)
    assert report["nll_after"] < report["nll_before"] and report["ece_after"] < report["ece_before"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("run"))
    cfg = TrainConfig(batch_size=32, learning_rate=3e-3, n_epochs=60, warmup_epochs=1, final_epochs=50,
                      steps_per_call=50, checkpoint_every=100, max_steps=300)
    model = train(learnable_dataset(), out, TINY_DATA, TINY_MODEL, cfg, progress=False, log=lambda *_: None)
    return out, model, cfg


def test_tiny_run_learns(trained):
    out, _, _ = trained
    with open(os.path.join(out, "metrics.jsonl")) as f:
        losses = [json.loads(line)["train/loss"] for line in f]
    # Uniform prediction costs log(11) * mean weight (~1.6 for T = 5) ~ 3.8; a deterministic system is learnable.
    assert losses[0] > 2.5
    assert losses[-1] < 0.5 * losses[0], losses
    calib = json.load(open(os.path.join(out, "calibration.json")))
    assert calib["nll_after"] <= calib["nll_before"] + 1e-6 and 0.05 < calib["temperature"] < 20


def test_checkpoint_round_trip(trained):
    out, model, _ = trained
    loaded = load_model(out)
    assert loaded.config == model.config and loaded.temperature == pytest.approx(model.temperature)
    np.testing.assert_array_equal(loaded.discretizer.edges, model.discretizer.edges)
    tokens = np.random.default_rng(0).integers(0, 11, size=(2, 14))
    np.testing.assert_allclose(loaded.logits(tokens), model.logits(tokens), atol=1e-6)
    with pytest.raises(ValueError, match="0..10"):
        loaded.logits(np.full((1, 3), 11))


def test_resume_continues_the_same_run(tmp_path, trained):
    """Stop at step 100, resume: the final parameters and the logged losses equal the uninterrupted run's."""
    out_full, model_full, cfg = trained
    out = str(tmp_path / "resumed")
    quiet = dict(progress=False, log=lambda *_: None)
    assert train(learnable_dataset(), out, TINY_DATA, TINY_MODEL, cfg, stop_after=100, **quiet) is None
    assert not os.path.exists(os.path.join(out, "model.json"))  # nothing exported from an unfinished run
    # a milestone of the same run (a training-length study): half the schedule, exported, then on to its end
    half = train(learnable_dataset(), out, TINY_DATA, TINY_MODEL, cfg, export_fraction=0.5, **quiet)
    assert half.metadata["steps"] == 150
    assert half.metadata["stopped_early"] == {"step": 150, "planned_steps": 300, "export_at": 150}
    assert load_model(out).metadata["steps"] == 150
    resumed = train(learnable_dataset(), out, TINY_DATA, TINY_MODEL, cfg, **quiet)
    assert resumed.metadata["steps"] == 300 and resumed.metadata["stopped_early"] is None
    for a, b in zip(jax.tree_util.tree_leaves(resumed.params), jax.tree_util.tree_leaves(model_full.params),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    full = [json.loads(line) for line in open(os.path.join(out_full, "metrics.jsonl"))]
    again = [json.loads(line) for line in open(os.path.join(out, "metrics.jsonl"))]
    assert [e["step"] for e in again] == [e["step"] for e in full]
    np.testing.assert_allclose([e["train/loss"] for e in again], [e["train/loss"] for e in full], rtol=1e-5)


def test_export_step_is_rounded_to_whole_calls_and_bad_values_are_named():
    assert _export_step(300, 50, None, None) == 300
    assert _export_step(300, 50, 120, None) == 150 and _export_step(300, 50, 1000, None) == 300
    assert _export_step(300, 50, None, 0.1) == 50 and _export_step(300, 50, None, 1.0) == 300
    with pytest.raises(InputError, match="give one of them"):
        _export_step(300, 50, 100, 0.5)
    with pytest.raises(InputError, match=r"export_fraction=1.5: expected a fraction in \(0, 1\]"):
        _export_step(300, 50, None, 1.5)
    with pytest.raises(InputError, match="export_at=0: expected a step >= 1"):
        _export_step(300, 50, 0, None)
    assert parse_export_at("10%") == {"export_fraction": 0.1} and parse_export_at("18400") == {"export_at": 18400}
    assert parse_export_at(None) == {}
    for junk in ("0%", "150%", "ten", "-3", "0"):
        with pytest.raises(InputError, match=f"--export-at '{junk}': expected a step >= 1 or a percentage"):
            parse_export_at(junk)


def test_resume_with_other_settings_is_an_error(tmp_path, trained):
    _, _, cfg = trained
    out = str(tmp_path / "r")
    quiet = dict(progress=False, log=lambda *_: None)
    train(learnable_dataset(), out, TINY_DATA, TINY_MODEL, cfg, stop_after=50, **quiet)
    with pytest.raises(ValueError, match=r"the train config differs .*max_steps .* -> 7"):
        train(learnable_dataset(), out, TINY_DATA, TINY_MODEL, TrainConfig(max_steps=7), **quiet)
    # a run checkpointed before lr_after_final existed held the floor: it resumes as "hold" only
    path = os.path.join(out, "train.json")
    record = json.load(open(path))
    del record["train"]["lr_after_final"]
    with open(path, "w") as f:
        json.dump(record, f)
    with pytest.raises(ValueError, match=r"lr_after_final 'hold' -> 'cycle'"):
        train(learnable_dataset(), out, TINY_DATA, TINY_MODEL, cfg, **quiet)
    assert train(learnable_dataset(), out, TINY_DATA, TINY_MODEL, dataclasses.replace(cfg, lr_after_final="hold"),
                 **quiet) is not None
    other = learnable_dataset()
    other.rewards[0] += 1.0  # one reward changed: other data, same shapes and configs
    with pytest.raises(ValueError, match="trained on other data"):
        train(other, out, TINY_DATA, TINY_MODEL, cfg, **quiet)


def test_load_model_checks_the_parameters_against_model_json(tmp_path, trained):
    """A model.json that does not describe the saved weights is an error at load time naming the parameter."""
    out, _, _ = trained

    copy = str(tmp_path / "m")
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("train_state"))
    meta = json.load(open(os.path.join(copy, "model.json")))
    meta["model"]["n_embd"] = 16
    json.dump(meta, open(os.path.join(copy, "model.json"), "w"))
    shapes = r"m \(model.json \+ params/\): parameter .* has shape \[128\].*expects \[64\]"  # the MLP's 4 x n_embd
    with pytest.raises(InputError, match=shapes):
        load_model(copy)
    meta["model"].update(n_embd=32, n_layer=2)
    json.dump(meta, open(os.path.join(copy, "model.json"), "w"))
    with pytest.raises(InputError, match=r"missing \[\"\['block_1'\]"):
        load_model(copy)


def test_params_resave_cut_between_renames_keeps_a_checkpoint(tmp_path, trained, monkeypatch):
    """save_params over an existing checkpoint: a kill after the old one is moved aside and before the new one
    is renamed in leaves the old one, which load_params still finds."""
    _, model, _ = trained
    target = str(tmp_path / "params")
    save_params(target, model.params)
    real_replace = os.replace

    def cut(src, dst):
        if src.endswith(".tmp"):
            raise KeyboardInterrupt("killed")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", cut)
    with pytest.raises(KeyboardInterrupt):
        save_params(target, jax.tree_util.tree_map(lambda x: x + 1, model.params))
    monkeypatch.setattr(os, "replace", real_replace)
    assert not os.path.exists(target) and os.path.isdir(target + ".old")
    for a, b in zip(jax.tree_util.tree_leaves(load_params(target)), jax.tree_util.tree_leaves(model.params),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    save_params(target, model.params)  # the next save completes and clears the leftovers
    assert sorted(os.listdir(tmp_path)) == ["params"]


def test_params_resave_flushes_the_renames_before_deleting_the_old_checkpoint(tmp_path, trained, monkeypatch,
                                                                             fsync_log):
    _, model, _ = trained
    target = str(tmp_path / "params")
    save_params(target, model.params)
    events, real_replace, real_rmtree = fsync_log, os.replace, shutil.rmtree
    monkeypatch.setattr(os, "replace", lambda src, dst: events.append(("replace", dst)) or real_replace(src, dst))
    monkeypatch.setattr(shutil, "rmtree", lambda path, **kw: events.append(("rmtree", path)) or real_rmtree(path, **kw))
    save_params(target, model.params)
    tail = events[[kind for kind, _ in events].index("replace"):]
    assert tail == [("replace", target + ".old"), ("replace", target), ("fsync", os.path.realpath(tmp_path)),
                    ("rmtree", target + ".old")]


def test_resume_drops_a_metrics_line_cut_by_a_kill(tmp_path):
    path = str(tmp_path / "metrics.jsonl")
    with open(path, "w") as f:
        f.write('{"step": 50, "train/loss": 1.0}\n{"step": 100, "train/loss": 0.9}\n{"step": 150, "train/lo')
    with pytest.warns(UserWarning, match=r"metrics.jsonl: dropped unreadable line\(s\) \[3\]"):
        _trim_metrics(path, 100)
    assert [json.loads(line)["step"] for line in open(path)] == [50, 100]

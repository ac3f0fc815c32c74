"""The host training loop (the one impure training module): data preparation, compiled chunks of steps,
progress, JSON-lines metrics, orbax checkpoints with resume, calibration and the model export.

Output directory::

    model.json, discretizer.*, params/    the trained model (see wsts_jax.model.checkpoint)
    train.json                            data / model / train configs and the dataset path
    train_state/                          orbax CheckpointManager of TrainState (resume)
    metrics.jsonl                         one JSON object per compiled chunk
    calibration.json                      held-out NLL / ECE before and after temperature scaling
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from wsts_jax.configs import DataConfig, ModelConfig, TrainConfig, json_changes, to_dict
from wsts_jax.data import (
    Discretizer,
    OfflineDataset,
    episodes_from_config,
    fit,
    gather_windows,
    load_dataset,
    make_token_store,
    split_holdout,
)
from wsts_jax.errors import InputError
from wsts_jax.io import write_json_atomic, write_text_atomic
from wsts_jax.model.checkpoint import TrainedModel, round_params
from wsts_jax.model.gpt import GPT, init_params
from wsts_jax.sharding import batch_mesh, replicate
from wsts_jax.training import calibration
from wsts_jax.training.core import (
    TrainState,
    column_weights,
    eval_loss,
    init_train_state,
    learning_rate_schedule,
    make_optimizer,
    schedule_steps,
    train_steps,
)

TRAIN_JSON = "train.json"
STATE_DIR = "train_state"
METRICS = "metrics.jsonl"


def _manager(out_dir: str):
    import orbax.checkpoint as ocp

    return ocp.CheckpointManager(os.path.abspath(os.path.join(out_dir, STATE_DIR)),
                                 options=ocp.CheckpointManagerOptions(max_to_keep=2))


def _restore(manager, template: TrainState) -> TrainState:
    import orbax.checkpoint as ocp

    return manager.restore(manager.latest_step(), args=ocp.args.StandardRestore(template))


def _check_same_run(out_dir: str, record: dict) -> None:
    """A resumed run must use the same configs and the same data as the one that wrote the checkpoint."""
    path = os.path.join(out_dir, TRAIN_JSON)
    if not os.path.exists(path):
        return
    with open(path) as f:
        old = json.load(f)
    if old.get("dataset_digest", record["dataset_digest"]) != record["dataset_digest"]:
        raise InputError(f"{path}: the checkpointed run trained on other data ({old.get('dataset')}, digest "
                         f"{old.get('dataset_digest')}) than {record['dataset']} (digest {record['dataset_digest']}); "
                         "use a new --out directory or the same dataset")
    # runs checkpointed before lr_after_final existed held the floor past final_epochs
    old = {**old, "train": {"lr_after_final": "hold", **(old.get("train") or {})}}
    for key in ("data", "model", "train"):
        changed = json_changes(old.get(key) or {}, record[key])
        if changed:
            listed = ", ".join(f"{k} {a!r} -> {b!r}" for k, a, b in changed)
            raise InputError(f"{path}: the {key} config differs from the checkpointed run's ({listed}); use a new "
                             "--out directory or the same settings")


def _trim_metrics(path: str, step: int) -> None:
    """After a resume, drop logged chunks past the restored step (they will be recomputed), and any line that is
    not a JSON object (a kill can cut the line being appended), with a warning naming the file and lines."""
    if not os.path.exists(path):
        return
    kept, bad = [], []
    with open(path) as f:
        for number, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                entry = None
            if not isinstance(entry, dict):
                bad.append(number)
            elif entry.get("step", 0) <= step:
                kept.append(line if line.endswith("\n") else line + "\n")
    if bad:
        warnings.warn(f"{path}: dropped unreadable line(s) {bad} (cut by a kill?)", stacklevel=2)
    write_text_atomic(path, "".join(kept))


def prepare(dataset: OfflineDataset, data_cfg: DataConfig):
    """Episodes -> (discretizer fitted on all rows, train episodes, held-out episodes)."""
    episodes = episodes_from_config(dataset, data_cfg)
    discretizer = fit(episodes.rows, data_cfg.n_bins, data_cfg.discretizer)
    train_eps, holdout_eps = split_holdout(episodes, data_cfg.holdout_fraction, data_cfg.seed)
    return discretizer, train_eps, holdout_eps


def holdout_windows(holdout_eps, discretizer: Discretizer, seq_transitions: int, max_windows: int,
                    max_path_length: int | None = None):
    """Up to ``max_windows`` evenly spaced held-out windows: (inputs, targets, loss mask) ``[n, L - 1]``."""
    store = make_token_store(holdout_eps, discretizer, seq_transitions, max_path_length=max_path_length)
    ids = np.unique(np.linspace(0, store.n_windows - 1, min(max_windows, store.n_windows)).astype(np.int32))
    return gather_windows(store, jnp.asarray(ids))


def train(dataset: str | OfflineDataset, out_dir: str, data_cfg: DataConfig = DataConfig(),
          model_cfg: ModelConfig | None = None, train_cfg: TrainConfig = TrainConfig(), progress: bool = True,
          calibration_windows: int = 512, log=print, stop_after: int | None = None,
          time_budget_s: float | None = None, n_devices: int | None = 1,
          params_dtype: str | None = None, export_at: int | None = None,
          export_fraction: float | None = None) -> TrainedModel | None:
    """Train TT's GPT on an offline dataset, resumably. Returns the calibrated :class:`TrainedModel`.

    ``stop_after``: checkpoint and return ``None`` once this many steps are done (a time-boxed or interrupted
    run; calling ``train`` again with the same arguments resumes and continues the same schedule).
    ``time_budget_s``: end training early once this much wall time has passed in this call, then calibrate and
    export the model as usual; ``metadata["stopped_early"]`` records the step reached of the planned total.
    ``export_at`` / ``export_fraction`` (one or neither): end training at this step, or at this fraction of the
    schedule's steps (rounded up to whole compiled calls), then calibrate and export as a time budget does; the
    schedule is the full run's, so calling again without them goes on to its end (a training-length study's
    milestones, each one a model of the same run).
    ``n_devices``: data parallelism over this many devices (None: all visible); the batch must divide evenly.
    ``params_dtype``: export the parameters rounded to this dtype (e.g. ``"bfloat16"``, half the bytes): the
    calibration (temperature, held-out NLL) is of the rounded model, and ``calibration.json`` also records the
    float32 model's NLL (``nll_after_float32``), the rounding's cost.
    """
    from tqdm.auto import tqdm

    if isinstance(dataset, str):
        dataset_path = dataset
        dataset = load_dataset(dataset)
    else:
        dataset_path = dataset.path
    base = model_cfg or ModelConfig()
    model_cfg = dataclasses.replace(base, obs_dim=dataset.obs_dim, act_dim=dataset.act_dim, n_bins=data_cfg.n_bins,
                                    seq_transitions=data_cfg.seq_transitions)
    discretizer, train_eps, holdout_eps = prepare(dataset, data_cfg)
    store = make_token_store(train_eps, discretizer, data_cfg.seq_transitions,
                             max_path_length=data_cfg.max_path_length)
    warmup, final, total = schedule_steps(train_cfg, store.n_windows)
    chunk = max(1, min(train_cfg.steps_per_call, total))
    total = -(-total // chunk) * chunk  # whole compiled chunks
    export_step = _export_step(total, chunk, export_at, export_fraction)
    mesh = batch_mesh(n_devices)  # device count and batch split checked before anything is written
    if train_cfg.batch_size % mesh.devices.size:
        raise InputError(f"batch size {train_cfg.batch_size} does not split over {mesh.devices.size} devices")
    record = {"data": to_dict(data_cfg), "model": to_dict(model_cfg), "train": to_dict(train_cfg),
              "dataset": dataset_path, "env_name": dataset.env_name,
              "dataset_digest": dataset.content_digest(),
              "n_windows": int(store.n_windows),
              "schedule": {"warmup_steps": warmup, "decay_end_steps": final, "total_steps": total}}
    record = json.loads(json.dumps(record))  # the JSON view (tuples -> lists), as it is stored
    os.makedirs(out_dir, exist_ok=True)
    _check_same_run(out_dir, record)
    write_json_atomic(os.path.join(out_dir, TRAIN_JSON), record)
    log(f"[train] {dataset.summary() if hasattr(dataset, 'summary') else dataset_path}")
    log(f"[train] {store.n_windows} windows, T={model_cfg.transition_dim}, {total} steps of batch "
        f"{train_cfg.batch_size} ({chunk} per compiled call); held-out episodes: {holdout_eps.n_episodes}")

    model = GPT(model_cfg)
    tx = make_optimizer(train_cfg, store.n_windows)
    weights = column_weights(model_cfg, train_cfg)
    key_init, key_train = jax.random.split(jax.random.PRNGKey(train_cfg.seed))
    state = init_train_state(init_params(model_cfg, key_init), tx, key_train)
    manager = _manager(out_dir)
    metrics_path = os.path.join(out_dir, METRICS)
    if manager.latest_step() is not None:
        state = _restore(manager, state)
        log(f"[train] resumed from step {int(state.step)}")
        _trim_metrics(metrics_path, int(state.step))

    batch_sharding = None
    if mesh.devices.size > 1:
        batch_sharding = NamedSharding(mesh, PartitionSpec("batch"))
        state, store = replicate(state, mesh), replicate(store, mesh)
        log(f"[train] data parallel over {mesh.devices.size} devices")
    step_fn = jax.jit(functools.partial(train_steps, model=model, tx=tx, weights=weights,
                                        batch_size=train_cfg.batch_size, n_steps=chunk,
                                        batch_sharding=batch_sharding), donate_argnums=(0,))
    lr = learning_rate_schedule(train_cfg, store.n_windows)
    tokens_per_step = train_cfg.batch_size * (model_cfg.block_size)
    bar = tqdm(total=total, initial=int(state.step), disable=not progress, desc="train", unit="step")
    last_saved = int(state.step)
    started = time.perf_counter()
    stopped_early = None
    while int(state.step) < total:
        if int(state.step) >= export_step:
            stopped_early = {"step": int(state.step), "planned_steps": total, "export_at": export_step}
            log(f"[train] export step {export_step} reached at step {int(state.step)} of {total}")
            break
        if time_budget_s is not None and time.perf_counter() - started > time_budget_s:
            stopped_early = {"step": int(state.step), "planned_steps": total, "time_budget_s": time_budget_s}
            log(f"[train] time budget reached at step {int(state.step)} of {total}")
            break
        t0 = time.perf_counter()
        state, metrics = step_fn(state, store)
        loss = float(metrics["train/loss"])  # blocks
        seconds = time.perf_counter() - t0
        step = int(state.step)
        entry = {"step": step, "train/loss": loss, "train/grad_norm": float(metrics["train/grad_norm"]),
                 "train/lr": float(lr(step)), "train/tokens_per_s": tokens_per_step * chunk / seconds,
                 "train/seconds": seconds}
        with open(metrics_path, "a") as f:
            f.write(json.dumps(entry) + "\n")
        bar.set_postfix(loss=f"{loss:.3f}", tok_s=f"{entry['train/tokens_per_s']:.3g}")
        bar.update(chunk)
        if step - last_saved >= train_cfg.checkpoint_every or step >= total:
            manager.save(step, args=_standard_save(state))
            manager.wait_until_finished()
            last_saved = step
        if stop_after is not None and step >= stop_after and step < total:
            if last_saved != step:
                manager.save(step, args=_standard_save(state))
                manager.wait_until_finished()
            bar.close()
            log(f"[train] stopped at step {step} of {total}; rerun to resume")
            return None
    bar.close()
    if manager.latest_step() != int(state.step):
        manager.save(int(state.step), args=_standard_save(state))
        manager.wait_until_finished()

    report = {"temperature": 1.0}
    params = round_params(jax.device_get(state.params), params_dtype)
    if holdout_eps.n_episodes > 0:
        inputs, targets, mask = holdout_windows(holdout_eps, discretizer, data_cfg.seq_transitions,
                                                calibration_windows, data_cfg.max_path_length)
        forward = jax.jit(lambda p, x: model.apply({"params": p}, x))
        # calibrate on real tokens only: the stop padding after an episode's end is trivially predictable
        flat_targets = targets.reshape(-1)
        real = np.asarray((flat_targets != model_cfg.n_bins) & mask.reshape(-1))

        def report_of(p):
            logits = forward(p, inputs)
            return calibration.calibration_report(logits.reshape(-1, logits.shape[-1])[real], flat_targets[real])

        report = report_of(params)
        report["holdout/loss"] = float(eval_loss(params, model, inputs, targets, mask, weights))
        if params_dtype is not None:
            report["params_dtype"] = params_dtype
            report["nll_after_float32"] = report_of(state.params)["nll_after"]
        write_json_atomic(os.path.join(out_dir, "calibration.json"), report)
        log(f"[train] calibration: temperature {report['temperature']:.3f}, NLL {report['nll_before']:.4f} -> "
            f"{report['nll_after']:.4f}, ECE {report['ece_before']:.4f} -> {report['ece_after']:.4f}")
    trained = TrainedModel(config=model_cfg, params=params, discretizer=discretizer,
                           temperature=report["temperature"],
                           metadata={"dataset": dataset_path, "env_name": dataset.env_name, "steps": int(state.step),
                                     "value_discount": data_cfg.discount,
                                     "calibration": report, "stopped_early": stopped_early,
                                     "reference_returns": _reference_returns(dataset)})
    trained.save(out_dir, params_dtype=params_dtype)
    return trained


def _export_step(total: int, chunk: int, export_at: int | None, export_fraction: float | None) -> int:
    """The step at which ``train`` stops and exports: ``export_at`` or ``export_fraction`` of ``total``, rounded up
    to whole ``chunk``s and capped at ``total`` (``total`` itself when neither is given)."""
    if export_at is not None and export_fraction is not None:
        raise InputError(f"export_at={export_at} and export_fraction={export_fraction}: give one of them")
    if export_at is not None:
        if isinstance(export_at, bool) or not isinstance(export_at, int | np.integer) or export_at < 1:
            raise InputError(f"export_at={export_at!r}: expected a step >= 1")
        target = int(export_at)
    elif export_fraction is not None:
        if not 0 < export_fraction <= 1:
            raise InputError(f"export_fraction={export_fraction!r}: expected a fraction in (0, 1]")
        target = math.ceil(export_fraction * total)
    else:
        return total
    return min(total, -(-target // chunk) * chunk)


def _reference_returns(dataset: OfflineDataset) -> list[float] | None:
    """(random, expert) returns recorded in a generated dataset's attributes, for normalized scores."""
    attrs = dataset.metadata.get("attrs", dataset.metadata)
    for lo, hi in (("random_return", "expert_return"), ("ref_random_return", "ref_expert_return")):
        if lo in attrs and hi in attrs:
            return [float(attrs[lo]), float(attrs[hi])]
    return None


def _standard_save(state: TrainState) -> Any:
    import orbax.checkpoint as ocp

    return ocp.args.StandardSave(state)

"""The host side of an MPC evaluation (impure: files, progress): chunks of the compiled rollout, partial
results written atomically after every chunk, and exact resume after a kill.

Files for ``--out results/hopper-medium.wsts.json``:

* the result JSON (``wsts_jax.evaluation.report`` format), rewritten after every chunk, ``"complete": false``
  until the episodes end; a delta sweep writes one file per delta (``<stem>.delta-<d>.json``);
* ``<out>.state/``: the whole batched rollout carry (environment, context, keys, returns) after the last
  finished chunk, an orbax checkpoint written atomically (:mod:`wsts_jax.evaluation.resume`). A rerun with the
  same settings restores it and goes on from there, so no seed is repeated or lost; it is removed when the
  evaluation completes.

A complete result is never replaced by a run of other settings unless asked (``force``).

The parts: what a run is (:func:`run_settings`, :func:`fingerprint`, :class:`Run`), the result schema
(:func:`result_identity`, :func:`seed_record`, :func:`result_records`), the compiled batch (:func:`batch_of`),
the resume state (:mod:`~wsts_jax.evaluation.resume`, :func:`check_resumable`), and :func:`evaluate`, which runs
them chunk by chunk.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import time
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wsts_jax.configs import PLANNER_COMPUTE_FIELDS, EvalConfig, ModelConfig, PlannerConfig, json_changes, to_dict
from wsts_jax.data.discretizer import Discretizer
from wsts_jax.envs import make_env
from wsts_jax.envs.registry import check_dataset_matches_env
from wsts_jax.errors import InputError
from wsts_jax.evaluation import resume
from wsts_jax.evaluation.rollout import init_carry, make_rollout
from wsts_jax.evaluation.stats import normalized_score
from wsts_jax.io import content_digest, write_json_atomic
from wsts_jax.model.checkpoint import TrainedModel
from wsts_jax.planning.planners import make_gpt_planner
from wsts_jax.program_cache import StoredProgram
from wsts_jax.sharding import batch_mesh, map_over_batch, padded_size, replicate, shard_batch
from wsts_jax.types import TokenLayout

# ---- result files on disk ---------------------------------------------------------------------------------


def result_paths(out: str, deltas: list[float] | None) -> list[str]:
    """``[out]``, or for a sweep of several deltas one file per delta, ``<stem>.delta-<d>.json``: ``d`` as ``%g``
    where that reads back as the same number, else in full (``repr``), so two deltas never share a file."""
    if not deltas or len(deltas) == 1:
        return [out]
    stem = out[:-5] if out.endswith(".json") else out
    paths = [f"{stem}.delta-{d:g}.json" if float(f"{d:g}") == d else f"{stem}.delta-{d!r}.json" for d in deltas]
    if len(set(paths)) != len(paths):
        raise InputError(f"deltas {deltas}: each delta of a sweep must be given once")
    return paths


def _finished_results(paths: list[str], expected: dict[str, Any]) -> list[dict] | None:
    """The contents of ``paths`` if every one is a complete result whose ``expected`` keys (settings fingerprint,
    model digest, and what is recorded outside the fingerprint: dataset name, reference returns) all match,
    else None."""
    found = []
    for path in paths:
        try:
            with open(path) as f:
                result = json.load(f)
        except (OSError, ValueError):
            return None
        if not (isinstance(result, dict) and result.get("complete") is True
                and all(result.get(key) == value for key, value in expected.items())):
            return None
        found.append(result)
    return found


def _changed_settings(result: Mapping, now: Mapping) -> list[str]:
    """How a stored result's recorded settings differ from ``now`` (the keys this run would record), as
    ``"eval_config.n_seeds: 4 -> 3"`` lines (the planner's kernel choices, which change no result, left out);
    the fingerprint itself where nothing recorded differs (it also covers what the files do not record, such as
    the model's config)."""
    changes = []
    recorded = {key: value for key, value in now.items() if key != "settings_fingerprint"}
    for key, value in recorded.items():
        for path, before, after in json_changes({key: result.get(key)}, {key: value}):
            if path.split(".")[-1] not in PLANNER_COMPUTE_FIELDS or not path.startswith("planner_config."):
                changes.append(f"{path}: {before!r} -> {after!r}")
    if not changes and result.get("settings_fingerprint") != now.get("settings_fingerprint"):
        changes.append(f"settings_fingerprint: {result.get('settings_fingerprint')!r} -> "
                       f"{now.get('settings_fingerprint')!r}")
    return changes


def check_not_replacing(paths: list[str], records: list[dict]) -> None:
    """An InputError if any of ``paths`` holds a complete result whose settings differ from ``records`` (what
    this run would write there, one per path): rerunning with other settings must not silently replace a
    finished evaluation. It names the file and the settings that differ."""
    for path, now in zip(paths, records, strict=True):
        try:
            with open(path, encoding="utf-8") as f:
                result = json.load(f)
        except (OSError, ValueError):
            continue  # nothing there, or nothing readable: nothing finished to lose
        if not (isinstance(result, dict) and result.get("complete") is True):
            continue
        changes = _changed_settings(result, now)
        if changes:
            shown = "; ".join(changes[:6]) + ("; ..." if len(changes) > 6 else "")
            raise InputError(f"{path} holds a complete result of other settings ({shown}); write to another "
                             "file (the CLI's --out), or replace it (force=True, the CLI's --force)")


def check_planner_discount(model: TrainedModel, planner_cfg: PlannerConfig) -> None:
    """The planner discounts predicted rewards and the predicted value with the discount the value column was
    trained with (as TT does); any other makes its returns and WSTS's variances mix two horizons. An InputError
    names both otherwise. Models that do not record their discount are not checked."""
    trained = model.value_discount
    if trained is not None and not np.isclose(trained, planner_cfg.discount, rtol=0, atol=1e-9):
        raise InputError(f"the model's value column was trained with discount {trained:g} (DataConfig.discount), "
                         f"but the planner discounts with {planner_cfg.discount:g} (PlannerConfig.discount): "
                         f"pass --plan-discount {trained:g}")


# ---- what a run is: its settings, their fingerprint, the identity of its result files ----------------------


@dataclasses.dataclass(frozen=True)
class Run:
    """What identifies one evaluation (one compiled batch of seeds x deltas) and its files.

    Attributes:
      settings: what the results depend on (:func:`run_settings`, JSON-able).
      fingerprint: 16 hex digits of the sha256 of ``settings``.
      model_digest: which model: its weights and its discretizer's edges (:func:`model_digest`).
      paths: the result files, one per delta (:func:`result_paths`).
      identities: per delta, the keys its result file starts with (:func:`result_identity`); a finished file's
        are compared with them.
    """

    settings: dict
    fingerprint: str
    model_digest: str
    paths: list[str]
    identities: list[dict]


def planner_settings(planner_cfg: PlannerConfig, model_dtype: str) -> tuple[dict, dict]:
    """(what a plan depends on, what a result file records) of a planner config.

    The first leaves out the planner's kernel choices (:data:`~wsts_jax.configs.PLANNER_COMPUTE_FIELDS`), so that a
    run resumes, and a finished one is found, whichever kernels plan it; and a dtype that only names the default
    (the model's compute dtype ``model_dtype``; the cache in the compute dtype). The second records those dtypes
    as None, so that ``wsts-jax report`` merges a run that named float32 with one that did not.
    """
    compute = planner_cfg.compute_dtype or model_dtype
    implied = {"compute_dtype": (None, model_dtype), "cache_dtype": (None, compute)}
    fields = to_dict(planner_cfg)
    defaults = {k for k, v in fields.items() if v in implied.get(k, ())}
    planned = {k: v for k, v in fields.items() if k not in PLANNER_COMPUTE_FIELDS and k not in defaults}
    return planned, {**fields, **dict.fromkeys(defaults)}


def run_settings(model: TrainedModel, planner_cfg: PlannerConfig, eval_cfg: EvalConfig, deltas: list[float]) -> dict:
    """What an evaluation's results depend on: the planner (:func:`planner_settings`), the evaluation, the deltas,
    the model's config and temperature. ``episode_keys`` names how an episode's keys are derived (from its seed
    alone, ``jax.random.PRNGKey(seed)``, so a seed names the same episode whichever run it is in)."""
    planned, _ = planner_settings(planner_cfg, model.config.dtype)
    return {"planner": planned, "eval": to_dict(eval_cfg), "deltas": deltas, "model": to_dict(model.config),
            "temperature": model.temperature, "episode_keys": "PRNGKey(seed)"}


def fingerprint(settings: Mapping) -> str:
    """16 hex digits of the sha256 of ``settings`` as sorted JSON."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def model_digest(model: TrainedModel) -> str:
    """Which model (report, resume): a digest of its weights and its discretizer's edges."""
    return content_digest([*jax.tree_util.tree_leaves(model.params), np.asarray(model.discretizer.edges)])


def result_identity(model: TrainedModel, planner_cfg: PlannerConfig, eval_cfg: EvalConfig, dataset: str,
                    delta: float, ref_returns: tuple[float, float], digest: str, fingerprint_: str) -> dict:
    """The keys that identify one result file's evaluation, written first into it (result schema:
    ``wsts_jax.evaluation.report``)."""
    _, recorded = planner_settings(planner_cfg, model.config.dtype)
    return {"dataset": dataset, "env": eval_cfg.env, "physics": eval_cfg.physics, "planner": planner_cfg.method,
            "delta": delta if planner_cfg.method == "wsts" else None, "reference_returns": list(ref_returns),
            "planner_config": recorded, "eval_config": to_dict(eval_cfg), "temperature": model.temperature,
            "model_digest": digest, "settings_fingerprint": fingerprint_}


def describe_run(model: TrainedModel, planner_cfg: PlannerConfig, eval_cfg: EvalConfig, out: str, dataset: str,
                 deltas: list[float], ref_returns: tuple[float, float]) -> Run:
    """The :class:`Run` of these settings, writing to ``out``."""
    settings = run_settings(model, planner_cfg, eval_cfg, deltas)
    fp, digest = fingerprint(settings), model_digest(model)
    identities = [result_identity(model, planner_cfg, eval_cfg, dataset, delta, ref_returns, digest, fp)
                  for delta in deltas]
    return Run(settings=settings, fingerprint=fp, model_digest=digest,
               paths=result_paths(out, deltas if len(deltas) > 1 else None), identities=identities)


# ---- the result schema -------------------------------------------------------------------------------------


def seed_record(host: Any, i: int, seed: int, score: float) -> dict:
    """Episode ``i`` of a host copy of the batched carry (seed ``seed``, normalized score ``score``) as a result
    file's ``seeds`` entry: return, score, length, done flags and the planner's per-step means."""
    steps = max(int(host.length[i]), 1)
    return {"seed": int(seed), "return": float(host.episode_return[i]), "score": float(score),
            "length": int(host.length[i]), "terminated": bool(host.env.terminated[i]), "done": bool(host.env.done[i]),
            "plan/mean_predicted_return": float(host.plan_return[i]) / steps,
            "plan/mean_distinct_beams": float(np.mean(host.plan_distinct[i])) / steps,
            "plan/mean_distinct_beams_by_step": [round(float(x) / steps, 4) for x in host.plan_distinct[i]]}


def result_records(run: Run, carry: Any, seeds: np.ndarray, n_seeds: int, ref_returns: tuple[float, float],
                   progress: Mapping) -> list[dict]:
    """The result files' contents, one per delta: the run's identity, every seed's record (the batch holds
    ``n_seeds`` episodes per delta, deltas one after another) and ``progress`` (``complete``, ``steps_done``,
    ``timing``, ``n_devices``), plus the device."""
    host = jax.device_get(carry)
    scores = normalized_score(np.asarray(host.episode_return, np.float64), *ref_returns)
    records = []
    for j, identity in enumerate(run.identities):
        rows = [seed_record(host, i, seeds[i], scores[i]) for i in range(j * n_seeds, (j + 1) * n_seeds)]
        records.append({**identity, "seeds": rows, "device": jax.devices()[0].device_kind,
                        "complete": progress["complete"], "steps_done": progress["steps_done"],
                        "timing": dict(progress["timing"]), "n_devices": progress["n_devices"]})
    return records


def check_inputs(model: TrainedModel, planner_cfg: PlannerConfig, eval_cfg: EvalConfig, deltas: list[float] | None,
                 ref_returns: tuple[float, float] | None) -> tuple[list[float], tuple[float, float]]:
    """The checks made before anything is compiled (the model fits the env, the planner's discount is the value
    column's, the planner's own checks), and the deltas (EM-BS: one) and reference returns (default: D4RL's for the
    env) the run uses."""
    from wsts_jax.envs.registry import D4RL_REF

    env = make_env(eval_cfg.env, eval_cfg.physics, max_steps=eval_cfg.max_steps)
    edges = np.asarray(model.discretizer.edges)[model.layout.act_slice]  # [act_dim, N + 1]
    check_dataset_matches_env(model.config.obs_dim, model.config.act_dim, (edges[:, 0], edges[:, -1]), env)
    check_planner_discount(model, planner_cfg)
    if ref_returns is None:
        if eval_cfg.env not in D4RL_REF:
            raise InputError(f"no reference returns for env {eval_cfg.env!r}: pass ref_returns=(random, expert) "
                             f"(the CLI's --ref-returns=RANDOM,EXPERT)")
        ref_returns = D4RL_REF[eval_cfg.env]
    deltas = [float(planner_cfg.delta)] if not deltas else [float(d) for d in deltas]
    deltas = deltas[:1] if planner_cfg.method == "embs" else deltas
    make_gpt_planner(planner_cfg, model.config, jnp.asarray(model.discretizer.centers), model.temperature,
                     delta=deltas[0])  # the planner's own checks (window vs block size, ...)
    return deltas, tuple(ref_returns)


# ---- the compiled batch ------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=4)
def _compiled(env_key: tuple, layout: TokenLayout, discretizer_shape: tuple, discretizer_kind: str,
              planner_cfg: PlannerConfig, model_config: ModelConfig, chunk_steps: int, mesh):
    """(``init(keys [N], deltas [N]) -> carry [N]``, ``run_chunk((params, discretizer, temperature), carry) ->
    carry``), jitted, for an env ``(name, physics, max_steps)``, a discretizer's edges' shape and kind, and the
    planner's settings: made once per process, so that evaluations of the same settings (a resumed or a repeated
    one) trace and compile once. The model's weights, its discretizer's edges and its temperature are arguments,
    not constants: one compiled program plans with every model of the same shapes (a stored or persistently cached
    one, in a later process too)."""
    env = make_env(env_key[0], env_key[1], max_steps=env_key[2])

    def chunk(shared, carry):
        params, discretizer, temperature = shared
        centers = discretizer.centers  # [T, N], computed in the program from the traced edges

        def make_plan(delta):
            return make_gpt_planner(planner_cfg, model_config, centers, temperature, delta=delta)

        return make_rollout(env, layout, discretizer, make_plan, planner_cfg.context_transitions,
                            chunk_steps)(params, carry)

    # jitted: run eagerly, MJX's reset dispatches op by op (on a 2-core CPU ~80 s of start-up, a compile per op)
    init = jax.jit(jax.vmap(lambda k, d: init_carry(env, layout, planner_cfg.context_transitions, k, d,
                                                    horizon=planner_cfg.horizon)))
    # each device runs the rollout on its own episodes, as compiled for one device (no collective, no gather)
    run_chunk = jax.jit(map_over_batch(chunk, mesh))
    if mesh.devices.size == 1:  # stored traced programs: a warm start neither traces nor compiles them
        key = repr((env_key, layout, discretizer_shape, discretizer_kind, planner_cfg, model_config, chunk_steps))
        init = StoredProgram("rollout_init", init, key)
        run_chunk = StoredProgram("rollout_chunk", run_chunk, key)
    return init, run_chunk


def batch_of(eval_cfg: EvalConfig, deltas: list[float], pad: int) -> tuple[np.ndarray, np.ndarray]:
    """(seeds ``[N]``, deltas ``[N]`` float32) of the batch: ``n_seeds`` seeds per delta, deltas one after
    another, then ``pad`` padding episodes (computed and dropped) of seeds past the last."""
    n_seeds = eval_cfg.n_seeds
    seeds = np.tile(np.arange(eval_cfg.seed, eval_cfg.seed + n_seeds), len(deltas))
    seeds = np.concatenate([seeds, eval_cfg.seed + n_seeds + np.arange(pad)])
    batch_deltas = np.concatenate([np.repeat(np.asarray(deltas, np.float32), n_seeds),
                                   np.full(pad, deltas[0], np.float32)])
    return seeds, batch_deltas


# ---- resume ------------------------------------------------------------------------------------------------


def check_resumable(meta: Mapping, run: Run, directory: str) -> None:
    """An InputError unless the state in ``directory`` (its ``meta``) was saved by an evaluation of ``run``'s
    settings and model."""
    if meta.get("fingerprint") != run.fingerprint:
        raise InputError(f"{directory}: saved by an evaluation with other settings; delete it or use the same "
                         f"settings (saved {meta.get('settings')}, now {run.settings})")
    if meta.get("model_digest") != run.model_digest:
        raise InputError(f"{directory}: saved by an evaluation of another model (digest {meta.get('model_digest')}, "
                         f"this one {run.model_digest}); delete it or evaluate that model")


# ---- the evaluation ----------------------------------------------------------------------------------------


def evaluate(model: TrainedModel, planner_cfg: PlannerConfig, eval_cfg: EvalConfig, out: str,
             dataset: str | None = None, deltas: list[float] | None = None,
             ref_returns: tuple[float, float] | None = None, progress: bool = True, log=print,
             stop_after_chunks: int | None = None, n_devices: int | None = None, force: bool = False,
             time_budget_s: float | None = None) -> list[dict]:
    """Evaluate a planner by MPC for ``eval_cfg.n_seeds`` seeds (times ``deltas``) in one compiled batch.

    Args:
      model: the trained (or imported) model.
      planner_cfg: planning hyper-parameters (``method`` picks EM-BS or WSTS).
      eval_cfg: environment, physics, seeds, episode length, chunking.
      out: result JSON path (see module docstring).
      dataset: dataset name recorded in the result (default: the model's metadata or the env name).
      deltas: WSTS risk aversions to sweep (vmapped with the seeds); default ``[planner_cfg.delta]``.
      ref_returns: (random, expert) returns for the normalized score; default D4RL's for the env.
      stop_after_chunks: stop (resumably) after this many chunks, for time-boxed runs and tests.
      time_budget_s: stop (resumably) after the chunk past which one more chunk (as long as the last) would end
        later than this many seconds after the call began (compile included): a time-boxed run (a GPU call of
        a few minutes) that a later call resumes. 0: stop after the first chunk.
      n_devices: spread the batch (seeds x deltas) over this many devices with ``jax.sharding`` (default: all
        visible devices). The batch is padded to a multiple of the device count; padded episodes are dropped.
        Results do not depend on the device count. Each device runs the rollout of its own episodes
        (``jax.shard_map``).
      force: recompute even if every result file is already complete for these settings and this model
        (otherwise such a run returns the files' contents without compiling anything), and replace a complete
        result of other settings (otherwise an InputError names the settings that differ:
        :func:`check_not_replacing`).

    Returns:
      One result dict per delta (the contents of the result files).
    """
    from tqdm.auto import tqdm

    started = time.perf_counter()
    deltas, ref_returns = check_inputs(model, planner_cfg, eval_cfg, deltas, ref_returns)
    run = describe_run(model, planner_cfg, eval_cfg, out, dataset or model.metadata.get("env_name") or eval_cfg.env,
                       deltas, ref_returns)
    state = resume.state_dir(out)
    if not force and not resume.has_state(state):
        finished = _finished_results(run.paths, {"settings_fingerprint": run.fingerprint,
                                                 "model_digest": run.model_digest,
                                                 "dataset": run.identities[0]["dataset"],
                                                 "reference_returns": list(ref_returns)})
        if finished is not None:
            log(f"[evaluate] {', '.join(run.paths)}: already complete for these settings and this model; "
                f"nothing to do (force=True, the CLI's --force, recomputes)")
            return finished
        check_not_replacing(run.paths, json.loads(json.dumps(run.identities)))  # the JSON view, as files hold it

    meta = resume.load_meta(state)
    if meta is not None:
        check_resumable(meta, run, state)  # before anything is compiled
    mesh = batch_mesh(n_devices)
    total = eval_cfg.n_seeds * len(deltas)
    seeds, batch_deltas = batch_of(eval_cfg, deltas, padded_size(total, mesh) - total)
    init, run_chunk = _compiled((eval_cfg.env, eval_cfg.physics, eval_cfg.max_steps), model.layout,
                                *_discretizer_key(model.discretizer),
                                _same_program(planner_cfg, model.config.dtype), model.config, eval_cfg.chunk_steps,
                                mesh)
    fresh = init(jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds)), jnp.asarray(batch_deltas))
    # A state holds the real episodes only ([total] rows), so a run resumes on another number of devices: the
    # padding episodes (whose results are dropped) start afresh.
    episodes = lambda tree: jax.tree_util.tree_map(lambda x: x[:total], tree)  # noqa: E731
    carry = shard_batch(fresh, mesh)
    shared = replicate(_model_inputs(model), mesh)
    steps_done, timing = 0, {"compile_s": 0.0, "run_s": 0.0, "run_steps": 0}
    if meta is not None:
        restored = resume.load_carry(state, episodes(fresh))
        carry = shard_batch(jax.tree_util.tree_map(lambda r, f: jnp.concatenate([r, f[total:]]), restored, fresh),
                            mesh)
        steps_done, timing = meta["steps_done"], meta["timing"]
        log(f"[evaluate] resumed at step {steps_done}")
    os.makedirs(os.path.dirname(os.path.abspath(out)) or ".", exist_ok=True)

    def records(complete: bool) -> list[dict]:
        return result_records(run, carry, seeds, eval_cfg.n_seeds, ref_returns,
                              {"complete": complete, "steps_done": steps_done, "timing": timing,
                               "n_devices": int(mesh.devices.size)})

    bar = tqdm(total=eval_cfg.max_steps, initial=steps_done, disable=not progress, desc="evaluate", unit="step")
    chunks = 0
    while steps_done < eval_cfg.max_steps and not bool(jnp.all(carry.env.done[:total])):
        t0 = time.perf_counter()
        carry = run_chunk(shared, carry)
        carry.episode_return.block_until_ready()
        seconds = time.perf_counter() - t0
        # the first chunk of a process (a resumed one too) includes the compile; recorded apart from the run time
        compiling = chunks == 0
        timing["compile_s" if compiling else "run_s"] += seconds
        if not compiling:
            timing["run_steps"] += eval_cfg.chunk_steps  # steps the scan computed
        steps_done = min(steps_done + eval_cfg.chunk_steps, eval_cfg.max_steps)  # the env stops at max_steps
        chunks += 1
        timing["env_steps_per_s"] = timing["run_steps"] * total / max(timing["run_s"], 1e-9)
        resume.save_state(state, episodes(carry), {"fingerprint": run.fingerprint, "settings": run.settings,
                                                   "model_digest": run.model_digest, "steps_done": steps_done,
                                                   "timing": timing}, step=steps_done)
        for path, result in zip(run.paths, records(False), strict=True):
            write_json_atomic(path, result)
        mean_return = float(jnp.mean(carry.episode_return[:total]))
        bar.set_postfix(mean_return=f"{mean_return:.1f}", alive=int(jnp.sum(~carry.env.done[:total])))
        bar.update(eval_cfg.chunk_steps)
        out_of_time = time_budget_s is not None and time.perf_counter() - started + seconds > time_budget_s
        if (stop_after_chunks is not None and chunks >= stop_after_chunks) or out_of_time:
            if steps_done >= eval_cfg.max_steps or bool(jnp.all(carry.env.done[:total])):
                break  # that chunk ended the episodes: finish, not stop
            bar.close()
            why = f"the time budget ({time_budget_s:g} s)" if out_of_time else f"{chunks} chunks"
            log(f"[evaluate] stopped after {why} at step {steps_done}; rerun to resume")
            return records(False)
    bar.close()
    final = records(True)
    for path, result in zip(run.paths, final, strict=True):
        write_json_atomic(path, result)
    resume.clear_state(state)
    return final


def _same_program(planner_cfg: PlannerConfig, model_dtype: str) -> PlannerConfig:
    """``planner_cfg`` with a dtype that only names its default (:func:`planner_settings`) set to None: it plans
    with the same program, so :func:`_compiled` finds it."""
    planned, _ = planner_settings(planner_cfg, model_dtype)
    implied = {k: None for k in ("compute_dtype", "cache_dtype") if k not in planned}
    return dataclasses.replace(planner_cfg, **implied)


def _discretizer_key(discretizer: Discretizer) -> tuple[tuple[int, ...], str]:
    """(shape of the edges, kind): what the compiled rollout fixes of a discretizer (:func:`_compiled`); its
    values are an argument (:func:`_model_inputs`)."""
    return tuple(np.shape(discretizer.edges)), discretizer.kind


def _model_inputs(model: TrainedModel) -> tuple:
    """``(params, discretizer, temperature)``: the model's part of the compiled rollout's arguments (the edges a
    float32 array, the temperature a float32 scalar)."""
    edges = jnp.asarray(np.asarray(model.discretizer.edges, np.float32))
    return (model.params, dataclasses.replace(model.discretizer, edges=edges),
            jnp.asarray(model.temperature, jnp.float32))

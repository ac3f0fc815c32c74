"""Where the campaign (issue 33: the paper's Table 1 on this project's own MJX data) stands, and what runs next.

The campaign's state is the files committed under ``benchmarks/results/campaign/``; each GPU call of
``benchmarks/campaign.sh`` returns files that go there, so any later session goes on from them::

    python -m benchmarks.campaign status     # per env: behaviour policies, datasets, models, planner results
    python -m benchmarks.campaign next       # the next device command
    python -m benchmarks.campaign pack RUN_DIR OUT.tar.gz   # (on the GPU machine) a SAC run folder to go on from

Behaviour policies train with the resumable SAC loop (``wsts_jax.behavior.sac``). Each call's run folder comes
back packed (:func:`pack_run`: the progress log, the checkpoints the levels may use, and a reduced state) and is
committed as ``runs/<env>_run.tar.gz``; the next call unpacks it when its machine holds no newer state of the
run (a warm machine keeps the full one in /tmp/runs between the calls of a session).

Stages, in order: behaviour policies (expert >= 80% of D4RL's expert return), the nine datasets, one TT per
dataset, then EM-BS and WSTS on every model.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import shutil
import tarfile
import tempfile
from dataclasses import dataclass, field

import numpy as np

from wsts_jax.envs.registry import D4RL_REF

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "campaign")
ENVS = ("hopper", "walker2d", "halfcheetah")
#: Where ``land`` ships a levels call's policy tree.
POLICY_ASSETS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "wsts_jax", "assets",
                             "policies")
#: The policies stage is done for an env when its expert reaches this fraction of D4RL's expert return.
EXPERT_FRACTION = 0.8
#: A policies call stops training at this fraction (``STOP_RETURN``): a margin over the target for the levels'
#: evaluation in ``gym`` physics over 128 episodes, where training evaluates in ``gym-fast`` over 64 (the two
#: agreed to 1 in 8,700 on halfcheetah's call 1).
STOP_FRACTION = 0.81


@dataclass
class PolicyProgress:
    """The best behaviour policy found so far for one env, over every committed training call."""

    env: str
    best_return: float = float("-inf")  # Brax's evaluation return of the best snapshot
    best_source: str = ""
    env_steps: int = 0  # the longest run's env steps
    calls: list[str] = field(default_factory=list)

    @property
    def target(self) -> float:
        return EXPERT_FRACTION * D4RL_REF[self.env][1]

    @property
    def done(self) -> bool:
        return self.best_return >= self.target


def _curve_from_results(path: str) -> dict[str, list[tuple[int, float]]]:
    """``policies_results.json`` (``gen_datasets`` results merged per env) -> env -> [(step, eval return)]."""
    with open(path, encoding="utf-8") as f:
        merged = json.load(f)
    out = {}
    for env, res in merged.items():
        snaps = res.get("envs", {}).get(env, {}).get("training", {}).get("snapshots", [])
        out[env] = [(int(s["step"]), float(s["eval_return"])) for s in snaps]
    return out


def _curve_from_run(path: str) -> tuple[str, list[tuple[int, float]]]:
    """``<env>_run.tar.gz`` (a ``--run-dir`` of gen_datasets) -> (env, [(step, eval return)]) from progress.jsonl."""
    with tarfile.open(path) as tar:
        member = next((m for m in tar.getmembers() if m.name.endswith("progress.jsonl")), None)
        env = os.path.basename(path).removesuffix("_run.tar.gz")
        if member is None:
            return env, []
        lines = tar.extractfile(member).read().decode().splitlines()
    curve = []
    for line in lines:
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if int(rec["step"]) > 0:  # step 0 is the untrained policy, of which no checkpoint is kept
            curve.append((int(rec["step"]), float(rec.get("eval/episode_reward", float("nan")))))
    return env, curve


def policy_curves(root: str = ROOT, usable_only: bool = True) -> list[tuple[str, str, list[tuple[int, float]]]]:
    """(env, file, [(env step, eval return)]) of every committed training call. ``usable_only``: a call killed
    before it wrote its policies (a curve but no snapshot to use) gives an empty curve."""
    curves: list[tuple[str, str, list[tuple[int, float]]]] = []
    for path in sorted(glob.glob(os.path.join(root, "policies_*", "policies_results.json"))):
        for env, curve in _curve_from_results(path).items():
            kept = os.path.exists(os.path.join(os.path.dirname(path), f"{env}_policies.tar.gz"))
            curves.append((env, path, curve if kept or not usable_only else []))
    runs = glob.glob(os.path.join(root, "policies_*", "*_run.tar.gz")) + glob.glob(os.path.join(root, RUNS, "*"))
    for path in sorted(p for p in runs if p.endswith("_run.tar.gz")):
        env, curve = _curve_from_run(path)
        curves.append((env, path, curve))
    return curves


def plot_curves(out: str, root: str = ROOT) -> str:
    """One panel per env: every committed call's evaluation return against env steps, and the target."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(ENVS), figsize=(5 * len(ENVS), 3.8))
    curves = policy_curves(root, usable_only=False)
    for ax, env in zip(axes, ENVS, strict=True):
        for name, path, curve in curves:
            if name == env and curve:
                steps, returns = zip(*curve, strict=True)
                ax.plot(np.asarray(steps) / 1e6, returns, marker=".", label=os.path.relpath(path, root))
        target = EXPERT_FRACTION * D4RL_REF[env][1]
        ax.axhline(target, color="k", ls="--", lw=1, label=f"target: {EXPERT_FRACTION:.0%} of D4RL's expert")
        ax.set_ylim(top=max(ax.get_ylim()[1], 1.1 * target))
        ax.set(title=env, xlabel="env steps (millions)", ylabel="evaluation return")
        ax.legend(fontsize=7, loc="best")
        ax.grid(alpha=0.3)
    fig.suptitle("Behaviour policies: SAC training curves of the committed calls "
                 "(the trainer's own evaluation: 64 episodes in the training physics)")
    fig.tight_layout()
    from wsts_jax.io import save_png_atomic

    save_png_atomic(fig, out, dpi=110)
    plt.close(fig)
    return out


def policy_progress(root: str = ROOT) -> dict[str, PolicyProgress]:
    """Each env's best committed behaviour policy (see :class:`PolicyProgress`)."""
    progress = {env: PolicyProgress(env) for env in ENVS}
    for env, path, curve in policy_curves(root):
        if env not in progress or not curve:
            continue
        rec = progress[env]
        rec.calls.append(os.path.relpath(path, root))
        rec.env_steps = max(rec.env_steps, max(s for s, _ in curve))
        step, ret = max(curve, key=lambda sr: sr[1])
        if ret > rec.best_return:
            rec.best_return, rec.best_source = ret, f"{os.path.relpath(path, root)} @ step {step}"
    return progress


#: The training curves of every committed policies call (``python -m benchmarks.campaign curves``).
CURVES_PNG = "policies_curves.png"

#: Folder (under the campaign's root) of the resumable SAC runs, one ``<env>_run.tar.gz`` each (:func:`pack_run`).
RUNS = "runs"

#: Per env, the settings of its policies calls (the levels follow in the same call when the target return stops
#: training with time left): the same each call, as a resumed run must keep its
#: hyperparameters (``num_timesteps`` is an upper bound; the 80% target usually ends the run first). One env a
#: call: without MPS the kernels of several processes do not overlap on a GPU. An evaluation (and a snapshot)
#: every ~30k env steps, so that the snapshots up to ``medium`` (medium-replay's policies) are more than one.
#: Rates measured with Brax's SAC on an H200, alone (2026-12-21): halfcheetah 128 envs x 64 updates ~3,400 env
#: steps/s; hopper and walker2d 256 x 128 ~1,850 once they stand (~450 in the first 100k steps).
POLICY_CALLS = {
    env: f'STAGE="policies levels" ENVS={env} MAX_T=3000000 {settings} '
         f"STOP_RETURN={STOP_FRACTION * D4RL_REF[env][1]:.0f}"
    for env, settings in (("halfcheetah", "NUM_EVALS=101 NUM_ENVS=128 UPDATES=64"),
                          ("hopper", "NUM_EVALS=91 NUM_ENVS=256 UPDATES=128"),
                          ("walker2d", "NUM_EVALS=91 NUM_ENVS=256 UPDATES=128"))
}

#: ``pack_run`` keeps the checkpoints a level may use: every one whose evaluation return is at most this fraction
#: of D4RL's expert return (medium sits a third of the way from random to expert, and medium-replay's policies
#: before it) and the ``KEEP_BEST`` best.
PACK_BELOW_FRACTION = 0.5
KEEP_BEST = 3
#: The reduced state a packed run carries (``wsts_jax.behavior.sac.reduce_state``): the latest transitions in
#: float16, no env states. ~3 MiB of networks and optimisers + 34 (hopper) to 52 (walker2d, halfcheetah) bytes a
#: transition: 6-8 MiB, so that a run fits the 16 MiB a file that comes back and the 64 MiB that travels.
PACK_BUFFER_KEEP = 100_000


def _read_progress(run_dir: str) -> list[dict]:
    out = []
    path = os.path.join(run_dir, "progress.jsonl")
    if os.path.isfile(path):
        with open(path, encoding="utf-8") as f:
            for line in f:
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:  # a line cut by a kill
                    continue
    return out


def checkpoints_to_keep(progress: list[dict], ceiling: float, best: int = KEEP_BEST) -> set[int]:
    """Env steps whose checkpoints a level may use: evaluation return <= ``ceiling``, and the ``best`` best."""
    scored = [(int(r["step"]), float(r.get("eval/episode_reward", float("nan")))) for r in progress
              if int(r["step"]) > 0]
    scored = [(s, r) for s, r in scored if r == r]  # NaN: no evaluation, no level
    keep = {s for s, r in scored if r <= ceiling}
    keep |= {s for s, _ in sorted(scored, key=lambda sr: -sr[1])[:best]}
    return keep


def pack_run(run_dir: str, out_path: str, *, state: bool = True, buffer_keep: int = PACK_BUFFER_KEEP,
             max_bytes: int = 16 * 2**20) -> dict:
    """Pack a SAC run folder into ``out_path`` (``<env>/...`` inside, as the next call unpacks it).

    The archive holds ``run.json``, ``progress.jsonl``, the checkpoints :func:`checkpoints_to_keep` picks and,
    with ``state``, a reduced copy of the saved state (``sac.reduce_state``). Returns what was packed.

    Raises:
      ValueError: ``run_dir`` is not a run folder, or the archive is over ``max_bytes``.
    """
    from wsts_jax.behavior import sac
    from wsts_jax.io import atomic_path

    meta_path = os.path.join(run_dir, "run.json")
    if not os.path.isfile(meta_path):
        raise ValueError(f"{run_dir}: not a behaviour-training run folder (no run.json)")
    with open(meta_path, encoding="utf-8") as f:
        env = json.load(f)["env"]
    progress = _read_progress(run_dir)
    ceiling = PACK_BELOW_FRACTION * D4RL_REF[env][1] if env in D4RL_REF else float("inf")
    keep = checkpoints_to_keep(progress, ceiling)
    ckpt_dir = os.path.join(run_dir, "checkpoints")
    kept = sorted(int(n) for n in (os.listdir(ckpt_dir) if os.path.isdir(ckpt_dir) else []) if n.isdigit()
                  and int(n) in keep)
    packed = {"env": env, "checkpoints": kept, "state_step": None}
    with tempfile.TemporaryDirectory() as tmp:
        if state and sac.saved_step(run_dir) is not None:
            reduced = sac.reduce_state(run_dir, os.path.join(tmp, "state"), buffer_keep=buffer_keep)
            packed["state_step"] = reduced.step
        with atomic_path(out_path, suffix=".tar.gz") as tmp_out, tarfile.open(tmp_out, "w:gz") as tar:
            for name in ("run.json", "progress.jsonl"):
                if os.path.isfile(os.path.join(run_dir, name)):
                    tar.add(os.path.join(run_dir, name), f"{env}/{name}")
            for step in kept:
                tar.add(os.path.join(ckpt_dir, f"{step:012d}"), f"{env}/checkpoints/{step:012d}")
            if packed["state_step"] is not None:
                tar.add(os.path.join(tmp, "state"), f"{env}/state")
        size = os.path.getsize(out_path)
    packed["bytes"] = size
    if size > max_bytes:
        raise ValueError(f"{out_path}: {size} bytes, over the {max_bytes} a returned file may have; pack with a "
                         "smaller buffer_keep")
    return packed


#: The campaign's datasets: name -> {"sha256", "content_digest", "command"} (recorded from the first ``STAGE=tt``
#: call that made it; ``content_digest``: the rows' digest, as a model's ``train.json`` records its data's).
DATASETS_JSON = "datasets.json"


def recorded_sha256(name: str, root: str = ROOT, content_digest: str | None = None) -> str | None:
    """The sha256 ``datasets.json`` records for dataset ``name``, or None (no record yet). With
    ``content_digest`` (a model's ``train.json`` ``dataset_digest``): None unless the record's rows are those
    (a model trained on another file of the same name, such as the study's first run)."""
    record_path = os.path.join(root, DATASETS_JSON)
    if not os.path.isfile(record_path):
        return None
    with open(record_path, encoding="utf-8") as f:
        record = json.load(f).get(name, {})
    if content_digest is not None and record.get("content_digest") not in (None, content_digest):
        return None
    return record.get("sha256")


def check_digest(name: str, path: str, root: str = ROOT) -> tuple[str, str | None]:
    """The sha256 of the dataset file at ``path`` and the one ``datasets.json`` records for ``name`` (or None).

    Raises:
      ValueError: the two differ (the same command no longer makes the same file).
    """
    from wsts_jax.io import file_digest

    digest = file_digest(path)
    recorded = recorded_sha256(name, root)
    if recorded is not None and recorded != digest:
        raise ValueError(f"{path}: sha256 {digest}, but {os.path.join(root, DATASETS_JSON)} records {recorded} for "
                         f"{name}: the generator no longer makes the same file (policies, physics or code changed)")
    return digest, recorded


def annotate_result(result_path: str, model_dir: str, commit: str, root: str = ROOT,
                    dataset_record: str | None = None) -> dict:
    """Add what the campaign's result JSONs must record beside what ``evaluate`` writes: the commit (the GPU
    machine's copy has no .git: the caller passes it), the model's training-data digest (``train.json``) and the
    dataset file's sha256 (``datasets.json``, else ``dataset_record``: the ``digest`` line of the call's own tt
    stage, for a dataset made in this call). Rewrites ``result_path`` atomically; returns the added fields."""
    from wsts_jax.io import write_json_atomic

    with open(result_path, encoding="utf-8") as f:
        result = json.load(f)
    train_json = os.path.join(model_dir, "train.json")
    train = json.load(open(train_json, encoding="utf-8")) if os.path.isfile(train_json) else {}
    name = result.get("dataset")
    model_json = os.path.join(model_dir, "model.json")
    model_meta = json.load(open(model_json, encoding="utf-8"))["metadata"] if os.path.isfile(model_json) else {}
    sha256 = recorded_sha256(name, root, train.get("dataset_digest"))
    if sha256 is None and dataset_record and os.path.isfile(dataset_record):
        with open(dataset_record, encoding="utf-8") as f:
            record = json.load(f)
        same_rows = record.get("content_digest") in (None, train.get("dataset_digest"))
        sha256 = record.get("sha256") if record.get("name") == name and same_rows else None
    added = {"commit": commit, "dataset_digest": train.get("dataset_digest"),
             "dataset_sha256": sha256, "model_steps": model_meta.get("steps"),
             "model_planned_steps": train.get("schedule", {}).get("total_steps"),
             "model_holdout_nll": model_meta.get("calibration", {}).get("nll_after")}
    write_json_atomic(result_path, {**result, "campaign": added})
    return added


def unpack_run(archive: str, runs_dir: str) -> str:
    """Unpack a :func:`pack_run` archive into ``runs_dir`` (replacing that env's folder); returns the folder."""
    with tarfile.open(archive) as tar:
        names = tar.getnames()
        env = names[0].split("/")[0]
        bad = [n for n in names if n.split("/")[0] != env or ".." in n.split("/") or n.startswith("/")]
        if bad:
            raise ValueError(f"{archive}: not a packed run (entries outside {env}/: {bad[:3]})")
        target = os.path.join(runs_dir, env)
        shutil.rmtree(target, ignore_errors=True)
        tar.extractall(runs_dir, filter="data")
    return target


def _replace_tree(src_tar: tarfile.TarFile, prefix: str, dest: str, keep=lambda name: False) -> None:
    """Extract ``src_tar``'s entries under ``prefix`` into ``dest`` (made afresh, but for the entries ``keep``
    names), through a temporary folder beside it, so that ``dest`` is never half written."""
    parent = os.path.dirname(os.path.abspath(dest))
    os.makedirs(parent, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=parent) as tmp:
        members = [m for m in src_tar.getmembers() if prefix == "" or m.name == prefix.rstrip("/")
                   or m.name.startswith(prefix)]
        src_tar.extractall(os.path.join(tmp, "new"), members=members, filter="data")
        new = os.path.join(tmp, "new", prefix)
        if os.path.isdir(dest):
            for name in os.listdir(dest):
                if keep(name):
                    shutil.move(os.path.join(dest, name), os.path.join(new, name))
        old = os.path.join(tmp, ".old")
        if os.path.isdir(dest):
            os.rename(dest, old)
        os.rename(new, dest)


def land(call_dir: str, root: str = ROOT, policies_root: str = POLICY_ASSETS) -> list[str]:
    """Put every file a ``campaign.sh`` call returned (``call_dir``) in its committed place; one line per file.

    ``<env>_run.tar.gz`` -> ``runs/``; ``<env>_levels_results.json``, ``<env>_returns.png`` -> ``levels/``;
    ``<env>_policies.tar.gz`` -> its tree replaces ``wsts_jax/assets/policies/<env>/``; ``<name>_model.tar.gz``
    -> ``models/<name>/`` (with ``<name>_state.tgz.part-*`` beside it as ``train_state.tgz.part-*``, dropped once
    the model is its schedule's end); ``<name>_dataset.json`` -> ``datasets.json``; ``<name>_<planner>_*.json``
    -> ``results/`` (the study's earlier milestones: :func:`study_dir`; issue 34's ``var-*``: :func:`variants_dir`),
    a complete one only;
    ``<name>_<planner>_<tag>_planstate.tgz.part-*`` (a plan a time budget stopped) -> ``plan_state/`` (replacing
    that run's earlier parts; dropped once its complete result lands).

    Raises:
      ValueError: a dataset's sha256 differs from the one ``datasets.json`` records.
    """
    from wsts_jax.io import write_json_atomic

    lines = []
    names = sorted(os.listdir(call_dir))
    parts: dict[str, list[str]] = {}
    plan_parts: dict[str, list[str]] = {}
    plan_records: dict[str, str] = {}
    finished_runs = set()
    for name in names:
        src = os.path.join(call_dir, name)
        if PLAN_STATE_PART in name:
            plan_parts.setdefault(name.split(PLAN_STATE_PART)[0], []).append(src)
            continue
        if name.endswith(PLAN_RECORD):
            plan_records[name.removesuffix(PLAN_RECORD)] = src
            continue
        if ".tgz.part-" in name:
            parts.setdefault(name.split("_state.tgz.part-")[0], []).append(src)
            continue
        if name.endswith("_run.tar.gz"):
            dest = os.path.join(root, RUNS, name)
        elif name.endswith(("_levels_results.json", "_returns.png")):
            dest = os.path.join(root, LEVELS, name)
        elif name.endswith("_policies.tar.gz"):
            env = name.removesuffix("_policies.tar.gz")
            with tarfile.open(src) as tar:
                _replace_tree(tar, f"{env}/", os.path.join(policies_root, env))
            lines.append(f"{name} -> {os.path.join(policies_root, env)}/ (the shipped policies)")
            continue
        elif name.endswith("_model.tar.gz"):
            model = name.removesuffix("_model.tar.gz")
            dest_dir = os.path.join(root, MODELS, model)
            with tarfile.open(src) as tar:
                _replace_tree(tar, "", dest_dir, keep=lambda n: ".tgz.part-" in n)
            lines.append(f"{name} -> {dest_dir}/")
            continue
        elif name.endswith("_dataset.json"):
            with open(src, encoding="utf-8") as f:
                record = json.load(f)
            path = os.path.join(root, DATASETS_JSON)
            datasets = json.load(open(path, encoding="utf-8")) if os.path.isfile(path) else {}
            known = datasets.get(record["name"], {}).get("sha256")
            if known is not None and known != record["sha256"]:
                raise ValueError(f"{src}: sha256 {record['sha256']}, but {path} records {known} for {record['name']}")
            env, kind = record["name"].split("-", 1)
            datasets[record["name"]] = {"sha256": record["sha256"],
                                        **({"content_digest": record["content_digest"]}
                                           if record.get("content_digest") else {}),
                                        "command": f"wsts-jax generate --env {env} --dataset {kind} "
                                                   f"--out {record['name']}.hdf5"}
            write_json_atomic(path, dict(sorted(datasets.items())))
            lines.append(f"{name} -> {path} ({record['name']}: {record['sha256'][:12]}...)")
            continue
        elif name.endswith(".json") and any(f"_{p}_" in name for p in PLAN_CALLS):
            with open(src, encoding="utf-8") as f:
                if json.load(f).get("complete") is False:
                    lines.append(f"{name}: an unfinished result, left where it is (its plan state goes on)")
                    continue
            folder = (variants_dir(root) if _is_variant_run(name) else study_dir(root) if _is_study_milestone(name)
                      else os.path.join(root, RESULTS))
            dest = os.path.join(folder, name)
            finished_runs.add(re.sub(r"(\.delta-[^/]*)?\.json$", "", name))
        else:
            lines.append(f"{name}: not a campaign file, left where it is")
            continue
        os.makedirs(os.path.dirname(dest), exist_ok=True)
        shutil.copyfile(src, dest + ".tmp")
        os.replace(dest + ".tmp", dest)
        lines.append(f"{name} -> {dest}")
    for model, srcs in parts.items():
        dest_dir = os.path.join(root, MODELS, model)
        os.makedirs(dest_dir, exist_ok=True)
        for old in glob.glob(os.path.join(dest_dir, "train_state.tgz.part-*")):
            os.remove(old)
        rec = model_record(model, root)
        if rec is not None and rec.finished:
            lines.append(f"{model}: the schedule's end, its training state is not kept")
            continue
        for src in sorted(srcs):
            dest = os.path.join(dest_dir, "train_state.tgz.part-" + src.rsplit(".tgz.part-", 1)[1])
            shutil.copyfile(src, dest)
        lines.append(f"{model}: training state ({len(srcs)} parts) -> {dest_dir}/train_state.tgz.part-*")
    state_dir = os.path.join(root, PLAN_STATE)
    for run in sorted(set(plan_parts) | finished_runs):
        old = glob.glob(os.path.join(state_dir, run + PLAN_STATE_PART + "*")) + glob.glob(
            os.path.join(state_dir, run + PLAN_RECORD))
        for path in old:
            os.remove(path)
        if run in finished_runs:
            if old:
                lines.append(f"{run}: finished, its plan state dropped")
            if run in plan_parts:
                lines.append(f"{run}: finished in this call, the state parts it also returned are not kept")
            continue
        os.makedirs(state_dir, exist_ok=True)
        for src in sorted(plan_parts[run]) + ([plan_records[run]] if run in plan_records else []):
            shutil.copyfile(src, os.path.join(state_dir, os.path.basename(src)))
        lines.append(f"{run}: an unfinished plan's state ({len(plan_parts[run])} parts) -> "
                     f"{state_dir}/{run}{PLAN_STATE_PART}*")
    return lines


def plan_in_progress(root: str = ROOT) -> list[str]:
    """The runs (``<name>_<planner>_<tag>``) whose plan a time budget stopped, their state committed."""
    paths = glob.glob(os.path.join(root, PLAN_STATE, "*" + PLAN_STATE_PART + "*"))
    return sorted({os.path.basename(p).split(PLAN_STATE_PART)[0] for p in paths})


def resume_command(run: str, root: str = ROOT) -> str | None:
    """The command that goes on with an unfinished plan ``run``, from its record (``<run>_planstate.json``: the
    plan stage's NAME, PLANNER, TAG, DELTAS, EVAL_FLAGS, MODEL, PRESET), or None where it has none."""
    path = os.path.join(root, PLAN_STATE, run + PLAN_RECORD)
    if not os.path.isfile(path):
        return None
    with open(path, encoding="utf-8") as f:
        rec = json.load(f)
    name = run[: -len(f"_{rec['planner']}_{rec['tag']}")]
    parts = [f"COMMIT=$(git rev-parse HEAD) STAGE=plan NAME={name} PLANNER={rec['planner']} TAG={rec['tag']}"]
    parts += [f"DELTAS={rec['deltas']}"] if rec.get("deltas") else []
    parts += [f'EVAL_FLAGS="{rec["eval_flags"]}"'] if rec.get("eval_flags") else []
    parts += [f"MODEL={rec['model']}"] if rec.get("model") else []
    parts += [f"PRESET={rec['preset']}"] if rec.get("preset", name) != name else []
    return " ".join(parts + ["bash benchmarks/campaign.sh"])


def run_finished(run: str, root: str = ROOT) -> bool:
    """Whether a complete result of ``run`` (``<name>_<planner>_<tag>``, a delta sweep's files included) is
    committed, in Table 1's folder, the study's or the variants'."""
    for folder in (os.path.join(root, RESULTS), study_dir(root), variants_dir(root)):
        for path in glob.glob(os.path.join(folder, run + "*.json")):
            if _of_run(os.path.basename(path), run):
                with open(path, encoding="utf-8") as f:
                    if json.load(f).get("complete", True):
                        return True
    return False


#: Where the later stages' committed files go (under the campaign's root).
LEVELS = "levels"  # <env>_levels_results.json (STAGE=levels; the tree itself is shipped in wsts_jax/assets)
MODELS = "models"  # <env>-<kind>/ (STAGE=tt: model.json, params/, discretizer, calibration, train.json, ...)
RESULTS = "results"  # <env>-<kind>_<planner>_<tag>*.json (STAGE=plan)
#: An unfinished plan's resume state (``evaluate --time-budget-s`` stopped it), in parts, for the next call.
PLAN_STATE = "plan_state"
PLAN_STATE_PART = "_planstate.tgz.part-"
PLAN_RECORD = "_planstate.json"  # its settings, for the command that goes on (``resume_command``)
PLAN_RECORD_FIELDS = ("run", "planner", "tag", "deltas", "eval_flags", "model", "preset")
KINDS = ("medium-replay", "medium", "medium-expert")
#: The dataset of the training-length study (the issue's "start with one dataset"): the one point measured before.
CURVE_DATASET = "halfcheetah-medium-replay"
#: The planners' calls per model: EM-BS, and WSTS over the delta sweep (the paper's delta is one of them). The
#: issue's 0.1 .. 5, and 0.001 and 0.01 below it: on halfcheetah-medium-replay's model the candidates' means differ
#: by ~0.05 of their own sigma, so from 0.1 up the weights are close to uniform (50 to 63 of the 64 candidates
#: effective, 1 / sum w^2) and WSTS prunes its beams almost at random; they concentrate only below 0.1
#: (``benchmarks/diagnose_wsts.py``, ``results/diagnose/``).
PLAN_CALLS = {"embs": "PLANNER=embs TAG=paper", "wsts": "PLANNER=wsts DELTAS=0.001,0.01,0.1,0.5,1,2,5 TAG=sweep"}


#: The training-length study (issue 33, item 3): EM-BS and WSTS (the paper's delta) on CURVE_DATASET's model at these
#: milestones of TT's schedule (``wsts-jax train --export-at``), each a result tagged ``train<pct>``; the 100% one
#: is EM-BS's result (WSTS's at 100% is the delta sweep's).
STUDY = (("train10", "10%"), ("train30", "30%"), ("train100", "100%"))
#: bf16 training (ModelConfig.dtype) is allowed when its held-out NLL is within this fraction of float32's on the
#: study's dataset, both at the study's first milestone (the bf16 twin: models/<CURVE_DATASET><BF16_VARIANT>/).
BF16_NLL_TOLERANCE = 0.01
#: The study's first run (its 10% and 30% milestones, H100, 9f46b0e) trained on a file of the study's dataset made
#: before ``wsts-jax generate`` asked XLA for deterministic GPU ops (sha256 a2654f7e...): that file cannot be made
#: again, so its model cannot train on (the training state checks the data). The study starts again on the
#: reproducible file; the first run's results carry this suffix on their tags (``train10-run1``), its model is
#: ``<study dir>/models/<CURVE_DATASET>-run1``, and both runs are shown side by side.
STUDY_RUN1 = "-run1"
BF16_VARIANT = "-bf16"
BF16_FLAGS = 'TT_FLAGS="--model-dtype bfloat16"'


def dataset_names() -> list[str]:
    """The nine datasets, the training-length study's first."""
    names = [f"{env}-{kind}" for kind in KINDS for env in ENVS]
    return [CURVE_DATASET] + [n for n in names if n != CURVE_DATASET]


def model_steps(name: str, root: str = ROOT) -> tuple[int, int] | None:
    """(steps trained, steps planned by TT's schedule) of the committed model ``name``, or None."""
    rec = model_record(name, root)
    return None if rec is None else (rec.steps, rec.planned)


def result_files(name: str, planner: str, root: str = ROOT) -> list[str]:
    return sorted(glob.glob(os.path.join(root, RESULTS, f"{name}_{planner}_*.json")))


@dataclass(frozen=True)
class ModelRecord:
    """A committed model's training state, from its ``model.json`` and ``train.json``."""

    steps: int  # steps trained
    planned: int  # steps of the full schedule
    chunk: int  # steps per compiled call (milestones are rounded up to these)
    stopped_early: dict | None  # None: the schedule's end; {"export_at": ...}: a milestone; else a time budget
    holdout_nll: float | None
    dataset_digest: str | None = None  # the training rows' digest (``OfflineDataset.content_digest``)

    @property
    def finished(self) -> bool:
        return self.steps >= self.planned

    def milestone(self, pct: str) -> int:
        """The step ``wsts-jax train --export-at <pct>`` stops at."""
        from wsts_jax.training.loop import _export_step

        return _export_step(self.planned, self.chunk, None, float(pct.rstrip("%")) / 100)

    def at(self, pct: str) -> bool:
        """Whether the model is the run's export at milestone ``pct`` (a time budget may stop on its step too)."""
        return self.steps == self.milestone(pct) and (self.finished or "export_at" in (self.stopped_early or {}))


def model_record(name: str, root: str = ROOT) -> ModelRecord | None:
    """The committed model ``name``'s record (``models/<name>/``), or None."""
    return read_model_record(os.path.join(root, MODELS, name))


def read_model_record(folder: str) -> ModelRecord | None:
    """The record of the exported model in ``folder`` (its ``model.json`` and ``train.json``), or None when either
    is missing or lacks a field."""
    try:
        with open(os.path.join(folder, "model.json"), encoding="utf-8") as f:
            meta = json.load(f)["metadata"]
        with open(os.path.join(folder, "train.json"), encoding="utf-8") as f:
            train = json.load(f)
        return ModelRecord(int(meta["steps"]), int(train["schedule"]["total_steps"]),
                           int(train["train"]["steps_per_call"]), meta.get("stopped_early"),
                           meta.get("calibration", {}).get("nll_after"), train.get("dataset_digest"))
    except (OSError, KeyError, ValueError, TypeError):
        return None


def reached(model_dir: str) -> tuple[bool, str]:
    """Whether an exported model (a tt stage's) is its run's end or an ``--export-at`` milestone, not a model a
    time budget cut short; and a line saying which."""
    rec = read_model_record(model_dir)
    if rec is None:
        return False, f"{model_dir}: no exported model (model.json and train.json with its steps)"
    if rec.stopped_early is None:
        return True, f"{model_dir}: the schedule's end, step {rec.steps}"
    if "export_at" in rec.stopped_early:
        return True, f"{model_dir}: the milestone at step {rec.steps} of {rec.planned}"
    return False, (f"{model_dir}: the time budget stopped it at step {rec.steps} of {rec.planned}, "
                   "before its milestone; the next call goes on")


def study_dir(root: str = ROOT) -> str:
    """Where the study's earlier milestones' results go: beside the campaign's folder, not in it, so that
    ``wsts-jax report benchmarks/results/campaign`` (Table 1) holds one model per dataset, the fully trained one
    (the last milestone's result is the dataset's EM-BS result, in ``results/``)."""
    return os.path.normpath(root) + "_study"


def variants_dir(root: str = ROOT) -> str:
    """Where issue 34's runs (``TAG=var-*``: the WSTS variants on a campaign model, ``benchmarks/variants.py``)
    land: beside the campaign's folder, out of Table 1's."""
    return os.path.normpath(root) + "_variants"


def _is_variant_run(file_name: str) -> bool:
    return re.fullmatch(rf"[^/]+_({'|'.join(PLAN_CALLS)})_var-[^/]*\.json", file_name) is not None


def _of_run(file_name: str, run: str) -> bool:
    """Whether ``file_name`` is a result of ``evaluate --out <run>.json`` (a delta sweep's ``.delta-<d>.json`` files
    included; ``..._train10`` is not ``..._train100``)."""
    return re.fullmatch(rf"{re.escape(run)}(\.delta-[^/]*)?\.json", file_name) is not None


def _tagged(file_name: str, name: str, planner: str, tag: str) -> bool:
    """Whether ``file_name`` is a result of ``evaluate --out <name>_<planner>_<tag>.json`` (:func:`_of_run`)."""
    return _of_run(file_name, f"{name}_{planner}_{tag}")


#: The tag prefix of a result planned with a model on its way to its training length (``TAG=early18k``: a first
#: look at a dataset before its model is trained on); such results stay out of Table 1's folder, as the study's do.
EARLY_TAG = "early"


def _is_study_milestone(file_name: str) -> bool:
    """A result of a model before its training length: the study's ``train10`` / ``train30`` tags, or one of those
    with a suffix (``TAG=train30-lowdelta``: another run on the same model), or any dataset's ``early*`` tag;
    all kept out of Table 1's folder."""
    if any(re.fullmatch(rf"{re.escape(f'{CURVE_DATASET}_{planner}_{tag}')}([-.][^/]*)?\.json", file_name)
           for tag, _ in STUDY[:-1] for planner in PLAN_CALLS):
        return True
    return any(re.fullmatch(rf"{re.escape(f'{name}_{planner}_{EARLY_TAG}')}[^/]*\.json", file_name)
               for name in dataset_names() for planner in PLAN_CALLS)


def _result_tagged(name: str, planner: str, tag: str, root: str) -> str | None:
    folder = study_dir(root) if _is_study_milestone(f"{name}_{planner}_{tag}.json") else os.path.join(root, RESULTS)
    hits = [p for p in glob.glob(os.path.join(folder, f"{name}_{planner}_{tag}*.json"))
            if _tagged(os.path.basename(p), name, planner, tag)]
    return sorted(hits)[0] if hits else None


def bf16_verdict(root: str = ROOT) -> tuple[float, float, bool] | None:
    """(float32 NLL, bf16 NLL, allowed) at the study's first milestone, or None while either is missing or the
    two are not known to have trained on the same data. The float32 NLL is the one the first milestone's result
    recorded (its model is trained on, and overwritten); the data is each one's content digest (the result's,
    the twin's ``train.json``)."""
    first = _result_tagged(CURVE_DATASET, "embs", STUDY[0][0], root)
    twin = model_record(CURVE_DATASET + BF16_VARIANT, root)
    if first is None or twin is None or not twin.at(STUDY[0][1]) or twin.holdout_nll is None:
        return None
    with open(first, encoding="utf-8") as f:
        info = json.load(f).get("campaign", {})
    nll32, data32 = info.get("model_holdout_nll"), info.get("dataset_digest")
    if nll32 is None or not data32 or data32 != twin.dataset_digest:
        return None
    return nll32, twin.holdout_nll, twin.holdout_nll <= nll32 * (1 + BF16_NLL_TOLERANCE)


#: The training-length study's figure (``python -m benchmarks.campaign study``), beside the policies' curves.
STUDY_PNG = "training_length.png"


def _paper_delta_file(paths: list[str]) -> str | None:
    """The file among WSTS results of CURVE_DATASET whose delta is the paper's for it (``WSTS_DELTA``)."""
    from wsts_jax.configs import WSTS_DELTA

    for path in paths:
        with open(path, encoding="utf-8") as f:
            if json.load(f).get("delta") == WSTS_DELTA[CURVE_DATASET]:
                return path
    return None


def study_points(root: str = ROOT, planner: str = "embs", run: str = "") -> list[dict]:
    """The study's measured milestones of a planner, in order: tag, the model's steps of the planned total, the
    planner's normalized score (mean, standard error, seeds) and the model's held-out NLL, from the committed
    result files (WSTS's at the paper's delta; its 100% point is the sweep's file of that delta). ``run``:
    ``""`` the study on the dataset's reproducible file, :data:`STUDY_RUN1` its first run."""
    from wsts_jax.evaluation.stats import mean_and_stderr

    points = []
    for tag, pct in STUDY:
        path = _result_tagged(CURVE_DATASET, planner, tag + run, root)
        if path is None and planner == "wsts" and tag == STUDY[-1][0] and not run:
            path = _paper_delta_file(result_files(CURVE_DATASET, "wsts", root))
        if path is None:
            continue
        with open(path, encoding="utf-8") as f:
            result = json.load(f)
        mean, se = mean_and_stderr([row["score"] for row in result["seeds"]])
        info = result.get("campaign", {})
        points.append({"tag": tag, "milestone": pct, "steps": info.get("model_steps"),
                       "planned": info.get("model_planned_steps"), "score": mean, "stderr": se,
                       "seeds": len(result["seeds"]), "holdout_nll": info.get("model_holdout_nll"),
                       "file": os.path.relpath(path, os.path.dirname(os.path.normpath(root)))})
    return points


def _lr_curve(root: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(steps, learning rate) of the study's model from its ``metrics.jsonl`` (both runs share TT's schedule: the
    longer run's), or None where neither has one."""
    best = None
    for path in (os.path.join(root, MODELS, CURVE_DATASET, "metrics.jsonl"),
                 os.path.join(study_dir(root), MODELS, CURVE_DATASET + STUDY_RUN1, "metrics.jsonl")):
        if not os.path.isfile(path):
            continue
        with open(path, encoding="utf-8") as f:
            rows = [json.loads(line) for line in f if line.strip()]
        rows = [r for r in rows if "train/lr" in r]
        if rows and (best is None or rows[-1]["step"] > best[0][-1]):
            best = (np.asarray([r["step"] for r in rows], float), np.asarray([r["train/lr"] for r in rows]))
    return best


def plot_study(out: str, root: str = ROOT) -> str | None:
    """EM-BS's and WSTS's scores (mean ± s.e. over the seeds) and the held-out NLL against the training steps of
    the study's model, with its learning rate (TT's cosine schedule cycles after its decay ends, so a milestone's
    NLL depends on where in a cycle it falls); None while no milestone has a result."""
    series = {(name, run): study_points(root, planner, run) for planner, name in (("embs", "EM-BS"), ("wsts", "WSTS"))
              for run in ("", STUDY_RUN1)}
    runs = {run: series[("EM-BS", run)] or series[("WSTS", run)] for run in ("", STUDY_RUN1)}
    points = runs[""] or runs[STUDY_RUN1]
    if not points:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from wsts_jax.configs import WSTS_DELTA
    from wsts_jax.io import save_png_atomic

    fig, (ax, ax_nll) = plt.subplots(1, 2, figsize=(10, 3.8))
    for (name, run), pts in series.items():
        if not pts:
            continue
        i = ("EM-BS", "WSTS").index(name)
        steps = np.asarray([p["steps"] for p in pts], float) / 1e3
        label = (name if name == "EM-BS" else f"WSTS (δ = {WSTS_DELTA[CURVE_DATASET]:g})") + (
            ", first run (a file not remakeable)" if run else "")
        ax.errorbar(steps + (i - 0.5) * 0.6 + (0.3 if run else 0.0), [p["score"] for p in pts],
                    yerr=[p["stderr"] for p in pts], marker="o", capsize=3, label=label, color=f"C{i}",
                    ls="--" if run else "-", mfc="white" if run else None)
    for p in points:
        ax.annotate(p["milestone"], (p["steps"] / 1e3, p["score"]), textcoords="offset points", xytext=(4, 8),
                    fontsize=8)
    ax.set(xlabel="TT training steps (thousands)", ylabel="normalized score",
           title=f"mean ± s.e. over {points[0]['seeds']} seeds")
    ax.legend(loc="best", fontsize=8)
    for run, pts in runs.items():
        nll = [(p["steps"] / 1e3, p["holdout_nll"]) for p in pts if p["holdout_nll"] is not None]
        if nll:
            ax_nll.plot(*zip(*nll, strict=True), marker="o", color="C2", ls="--" if run else "-",
                        mfc="white" if run else None, label="held-out NLL" + (", first run" if run else ""))
    if any(runs.values()):
        ax_nll.legend(loc="upper right", fontsize=8)
    ax_nll.set(xlabel="TT training steps (thousands)", ylabel="held-out NLL (nats / token)",
               title="the models planned")
    lr = _lr_curve(root)
    if lr is not None:
        ax_lr = ax_nll.twinx()
        ax_lr.plot(lr[0] / 1e3, lr[1], color="0.6", lw=0.8, label="learning rate")
        ax_lr.set_ylabel("learning rate", color="0.4")
        ax_lr.set_ylim(bottom=0)
    for a in (ax, ax_nll):
        a.grid(alpha=0.3)
        a.set_xlim(left=0)
    planned = points[0]["planned"]
    fig.suptitle(f"Training length: {CURVE_DATASET}" + (f" (TT's schedule: {planned:,} steps)" if planned else ""))
    fig.tight_layout()
    save_png_atomic(fig, out, dpi=110)
    plt.close(fig)
    return out


def early_lines(root: str = ROOT) -> list[str]:
    """One line per first-look result (``TAG=early*``: a model on its way to its training length), e.g.
    ``first look, walker2d-medium-replay at 18600 of 296900 steps: embs 89.9 ± 1.0 (15 seeds)``."""
    from wsts_jax.evaluation.stats import mean_and_stderr

    lines = []
    for path in sorted(glob.glob(os.path.join(study_dir(root), f"*_*_{EARLY_TAG}*.json"))):
        file_name = os.path.basename(path)
        name = next((n for n in dataset_names() if file_name.startswith(n + "_")), None)
        if name is None or not _is_study_milestone(file_name):
            continue
        with open(path, encoding="utf-8") as f:
            result = json.load(f)
        mean, se = mean_and_stderr([row["score"] for row in result["seeds"]])
        info, planner = result.get("campaign", {}), file_name[len(name) + 1:].split("_")[0]
        delta = f" (delta {result['delta']:g})" if result.get("delta") is not None else ""
        lines.append(f"first look, {name} at {info.get('model_steps')} of {info.get('model_planned_steps')} steps: "
                     f"{planner}{delta} {mean:.1f} ± {se:.1f} ({len(result['seeds'])} seeds)")
    return lines


def study_command(root: str = ROOT) -> str | None:
    """The training-length study's next call, or None when it is done. A milestone's model is planned by the
    next call, which then trains on to the next milestone (``STAGE="plan tt"``), so the committed model is
    planned before a later export replaces it (by both planners before 100%, where WSTS's point is the delta
    sweep's); the bf16 twin follows the first milestone."""
    script = "bash benchmarks/campaign.sh"
    rec = model_record(CURVE_DATASET, root)
    for i, (tag, pct) in enumerate(STUDY):
        if _result_tagged(CURVE_DATASET, "embs", tag, root):
            twin = model_record(CURVE_DATASET + BF16_VARIANT, root)
            if i == 0 and (twin is None or not twin.at(pct)):
                return f"STAGE=tt NAME={CURVE_DATASET} VARIANT={BF16_VARIANT} {BF16_FLAGS} EXPORT_AT={pct} {script}"
            continue
        if rec is not None and rec.steps > rec.milestone(pct):
            continue  # trained past this milestone before it was planned: the study goes without it
        export = f" EXPORT_AT={pct}" if pct != "100%" else ""
        if rec is not None and rec.at(pct):
            planners = "PLANNER=embs" if i + 1 == len(STUDY) else 'PLANNER="embs wsts"'
            plan = f"COMMIT=$(git rev-parse HEAD) NAME={CURVE_DATASET} {planners} TAG={tag}"
            if i + 1 < len(STUDY):
                later = STUDY[i + 1][1]
                return f'{plan} STAGE="plan tt"{f" EXPORT_AT={later}" if later != "100%" else ""} {script}'
            return f"{plan} STAGE=plan {script}"
        return f"STAGE=tt NAME={CURVE_DATASET}{export} {script}"
    return None


def next_command(progress: dict[str, PolicyProgress], root: str = ROOT) -> str:
    """The next device command of the campaign (carry .whl), stage by stage:

    1. policies: an unfinished env whose resumable run is committed first (so that one run's state at a time
       travels), then the one closest to its target;
    2. levels: an env with its policies done and no committed levels;
    3. tt: the first dataset (``dataset_names``' order) of an env with levels whose model is not committed;
    4. plan: the first committed model lacking a planner's results.
    """
    for run in plan_in_progress(root):  # an unfinished plan first: what it has done is not lost to a later export
        command = resume_command(run, root)
        if command is not None:
            return command
    leveled = {env for env in ENVS if os.path.isfile(os.path.join(root, LEVELS, f"{env}_levels_results.json"))}
    if CURVE_DATASET.split("-")[0] in leveled:  # evidence first: the study needs only its own env's policies
        study = study_command(root)
        if study is not None:
            return study
    resumable = {env for env in ENVS if os.path.isfile(os.path.join(root, RUNS, f"{env}_run.tar.gz"))}
    todo = sorted((env for env in ENVS if not progress[env].done),
                  key=lambda env: (env not in resumable, -progress[env].best_return / progress[env].target))
    if todo:
        return f"{POLICY_CALLS[todo[0]]} bash benchmarks/campaign.sh"
    if len(leveled) < len(ENVS):
        env = next(e for e in ENVS if e not in leveled)
        return f"STAGE=levels ENVS={env} bash benchmarks/campaign.sh"
    verdict = bf16_verdict(root)
    dtype = f" {BF16_FLAGS}" if verdict is not None and verdict[2] else ""
    for name in dataset_names():
        rec = model_record(name, root)
        if rec is None or not rec.finished:  # trained to the end over calls, then planned in the call that ends it
            return (f'COMMIT=$(git rev-parse HEAD) STAGE="tt plan" NAME={name}{dtype} PLANNER=embs TAG=paper '
                    "bash benchmarks/campaign.sh")
    for name in dataset_names():
        for planner, settings in PLAN_CALLS.items():
            if not result_files(name, planner, root):
                return f"COMMIT=$(git rev-parse HEAD) STAGE=plan NAME={name} {settings} bash benchmarks/campaign.sh"
    return "the campaign's calls are all done: render notebooks/paper_results.ipynb"


def status_lines(root: str = ROOT) -> list[str]:
    progress = policy_progress(root)
    lines = ["stage 1, behaviour policies (expert >= 80% of D4RL's expert return):",
             f"  {'env':<12} {'best eval return':>16} {'target':>8} {'done':>5} {'env steps':>10}  best snapshot"]
    for env in ENVS:
        p = progress[env]
        best = f"{p.best_return:.0f}" if p.calls else "-"
        lines.append(f"  {env:<12} {best:>16} {p.target:>8.0f} {'yes' if p.done else 'no':>5} {p.env_steps:>10}  "
                     f"{p.best_source or '(no committed run)'}")
    leveled = [env for env in ENVS if os.path.isfile(os.path.join(root, LEVELS, f"{env}_levels_results.json"))]
    lines.append(f"stage 2, D4RL levels in gym physics: {', '.join(leveled) or 'none yet'}")
    lines.append("stages 3-4, one TT per dataset, then EM-BS and WSTS (15 seeds x 1000 steps):")
    for name in dataset_names():
        steps = model_steps(name, root)
        model = f"{steps[0]} of {steps[1]} steps" if steps else "no model"
        done = {p: len(result_files(name, p, root)) for p in PLAN_CALLS}
        lines.append(f"  {name:<26} {model:<24} results: " + ", ".join(f"{p} {n}" for p, n in done.items()))
    points = {p["tag"]: p for p in study_points(root)}
    study = [f"{pct} " + (f"{points[tag]['score']:.1f} (step {points[tag]['steps']})" if tag in points else "-")
             for tag, pct in STUDY]
    lines.append(f"  the training-length study ({CURVE_DATASET}, EM-BS): " + ", ".join(study))
    wsts = {p["tag"]: p for p in study_points(root, "wsts")}
    if wsts:
        lines.append("  the same models, WSTS at the paper's delta: " + ", ".join(
            f"{pct} " + (f"{wsts[tag]['score']:.1f}" if tag in wsts else "-") for tag, pct in STUDY))
    first = {planner: {p["tag"]: p for p in study_points(root, planner, STUDY_RUN1)} for planner in PLAN_CALLS}
    if any(first.values()):
        lines.append("  its first run (a dataset file not remakeable; EM-BS / WSTS): " + ", ".join(
            f"{pct} " + " / ".join(f"{first[pl][tag]['score']:.1f}" if tag in first[pl] else "-" for pl in PLAN_CALLS)
            for tag, pct in STUDY[:-1]))
    for line in early_lines(root):
        lines.append("  " + line)
    for run in plan_in_progress(root):
        lines.append(f"  plan in progress (a time budget stopped it; the same command goes on): {run}")
    verdict = bf16_verdict(root)
    twin = model_record(CURVE_DATASET + BF16_VARIANT, root)
    if verdict is None and twin is not None and twin.at(STUDY[0][1]):
        lines.append(f"  bf16 twin: trained, but not on the data of float32's {STUDY[0][1]} result (or that is not "
                     f"planned yet); to train it again, remove {MODELS}/{CURVE_DATASET}{BF16_VARIANT}/")
    lines.append("  bf16 training: " + ("not measured yet" if verdict is None else
                                        f"held-out NLL {verdict[1]:.4f} vs float32's {verdict[0]:.4f}: "
                                        f"{'allowed' if verdict[2] else 'not allowed'} "
                                        f"(within {BF16_NLL_TOLERANCE:.0%})"))
    lines.append(f"next: {next_command(progress, root)}")
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("status", "next", "pack", "unpack", "digest", "annotate", "curves",
                                         "reached", "land", "study", "finished", "plan-record"))
    parser.add_argument("paths", nargs="*",
                        help="pack: RUN_DIR OUT.tar.gz; unpack: ARCHIVE RUNS_DIR; digest: NAME DATASET.hdf5; "
                             "annotate: RESULT.json MODEL_DIR; curves: OUT.png (default: the campaign's "
                             "policies_curves.png); reached: MODEL_DIR (exit 1: a time budget cut it short); "
                             "land: DIR (a device call's returned files, e.g. /work/.device/3); "
                             "study: OUT.png (default: the campaign's training_length.png); finished: RUN "
                             "(<name>_<planner>_<tag>; exit 1 unless its complete result is committed); "
                             "plan-record: OUT.json (an unfinished plan's settings, from the options below)")
    parser.add_argument("--commit", default=os.environ.get("COMMIT", "unknown"), help="annotate: the commit run")
    parser.add_argument("--root", default=ROOT, help="the campaign's results folder")
    parser.add_argument("--dataset-record", help="annotate: the call's own digest line of the dataset (tt stage)")
    parser.add_argument("--no-state", action="store_true", help="pack: leave the saved state out (a finished run)")
    for key in PLAN_RECORD_FIELDS:
        parser.add_argument("--" + key.replace("_", "-"), default="", help=f"plan-record: the plan stage's {key}")
    args = parser.parse_args(argv)
    if args.what in ("pack", "unpack", "digest", "annotate") and len(args.paths) != 2:
        parser.error(f"{args.what} takes two paths")
    if args.what == "status":
        print("\n".join(status_lines(args.root)))
    elif args.what == "curves":
        print(plot_curves(args.paths[0] if args.paths else os.path.join(args.root, CURVES_PNG), args.root))
    elif args.what == "next":
        print(next_command(policy_progress(args.root), args.root))
    elif args.what == "pack":
        print(json.dumps(pack_run(*args.paths, state=not args.no_state)))
    elif args.what == "digest":
        try:
            digest, recorded = check_digest(*args.paths, root=args.root)
        except ValueError as err:
            raise SystemExit(f"campaign digest: {err}") from None
        from wsts_jax.data.dataset import load_dataset

        print(json.dumps({"name": args.paths[0], "sha256": digest,
                          "content_digest": load_dataset(args.paths[1]).content_digest(),
                          "matches": "not recorded yet" if recorded is None else "yes"}))
    elif args.what == "study":
        for p in study_points(args.root):
            print(json.dumps(p))
        png = plot_study(args.paths[0] if args.paths else os.path.join(args.root, STUDY_PNG), args.root)
        print(png or "the training-length study has no result yet")
    elif args.what == "reached":
        ok, line = reached(args.paths[0]) if len(args.paths) == 1 else parser.error("reached takes MODEL_DIR")
        print(line)
        raise SystemExit(0 if ok else 1)
    elif args.what == "land":
        if len(args.paths) != 1:
            parser.error("land takes the folder of a call's returned files")
        for line in land(args.paths[0], args.root):
            print(line)
    elif args.what == "finished":
        raise SystemExit(0 if len(args.paths) == 1 and run_finished(args.paths[0], args.root) else 1)
    elif args.what == "plan-record":
        if len(args.paths) != 1:
            parser.error("plan-record takes OUT.json")
        from wsts_jax.io import write_json_atomic

        write_json_atomic(args.paths[0], {key: getattr(args, key) for key in PLAN_RECORD_FIELDS})
    elif args.what == "annotate":
        print(json.dumps(annotate_result(*args.paths, commit=args.commit, root=args.root,
                                         dataset_record=args.dataset_record)))
    else:
        print(unpack_run(*args.paths))


if __name__ == "__main__":
    main()

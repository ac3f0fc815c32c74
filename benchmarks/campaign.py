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
import shutil
import tarfile
import tempfile
from dataclasses import dataclass, field

import numpy as np

from wsts_jax.envs.registry import D4RL_REF

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "campaign")
ENVS = ("hopper", "walker2d", "halfcheetah")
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
        ax.legend(fontsize=7, loc="upper left")
        ax.grid(alpha=0.3)
    fig.suptitle("Behaviour policies: SAC training curves of the committed calls "
                 "(the trainer's own evaluation: 64 episodes in the training physics)")
    fig.tight_layout()
    from wsts_jax.io import atomic_path

    with atomic_path(out, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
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


#: The campaign's datasets: name -> {"sha256", "command"} (recorded from the first ``STAGE=tt`` call that made it).
DATASETS_JSON = "datasets.json"


def check_digest(name: str, path: str, root: str = ROOT) -> tuple[str, str | None]:
    """The sha256 of the dataset file at ``path`` and the one ``datasets.json`` records for ``name`` (or None).

    Raises:
      ValueError: the two differ (the same command no longer makes the same file).
    """
    from wsts_jax.io import file_digest

    digest = file_digest(path)
    recorded = None
    record_path = os.path.join(root, DATASETS_JSON)
    if os.path.isfile(record_path):
        with open(record_path, encoding="utf-8") as f:
            recorded = json.load(f).get(name, {}).get("sha256")
    if recorded is not None and recorded != digest:
        raise ValueError(f"{path}: sha256 {digest}, but {record_path} records {recorded} for {name}: the "
                         "generator no longer makes the same file (policies, physics or code changed)")
    return digest, recorded


def annotate_result(result_path: str, model_dir: str, commit: str, root: str = ROOT) -> dict:
    """Add what the campaign's result JSONs must record beside what ``evaluate`` writes: the commit (the GPU
    machine's copy has no .git: the caller passes it), the model's training-data digest (``train.json``) and the
    dataset file's sha256 (``datasets.json``). Rewrites ``result_path`` atomically; returns the added fields."""
    from wsts_jax.io import write_json_atomic

    with open(result_path, encoding="utf-8") as f:
        result = json.load(f)
    train_json = os.path.join(model_dir, "train.json")
    train = json.load(open(train_json, encoding="utf-8")) if os.path.isfile(train_json) else {}
    name = result.get("dataset")
    record_path = os.path.join(root, DATASETS_JSON)
    datasets = json.load(open(record_path, encoding="utf-8")) if os.path.isfile(record_path) else {}
    model_json = os.path.join(model_dir, "model.json")
    model_meta = json.load(open(model_json, encoding="utf-8"))["metadata"] if os.path.isfile(model_json) else {}
    added = {"commit": commit, "dataset_digest": train.get("dataset_digest"),
             "dataset_sha256": datasets.get(name, {}).get("sha256"), "model_steps": model_meta.get("steps"),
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


#: Where the later stages' committed files go (under the campaign's root).
LEVELS = "levels"  # <env>_levels_results.json (STAGE=levels; the tree itself is shipped in wsts_jax/assets)
MODELS = "models"  # <env>-<kind>/ (STAGE=tt: model.json, params/, discretizer, calibration, train.json, ...)
RESULTS = "results"  # <env>-<kind>_<planner>_<tag>*.json (STAGE=plan)
KINDS = ("medium-replay", "medium", "medium-expert")
#: The dataset of the training-length study (the issue's "start with one dataset"): the one point measured before.
CURVE_DATASET = "halfcheetah-medium-replay"
#: The planners' calls per model: EM-BS, and WSTS over the delta sweep (the paper's delta is one of them).
PLAN_CALLS = {"embs": "PLANNER=embs TAG=paper", "wsts": "PLANNER=wsts DELTAS=0.1,0.5,1,2,5 TAG=sweep"}


def dataset_names() -> list[str]:
    """The nine datasets, the training-length study's first."""
    names = [f"{env}-{kind}" for kind in KINDS for env in ENVS]
    return [CURVE_DATASET] + [n for n in names if n != CURVE_DATASET]


def model_steps(name: str, root: str = ROOT) -> tuple[int, int] | None:
    """(steps trained, steps planned by TT's schedule) of the committed model ``name``, or None."""
    folder = os.path.join(root, MODELS, name)
    try:
        with open(os.path.join(folder, "model.json"), encoding="utf-8") as f:
            steps = int(json.load(f)["metadata"]["steps"])
        with open(os.path.join(folder, "train.json"), encoding="utf-8") as f:
            planned = int(json.load(f)["schedule"]["total_steps"])
    except (OSError, KeyError, ValueError):
        return None
    return steps, planned


def result_files(name: str, planner: str, root: str = ROOT) -> list[str]:
    return sorted(glob.glob(os.path.join(root, RESULTS, f"{name}_{planner}_*.json")))


def next_command(progress: dict[str, PolicyProgress], root: str = ROOT) -> str:
    """The next device command of the campaign (carry .whl), stage by stage:

    1. policies: an unfinished env whose resumable run is committed first (so that one run's state at a time
       travels), then the one closest to its target;
    2. levels: an env with its policies done and no committed levels;
    3. tt: the first dataset (``dataset_names``' order) of an env with levels whose model is not committed;
    4. plan: the first committed model lacking a planner's results.
    """
    resumable = {env for env in ENVS if os.path.isfile(os.path.join(root, RUNS, f"{env}_run.tar.gz"))}
    todo = sorted((env for env in ENVS if not progress[env].done),
                  key=lambda env: (env not in resumable, -progress[env].best_return / progress[env].target))
    if todo:
        return f"{POLICY_CALLS[todo[0]]} bash benchmarks/campaign.sh"
    leveled = {env for env in ENVS if os.path.isfile(os.path.join(root, LEVELS, f"{env}_levels_results.json"))}
    if len(leveled) < len(ENVS):
        env = next(e for e in ENVS if e not in leveled)
        return f"STAGE=levels ENVS={env} bash benchmarks/campaign.sh"
    for name in dataset_names():
        if model_steps(name, root) is None:
            return f"STAGE=tt NAME={name} TT_BUDGET_S=420 bash benchmarks/campaign.sh"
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
    lines.append(f"  (the training-length study: plan with {CURVE_DATASET}'s model after each tt call, at ~10%, 30% "
                 "and 100% of its schedule, before the next call overwrites it)")
    lines.append(f"next: {next_command(progress, root)}")
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("status", "next", "pack", "unpack", "digest", "annotate", "curves"))
    parser.add_argument("paths", nargs="*",
                        help="pack: RUN_DIR OUT.tar.gz; unpack: ARCHIVE RUNS_DIR; digest: NAME DATASET.hdf5; "
                             "annotate: RESULT.json MODEL_DIR; curves: OUT.png (default: the campaign's "
                             "policies_curves.png)")
    parser.add_argument("--commit", default=os.environ.get("COMMIT", "unknown"), help="annotate: the commit run")
    parser.add_argument("--root", default=ROOT, help="the campaign's results folder")
    parser.add_argument("--no-state", action="store_true", help="pack: leave the saved state out (a finished run)")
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
        print(json.dumps({"name": args.paths[0], "sha256": digest,
                          "matches": "not recorded yet" if recorded is None else "yes"}))
    elif args.what == "annotate":
        print(json.dumps(annotate_result(*args.paths, commit=args.commit, root=args.root)))
    else:
        print(unpack_run(*args.paths))


if __name__ == "__main__":
    main()

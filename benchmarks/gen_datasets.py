"""Behaviour policies and D4RL-style datasets for hopper, walker2d and halfcheetah in MJX (the GPU script).

Per environment (each in its own try/except; results are written after every stage):

1. random level: uniform random actions, ``--eval-episodes`` episodes -> the random reference return;
2. train a behaviour policy (``--algo ppo`` by default: Brax's PPO, or ``sac``: ``wsts_jax.behavior.sac``),
   time-boxed by ``--budget-s``, a snapshot at every evaluation, in ``--train-physics`` (default ``gym-fast``:
   Gymnasium's model with MJX's solver iterations capped; the levels are then evaluated and the data generated in
   ``--physics``). With ``--algo sac --run-dir RUN_DIR``, a ``RUN_DIR/<env>/state/`` left by an earlier call (a
   call killed at a device time limit, or stopped by ``--budget-s``) is resumed: training continues from it;
3. levels as D4RL: expert = best snapshot, medium = the earlier snapshot closest to one third of the way from
   random to expert, medium-replay = snapshots from the first to the medium one;
4. evaluate medium and expert over ``--eval-episodes`` episodes (stochastic actions, as the data are made);
5. with ``--write-datasets``: generate random / medium / expert / medium-expert / medium-replay and write them
   as D4RL hdf5 files.

With ``--policies [DIR]`` steps 1-4 are skipped: the datasets are made from a policy tree (default: the policies
shipped in ``wsts_jax/assets/policies``) in the physics its ``reference_returns.json`` records.

Output under ``--out`` (small by default: at most 8 files come back from the GPU machine)::

    results.json                  device, per-env returns, choices, timings, dataset sizes
    <env>_policies.tar.gz         <env>/{expert,medium,replay/step_*}/ policy dirs + <env>/reference_returns.json,
                                  and snapshots/<env>/step_*/ (every snapshot of the training run)
    <env>_returns.png             episode-return histograms per level + the training curve
    datasets/<env>-<kind>-....hdf5  only with --write-datasets

    source benchmarks/gpu_env.sh && python3 -m benchmarks.gen_datasets --out $OUT
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tarfile
import tempfile
import time
import traceback

from benchmarks.common import device_info, write_json_atomic
from wsts_jax.behavior import (
    behaviour_policies,
    brax_policy,
    choose_levels,
    dataset_path,
    default_policy_root,
    evaluate_policy,
    generate_dataset,
    random_policy,
    train_behavior_policy,
    write_dataset,
)
from wsts_jax.behavior.sac import STATE_DIR, saved_step
from wsts_jax.behavior.train import load_run, save_snapshot
from wsts_jax.envs import make_env
from wsts_jax.io import atomic_path, save_png_atomic


def _plot(path: str, env_name: str, evals: dict, steps, curve) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_hist, ax_curve) = plt.subplots(1, 2, figsize=(11, 4))
    for level, ev in evals.items():
        ax_hist.hist(ev["returns"], bins=30, alpha=0.6, label=f"{level} ({ev['mean']:.0f} ± {ev['std']:.0f})")
    ax_hist.set_xlabel("episode return")
    ax_hist.set_ylabel("episodes")
    ax_hist.legend()
    ax_hist.set_title(f"{env_name}: returns per level")
    ax_curve.plot(steps, curve, marker=".")
    ax_curve.set_xlabel("training env steps")
    ax_curve.set_ylabel("evaluation return (the trainer's, in the training physics)")
    ax_curve.set_title("training")
    fig.tight_layout()
    save_png_atomic(fig, path, dpi=80)
    plt.close(fig)


def _tar(path: str, root: str, *names: str) -> None:
    with atomic_path(path, suffix=".tar.gz") as tmp, tarfile.open(tmp, "w:gz") as tar:
        for name in names:
            tar.add(os.path.join(root, name), arcname=name)


def run_env(env_name: str, args, results: dict, save) -> None:
    rec = results["envs"].setdefault(env_name, {"stages_s": {}})
    stages = rec["stages_s"]
    physics = None if env_name == "toy" else args.physics  # the toy (CPU smoke runs) is pure JAX
    env = make_env(env_name, physics)

    if args.train_only:  # the levels are evaluated later, from the run folder (--from-run), on any machine
        evals = {}
        rec["random"] = None
    else:
        t0 = time.perf_counter()
        rand = random_policy(env)
        evals = {"random": evaluate_policy(env, rand, args.eval_episodes, args.seed)}
        stages["eval_random"] = time.perf_counter() - t0
        rec["random"] = {k: v for k, v in evals["random"].items() if k != "returns"}
        save()

    t0 = time.perf_counter()
    if args.from_run:
        result = load_run(os.path.join(args.from_run, env_name))
    else:
        train_kwargs = {"num_timesteps": args.max_timesteps}
        if args.num_envs:
            train_kwargs["num_envs"] = args.num_envs
        train_kwargs.update(json.loads(args.train_kwargs))
        train_physics = None if env_name == "toy" else args.train_physics
        train_env = env if train_physics == physics else make_env(env_name, train_physics)
        run_dir = os.path.join(args.run_dir, env_name) if args.run_dir else None
        resume_step = saved_step(run_dir) if run_dir and args.algo == "sac" and os.path.isdir(run_dir) else None
        if resume_step is not None:
            print(f"[{env_name}] {run_dir}/{STATE_DIR} holds a saved SAC state: training continues from env step "
                  f"{resume_step}", flush=True)
        result = train_behavior_policy(env_name, train_physics, args.algo, train_kwargs, budget_s=args.budget_s,
                                       num_evals=args.num_evals, seed=args.seed, env=train_env, run_dir=run_dir,
                                       stop_return=args.stop_return)
        stages["train"] = time.perf_counter() - t0
        rec["resumed_from_step"] = resume_step
    rec["training"] = result.summary()
    save()
    if args.train_only:
        return

    choice = choose_levels(result.returns, evals["random"]["mean"])
    rec["choice"] = {"expert_step": result.snapshots[choice.expert].step,
                     "medium_step": result.snapshots[choice.medium].step,
                     "replay_steps": [result.snapshots[i].step for i in choice.replay],
                     "medium_target": choice.medium_target}
    t0 = time.perf_counter()
    level_policy = {}
    for level, idx in (("medium", choice.medium), ("expert", choice.expert)):
        snap = result.snapshots[idx]
        level_policy[level] = brax_policy(result.config, snap.tree, f"{args.algo}@step={snap.step}",
                                          {"step": snap.step, "brax_eval_return": snap.eval_return})
        evals[level] = evaluate_policy(env, level_policy[level], args.eval_episodes, args.seed + 1)
        rec[level] = {k: v for k, v in evals[level].items() if k != "returns"}
    stages["eval_levels"] = time.perf_counter() - t0
    refs = {"random": evals["random"]["mean"], "expert": evals["expert"]["mean"]}
    rec["reference_returns"] = refs
    save()

    # Policies (+ returns JSON) into one archive per env; the training curve and histograms into one PNG.
    with tempfile.TemporaryDirectory() as tmp:
        base = os.path.join(tmp, env_name)
        for level, idx in (("medium", choice.medium), ("expert", choice.expert)):
            save_snapshot(os.path.join(base, level), result, result.snapshots[idx], name=f"{env_name}-{level}")
        for i in choice.replay:
            snap = result.snapshots[i]
            save_snapshot(os.path.join(base, "replay", f"step_{snap.step}"), result, snap)
        write_json_atomic(os.path.join(base, "reference_returns.json"), {
            "env": env_name, "physics": env.physics, "algo": args.algo, "seed": args.seed,
            "eval_episodes": args.eval_episodes, "reference_returns": refs,
            "levels": {lvl: rec[lvl] for lvl in ("random", "medium", "expert")}, "choice": rec["choice"]})
        # Every snapshot as well (beside the policy tree, not in it), so that levels can be chosen again later.
        for snap in result.snapshots:
            save_snapshot(os.path.join(tmp, "snapshots", env_name, f"step_{snap.step}"), result, snap)
        _tar(os.path.join(args.out, f"{env_name}_policies.tar.gz"), tmp, env_name, "snapshots")
    _plot(os.path.join(args.out, f"{env_name}_returns.png"), env_name, evals,
          [s.step for s in result.snapshots], result.returns)
    save()

    if not args.write_datasets:
        return
    replay = [brax_policy(result.config, result.snapshots[i].tree, f"{args.algo}@step={result.snapshots[i].step}",
                          {"step": result.snapshots[i].step}) for i in choice.replay]
    plan = {"random": None, "medium": level_policy["medium"], "expert": level_policy["expert"],
            "medium-expert": (level_policy["medium"], level_policy["expert"]), "medium-replay": replay}
    write_datasets(env_name, env, plan, refs, args, rec, save)


def run_shipped(env_name: str, args, results: dict, save) -> None:
    """Datasets only, from a policy tree (``--policies``; the shipped one by default), in its recorded physics."""
    rec = results["envs"].setdefault(env_name, {"stages_s": {}})
    plan, refs, physics = {}, None, None
    for kind in args.kinds.split(","):
        plan[kind], refs, physics = behaviour_policies(args.policies, env_name, kind)
    env = make_env(env_name, physics or args.physics)
    rec.update(reference_returns=refs, policies=os.path.join(args.policies, env_name), physics=env.physics)
    write_datasets(env_name, env, plan, refs, args, rec, save)


def write_datasets(env_name: str, env, plan: dict, refs: dict, args, rec: dict, save) -> None:
    """Generate and write each of ``--kinds`` (``plan``: kind -> policy argument of ``generate_dataset``)."""
    sizes = {"random": args.n_random, "medium": args.n_medium, "expert": args.n_expert,
             "medium-expert": args.n_medium + args.n_expert, "medium-replay": args.n_replay}
    rec["datasets"] = {}
    for kind in args.kinds.split(","):
        n = sizes[kind]
        t0 = time.perf_counter()
        ds = generate_dataset(env_name, kind, plan[kind], n, args.seed, env.physics, n_streams=args.n_streams,
                              reference_returns=refs, env=env)
        gen_s = time.perf_counter() - t0
        path = write_dataset(dataset_path(os.path.join(args.out, "datasets"), env_name, kind, env.physics, n,
                                          args.seed), ds)
        attrs = ds.metadata["attrs"]
        rec["datasets"][kind] = {"path": os.path.relpath(path, args.out), "n_transitions": ds.n_transitions,
                                 "n_episodes": attrs["n_episodes"], "n_forced_timeouts": attrs["n_forced_timeouts"],
                                 "episode_return_mean": attrs["episode_return_mean"], "generate_s": gen_s,
                                 "write_s": time.perf_counter() - t0 - gen_s,
                                 "mb": os.path.getsize(path) / 2**20}
        rec["stages_s"][f"dataset_{kind}"] = time.perf_counter() - t0
        save()


def print_table(results: dict) -> None:
    print(f"\n{'env':<12} {'level':<8} {'mean ± std':>22} {'episodes':>8}  dataset sizes / seconds")
    for env_name, rec in results["envs"].items():
        sizes = {k: v["n_transitions"] for k, v in rec.get("datasets", {}).items()}
        for level in ("random", "medium", "expert"):
            if rec.get(level):  # --train-only records random as None
                ev = rec[level]
                print(f"{env_name:<12} {level:<8} {ev['mean']:>11.1f} ± {ev['std']:<8.1f} {ev['n_episodes']:>8}")
        if "error" in rec:
            print(f"{env_name:<12} ERROR {rec['error']}")
        print(f"{'':<12} datasets {sizes}")
        print(f"{'':<12} stages_s " + ", ".join(f"{k} {v:.1f}" for k, v in rec["stages_s"].items()))


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="output directory (the lead passes $OUT)")
    parser.add_argument("--envs", default="hopper,walker2d,halfcheetah")
    parser.add_argument("--physics", default="gym", choices=("gym", "gym-fast", "brax"),
                        help="physics of the levels' evaluations and of the datasets")
    parser.add_argument("--train-physics", default="gym-fast", choices=("gym", "gym-fast", "brax"),
                        help="physics the behaviour policy trains in (gym-fast: gym with MJX's solver capped)")
    parser.add_argument("--algo", default="ppo", choices=("ppo", "sac"))
    parser.add_argument("--budget-s", type=float, default=100.0, help="training wall-time box per env (compile incl.)")
    parser.add_argument("--stop-return", type=float, default=None,
                        help="stop training at the first evaluation whose mean return is at least this")
    parser.add_argument("--max-timesteps", type=int, default=20_000_000, help="Brax num_timesteps (upper bound)")
    parser.add_argument("--num-evals", type=int, default=41, help="Brax evaluations = snapshots")
    parser.add_argument("--num-envs", type=int, default=0, help="override the trainer's num_envs (0: defaults)")
    parser.add_argument("--train-kwargs", default="{}",
                        help='JSON overrides for Brax train, e.g. \'{"batch_size": 256}\'')
    parser.add_argument("--eval-episodes", type=int, default=128, help=">= 100 episodes per level")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write-datasets", action="store_true", help="also write the hdf5 datasets")
    parser.add_argument("--kinds", default="random,medium,expert,medium-expert,medium-replay")
    parser.add_argument("--n-medium", type=int, default=1_000_000)
    parser.add_argument("--n-expert", type=int, default=1_000_000)
    parser.add_argument("--n-random", type=int, default=1_000_000)
    parser.add_argument("--n-replay", type=int, default=300_000)
    parser.add_argument("--policies", nargs="?", const=default_policy_root(), default=None,
                        help="skip training: datasets from this policy tree (no value: the shipped policies)")
    parser.add_argument("--n-streams", type=int, default=None,
                        help="parallel envs in the dataset rollout (default: each runs >= one 1000-step episode)")
    parser.add_argument("--run-dir", default=None,
                        help="SAC: keep each env's checkpoints, progress log and full training state in RUN_DIR/<env>/ "
                             "as they happen, so that a killed run keeps its snapshots (see --from-run); when "
                             "RUN_DIR/<env>/state/ holds a state, training continues from it (same settings)")
    parser.add_argument("--train-only", action="store_true", help="train (into --run-dir) and stop: no levels")
    parser.add_argument("--from-run", default=None,
                        help="skip training: take the snapshots of FROM_RUN/<env>/ (a --run-dir of an earlier run, "
                             "killed or not) and go on with the levels")
    parser.add_argument("--deadline-s", type=float, default=450.0, help="start no new env after this many seconds")
    args = parser.parse_args()
    if args.eval_episodes < 100:
        parser.error("--eval-episodes must be >= 100 (D4RL-style reference returns)")
    if args.train_only and not (args.run_dir and args.algo == "sac"):
        parser.error("--train-only keeps its snapshots in --run-dir, which needs --algo sac")
    if args.from_run and (args.run_dir or args.train_only or args.policies):
        parser.error("--from-run takes an earlier run's snapshots: drop --run-dir, --train-only and --policies")

    start = time.perf_counter()
    os.makedirs(args.out, exist_ok=True)
    results = {"device": device_info(), "args": vars(args), "envs": {}}
    print(results["device"], flush=True)
    json_path = os.path.join(args.out, "results.json")

    def save():
        results["wall_s"] = time.perf_counter() - start
        write_json_atomic(json_path, results)

    for env_name in args.envs.split(","):
        if time.perf_counter() - start > args.deadline_s:
            results["envs"].setdefault(env_name, {"stages_s": {}})["error"] = "skipped: deadline reached"
            continue
        try:
            (run_shipped if args.policies else run_env)(env_name, args, results, save)
        except Exception as err:  # one env's failure must not lose the others
            traceback.print_exc()
            results["envs"].setdefault(env_name, {"stages_s": {}})["error"] = f"{type(err).__name__}: {err}"
        save()
    print_table(results)
    if shutil.which("nvidia-smi") is None:
        print("(no nvidia-smi: not a GPU machine)")


if __name__ == "__main__":
    main()

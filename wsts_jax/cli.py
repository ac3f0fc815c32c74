"""``wsts-jax``: one entry point with subcommands. It only parses configuration and calls library functions.

    wsts-jax demo                                   the whole pipeline on a built-in toy default (CPU, minutes)
    wsts-jax train --dataset D.hdf5 --out DIR       train TT's GPT (--preset hopper-medium, config overrides)
    wsts-jax evaluate --model DIR --planner wsts    MPC evaluation of EM-BS or WSTS for many seeds
    wsts-jax report RESULTS ...                     the paper's table and figures from result files or folders
    wsts-jax generate --env hopper --dataset medium D4RL-style datasets from MJX behaviour policies
    wsts-jax import-tt --checkpoint DIR ...         import a released Trajectory Transformer
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import math
import re
import sys
import time
import typing

from wsts_jax import configs
from wsts_jax.configs import DataConfig, EvalConfig, ModelConfig, PlannerConfig, TrainConfig
from wsts_jax.errors import ConfigError, InputError
from wsts_jax.io import check_writable

_FIELD = re.compile(r"^\s+(\w+):[^#]*(?:#\s*(.+))?$")
_COMMENT = re.compile(r"^\s*#\s?(.*)$")

#: Config fields whose flag is not ``--<prefix><field>``: the one place a flag is renamed (``flag_name``).
RENAMED_FLAGS = {("EvalConfig", "n_seeds"): "--seeds"}


def flag_name(cls, field: str, prefix: str = "") -> str:
    """The flag that sets ``cls.field``: ``--<prefix><field with dashes>`` unless :data:`RENAMED_FLAGS` says."""
    return RENAMED_FLAGS.get((cls.__name__, field), "--" + prefix + field.replace("_", "-"))


def _field_help(cls) -> dict[str, str]:
    """Each field's comment in the config's source becomes its ``--help`` text: the comment after the field, or
    else the comment lines just above it."""
    helps, above = {}, []
    for line in inspect.getsource(cls).splitlines():
        comment, field = _COMMENT.match(line), _FIELD.match(line)
        if comment:
            above.append(comment.group(1).strip())
            continue
        if field and (field.group(2) or above):
            helps[field.group(1)] = (field.group(2) or " ".join(above)).strip()
        above = []
    return helps


def _parse_value(text: str, annotation):
    if text.lower() in ("none", "null"):
        return None
    if typing.get_origin(annotation) is tuple:
        return tuple(float(x) for x in text.split(","))
    kinds = [a for a in typing.get_args(annotation) if a is not type(None)] or [annotation]
    for kind in kinds:
        if kind is bool or kind == "bool":
            return text.lower() in ("1", "true", "yes")
        for cast in (int, float):
            if kind is cast or kind == cast.__name__:
                return cast(text)
    return text


def _value_parser(annotation):
    """``_parse_value`` for one field type, named after it (argparse says "invalid int value: '2.5'")."""

    def parse(text: str):
        return _parse_value(text, annotation)

    parse.__name__ = getattr(annotation, "__name__", None) or str(annotation).replace("typing.", "")
    return parse


def add_config_args(parser: argparse.ArgumentParser, cls, prefix: str = "", skip: tuple[str, ...] = ()) -> None:
    """One option per dataclass field, named by :func:`flag_name`, its help the field's comment (default: the
    preset's value)."""
    hints = typing.get_type_hints(cls)
    helps = _field_help(cls)
    group = parser.add_argument_group(f"{cls.__name__} overrides")
    for field in dataclasses.fields(cls):
        if field.name in skip:
            continue
        group.add_argument(flag_name(cls, field.name, prefix), dest=prefix.replace("-", "_") + field.name,
                           default=argparse.SUPPRESS, metavar="V",
                           type=_value_parser(hints[field.name]),
                           help=f"{helps.get(field.name, '')} (default {field.default!r})".replace("%", "%%"))


def config_from_args(cls, args: argparse.Namespace, base=None, prefix: str = "", **given):
    """``base`` (default ``cls()``) with the fields whose flags ``args`` holds, and ``given`` (fields the command
    took from other flags). A bad value is an InputError that names the flag (:func:`flag_name`) where the
    user set the field, and the config field where a preset or default did."""
    base = base if base is not None else cls()
    overrides = {}  # only flags actually given (absent flags are suppressed); "none" sets None
    for field in dataclasses.fields(cls):
        dest = prefix.replace("-", "_") + field.name
        if hasattr(args, dest):
            overrides[field.name] = getattr(args, dest)
    overrides |= given
    try:
        return dataclasses.replace(base, **overrides)
    except ConfigError as err:
        flags = {f: flag_name(cls, f, prefix) for f in err.fields if f in overrides}
        if not flags:
            raise
        raise InputError(err.describe(flags)) from None


# ---- subcommands ----------------------------------------------------------------------------------------------


def cmd_demo(args) -> int:
    from wsts_jax.demo import run_demo

    run_demo(args.out, args.preset)
    return 0


def cmd_train(args) -> int:
    from wsts_jax.sharding import initialize_distributed
    from wsts_jax.training.loop import train

    initialize_distributed()  # before any other JAX call (multi-host runs)
    model_base = configs.model_preset(args.preset) if args.preset else ModelConfig()
    train_base = configs.train_preset(args.preset) if args.preset else TrainConfig()
    data_cfg = config_from_args(DataConfig, args, prefix="data-")
    model_cfg = config_from_args(ModelConfig, args, model_base, prefix="model-")
    train_cfg = config_from_args(TrainConfig, args, train_base, prefix="train-")
    args.devices = args.devices or None
    train(args.dataset, args.out, data_cfg, model_cfg, train_cfg, progress=not args.no_progress,
          stop_after=args.stop_after, time_budget_s=args.time_budget_s, n_devices=args.devices,
          params_dtype=args.params_dtype, **parse_export_at(args.export_at))
    return 0


def parse_export_at(text: str | None) -> dict:
    """``--export-at``: ``"18400"`` -> ``{"export_at": 18400}``, ``"10%"`` -> ``{"export_fraction": 0.1}``."""
    if text is None:
        return {}
    try:
        if text.endswith("%"):
            fraction = float(text[:-1]) / 100
            if 0 < fraction <= 1:
                return {"export_fraction": fraction}
        elif int(text) >= 1:
            return {"export_at": int(text)}
    except ValueError:
        pass
    raise InputError(f"--export-at {text!r}: expected a step >= 1 or a percentage of the schedule in (0, 100]%")


def parse_floats(flag: str, text: str, count: int | None = None, minimum: float | None = None) -> list[float]:
    """``"0.1,1"`` -> ``[0.1, 1.0]``; an InputError naming ``flag`` for junk, a wrong count or a value below
    ``minimum``."""
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise InputError(f"{flag}: expected comma-separated numbers, got {text!r}") from None
    if count is not None and len(values) != count:
        raise InputError(f"{flag}: expected {count} comma-separated numbers, got {len(values)} in {text!r}")
    if not all(math.isfinite(v) for v in values):
        raise InputError(f"{flag}: expected finite numbers, got {text!r}")
    if minimum is not None and any(v < minimum for v in values):
        raise InputError(f"{flag}: every value must be >= {minimum:g}, got {text!r}")
    return values


def cmd_evaluate(args) -> int:
    import json

    from wsts_jax.evaluation.evaluate import evaluate
    from wsts_jax.model.checkpoint import load_model, read_model_json
    from wsts_jax.sharding import initialize_distributed

    metadata = read_model_json(args.model).get("metadata", {})  # before any flag is checked: the env may come from it
    trained_on = configs.env_of_dataset(metadata.get("env_name"))
    if args.preset:
        env, _ = configs.split_dataset_name(args.preset)
        if args.env and args.env != env:
            raise InputError(f"--preset {args.preset} is env {env!r}, but --env {args.env!r} was given")
        planner_base = configs.planner_preset(args.preset, args.planner)
    else:
        env = args.env or trained_on
        planner_base = PlannerConfig(method=args.planner)
    if env is None:
        raise InputError(f"--model {args.model}: its model.json does not say which env it was trained in "
                         f"(metadata env_name {metadata.get('env_name')!r}); give --env or --preset "
                         "(e.g. hopper-medium)")
    if trained_on is not None and trained_on != env:
        raise InputError(f"--model {args.model} was trained on {metadata.get('env_name')!r} ({trained_on}), "
                         f"not on env {env!r}")
    planner_cfg = config_from_args(PlannerConfig, args, planner_base, prefix="plan-", method=args.planner)
    physics = args.physics or ("none" if env == "toy" else EvalConfig().physics)
    if physics.lower() in ("none", "jax"):  # the toy's only physics; any other env names its own
        if env != "toy":
            raise InputError(f"--physics {physics}: env {env!r} runs in MJX: gym, gym-fast or brax")
        physics = None
    eval_cfg = config_from_args(EvalConfig, args, env=env, physics=physics)
    ref = tuple(parse_floats("--ref-returns", args.ref_returns, count=2)) if args.ref_returns else None
    if ref is not None and ref[0] == ref[1]:
        raise InputError(f"--ref-returns: the random and expert returns must differ, got {args.ref_returns!r}")
    deltas = parse_floats("--deltas", args.deltas, minimum=0.0) if args.deltas else None
    if deltas and len(set(deltas)) != len(deltas):
        raise InputError(f"--deltas: a delta appears twice in {args.deltas!r}")
    if deltas and args.planner == "embs":
        raise InputError("--deltas applies to --planner wsts only (EM-BS has no risk aversion)")
    if args.time_budget_s is not None and not args.time_budget_s >= 0:
        raise InputError(f"--time-budget-s must be >= 0 seconds, got {args.time_budget_s}")
    check_writable(args.out)
    initialize_distributed()  # before any other JAX call (multi-host runs)
    model = load_model(args.model)
    if args.uncalibrated:  # TT's planner reads the raw softmax (temperature 1), whatever calibration found
        model = dataclasses.replace(model, temperature=1.0)
    dataset = args.dataset_name or args.preset or model.metadata.get("env_name")
    if ref is None and model.metadata.get("reference_returns"):
        ref = tuple(model.metadata["reference_returns"])
    results = evaluate(model, planner_cfg, eval_cfg, args.out, dataset=dataset, deltas=deltas, ref_returns=ref,
                       progress=not args.no_progress, n_devices=args.devices, force=args.force,
                       time_budget_s=args.time_budget_s)
    for r in results:
        scores = [s["score"] for s in r["seeds"]]
        print(json.dumps({"dataset": r["dataset"], "planner": r["planner"], "delta": r["delta"],
                          "mean_score": sum(scores) / len(scores), "n": len(scores)}))
    return 0


def cmd_report(args) -> int:
    from wsts_jax.evaluation.report import load_results, results_table, write_report

    if args.reps < 1:
        raise InputError(f"--reps must be >= 1 (bootstrap resamples), got {args.reps}")
    deltas = {}
    for item in args.delta or []:
        dataset, _, value = item.partition("=")
        try:
            delta = float(value)
        except ValueError:  # also no "=" at all (value "")
            delta = math.nan
        if not dataset or not math.isfinite(delta):
            raise InputError(f"--delta {item!r}: expected DATASET=DELTA with a finite number, e.g. hopper-medium=0.5")
        deltas[dataset] = delta
    results = load_results(args.results, note=lambda message: print(f"report: note: {message}", file=sys.stderr))
    print(results_table(results, deltas or None))
    if args.out:
        paths = write_report(results, args.out, deltas=deltas or None, reps=args.reps)
        print("\n".join(f"{k}: {v}" for k, v in paths.items()))
    return 0


def cmd_generate(args) -> int:
    import os

    from wsts_jax.behavior import KINDS, behaviour_policies, default_policy_root, generate_dataset, write_dataset
    from wsts_jax.io import DETERMINISTIC_XLA_FLAG, file_digest, request_deterministic_xla

    if args.dataset not in KINDS:
        raise InputError(f"--dataset must be one of {KINDS}, got {args.dataset!r}")
    if args.env == "toy" and args.dataset != "random" and not args.policies:
        raise InputError(f"--env toy --dataset {args.dataset}: the shipped behaviour policies are for "
                         f"{', '.join(configs.D4RL_ENVS)}; for the toy use --dataset random, or --policies DIR "
                         "(toy policies from benchmarks/gen_datasets.py); `wsts-jax demo` writes a mixed-quality "
                         "toy dataset (<out>/toy-mixed.hdf5)")
    if args.n is not None and args.n < 1:
        raise InputError(f"--n must be >= 1 (transitions), got {args.n}")
    if args.env == "toy" and args.physics not in (None, "none"):
        raise InputError(f"--physics {args.physics!r}: the toy env has one physics; leave --physics out")
    check_writable(args.out)
    if os.path.exists(args.out) and not args.force:
        print(f"{args.out} exists (generated once; --force to regenerate)")
        return 0
    # The same command must give the same file (its sha256): on a GPU only with XLA's deterministic scatters.
    if not request_deterministic_xla():
        print(f"generate: note: {DETERMINISTIC_XLA_FLAG} is not in effect (JAX started first, or XLA_FLAGS sets it "
              "otherwise); on a GPU the file may differ from run to run", file=sys.stderr)
    policy, refs, recorded_physics = behaviour_policies(args.policies or default_policy_root(), args.env,
                                                        args.dataset)
    # The reference returns were measured in the policies' own physics: use it unless told otherwise.
    physics = args.physics or recorded_physics or "gym"
    if recorded_physics and physics != recorded_physics:
        print(f"generate: note: the reference returns were measured in physics {recorded_physics!r}, "
              f"the data is made in {physics!r}")
    n = args.n if args.n is not None else configs.d4rl_size(args.env, args.dataset)
    where = "" if args.env == "toy" else f" ({physics} physics)"
    print(f"generate: {n} transitions of {args.env}-{args.dataset}{where} in one compiled rollout; "
          "no progress until it ends (minutes on a CPU for D4RL's sizes)", flush=True)
    start = time.perf_counter()
    dataset = generate_dataset(args.env, args.dataset, policy, n, args.seed, physics, reference_returns=refs)
    write_dataset(args.out, dataset, {"ref_physics": recorded_physics} if refs and recorded_physics else None)
    print(f"generate: wrote {args.out} in {time.perf_counter() - start:.0f} s, sha256 {file_digest(args.out)}")
    print(dataset.summary())
    return 0


def cmd_import_tt(args) -> int:
    from wsts_jax.model.tt_import import import_tt

    model = import_tt(args.checkpoint, args.dataset, args.out, epoch=args.epoch)
    print(f"imported {args.checkpoint} -> {args.out}: {model.config}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="wsts-jax", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--no-compile-cache", action="store_true",
                        help="do not use JAX's persistent compilation cache (default: on, in "
                             "$JAX_COMPILATION_CACHE_DIR or ~/.cache/wsts-jax/jax)")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="the whole pipeline on a built-in toy default")
    p.add_argument("--out", default="wsts-demo", help="output directory (default wsts-demo)")
    p.add_argument("--preset", default="small", choices=["small", "large"],
                   help="small: 2-core CPU in minutes; large: meant for a GPU")
    p.set_defaults(fn=cmd_demo)

    p = sub.add_parser("train", help="train TT's GPT on an offline dataset")
    p.add_argument("--dataset", required=True, help="D4RL hdf5 file or Minari dataset directory")
    p.add_argument("--out", required=True, help="output directory (resumes if it holds a checkpoint)")
    p.add_argument("--preset", help="D4RL dataset preset, e.g. hopper-medium-replay (TT's epochs and sizes)")
    p.add_argument("--stop-after", type=int, help="checkpoint and stop after this many steps (resumable)")
    p.add_argument("--time-budget-s", type=float, help="end training early after this wall time, then export")
    p.add_argument("--export-at", metavar="STEP|PCT%",
                   help="end training at this step or percentage of the schedule (e.g. 10%%), then export; the "
                        "schedule stays the full run's, so a later call without it goes on (a training-length study)")
    p.add_argument("--devices", type=int, default=1, help="data parallelism over this many devices (0: all)")
    p.add_argument("--params-dtype", choices=configs.PARAMS_DTYPES, default=None,
                   help="export the weights rounded to this dtype (bfloat16: half the bytes; the calibration is "
                        "the rounded model's, calibration.json also records the float32 NLL)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_args(p, DataConfig, prefix="data-")
    add_config_args(p, ModelConfig, prefix="model-", skip=("obs_dim", "act_dim", "n_bins", "seq_transitions"))
    add_config_args(p, TrainConfig, prefix="train-")
    p.set_defaults(fn=cmd_train)

    p = sub.add_parser("evaluate", help="MPC evaluation of a planner for many seeds")
    p.add_argument("--model", required=True, help="model directory (train or import-tt output)")
    p.add_argument("--planner", choices=["embs", "wsts"], default="wsts",
                   help="embs: TT's beam search (EM-BS, the baseline); wsts: Wall Street Tree Search, the risk-aware "
                        "planner (default)")
    p.add_argument("--preset", help="D4RL dataset name: sets env, TT's planning config and the paper's delta")
    p.add_argument("--env", help="hopper, walker2d, halfcheetah or toy (default: the preset's, else the env the "
                                 "model's training data came from, as its model.json records)")
    p.add_argument("--physics", default=None,
                   help="gym (Gymnasium XML in MJX, the default for hopper/walker2d/halfcheetah), gym-fast (the "
                        "same, solver capped) or brax; none for the toy (its default)")
    p.add_argument("--deltas", help="comma-separated WSTS deltas to sweep (vmapped)")
    p.add_argument("--uncalibrated", action="store_true",
                   help="plan with the raw softmax (temperature 1, as TT does) instead of the model's calibrated "
                        "temperature; the result files record the temperature used")
    p.add_argument("--ref-returns", metavar="=RANDOM,EXPERT",
                   help="random and expert returns for normalized scores (default: the model's, else D4RL's; "
                        "needed for the toy; write --ref-returns=-20.3,3234.3 when RANDOM is negative)")
    p.add_argument("--dataset-name", help="dataset name recorded in the results")
    p.add_argument("--out", required=True, help="result JSON (resumes from the state in <out>.state/)")
    p.add_argument("--devices", type=int, help="spread seeds x deltas over this many devices (default: all)")
    p.add_argument("--time-budget-s", type=float,
                   help="stop, resumably, where one more chunk (as long as the last) would end later than this "
                        "long after the start (compile included); the same command again goes on from "
                        "<out>.state/")
    p.add_argument("--force", action="store_true",
                   help="recompute even if --out already holds a complete result of these settings and model, "
                        "and replace a complete result of other settings (without --force: an error naming them)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_args(p, EvalConfig, skip=("env", "physics"))  # --seeds, --seed, --max-steps, --chunk-steps
    add_config_args(p, PlannerConfig, prefix="plan-", skip=("method",))
    p.set_defaults(fn=cmd_evaluate)

    p = sub.add_parser("report", help="table and figures from result files")
    p.add_argument("results", nargs="+", metavar="RESULTS",
                   help="result JSON files (evaluate --out), or folders: every result JSON under a folder is read "
                        "(recursively); other JSON files there (a report's aggregate_ci.json, a model.json) are "
                        "skipped with a note")
    p.add_argument("--out", help="directory for table.md and the PNG figures")
    p.add_argument("--reps", type=int, default=50000, help="bootstrap resamples")
    p.add_argument("--delta", action="append", metavar="DATASET=DELTA",
                   help="the WSTS delta to show for DATASET when several were evaluated (repeatable; default: "
                        "the paper's delta, else the best mean, flagged as chosen after the scores)")
    p.set_defaults(fn=cmd_report)

    p = sub.add_parser("generate", help="generate a D4RL-style dataset in MJX")
    p.add_argument("--env", required=True, choices=["hopper", "walker2d", "halfcheetah", "toy"],
                   help="environment; toy: --dataset random only, unless --policies holds toy policies")
    p.add_argument("--dataset", required=True, help="random, medium, medium-replay, medium-expert or expert")
    p.add_argument("--out", required=True, help="hdf5 path")
    p.add_argument("--n", type=int, default=None, help="transitions (default: D4RL's size)")
    p.add_argument("--seed", type=int, default=0, help="seed of the rollouts (policy noise, resets)")
    p.add_argument("--physics", default=None,
                   help="gym, gym-fast or brax (default: the physics the policies' reference returns were measured in)")
    p.add_argument("--policies", help="behaviour-policy tree (default: the policies shipped in the package)")
    p.add_argument("--force", action="store_true", help="regenerate even if --out exists")
    p.set_defaults(fn=cmd_generate)

    p = sub.add_parser("import-tt", help="import a released Trajectory Transformer checkpoint")
    p.add_argument("--checkpoint", required=True, help="TT release dir with state_<epoch>.pt and args.json")
    p.add_argument("--dataset", required=True, help="the D4RL hdf5 the model was trained on")
    p.add_argument("--out", required=True, help="output model directory")
    p.add_argument("--epoch", type=int, help="epoch to import (default: the newest)")
    p.set_defaults(fn=cmd_import_tt)
    return parser


#: Errors in the user's input, not bugs: printed as one line (WSTS_JAX_TRACEBACK=1 for the traceback). Anything
#: else keeps its traceback.
USER_ERRORS = (InputError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError)


def main(argv: list[str] | None = None) -> int:
    import os

    args = build_parser().parse_args(argv)
    if not args.no_compile_cache:
        from wsts_jax.compile_cache import enable_compile_cache

        enable_compile_cache()
    try:
        return args.fn(args)
    except USER_ERRORS as e:
        if os.environ.get("WSTS_JAX_TRACEBACK"):
            raise
        message = " ".join(str(e).split())  # one line, whatever the message holds
        print(f"wsts-jax {args.command}: error: {message} (WSTS_JAX_TRACEBACK=1 shows where)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

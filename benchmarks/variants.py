"""Issue 34's table: EM-BS and the WSTS variants on the same campaign models, 15 seeds each, and their latency.

The variants, all at the dataset's paper delta (``WSTS_DELTA``), each one ``evaluate`` of 15 seeds x 1000 steps:

=====================  ======================================================================================
``embs``               EM-BS (TT's beam search)
``wsts``               WSTS: diagonal covariance, the tokens' variances, executing the highest-mean candidate
``wsts-tree``          the same with the tree covariance (``--plan-covariance tree``)
``wsts-semivariance``  the same with the tokens' lower semivariances (``--plan-risk semivariance``)
``wsts-weight``        diagonal, executing the largest portfolio weight (``--plan-execute weight``)
=====================  ======================================================================================

A result is classified by its own record (``planner``, ``delta``, ``planner_config``), not by its file name, and
results are grouped by the model's digest, so the campaign's and the study's own files count where they plan the
same model with the same settings. The variants' runs land in ``benchmarks/results/campaign_variants/`` (their
tags start with ``var-``: ``python -m benchmarks.campaign land`` puts them there).

    python -m benchmarks.variants status                  # the table so far and the next device command
    python -m benchmarks.variants table                   # the markdown table (RESULTS.md)
    python -m benchmarks.variants latency --out V.json    # on a GPU: bench_planning at 15 contexts, per variant
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import subprocess
import sys
from dataclasses import dataclass

from benchmarks.campaign import MODELS, RESULTS, ROOT, STUDY_RUN1, study_dir, variants_dir

#: The repository's root: the device runs campaign.sh there, so a model's path in a command is relative to it.
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: variant -> (planner, the planner_config fields that differ from the defaults, campaign.sh settings)
VARIANTS: dict[str, tuple[str, dict[str, str], str]] = {
    "embs": ("embs", {}, "PLANNER=embs TAG=var-embs"),
    "wsts": ("wsts", {}, "PLANNER=wsts TAG=var-wsts"),
    "wsts-tree": ("wsts", {"covariance": "tree"}, 'PLANNER=wsts TAG=var-tree EVAL_FLAGS="--plan-covariance tree"'),
    "wsts-semivariance": ("wsts", {"risk": "semivariance"},
                          'PLANNER=wsts TAG=var-semivariance EVAL_FLAGS="--plan-risk semivariance"'),
    "wsts-weight": ("wsts", {"execute": "weight"}, 'PLANNER=wsts TAG=var-weight EVAL_FLAGS="--plan-execute weight"'),
}
#: The planner_config fields a variant may change, and their defaults (the ``wsts`` row).
DEFAULTS = {"covariance": "diagonal", "risk": "variance", "execute": "mean"}
#: The search's own fields, which every variant leaves at the dataset's TT planning config (``planner_preset``);
#: the kernels' and dtypes' fields are not among them (they plan the same search).
SEARCH_FIELDS = ("horizon", "beam_width", "n_expand", "cdf_act", "k_act", "temperature", "context_transitions",
                 "discount")
#: One model per env (issue 34: "three campaign models, one per env"): each env's medium-replay dataset, planned with
#: whichever of its committed models has the most variants measured (the study's first-run model first on a tie: a
#: model that no longer trains, where the campaign's own goes on training and changes).
DATASETS = ("halfcheetah-medium-replay", "walker2d-medium-replay", "hopper-medium-replay")
#: bench_planning's latency at 15 contexts per variant (random weights at TT's size, each dataset's planning
#: config); the execute rule costs nothing, so wsts-weight is wsts's latency.
LATENCY_FLAGS = {"embs": ["--methods", "embs"], "wsts": ["--methods", "wsts"],
                 "wsts-tree": ["--methods", "wsts", "--covariance", "tree"],
                 "wsts-semivariance": ["--methods", "wsts", "--risk", "semivariance"]}


def classify(result: dict) -> str | None:
    """The variant a result file is (:data:`VARIANTS`), or None: another delta than the paper's, a complete-less
    run, or settings no variant has."""
    from wsts_jax.configs import WSTS_DELTA, planner_preset

    if not result.get("complete", True) or result.get("dataset") not in WSTS_DELTA:
        return None
    planner, cfg = result.get("planner"), result.get("planner_config", {})
    preset = dataclasses.asdict(planner_preset(result["dataset"], planner if planner in ("embs", "wsts") else "wsts"))
    if any(cfg.get(k, preset[k]) != preset[k] for k in SEARCH_FIELDS):
        return None  # another search than the dataset's TT config (a beam width, a horizon, ...)
    if planner == "embs":
        return "embs"
    if planner != "wsts" or result.get("delta") != WSTS_DELTA[result["dataset"]]:
        return None
    changed = {k: cfg.get(k, v) for k, v in DEFAULTS.items() if cfg.get(k, v) != v}
    return next((name for name, (p, fields, _) in VARIANTS.items() if p == "wsts" and fields == changed), None)


@dataclass(frozen=True)
class Cell:
    """One variant's score on one model: mean and standard error over the seeds, the distinct beams kept."""

    mean: float
    stderr: float
    seeds: int
    distinct_beams: float | None
    path: str


@dataclass(frozen=True)
class Row:
    """One model's variants (``cells``: variant -> :class:`Cell`)."""

    dataset: str
    model_digest: str
    model_steps: int | None
    planned_steps: int | None
    device: str | None
    cells: dict[str, Cell]


def result_paths(root: str = ROOT) -> list[str]:
    """Every result file of the campaign, its study and its variants' runs."""
    folders = (os.path.join(root, RESULTS), study_dir(root), variants_dir(root))
    return sorted(p for folder in folders for p in glob.glob(os.path.join(folder, "*.json")))


def rows(root: str = ROOT) -> list[Row]:
    """The table's rows: one per model digest with at least one variant's result, in :data:`DATASETS`' order
    (then by training steps); a variant measured twice on one model keeps the file that sorts first."""
    import numpy as np

    from wsts_jax.evaluation.stats import mean_and_stderr

    found: dict[str, dict] = {}
    for path in result_paths(root):
        with open(path, encoding="utf-8") as f:
            result = json.load(f)
        variant = classify(result)
        if variant is None or "model_digest" not in result:
            continue
        row = found.setdefault(result["model_digest"], {"dataset": result["dataset"], "cells": {},
                                                        "campaign": result.get("campaign", {}),
                                                        "device": result.get("device")})
        if variant in row["cells"]:
            continue
        scores = [s["score"] for s in result["seeds"]]
        beams = [s["plan/mean_distinct_beams"] for s in result["seeds"] if "plan/mean_distinct_beams" in s]
        mean, se = mean_and_stderr(scores)
        row["cells"][variant] = Cell(mean, se, len(scores), float(np.mean(beams)) if beams else None,
                                     os.path.relpath(path, os.path.dirname(os.path.normpath(root))))
    order = {name: i for i, name in enumerate(DATASETS)}
    out = [Row(r["dataset"], digest, r["campaign"].get("model_steps"), r["campaign"].get("model_planned_steps"),
               r["device"], r["cells"]) for digest, r in found.items()]
    return sorted(out, key=lambda r: (order.get(r.dataset, len(order)), r.dataset, r.model_steps or 0))


def table(root: str = ROOT) -> str:
    """The markdown table: a row per model, a column per variant (mean ± s.e., distinct beams of B)."""
    names = list(VARIANTS)
    lines = ["| dataset (model steps; model digest) | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for row in rows(root):
        steps = f"{row.model_steps:,} of {row.planned_steps:,}" if row.model_steps and row.planned_steps else "?"
        cells = []
        for name in names:
            c = row.cells.get(name)
            cells.append("–" if c is None else f"{c.mean:.1f} ± {c.stderr:.1f}" + (
                f" ({c.distinct_beams:.1f} beams)" if c.distinct_beams is not None else ""))
        lines.append(f"| {row.dataset} ({steps}; {row.model_digest[:8]}) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def variant_model(dataset: str, root: str = ROOT, measured: dict[str, dict] | None = None) -> tuple[str, str] | None:
    """(model folder, model digest) issue 34's runs plan for ``dataset``, or None: of the study's first-run model
    and the campaign's, the one with the most variants in ``measured`` (model digest -> cells), the first on a
    tie."""
    from wsts_jax.evaluation.evaluate import model_digest
    from wsts_jax.model.checkpoint import load_model

    measured = {row.model_digest: row.cells for row in rows(root)} if measured is None else measured
    best = None
    for folder in (os.path.join(study_dir(root), MODELS, dataset + STUDY_RUN1), os.path.join(root, MODELS, dataset)):
        if os.path.isfile(os.path.join(folder, "model.json")):
            digest = model_digest(load_model(folder))
            if best is None or len(measured.get(digest, {})) > len(measured.get(best[1], {})):
                best = (folder, digest)
    return best


def next_command(root: str = ROOT) -> str | None:
    """The next device command of issue 34's table: the first dataset whose model lacks a variant's result."""
    have = {row.model_digest: row.cells for row in rows(root)}
    for dataset in DATASETS:
        chosen = variant_model(dataset, root, have)
        if chosen is None:
            continue
        model, digest = chosen
        cells = have.get(digest, {})
        for name, (_, _, settings) in VARIANTS.items():
            if name not in cells:
                return (f"COMMIT=$(git rev-parse HEAD) STAGE=plan NAME={dataset} MODEL={os.path.relpath(model, REPO)} "
                        f"{settings} bash benchmarks/campaign.sh")
    return None


def latency(out: str, datasets: list[str], batch: int = 15, repeats: int = 5) -> dict:
    """bench_planning per variant and dataset config, one process each (compile apart); written to ``out`` as it
    goes."""
    from benchmarks.common import device_info, write_json_atomic

    record = {"device": device_info(), "batch": batch, "cases": []}
    for dataset in datasets:
        for name, flags in LATENCY_FLAGS.items():
            part = f"{out}.{dataset}.{name}.json"
            cmd = [sys.executable, "-m", "benchmarks.bench_planning", "--configs", dataset, *flags,
                   "--batches", str(batch), "--naive-batches=", "--repeats", str(repeats), "--out", part]
            print(" ".join(cmd), flush=True)
            subprocess.run(cmd, check=True)
            with open(part, encoding="utf-8") as f:
                record["cases"] += [{**c, "variant": name, "dataset": dataset} for c in json.load(f)["cases"]]
            os.remove(part)
            write_json_atomic(out, record)
    return record


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("status", "table", "latency"))
    parser.add_argument("--root", default=ROOT, help="the campaign's results folder")
    parser.add_argument("--out", help="latency: the JSON to write")
    parser.add_argument("--datasets", default=",".join(DATASETS), help="latency: planning configs")
    args = parser.parse_args(argv)
    if args.what == "latency":
        if not args.out:
            parser.error("latency needs --out")
        latency(args.out, args.datasets.split(","))
        return
    print(table(args.root))
    if args.what == "status":
        print(f"next: {next_command(args.root) or 'every model has every variant'}")


if __name__ == "__main__":
    main()

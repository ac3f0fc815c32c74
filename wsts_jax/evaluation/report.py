"""Results files, the paper's Table 1, and a report directory with the table and figures.

A result file is JSON, one (dataset, planner, delta) evaluation::

    {"dataset": "hopper-medium", "env": "hopper", "planner": "wsts" | "embs", "delta": 1.0 | null,
     "seeds": [{"seed": 0, "return": 3101.2, "score": 95.9, "length": 1000, ...}, ...],
     "device": "NVIDIA H100 80GB HBM3", ...}

Extra keys are kept. ``score`` is the D4RL normalized score (``stats.normalized_score``).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from wsts_jax.configs import (
    PAPER_TABLE1,
    PLANNER_COMPUTE_FIELDS,
    WSTS_DELTA,
    EvalConfig,
    PlannerConfig,
    json_changes,
    to_dict,
)
from wsts_jax.errors import InputError
from wsts_jax.evaluation import plots, stats
from wsts_jax.io import write_json_atomic, write_text_atomic

REQUIRED_KEYS = ("dataset", "env", "planner", "delta", "seeds", "device")
REQUIRED_SEED_KEYS = ("seed", "return", "score", "length")
PLANNERS = ("embs", "wsts")
#: Row order of the paper's Table 1: dataset kind, then env (alphabetical).
DATASET_KIND_ORDER = ("medium-replay", "medium", "medium-expert")


def validate_result(result: Mapping, source: str = "<result>") -> dict:
    """Check one result dict; raise ValueError naming ``source`` and the offending key."""
    if not isinstance(result, Mapping):
        raise InputError(f"{source}: expected a JSON object, got {type(result).__name__}")
    for key in REQUIRED_KEYS:
        if key not in result:
            raise InputError(f"{source}: missing key {key!r}")
    if result["planner"] not in PLANNERS:
        raise InputError(f"{source}: key 'planner' must be one of {PLANNERS}, got {result['planner']!r}")
    for key in ("dataset", "env"):
        if not isinstance(result[key], str) or not result[key]:
            raise InputError(f"{source}: key {key!r} must be a non-empty string, got {result[key]!r}")
    delta = result["delta"]
    if delta is not None and (isinstance(delta, bool) or not isinstance(delta, int | float)
                              or not math.isfinite(delta)):
        raise InputError(f"{source}: key 'delta' must be a finite number or null, got {delta!r}")
    seeds = result["seeds"]
    if not isinstance(seeds, list) or not seeds:
        raise InputError(f"{source}: key 'seeds' must be a non-empty list")
    for i, s in enumerate(seeds):
        for key in REQUIRED_SEED_KEYS:
            if not isinstance(s, Mapping) or key not in s:
                raise InputError(f"{source}: seeds[{i}] missing key {key!r}")
            value = s[key]
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise InputError(f"{source}: seeds[{i}][{key!r}] must be a finite number, got {value!r}")
    seed_ids = [s["seed"] for s in seeds]
    repeated = sorted({x for x in seed_ids if seed_ids.count(x) > 1})
    if repeated:
        raise InputError(f"{source}: key 'seeds' lists seed(s) {repeated} more than once; each seed is one episode")
    return dict(result)


def _looks_like_result(data) -> bool:
    """A JSON value that means to be a result file (validated then), as opposed to another JSON file that lies
    in a results folder (a report's ``aggregate_ci.json``, a model's ``model.json``, ``demo.json``)."""
    return isinstance(data, Mapping) and "planner" in data and "seeds" in data


def _json_files(directory: str) -> list[str]:
    """Every ``*.json`` under ``directory`` (recursively), sorted."""
    found = [os.path.join(root, name) for root, _, names in os.walk(directory) for name in names
             if name.endswith(".json")]
    return sorted(found)


def load_results(paths: Iterable[str | os.PathLike], note=None) -> list[dict]:
    """Read and validate result files; an InputError names the file and the problem (bad JSON, missing key).

    A path may be a folder: every ``*.json`` under it (recursively) that is a result file is read. JSON files
    there that are not results (no ``planner`` and ``seeds`` keys, or not JSON at all: a report's
    ``aggregate_ci.json``, a model's ``model.json``) are skipped, and ``note`` (default ``warnings.warn``) is
    told which, in one line; a folder with no result file in it is an InputError. A file named directly must be a
    result file. Each result gets a ``"source"`` key (its path) unless it has one.
    """
    note = note or (lambda message: warnings.warn(message, stacklevel=3))
    out = []
    for path in paths:
        path = os.fspath(path)
        if os.path.isdir(path):
            skipped, found = [], []
            for file in _json_files(path):
                try:
                    data = _read_json(file)
                except InputError:
                    data = None
                if _looks_like_result(data):
                    found.append(_as_result(data, file))
                else:
                    skipped.append(os.path.relpath(file, path))
            if not found:
                raise InputError(f"{path}: no result files in this folder or below it (expected the JSON files "
                                 f"that 'wsts-jax evaluate --out' writes; found {len(skipped)} other JSON files)")
            if skipped:
                shown = ", ".join(skipped[:3]) + (", ..." if len(skipped) > 3 else "")
                note(f"{path}: skipped {len(skipped)} JSON file(s) that are not results ({shown})")
            out += found
        else:
            out.append(_as_result(_read_json(path), path))
    return out


def _read_json(path: str):
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e})") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a JSON text file (a result file from 'wsts-jax evaluate' was "
                         f"expected)") from None


def _as_result(data, path: str) -> dict:
    result = validate_result(data, source=path)
    result.setdefault("source", path)
    return result


#: Settings that may differ between result files merged into one table cell (a run split over seed ranges).
_MERGE_FREE = {"eval_config": ("seed", "n_seeds", "chunk_steps"), "planner_config": ("delta", *PLANNER_COMPUTE_FIELDS)}
#: Settings the two planners of one table row may differ in (beyond their own method and risk level).
_ROW_FREE = {"eval_config": ("seed", "n_seeds", "chunk_steps"),
             "planner_config": ("method", "delta", "covariance", "risk", "execute", *PLANNER_COMPUTE_FIELDS)}
# Each section's defaults, for the fields a result written before they existed lacks.
_DEFAULTS = {"eval_config": EvalConfig, "planner_config": PlannerConfig}


def _section_defaults(section: str, values: Mapping) -> dict:
    """:data:`_DEFAULTS` of ``section`` as a dict; where the rule in force before a field existed was not its
    default, that rule: a WSTS result without ``execute`` executed its largest weight."""
    defaults = to_dict(_DEFAULTS[section]())
    if section == "planner_config" and values.get("method") == "wsts" and "execute" not in values:
        defaults["execute"] = "weight"
    return defaults


def _first_difference(x: Mapping, y: Mapping, names: Sequence[str], free: Mapping[str, Sequence[str]]) -> str | None:
    """How two results differ in the top-level keys ``names`` or in the settings sections of ``free`` (up to
    the fields it lists; a field an older file lacks counts as its default), as text; ``None`` if they do not."""
    for name in names:
        if x.get(name) != y.get(name):
            return f"{name} ({x.get(name)!r} vs {y.get(name)!r})"
    for section, ignored in free.items():
        a, b = x.get(section), y.get(section)
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            a, b = {**_section_defaults(section, a), **a}, {**_section_defaults(section, b), **b}
            diff = [c for c in json_changes(a, b) if c[0] not in ignored]
            if diff:
                return (f"{section} {[k for k, _, _ in diff]} ({[old for _, old, _ in diff]} vs "
                        f"{[new for _, _, new in diff]})")
    return None


def _merge(into: dict, other: Mapping, key) -> dict:
    """Two results of one (dataset, planner, delta) as one cell: their seeds concatenated.

    Refused (an InputError naming both files) where the results were normalized differently (env, physics,
    reference returns), ran other settings (up to :data:`_MERGE_FREE`), planned one model at two temperatures
    (calibrated and ``--uncalibrated``; two models each have their own), or share a seed while coming from the
    same model (``model_digest``; a file without one may be of any model): the same run passed twice. Runs of
    two recorded, different models on the same seeds are independent and merge.
    """
    a, b = into.get("source", "<result>"), other.get("source", "<result>")
    names = ["env", "physics", "reference_returns"]
    if into.get("model_digest") and into.get("model_digest") == other.get("model_digest") and "temperature" in into \
            and "temperature" in other:  # one model, calibrated vs raw softmax (evaluate --uncalibrated)
        names.append("temperature")
    differ = _first_difference(into, other, names, _MERGE_FREE)
    if differ:
        raise InputError(f"{key}: {a} and {b} differ in {differ}; only results of the same settings are merged "
                         "into one cell")
    digests = (into.get("model_digest"), other.get("model_digest"))
    if None in digests or digests[0] == digests[1]:  # a file without a digest may be the same run
        both = sorted({int(s["seed"]) for s in into["seeds"]} & {int(s["seed"]) for s in other["seeds"]})
        if both:
            same = "the same model" if None not in digests else "files of which one records no model digest"
            raise InputError(f"{key}: seeds {both} are in both {a} and {b}, from {same}: the same run passed "
                             "twice? One model's runs merge only over disjoint seeds")
    return {**into, "seeds": list(into["seeds"]) + list(other["seeds"]), "source": f"{a} + {b}",
            "complete": into.get("complete", True) is not False and other.get("complete", True) is not False}


def _check_row(dataset: str, embs: Mapping, wsts: Mapping) -> None:
    """The EM-BS and WSTS cells of one row must compare planners on one model under one evaluation: the same
    env, physics, reference returns, model (where both record a digest) and planning temperature (where both
    record one), and the same settings up to :data:`_ROW_FREE`. An InputError names both files otherwise."""
    names = ["env", "physics", "reference_returns"]
    if embs.get("model_digest") and wsts.get("model_digest"):
        names.append("model_digest")
    if "temperature" in embs and "temperature" in wsts:  # calibrated vs raw softmax (evaluate --uncalibrated)
        names.append("temperature")
    differ = _first_difference(embs, wsts, names, _ROW_FREE)
    if differ:
        raise InputError(f"{dataset}: the EM-BS result {embs.get('source', '<embs result>')} and the WSTS result "
                         f"{wsts.get('source', '<wsts result>')} differ in {differ}; a row compares the planners "
                         "on one model under one evaluation")


def save_result(result: Mapping, path: str | os.PathLike) -> str:
    """Validate and write one result file atomically (temp file + ``os.replace``); returns the path."""
    validate_result(result, source=os.fspath(path))
    return write_json_atomic(path, dict(result))


def dataset_kind(result: Mapping) -> str:
    """``"hopper-medium-replay"`` with env ``"hopper"`` -> ``"medium-replay"`` (unchanged if no prefix)."""
    name, env = str(result["dataset"]), str(result["env"])
    return name[len(env) + 1 :] if name.startswith(env + "-") else name


def _scores(result: Mapping) -> np.ndarray:
    return np.array([float(s["score"]) for s in result["seeds"]], np.float64)


def _row_key(dataset: str, kind: str, env: str):
    known = kind in DATASET_KIND_ORDER
    return (0 if known else 1, DATASET_KIND_ORDER.index(kind) if known else kind, env, dataset)


def select_results(results: Sequence[Mapping], deltas: Mapping[str, float] | None = None) -> dict:
    """Group results to {(dataset, planner): result} with one delta per cell.

    Results with equal (dataset, planner, delta) are merged (their seeds concatenated; a seed in two files, or
    settings that differ, is a ValueError: see :func:`_merge`). If a dataset has
    WSTS results at several deltas, ``deltas[dataset]`` picks one; else the paper's delta for that dataset
    (``configs.WSTS_DELTA``) if it was evaluated; else the delta with the highest mean score, which is chosen
    after seeing the scores: such a result is marked ``"post_hoc_delta": True`` (the table flags it). A row's
    two planners must come from one model and one evaluation (:func:`_check_row`).
    """
    merged: dict = {}
    for r in results:
        key = (r["dataset"], r["planner"], None if r["delta"] is None else float(r["delta"]))
        if key in merged:
            merged[key] = _merge(merged[key], r, key)
        else:
            merged[key] = dict(r)
    cells: dict = {}
    for (dataset, planner, delta), r in merged.items():
        cells.setdefault((dataset, planner), {})[delta] = r
    chosen = {}
    for (dataset, planner), by_delta in cells.items():
        if deltas is not None and dataset in deltas and planner == "wsts":
            want = float(deltas[dataset])
            if want not in by_delta:
                raise InputError(f"{dataset}: no wsts result at delta {want}, have {sorted(by_delta)}")
            chosen[(dataset, planner)] = by_delta[want]
        elif len(by_delta) == 1:
            chosen[(dataset, planner)] = next(iter(by_delta.values()))
        elif WSTS_DELTA.get(dataset.removeprefix("gen-")) in by_delta:
            chosen[(dataset, planner)] = by_delta[WSTS_DELTA[dataset.removeprefix("gen-")]]
        else:
            best = max(by_delta.values(), key=lambda r: _scores(r).mean())
            chosen[(dataset, planner)] = {**best, "post_hoc_delta": True}
    for (dataset, planner), r in chosen.items():
        if planner == "embs" and (dataset, "wsts") in chosen:
            _check_row(dataset, r, chosen[(dataset, "wsts")])
    return chosen


def _fmt_delta(delta) -> str:
    return "" if delta is None else str(float(delta))


def compared_datasets(chosen: Mapping) -> list[str]:
    """The datasets of :func:`select_results`' cells over which planners are averaged: those both planners
    have, or, where only one planner has any results, all of its datasets."""
    have = {p: {d for (d, q) in chosen if q == p} for p in PLANNERS}
    if all(have.values()):
        return sorted(have["embs"] & have["wsts"])
    return sorted(set().union(*have.values()))


def results_table(results: Sequence[Mapping], deltas: Mapping[str, float] | None = None) -> str:
    """Markdown table like the paper's Table 1: normalized score mean ± standard error over seeds.

    Columns: dataset (kind, env prefix removed), env, EM-BS, WSTS, delta (of the WSTS column). Rows in
    the paper's order; a missing cell is ``-``. The last row averages each planner's per-dataset means over
    the datasets both planners have (:func:`compared_datasets`; a note says when that leaves rows out).
    """
    return _table(select_results(results, deltas))


def _table(chosen: Mapping) -> str:
    """:func:`results_table` of :func:`select_results`' cells."""
    compared = compared_datasets(chosen)
    datasets = {}
    for (dataset, _), r in chosen.items():
        datasets[dataset] = (dataset_kind(r), str(r["env"]))
    order = sorted(datasets, key=lambda d: _row_key(d, *datasets[d]))
    lines = ["| dataset | env | EM-BS | WSTS | delta |", "|---|---|---|---|---|"]
    means = {p: [] for p in PLANNERS}
    notes = {"partial": False, "post_hoc": False}
    for dataset in order:
        kind, env = datasets[dataset]
        cells = []
        for planner in PLANNERS:
            r = chosen.get((dataset, planner))
            if r is None:
                cells.append("-")
                continue
            mean, se = stats.mean_and_stderr(_scores(r))
            if dataset in compared:
                means[planner].append(mean)
            partial = r.get("complete") is False
            notes["partial"] |= partial
            spread = f" ± {se:.1f}" if len(r["seeds"]) > 1 else " (1 seed)"  # no standard error from one seed
            cells.append(f"{mean:.1f}{spread}" + (" †" if partial else ""))
        wsts = chosen.get((dataset, "wsts"))
        delta = _fmt_delta(wsts["delta"]) if wsts is not None else ""
        if wsts is not None and wsts.get("post_hoc_delta"):
            delta += " *"
            notes["post_hoc"] = True
        lines.append(f"| {kind} | {env} | {cells[0]} | {cells[1]} | {delta} |")
    avg = [f"{np.mean(means[p]):.1f}" if means[p] else "-" for p in PLANNERS]
    lines.append(f"| average | | {avg[0]} | {avg[1]} | |")
    if len(compared) < len(order):
        lines.append(f"\nThe average is over the {len(compared)} of {len(order)} datasets that both planners "
                     "have results for.")
    if notes["partial"]:
        lines.append("\n† incomplete evaluation: episodes were cut before their end (partial returns).")
    if notes["post_hoc"]:
        lines.append("\n* delta chosen after seeing the scores (highest mean of those evaluated): optimistic.")
    return "\n".join(lines) + "\n"


def planner_differences(results: Sequence[Mapping], deltas: Mapping[str, float] | None = None) -> dict[str, float]:
    """dataset -> WSTS mean score - EM-BS mean score, over the datasets with results of both planners (the cells
    :func:`select_results` chooses)."""
    chosen = select_results(results, deltas)
    return {d: float(_scores(chosen[(d, "wsts")]).mean() - _scores(chosen[(d, "embs")]).mean())
            for d, p in sorted(chosen) if p == "embs" and (d, "wsts") in chosen}


def paper_comparison(results: Sequence[Mapping], deltas: Mapping[str, float] | None = None) -> str:
    """Markdown table of this project's EM-BS and WSTS beside the paper's Table 1 (``configs.PAPER_TABLE1``).

    One row per D4RL dataset name either side has (a ``gen-`` prefix, this project's generated data, is matched
    to the D4RL name it imitates); the WSTS - EM-BS difference of means for both; ``-`` where a cell has no
    result. The WSTS cell is :func:`select_results`' choice (the paper's delta where it was evaluated).
    """
    chosen = select_results(results, deltas)
    ours: dict[str, dict] = {}
    for (dataset, planner), r in chosen.items():
        ours.setdefault(dataset.removeprefix("gen-"), {})[planner] = r
    lines = ["| dataset | EM-BS (ours) | WSTS (ours) | delta | WSTS - EM-BS (ours) | EM-BS (paper) | WSTS (paper) "
             "| WSTS - EM-BS (paper) |", "|---|---|---|---|---|---|---|---|"]
    names = list(PAPER_TABLE1) + sorted(set(ours) - set(PAPER_TABLE1))
    for name in names:
        row = ours.get(name, {})
        means = {}
        cells = []
        for planner in PLANNERS:
            r = row.get(planner)
            if r is None:
                cells.append("-")
                continue
            mean, se = stats.mean_and_stderr(_scores(r))
            means[planner] = mean
            cells.append(f"{mean:.1f} ± {se:.1f}" if len(r["seeds"]) > 1 else f"{mean:.1f} (1 seed)")
        if not means and name not in PAPER_TABLE1:
            continue
        wsts = row.get("wsts")
        delta = _fmt_delta(wsts["delta"]) + (" *" if wsts.get("post_hoc_delta") else "") if wsts else ""
        diff = f"{means['wsts'] - means['embs']:+.1f}" if len(means) == 2 else "-"
        paper = PAPER_TABLE1.get(name)
        if paper is None:
            lines.append(f"| {name} | {cells[0]} | {cells[1]} | {delta} | {diff} | - | - | - |")
        else:
            (pe, pes), (pw, pws) = paper
            lines.append(f"| {name} | {cells[0]} | {cells[1]} | {delta} | {diff} | {pe:.1f} ± {pes:.1f} | "
                         f"{pw:.1f} ± {pws:.1f} | {pw - pe:+.1f} |")
    return "\n".join(lines) + "\n"


def write_report(
    results: Sequence[Mapping],
    out_dir: str | os.PathLike,
    deltas: Mapping[str, float] | None = None,
    reps: int = 50000,
    seed: int = 0,
) -> dict[str, str]:
    """Write ``table.md``, ``box.png``, ``aggregate_ci.png`` and one ``delta_kde_<dataset>.png`` per dataset
    with WSTS results (EM-BS's scores on the same dataset drawn beside the deltas'); returns {name: path}.

    The aggregate CIs (median, IQM, mean; stratified bootstrap over seeds within datasets, ``reps``
    replicates) use the table's selected result per (dataset, planner), over the datasets both planners have
    (:func:`compared_datasets`); their numbers go to ``aggregate_ci.json`` beside the figure. A planner whose
    datasets have unequal seed counts has no CIs (the bootstrap resamples a [seeds, datasets] table): a warning
    says so and the JSON lists it under ``skipped``.
    """
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    chosen = select_results(results, deltas)
    paths = {"table": write_text_atomic(os.path.join(out_dir, "table.md"), _table(chosen))}
    paths["box"] = plots.box_plot(list(chosen.values()), os.path.join(out_dir, "box.png"))

    compared = compared_datasets(chosen)
    score_dicts, skipped = {}, {}
    for planner in PLANNERS:
        sd = {d: _scores(r) for (d, p), r in chosen.items() if p == planner and d in compared}
        counts = {d: int(v.size) for d, v in sd.items()}
        if sd and len(set(counts.values())) == 1:
            score_dicts[planner] = sd
        elif sd:
            skipped[planner] = f"unequal seed counts per dataset {counts}"
            warnings.warn(f"no aggregate CIs for {planner}: {skipped[planner]}", stacklevel=2)
    if score_dicts:
        intervals = stats.interval_estimates(score_dicts, reps=reps, seed=seed)
        paths["aggregate_ci"] = plots.aggregate_ci_plot(intervals, os.path.join(out_dir, "aggregate_ci.png"))
        record = {"datasets": compared, "reps": reps, "seed": seed, "skipped": skipped,
                  "intervals": {p: {m: dict(zip(("point", "lower", "upper"), map(float, v), strict=True))
                                    for m, v in by_metric.items()} for p, by_metric in intervals.items()}}
        paths["aggregate_ci_json"] = write_json_atomic(os.path.join(out_dir, "aggregate_ci.json"), record)

    by_dataset: dict = {}
    for r in results:
        if r["planner"] == "wsts" and r["delta"] is not None:
            by_dataset.setdefault(r["dataset"], {}).setdefault(float(r["delta"]), []).extend(_scores(r))
    for dataset, sbd in by_dataset.items():
        name = f"delta_kde_{dataset}"
        embs = chosen.get((dataset, "embs"))
        reference = ("EM-BS", _scores(embs)) if embs is not None else None
        n = {len(s) for s in sbd.values()}
        seeds = f"{n.pop()} seeds" if len(n) == 1 else "seeds per delta differ"
        paths[name] = plots.delta_kde_plot(sbd, os.path.join(out_dir, f"{name}.png"), reference=reference,
                                           title=f"{dataset}: WSTS at each delta ({seeds})")
    return paths

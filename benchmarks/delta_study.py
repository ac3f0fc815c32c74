"""A delta study on one model (the paper's Fig. 4 protocol): WSTS's scores at each delta beside EM-BS's.

Reads ``wsts-jax evaluate`` result files (a sweep's ``.delta-<d>.json`` files included) of one dataset and one
model, prints a markdown table, one row per planner and delta: mean ± s.e. of the normalized score, the episodes
that ran the whole ``max_steps``, the shortest and the median episode, the distinct beams kept of B and the
executed plans' predicted return (each a mean over seeds of the episode's per-step mean; the predicted returns are
of the states each planner visited, not paired); and writes a figure: the scores' KDE per delta with
EM-BS's (left, the paper's Fig. 4) and the mean ± s.e. against delta with EM-BS's as a band (right).

    python -m benchmarks.delta_study benchmarks/results/campaign_study/walker2d-medium-replay_*_early18k*.json \\
        --png walker2d-delta.png
    # every model with WSTS at two or more deltas (the default variant), one figure each:
    python -m benchmarks.delta_study benchmarks/results/campaign_study benchmarks/results/campaign \\
        --out-dir benchmarks/results/campaign_study/delta
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import warnings
from collections.abc import Mapping, Sequence

import numpy as np

from benchmarks.variants import DEFAULTS
from wsts_jax.errors import InputError
from wsts_jax.evaluation.report import load_results
from wsts_jax.evaluation.stats import mean_and_stderr


@dataclasses.dataclass(frozen=True)
class Row:
    """One planner at one delta (EM-BS: ``delta`` None), over its seeds."""

    planner: str
    delta: float | None
    scores: tuple[float, ...]
    full: int  # episodes that ran all of max_steps
    lengths: tuple[int, ...]
    beams: float | None  # distinct beams kept: the mean over seeds of each episode's per-step mean
    predicted: float | None  # the executed plans' predicted return, averaged alike
    source: str

    @property
    def mean_se(self) -> tuple[float, float]:
        return tuple(float(x) for x in mean_and_stderr(np.asarray(self.scores)))


def _mean_of(seeds: Sequence[Mapping], key: str) -> float | None:
    values = [s[key] for s in seeds if s.get(key) is not None]
    return float(np.mean(values)) if values else None


def _settings(result: Mapping) -> dict:
    """A WSTS result's variant settings (:data:`benchmarks.variants.DEFAULTS`' fields). A result without
    ``execute`` is older than the option and executed its largest weight (``report._section_defaults``)."""
    cfg = result.get("planner_config", {})
    return {k: cfg.get(k, "weight" if k == "execute" else v) for k, v in DEFAULTS.items()}


def _refusal(result: Mapping) -> str | None:
    """Why ``result`` has no place in a delta study, or None: an unfinished run (``evaluate`` rewrites its file
    after every chunk), a WSTS variant other than the default (a study compares deltas of one variant), a WSTS
    result without a delta."""
    if result.get("complete") is False:
        return f"unfinished ({result.get('steps_done', '?')} steps done)"
    if result["planner"] == "embs":
        return None
    if _settings(result) != DEFAULTS:
        return f"a WSTS variant ({_settings(result)}), not the default {DEFAULTS}"
    if result["delta"] is None:
        return "WSTS without a delta"
    return None


def _cell(result: Mapping) -> tuple[str, float | None]:
    """(planner, delta) of a result :func:`_refusal` accepts; EM-BS's delta is None."""
    return result["planner"], None if result["planner"] == "embs" else float(result["delta"])


def study_rows(results: Sequence[Mapping]) -> list[Row]:
    """Rows of one model's results, EM-BS first, then WSTS by delta. An InputError names the files when the
    results are of several datasets or models, when two share a planner and delta, when one is unfinished, a
    variant or has no delta (:func:`_refusal`), or when there is no WSTS."""
    if not results:
        raise InputError("delta study: no result files given")
    for r in results:
        why = _refusal(r)
        if why:
            raise InputError(f"delta study: {r['source']}: {why}")
    for key in ("dataset", "model_digest"):
        seen = {r.get(key) for r in results}
        if len(seen) > 1:
            by = {v: [os.path.basename(r["source"]) for r in results if r.get(key) == v] for v in seen}
            raise InputError(f"delta study: the results are of {len(seen)} different {key}s ({by}); expected one")
    rows, seen_cells = [], {}
    for r in results:
        cell = _cell(r)
        if cell in seen_cells:
            raise InputError(f"delta study: {seen_cells[cell]} and {r['source']} are both {cell[0]} at delta "
                             f"{cell[1]}; expected one file per planner and delta")
        seen_cells[cell] = r["source"]
        max_steps = r.get("eval_config", {}).get("max_steps")
        lengths = tuple(int(s["length"]) for s in r["seeds"])
        if max_steps:
            full = sum(n >= max_steps for n in lengths)
        else:  # a result without its eval_config: the episodes that did not terminate
            full = sum(not s.get("terminated") for s in r["seeds"])
        rows.append(Row(
            planner=cell[0], delta=cell[1], scores=tuple(float(s["score"]) for s in r["seeds"]), full=full,
            lengths=lengths, beams=_mean_of(r["seeds"], "plan/mean_distinct_beams"),
            predicted=_mean_of(r["seeds"], "plan/mean_predicted_return"), source=r["source"]))
    if not any(row.planner == "wsts" for row in rows):
        raise InputError(f"delta study: no WSTS result among {[os.path.basename(r.source) for r in rows]}")
    return sorted(rows, key=lambda row: (row.planner != "embs", row.delta or 0.0))


def group_by_model(results: Sequence[Mapping], note=None) -> dict[tuple[str, str], list[Mapping]]:
    """{(dataset, model digest): results} for every model with complete WSTS results (the default variant) at two
    or more deltas, its EM-BS result beside them; the others are left out (:func:`_refusal`). Where two files are
    the same planner and delta on a model, the first by path is kept and ``note`` (default ``warnings.warn``) is
    told which file was left out."""
    note = note or (lambda message: warnings.warn(message, stacklevel=3))
    cells: dict = {}
    for r in sorted(results, key=lambda r: r["source"]):
        if not r.get("model_digest") or _refusal(r):
            continue
        planner, delta = _cell(r)
        by_cell = cells.setdefault((r["dataset"], r["model_digest"]), {})
        kept = by_cell.setdefault((planner, delta), r)
        if kept is not r:
            note(f"delta study: {r['source']} left out: {kept['source']} is the same model's {planner} at "
                 f"delta {delta}")
    return {key: list(by_cell.values()) for key, by_cell in sorted(cells.items())
            if sum(planner == "wsts" for planner, _ in by_cell) >= 2}


def table(rows: Sequence[Row]) -> str:
    """The markdown table (see the module docstring)."""
    def fmt(x, spec):
        return "–" if x is None else format(x, spec)

    lines = ["| planner | delta | score (mean ± s.e.) | whole episodes | shortest / median length | distinct beams "
             "| predicted return |", "|---|---|---|---|---|---|---|"]
    for row in rows:
        mean, se = row.mean_se
        score = f"{mean:.1f} ± {se:.1f}" if len(row.scores) > 1 else f"{mean:.1f} (1 seed)"
        lines.append(f"| {'EM-BS' if row.planner == 'embs' else 'WSTS'} | {fmt(row.delta, 'g')} | {score} "
                     f"| {row.full} of {len(row.scores)} | {min(row.lengths)} / "
                     f"{int(np.median(row.lengths))} | {fmt(row.beams, '.1f')} | {fmt(row.predicted, '.0f')} |")
    return "\n".join(lines) + "\n"


def plot(rows: Sequence[Row], out: str, title: str, paper_delta: float | None = None) -> str:
    """The two-panel figure (see the module docstring), written atomically; returns ``out``. ``paper_delta``, if
    given, is marked on the right panel."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from wsts_jax.evaluation.plots import draw_delta_kde
    from wsts_jax.io import save_png_atomic

    embs = next((row for row in rows if row.planner == "embs"), None)
    wsts = [row for row in rows if row.planner == "wsts"]
    fig = Figure(figsize=(11.0, 4.2))
    FigureCanvasAgg(fig)
    ax_kde, ax = fig.subplots(1, 2)
    draw_delta_kde(ax_kde, {row.delta: row.scores for row in wsts},
                   reference=("EM-BS", embs.scores) if embs else None)
    ax_kde.set_title("the scores' density per delta (the paper's Fig. 4)", fontsize=10)
    deltas = np.asarray([row.delta for row in wsts])
    mean_se = np.asarray([row.mean_se for row in wsts])
    if embs is not None:
        m, se = embs.mean_se
        ax.axhspan(m - se, m + se, color="k", alpha=0.12, lw=0)
        ax.axhline(m, color="k", ls="--", lw=1.2, label=f"EM-BS {m:.1f} ± {se:.1f} ({embs.full} of "
                                                        f"{len(embs.scores)} whole episodes)")
    if paper_delta is not None:
        ax.axvline(paper_delta, color="0.4", ls=":", lw=1.2, label=f"the paper's delta ({paper_delta:g})")
    ax.errorbar(deltas, mean_se[:, 0], yerr=mean_se[:, 1], marker="o", capsize=3, color="navy", label="WSTS")
    for row, (m, _) in zip(wsts, mean_se, strict=True):
        ax.annotate(f"{row.full}/{len(row.scores)}", (row.delta, m), textcoords="offset points", xytext=(6, -12),
                    fontsize=8)
    ax.set(xscale="log" if np.all(deltas > 0) else "linear", xlabel="delta (risk aversion)",
           ylabel="normalized score (mean ± s.e.)")
    ax.set_title("the mean per delta; k/n: episodes that ran all their steps", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.subplots_adjust(top=0.82)
    return save_png_atomic(fig, out, dpi=110)


def title(results: Sequence[Mapping]) -> str:
    r = results[0]
    info = r.get("campaign", {})
    steps = (f", TT at {info['model_steps']:,} of {info['model_planned_steps']:,} steps"
             if info.get("model_steps") and info.get("model_planned_steps") else "")
    n = {len(x["seeds"]) for x in results}
    seeds = f"{n.pop()} seeds" if len(n) == 1 else "seeds differ per delta"
    device = {x.get("device") for x in results}
    return (f"{r['dataset']}: WSTS per delta and EM-BS on one model (digest {str(r.get('model_digest', '?'))[:8]}"
            f"{steps})\n{seeds} each, {' / '.join(sorted(map(str, device)))}")


def figure_name(dataset: str, digest: str) -> str:
    """The figure's file name for a model's delta study in ``--out-dir``."""
    return f"{dataset}_delta_{digest[:8]}.png"


def figure(results: Sequence[Mapping], png: str, rows: Sequence[Row] | None = None) -> str:
    """:func:`plot` of one model's results (``rows``: their :func:`study_rows`, if already made), titled by
    :func:`title`, the paper's delta for the dataset marked."""
    from wsts_jax.configs import WSTS_DELTA

    paper = WSTS_DELTA.get(results[0]["dataset"].removeprefix("gen-"))
    return plot(study_rows(results) if rows is None else rows, png, title(results), paper_delta=paper)


def _report(results: Sequence[Mapping], png: str | None) -> None:
    rows = study_rows(results)
    print(table(rows), end="")
    if png:
        print(figure(results, png, rows))


def load_folders(paths: Sequence[str]) -> list[dict]:
    """The results under ``paths``; a folder with none is a note (the campaign's results folder before its first
    result), unless no path has any."""
    def note(message):
        print(f"note: {message}", file=sys.stderr)

    results = []
    for path in paths:
        try:
            results += load_results([path], note=note)
        except InputError as err:
            if not os.path.isdir(path):
                raise
            note(str(err))
    if not results:
        raise InputError(f"{list(paths)}: no result files")
    return results


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="+", help="result files or folders: one model's (EM-BS and WSTS at each "
                                                   "delta), or with --out-dir any number of models'")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--png", help="write the one model's figure here")
    where.add_argument("--out-dir", help="group the results by model (those with WSTS at two or more deltas, the "
                                         "default variant) and write each one's figure here, "
                                         "<dataset>_delta_<digest>.png")
    args = parser.parse_args(argv)
    try:
        results = load_folders(args.results)
        if args.out_dir is None:
            _report(results, args.png)
            return
        groups = group_by_model(results, note=lambda message: print(f"note: {message}", file=sys.stderr))
        if not groups:
            raise InputError(f"{args.results}: no model has WSTS results (the default variant) at two deltas")
        for (dataset, digest), group in groups.items():
            print(f"\n{dataset}, model {digest}:")
            _report(group, os.path.join(args.out_dir, figure_name(dataset, digest)))
    except InputError as err:
        raise SystemExit(str(err)) from None


if __name__ == "__main__":
    main()

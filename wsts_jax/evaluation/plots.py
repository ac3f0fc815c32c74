"""Figures for the paper's comparisons: per-dataset box plots, aggregate CIs, delta KDEs (matplotlib, Agg).

Every function writes one PNG atomically (a temporary file in the target directory, then ``os.replace``)
and returns its path. Uses matplotlib's object API with the Agg canvas: no global backend switch, no pyplot
state.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from wsts_jax.io import save_png_atomic

PLANNER_LABELS = {"embs": "EM-BS", "wsts": "WSTS"}
PLANNER_COLORS = {"embs": "tab:blue", "wsts": "tab:orange"}
#: The box plot's mean marker (the paper's box plots mark the mean beside the median line).
MEAN_MARKER = {"marker": "^", "markerfacecolor": "white", "markeredgecolor": "black", "markersize": 6}
#: A KDE curve runs this many bandwidths past the extreme samples, where it has fallen to exp(-8) of a kernel's peak.
KDE_CUT = 4.0
#: A delta KDE's reference curve (EM-BS) may rise to this many times the deltas' highest peak before the y-axis cuts
#: it off (the demo's EM-BS seeds agree within 0.2, a spike that would flatten every delta's curve).
REFERENCE_CLIP = 2.0


def _save_atomic(fig: Figure, path: str | os.PathLike) -> str:
    """Render ``fig`` to ``path`` (PNG) via a temp file in the same directory and ``os.replace``."""
    FigureCanvasAgg(fig)
    return save_png_atomic(fig, path, dpi=120, bbox_inches="tight")


def _label(planner: str) -> str:
    return PLANNER_LABELS.get(planner, planner)


def box_plot(results: Sequence[Mapping], path: str | os.PathLike) -> str:
    """Box plot of per-seed normalized scores, one group per dataset, planners side by side.

    Args:
      results: result dicts (see ``report.load_results``): keys ``dataset``, ``planner``, ``seeds`` with
        per-seed ``score``. Several results for one (dataset, planner) are pooled. A dataset with an incomplete
        result (``"complete": false``: episodes cut before their end) is labelled ``(partial)``.
      path: output PNG.
    """
    datasets = list(dict.fromkeys(r["dataset"] for r in results))
    partial = {r["dataset"] for r in results if r.get("complete") is False}
    planners = list(dict.fromkeys(r["planner"] for r in results))
    data = {(d, p): [] for d in datasets for p in planners}
    for r in results:
        data[(r["dataset"], r["planner"])].extend(float(s["score"]) for s in r["seeds"])
    fig = Figure(figsize=(max(4.0, 1.6 * len(datasets) * max(len(planners), 1) / 2 + 2), 4.0))
    ax = fig.add_subplot()
    width = 0.8 / max(len(planners), 1)
    for j, p in enumerate(planners):
        pos = [i + (j - (len(planners) - 1) / 2) * width for i in range(len(datasets))]
        vals = [data[(d, p)] for d in datasets]
        keep = [k for k, v in enumerate(vals) if v]
        if not keep:
            continue
        bp = ax.boxplot([vals[k] for k in keep], positions=[pos[k] for k in keep], widths=width * 0.9,
                        patch_artist=True, manage_ticks=False, showmeans=True, meanprops=MEAN_MARKER,
                        medianprops={"color": "black"})
        for box in bp["boxes"]:
            box.set_facecolor(PLANNER_COLORS.get(p, f"C{j}"))
            box.set_alpha(0.7)
        bp["boxes"][0].set_label(_label(p))
    ax.set_xticks(range(len(datasets)))
    ax.set_xticklabels([d + (" (partial)" if d in partial else "") for d in datasets], rotation=30, ha="right")
    ax.set_ylabel("normalized score")
    ax.plot([], [], linestyle="none", label="mean", **MEAN_MARKER)  # a legend entry for the mean marker
    ax.legend()
    ax.grid(axis="y", alpha=0.3)
    return _save_atomic(fig, path)


def aggregate_ci_plot(
    intervals: Mapping[str, Mapping[str, Sequence[float]]], path: str | os.PathLike, ci: float = 0.95
) -> str:
    """Point estimates with CIs of aggregate metrics per planner, in the style of rliable's
    ``plot_interval_estimates``: one panel per metric, one horizontal bar (lower..upper) per planner with a
    tick at the point estimate. The title says what the bars are; each panel's x-range pads the bars.

    Args:
      intervals: {planner: {metric: (point, lower, upper)}} (``stats.interval_estimates``'s output).
      path: output PNG.
      ci: the intervals' confidence level (``stats.interval_estimates``' ``ci``), named in the title.
    """
    planners = list(intervals)
    metrics = list(dict.fromkeys(m for p in planners for m in intervals[p]))
    fig = Figure(figsize=(3.2 * max(len(metrics), 1), 0.6 * len(planners) + 1.9), layout="constrained")
    axes = fig.subplots(1, max(len(metrics), 1), squeeze=False)[0]
    for ax, metric in zip(axes, metrics, strict=False):
        spans = []
        for i, p in enumerate(planners):
            if metric not in intervals[p]:
                continue
            point, lo, hi = (float(v) for v in intervals[p][metric])
            spans += [lo, hi, point]
            color = PLANNER_COLORS.get(p, f"C{i}")
            ax.barh(i, hi - lo, left=lo, height=0.6, color=color, alpha=0.75)
            ax.vlines(point, i - 0.3, i + 0.3, color="k", linewidth=2)
        if spans:
            ax.set_xlim(*_padded_range(min(spans), max(spans)))
        ax.set_yticks(range(len(planners)))
        ax.set_yticklabels([_label(p) for p in planners] if ax is axes[0] else [])
        ax.set_ylim(-0.6, len(planners) - 0.4)
        ax.set_title(metric.upper() if metric == "iqm" else metric.capitalize())
        ax.grid(axis="x", alpha=0.3)
    fig.suptitle(f"{ci:.0%} stratified-bootstrap CIs (bars) and point estimates (black lines)", fontsize="medium")
    fig.supxlabel("normalized score", fontsize="medium")
    return _save_atomic(fig, path)


def _padded_range(lo: float, hi: float, fraction: float = 0.1) -> tuple[float, float]:
    """``[lo, hi]`` widened by ``fraction`` of its span on each side (by 1 where the span is 0)."""
    pad = fraction * (hi - lo) if hi > lo else 1.0
    return lo - pad, hi + pad


def scott_bandwidth(samples) -> float:
    """Scott's bandwidth ``h = std(ddof=1) * n^(-1/5)`` of a 1-D sample; a degenerate sample (n = 1 or zero
    spread) gets ``h = max(1e-3 * |mean|, 1e-3)``."""
    x = np.asarray(samples, np.float64).ravel()
    std = x.std(ddof=1) if x.size > 1 else 0.0
    h = std * x.size ** (-0.2)
    if not np.isfinite(h) or h <= 0:
        h = max(1e-3 * abs(float(x.mean())), 1e-3)
    return float(h)


def gaussian_kde(samples, grid) -> np.ndarray:
    """1-D Gaussian KDE with :func:`scott_bandwidth` evaluated on ``grid`` [G].

    Matches ``scipy.stats.gaussian_kde`` (default bandwidth) for 1-D data.
    """
    x = np.asarray(samples, np.float64).ravel()
    grid = np.asarray(grid, np.float64)
    h = scott_bandwidth(x)
    z = (grid[:, None] - x[None, :]) / h  # [G, n]
    return np.exp(-0.5 * z**2).sum(axis=1) / (x.size * h * np.sqrt(2 * np.pi))


def kde_grid(samples: Sequence[np.ndarray], n: int = 400, cut: float = KDE_CUT) -> np.ndarray:
    """``n`` points from ``cut`` bandwidths below the smallest sample to ``cut`` above the largest (the widest
    bandwidth of ``samples``), so every KDE on it falls to about zero at both ends (seaborn's ``cut``)."""
    h = max(scott_bandwidth(s) for s in samples)
    lo = min(float(s.min()) for s in samples)
    hi = max(float(s.max()) for s in samples)
    return np.linspace(lo - cut * h, hi + cut * h, n)


def draw_delta_kde(
    ax,
    scores_by_delta: Mapping[float, Sequence[float]],
    reference: tuple[str, Sequence[float]] | None = None,
) -> None:
    """Draw :func:`delta_kde_plot`'s curves on a matplotlib axes ``ax`` (for figures with more panels). The scale
    is the deltas': a reference whose peak passes :data:`REFERENCE_CLIP` times theirs is cut off, and says so."""
    items = [(float(d), np.asarray(s, np.float64).ravel()) for d, s in scores_by_delta.items()]
    items = sorted((d, s) for d, s in items if s.size)
    ref = None if reference is None else (reference[0], np.asarray(reference[1], np.float64).ravel())
    if ref is not None and not ref[1].size:
        ref = None
    if items:
        grid = kde_grid([s for _, s in items] + ([ref[1]] if ref is not None else []))
        peak = 0.0
        for i, (d, s) in enumerate(items):
            density = gaussian_kde(s, grid)
            peak = max(peak, float(density.max()))
            ax.plot(grid, density, color=f"C{i}", label=f"delta = {d:g} (mean {s.mean():.1f})")
            ax.fill_between(grid, density, color=f"C{i}", alpha=0.15)
        clipped = False
        if ref is not None:
            density = gaussian_kde(ref[1], grid)
            clipped = density.max() > REFERENCE_CLIP * peak  # a tight reference would flatten the deltas' curves
            label = f"{ref[0]} (mean {ref[1].mean():.1f}" + (
                f"; its peak, {density.max():.2g}, is off the scale)" if clipped else ")")
            ax.plot(grid, density, color="k", ls="--", lw=1.5, label=label)
        ax.set_xlim(grid[0], grid[-1])
        if clipped:
            ax.set_ylim(0, 1.1 * REFERENCE_CLIP * peak)
        else:  # after every curve is drawn, so the autoscaled top holds them all
            ax.set_ylim(bottom=0)
        ax.legend(fontsize=8)
    ax.set_xlabel("normalized score")
    ax.set_ylabel("density")


def delta_kde_plot(
    scores_by_delta: Mapping[float, Sequence[float]],
    path: str | os.PathLike,
    reference: tuple[str, Sequence[float]] | None = None,
    title: str | None = None,
) -> str:
    """Density of normalized scores for each risk aversion delta (a Gaussian KDE per delta; the paper's Fig. 4),
    drawn on :func:`kde_grid` so each curve reaches zero at both ends.

    Args:
      scores_by_delta: {delta: per-seed normalized scores}.
      path: output PNG.
      reference: optional (label, per-seed scores) drawn as a dashed black curve, e.g. EM-BS on the same model.
      title: optional axes title.
    """
    fig = Figure(figsize=(6.0, 4.0))
    ax = fig.add_subplot()
    draw_delta_kde(ax, scores_by_delta, reference)
    if title:
        ax.set_title(title, fontsize=10)
    return _save_atomic(fig, path)

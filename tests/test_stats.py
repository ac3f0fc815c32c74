"""Tests for wsts_jax.evaluation.stats, plots and report."""

import json
import os
import statistics

import matplotlib
import numpy as np
import pytest

from wsts_jax.configs import PlannerConfig, to_dict
from wsts_jax.evaluation import plots, report, stats

HOPPER_RANDOM, HOPPER_EXPERT = -20.272305, 3234.3  # ANCHORS section 4


def test_normalized_score_hand_values():
    np.testing.assert_allclose(stats.normalized_score(HOPPER_RANDOM, HOPPER_RANDOM, HOPPER_EXPERT), 0.0)
    np.testing.assert_allclose(stats.normalized_score(HOPPER_EXPERT, HOPPER_RANDOM, HOPPER_EXPERT), 100.0)
    # 100 * (1607.0139 + 20.272305) / 3254.572305 = 50.0 (halfway)
    mid = (HOPPER_RANDOM + HOPPER_EXPERT) / 2
    np.testing.assert_allclose(stats.normalized_score([mid, 0.0], HOPPER_RANDOM, HOPPER_EXPERT),
                               [50.0, 100 * 20.272305 / 3254.572305])
    assert stats.normalized_score(np.zeros((3, 2)), 0.0, 1.0).shape == (3, 2)


def test_mean_and_stderr():
    m, se = stats.mean_and_stderr([1.0, 2.0, 3.0, 4.0])
    assert m == 2.5
    np.testing.assert_allclose(se, np.sqrt(5 / 3) / 2)  # std(ddof=1) = sqrt(5/3), n = 4
    assert stats.mean_and_stderr([7.0]) == (7.0, 0.0)
    with pytest.raises(ValueError):
        stats.mean_and_stderr([])


def test_iqm_is_the_quarter_trimmed_mean():
    """``iqm`` (scipy's trim_mean) against the definition: sort, cut floor(n / 4) from each end, average."""
    def by_sorting(x):  # along the last axis
        g = int(0.25 * x.shape[-1])
        return np.sort(x, axis=-1)[..., g : x.shape[-1] - g].mean(axis=-1)

    rng = np.random.default_rng(0)
    for n in range(1, 23):
        x = rng.normal(size=n)
        np.testing.assert_allclose(stats.iqm(x), by_sorting(x), rtol=1e-12)
    x = rng.normal(size=(5, 7, 3))
    np.testing.assert_allclose(stats.iqm(x), by_sorting(x.ravel()), rtol=1e-12)
    np.testing.assert_allclose(stats.iqm(x, axis=1), by_sorting(np.moveaxis(x, 1, -1)), rtol=1e-12)
    np.testing.assert_allclose(stats.iqm(x, axis=-1), by_sorting(x), rtol=1e-12)
    # hand value: n = 8 trims 2 from each end of -50 1 2 3 4 5 6 100: mean(2, 3, 4, 5) = 3.5
    assert stats.iqm([100, 1, 2, 3, 4, 5, 6, -50]) == 3.5
    assert stats.iqm([1, 2, 3], axis=0) == 2.0  # n = 3 trims nothing
    with pytest.raises(ValueError, match="iqm of an empty sample"):
        stats.iqm([])
    with pytest.raises(ValueError, match="iqm of an empty sample"):
        stats.iqm(np.zeros((3, 0)), axis=1)


def test_aggregates_match_rliable_definitions():
    sd = {"a": [1.0, 2.0, 9.0], "b": [0.0, 0.0, 3.0], "c": [5.0, 5.0, 5.0]}
    # task means: 4, 1, 5 -> median 4, mean 10/3
    assert stats.aggregate_median(sd) == 4.0
    np.testing.assert_allclose(stats.aggregate_mean(sd), 10 / 3)
    # pooled 9 values sorted 0 0 1 2 3 5 5 5 9, trim 2 each end: mean(1, 2, 3, 5, 5) = 3.2
    np.testing.assert_allclose(stats.aggregate_iqm(sd), 3.2)
    assert stats.score_matrix(sd).shape == (3, 3)
    batched = np.stack([stats.score_matrix(sd)] * 4)
    assert stats.aggregate_iqm(batched).shape == (4,)
    with pytest.raises(ValueError, match="same positive number of runs"):
        stats.score_matrix({"a": [1.0], "b": [1.0, 2.0]})


def _reference_bootstrap(sd, metric, reps, ci, seed):
    """Slow loop: same draws (one chunk, tasks in order), metric computed per replicate in plain Python."""
    rng = np.random.default_rng(seed)
    tasks = list(sd)
    n = len(sd[tasks[0]])
    draws = [rng.integers(0, n, size=(reps, n)) for _ in tasks]
    values = []
    for r in range(reps):
        resampled = {t: [float(sd[t][i]) for i in draws[k][r]] for k, t in enumerate(tasks)}
        values.append(metric(resampled))
    values.sort()
    alpha = (1 - ci) / 2

    def pct(q):  # numpy's default 'linear' percentile
        pos = q * (reps - 1)
        lo = int(np.floor(pos))
        hi = min(lo + 1, reps - 1)
        return values[lo] + (values[hi] - values[lo]) * (pos - lo)

    return pct(alpha), pct(1 - alpha)


def _py_iqm(sd):
    pooled = sorted(v for runs in sd.values() for v in runs)
    g = len(pooled) // 4
    return statistics.fmean(pooled[g : len(pooled) - g])


def _py_median(sd):
    return statistics.median(statistics.fmean(v) for v in sd.values())


@pytest.mark.parametrize(("metric", "py_metric"), [(stats.aggregate_iqm, _py_iqm),
                                                   (stats.aggregate_median, _py_median)])
def test_bootstrap_vs_python_loop(metric, py_metric):
    rng = np.random.default_rng(1)
    sd = {f"t{k}": rng.normal(50 + 10 * k, 5, size=6) for k in range(3)}
    point, lo, hi = stats.stratified_bootstrap_ci(sd, metric, reps=300, ci=0.9, seed=7, chunk=300)
    ref_lo, ref_hi = _reference_bootstrap(sd, py_metric, reps=300, ci=0.9, seed=7)
    np.testing.assert_allclose([lo, hi], [ref_lo, ref_hi], rtol=1e-12)
    np.testing.assert_allclose(point, py_metric(sd), rtol=1e-12)
    assert lo <= point <= hi


def test_bootstrap_chunking_is_deterministic():
    rng = np.random.default_rng(2)
    sd = {f"t{k}": rng.normal(size=5) for k in range(4)}
    a = stats.stratified_bootstrap_ci(sd, stats.aggregate_mean, reps=1000, seed=3, chunk=128)
    b = stats.stratified_bootstrap_ci(sd, stats.aggregate_mean, reps=1000, seed=3, chunk=128)
    assert a == b


@pytest.mark.filterwarnings("ignore::FutureWarning")  # arch: random_state deprecated
def test_bootstrap_vs_rliable():
    rliable_library = pytest.importorskip("rliable.library")
    rliable_metrics = pytest.importorskip("rliable.metrics")
    rng = np.random.default_rng(3)
    mat = rng.normal(loc=[40, 60, 80, 95], scale=[3, 8, 5, 10], size=(10, 4))  # [runs, tasks]
    sd = {f"t{k}": mat[:, k] for k in range(4)}
    pairs = [(stats.aggregate_iqm, rliable_metrics.aggregate_iqm),
             (stats.aggregate_median, rliable_metrics.aggregate_median),
             (stats.aggregate_mean, rliable_metrics.aggregate_mean)]
    for ours_fn, theirs_fn in pairs:
        point, lo, hi = stats.stratified_bootstrap_ci(sd, ours_fn, reps=20000, seed=0)
        pt, iv = rliable_library.get_interval_estimates(
            {"x": mat}, lambda x, f=theirs_fn: np.array([f(x)]), reps=5000,
            random_state=np.random.RandomState(0))
        np.testing.assert_allclose(point, pt["x"][0], rtol=1e-12)
        width = hi - lo
        assert abs(lo - iv["x"][0, 0]) < 0.06 * width, (lo, iv["x"][:, 0])
        assert abs(hi - iv["x"][1, 0]) < 0.06 * width, (hi, iv["x"][:, 0])


def test_gaussian_kde_matches_scipy():
    scipy_stats = pytest.importorskip("scipy.stats")
    x = np.random.default_rng(4).normal(size=30)
    grid = np.linspace(-3, 3, 50)
    np.testing.assert_allclose(plots.gaussian_kde(x, grid), scipy_stats.gaussian_kde(x)(grid), rtol=1e-10)
    assert np.all(np.isfinite(plots.gaussian_kde([2.0, 2.0], grid)))


def _result(dataset, env, planner, delta, scores):
    return {"dataset": dataset, "env": env, "planner": planner, "delta": delta, "device": "cpu",
            "seeds": [{"seed": i, "return": 10.0 * s, "score": s, "length": 1000} for i, s in enumerate(scores)]}


SYNTHETIC = [
    _result("hopper-medium", "hopper", "embs", None, [60.0, 70.0, 80.0]),
    _result("hopper-medium", "hopper", "wsts", 0.5, [66.0, 67.0, 68.0]),
    _result("hopper-medium", "hopper", "wsts", 2.0, [10.0, 20.0, 30.0]),
    _result("walker2d-medium-replay", "walker2d", "wsts", 2.0, [85.0, 87.0, 86.0]),
    _result("walker2d-medium-replay", "walker2d", "embs", None, [80.0, 82.0, 84.0]),
]


def test_results_table_exact():
    expected = (
        "| dataset | env | EM-BS | WSTS | delta |\n"
        "|---|---|---|---|---|\n"
        "| medium-replay | walker2d | 82.0 ± 1.2 | 86.0 ± 0.6 | 2.0 |\n"
        "| medium | hopper | 70.0 ± 5.8 | 67.0 ± 0.6 | 0.5 |\n"
        "| average | | 76.0 | 76.5 | |\n"
    )
    assert report.results_table(SYNTHETIC) == expected
    table = report.results_table(SYNTHETIC, deltas={"hopper-medium": 2.0})
    assert "| medium | hopper | 70.0 ± 5.8 | 20.0 ± 5.8 | 2.0 |" in table
    # no paper delta for an unknown dataset: the best delta is used, and flagged as chosen post hoc
    renamed = [dict(r, dataset="x-medium") if r["dataset"] == "hopper-medium" else r for r in SYNTHETIC]
    flagged = report.results_table(renamed)
    assert "| 67.0 ± 0.6 | 0.5 * |" in flagged and "chosen after seeing the scores" in flagged
    partial = report.results_table([dict(SYNTHETIC[0], complete=False)])
    assert "70.0 ± 5.8 †" in partial and "incomplete evaluation" in partial
    one_seed = report.results_table([dict(SYNTHETIC[0], seeds=SYNTHETIC[0]["seeds"][:1])])
    assert "| medium | hopper | 60.0 (1 seed) | - |" in one_seed
    only_embs = report.results_table(SYNTHETIC[:1])
    assert "| medium | hopper | 70.0 ± 5.8 | - |  |" in only_embs
    assert only_embs.endswith("| average | | 70.0 | - | |\n")


def test_paper_comparison_sets_ours_beside_the_papers_table():
    """Every row of the paper's Table 1, ours beside it where we have results (a gen- dataset matched to the D4RL
    name it imitates), the WSTS - EM-BS differences of both; a dataset the paper lacks gets a row of its own."""
    gen = [dict(r, dataset="gen-" + r["dataset"]) for r in SYNTHETIC] + [_result("toy", "toy", "embs", None, [1.0])]
    table = report.paper_comparison(gen)
    lines = table.splitlines()
    assert len(lines) == 2 + 9 + 1
    assert "| hopper-medium | 70.0 ± 5.8 | 67.0 ± 0.6 | 0.5 | -3.0 | 67.4 ± 2.9 | 67.0 ± 4.7 | -0.4 |" in lines
    assert "| walker2d-medium-replay | 82.0 ± 1.2 | 86.0 ± 0.6 | 2.0 | +4.0 | 82.6 ± 6.9 | 86.1 ± 3.8 | +3.5 |" in lines
    assert "| halfcheetah-medium | - | - |  | - | 46.9 ± 0.4 | 47.6 ± 0.2 | +0.7 |" in lines
    assert lines[-1] == "| toy | 1.0 (1 seed) | - |  | - | - | - | - |"
    assert report.planner_differences(gen) == pytest.approx({"gen-hopper-medium": -3.0,
                                                             "gen-walker2d-medium-replay": 4.0})


def test_load_results_and_errors(tmp_path):
    good = tmp_path / "good.json"
    report.save_result(SYNTHETIC[0], good)
    assert report.load_results([good])[0]["seeds"][2]["score"] == 80.0
    bad = dict(SYNTHETIC[0])
    del bad["planner"]
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match=r"bad\.json: missing key 'planner'"):
        report.load_results([good, tmp_path / "bad.json"])
    seedless = json.loads(json.dumps(SYNTHETIC[0]))
    del seedless["seeds"][1]["score"]
    (tmp_path / "seed.json").write_text(json.dumps(seedless))
    with pytest.raises(ValueError, match=r"seed\.json: seeds\[1\] missing key 'score'"):
        report.load_results([tmp_path / "seed.json"])
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"junk\.json: not valid JSON"):
        report.load_results([tmp_path / "junk.json"])
    wrong = dict(SYNTHETIC[0], planner="greedy")
    (tmp_path / "wrong.json").write_text(json.dumps(wrong))
    with pytest.raises(ValueError, match=r"wrong\.json: key 'planner'"):
        report.load_results([tmp_path / "wrong.json"])
    for value in (None, "80", float("nan"), True):
        nulled = json.loads(json.dumps(SYNTHETIC[0]))
        nulled["seeds"][2]["score"] = value
        (tmp_path / "null.json").write_text(json.dumps(nulled))
        with pytest.raises(ValueError, match=r"null\.json: seeds\[2\]\['score'\] must be a finite number"):
            report.load_results([tmp_path / "null.json"])


def test_results_of_one_cell_merge_only_when_disjoint_and_alike(tmp_path):
    first = dict(_result("hopper-medium", "hopper", "embs", None, [60.0, 70.0]), source="a.json",
                 eval_config={"env": "hopper", "max_steps": 1000, "seed": 0, "n_seeds": 2})
    later = json.loads(json.dumps(first))
    later.update(source="b.json", eval_config=dict(first["eval_config"], seed=2))
    for i, s in enumerate(later["seeds"]):
        s["seed"] = 2 + i
    merged = report.select_results([first, later])[("hopper-medium", "embs")]
    assert [s["seed"] for s in merged["seeds"]] == [0, 1, 2, 3]
    with pytest.raises(ValueError, match=r"seeds \[0, 1\] are in both a.json and a.json"):
        report.select_results([first, first])
    other_model = [dict(first, model_digest="m1", temperature=1.2),  # each model with its own calibration
                   dict(first, model_digest="m2", source="c.json", temperature=0.9)]
    assert len(report.select_results(other_model)[("hopper-medium", "embs")]["seeds"]) == 4  # independent runs
    with pytest.raises(ValueError, match=r"a.json and b.json differ in reference_returns"):
        report.select_results([dict(first, reference_returns=[0, 10]), dict(later, reference_returns=[0, 20])])
    shorter = dict(later, eval_config=dict(later["eval_config"], max_steps=10))
    with pytest.raises(ValueError, match=r"a.json and b.json differ in eval_config \['max_steps'\]"):
        report.select_results([first, shorter])
    # Planner settings: a field an older file lacks counts as its default, the kernel choices do not count, the
    # cache's rounding does.
    old = dict(first, planner_config={"method": "embs", "beam_width": 128})
    new = dict(later, planner_config=to_dict(PlannerConfig(method="embs", attention="reduce", unroll=0)))
    assert len(report.select_results([old, new])[("hopper-medium", "embs")]["seeds"]) == 4
    bf16 = dict(new, planner_config=dict(new["planner_config"], cache_dtype="bfloat16"))
    with pytest.raises(ValueError, match=r"a.json and b.json differ in planner_config \['cache_dtype'\]"):
        report.select_results([old, bf16])
    half = dict(new, planner_config=dict(new["planner_config"], compute_dtype="bfloat16"))
    with pytest.raises(ValueError, match=r"a.json and b.json differ in planner_config \['compute_dtype'\]"):
        report.select_results([old, half])


def test_load_results_reads_a_result_and_names_binary_files(tmp_path):
    good = tmp_path / "run.json"
    report.save_result(SYNTHETIC[0], good)
    loaded = report.load_results(sorted(tmp_path.glob("*.json")))
    assert len(loaded) == 1 and loaded[0]["source"] == str(good)
    (tmp_path / "data.hdf5").write_bytes(b"\x89HDF\r\n\x1a\n\xff\xfe")
    with pytest.raises(ValueError, match=r"data\.hdf5: not a JSON text file"):
        report.load_results([tmp_path / "data.hdf5"])


@pytest.mark.parametrize("reps", [0, -5])
def test_bootstrap_needs_replicates(reps):
    with pytest.raises(ValueError, match=f"reps = {reps}: expected an integer >= 1"):
        stats.stratified_bootstrap_ci({"a": [1.0, 2.0]}, stats.aggregate_mean, reps=reps)


def test_bootstrap_names_a_bad_shape_or_chunk():
    with pytest.raises(ValueError, match=r"scores of shape \[3\]: expected a \[n_runs, n_tasks\] matrix"):
        stats.stratified_bootstrap_ci(np.array([1.0, 2.0, 3.0]), stats.aggregate_mean, reps=10)
    with pytest.raises(ValueError, match="chunk = 0: expected an integer >= 1"):
        stats.stratified_bootstrap_ci({"a": [1.0, 2.0]}, stats.aggregate_mean, reps=10, chunk=0)


def _is_png(path):
    with open(path, "rb") as f:
        return f.read(8) == b"\x89PNG\r\n\x1a\n" and os.path.getsize(path) > 1000


def test_plots_write_pngs(tmp_path):
    p = plots.box_plot(SYNTHETIC, tmp_path / "box.png")
    assert _is_png(p)
    intervals = {"embs": {"median": (70, 60, 80), "iqm": (71, 61, 79), "mean": (72, 62, 81)},
                 "wsts": {"median": (75, 70, 80), "iqm": (76, 71, 79), "mean": (77, 72, 81)}}
    assert _is_png(plots.aggregate_ci_plot(intervals, tmp_path / "ci.png"))
    assert _is_png(plots.delta_kde_plot({0.5: [66, 67, 68], 2.0: [10, 20, 30]}, tmp_path / "kde.png"))
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]


def test_write_report(tmp_path):
    paths = report.write_report(SYNTHETIC, tmp_path / "rep", reps=500)
    assert set(paths) == {"table", "box", "aggregate_ci", "aggregate_ci_json", "delta_kde_hopper-medium",
                          "delta_kde_walker2d-medium-replay"}
    with open(paths["table"]) as f:
        assert f.read() == report.results_table(SYNTHETIC)
    for name, path in paths.items():
        if name not in ("table", "aggregate_ci_json"):
            assert _is_png(path)
    record = json.load(open(paths["aggregate_ci_json"]))
    assert record["datasets"] == ["hopper-medium", "walker2d-medium-replay"] and record["skipped"] == {}
    chosen = report.select_results(SYNTHETIC)
    expected = stats.interval_estimates({p: {d: np.array([s["score"] for s in r["seeds"]])
                                             for (d, q), r in chosen.items() if q == p} for p in ("embs", "wsts")},
                                        reps=500, seed=0)
    for planner, by_metric in expected.items():
        for metric, (point, lo, hi) in by_metric.items():
            got = record["intervals"][planner][metric]
            np.testing.assert_allclose([got["point"], got["lower"], got["upper"]], [point, lo, hi])


def test_report_compares_the_planners_on_the_same_datasets(tmp_path):
    """A dataset only one planner has is left out of the average row and of the aggregate CIs (with a note); a
    planner whose datasets have unequal seed counts gets no CIs, with a warning, not silently."""
    extra = _result("halfcheetah-medium", "halfcheetah", "wsts", 0.1, [10.0, 12.0, 14.0])
    table = report.results_table(SYNTHETIC + [extra])
    assert "| average | | 76.0 | 76.5 | |" in table and "over the 2 of 3 datasets that both planners" in table
    paths = report.write_report(SYNTHETIC + [extra], tmp_path / "a", reps=200)
    assert json.load(open(paths["aggregate_ci_json"]))["datasets"] == ["hopper-medium", "walker2d-medium-replay"]
    short = dict(SYNTHETIC[4], seeds=SYNTHETIC[4]["seeds"][:2])  # walker2d EM-BS: 2 seeds, hopper: 3
    with pytest.warns(UserWarning, match=r"no aggregate CIs for embs: unequal seed counts"):
        paths = report.write_report(SYNTHETIC[:4] + [short], tmp_path / "b", reps=200)
    record = json.load(open(paths["aggregate_ci_json"]))
    assert list(record["intervals"]) == ["wsts"] and "embs" in record["skipped"]


def test_report_refuses_rows_of_two_models_and_repeated_seeds(tmp_path):
    embs = dict(SYNTHETIC[0], source="e.json", model_digest="m1", eval_config={"max_steps": 1000})
    wsts = dict(SYNTHETIC[1], source="w.json", model_digest="m1", eval_config={"max_steps": 1000})
    assert report.select_results([embs, wsts])
    with pytest.raises(ValueError, match=r"hopper-medium: the EM-BS result e.json and the WSTS result w.json differ "
                                         r"in model_digest"):
        report.select_results([embs, dict(wsts, model_digest="m2")])
    with pytest.raises(ValueError, match=r"differ in temperature \(1\.3 vs 1\.0\)"):  # calibrated vs --uncalibrated
        report.select_results([dict(embs, temperature=1.3), dict(wsts, temperature=1.0)])
    with pytest.raises(ValueError, match=r"differ in temperature"):  # nor merged into one cell
        report.select_results([embs, dict(wsts, temperature=1.3), dict(wsts, temperature=1.0, source="w2.json")])
    with pytest.raises(ValueError, match=r"differ in eval_config \['max_steps'\]"):
        report.select_results([embs, dict(wsts, eval_config={"max_steps": 10})])
    with pytest.raises(ValueError, match="differ in reference_returns"):
        report.select_results([embs, dict(wsts, reference_returns=[0.0, 1.0])])
    # one file listing a seed twice
    twice = json.loads(json.dumps(SYNTHETIC[0]))
    twice["seeds"].append(dict(twice["seeds"][0]))
    (tmp_path / "twice.json").write_text(json.dumps(twice))
    with pytest.raises(ValueError, match=r"twice\.json: key 'seeds' lists seed\(s\) \[0\] more than once"):
        report.load_results([tmp_path / "twice.json"])
    # a file without a model digest over the same seeds as one with: possibly the same run, refused
    with pytest.raises(ValueError, match=r"seeds \[0, 1, 2\] are in both"):
        report.select_results([embs, dict(SYNTHETIC[0], source="x.json")])
    for delta in (True, float("nan")):
        with pytest.raises(ValueError, match="key 'delta' must be a finite number or null"):
            report.validate_result(dict(SYNTHETIC[1], delta=delta))
    with pytest.raises(ValueError, match="key 'env' must be a non-empty string"):
        report.validate_result(dict(SYNTHETIC[1], env=3))


def _figures(monkeypatch) -> list:
    """Capture the figures the plot functions would save (drawn, so their layout is final)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    figures = []

    def keep(fig, path):
        FigureCanvasAgg(fig).draw()
        figures.append(fig)
        return str(path)

    monkeypatch.setattr(plots, "_save_atomic", keep)
    return figures


def test_aggregate_ci_plot_is_labelled_padded_and_free_of_overlaps(tmp_path, monkeypatch):
    figures = _figures(monkeypatch)
    intervals = {"embs": {"median": (70, 60, 80), "iqm": (71, 61, 79), "mean": (72, 62, 81)},
                 "wsts": {"median": (75, 70, 80), "iqm": (76, 71, 79), "mean": (77, 72, 81)}}
    plots.aggregate_ci_plot(intervals, tmp_path / "ci.png")
    fig = figures[0]
    renderer = fig.canvas.get_renderer()
    assert "95% stratified-bootstrap CIs" in fig._suptitle.get_text()
    xlabel = fig._supxlabel.get_window_extent(renderer)
    for ax in fig.axes:
        for tick in ax.get_xticklabels():
            if tick.get_text():
                assert not xlabel.overlaps(tick.get_window_extent(renderer)), tick.get_text()
        lefts = [bar.get_x() for bar in ax.patches]
        rights = [bar.get_x() + bar.get_width() for bar in ax.patches]
        lo, hi = ax.get_xlim()
        assert lo < min(lefts) and hi > max(rights)  # no bar starts or ends at the axis edge


def test_delta_kde_reaches_zero_at_both_ends(tmp_path, monkeypatch):
    figures = _figures(monkeypatch)
    plots.delta_kde_plot({0.5: [66, 67, 68], 2.0: [10, 20, 30], 1.0: [5.0]}, tmp_path / "kde.png")
    lines = figures[0].axes[0].get_lines()
    assert len(lines) == 3
    for line in lines:
        density = line.get_ydata()
        assert density[0] < 1e-3 * density.max() and density[-1] < 1e-3 * density.max()
    # a reference (EM-BS) outside the deltas' range widens the grid, so it too reaches zero at both ends
    plots.delta_kde_plot({0.5: [66, 67, 68]}, tmp_path / "kde2.png", reference=("EM-BS", [150, 160, 170]),
                         title="t")
    ax = figures[1].axes[0]
    *deltas, ref = ax.get_lines()
    assert len(deltas) == 1 and ref.get_linestyle() == "--" and ref.get_label() == "EM-BS (mean 160.0)"
    assert deltas[0].get_label() == "delta = 0.5 (mean 67.0)" and ax.get_title() == "t"
    density = ref.get_ydata()
    assert density[0] < 1e-3 * density.max() and density[-1] < 1e-3 * density.max()
    # a tight reference (the demo's EM-BS) does not set the scale: the deltas' curves do, and the label says so
    plots.delta_kde_plot({0.5: [60, 70, 80]}, tmp_path / "kde3.png", reference=("EM-BS", [82.0, 82.1, 81.9]))
    ax = figures[2].axes[0]
    delta_line, ref = ax.get_lines()
    assert ax.get_ylim()[1] == pytest.approx(1.1 * plots.REFERENCE_CLIP * delta_line.get_ydata().max())
    assert ref.get_ydata().max() > ax.get_ylim()[1] and "is off the scale" in ref.get_label()
    assert "off the scale" not in figures[1].axes[0].get_lines()[-1].get_label()
    # a reference taller than the deltas' curves, but within the clip, fits under the top whole
    plots.delta_kde_plot({0.5: [60, 70, 80]}, tmp_path / "kde4.png", reference=("EM-BS", [63, 70, 77]))
    ax = figures[3].axes[0]
    delta_line, ref = ax.get_lines()
    assert delta_line.get_ydata().max() < ref.get_ydata().max() <= ax.get_ylim()[1]
    assert "off the scale" not in ref.get_label()


def test_box_plot_marks_the_mean(tmp_path, monkeypatch):
    figures = _figures(monkeypatch)
    plots.box_plot(SYNTHETIC[:2], tmp_path / "box.png")  # hopper-medium: EM-BS [60, 70, 80], WSTS [66, 67, 68]
    ax = figures[0].axes[0]
    means = [line.get_ydata()[0] for line in ax.get_lines() if line.get_marker() == plots.MEAN_MARKER["marker"]
             and len(line.get_ydata())]
    assert sorted(means) == [67.0, 70.0]
    assert "mean" in ax.get_legend_handles_labels()[1]


def test_box_plot_labels_each_planners_boxes(tmp_path, monkeypatch):
    """The legend names the planner whose boxes carry its colour, and a partial dataset is labelled."""
    figures = []
    monkeypatch.setattr(plots, "_save_atomic", lambda fig, path: figures.append(fig) or str(path))
    plots.box_plot(SYNTHETIC[:2] + [dict(SYNTHETIC[4], complete=False)], tmp_path / "box.png")
    ax = figures[0].axes[0]
    handles, labels = ax.get_legend_handles_labels()
    assert labels == [plots._label("embs"), plots._label("wsts"), "mean"]
    for handle, planner in zip(handles[:2], ("embs", "wsts"), strict=True):
        np.testing.assert_allclose(handle.get_facecolor()[:3], matplotlib.colors.to_rgb(plots.PLANNER_COLORS[planner]))
    assert [t.get_text() for t in ax.get_xticklabels()] == ["hopper-medium", "walker2d-medium-replay (partial)"]

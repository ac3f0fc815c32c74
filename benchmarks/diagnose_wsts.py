"""Why WSTS plans as it does on a model: its portfolio weights on real contexts, beside EM-BS (issue 33's "why").

For ``--contexts`` windows cut from a dataset file (the last ``K - 1`` real transitions of an episode and the
observation after them, tokenized as the MPC rollout does), plan once with EM-BS and once with WSTS at each
``--deltas`` value, on the same keys, and read the final step's candidates (``PlanInfo``: ``M = B * E`` means
``mu``, variances ``var``, weights ``w``). Per delta, over the contexts (mean ± s.e.):

- ``effective_candidates``: ``1 / sum w^2`` (``M``: uniform weights; 1: one candidate);
- ``expected_distinct``: the beams that ``B`` draws with replacement keep on average (uniform over 64 draws of 32:
  25.3; ``n_distinct`` is what the plan kept, step by step);
- ``same_action``: the fraction of contexts whose first action equals EM-BS's (against EM-BS's own on other keys,
  ``embs.same_action_other_keys``: the actions are sampled); ``predicted_return``: the executed plan's ``mu``, and
  ``predicted_return_gap`` its difference from EM-BS's on the same context (paired);
- the selection's pressure: ``zero_weight``, the candidates the portfolio drops (``w = 0``), and
  ``weight_below_median``, the weight left on the candidates whose ``mu`` is below the median (uniform: 0.5; EM-BS,
  which keeps its top ``B`` by ``mu``, 0 where ``B = M / 2``, TT's ``E = 2``; the minimum-variance limit can pass
  0.5 where the low-``mu`` candidates have the lower variances);

and, of the model alone (EM-BS's candidates), how far apart the candidates' means are against their own spread:
``mu_spread_over_sigma``, the standard deviation of ``mu`` over the candidates divided by their median ``sigma``.
When it is far below 1 the model cannot tell its candidates apart, and the mean-variance weights are close to the
minimum-variance portfolio for any delta that is not tiny. ``value_token``: where sigma comes from, the value
token's distributions at the windows' own value positions (stop mass, mean, within-bins standard deviation).

    python -m benchmarks.diagnose_wsts \\
        --model benchmarks/results/campaign_study/models/halfcheetah-medium-replay-run1 \\
        --dataset hc-mr.hdf5 --preset halfcheetah-medium-replay --out diagnose.json --png diagnose.png

Runs on a CPU in minutes at TT's sizes (32 contexts). Writes the JSON (and the figure) atomically.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from wsts_jax.configs import planner_preset
from wsts_jax.data.dataset import load_dataset
from wsts_jax.data.episodes import episode_bounds
from wsts_jax.errors import InputError
from wsts_jax.evaluation.evaluate import model_digest
from wsts_jax.evaluation.rollout import transition_tokens
from wsts_jax.evaluation.stats import mean_and_stderr
from wsts_jax.io import write_json_atomic
from wsts_jax.model.checkpoint import load_model
from wsts_jax.planning.decoder import make_window
from wsts_jax.planning.planners import make_gpt_planner
from wsts_jax.planning.portfolio import effective_candidates, expected_distinct


def contexts_from(dataset, layout, discretizer, n_contexts: int, context_transitions: int, seed: int = 0,
                  before_terminal: int | None = None):
    """``n_contexts`` planning windows from episodes of ``dataset``: (tokens ``[n, C + 1]``, lengths ``[n]``), each
    the ``K = context_transitions`` real transitions before a step ``t >= K`` of an episode and the observation at
    ``t``, as the MPC rollout builds them (:func:`~wsts_jax.planning.decoder.make_window`). With
    ``before_terminal = D``, only episodes that end in a termination (a fall), and ``t`` among their last ``D``
    steps: the states where a closed loop's failures happen."""
    starts, lengths = episode_bounds(dataset, warn=False)
    k = context_transitions
    eligible = [(s, n) for s, n in zip(starts, lengths, strict=True) if n > k]
    if before_terminal is not None:
        eligible = [(s, n) for s, n in eligible if dataset.terminals[s + n - 1]]
    if not eligible:
        which = " that ends in a termination (terminals)" if before_terminal is not None else ""
        raise InputError(f"{dataset.path}: no episode{which} longer than the {k} context transitions a window needs")
    rng = np.random.default_rng(seed)
    picks = rng.integers(len(eligible), size=n_contexts)
    windows, window_lengths = [], []
    for p in picks:
        start, length = eligible[p]
        first = k if before_terminal is None else max(k, length - before_terminal)
        t = start + int(rng.integers(first, length))  # the current step; its K predecessors are in the episode
        rows = np.arange(t - k, t)
        past = jnp.stack([transition_tokens(layout, discretizer, jnp.asarray(dataset.observations[i]),
                                            jnp.asarray(dataset.actions[i]), jnp.asarray(dataset.rewards[i]))
                          for i in rows])  # [K, T]
        tokens, n = make_window(layout, k, past, jnp.asarray(k, jnp.int32),
                                discretizer.encode(jnp.asarray(dataset.observations[t])))
        windows.append(tokens)
        window_lengths.append(n)
    return jnp.stack(windows), jnp.stack(window_lengths)


def value_spread(model, tokens: jax.Array, lengths: jax.Array) -> dict:
    """The model's value-token distributions at the context's own value positions (a full forward of each window,
    at the calibrated temperature): mean stop-token mass, mean expectation and mean within-bins standard deviation,
    which is where a candidate's sigma comes from. tokens ``[n, C + 1]``, lengths ``[n]``."""
    lay = model.layout
    logits = model.logits(tokens[:, :-1]) / model.temperature  # [n, C, N + 1]; position p predicts token p + 1
    n_past = (np.asarray(lengths) - lay.obs_dim) // lay.transition_dim  # whole past transitions in each window
    rows, cols = [], []
    for i, k in enumerate(n_past):
        for t in range(int(k)):
            rows.append(i)
            cols.append(t * lay.transition_dim + lay.value_col - 1)
    probs = jax.nn.softmax(logits[np.asarray(rows), np.asarray(cols)], axis=-1)  # [m, N + 1]
    centers = jnp.asarray(model.discretizer.centers[lay.value_col])
    bins = probs[:, : lay.n_bins]
    mean = jnp.sum(bins * centers, -1)
    within = jnp.sqrt(jnp.sum(bins * (centers - mean[:, None]) ** 2, -1))
    return {"stop_mass": float(jnp.mean(probs[:, -1])), "mean": float(jnp.mean(mean)),
            "within_sigma": float(jnp.mean(within)), "positions": len(rows),
            "bin_range": [float(centers.min()), float(centers.max())]}


def _mean_se(x) -> list[float]:
    """[mean, standard error] over the contexts, as JSON holds it."""
    return list(mean_and_stderr(np.asarray(x)))


def _same_action(a: jax.Array, b: jax.Array) -> float:
    """The fraction of contexts whose first actions ``[n, act_dim]`` agree."""
    return float(np.mean(np.all(np.isclose(np.asarray(a), np.asarray(b)), -1)))


def diagnose(model, dataset, embs_cfg, wsts_cfg, n_contexts: int, deltas: list[float], seed: int = 0,
             before_terminal: int | None = None) -> dict:
    """The JSON record (see the module docstring) of EM-BS's and WSTS's planner configs (their ``delta`` is
    replaced by each of ``deltas``) on ``n_contexts`` windows of ``dataset`` (``before_terminal``: see
    :func:`contexts_from`)."""
    layout = model.layout
    tokens, lengths = contexts_from(dataset, layout, model.discretizer, n_contexts, wsts_cfg.context_transitions,
                                    seed, before_terminal)
    keys = jax.random.split(jax.random.PRNGKey(seed), n_contexts)
    centers = jnp.asarray(model.discretizer.centers)

    def batched(cfg):
        """``plan(delta, params, tokens [n], lengths [n], keys [n])``, jitted; the delta traced, so one compile serves
        every delta (EM-BS ignores it)."""
        def plan(delta, params, tok, n, key):
            return make_gpt_planner(cfg, model.config, centers, model.temperature, delta=delta)(params, tok, n, key)

        return jax.jit(jax.vmap(plan, in_axes=(None, None, 0, 0, 0)))

    t0 = time.perf_counter()
    embs_plan = batched(embs_cfg)
    embs_action, embs = embs_plan(jnp.float32(0.0), model.params, tokens, lengths, keys)
    # EM-BS against itself on other keys: how often two plans agree when only the sampled actions differ
    other_action, _ = embs_plan(jnp.float32(0.0), model.params, tokens, lengths,
                                jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys))
    sigma = np.sqrt(np.maximum(np.asarray(embs.var), 0.0))  # [n, M]
    record = {
        "contexts": n_contexts, "seed": seed, "before_terminal": before_terminal,
        "candidates": int(embs.mu.shape[-1]), "beam_width": wsts_cfg.beam_width,
        "embs": {"predicted_return": _mean_se(embs.predicted_return),
                 "same_action_other_keys": _same_action(other_action, embs_action),
                 "n_distinct": np.asarray(embs.n_distinct, np.float64).mean(0).tolist()},
        "mu_spread_over_sigma": _mean_se(np.std(np.asarray(embs.mu), axis=-1) / np.median(sigma, axis=-1)),
        "median_sigma": _mean_se(np.median(sigma, axis=-1)),
        "mu_spread": _mean_se(np.std(np.asarray(embs.mu), axis=-1)),
        "value_token": value_spread(model, tokens, lengths),
        "wsts": [],
    }
    plan_wsts = batched(wsts_cfg)
    for delta in deltas:
        action, info = plan_wsts(jnp.float32(delta), model.params, tokens, lengths, keys)
        w = np.asarray(info.weights)
        mu = np.asarray(info.mu)
        below = mu < np.median(mu, axis=-1, keepdims=True)
        record["wsts"].append({
            "delta": float(delta),
            "effective_candidates": _mean_se(jax.vmap(effective_candidates)(info.weights)),
            "expected_distinct": _mean_se(jax.vmap(lambda x: expected_distinct(x, wsts_cfg.beam_width))(
                info.weights)),
            "n_distinct": np.asarray(info.n_distinct, np.float64).mean(0).tolist(),
            "max_weight": _mean_se(w.max(-1)),
            "zero_weight": _mean_se(np.sum(w <= 0.0, axis=-1)),
            "weight_below_median": _mean_se(np.sum(np.where(below, w, 0.0), axis=-1)),
            "same_action": _same_action(action, embs_action),
            "predicted_return": _mean_se(info.predicted_return),
            "predicted_return_gap": _mean_se(np.asarray(info.predicted_return) - np.asarray(embs.predicted_return)),
        })
    record["wsts_config"] = {"covariance": wsts_cfg.covariance, "risk": wsts_cfg.risk, "execute": wsts_cfg.execute}
    record["seconds"] = time.perf_counter() - t0
    record["device"] = jax.devices()[0].device_kind
    return record


def plot(record: dict, out: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from wsts_jax.io import save_png_atomic

    rows = record["wsts"]
    deltas = np.asarray([r["delta"] for r in rows])
    shown = deltas > 0  # log axis
    m, b = record["candidates"], record["beam_width"]
    pressure = all("weight_below_median" in r for r in rows)  # records before it have two panels
    if pressure:
        fig, grid = plt.subplots(2, 2, figsize=(11, 7.6))
        axes = grid.ravel()
    else:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    ax, ax_d = axes[:2]
    eff = np.asarray([r["effective_candidates"] for r in rows])
    ax.errorbar(deltas[shown], eff[shown, 0], yerr=eff[shown, 1], marker="o", capsize=3, label="WSTS")
    ax.axhline(m, color="0.5", ls="--", lw=1, label=f"uniform over the M = {m} candidates")
    ax.axhline(b, color="C1", ls=":", lw=1, label=f"EM-BS (its top B = {b}, equal weights)")
    ax.set(xscale="log", xlabel="delta (risk aversion)", ylabel="effective candidates 1 / sum w²",
           title="the final step's portfolio weights", ylim=(0, m * 1.08))
    ax.legend(loc="best", fontsize=8)
    dist = np.asarray([r["expected_distinct"] for r in rows])
    kept = np.asarray([np.mean(r["n_distinct"]) for r in rows])
    ax_d.errorbar(deltas[shown], dist[shown, 0], yerr=dist[shown, 1], marker="o", capsize=3,
                  label="expected from the weights")
    ax_d.plot(deltas[shown], kept[shown], marker="x", ls="", color="C3", label="kept by the plans (mean of steps)")
    ax_d.axhline(m * (1 - (1 - 1 / m) ** b), color="0.5", ls="--", lw=1, label="uniform weights")
    ax_d.axhline(b, color="C1", ls=":", lw=1, label="EM-BS")
    ax_d.set(xscale="log", xlabel="delta (risk aversion)", ylabel=f"distinct beams of {b} draws",
             title="the practical beam width", ylim=(0, b * 1.08))
    ax_d.legend(loc="best", fontsize=8)
    if pressure:
        ax_p = axes[2]
        below = np.asarray([r["weight_below_median"] for r in rows])
        ax_p.errorbar(deltas[shown], below[shown, 0], yerr=below[shown, 1], marker="o", capsize=3, label="WSTS")
        ax_p.axhline(0.5, color="0.5", ls="--", lw=1, label="uniform weights")
        if m == 2 * b:  # EM-BS keeps its top B = M / 2 by mu: nothing below the median
            ax_p.axhline(0.0, color="C1", ls=":", lw=1, label=f"EM-BS (keeps its top {b} of {m})")
        top = max(0.55, float(np.max(below[shown, 0] + below[shown, 1])) + 0.03) if shown.any() else 0.55
        ax_p.set(xscale="log", xlabel="delta (risk aversion)", ylabel="weight below the median mu",
                 title="the selection's pressure", ylim=(-0.03, top))
        ax_p.legend(loc="best", fontsize=8)
        ax_r = axes[3]
        embs_ret, embs_se = record["embs"]["predicted_return"]
        if all("predicted_return_gap" in r for r in rows):  # paired with EM-BS on each context
            gap = np.asarray([r["predicted_return_gap"] for r in rows])
            ax_r.errorbar(deltas[shown], gap[shown, 0], yerr=gap[shown, 1], marker="o", capsize=3,
                          label="WSTS - EM-BS, on the same context")
            ax_r.axhline(0.0, color="C1", ls=":", lw=1, label=f"EM-BS (its own: {embs_ret:.0f} ± {embs_se:.0f})")
            ylabel = "mu of the executed plan, minus EM-BS's"
        else:
            ret = np.asarray([r["predicted_return"] for r in rows])
            ax_r.errorbar(deltas[shown], ret[shown, 0], yerr=ret[shown, 1], marker="o", capsize=3, label="WSTS")
            ax_r.axhspan(embs_ret - embs_se, embs_ret + embs_se, color="C1", alpha=0.15, lw=0)
            ax_r.axhline(embs_ret, color="C1", ls=":", lw=1, label="EM-BS (± s.e.)")
            ylabel = "mu of the executed plan"
        ax_r.set(xscale="log", xlabel="delta (risk aversion)", ylabel=ylabel,
                 title="the executed plan's predicted return")
        ax_r.legend(loc="best", fontsize=8)
    for a in axes:
        a.grid(alpha=0.3)
    spread = record["mu_spread_over_sigma"][0]
    d = record.get("before_terminal")
    before = f" from the last {d} steps before a fall" if d else ""
    variant = record.get("wsts_config", {})
    variant = ", ".join(f"{k} {v}" for k, v in variant.items() if (k, v) in (("covariance", "tree"),
                                                                            ("risk", "semivariance")))
    fig.suptitle(f"WSTS{f' ({variant})' if variant else ''} on {record.get('preset', 'the model')}: "
                 f"{record['contexts']} dataset contexts{before}\nthe final candidates' means differ by {spread:.2f} "
                 "of their own sigma (EM-BS's candidates)")
    fig.tight_layout()
    save_png_atomic(fig, out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="a model directory (wsts-jax train's --out)")
    parser.add_argument("--dataset", required=True, help="a D4RL-layout hdf5 (or Minari) file to cut contexts from")
    parser.add_argument("--preset", required=True, help="the planning preset, e.g. halfcheetah-medium-replay")
    parser.add_argument("--contexts", type=int, default=32)
    parser.add_argument("--deltas", default="0.01,0.1,1,10,100", help="comma-separated WSTS deltas")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--before-terminal", type=int, metavar="D",
                        help="cut the windows from the last D steps of episodes that end in a termination (a fall)")
    parser.add_argument("--covariance", choices=("diagonal", "tree"), default="diagonal",
                        help="WSTS's covariance model (PlannerConfig.covariance)")
    parser.add_argument("--risk", choices=("variance", "semivariance"), default="variance",
                        help="WSTS's risk per token (PlannerConfig.risk)")
    parser.add_argument("--out", required=True, help="the result JSON")
    parser.add_argument("--png", help="the figure (optional)")
    args = parser.parse_args(argv)
    try:
        deltas = [float(d) for d in args.deltas.split(",") if d.strip()]
    except ValueError as err:
        raise SystemExit(f"--deltas {args.deltas!r}: expected comma-separated numbers ({err})") from None
    if args.before_terminal is not None and args.before_terminal < 1:
        raise SystemExit(f"--before-terminal {args.before_terminal}: expected a positive number of steps")
    if args.contexts < 2:
        raise SystemExit(f"--contexts {args.contexts}: expected at least 2 (a standard error needs two)")
    model = load_model(args.model)
    wsts_cfg = dataclasses.replace(planner_preset(args.preset, "wsts"), covariance=args.covariance, risk=args.risk)
    record = diagnose(model, load_dataset(args.dataset), planner_preset(args.preset, "embs"), wsts_cfg,
                      args.contexts, deltas, args.seed, args.before_terminal)
    record.update(preset=args.preset, model=args.model, model_digest=model_digest(model), dataset=args.dataset,
                  model_steps=model.metadata.get("steps"), temperature=model.temperature)
    write_json_atomic(args.out, record)
    print(json.dumps({k: v for k, v in record.items() if k != "wsts"}))
    for row in record["wsts"]:
        print(json.dumps(row))
    if args.png:
        print(plot(record, args.png))


if __name__ == "__main__":
    main()

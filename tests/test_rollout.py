"""MPC rollouts: context buffer, scan vs Python loop, early termination, resume, Brax halfcheetah end to end."""

import dataclasses
import functools
import json
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wsts_jax.configs import EvalConfig, ModelConfig, PlannerConfig
from wsts_jax.data import fit
from wsts_jax.envs import make_env
from wsts_jax.envs.functional import FunctionalEnv
from wsts_jax.evaluation import resume
from wsts_jax.evaluation.evaluate import evaluate
from wsts_jax.evaluation.rollout import (
    context_init,
    context_push,
    init_carry,
    make_rollout,
    mpc_step,
    transition_tokens,
)
from wsts_jax.model.checkpoint import TrainedModel
from wsts_jax.model.gpt import init_params
from wsts_jax.planning.beam_search import PlanInfo
from wsts_jax.planning.planners import make_gpt_planner
from wsts_jax.types import TokenLayout

TOY = TokenLayout(obs_dim=2, act_dim=1, n_bins=10)
TOY_MODEL = ModelConfig(obs_dim=2, act_dim=1, n_bins=10, seq_transitions=6, n_layer=1, n_head=2, n_embd=16)
TINY_PLAN = PlannerConfig(method="wsts", horizon=2, beam_width=2, n_expand=2, delta=1.0)
#: The evaluation settings most tests here share, so that each worker compiles their rollout once.
SHARED_CFG = EvalConfig(env="toy", physics=None, n_seeds=3, max_steps=12, chunk_steps=4)
SMALL_CFG = EvalConfig(env="toy", physics=None, n_seeds=2, max_steps=4, chunk_steps=4)


@functools.cache
def toy_model(seed=0) -> TrainedModel:
    """A random model of the toy's layout (made once per process and seed: a TrainedModel is immutable)."""
    rows = np.random.default_rng(seed).normal(size=(500, TOY.transition_dim)).astype(np.float32)
    rows[:, TOY.act_slice] = np.clip(rows[:, TOY.act_slice], -1.0, 1.0)  # the toy env's action bounds
    return TrainedModel(config=TOY_MODEL, params=init_params(TOY_MODEL, jax.random.PRNGKey(seed)),
                        discretizer=fit(rows, 10), temperature=1.0, metadata={"env_name": "toy"})


def test_context_push_matches_list_reference():
    context = context_init(TOY, 3)
    reference = []
    for i in range(7):
        row = jnp.full((TOY.transition_dim,), i)
        context = context_push(context, row)
        reference = (reference + [[i] * TOY.transition_dim])[-3:]  # TT: context[-max_context_transitions:]
        n = int(context.n_past)
        assert n == len(reference)
        np.testing.assert_array_equal(np.asarray(context.past[:n]), reference)


def test_transition_tokens_use_value_placeholder():
    model = toy_model()
    tok = transition_tokens(TOY, model.discretizer, jnp.array([0.1, -0.2]), jnp.array([0.3]), jnp.array(1.5))
    assert int(tok[TOY.value_col]) == TOY.context_value_bin == 9
    np.testing.assert_array_equal(tok[:4], model.discretizer.encode(np.array([0.1, -0.2, 0.3, 1.5])))


def _planner_factory(model, config=TINY_PLAN):
    centers = jnp.asarray(model.discretizer.centers)
    return lambda delta: make_gpt_planner(config, model.config, centers, model.temperature, delta=delta)


def test_scan_rollout_equals_python_loop():
    model = toy_model()
    env = make_env("toy", max_steps=50)
    make_plan = _planner_factory(model)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    carry = jax.vmap(lambda k: init_carry(env, TOY, 5, k, 1.0, horizon=TINY_PLAN.horizon))(keys)
    run = jax.jit(make_rollout(env, TOY, model.discretizer, make_plan, 5, chunk_steps=6))
    scanned = run(model.params, carry)
    step = jax.jit(lambda c: mpc_step(model.params, c, env, TOY, model.discretizer, make_plan, 5))
    for i in range(2):
        one = jax.tree_util.tree_map(lambda x, i=i: x[i], carry)
        for _ in range(6):
            one = step(one)
        np.testing.assert_allclose(float(scanned.episode_return[i]), float(one.episode_return), rtol=1e-5)
        np.testing.assert_array_equal(np.asarray(scanned.context.past[i]), np.asarray(one.context.past))
        np.testing.assert_allclose(np.asarray(scanned.env.obs[i]), np.asarray(one.env.obs), rtol=1e-5, atol=1e-6)


def test_one_compiled_rollout_plans_with_models_of_other_edges_and_temperatures(tmp_path, monkeypatch):
    """The discretizer's edges and the temperature are arguments of the compiled rollout, not constants: a second
    model of the same shapes is planned by the program the first one compiled, with its own values (its twin: the
    rollout with that model's values closed over, jitted on its own)."""
    import wsts_jax.evaluation.evaluate as ev

    cfg = EvalConfig(env="toy", physics=None, n_seeds=2, max_steps=6, chunk_steps=3)  # this test's own program
    first = toy_model()
    second = dataclasses.replace(toy_model(seed=1), temperature=0.7)
    assert not np.array_equal(first.discretizer.edges, second.discretizer.edges)
    traced = []
    monkeypatch.setattr(ev, "make_rollout", lambda *a, **k: (traced.append(1), make_rollout(*a, **k))[1])
    ev._compiled.cache_clear()
    kw = dict(ref_returns=(0.0, 6.0), progress=False, log=lambda *_: None)
    evaluate(first, TINY_PLAN, cfg, str(tmp_path / "first.json"), **kw)
    got = evaluate(second, TINY_PLAN, cfg, str(tmp_path / "second.json"), **kw)[0]
    assert len(traced) == 1  # one trace: the second model reused the first one's program

    env = make_env("toy", max_steps=cfg.max_steps)

    def twin(model):
        carry = jax.vmap(lambda k: init_carry(env, TOY, TINY_PLAN.context_transitions, k, TINY_PLAN.delta,
                                              horizon=TINY_PLAN.horizon))(jax.vmap(jax.random.PRNGKey)(jnp.arange(2)))
        run = jax.jit(make_rollout(env, TOY, model.discretizer, _planner_factory(model),
                                   TINY_PLAN.context_transitions, cfg.chunk_steps))
        for _ in range(cfg.max_steps // cfg.chunk_steps):
            carry = run(model.params, carry)
        return np.asarray(carry.episode_return)

    np.testing.assert_allclose([s["return"] for s in got["seeds"]], twin(second), rtol=1e-5, atol=1e-6)


def _push_right(delta):
    """A fake planner: always push with force +1."""

    def plan(params, tokens, length, key):
        info = PlanInfo(plan=jnp.zeros((1, TOY.transition_dim), jnp.int32), predicted_return=jnp.float32(1.0),
                        predicted_std=jnp.float32(0.0), weights=jnp.ones(1), mu=jnp.ones(1), var=jnp.zeros(1),
                        n_distinct=jnp.ones(1, jnp.int32))
        return jnp.ones((1,)), info

    return plan


class _PaysAfterDone(FunctionalEnv):
    """Breaks the env contract on purpose: an episode that is done keeps paying 1 a step."""

    def step(self, state, action):
        out = super().step(state, action)
        return out.replace(reward=jnp.where(state.done, 1.0, out.reward))


@pytest.mark.parametrize("pays_after_done", [False, True])
def test_early_termination_masks_return_and_length(pays_after_done):
    """Pushing right terminates the point mass after ~14 steps; later steps add nothing, even from an env that
    (against its contract) keeps paying after done: the rollout masks the return itself."""
    model = toy_model()
    env = make_env("toy", max_steps=100)
    carry = init_carry(env, TOY, 5, jax.random.PRNGKey(3), horizon=1)  # _push_right's plans have H = 1
    rollout_env = env
    if pays_after_done:
        rollout_env = _PaysAfterDone(**{f.name: getattr(env, f.name) for f in dataclasses.fields(env)})
    run = jax.jit(make_rollout(rollout_env, TOY, model.discretizer, _push_right, 5, chunk_steps=40))
    out = run(None, jax.tree_util.tree_map(lambda x: x[None], carry))
    # Python reference of the same episode
    state, total, length = carry.env, 0.0, 0
    while not bool(state.done):
        state = env.step(state, jnp.ones((1,)))
        total += float(state.reward)
        length += 1
    assert 10 <= length < 40 and bool(out.env.terminated[0])
    assert int(out.length[0]) == length
    np.testing.assert_allclose(float(out.episode_return[0]), total, rtol=1e-5)
    assert int(out.context.n_past[0]) == 5


def test_evaluate_resumes_after_interruption(tmp_path):
    model = toy_model()
    cfg = SHARED_CFG
    ref = (0.0, 12.0)
    full = evaluate(model, TINY_PLAN, cfg, str(tmp_path / "full.json"), ref_returns=ref, progress=False,
                    log=lambda *_: None)[0]
    out = str(tmp_path / "part.json")
    partial = evaluate(model, TINY_PLAN, cfg, out, ref_returns=ref, progress=False, log=lambda *_: None,
                       stop_after_chunks=1)[0]
    assert not partial["complete"] and partial["steps_done"] == 4
    assert resume.has_state(out + ".state") and resume.load_meta(out + ".state")["steps_done"] == 4
    on_disk = json.load(open(out))
    assert on_disk["complete"] is False and len(on_disk["seeds"]) == 3
    resumed = evaluate(model, TINY_PLAN, cfg, out, ref_returns=ref, progress=False, log=lambda *_: None)[0]
    assert resumed["complete"] and not os.path.exists(out + ".state")
    assert [s["seed"] for s in resumed["seeds"]] == [s["seed"] for s in full["seeds"]] == [0, 1, 2]
    np.testing.assert_allclose([s["return"] for s in resumed["seeds"]], [s["return"] for s in full["seeds"]],
                               rtol=1e-5)
    np.testing.assert_allclose([s["score"] for s in full["seeds"]],
                               [100 * s["return"] / 12.0 for s in full["seeds"]], rtol=1e-6)
    evaluate(model, TINY_PLAN, cfg, out, ref_returns=ref, progress=False, log=lambda *_: None,
             stop_after_chunks=1, force=True)  # a finished run starts again only when forced
    # a time budget spent by the first chunk (compile included) stops there too, and the rerun goes on
    timed = str(tmp_path / "timed.json")
    lines = []
    cut = evaluate(model, TINY_PLAN, cfg, timed, ref_returns=ref, progress=False, log=lines.append,
                   time_budget_s=0.0)[0]
    assert not cut["complete"] and cut["steps_done"] == 4 and "the time budget (0 s)" in lines[-1]
    done = evaluate(model, TINY_PLAN, cfg, timed, ref_returns=ref, progress=False, log=lambda *_: None,
                    time_budget_s=1e9)[0]
    assert done["complete"]
    np.testing.assert_allclose([s["return"] for s in done["seeds"]], [s["return"] for s in full["seeds"]],
                               rtol=1e-5)
    # a budget that ends with the episodes' last chunk finishes the run rather than stopping it
    last = str(tmp_path / "last.json")
    assert evaluate(model, TINY_PLAN, cfg, last, ref_returns=ref, progress=False, log=lambda *_: None,
                    stop_after_chunks=cfg.max_steps // cfg.chunk_steps)[0]["complete"]
    with pytest.raises(ValueError, match="other settings"):
        evaluate(model, PlannerConfig(method="embs", horizon=2, beam_width=2, n_expand=2), cfg, out,
                 ref_returns=ref, progress=False, log=lambda *_: None)


def test_evaluate_refuses_a_planner_discount_other_than_the_value_columns(tmp_path):
    model = toy_model()
    assert model.value_discount is None  # not recorded: not checked
    trained = dataclasses.replace(model, metadata={**model.metadata, "value_discount": 0.95})
    imported = dataclasses.replace(model, metadata={**model.metadata, "tt_args": {"discount": 0.95}})
    cfg = EvalConfig(env="toy", physics=None, n_seeds=1, max_steps=2, chunk_steps=2)
    for m in (trained, imported):
        assert m.value_discount == 0.95
        with pytest.raises(ValueError, match=r"trained with discount 0.95 .* discounts with 0.99 .* "
                                             r"pass --plan-discount 0.95"):
            evaluate(m, TINY_PLAN, cfg, str(tmp_path / "r.json"), ref_returns=(0.0, 12.0), progress=False)
    assert not os.path.exists(tmp_path / "r.json")
    same = dataclasses.replace(TINY_PLAN, discount=0.95)
    assert evaluate(trained, same, cfg, str(tmp_path / "r.json"), ref_returns=(0.0, 12.0), progress=False,
                    log=lambda *_: None)[0]["complete"]


KILLED_RUN = """
import os, signal, sys
from orbax.checkpoint._src.path import async_path
from tests.test_rollout import SHARED_CFG, TINY_PLAN, toy_model
from wsts_jax.evaluation import resume
from wsts_jax.evaluation.evaluate import evaluate

real_rename = async_path.rename


async def rename(src, dst):  # the kill: the second state is written, not yet renamed into place
    if os.path.basename(str(dst)) == "8":
        os.kill(os.getpid(), signal.SIGKILL)
    return await real_rename(src, dst)


async_path.rename = rename
evaluate(toy_model(), TINY_PLAN, SHARED_CFG, sys.argv[1], ref_returns=(0.0, 12.0), progress=False)
"""


def test_a_run_killed_mid_save_resumes_to_the_uninterrupted_result(tmp_path):
    """A process killed (SIGKILL) while it saves its second state leaves the first one in force, beside the
    half-made second; a rerun resumes from the first and ends where an uninterrupted run does, seed for seed."""
    import subprocess
    import sys

    kw = dict(ref_returns=(0.0, 12.0), progress=False, log=lambda *_: None)
    full = evaluate(toy_model(), TINY_PLAN, SHARED_CFG, str(tmp_path / "full.json"), **kw)[0]
    out = str(tmp_path / "killed.json")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", KILLED_RUN, out], cwd=root, env=env, capture_output=True, text=True)
    assert proc.returncode == -9, proc.stderr[-2000:]
    state = out + ".state"
    # the state of step 4 and the half-made one of step 8 (looked at first: opening the folder's orbax manager,
    # as load_meta does, clears the half-made one away in a thread of its own)
    assert len(os.listdir(state)) == 2
    assert resume.load_meta(state)["steps_done"] == 4 and json.load(open(out))["steps_done"] == 4
    with pytest.raises(ValueError, match="other settings"):  # named as such before the arrays' shapes are checked
        evaluate(toy_model(), TINY_PLAN, dataclasses.replace(SHARED_CFG, n_seeds=2), out, **kw)
    logs = []
    resumed = evaluate(toy_model(), TINY_PLAN, SHARED_CFG, out, **{**kw, "log": logs.append})[0]
    assert "resumed at step 4" in logs[0] and resumed["complete"] and not os.path.exists(state)
    assert [s["seed"] for s in resumed["seeds"]] == [0, 1, 2]
    assert [s["return"] for s in resumed["seeds"]] == [s["return"] for s in full["seeds"]]


def test_resume_checks_the_model_and_counts_a_resumed_compile_as_compile(tmp_path):
    model = toy_model()
    cfg = SHARED_CFG
    kw = dict(ref_returns=(0.0, 12.0), progress=False, log=lambda *_: None)
    out = str(tmp_path / "r.json")
    evaluate(model, TINY_PLAN, cfg, out, stop_after_chunks=1, **kw)
    with pytest.raises(ValueError, match="saved by an evaluation of another model"):
        evaluate(toy_model(seed=1), TINY_PLAN, cfg, out, **kw)
    import wsts_jax.data.discretizer as disc

    edges = np.array(model.discretizer.edges)
    edges[model.layout.reward_col] *= 2.0  # same weights, other reward bins (the action bounds unchanged)
    other_bins = dataclasses.replace(model, discretizer=disc.Discretizer(edges, model.discretizer.kind))
    with pytest.raises(ValueError, match="another model"):
        evaluate(other_bins, TINY_PLAN, cfg, out, **kw)
    resumed = evaluate(model, TINY_PLAN, cfg, out, **kw)[0]
    # each call's first chunk counts as its compile: of the resumed call's two chunks (steps 4-12), one is run time
    assert resumed["complete"] and resumed["timing"]["run_steps"] == 4 and resumed["timing"]["compile_s"] > 0


def test_a_seed_names_the_same_episode_in_any_run(tmp_path):
    model = toy_model()
    cfg = SHARED_CFG
    kw = dict(ref_returns=(0.0, 12.0), progress=False, log=lambda *_: None)
    early = evaluate(model, TINY_PLAN, cfg, str(tmp_path / "a.json"), **kw)[0]["seeds"]
    late = evaluate(model, TINY_PLAN, dataclasses.replace(cfg, seed=1), str(tmp_path / "b.json"), **kw)[0]["seeds"]
    assert [s["seed"] for s in early] == [0, 1, 2] and [s["seed"] for s in late] == [1, 2, 3]
    np.testing.assert_allclose([s["return"] for s in late[:2]], [s["return"] for s in early[1:]], rtol=1e-6)


def test_delta_sweep_files_never_share_a_name():
    from wsts_jax.evaluation.evaluate import result_paths

    assert result_paths("r.json", [0.5, 2.0]) == ["r.delta-0.5.json", "r.delta-2.json"]
    close = result_paths("r.json", [0.1234567, 0.1234568])
    assert len(set(close)) == 2 and close[0] == "r.delta-0.1234567.json"
    with pytest.raises(ValueError, match="each delta of a sweep must be given once"):
        result_paths("r.json", [1.0, 1.0])


def test_a_finished_evaluation_is_not_recomputed(tmp_path, monkeypatch):
    import wsts_jax.evaluation.evaluate as ev

    model = toy_model()
    cfg = SMALL_CFG
    out = str(tmp_path / "r.json")
    kw = dict(ref_returns=(0.0, 4.0), progress=False, log=lambda *_: None)
    first = evaluate(model, TINY_PLAN, cfg, out, **kw)[0]
    assert first["complete"]

    def no_rollout(*args, **kwargs):
        raise AssertionError("recomputed a finished evaluation")

    monkeypatch.setattr(ev, "_compiled", no_rollout)
    logs = []
    again = evaluate(model, TINY_PLAN, cfg, out, **{**kw, "log": logs.append})[0]
    assert again == first and "already complete" in logs[0]
    other_kernels = dataclasses.replace(TINY_PLAN, attention="reduce", unroll=0)  # how it plans, not what
    assert evaluate(model, other_kernels, cfg, out, **kw)[0] == first
    named_defaults = dataclasses.replace(TINY_PLAN, compute_dtype="float32", cache_dtype="float32")  # the same
    assert evaluate(model, named_defaults, cfg, out, **kw)[0] == first
    # other settings, another model, other reference returns or name: never silently replaced (a finished run of
    # other settings is an error naming what differs), recomputed only when forced
    other = {"planner_config.compute_dtype: None -> 'bfloat16'": dict(plan=dataclasses.replace(
                 TINY_PLAN, compute_dtype="bfloat16")),  # bf16 compute plans otherwise
             "planner_config.cache_dtype: None -> 'bfloat16'": dict(plan=dataclasses.replace(
                 TINY_PLAN, cache_dtype="bfloat16")),
             "eval_config.seed: 0 -> 1": dict(cfg=dataclasses.replace(cfg, seed=1)),
             "eval_config.n_seeds: 2 -> 3": dict(cfg=dataclasses.replace(cfg, n_seeds=3)),
             "model_digest: ": dict(model=toy_model(seed=1)),
             "reference_returns: [0.0, 4.0] -> [0.0, 8.0]": dict(ref_returns=(0.0, 8.0)),
             "dataset: 'toy' -> 'renamed'": dict(dataset="renamed")}
    for changed, case in other.items():
        args = (case.pop("model", model), case.pop("plan", TINY_PLAN), case.pop("cfg", cfg), out)
        with pytest.raises(ValueError, match=r"holds a complete result of other settings \(.*" + re.escape(changed)):
            evaluate(*args, **{**kw, **case})
        assert json.load(open(out)) == first  # untouched
        with pytest.raises(AssertionError, match="recomputed"):
            evaluate(*args, **{**kw, **case}, force=True)
    with pytest.raises(AssertionError, match="recomputed"):  # force: recompute even the same settings
        evaluate(model, TINY_PLAN, cfg, out, force=True, **kw)
    partial = json.load(open(out)) | {"complete": False}
    with open(out, "w") as f:
        json.dump(partial, f)
    with pytest.raises(AssertionError, match="recomputed"):
        evaluate(model, TINY_PLAN, cfg, out, **kw)


def test_result_files_record_an_implied_dtype_as_the_default_so_they_merge(tmp_path):
    from wsts_jax.evaluation.report import select_results

    model = toy_model()
    cfg = SMALL_CFG
    kw = dict(ref_returns=(0.0, 4.0), progress=False, log=lambda *_: None)
    plain = evaluate(model, TINY_PLAN, cfg, str(tmp_path / "a.json"), **kw)[0]
    named = dataclasses.replace(TINY_PLAN, compute_dtype="float32", cache_dtype="float32")
    more = evaluate(model, named, dataclasses.replace(cfg, seed=2), str(tmp_path / "b.json"), **kw)[0]
    assert more["planner_config"]["compute_dtype"] is None and more["planner_config"]["cache_dtype"] is None
    merged = select_results([plain | {"source": "a"}, more | {"source": "b"}])
    assert [s["seed"] for s in merged[("toy", "wsts")]["seeds"]] == [0, 1, 2, 3]
    half = dataclasses.replace(TINY_PLAN, compute_dtype="bfloat16", cache_dtype="bfloat16")
    bf16 = evaluate(model, half, dataclasses.replace(cfg, seed=4), str(tmp_path / "c.json"), **kw)[0]
    assert bf16["planner_config"]["compute_dtype"] == "bfloat16" and bf16["planner_config"]["cache_dtype"] is None
    with pytest.raises(ValueError, match="differ in planner_config"):
        select_results([plain | {"source": "a"}, bf16 | {"source": "c"}])


def test_steps_done_stops_at_the_episode_limit(tmp_path):
    cfg = EvalConfig(env="toy", physics=None, n_seeds=1, max_steps=5, chunk_steps=3)
    result = evaluate(toy_model(), TINY_PLAN, cfg, str(tmp_path / "r.json"), ref_returns=(0.0, 5.0),
                      progress=False, log=lambda *_: None)[0]
    assert result["complete"] and result["steps_done"] == 5 and result["seeds"][0]["length"] <= 5
    assert result["timing"]["run_steps"] == 3  # the second chunk ran 3 steps; the first one compiled


def test_delta_sweep_writes_one_file_per_delta(tmp_path):
    model = toy_model()
    cfg = dataclasses.replace(SMALL_CFG, n_seeds=1)  # 2 deltas x 1 seed: SMALL_CFG's batch of 2, compiled once
    results = evaluate(model, TINY_PLAN, cfg, str(tmp_path / "sweep.json"), deltas=[0.1, 2.0],
                       ref_returns=(0.0, 4.0), progress=False, log=lambda *_: None)
    assert [r["delta"] for r in results] == [0.1, 2.0]
    assert os.path.exists(tmp_path / "sweep.delta-0.1.json") and os.path.exists(tmp_path / "sweep.delta-2.json")


def test_model_env_mismatch_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="obs"):
        evaluate(toy_model(), TINY_PLAN, EvalConfig(env="halfcheetah", physics="brax", n_seeds=1, max_steps=2),
                 str(tmp_path / "x.json"), progress=False)


def test_brax_halfcheetah_mpc_end_to_end(tmp_path):
    """A few MPC steps of a tiny random model in Brax's halfcheetah (MJX) with WSTS (EM-BS shares the code)."""
    cfg_model = ModelConfig(obs_dim=17, act_dim=6, n_bins=8, seq_transitions=6, n_layer=1, n_head=1, n_embd=8)
    rows = np.random.default_rng(0).normal(size=(300, cfg_model.transition_dim)).astype(np.float32)
    rows[:, 17:23] = np.clip(rows[:, 17:23], -1.0, 1.0)  # halfcheetah's action bounds
    model = TrainedModel(config=cfg_model, params=init_params(cfg_model, jax.random.PRNGKey(0)),
                         discretizer=fit(rows, 8), metadata={"env_name": "halfcheetah-toy"})
    cfg = EvalConfig(env="halfcheetah", physics="brax", n_seeds=2, max_steps=3, chunk_steps=3)
    for method in ("wsts",):
        plan_cfg = PlannerConfig(method=method, horizon=2, beam_width=2, n_expand=2)
        result = evaluate(model, plan_cfg, cfg, str(tmp_path / f"{method}.json"), progress=False,
                          log=lambda *_: None)[0]
        assert result["complete"] and [s["length"] for s in result["seeds"]] == [3, 3]
        assert all(np.isfinite(s["return"]) for s in result["seeds"])


def test_actions_outside_env_bounds_are_an_error(tmp_path):
    """A model whose training actions exceed the env's action bounds (here ±1) was trained for another env."""
    rows = np.random.default_rng(0).normal(size=(500, TOY.transition_dim)).astype(np.float32)
    rows[:, TOY.obs_dim] *= 5.0  # actions up to about ±15
    model = TrainedModel(config=TOY_MODEL, params=init_params(TOY_MODEL, jax.random.PRNGKey(0)),
                         discretizer=fit(rows, 10))
    with pytest.raises(ValueError, match="action"):
        evaluate(model, TINY_PLAN, EvalConfig(env="toy", physics=None, n_seeds=1, max_steps=2),
                 str(tmp_path / "x.json"), ref_returns=(0.0, 1.0), progress=False)

"""Planners: filters, TT's window rule, cached vs naive decode, a Python-loop TT reference, fake models."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.jaxprs import all_eqns
from wsts_jax.configs import ModelConfig, PlannerConfig
from wsts_jax.model.gpt import GPT, init_params
from wsts_jax.planning.beam_search import BeamSearch, BeamState, make_select_wsts
from wsts_jax.planning.decoder import (
    Decoder,
    crop_window,
    default_share_prefix,
    gpt_decoder,
    make_window,
    resolve_share_prefix,
)
from wsts_jax.planning.filters import FILTERED_LOGIT, cdf_filter, sample_token, top_k_filter
from wsts_jax.planning.planners import decode_tokens, make_gpt_planner, make_planner
from wsts_jax.types import TokenLayout

LAYOUT = TokenLayout(obs_dim=3, act_dim=2, n_bins=10)  # T = 7
MODEL = ModelConfig(obs_dim=3, act_dim=2, n_bins=10, seq_transitions=10, n_layer=2, n_head=2, n_embd=16)
CENTERS = jnp.tile(jnp.linspace(-1.0, 1.0, 10), (LAYOUT.transition_dim, 1))  # [T, N]


@pytest.fixture(scope="module")
def params():
    return init_params(MODEL, jax.random.PRNGKey(0))


# ---- filters --------------------------------------------------------------------------------------------------


def test_cdf_filter_hand_example():
    # probs 0.1 0.2 0.3 0.4: ascending cumsum .1 .3 .6 1.0; below 0.6: the first two -> drop p <= 0.2.
    logits = jnp.log(jnp.array([0.2, 0.1, 0.4, 0.3]))
    out = np.asarray(cdf_filter(logits, 0.6))
    assert out[0] == FILTERED_LOGIT and out[1] == FILTERED_LOGIT
    np.testing.assert_allclose(out[2:], np.asarray(logits[2:]))


def _numpy_cdf_filter(logits, threshold):
    p = np.exp(logits - logits.max())
    p /= p.sum()
    order = np.argsort(p, kind="stable")
    cum = 0.0
    drop_upto = p[order[0]]  # TT drops the least likely class even if nothing is below the threshold
    for i in order:
        cum += p[i]
        if cum < threshold:
            drop_upto = p[i]
        else:
            break
    return np.where((p <= drop_upto) & (p < p.max()), FILTERED_LOGIT, logits)


@pytest.mark.parametrize("threshold", [0.05, 0.3, 0.6, 0.9])
def test_cdf_filter_matches_numpy(threshold):
    logits = np.asarray(jax.random.normal(jax.random.PRNGKey(int(threshold * 100)), (11,)) * 2.0)
    np.testing.assert_allclose(cdf_filter(jnp.asarray(logits), threshold), _numpy_cdf_filter(logits, threshold),
                               rtol=1e-6)


def test_cdf_filter_never_drops_the_most_likely_classes():
    # TT's rule would drop every class here: the two tied top classes at 0.6, and at a threshold of 1 whenever
    # the float cumulative sum ends just under 1 (it does for many random rows).
    tied = np.asarray(cdf_filter(jnp.log(jnp.array([0.5, 0.5, 1e-9])), 0.6))
    assert tied[2] == FILTERED_LOGIT and (tied[:2] != FILTERED_LOGIT).all()
    rows = jax.random.normal(jax.random.PRNGKey(3), (500, 101)) * 3.0
    out = np.asarray(jax.vmap(lambda r: cdf_filter(r, 1.0))(rows))
    kept = out != FILTERED_LOGIT
    assert kept.any(axis=1).all()
    np.testing.assert_array_equal(kept[np.arange(500), np.argmax(np.asarray(rows), axis=1)], True)


def test_an_unknown_covariance_is_an_error_not_the_qp():
    with pytest.raises(ValueError, match=r"covariance must be one of \('diagonal', 'qp', 'tree'\), got 'full'"):
        make_select_wsts(1.0, covariance="full")


def test_top_k_filter():
    out = np.asarray(top_k_filter(jnp.array([0.0, 3.0, 1.0, 2.0]), 2))
    assert np.isneginf(out[[0, 2]]).all() and (out[[1, 3]] == [3.0, 2.0]).all()


# ---- TT's window rule -----------------------------------------------------------------------------------------


def _tt_prefix(past_rows, obs, context_transitions, T):
    """TT: prefix = context transitions ++ obs, cropped from the left by whole transitions to fit 5T-1."""
    seq = [int(t) for row in past_rows for t in row] + [int(t) for t in obs]
    block = context_transitions * T - 1
    if len(seq) > block:
        n_crop = -(-(len(seq) - block) // T) * T
        seq = seq[n_crop:]
    return seq


@pytest.mark.parametrize("n_past", [0, 1, 3, 4, 5])
def test_make_window_matches_tt_prefix(n_past):
    T = LAYOUT.transition_dim
    past = np.asarray(jax.random.randint(jax.random.PRNGKey(n_past), (5, T), 0, 10))
    obs = np.array([4, 5, 6])
    tokens, length = make_window(LAYOUT, 5, jnp.asarray(past), jnp.int32(n_past), jnp.asarray(obs))
    expected = _tt_prefix(past[:n_past], obs, 5, T)
    assert int(length) == len(expected) and tokens.shape == (5 * T,)
    assert list(np.asarray(tokens[: int(length)])) == expected
    assert not np.asarray(tokens[int(length):]).any()


def test_crop_window_drops_one_transition():
    T = LAYOUT.transition_dim
    tokens = jnp.arange(5 * T)
    cropped, length = crop_window(LAYOUT, tokens, jnp.int32(5 * T))
    assert int(length) == 4 * T and list(np.asarray(cropped[: 4 * T])) == list(range(T, 5 * T))
    same, length = crop_window(LAYOUT, tokens, jnp.int32(4 * T + 2))
    assert int(length) == 4 * T + 2 and (np.asarray(same) == np.asarray(tokens)).all()


# ---- the compiled planner vs slow twins ------------------------------------------------------------------------


def _window(n_past, key=1):
    past = jax.random.randint(jax.random.PRNGKey(key), (5, LAYOUT.transition_dim), 0, 10)
    return make_window(LAYOUT, 5, past, jnp.int32(n_past), jnp.array([1, 2, 3]))


@functools.cache
def _planner_at_temperature(config, naive):
    """The jitted GPT planner of ``config`` with the calibration temperature an argument, ``(params, tokens, length,
    key, temperature)``: one compile serves every temperature (made once per process)."""
    return jax.jit(lambda p, tokens, length, key, temperature: make_gpt_planner(
        config, MODEL, CENTERS, temperature, naive=naive)(p, tokens, length, key))


#: The WSTS settings several tests plan with; :func:`_plan_wsts` takes the risk aversion as an argument.
WSTS_H3 = PlannerConfig(method="wsts", horizon=3, beam_width=4, n_expand=2)


@functools.cache
def _wsts_planner():
    return jax.jit(lambda p, tokens, length, key, delta: make_gpt_planner(WSTS_H3, MODEL, CENTERS, delta=delta)(
        p, tokens, length, key))


def _plan_wsts(params, tokens, length, key, delta):
    """:data:`WSTS_H3`'s GPT planner at risk aversion ``delta``, compiled once per process for every delta."""
    return _wsts_planner()(params, tokens, length, key, jnp.float32(delta))


@pytest.mark.parametrize(("method", "n_past", "context", "temperature"),
                         [("embs", 5, 5, 1.0), ("wsts", 0, 5, 1.0), ("wsts", 5, 5, 1.0), ("embs", 1, 2, 1.0),
                          ("wsts", 3, 3, 1.0), ("wsts", 5, 5, 2.5)])
def test_cached_planner_equals_naive_planner(params, method, n_past, context, temperature):
    """Same key, same plan: the KV cache (re-encoded at each crop, over the slots the crop can leave filled) is
    exact, for TT's 5-transition window and shorter ones, and both apply the model's calibration temperature."""
    config = PlannerConfig(method=method, horizon=5, beam_width=4, n_expand=2, delta=0.5,
                           context_transitions=context)
    past = jax.random.randint(jax.random.PRNGKey(1), (5, LAYOUT.transition_dim), 0, 10)
    tokens, length = make_window(LAYOUT, context, past, jnp.int32(n_past), jnp.array([1, 2, 3]))
    args = (params, tokens, length, jax.random.PRNGKey(7), jnp.float32(temperature))
    a_fast, info_fast = _planner_at_temperature(config, naive=False)(*args)
    a_slow, info_slow = _planner_at_temperature(config, naive=True)(*args)
    np.testing.assert_array_equal(info_fast.plan, info_slow.plan)
    np.testing.assert_allclose(info_fast.mu, info_slow.mu, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(a_fast, a_slow)


@pytest.mark.parametrize(("share_prefix", "attention", "unroll", "fold"),
                         [(False, "dot", 1, True), (True, "reduce", 1, True), (True, "dot", True, True),
                          (False, "reduce", True, True),
                          (False, "reduce", 1, False), (True, "dot", 1, False)])
def test_planner_variants_give_the_same_plan(params, share_prefix, attention, unroll, fold):
    """The speed options (shared beam cache vs a copy per candidate, dot vs reduce attention, unrolled token
    loops, the model's own weights instead of the fused QKV / folded LayerNorm ones)
    change no plan: same key, same tokens, same moments as the default planner."""
    config = PlannerConfig(method="wsts", horizon=4, beam_width=4, n_expand=3, delta=0.5)
    tokens, length = _window(5)
    default = jax.jit(make_gpt_planner(config, MODEL, CENTERS))
    if unroll is True:  # through the config's own fields (0: fully unrolled), as `wsts-jax evaluate` passes them
        variant = make_gpt_planner(dataclasses.replace(config, attention=attention, unroll=0), MODEL, CENTERS,
                                   share_prefix=share_prefix, fold_weights=fold)
    else:
        variant = make_gpt_planner(config, MODEL, CENTERS, share_prefix=share_prefix, attention=attention,
                                   unroll=unroll, fold_weights=fold)
    variant = jax.jit(variant)
    a_ref, info_ref = default(params, tokens, length, jax.random.PRNGKey(3))
    a_var, info_var = variant(params, tokens, length, jax.random.PRNGKey(3))
    np.testing.assert_array_equal(info_var.plan, info_ref.plan)
    np.testing.assert_allclose(info_var.mu, info_ref.mu, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(a_var, a_ref)


def _tt_reference_greedy_plan(params, past_rows, obs, horizon, discount):
    """TT's beam_plan with one beam and greedy tokens, written as TT does: a growing Python list, the
    crop rule applied before every forward, a full forward per token."""
    model = GPT(MODEL)
    T, block = LAYOUT.transition_dim, 5 * LAYOUT.transition_dim - 1
    seq = [int(t) for row in past_rows for t in row] + [int(t) for t in obs]

    forward = jax.jit(lambda tokens: model.apply({"params": params}, tokens))

    def next_logits():
        window = seq
        if len(window) > block:
            window = window[-(-(len(window) - block) // T) * T:]
        # causal model: padding the window on the right to one fixed length changes no earlier logit
        padded = np.zeros(block, np.int32)
        padded[: len(window)] = window
        return np.asarray(forward(jnp.asarray(padded)))[len(window) - 1]

    def expectation(logits, column):
        p = np.exp(logits - logits.max())
        p /= p.sum()
        return float(np.sum(p[:-1] * np.asarray(CENTERS[column])))

    rewards = np.zeros(horizon + 1)
    start = len(seq) - LAYOUT.obs_dim
    for t in range(horizon):
        for _ in range(LAYOUT.act_dim):
            seq.append(int(np.argmax(next_logits())))
        logits = next_logits()
        rewards[t] = expectation(logits, LAYOUT.reward_col)
        seq.append(int(np.argmax(logits)))
        logits = next_logits()
        rewards[t + 1] = expectation(logits, LAYOUT.value_col)
        seq.append(int(np.argmax(logits)))
        if t < horizon - 1:
            for _ in range(LAYOUT.obs_dim):
                seq.append(int(np.argmax(next_logits())))
    value = float(np.sum(rewards * discount ** np.arange(horizon + 1)))
    return np.asarray(seq[start:]).reshape(horizon, T), value


@pytest.mark.parametrize("n_past", [0, 5])
def test_planner_matches_python_tt_reference(params, n_past):
    """Greedy actions (top-1), one beam: the compiled planner reproduces a plain TT-style Python loop across
    several window crops."""
    config = PlannerConfig(method="embs", horizon=7, beam_width=1, n_expand=1, cdf_act=None, k_act=1)
    past = np.asarray(jax.random.randint(jax.random.PRNGKey(3), (5, LAYOUT.transition_dim), 0, 10))
    obs = np.array([1, 2, 3])
    tokens, length = make_window(LAYOUT, 5, jnp.asarray(past), jnp.int32(n_past), jnp.asarray(obs))
    _, info = jax.jit(make_gpt_planner(config, MODEL, CENTERS))(params, tokens, length, jax.random.PRNGKey(0))
    ref_plan, ref_value = _tt_reference_greedy_plan(params, past[:n_past], obs, 7, config.discount)
    np.testing.assert_array_equal(np.asarray(info.plan), ref_plan)
    np.testing.assert_allclose(float(info.predicted_return), ref_value, rtol=1e-4)


def test_vmap_over_contexts_equals_loop(params):
    def plan(p, tokens, length, key, delta):
        return make_gpt_planner(WSTS_H3, MODEL, CENTERS, delta=delta)(p, tokens, length, key)

    windows = [_window(n, key=n) for n in (0, 3, 5)]
    tokens = jnp.stack([w[0] for w in windows])
    lengths = jnp.stack([w[1] for w in windows])
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    batched = jax.jit(jax.vmap(plan, in_axes=(None, 0, 0, 0, None)))
    actions, infos = batched(params, tokens, lengths, keys, jnp.float32(1.0))
    for i in range(3):
        a, info = _plan_wsts(params, tokens[i], lengths[i], keys[i], 1.0)
        np.testing.assert_allclose(actions[i], a, atol=1e-6)
        np.testing.assert_array_equal(infos.plan[i], info.plan)


# ---- fake models with known logits -----------------------------------------------------------------------------


def _fake_decoder(logits_fn):
    """A Decoder whose state is the window and whose logits are ``logits_fn(tokens, position)``."""

    def encode(params, tokens, length):
        return logits_fn(tokens, length - 1), tokens

    def decode(params, token, position, tokens):
        tokens = tokens.at[position].set(token)
        return logits_fn(tokens, position), tokens

    return Decoder(encode=encode, decode=decode)


def _reward_follows_action(tokens, position):
    """Actions: only bins 1 and 2 possible (equal odds). Reward: one-hot at the bin ``a_0 + a_1`` (the sum of
    the two action tokens, 2..4). Value and observations: bin 0."""
    K = LAYOUT.n_classes
    column_next = (position + 1) % LAYOUT.transition_dim
    big = 30.0
    action_logits = jnp.full((K,), -jnp.inf).at[1].set(0.0).at[2].set(0.0)
    action_sum = tokens[position] + tokens[position - 1]
    reward_logits = jnp.full((K,), -big).at[action_sum].set(big)
    other = jnp.full((K,), -big).at[0].set(big)
    is_action = (column_next >= LAYOUT.obs_dim) & (column_next < LAYOUT.obs_dim + LAYOUT.act_dim)
    return jnp.where(is_action, action_logits,
                     jnp.where(column_next == LAYOUT.reward_col, reward_logits, other))


@pytest.mark.parametrize(("method", "covariance", "delta"),
                         [("embs", "diagonal", 0.0), ("wsts", "diagonal", 0.0), ("wsts", "qp", 0.0),
                          ("wsts", "qp", 0.5), ("wsts", "tree", 0.5)])
def test_fake_model_exact_plan(method, covariance, delta):
    """Reward bin = a_0 + a_1, so the best plan takes action bin 2 twice at every step (also with WSTS's
    jaxopt QP option; a deterministic model has zero variance, so any delta keeps only the best)."""
    config = PlannerConfig(method=method, horizon=3, beam_width=8, n_expand=4, cdf_act=None, delta=delta,
                           covariance=covariance)
    plan = jax.jit(make_planner(config, LAYOUT, CENTERS, _fake_decoder(_reward_follows_action)))
    tokens, length = _window(2)
    action, info = plan(None, tokens, length, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(info.plan[:, LAYOUT.act_slice]), 2)
    np.testing.assert_allclose(action, CENTERS[LAYOUT.obs_dim:LAYOUT.obs_dim + 2, 2])
    r2 = float(CENTERS[LAYOUT.reward_col, 4])
    v0 = float(CENTERS[LAYOUT.value_col, 0])
    expected = sum(0.99**i * r2 for i in range(3)) + 0.99**3 * v0  # hand value: 3 rewards + terminal value
    np.testing.assert_allclose(float(info.predicted_return), expected, rtol=1e-5)


# Per-column centres (each column its own offset), so that a moment taken over the wrong column's centres shows.
OFFSET_CENTERS = CENTERS + 0.1 * jnp.arange(LAYOUT.transition_dim, dtype=jnp.float32)[:, None]


def _risky_or_safe(tokens, position):
    """a_0 in bins {1, 2} (equal odds), a_1 always bin 1. Reward: a_0 = 2 ("risky") puts 0.6 on bin 9 and 0.4 on
    bin 0, a_0 = 1 ("safe") is one-hot on bin 5. Value: 0.5 on bins 3 and 6. Observations: bin 0."""
    K, T = LAYOUT.n_classes, LAYOUT.transition_dim
    col = (position + 1) % T
    none = jnp.full((K,), -jnp.inf)
    a0 = none.at[1].set(0.0).at[2].set(0.0)
    a1 = none.at[1].set(0.0)
    risky = none.at[9].set(jnp.log(0.6)).at[0].set(jnp.log(0.4))
    safe = none.at[5].set(0.0)
    reward = jnp.where(tokens[position - 1] == 2, risky, safe)  # position: the a_1 token; a_0 before it
    value = none.at[3].set(jnp.log(0.5)).at[6].set(jnp.log(0.5))
    obs = none.at[0].set(0.0)
    a0_col = LAYOUT.obs_dim
    return jnp.select([col == a0_col, col == a0_col + 1, col == LAYOUT.reward_col, col == LAYOUT.value_col],
                      [a0, a1, reward, value], obs)


def _risky_or_safe_moments():
    """Hand-computed (E, Var) of the risky and safe rewards and of the value, over OFFSET_CENTERS."""
    c = np.asarray(OFFSET_CENTERS, np.float64)
    r, v = c[LAYOUT.reward_col], c[LAYOUT.value_col]
    risky = (0.6 * r[9] + 0.4 * r[0], 0.6 * 0.4 * (r[9] - r[0]) ** 2)
    safe = (r[5], 0.0)
    value = (0.5 * (v[3] + v[6]), 0.25 * (v[6] - v[3]) ** 2)
    return risky, safe, value


def test_fake_model_moments_by_hand():
    """EM-BS on the risky/safe model keeps the risky action (higher mean) at both steps. The executed plan's
    mean and variance equal WSTS's asset formulas worked by hand: mu = E r_0 + g E r_1 + g^2 E V and
    sigma^2 = Var r_0 + g^-2 Var r_1 + g^-4 Var V, each over its own column's bin centres; the action returned is
    the executed plan's first action."""
    g = 0.99
    config = PlannerConfig(method="embs", horizon=2, beam_width=4, n_expand=4, cdf_act=None, discount=g)
    plan = jax.jit(make_planner(config, LAYOUT, OFFSET_CENTERS, _fake_decoder(_risky_or_safe)))
    action, info = plan(None, *_window(2), jax.random.PRNGKey(0))
    (r_mean, r_var), _, (v_mean, v_var) = _risky_or_safe_moments()
    np.testing.assert_array_equal(np.asarray(info.plan[:, LAYOUT.obs_dim]), 2)
    best = int(np.argmax(np.asarray(info.mu)))
    np.testing.assert_allclose(float(info.predicted_return), r_mean + g * r_mean + g**2 * v_mean, rtol=1e-5)
    np.testing.assert_allclose(float(info.var[best]), r_var + g**-2 * r_var + g**-4 * v_var, rtol=1e-5)
    np.testing.assert_allclose(action, decode_tokens(OFFSET_CENTERS, info.plan[0, LAYOUT.act_slice],
                                                     LAYOUT.act_slice))
    np.testing.assert_allclose(action, [OFFSET_CENTERS[LAYOUT.obs_dim, 2], OFFSET_CENTERS[LAYOUT.obs_dim + 1, 1]])


def _risky_beside_safe_key(plan, mu_risky, mu_safe):
    """A key whose final candidates hold a risky candidate 0 beside a safe one: (key, action, info)."""
    for seed in range(50):
        action, info = plan(None, *_window(2), jax.random.PRNGKey(seed))
        mu = np.asarray(info.mu)
        if np.isclose(mu[0], mu_risky) and np.isclose(mu, mu_safe).any():
            return jax.random.PRNGKey(seed), action, info
    pytest.fail("no key gave a risky candidate 0 beside a safe one")


def test_wsts_executes_the_top_weight_not_the_top_mean():
    """execute="weight", one step, delta 10: the risky candidates have the higher mean, but the mean-variance
    weights favour the safe ones, and the executed plan is the candidate of largest weight, so its first action is
    safe. The key is one where candidate 0 is risky, so returning candidate 0's action instead of the executed one
    would show."""
    g = 0.99
    config = PlannerConfig(method="wsts", horizon=1, beam_width=2, n_expand=4, cdf_act=None, discount=g, delta=10.0,
                           execute="weight")
    plan = jax.jit(make_planner(config, LAYOUT, OFFSET_CENTERS, _fake_decoder(_risky_or_safe)))
    (r_mean, r_var), (s_mean, _), (v_mean, v_var) = _risky_or_safe_moments()
    mu_risky, mu_safe = r_mean + g * v_mean, s_mean + g * v_mean
    _, action, info = _risky_beside_safe_key(plan, mu_risky, mu_safe)
    mu = np.asarray(info.mu)
    np.testing.assert_allclose(mu.max(), mu_risky, rtol=1e-5)
    np.testing.assert_allclose(float(info.predicted_return), mu_safe, rtol=1e-5)
    np.testing.assert_allclose(float(info.predicted_std), np.sqrt(g**-2 * v_var), rtol=1e-5)
    assert int(info.plan[0, LAYOUT.obs_dim]) == 1
    np.testing.assert_allclose(action, [OFFSET_CENTERS[LAYOUT.obs_dim, 1], OFFSET_CENTERS[LAYOUT.obs_dim + 1, 1]])
    w = np.asarray(info.weights)
    assert w[np.isclose(mu, mu_safe)].min() > w[np.isclose(mu, mu_risky)].max()


def test_the_two_execute_rules_pick_different_actions():
    """Same model, key and weights: execute="mean" (the default, Algorithm 1's C.max()) takes the risky first
    action of highest mean, execute="weight" the safe one the portfolio weights most."""
    g = 0.99
    (r_mean, _), (s_mean, _), (v_mean, _) = _risky_or_safe_moments()
    mu_risky, mu_safe = r_mean + g * v_mean, s_mean + g * v_mean
    actions = {}
    for execute in ("mean", "weight"):
        config = PlannerConfig(method="wsts", horizon=1, beam_width=2, n_expand=4, cdf_act=None, discount=g,
                               delta=10.0, execute=execute)
        plan = jax.jit(make_planner(config, LAYOUT, OFFSET_CENTERS, _fake_decoder(_risky_or_safe)))
        key, _, _ = _risky_beside_safe_key(plan, mu_risky, mu_safe)
        actions[execute], info = plan(None, *_window(2), key)
        w, mu = np.asarray(info.weights), np.asarray(info.mu)
        best = int(np.argmax(mu if execute == "mean" else w))
        np.testing.assert_allclose(float(info.predicted_return), mu[best], rtol=1e-6)
    assert PlannerConfig().execute == "mean"
    np.testing.assert_allclose(actions["mean"][0], OFFSET_CENTERS[LAYOUT.obs_dim, 2])  # risky a_0
    np.testing.assert_allclose(actions["weight"][0], OFFSET_CENTERS[LAYOUT.obs_dim, 1])  # safe a_0


def test_semivariance_counts_only_the_downside():
    """risk="semivariance": the risky reward (0.6 on bin 9, 0.4 on bin 0) has the downside 0.4 (r_0 - E)^2, the
    one-hot safe reward none; the candidates' variances are these, discounted as the variance is."""
    g = 0.99
    config = PlannerConfig(method="wsts", horizon=1, beam_width=2, n_expand=4, cdf_act=None, discount=g, delta=1.0,
                           risk="semivariance")
    plan = jax.jit(make_planner(config, LAYOUT, OFFSET_CENTERS, _fake_decoder(_risky_or_safe)))
    _, info = plan(None, *_window(2), jax.random.PRNGKey(0))
    c = np.asarray(OFFSET_CENTERS, np.float64)
    r, v = c[LAYOUT.reward_col], c[LAYOUT.value_col]
    r_mean = 0.6 * r[9] + 0.4 * r[0]
    v_mean = 0.5 * (v[3] + v[6])
    down_r, down_v = 0.4 * (r[0] - r_mean) ** 2, 0.5 * (v[3] - v_mean) ** 2
    mu, var = np.asarray(info.mu), np.asarray(info.var)
    risky = np.isclose(mu, r_mean + g * v_mean)
    assert risky.any() and (~risky).any()
    np.testing.assert_allclose(var[risky], down_r + g**-2 * down_v, rtol=1e-5)
    np.testing.assert_allclose(var[~risky], g**-2 * down_v, rtol=1e-5)


def _hand_state(lineage, reward_var):
    """A BeamState holding only what the covariance reads (M candidates)."""
    m = lineage.shape[0]
    zeros = jnp.zeros((m, 1))
    return BeamState(tokens=zeros, length=jnp.int32(0), logits=zeros, cache=None, plan=zeros,
                     reward_mean=jnp.zeros_like(reward_var), reward_var=reward_var, lineage=lineage)


def test_tree_covariance_by_hand():
    """Four candidates after step 1 (H = 3): 0 and 1 share their step-0 ancestor, 2 and 3 are duplicates' children
    of another; Sigma_jl = [same step-0 ancestor] Var r_0 + [j = l] (g^-2 Var r_1 + g^-4 Var V_1). Its diagonal is
    candidate_moments' variance."""
    g = 0.9
    config = PlannerConfig(method="wsts", horizon=3, beam_width=2, n_expand=2, discount=g, covariance="tree")
    search = BeamSearch(layout=LAYOUT, config=config, decoder=None, centers=CENTERS, select=None)
    lineage = jnp.array([[5, 0, 0], [5, 1, 0], [2, 2, 0], [2, 3, 0]], jnp.int32)
    var0 = jnp.array([1.0, 1.0, 3.0, 3.0])  # shared step-0 variance per ancestor
    var1 = jnp.array([0.5, 0.7, 0.2, 0.4])
    value = jnp.array([2.0, 1.0, 4.0, 8.0])
    reward_var = jnp.stack([var0, var1, value, jnp.full(4, 99.0)], axis=1)  # [M, H + 1]; past k + 1 unused
    cov = np.asarray(search.candidate_covariance(_hand_state(lineage, reward_var), jnp.int32(1)))
    own = np.asarray(g**-2 * var1 + g**-4 * value)
    want = np.array([[1.0, 1.0, 0, 0], [1.0, 1.0, 0, 0], [0, 0, 3.0, 3.0], [0, 0, 3.0, 3.0]]) + np.diag(own)
    np.testing.assert_allclose(cov, want, rtol=1e-6)
    _, var = search.candidate_moments(_hand_state(lineage, reward_var), jnp.int32(1))
    np.testing.assert_allclose(np.diag(cov), var, rtol=1e-6)
    assert np.linalg.eigvalsh(cov).min() > -1e-6


def test_tree_planner_records_its_ancestry(params):
    """A GPT plan with the tree covariance: the final weights are a distribution, the executed plan is the top mean,
    and after H steps the diagonal of the planner's covariance is the variance it reports."""
    config = PlannerConfig(method="wsts", horizon=3, beam_width=4, n_expand=2, delta=1.0, covariance="tree")
    tokens, length = _window(3)
    _, info = jax.jit(make_gpt_planner(config, MODEL, CENTERS))(params, tokens, length, jax.random.PRNGKey(2))
    w = np.asarray(info.weights)
    assert (w >= 0).all() and abs(w.sum() - 1) < 1e-5
    np.testing.assert_allclose(float(info.predicted_return), float(np.max(info.mu)), rtol=1e-6)


@pytest.mark.parametrize("attention", ["dot", "reduce"])
def test_every_decoder_callback_applies_the_temperature(params, attention):
    """The calibration temperature divides the logits of every callback (encode, the prefix re-encode, decode,
    branch decode): a plan can hide a missing one (the obs tokens are argmaxed), so each is checked alone."""
    tokens, length = _window(3)

    @jax.jit
    def callbacks(temperature):
        dec = gpt_decoder(MODEL, temperature, branch_slots=3, attention=attention)
        weights = dec.prepared(params)
        enc, cache = dec.encode(weights, tokens, length)
        pre, _ = dec.encode_within(weights, tokens, length, tokens.shape[-1] - LAYOUT.transition_dim)
        step, cache = dec.decode(weights, jnp.int32(1), length, cache)
        branch = dec.make_branch(cache, length + 1)
        br, _ = dec.step_branch(weights, jnp.int32(2), length + 1, cache, branch)
        return enc, pre, step, br

    out = {temperature: callbacks(jnp.float32(temperature)) for temperature in (1.0, 2.5)}
    for one, hot in zip(out[1.0], out[2.5], strict=True):
        np.testing.assert_allclose(hot, one / 2.5, rtol=1e-5, atol=1e-6)


def test_sample_token_divides_by_the_temperature():
    logits = jnp.log(jnp.array([0.1, 0.2, 0.3, 0.4]))
    keys = jax.random.split(jax.random.PRNGKey(0), 200)
    hot = jax.vmap(lambda k: sample_token(k, logits, None, None, 3.0))(keys)
    want = jax.vmap(lambda k: jax.random.categorical(k, logits / 3.0))(keys)
    plain = jax.vmap(lambda k: sample_token(k, logits, None, None, 1.0))(keys)
    np.testing.assert_array_equal(hot, want)
    assert (np.asarray(hot) != np.asarray(plain)).any()


def test_one_step_plan_is_brute_force_argmax(params):
    """H = 1 with enough candidates to see every action token: EM-BS = argmax over all action tokens of
    E[r] + g E[V], enumerated with the full forward."""
    lay = TokenLayout(obs_dim=3, act_dim=1, n_bins=3)
    model_cfg = ModelConfig(obs_dim=3, act_dim=1, n_bins=3, seq_transitions=6, n_layer=1, n_head=1, n_embd=8)
    p = init_params(model_cfg, jax.random.PRNGKey(4))
    centers = jnp.tile(jnp.array([-1.0, 0.0, 2.0]), (lay.transition_dim, 1))
    config = PlannerConfig(method="embs", horizon=1, beam_width=8, n_expand=8, cdf_act=None)
    forward = jax.jit(lambda seq: GPT(model_cfg).apply({"params": p}, seq[None])[0, -1])  # last logits
    obs = jnp.array([0, 1, 2])
    tokens, length = make_window(lay, 5, jnp.zeros((5, lay.transition_dim), jnp.int32), jnp.int32(0), obs)
    _, info = jax.jit(make_gpt_planner(config, model_cfg, centers))(p, tokens, length, jax.random.PRNGKey(1))

    def score(action):
        seq = jnp.concatenate([obs, jnp.array([action])])
        logits = forward(seq)
        r_probs = jax.nn.softmax(logits)
        r_tok = int(jnp.argmax(logits))
        v_logits = forward(jnp.concatenate([seq, jnp.array([r_tok])]))
        v_probs = jax.nn.softmax(v_logits)
        return float(jnp.sum(r_probs[:3] * centers[0]) + 0.99 * jnp.sum(v_probs[:3] * centers[0]))

    scores = [score(a) for a in range(lay.n_classes)]  # the stop class is a samplable action token in TT
    assert int(info.plan[0, lay.obs_dim]) == int(np.argmax(scores))
    np.testing.assert_allclose(float(info.predicted_return), max(scores), rtol=1e-5)


def test_wsts_delta_zero_is_greedy_selection(params):
    """delta = 0: all weight on the best candidate, so every step keeps one distinct beam."""
    tokens, length = _window(3)
    _, info = _plan_wsts(params, tokens, length, jax.random.PRNGKey(2), 0.0)
    np.testing.assert_array_equal(info.n_distinct, 1)
    np.testing.assert_allclose(float(info.predicted_return), float(jnp.max(info.mu)))
    np.testing.assert_allclose(float(jnp.sum(info.weights)), 1.0, rtol=1e-6)


def test_wsts_weights_are_a_distribution_and_beams_shrink(params):
    tokens, length = _window(5)
    _, info = _plan_wsts(params, tokens, length, jax.random.PRNGKey(3), 1e-3)
    w = np.asarray(info.weights)
    assert (w >= 0).all() and abs(w.sum() - 1) < 1e-5
    assert (np.asarray(info.n_distinct) <= WSTS_H3.beam_width).all() and (np.asarray(info.n_distinct) >= 1).all()
    # the executed trajectory is the final candidate of highest mean (execute="mean", the default)
    best = int(np.argmax(np.asarray(info.mu)))
    np.testing.assert_allclose(float(info.predicted_return), float(info.mu[best]), rtol=1e-6)
    np.testing.assert_allclose(float(info.predicted_std), float(np.sqrt(info.var[best])), rtol=1e-5)


def test_bad_planner_config_is_an_error():
    with pytest.raises(ValueError, match="method = .bogus.: expected one of"):
        PlannerConfig(method="bogus")
    unchecked = PlannerConfig()
    object.__setattr__(unchecked, "method", "bogus")  # past the config's own check: the planner still refuses
    with pytest.raises(ValueError, match="unknown planner method 'bogus'"):
        make_planner(unchecked, LAYOUT, CENTERS, _fake_decoder(_reward_follows_action))
    with pytest.raises(ValueError, match="block size"):
        make_gpt_planner(PlannerConfig(context_transitions=20), MODEL, CENTERS)
    with pytest.raises(ValueError, match="context_transitions=1 with horizon 3"):
        make_gpt_planner(PlannerConfig(context_transitions=1, horizon=3), MODEL, CENTERS)
    with pytest.raises(ValueError, match="naive=True keeps no KV cache"):
        make_gpt_planner(PlannerConfig(), MODEL, CENTERS, naive=True, cache_dtype="bfloat16")
    with pytest.raises(ValueError, match="naive=True decodes by a full forward per token: attention='reduce'"):
        make_gpt_planner(PlannerConfig(attention="reduce"), MODEL, CENTERS, naive=True)
    with pytest.raises(ValueError, match=r"unroll.*an integer >= 0 \(0: full\)"):
        PlannerConfig(unroll=-1)
    with pytest.raises(ValueError, match="attention"):
        PlannerConfig(attention="flash")


def test_encode_within_equals_encode(params):
    """The planner's re-encode over the first ``n`` slots (gpt_decoder's encode_prefix) gives ``encode``'s
    logits and cache (in its valid slots); a decoder without encode_prefix falls back to ``encode`` on the
    whole window."""
    tokens, length = _window(3, key=4)  # 3 past transitions + obs: 24 valid slots of C + 1 = 35
    tokens, length = tokens.at[length:length + 4].set(1), length + 4  # 4 whole transitions: C + 1 - T = 28
    decoder = gpt_decoder(MODEL)
    weights = decoder.prepared(params)
    n = tokens.shape[-1] - LAYOUT.transition_dim
    want_logits, want = jax.jit(decoder.encode)(weights, tokens, length)
    got_logits, got = jax.jit(lambda t, n_: decoder.encode_within(weights, t, n_, n))(tokens, length)
    np.testing.assert_allclose(got_logits, want_logits, atol=2e-5)
    assert got.k.shape == want.k.shape
    # the valid slots agree; the rest (padding, never attended before it is overwritten) may differ
    np.testing.assert_allclose(got.k[:, :, :length], want.k[:, :, :length], atol=2e-5)
    np.testing.assert_allclose(got.v[:, :, :length], want.v[:, :, :length], atol=2e-5)
    plain_logits, plain = decoder._replace(encode_prefix=None).encode_within(weights, tokens, length, n)
    assert plain.k.shape == got.k.shape
    np.testing.assert_allclose(plain_logits, got_logits, atol=2e-5)
    np.testing.assert_allclose(plain.k[:, :, :length], got.k[:, :, :length], atol=2e-5)


@pytest.mark.parametrize("branch_slots", [0, 3])
def test_xla_decoder_fuses_the_qkv_weights_once_per_plan(params, branch_slots):
    """gpt_decoder's prepare hands the callbacks :class:`~wsts_jax.model.decode.DecodeWeights`: one QKV weight per
    block (so the token loop does not concatenate three) and the folded LayerNorm weights; they decode like the
    unfolded ones (``fold_weights=False``)."""
    decoder = gpt_decoder(MODEL, branch_slots=branch_slots)
    prepared = decoder.prepared(params)
    assert prepared.fold and len(prepared.blocks) == MODEL.n_layer
    for block in prepared.blocks:
        assert block.qkv.kernel.shape == (MODEL.n_embd, 3 * MODEL.n_embd)
        assert block.ln1_qkv.kernel.shape == (MODEL.n_embd, 3 * MODEL.n_embd)
        assert block.ln2_fc.kernel.shape == (MODEL.n_embd, 4 * MODEL.n_embd)
    plain = gpt_decoder(MODEL, branch_slots=branch_slots, fold_weights=False).prepared(params)
    assert not plain.fold
    tokens, length = _window(3, key=5)
    want_logits, want = decoder.encode(plain, tokens, length)
    got_logits, got = decoder.encode(prepared, tokens, length)
    np.testing.assert_allclose(got_logits, want_logits, atol=2e-5)
    want_logits, _ = decoder.decode(plain, tokens[length], length, want)
    got_logits, _ = decoder.decode(prepared, tokens[length], length, got)
    np.testing.assert_allclose(got_logits, want_logits, atol=2e-5)


@pytest.mark.parametrize("attention", ["dot", "reduce"])
def test_bf16_cache_is_stored_in_bf16(params, attention):
    """cache_dtype="bfloat16" stores the KV cache in bf16 (encode, decode writes, branches); decoded logits stay
    within bf16 rounding of the float32 cache's; the planner runs on it with and without shared prefixes."""
    tokens, length = _window(5)
    logits = {}
    for dtype in (None, "bfloat16"):
        decoder = gpt_decoder(MODEL, branch_slots=3, attention=attention, cache_dtype=dtype)

        @jax.jit
        def calls(params, decoder=decoder):
            weights = decoder.prepared(params)
            _, cache = decoder.encode(weights, tokens, length)
            out, cache = decoder.decode(weights, jnp.int32(1), length, cache)
            branch = decoder.branch(cache, length + 1)
            out_b, branch = decoder.decode_branch(weights, jnp.int32(2), length + 1, cache, branch)
            return out, out_b, cache, branch

        out, out_b, cache, branch = calls(params)
        logits[dtype] = (out, out_b)
        want = jnp.float32 if dtype is None else jnp.bfloat16
        assert cache.k.dtype == cache.v.dtype == branch.k.dtype == branch.v.dtype == want
    for a, b in zip(logits[None], logits["bfloat16"], strict=True):
        assert 0.0 < float(jnp.max(jnp.abs(a - b))) < 2e-2  # changed, by bf16 rounding only
    config = PlannerConfig(method="embs", horizon=3, beam_width=4, n_expand=2)
    for share in (False, True):
        _, info = jax.jit(make_gpt_planner(config, MODEL, CENTERS, share_prefix=share, attention=attention,
                                           cache_dtype="bfloat16"))(params, tokens, length, jax.random.PRNGKey(3))
        assert np.isfinite(float(info.predicted_return))


def test_planner_config_attention_reaches_the_decoder(params):
    """PlannerConfig.attention (--plan-attention) picks the decode kernel, by the field or by the argument, which
    overrides it: "dot" attends with dot products, "reduce" with multiply-reduce passes (fewer dot_generals)."""
    tokens, length = _window(5)
    config = PlannerConfig(method="embs", horizon=2, beam_width=2, n_expand=2)

    def traced(cfg, **kw):
        plan = make_gpt_planner(cfg, MODEL, CENTERS, **kw)
        return str(jax.make_jaxpr(plan)(params, tokens, length, jax.random.PRNGKey(0)))

    def dots(cfg, **kw):
        return traced(cfg, **kw).count("dot_general")

    dot, reduce = (dataclasses.replace(config, attention=a) for a in ("dot", "reduce"))
    assert dots(dot) > dots(reduce)
    assert dots(dot, attention="reduce") == dots(reduce) and dots(reduce, attention="dot") == dots(dot)


def test_planner_unroll_reaches_the_token_loops(params):
    """PlannerConfig.unroll (0: full) and the ``unroll`` argument, which overrides it, are the per-token scans'
    unroll: 1 by default, their length when full."""
    tokens, length = _window(5)
    config = PlannerConfig(method="embs", horizon=2, beam_width=2, n_expand=2)

    def token_scans(cfg, **kw):  # (length, unroll) of each scan over a transition's tokens
        jaxpr = jax.make_jaxpr(make_gpt_planner(cfg, MODEL, CENTERS, **kw))(params, tokens, length,
                                                                            jax.random.PRNGKey(0))
        found = [(e.params["length"], e.params["unroll"]) for e in all_eqns(jaxpr)
                 if e.primitive.name == "scan" and e.params["length"] in (LAYOUT.act_dim, LAYOUT.obs_dim)]
        assert found, "no per-token scan found"
        return found

    assert all(u == 1 for _, u in token_scans(config))
    assert all(u == n for n, u in token_scans(dataclasses.replace(config, unroll=0)))
    assert all(u == 2 for _, u in token_scans(dataclasses.replace(config, unroll=2)))
    assert all(u == n for n, u in token_scans(dataclasses.replace(config, unroll=2), unroll=True))
    assert all(u == n for n, u in token_scans(dataclasses.replace(config, unroll=2), unroll=0))
    with pytest.raises(ValueError, match=r"unroll = False: expected an integer >= 0"):
        PlannerConfig(unroll=False)


def test_planner_config_cache_dtype_is_the_planners(params):
    """PlannerConfig.cache_dtype (the CLI's --plan-cache-dtype) plans as the explicit argument does, and differs
    from the float32 cache's plan only through the cache (same key)."""
    tokens, length = _window(5)
    config = PlannerConfig(method="embs", horizon=3, beam_width=4, n_expand=2)
    key = jax.random.PRNGKey(3)
    by_arg = jax.jit(make_gpt_planner(config, MODEL, CENTERS, cache_dtype="bfloat16"))(params, tokens, length, key)
    bf16 = dataclasses.replace(config, cache_dtype="bfloat16")
    by_cfg = jax.jit(make_gpt_planner(bf16, MODEL, CENTERS))(params, tokens, length, key)
    jax.tree_util.tree_map(np.testing.assert_array_equal, by_arg, by_cfg)
    fp32 = jax.jit(make_gpt_planner(bf16, MODEL, CENTERS, cache_dtype="float32"))(params, tokens, length, key)
    plain = jax.jit(make_gpt_planner(config, MODEL, CENTERS))(params, tokens, length, key)
    jax.tree_util.tree_map(np.testing.assert_array_equal, fp32, plain)  # the argument overrides the config
    with pytest.raises(ValueError, match="keeps no KV cache"):
        make_gpt_planner(bf16, MODEL, CENTERS, naive=True)
    with pytest.raises(ValueError, match="cache_dtype"):
        PlannerConfig(cache_dtype="float16")


def test_share_prefix_resolution():
    assert resolve_share_prefix(None, "dot") == default_share_prefix()  # the backend's default when not given
    assert resolve_share_prefix(True, "reduce") and not resolve_share_prefix(False, None)


def test_decoder_callbacks_get_what_prepare_returned():
    """A decoder's ``prepare`` runs on the planner's params, and every callback gets its result."""
    seen = []
    base = _fake_decoder(lambda tokens, position: jnp.zeros(LAYOUT.n_classes))

    def track(name, fn):
        def wrapped(p, *args):
            seen.append((name, sorted(p)))  # the params' keys: static, so recordable while tracing
            return fn(p, *args)
        return wrapped

    decoder = base._replace(prepare=lambda p: {"prepared": p["raw"]}, encode=track("encode", base.encode),
                            decode=track("decode", base.decode))
    config = PlannerConfig(method="embs", horizon=2, beam_width=2, n_expand=2)
    plan = make_planner(config, LAYOUT, CENTERS, decoder)
    tokens, length = _window(1)
    jax.make_jaxpr(plan)({"raw": jnp.zeros(())}, tokens, length, jax.random.PRNGKey(0))
    assert {name for name, _ in seen} == {"encode", "decode"}
    assert all(keys == ["prepared"] for _, keys in seen)


def test_planner_config_compute_dtype_plans_the_model_in_that_dtype(params):
    """PlannerConfig.compute_dtype (the CLI's --plan-compute-dtype) plans a float32 model as the same model
    configured in bf16 would, through the argument and the config alike; the cache follows unless set."""
    tokens, length = _window(5)
    config = PlannerConfig(method="embs", horizon=3, beam_width=4, n_expand=2)
    key = jax.random.PRNGKey(3)
    run = lambda cfg, model=MODEL, **kw: jax.jit(make_gpt_planner(cfg, model, CENTERS, **kw))(  # noqa: E731
        params, tokens, length, key)
    want = run(config, dataclasses.replace(MODEL, dtype="bfloat16"))
    bf16 = dataclasses.replace(config, compute_dtype="bfloat16")
    for got in (run(config, compute_dtype="bfloat16"), run(bf16)):
        jax.tree_util.tree_map(np.testing.assert_array_equal, got, want)
    fp32 = run(config)
    assert not np.allclose(np.asarray(fp32[1].mu), np.asarray(want[1].mu), rtol=0, atol=1e-7)  # bf16 rounding
    np.testing.assert_allclose(np.asarray(fp32[1].mu), np.asarray(want[1].mu), rtol=0.05, atol=0.05)
    jax.tree_util.tree_map(np.testing.assert_array_equal, run(bf16, compute_dtype="float32"), fp32)  # arg wins
    # bf16 compute over a float32 cache is its own setting
    mixed = run(bf16, cache_dtype="float32")
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(mixed),
                                                       jax.tree_util.tree_leaves(want), strict=True))
    with pytest.raises(ValueError, match="compute_dtype = 'float16'"):
        PlannerConfig(compute_dtype="float16")

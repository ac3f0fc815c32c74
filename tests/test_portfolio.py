"""Tests for wsts_jax.planning.portfolio: closed-form mean-variance weights, the QP cross-check, sampling."""

import itertools
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wsts_jax.planning.portfolio import (
    VAR_FLOOR,
    count_distinct,
    effective_candidates,
    expected_distinct,
    mean_variance_weights,
    mean_variance_weights_cov,
    sample_beams,
)

# The solvers as the planner runs them, jitted (once per input shape; delta is an argument). Called eagerly, every
# call dispatched each op on its own, and jaxopt's loop was compiled anew per call.
weights = jax.jit(mean_variance_weights)
weights_cov = jax.jit(mean_variance_weights_cov)


def brute_force_weights(mu, var, delta):
    """Exact reference in rational arithmetic: enumerate every support S, solve the equality-constrained
    optimum on S, keep the feasible (w >= 0) one with the best utility; returned as float64. Independent of the
    sort/prefix logic under test, and of rounding (a float64 solve loses a 1e-12 variance beside unit ones)."""
    mu = [Fraction(float(x)) for x in np.asarray(mu, np.float64)]
    var = [Fraction(float(x)) for x in np.asarray(var, np.float64)]
    delta = Fraction(float(delta))
    m = len(mu)
    best, best_u = None, None
    for k in range(1, m + 1):
        for support in itertools.combinations(range(m), k):
            a = {j: 1 / (delta * var[j]) for j in support}
            lam = (sum(a[j] * mu[j] for j in support) - 1) / sum(a.values())
            w = [a[j] * (mu[j] - lam) if j in a else Fraction(0) for j in range(m)]
            if min(w) < 0:
                continue
            u = sum(wj * mj for wj, mj in zip(w, mu, strict=True)) - delta / 2 * sum(
                vj * wj * wj for wj, vj in zip(w, var, strict=True)
            )
            if best_u is None or u > best_u:
                best, best_u = w, u
    return np.array([float(x) for x in best])


def random_problem(rng, m, scale=1.0):
    mu = rng.normal(size=m) * scale
    var = rng.uniform(0.05, 4.0, size=m) * scale  # differing variances
    return mu.astype(np.float32), var.astype(np.float32)


def check_simplex(w, atol=1e-5):
    w = np.asarray(w)
    assert np.all(np.isfinite(w))
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(), 1.0, atol=atol)


@pytest.mark.parametrize("delta", [0.05, 0.5, 2.0, 20.0])
def test_matches_float64_brute_force(delta):
    rng = np.random.default_rng(0)
    max_err = 0.0
    for m in [1, 2, 3, 5, 8]:
        for _ in range(10):
            mu, var = random_problem(rng, m)
            w = np.asarray(weights(mu, var, delta))
            ref = brute_force_weights(mu, var, delta)
            max_err = max(max_err, np.abs(w - ref).max())
            check_simplex(w)
    assert max_err < 2e-6, max_err


def test_low_variance_candidate_behind_high_variance_ones():
    """A tiny variance dwarfs the others' precisions: an active-set test that differences cumulative sums loses
    it in float32 (the candidate came out inactive yet took nearly all the weight)."""
    np.testing.assert_allclose(
        mean_variance_weights(jnp.array([0.0, -6.0]), jnp.array([100.0, 1e-5]), 0.1), [0.6, 0.4], atol=1e-5
    )
    rng = np.random.default_rng(1)
    max_err = 0.0
    for _ in range(60):
        m = int(rng.integers(2, 9))
        mu = (rng.normal(size=m) * 10.0 ** rng.uniform(-2, 2) + rng.uniform(-300, 300)).astype(np.float32)
        var = (10.0 ** rng.uniform(-7, 3, size=m)).astype(np.float32)
        if rng.random() < 0.3:
            var[rng.integers(m)] = 0.0
        delta = float(10.0 ** rng.uniform(-1, 0.5))
        w = np.asarray(weights(mu, var, delta))
        check_simplex(w)
        max_err = max(max_err, np.abs(w - brute_force_weights(mu, np.maximum(var, VAR_FLOOR), delta)).max())
    assert max_err < 1e-6, max_err


def test_not_euclidean_projection():
    # With differing variances the optimum is not the Euclidean projection of mu/delta onto the simplex.
    mu = np.array([1.0, 0.9, 0.0], np.float32)
    var = np.array([4.0, 0.25, 1.0], np.float32)
    w = np.asarray(mean_variance_weights(mu, var, 1.0))
    ref = brute_force_weights(mu, var, 1.0)
    np.testing.assert_allclose(w, ref, atol=1e-6)
    # Euclidean projection of mu/delta: (1, .9, 0) -> (0.55, 0.45, 0); the true optimum favours the low var.
    assert w[1] > 0.8


@pytest.mark.parametrize("delta", [0.1, 1.0, 10.0])
def test_kkt_conditions(delta):
    rng = np.random.default_rng(1)
    for _ in range(20):
        mu, var = random_problem(rng, 12)
        w = np.asarray(weights(mu, var, delta), np.float64)
        check_simplex(w)
        g = mu - delta * var * w  # gradient of the utility
        support = w > 1e-7
        lam = g[support].mean()
        np.testing.assert_allclose(g[support], lam, atol=2e-5)  # stationarity on the support
        assert np.all(mu[~support] <= lam + 2e-5)  # dual feasibility / complementary slackness


def test_jit_and_vmap_over_delta():
    rng = np.random.default_rng(2)
    mu, var = random_problem(rng, 10)
    deltas = jnp.array([0.0, 0.01, 0.3, 3.0, 300.0])
    batched = jax.jit(jax.vmap(mean_variance_weights, in_axes=(None, None, 0)))(mu, var, deltas)
    for i, d in enumerate(deltas):
        np.testing.assert_allclose(batched[i], mean_variance_weights(mu, var, d), atol=1e-7)
        check_simplex(batched[i])
    # vmap over candidates sets too
    mus = rng.normal(size=(4, 10)).astype(np.float32)
    out = jax.vmap(mean_variance_weights, in_axes=(0, None, None))(mus, var, 1.0)
    for i in range(4):
        np.testing.assert_allclose(out[i], brute_force_weights(mus[i], var, 1.0), atol=2e-6)


def test_gradient_finite():
    mu = jnp.array([1.0, 2.0, 3.0, 0.5])
    var = jnp.array([1.0, 0.5, 2.0, 0.1])
    g_mu = jax.grad(lambda m: mean_variance_weights(m, var, 10.0)[1])(mu)
    g_var = jax.grad(lambda v: mean_variance_weights(mu, v, 10.0)[1])(var)
    assert np.all(np.isfinite(g_mu)) and np.all(np.isfinite(g_var))
    # All active at delta 10: w_1 = a_1/A + (mu_1 - mubar) a_1/delta, so dw_1/dmu_1 = a_1 (1 - a_1/A)/delta.
    a = 1.0 / np.asarray(var)
    np.testing.assert_allclose(g_mu[1], a[1] * (1 - a[1] / a.sum()) / 10.0, rtol=1e-5)


def kkt_optimum_float64(mu, cov, delta):
    """The optimum value of ``max w.mu - delta/2 w'cov w`` on the simplex, by enumerating supports (float64).

    For each support S, the stationarity conditions ``delta cov_SS w_S + lam 1 = mu_S``, ``1'w_S = 1`` are solved
    (least squares where singular; a solution counts only if it solves the system and is feasible): a concave
    problem's optimum is stationary on its own support's face, so the best feasible solution over all supports is
    the optimum, also for a rank-deficient ``cov``.
    """
    mu, cov = np.asarray(mu, np.float64), np.asarray(cov, np.float64)
    m = mu.size
    best = -np.inf
    for k in range(1, m + 1):
        for support in itertools.combinations(range(m), k):
            s = list(support)
            a = np.zeros((k + 1, k + 1))
            a[:k, :k] = delta * cov[np.ix_(s, s)]
            a[:k, k] = 1.0
            a[k, :k] = 1.0
            b = np.append(mu[s], 1.0)
            sol = np.linalg.lstsq(a, b, rcond=None)[0]
            if np.abs(a @ sol - b).max() > 1e-9 or sol[:k].min() < -1e-12:
                continue
            w = np.zeros(m)
            w[s] = sol[:k]
            best = max(best, w @ mu - 0.5 * delta * w @ cov @ w)
    return best


def objective64(w, mu, cov, delta):
    w, mu, cov = (np.asarray(a, np.float64) for a in (w, mu, cov))
    return w @ mu - 0.5 * delta * w @ cov @ w


def random_psd(rng, m, rank):
    a = rng.normal(size=(m, rank))
    return (a @ a.T / rank).astype(np.float32)


@pytest.mark.parametrize("delta", [0.0, 0.3, 1.0, 10.0])
@pytest.mark.parametrize("rank", [1, 3, 7])
def test_cov_weights_match_a_float64_kkt_enumeration(delta, rank):
    """Full rank (7 of 7) and rank-deficient covariances: the objective is within 1e-4 of the exact optimum."""
    rng = np.random.default_rng(10 * rank + int(delta * 10))
    for _ in range(4):
        mu = rng.normal(size=7).astype(np.float32)
        cov = random_psd(rng, 7, rank)
        w = weights_cov(mu, cov, delta)
        check_simplex(w)
        gap = kkt_optimum_float64(mu, cov, delta) - objective64(w, mu, cov, delta)
        assert -1e-6 < gap < 1e-4, gap


def test_cov_weights_of_a_search_tree_covariance():
    """Block covariance of candidates sharing ancestors (duplicates: identical rows): exact objective."""
    rng = np.random.default_rng(5)
    groups = np.array([0, 0, 0, 1, 1, 2, 3, 3])  # candidates of four ancestors
    shared = rng.uniform(0.5, 2.0, size=4)
    own = rng.uniform(0.0, 0.5, size=8)
    cov = (shared[groups][:, None] * (groups[:, None] == groups[None, :]) + np.diag(own)).astype(np.float32)
    mu = rng.normal(size=8).astype(np.float32)
    for delta in (0.5, 2.0, 20.0):
        w = weights_cov(mu, cov, delta)
        gap = kkt_optimum_float64(mu, cov, delta) - objective64(w, mu, cov, delta)
        assert -1e-6 < gap < 1e-4, (delta, gap)


@pytest.mark.parametrize("delta", [0.5, 5.0])
def test_cov_weights_equal_the_closed_form_on_a_diagonal(delta):
    rng = np.random.default_rng(3)
    max_err = 0.0
    for _ in range(5):
        mu, var = random_problem(rng, 16)
        w_cf = weights(mu, var, delta)
        w_cov = weights_cov(mu, jnp.diag(var), delta)
        max_err = max(max_err, float(jnp.abs(w_cf - w_cov).max()))
        check_simplex(w_cov)
    assert max_err < 1e-4, max_err


def test_cov_weights_jit_vmap_and_kkt():
    rng = np.random.default_rng(4)
    mu = rng.normal(size=5).astype(np.float32)
    a = rng.normal(size=(5, 5))
    cov = (a @ a.T / 5 + 0.1 * np.eye(5)).astype(np.float32)
    deltas = jnp.array([0.0, 1.0, 10.0])
    ws = jax.jit(jax.vmap(mean_variance_weights_cov, in_axes=(None, None, 0)))(mu, cov, deltas)
    np.testing.assert_allclose(ws[0], np.eye(5)[np.argmax(mu)], atol=1e-6)
    for w, d in zip(np.asarray(ws)[1:], [1.0, 10.0], strict=True):
        check_simplex(w)
        # KKT for the full problem: g = mu - d cov w equal on the support, not larger off it.
        g = mu - d * cov @ w
        support = w > 1e-5
        lam = g[support].mean()
        np.testing.assert_allclose(g[support], lam, atol=1e-3)
        assert np.all(g[~support] <= lam + 1e-3)


def test_cov_weights_at_planner_size_and_scale():
    """M = 256 candidates with returns in the hundreds and a tree covariance: KKT holds to float32 rounding."""
    rng = np.random.default_rng(6)
    m = 256
    groups = rng.integers(0, 40, size=m)
    shared = rng.uniform(10.0, 400.0, size=40)
    cov = (shared[groups][:, None] * (groups[:, None] == groups[None, :]) + np.diag(rng.uniform(1, 50, m)))
    mu = (300 + 20 * rng.normal(size=m)).astype(np.float32)
    for delta in (0.1, 1.0, 5.0):
        w = np.asarray(weights_cov(mu, cov.astype(np.float32), delta), np.float64)
        check_simplex(w, atol=1e-4)
        g = mu - delta * cov @ w
        support = w > 1e-4
        lam = np.max(g[support])
        # relative to the spread of the means: every active candidate's marginal utility is the same
        assert np.ptp(g[support]) < 1e-3 * np.ptp(mu), (delta, np.ptp(g[support]))
        assert np.all(g[~support] <= lam + 1e-3 * np.ptp(mu))


def test_delta_zero_is_argmax_with_even_ties():
    mu = jnp.array([1.0, 3.0, 3.0, -2.0])
    var = jnp.array([1.0, 5.0, 0.1, 1.0])
    np.testing.assert_allclose(mean_variance_weights(mu, var, 0.0), [0, 0.5, 0.5, 0])
    np.testing.assert_allclose(mean_variance_weights(mu, var, -1.0), [0, 0.5, 0.5, 0])  # delta<0 -> 0
    np.testing.assert_allclose(mean_variance_weights(mu, var, jnp.nan), [0, 0.5, 0.5, 0])


def test_small_delta_converges_to_argmax():
    mu = jnp.array([1.0, 2.0, 1.9, 0.0])
    var = jnp.array([1.0, 3.0, 0.1, 1.0])
    errs = [
        float(jnp.abs(mean_variance_weights(mu, var, d) - jnp.array([0, 1.0, 0, 0])).max()) for d in [1.0, 0.1, 0.01]
    ]
    assert errs[0] > 0 and errs[-1] == 0.0  # exact argmax once delta * var_2 < 0.1 (the gap)
    # ties: two equal maxima share as delta -> 0 in proportion 1/var (the water-filling between them)
    w = mean_variance_weights(jnp.array([2.0, 2.0, 0.0]), jnp.array([1.0, 3.0, 1.0]), 1e-4)
    np.testing.assert_allclose(w, [0.75, 0.25, 0.0], atol=1e-6)


def test_large_delta_inverse_variance():
    mu = np.array([1.0, 2.0, 3.0, 0.5])
    var = np.array([1.0, 0.5, 2.0, 0.1])
    a = 1.0 / var
    inv_var = a / a.sum()
    for delta in [10.0, 1e3]:
        w = np.asarray(mean_variance_weights(mu, var, delta))
        mubar = np.sum(a * mu) / a.sum()
        exact = inv_var + (mu - mubar) * a / delta  # valid once all candidates are active
        np.testing.assert_allclose(w, exact, atol=1e-6)
    np.testing.assert_allclose(mean_variance_weights(mu, var, 1e7), inv_var, atol=1e-5)


def test_huge_and_infinite_delta_give_the_minimum_variance_portfolio():
    mu = jnp.array([1.0, 2.0, 3.0, 0.5])
    var = jnp.array([1.0, 0.5, 2.0, 0.1])
    a = 1.0 / np.asarray(var)
    for delta in [1e30, 1e38, jnp.inf]:
        w = mean_variance_weights(mu, var, delta)
        check_simplex(w)
        np.testing.assert_allclose(w, a / a.sum(), atol=1e-6)
    # a dead candidate still gets nothing, the live ones the minimum-variance weights
    w = mean_variance_weights(mu.at[0].set(-jnp.inf), var, jnp.inf)
    np.testing.assert_allclose(w, np.r_[0.0, a[1:] / a[1:].sum()], atol=1e-6)
    # infinite variance (clamped to VAR_CEIL) with a large delta
    check_simplex(mean_variance_weights(jnp.array([2.0, 1.0]), jnp.array([jnp.inf, jnp.inf]), 1e10))


def test_half_precision_inputs_are_solved_in_float32():
    mu, var = jnp.array([1.0, 1.0, 0.5]), jnp.array([0.0, 1.0, 1.0])
    for dtype in [jnp.float16, jnp.bfloat16]:
        w = mean_variance_weights(mu.astype(dtype), var.astype(dtype), 1.0)
        assert w.dtype == dtype
        # the zero variance is floored to VAR_FLOOR, not to a half type's 0: that candidate takes everything
        np.testing.assert_allclose(np.asarray(w, np.float32), [1.0, 0.0, 0.0], atol=1e-3)


def test_single_candidate():
    for d in [0.0, 1.0]:
        np.testing.assert_allclose(mean_variance_weights(jnp.array([5.0]), jnp.array([2.0]), d), [1.0])


def test_ties_with_delta():
    w = mean_variance_weights(jnp.ones(4), jnp.ones(4), 1.0)
    np.testing.assert_allclose(w, 0.25 * np.ones(4), atol=1e-7)


def test_zero_tiny_negative_nan_variance():
    mu = jnp.array([1.0, 0.99, 0.5, 0.2])
    # the clamped candidate has var = VAR_FLOOR; behind two better ones its optimal weight is 0.01, not 1
    exact = brute_force_weights(mu, [1.0, 1.0, VAR_FLOOR, 1.0], 1.0)
    np.testing.assert_allclose(exact, [0.5, 0.49, 0.01, 0.0], atol=1e-7)
    for v in [0.0, 1e-30, -3.0, jnp.nan]:
        var = jnp.array([1.0, 1.0, v, 1.0])
        w = mean_variance_weights(mu, var, 1.0)
        check_simplex(w)
        np.testing.assert_allclose(w, exact, atol=1e-6)
    # zero variance on the best candidate also gives it everything
    w = mean_variance_weights(mu, jnp.array([0.0, 1.0, 1.0, 1.0]), 1.0)
    np.testing.assert_allclose(w, [1, 0, 0, 0], atol=1e-6)
    assert VAR_FLOOR == 1e-12


def test_infinite_variance_gets_no_weight():
    w = mean_variance_weights(jnp.array([2.0, 1.0]), jnp.array([jnp.inf, 1.0]), 1.0)
    check_simplex(w)
    assert float(w[0]) < 1e-20


def test_large_returns():
    rng = np.random.default_rng(5)
    mu = (3000.0 + rng.normal(size=8) * 50).astype(np.float32)
    var = rng.uniform(100, 5000, size=8).astype(np.float32)
    for delta in [0.0, 1e-3, 0.1, 10.0]:
        w = np.asarray(mean_variance_weights(mu, var, delta))
        check_simplex(w)
        if delta > 0:
            np.testing.assert_allclose(w, brute_force_weights(mu, var, delta), atol=1e-4)


def test_tiny_delta_times_var_underflow_falls_back_to_argmax():
    mu = jnp.array([3000.0, 2999.0])
    w = mean_variance_weights(mu, jnp.array([1e-12, 1e-12]), 1e-30)
    np.testing.assert_allclose(w, [1.0, 0.0])


def test_dead_and_nonfinite_means():
    var = jnp.ones(4)
    w = mean_variance_weights(jnp.array([-jnp.inf, 1.0, 0.5, -jnp.inf]), var, 1.0)
    check_simplex(w)
    assert float(w[0]) == 0.0 and float(w[3]) == 0.0
    np.testing.assert_allclose(w[1:3], brute_force_weights([1.0, 0.5], [1.0, 1.0], 1.0), atol=1e-6)
    # NaN mean is dead
    w = mean_variance_weights(jnp.array([jnp.nan, 1.0, 0.5, 0.0]), var, 0.0)
    np.testing.assert_allclose(w, [0, 1, 0, 0])
    # all dead: uniform
    for d in [0.0, 1.0]:
        np.testing.assert_allclose(mean_variance_weights(jnp.full(4, -jnp.inf), var, d), 0.25 * np.ones(4))
    # +inf means share the weight
    w = mean_variance_weights(jnp.array([jnp.inf, 1.0, jnp.inf, 0.0]), var, 1.0)
    np.testing.assert_allclose(w, [0.5, 0, 0.5, 0])
    # gradients stay finite with dead candidates
    g = jax.grad(lambda m: mean_variance_weights(m, var, 1.0)[1])(jnp.array([-jnp.inf, 1.0, 0.5, 0.0]))
    assert np.all(np.isfinite(g[1:]))


def test_sample_beams_frequencies():
    w = jnp.array([0.5, 0.3, 0.0, 0.15, 0.05])
    n = 20000
    idx = jax.jit(sample_beams, static_argnums=2)(jax.random.key(0), w, n)
    assert idx.shape == (n,) and idx.dtype == jnp.int32
    counts = np.bincount(np.asarray(idx), minlength=5)
    assert counts[2] == 0  # zero weight never drawn
    expected = np.asarray(w) * n
    nz = expected > 0
    chi2 = np.sum((counts[nz] - expected[nz]) ** 2 / expected[nz])
    assert chi2 < 20.0, chi2  # 3 dof: P(chi2 > 20) ~ 2e-4; fixed key, so deterministic


def test_count_distinct():
    assert int(count_distinct(jnp.array([0, 0, 3, 3, 3, 1]), 5)) == 3
    assert int(count_distinct(jnp.zeros(7, jnp.int32), 4)) == 1
    assert int(jax.jit(count_distinct, static_argnums=1)(jnp.arange(6), 6)) == 6
    # practical beam width never exceeds the number of draws
    idx = sample_beams(jax.random.key(1), jnp.full(256, 1 / 256), 32)
    assert 1 <= int(count_distinct(idx, 256)) <= 32


def test_effective_and_expected_distinct_candidates():
    """The inverse participation ratio (M uniform, 1 one-hot) and the expected distinct beams of B draws, against
    the uniform closed form and a Monte Carlo of sample_beams + count_distinct."""
    m, n = 64, 32
    uniform = jnp.full((m,), 1.0 / m)
    np.testing.assert_allclose(float(effective_candidates(uniform)), m, rtol=1e-5)
    assert float(effective_candidates(jnp.zeros(m).at[3].set(1.0))) == 1.0
    np.testing.assert_allclose(float(expected_distinct(uniform, n)), m * (1 - (1 - 1 / m) ** n), rtol=1e-5)
    assert float(expected_distinct(jnp.zeros(m).at[3].set(1.0), n)) == 1.0
    w = jax.nn.softmax(jax.random.normal(jax.random.PRNGKey(0), (m,)) * 2.0)
    draws = jax.vmap(lambda k: count_distinct(sample_beams(k, w, n), m))(jax.random.split(jax.random.PRNGKey(1), 4000))
    np.testing.assert_allclose(float(expected_distinct(w, n)), float(jnp.mean(draws)), rtol=0.01)

"""Mean-variance portfolio weights over candidate trajectories (WSTS's score and filter functions).

WSTS (Elbaz et al. 2023, section "Method") treats each of the M candidate trajectories of a beam-search step
as an asset with discounted mean return ``mu_j`` and discounted variance ``var_j`` (a diagonal covariance),
solves the mean-variance problem on the probability simplex

    max_w  w . mu - (delta / 2) * w^T Sigma w     s.t.  w_j >= 0,  sum_j w_j = 1,

and then draws the B beams of the next step with replacement with probabilities ``w``.

For a diagonal ``Sigma = diag(var)`` the problem has a closed form ("water-filling"): the KKT conditions
``mu_j - delta var_j w_j - lam + nu_j = 0``, ``nu_j >= 0``, ``nu_j w_j = 0`` give

    w_j = max(0, (mu_j - lam) / (delta var_j)),     lam such that sum_j w_j = 1,

i.e. the projection of the unconstrained optimum onto the simplex in the metric weighted by ``delta var``
(a plain Euclidean simplex projection is not the optimum when the variances differ). ``lam`` is found by
sorting ``mu`` in decreasing order: with ``a_j = 1 / var_j``, ``A_k = sum_{i<=k} a_i`` and the top k
candidates active, ``lam_k = (sum_{i<=k} a_i mu_i - delta) / A_k``. Candidate k (in sorted order) is active
iff ``mu_(k) > lam_k``, i.e. iff its gap ``g_k = sum_{i<k} a_i (mu_(i) - mu_(k))`` is below ``delta``; ``g`` is
nondecreasing in k, so the active candidates are a prefix, and then ``mu_(k*) - lam = (delta - g_k*) / A_k*``.
The gap is accumulated as ``g_k = g_{k-1} + A_{k-1} (mu_(k-1) - mu_(k))``, a sum of nonnegative terms: the
textbook test ``mu_(k) > lam_k`` differences two large cumulative sums, and in float32 that loses a
low-variance candidate (large ``a_k``) sitting behind high-variance ones (it came out inactive, yet was given
most of the weight). Everything is fixed shape (a sort and two cumulative sums), jit- and vmap-able,
differentiable wherever the active set does not change.

``mean_variance_weights_cov`` solves the general full-covariance problem (jaxopt's projected gradient over optax's
simplex projection): the tree covariance of candidates that share ancestors, and a cross-check of the closed form.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

#: Variances are clamped to [VAR_FLOOR, VAR_CEIL] before use (NaN and negative variances become VAR_FLOOR).
#: A zero-variance candidate thus gets a very large but finite weight per unit of excess mean (and is treated as
#: having variance 1e-12: it takes the weight the optimum gives such a candidate, not necessarily all of it).
VAR_FLOOR = 1e-12
VAR_CEIL = 1e30
#: The cap on ``delta * min(var)`` in the water-filling (see :func:`mean_variance_weights`).
DC_MAX = 1e30


def clamp_variance(var: jax.Array, var_floor: float = VAR_FLOOR) -> jax.Array:
    """``var`` clamped to ``[var_floor, VAR_CEIL]``, NaN (and negative) variances to ``var_floor``; same shape."""
    return jnp.clip(jnp.where(jnp.isnan(var), var_floor, var), var_floor, VAR_CEIL)


def _even_split(mask: jax.Array) -> jax.Array:
    """Uniform weights over ``mask`` ([M] bool, at least one True assumed), zeros elsewhere."""
    m = mask.astype(jnp.float32)
    return m / jnp.maximum(jnp.sum(m), 1.0)


def mean_variance_weights(
    mu: jax.Array, var: jax.Array, delta: jax.Array | float, var_floor: float = VAR_FLOOR
) -> jax.Array:
    """Exact maximiser of ``w.mu - (delta/2) sum_j var_j w_j^2`` over the probability simplex.

    Args:
      mu: [M] float, expected (discounted) return of each candidate. ``-inf`` marks a dead candidate
        (weight 0); NaN is treated as ``-inf``; ``+inf`` candidates share all the weight evenly (the limit of
        an arbitrarily large mean).
      var: [M] float, variance of each candidate's return. Clamped to ``[var_floor, VAR_CEIL]``; NaN and
        negative values become ``var_floor``.
      delta: scalar risk aversion (may be traced, e.g. vmapped over). ``delta <= 0`` or NaN gives the
        argmax of ``mu``, ties split evenly; ``delta > 0`` gives the water-filling solution
        ``w_j = max(0, (mu_j - lam) / (delta var_j))``, and ``delta = inf`` its limit, the minimum-variance
        portfolio.
      var_floor: the lower clamp of ``var`` (default ``VAR_FLOOR = 1e-12``).

    Returns:
      w: [M] float32 (or mu's float dtype; half types are computed in float32), finite, ``w >= 0``,
      ``sum(w) == 1`` up to rounding. If every candidate is dead (all ``mu`` are ``-inf``/NaN) the weights are
      uniform.

    As ``delta -> 0`` the weights tend to the argmax; as ``delta -> inf`` every candidate becomes active and
    ``w_j -> (1/var_j) / sum_i (1/var_i)`` (the minimum-variance portfolio); once all are active the
    solution is exactly ``w_j = a_j/A + (mu_j - mubar) a_j / delta`` with ``a = 1/var``, ``A = sum a``,
    ``mubar = sum(a mu)/A``.
    """
    mu = jnp.asarray(mu)
    dtype = mu.dtype if jnp.issubdtype(mu.dtype, jnp.floating) else jnp.float32
    work = jnp.promote_types(dtype, jnp.float32)  # half types would round VAR_FLOOR to 0 and VAR_CEIL to inf
    mu = mu.astype(work)
    var = jnp.asarray(var, work)
    delta = jnp.asarray(delta, work)

    mu = jnp.where(jnp.isnan(mu), -jnp.inf, mu)
    alive = jnp.isfinite(mu)  # [M]; +inf handled by its own branch below
    pos_inf = mu == jnp.inf  # [M]
    var = clamp_variance(var, var_floor)

    # Shift by the max alive mean for stability: the simplex constraint makes the optimum shift-invariant.
    mu_max = jnp.max(jnp.where(alive, mu, -jnp.inf))
    mu_max = jnp.where(jnp.isfinite(mu_max), mu_max, 0.0)
    x = jnp.where(alive, mu - mu_max, 0.0)  # [M], <= 0 on alive candidates

    # Precision weights normalised by the smallest alive variance, a in (0, 1]: lam is then found with
    # delta * c in place of delta, avoiding 1/(delta var) overflow for tiny delta * var.
    c = jnp.min(jnp.where(alive, var, jnp.inf))
    c = jnp.where(jnp.isfinite(c), c, 1.0)
    a = jnp.where(alive, c / var, 0.0)  # [M]

    # Water-filling on the candidates sorted by decreasing mean (dead ones last).
    order = jnp.argsort(jnp.where(alive, -x, jnp.inf))  # [M]
    x_s, a_s, alive_s = x[order], a[order], alive[order]
    delta_pos = delta > 0  # NaN -> False
    # Safe in the unused branch; capped so that a huge (or infinite) delta gives the minimum-variance limit, which
    # it reaches to float precision long before the cap, instead of an overflow or a total whose reciprocal
    # flushes to zero.
    dc = jnp.minimum(jnp.where(delta_pos, delta, 1.0) * c, DC_MAX)
    cum_a = jnp.cumsum(a_s)  # [M], A_k
    step = jnp.maximum(x_s[:-1] - x_s[1:], 0.0)  # [M-1], >= 0 among the alive (dead ones are masked below)
    gap = jnp.concatenate([jnp.zeros((1,), work), jnp.cumsum(cum_a[:-1] * step)])  # [M], g_k
    active_s = alive_s & (gap < dc)  # [M], a prefix of the sorted order
    k_star = jnp.maximum(jnp.sum(active_s), 1) - 1  # the last active candidate
    slack = (dc - gap[k_star]) / jnp.where(cum_a[k_star] > 0, cum_a[k_star], 1.0)  # mu_(k*) - lam, > 0
    w_s = jnp.where(active_s, a_s * (x_s - x_s[k_star] + slack), 0.0)  # [M], proportional to (mu - lam)/(delta var)
    w_mv = jnp.zeros_like(w_s).at[order].set(w_s)
    total = jnp.sum(w_mv)
    ok = jnp.isfinite(total) & (total > 0)  # False only if delta * c underflows relative to the spread of mu
    w_mv = w_mv / jnp.where(ok, total, 1.0)

    w_argmax = _even_split(alive & (x == 0.0))
    w = jnp.where(delta_pos & ok, w_mv, w_argmax)
    w = jnp.where(jnp.any(alive), w, _even_split(jnp.ones_like(alive)))
    w = jnp.where(jnp.any(pos_inf), _even_split(pos_inf), w)
    return w.astype(dtype)


def mean_variance_weights_cov(
    mu: jax.Array,
    cov: jax.Array,
    delta: jax.Array | float,
    maxiter: int = 2000,
    tol: float = 1e-6,
) -> jax.Array:
    """Maximiser of ``w.mu - (delta/2) w^T cov w`` over the probability simplex, for a full covariance.

    Solver: ``jaxopt.ProjectedGradient`` (FISTA) with ``optax.projections.projection_simplex`` as the projection and
    the fixed step ``1/L``, ``L = delta * min(||cov||_inf, trace(cov))`` on the rescaled objective: both are upper
    bounds on ``lambda_max(cov)`` for a PSD matrix (no eigen-decomposition inside a jitted planner), and for the
    nonnegative, block-structured covariances of a search tree the row-sum bound is close to ``lambda_max``. Every
    iterate is exactly feasible; the objective gap of FISTA falls as ``O(L / k^2)`` whatever the conditioning, so a
    rank-deficient ``cov`` (near-duplicate candidates) costs iterations only in ``w``, not in the objective. The
    start is the diagonal closed form on ``diag(cov)`` (:func:`mean_variance_weights`), exact when ``cov`` is
    diagonal. Fixed shapes and a bounded ``while_loop``: it jits and vmaps.

    Args:
      mu: [M] finite means (shifted by their max internally; the simplex makes the optimum shift-invariant).
      cov: [M, M] symmetric positive semi-definite covariance (singular allowed; symmetrised as ``(C + C^T)/2``).
      delta: scalar risk aversion ``>= 0`` (traced allowed). ``delta = 0`` gives the argmax of ``mu``, ties split
        evenly (the linear problem's optimum, exactly).
      maxiter, tol: ProjectedGradient's iteration cap and fixed-point tolerance (on the rescaled objective). A
        tol much below 1e-6 is out of float32's reach on planner-size problems: at 1e-9 every call ran all 2000
        iterations (the tree-covariance planner 3.6x slower than the diagonal one on an H100); at 1e-6 a
        64-candidate tree covariance at the campaign's scale converges in 8-9 iterations, and 150 random problems
        (3-9 candidates, rank 1 to full, delta 0.01-30) came within 1.7e-5 of the exact optimum's value, relative.

    Returns:
      w: [M] float32 on the simplex.
    """
    import jaxopt  # imported here: jaxopt is unmaintained, the closed form must not depend on it

    mu = jnp.asarray(mu, jnp.float32)
    cov = jnp.asarray(cov, jnp.float32)
    cov = 0.5 * (cov + cov.T)
    delta = jnp.asarray(delta, jnp.float32)
    x = mu - jnp.max(mu)
    # Rescale the objective so that gradients are O(1): the argmax is unchanged by a positive factor.
    scale = jnp.maximum(jnp.max(jnp.abs(x)) + jnp.abs(delta) * jnp.max(jnp.abs(cov)), 1e-30)

    def neg_utility(w, x, cov, delta):
        return (-jnp.dot(w, x) + 0.5 * delta * jnp.dot(w, cov @ w)) / scale

    lam_max = jnp.minimum(jnp.max(jnp.sum(jnp.abs(cov), axis=1)), jnp.trace(cov))
    lip = jnp.maximum(delta, 0.0) * lam_max / scale
    step = 1.0 / jnp.maximum(lip, 1e-6)
    solver = jaxopt.ProjectedGradient(
        fun=neg_utility,
        projection=lambda w, _: optax.projections.projection_simplex(w),
        stepsize=lambda _: step,
        maxiter=maxiter,
        tol=tol,
        implicit_diff=False,
        jit=True,
    )
    w0 = mean_variance_weights(mu, jnp.diag(cov), delta)
    w, _ = solver.run(w0, hyperparams_proj=None, x=x, cov=cov, delta=delta)
    w_argmax = mean_variance_weights(mu, jnp.ones_like(mu), 0.0)
    return jnp.where(delta > 0, w, w_argmax)


def sample_beams(key: jax.Array, w: jax.Array, n: int) -> jax.Array:
    """Draw ``n`` candidate indices with replacement, index j with probability ``w_j`` (WSTS's filter).

    Args:
      key: PRNG key.
      w: [M] nonnegative weights summing to 1 (zeros are never drawn).
      n: static number of draws (the beam width B).

    Returns:
      idx: [n] int32 in [0, M).
    """
    w = jnp.asarray(w)
    logits = jnp.where(w > 0, jnp.log(jnp.where(w > 0, w, 1.0)), -jnp.inf)  # [M]
    return jax.random.categorical(key, logits, shape=(n,)).astype(jnp.int32)


def count_distinct(idx: jax.Array, m: int) -> jax.Array:
    """Number of distinct values in ``idx`` ([n] int in [0, m)); ``m`` static. Returns an int32 scalar.

    This is WSTS's practical beam width: the B draws with replacement keep at most B distinct beams.
    """
    counts = jnp.zeros((m,), jnp.int32).at[idx].add(1, mode="drop")  # [m]
    return jnp.sum(counts > 0).astype(jnp.int32)


def effective_candidates(w: jax.Array) -> jax.Array:
    """The inverse participation ratio ``1 / sum_j w_j^2`` of weights ``w`` ([M], on the simplex): ``M`` for
    uniform weights, 1 when one candidate holds them all. Returns a float scalar."""
    w = jnp.asarray(w, jnp.float32)
    return 1.0 / jnp.sum(w * w)


def expected_distinct(w: jax.Array, n: int) -> jax.Array:
    """The expected number of distinct candidates among ``n`` draws with replacement from ``w`` ([M], on the
    simplex): ``sum_j 1 - (1 - w_j)^n`` (what :func:`count_distinct` of :func:`sample_beams` averages to). Uniform
    weights over ``M`` give ``M (1 - (1 - 1/M)^n)``: 25.3 for ``M = 64``, ``n = 32``. Returns a float scalar."""
    w = jnp.clip(jnp.asarray(w, jnp.float32), 0.0, 1.0)
    return jnp.sum(-jnp.expm1(n * jnp.log1p(-w)))

"""Temperature scaling (Guo et al. 2017) on held-out episodes, with NLL and expected calibration error.

WSTS reads risk from the model's token distributions, so they should be calibrated: one softmax temperature
``tau`` is fitted by minimising the held-out negative log-likelihood of ``softmax(logits / tau)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

_GOLDEN = (jnp.sqrt(5.0) - 1.0) / 2.0


def nll(logits: jax.Array, targets: jax.Array, temperature: float | jax.Array = 1.0) -> jax.Array:
    """Mean negative log-likelihood. logits ``[n, K]``, targets ``[n]``."""
    return jnp.mean(optax.softmax_cross_entropy_with_integer_labels(logits / temperature, targets))


def expected_calibration_error(logits: jax.Array, targets: jax.Array, temperature: float | jax.Array = 1.0,
                               n_bins: int = 15) -> jax.Array:
    """ECE over equal-width confidence bins: ``sum_b (n_b / n) |accuracy_b - confidence_b|``.

    logits ``[n, K]``, targets ``[n]``; confidence is the top-class probability.
    """
    probs = jax.nn.softmax(logits / temperature, axis=-1)
    confidence = jnp.max(probs, axis=-1)
    correct = (jnp.argmax(probs, axis=-1) == targets).astype(jnp.float32)
    bins = jnp.clip((confidence * n_bins).astype(jnp.int32), 0, n_bins - 1)
    count = jnp.zeros(n_bins).at[bins].add(1.0)
    conf_sum = jnp.zeros(n_bins).at[bins].add(confidence)
    acc_sum = jnp.zeros(n_bins).at[bins].add(correct)
    return jnp.sum(jnp.abs(acc_sum - conf_sum)) / jnp.maximum(jnp.sum(count), 1.0)


def fit_temperature(logits: jax.Array, targets: jax.Array, low: float = 0.05, high: float = 20.0,
                    iterations: int = 60) -> jax.Array:
    """argmin_tau NLL(logits / tau) by golden-section search over ``log tau`` in ``[log low, log high]``.

    The NLL of temperature scaling is unimodal in ``log tau`` for fixed logits in practice; 60 iterations shrink
    the bracket by ``0.618^60 ~ 3e-13``.
    """
    f = lambda log_t: nll(logits, targets, jnp.exp(log_t))  # noqa: E731

    def body(_, bracket):
        a, b = bracket
        c = b - _GOLDEN * (b - a)
        d = a + _GOLDEN * (b - a)
        left = f(c) < f(d)
        return jnp.where(left, a, c), jnp.where(left, d, b)

    a, b = jax.lax.fori_loop(0, iterations, body, (jnp.log(low), jnp.log(high)))
    return jnp.exp((a + b) / 2.0)


def calibration_report(logits: jax.Array, targets: jax.Array) -> dict[str, float]:
    """Fit the temperature and report held-out NLL and ECE before and after. logits ``[n, K]``."""
    tau = fit_temperature(logits, targets)
    return {
        "temperature": float(tau),
        "nll_before": float(nll(logits, targets)),
        "nll_after": float(nll(logits, targets, tau)),
        "ece_before": float(expected_calibration_error(logits, targets)),
        "ece_after": float(expected_calibration_error(logits, targets, tau)),
        "n_tokens": int(targets.shape[0]),
    }

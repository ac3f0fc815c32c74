"""wsts_jax.evaluation."""

"""wsts_jax.training."""

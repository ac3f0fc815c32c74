"""wsts_jax.model."""

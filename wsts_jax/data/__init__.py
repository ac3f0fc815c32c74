"""wsts_jax.data."""

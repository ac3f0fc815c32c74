"""wsts_jax.planning."""

"""wsts_jax.behavior."""

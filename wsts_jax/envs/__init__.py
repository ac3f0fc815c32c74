"""wsts_jax.envs."""

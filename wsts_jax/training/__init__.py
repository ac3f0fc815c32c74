"""wsts_jax.training: TT training with Optax, checkpoints, calibration."""

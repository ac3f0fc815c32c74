"""wsts-jax: Wall Street Tree Search (Elbaz, Novik, Salzman, AAAI 2023) in JAX."""

__version__ = "0.1.0"

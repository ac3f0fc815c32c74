"""Environments: Gymnasium's MuJoCo tasks in MJX, Brax's ports, a pure-JAX toy, and dataset <-> env checks.

``make_env(name, physics)`` returns a ``FunctionalEnv`` with ``reset(key) -> EnvState`` and
``step(state, action) -> EnvState`` for one environment (callers vmap), with sticky ``done`` (termination or
the 1000-step limit), zero reward once done, and no auto-reset.
"""

import wsts_jax.quiet_mjx  # noqa: F401  (first: before brax imports mujoco.mjx)
from wsts_jax.envs.functional import EnvState, FunctionalEnv
from wsts_jax.envs.gym_mjx import SPECS, GymMJXEnv, LocomotionSpec
from wsts_jax.envs.registry import (
    D4RL_REF,
    ENV_NAMES,
    MAX_STEPS,
    PHYSICS,
    action_bounds_of,
    check_dataset_matches_env,
    make_env,
    normalized_score,
)
from wsts_jax.envs.toy import PointMass

__all__ = [
    "D4RL_REF",
    "ENV_NAMES",
    "MAX_STEPS",
    "PHYSICS",
    "SPECS",
    "EnvState",
    "FunctionalEnv",
    "GymMJXEnv",
    "LocomotionSpec",
    "PointMass",
    "action_bounds_of",
    "check_dataset_matches_env",
    "make_env",
    "normalized_score",
]

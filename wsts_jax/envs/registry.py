"""Environment registry, D4RL reference returns, and dataset <-> environment layout checks."""

from __future__ import annotations

import jax
import numpy as np

from wsts_jax.envs.functional import FunctionalEnv
from wsts_jax.envs.gym_mjx import FAST_SOLVER, SPECS, GymMJXEnv, load_gym_model
from wsts_jax.envs.toy import PointMass
from wsts_jax.errors import InputError

#: Task names ``make_env`` knows. ``"toy"`` is the pure-JAX point mass for fast tests.
ENV_NAMES: tuple[str, ...] = ("hopper", "walker2d", "halfcheetah", "toy")

#: Physics variants of the MJX tasks: Gymnasium's XML models, or Brax's own ports.
PHYSICS: tuple[str, ...] = ("gym", "gym-fast", "brax")

#: D4RL reference returns ``(random, expert)`` for normalized scores (D4RL's ``infos.py``).
D4RL_REF: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "walker2d": (1.629008, 4592.3),
    "halfcheetah": (-280.178953, 12135.0),
}

#: Episode length of the D4RL Gym-MuJoCo tasks.
MAX_STEPS = 1000

# Brax's registry spells the tasks as we do; listed to keep the mapping explicit.
_BRAX_NAMES = {"hopper": "hopper", "walker2d": "walker2d", "halfcheetah": "halfcheetah"}


def _bounds(ctrl_range) -> tuple[np.ndarray, np.ndarray]:
    ctrl_range = np.asarray(ctrl_range, np.float32)  # [act_dim, 2]
    return ctrl_range[:, 0].copy(), ctrl_range[:, 1].copy()


def make_env(name: str, physics: str | None = None, max_steps: int = MAX_STEPS) -> FunctionalEnv:
    """The episode interface for one task.

    Args:
      name: one of ``ENV_NAMES``.
      physics: ``"gym"`` (default for the MJX tasks: Gymnasium's XML in MJX, Gym v3 / D4RL task rules),
        ``"gym-fast"`` (the same with MJX's solver capped at ``FAST_SOLVER`` iterations, for behaviour training)
        or ``"brax"`` (``brax.envs.get_environment(name, backend="mjx")``). The toy takes ``None`` or ``"jax"``.
      max_steps: step limit that sets ``done``.

    Raises:
      ValueError: unknown name or physics.
    """
    if name not in ENV_NAMES:
        raise InputError(f"unknown environment {name!r}; known: {ENV_NAMES}")
    if name == "toy":
        if physics not in (None, "jax"):
            raise InputError(f"the toy environment is pure JAX (physics None or 'jax'), got {physics!r}")
        return FunctionalEnv(
            name=name,
            physics="jax",
            brax_env=PointMass(),
            obs_dim=2,
            act_dim=1,
            action_low=np.full(1, -1.0, np.float32),
            action_high=np.full(1, 1.0, np.float32),
            max_steps=max_steps,
        )
    physics = "gym" if physics is None else physics
    if physics in ("gym", "gym-fast"):
        solver = FAST_SOLVER if physics == "gym-fast" else None
        brax_env = GymMJXEnv(SPECS[name], load_gym_model(SPECS[name].xml_file, solver))
        obs_dim = brax_env.observation_size
        low, high = _bounds(brax_env.action_range)
    elif physics == "brax":
        import brax.envs  # the registry imports every Brax env module: keep it off the "gym" path

        brax_env = brax.envs.get_environment(_BRAX_NAMES[name], backend="mjx")
        low, high = _bounds(brax_env.sys.actuator_ctrlrange)
        obs_dim = jax.eval_shape(brax_env.reset, jax.random.key(0)).obs.shape[-1]
    else:
        raise InputError(f"unknown physics {physics!r}; known: {PHYSICS}")
    return FunctionalEnv(
        name=name,
        physics=physics,
        brax_env=brax_env,
        obs_dim=int(obs_dim),
        act_dim=int(brax_env.action_size),
        action_low=low,
        action_high=high,
        max_steps=max_steps,
    )


def normalized_score(name: str, episode_return):
    """D4RL's normalized score ``100 * (R - R_random) / (R_expert - R_random)`` (array in, array out)."""
    if name not in D4RL_REF:
        raise InputError(f"no D4RL reference returns for {name!r}; known: {tuple(D4RL_REF)}")
    random_return, expert_return = D4RL_REF[name]
    return 100.0 * (np.asarray(episode_return) - random_return) / (expert_return - random_return)


def action_bounds_of(actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension ``(min [act_dim], max [act_dim])`` of a dataset's ``actions [N, act_dim]``."""
    actions = np.asarray(actions)
    if actions.ndim != 2:
        raise InputError(f"actions must be [N, act_dim], got shape {actions.shape}")
    return actions.min(axis=0), actions.max(axis=0)


def check_dataset_matches_env(
    obs_dim: int,
    act_dim: int,
    action_bounds: tuple[np.ndarray, np.ndarray] | None,
    env: FunctionalEnv,
    atol: float = 1e-5,
) -> None:
    """Raise if a dataset cannot have come from ``env``.

    Args:
      obs_dim: the dataset's observation size.
      act_dim: the dataset's action size.
      action_bounds: ``(min [act_dim], max [act_dim])`` of the dataset's actions (see ``action_bounds_of``),
        or ``None`` to skip the bounds check.
      env: the environment (anything with ``name, physics, obs_dim, act_dim, action_low, action_high``).
      atol: slack allowed beyond the env's bounds (float32 rounding of stored actions).

    Raises:
      ValueError: naming both sides, on a mismatch of observation size, action size, or actions outside the
        env's bounds.
    """
    where = f"env {env.name!r} (physics {env.physics!r})"
    problems = []
    if int(obs_dim) != env.obs_dim:
        problems.append(f"observation size: dataset {obs_dim} vs {where} {env.obs_dim}")
    if int(act_dim) != env.act_dim:
        problems.append(f"action size: dataset {act_dim} vs {where} {env.act_dim}")
    elif action_bounds is not None:
        low, high = (np.asarray(b, np.float64).reshape(-1) for b in action_bounds)
        if low.shape != (env.act_dim,) or high.shape != (env.act_dim,):
            problems.append(f"action bounds: dataset shapes {low.shape}, {high.shape} vs {where} ({env.act_dim},)")
        else:
            outside = (low < env.action_low - atol) | (high > env.action_high + atol)
            if outside.any():
                dims = np.flatnonzero(outside).tolist()
                problems.append(
                    f"actions outside the env's bounds in dims {dims}: dataset min {low[dims]} max {high[dims]}"
                    f" vs {where} low {env.action_low[dims]} high {env.action_high[dims]}"
                )
    if problems:
        raise InputError("dataset does not match the environment: " + "; ".join(problems))

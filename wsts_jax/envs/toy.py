"""A 1-D point mass in pure JAX: the fast stand-in for the MJX tasks in CPU tests.

Dynamics (semi-implicit Euler, ``dt = 0.1``): ``vel' = vel + dt * clip(a, -1, 1)``, ``pos' = pos + dt * vel'``.
Observation ``[pos, vel]`` (obs_dim 2), action ``[force]`` (act_dim 1, bounds ±1).
Reward ``1 - pos'^2 - 0.1 * a^2`` (an alive bonus, like the locomotion tasks); the episode terminates once
``|pos'| > 1``. Reset: ``pos, vel ~ U(-0.1, 0.1)``. Pushing with ``a = 1`` from rest terminates after 14 steps
(``pos_n = 0.005 n (n + 1)`` first exceeds 1 at ``n = 14``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State
from flax import struct

DT = 0.1
POSITION_BOUND = 1.0
CTRL_COST_WEIGHT = 0.1
RESET_NOISE = 0.1


@struct.dataclass
class PointMassState:
    """Physics state of the point mass."""

    pos: jax.Array  # [] float32
    vel: jax.Array  # [] float32


def point_mass_obs(physics: PointMassState) -> jax.Array:
    """``-> [2] float32``: ``[pos, vel]``."""
    return jnp.stack([physics.pos, physics.vel])


def point_mass_dynamics(physics: PointMassState, action: jax.Array) -> PointMassState:
    """One semi-implicit Euler step under ``action [1]`` (clipped to ±1)."""
    force = jnp.clip(action[0], -1.0, 1.0)
    vel = physics.vel + DT * force
    return PointMassState(pos=physics.pos + DT * vel, vel=vel)


class PointMass(Env):
    """The toy task as a Brax ``Env`` (backend ``"jax"``): ``done`` float32, no step limit, no auto-reset."""

    @property
    def observation_size(self) -> int:
        return 2

    @property
    def action_size(self) -> int:
        return 1

    @property
    def backend(self) -> str:
        return "jax"

    def reset(self, rng: jax.Array) -> State:
        pos, vel = jax.random.uniform(rng, (2,), minval=-RESET_NOISE, maxval=RESET_NOISE)
        physics = PointMassState(pos=pos, vel=vel)
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=physics, obs=point_mass_obs(physics), reward=zero, done=zero)

    def step(self, state: State, action: jax.Array) -> State:
        physics = point_mass_dynamics(state.pipeline_state, action)
        reward = 1.0 - jnp.square(physics.pos) - CTRL_COST_WEIGHT * jnp.sum(jnp.square(action))
        done = (jnp.abs(physics.pos) > POSITION_BOUND).astype(jnp.float32)
        return state.replace(
            pipeline_state=physics, obs=point_mass_obs(physics), reward=reward.astype(jnp.float32), done=done
        )

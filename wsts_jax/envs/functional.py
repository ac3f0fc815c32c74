"""The single-stream episode interface the evaluation uses: ``reset(key)`` and ``step(state, action)``.

``FunctionalEnv`` wraps one Brax environment (``GymMJXEnv``, a Brax port, or the toy) and adds the episode
semantics Brax leaves out:

- **sticky done**: ``done`` is set by termination *or* by the step limit (``max_steps``, 1000); once set,
  further steps return the state unchanged except ``reward = 0``. An episode never keeps scoring after it
  ends (raw Brax envs keep stepping and keep paying the healthy reward). There is no auto-reset.
- **stable types**: ``reset`` returns exactly the dtypes, shapes and (strong) weak-types ``step`` returns, so
  a jitted step compiles once and a ``lax.scan`` carry is stable (Brax's hopper/walker2d change weak types
  after their first step otherwise).

Written for one environment; callers ``vmap`` it over seeds.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from flax import struct


@struct.dataclass
class EnvState:
    """One environment's state between steps.

    Attributes:
      obs: ``[obs_dim] float32`` observation after the last step (or at reset).
      reward: ``[] float32`` reward of the step that produced this state; 0 at reset and on every step once done.
      done: ``[] bool`` the episode has ended (terminated or reached ``max_steps``); sticky.
      terminated: ``[] bool`` the episode ended by a termination condition (not by the step limit); sticky.
      steps: ``[] int32`` environment steps taken since reset; stops counting once done.
      brax_state: the wrapped Brax ``State`` (``pipeline_state`` is the physics state: ``mjx.Data`` for the
        MJX tasks, ``PointMassState`` for the toy), frozen once done.
    """

    obs: jax.Array  # [obs_dim] float32
    reward: jax.Array  # [] float32
    done: jax.Array  # [] bool
    terminated: jax.Array  # [] bool
    steps: jax.Array  # [] int32
    brax_state: State


def strong_types(tree):
    """Every array leaf with its dtype kept and its weak type dropped (``x64``-free: dtypes are not widened)."""
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.result_type(x)), tree)


def conform(tree, target):
    """Cast ``tree``'s leaves to the dtypes of ``target``'s (a matching tree of arrays or ShapeDtypeStructs).

    Raises:
      ValueError: the two trees differ in structure or in a leaf's shape.
    """
    leaves, treedef = jax.tree.flatten(tree)
    target_leaves, target_def = jax.tree.flatten(target)
    if treedef != target_def:
        raise ValueError(f"reset and step states differ in structure:\n{treedef}\nvs\n{target_def}")
    out = []
    for leaf, want in zip(leaves, target_leaves, strict=True):
        if jnp.shape(leaf) != want.shape:
            raise ValueError(f"reset and step states differ in a leaf's shape: {jnp.shape(leaf)} vs {want.shape}")
        out.append(jnp.asarray(leaf, dtype=want.dtype))
    return jax.tree.unflatten(treedef, out)


def _own_metrics(state: State) -> State:
    """A copy of ``state`` with fresh ``metrics``/``info`` dicts: some Brax envs update them in place."""
    return state.replace(metrics=dict(state.metrics), info=dict(state.info))


@dataclasses.dataclass(frozen=True, eq=False)
class FunctionalEnv:
    """``reset(key) -> EnvState`` and ``step(state, action) -> EnvState`` for one environment.

    Attributes:
      name: task name (``"hopper"``, ``"walker2d"``, ``"halfcheetah"``, ``"toy"``).
      physics: ``"gym"`` (Gymnasium XML in MJX), ``"brax"`` (Brax's port in MJX) or ``"jax"`` (the toy).
      brax_env: the wrapped Brax environment (a plain Brax ``Env``, usable by Brax's trainers).
      obs_dim: observation size.
      act_dim: action size.
      action_low: ``[act_dim] float32`` lower action bounds.
      action_high: ``[act_dim] float32`` upper action bounds.
      max_steps: the step limit that sets ``done`` (1000 for the D4RL tasks).
    """

    name: str
    physics: str
    brax_env: Env
    obs_dim: int
    act_dim: int
    action_low: np.ndarray
    action_high: np.ndarray
    max_steps: int = 1000

    def _raw_step(self, brax_state: State, action: jax.Array) -> State:
        return strong_types(self.brax_env.step(_own_metrics(brax_state), action))

    def reset(self, key: jax.Array) -> EnvState:
        """A fresh episode from ``key`` (a PRNG key); ``reward = 0``, ``done = False``, ``steps = 0``."""
        brax_state = self.brax_env.reset(key)
        zero_action = jnp.zeros((self.act_dim,), jnp.float32)
        stepped = jax.eval_shape(self._raw_step, _own_metrics(brax_state), zero_action)
        brax_state = conform(_own_metrics(brax_state), stepped)
        false = jnp.zeros((), jnp.bool_)
        return EnvState(
            obs=brax_state.obs,
            reward=jnp.zeros((), jnp.float32),
            done=false,
            terminated=false,
            steps=jnp.zeros((), jnp.int32),
            brax_state=brax_state,
        )

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """One environment step under ``action [act_dim]`` (passed to the physics as given).

        If ``state.done`` the result is ``state`` with ``reward = 0`` (the physics is still evaluated, to keep
        shapes static, and discarded).
        """
        action = jnp.asarray(action, jnp.float32)
        if action.shape != (self.act_dim,):
            raise ValueError(f"{self.name}: action shape {action.shape}, expected ({self.act_dim},)")
        brax_state = self._raw_step(state.brax_state, action)
        steps = state.steps + 1
        terminated = brax_state.done > 0
        moved = EnvState(
            obs=brax_state.obs,
            reward=brax_state.reward,
            done=terminated | (steps >= self.max_steps),
            terminated=terminated,
            steps=steps,
            brax_state=brax_state,
        )
        frozen = state.replace(reward=jnp.zeros_like(state.reward))
        return jax.tree.map(lambda old, new: jnp.where(state.done, old, new), frozen, moved)

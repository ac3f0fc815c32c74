"""Gymnasium's own MuJoCo models (the D4RL tasks') stepped in MJX, as Brax ``PipelineEnv`` subclasses.

The physics model is read unchanged from the XML files that ship inside the installed ``gymnasium`` package
(``gymnasium/envs/mujoco/assets``), so every ``<option>`` the XML sets is honoured: hopper.xml and walker2d.xml
ask for the RK4 integrator with a 2 ms timestep, half_cheetah.xml for Euler with a 10 ms timestep; none sets
solver options, so MuJoCo's defaults apply (Newton, 100 iterations, 50 line-search iterations, tolerance
1e-8). MJX 3.x implements Euler, RK4 and implicitfast and reads ``opt.iterations`` / ``opt.ls_iterations``, so
the model runs as written (in float32).

In float32 MJX's Newton solver seldom meets MuJoCo's 1e-8 tolerance, so it runs all of its iterations: the
``gym-fast`` variant (:data:`FAST_SOLVER`) caps them at 8 solver and 8 line-search iterations, about 3x faster
on a CPU, for behaviour-policy training; datasets and evaluations use ``gym`` (agreement with Gymnasium for both
is measured in ``tests/test_envs.py``).

Observation, reward, termination and reset noise follow Gym's v2/v3 environments, which generated D4RL:

- observation: ``qpos[1:]`` then ``qvel`` (clipped to ±10 for hopper and walker2d, unclipped for halfcheetah);
- reward: ``forward_weight * dx/dt + healthy_reward - ctrl_cost_weight * |action|^2``, with ``dt = timestep *
  frame_skip``. The healthy reward is paid on every step, the terminating one included (Gym v2/v3 and D4RL;
  Gymnasium v5 pays it only while healthy, which differs on the terminating step alone);
- termination (``done``): hopper when not (``z > 0.7`` and ``|angle| < 0.2`` and every entry of
  ``[qpos[2:], qvel]`` (unclipped) inside ``(-100, 100)``); walker2d when not (``0.8 < z < 2`` and
  ``|angle| < 1``); halfcheetah never;
- reset: ``qpos0`` plus uniform noise ``±0.005`` on qpos and qvel (hopper, walker2d); halfcheetah uniform
  ``±0.1`` on qpos and ``0.1 * normal`` on qvel.

The ``action`` is passed to the physics as given: MuJoCo (and MJX) clamp ``ctrl`` to ``ctrlrange`` and the
control cost is charged on the unclamped action, as in Gym.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import warnings
from typing import Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import PipelineEnv, State
from brax.io import mjcf

Range = tuple[float, float]


@dataclasses.dataclass(frozen=True)
class LocomotionSpec:
    """Everything that distinguishes one Gym locomotion task from another.

    Attributes:
      name: registry name (``"hopper"``, ``"walker2d"``, ``"halfcheetah"``).
      xml_file: model file under ``gymnasium/envs/mujoco/assets``.
      frame_skip: physics steps per environment step.
      ctrl_cost_weight: weight of ``sum(action**2)`` in the reward.
      forward_reward_weight: weight of the forward velocity ``dx/dt``.
      healthy_reward: paid on every step while the episode runs (0 for halfcheetah).
      qvel_clip: observation clips ``qvel`` to ``±qvel_clip``; ``None`` leaves it unclipped.
      healthy_z_range: open interval for ``qpos[1]`` (torso height); ``None``: no check.
      healthy_angle_range: open interval for ``qpos[2]`` (torso pitch); ``None``: no check.
      healthy_state_range: open interval for every entry of ``[qpos[2:], qvel]``; ``None``: no check.
      reset_noise_scale: half-width of the uniform qpos noise, and the qvel noise scale.
      qvel_noise: ``"uniform"`` (``U(-s, s)``) or ``"normal"`` (``s * N(0, 1)``) noise on the initial qvel.
    """

    name: str
    xml_file: str
    frame_skip: int
    ctrl_cost_weight: float
    forward_reward_weight: float = 1.0
    healthy_reward: float = 0.0
    qvel_clip: float | None = None
    healthy_z_range: Range | None = None
    healthy_angle_range: Range | None = None
    healthy_state_range: Range | None = None
    reset_noise_scale: float = 5e-3
    qvel_noise: Literal["uniform", "normal"] = "uniform"

    @property
    def terminates(self) -> bool:
        """Whether any health check can end an episode."""
        ranges = (self.healthy_z_range, self.healthy_angle_range, self.healthy_state_range)
        return any(r is not None for r in ranges)


HOPPER = LocomotionSpec(
    name="hopper",
    xml_file="hopper.xml",
    frame_skip=4,
    ctrl_cost_weight=1e-3,
    healthy_reward=1.0,
    qvel_clip=10.0,
    healthy_z_range=(0.7, float("inf")),
    healthy_angle_range=(-0.2, 0.2),
    healthy_state_range=(-100.0, 100.0),
)

# walker2d.xml (not Gymnasium v5's default walker2d_v5.xml): feet friction 0.9 / 1.9 as in Gym v2/v3 and D4RL.
WALKER2D = LocomotionSpec(
    name="walker2d",
    xml_file="walker2d.xml",
    frame_skip=4,
    ctrl_cost_weight=1e-3,
    healthy_reward=1.0,
    qvel_clip=10.0,
    healthy_z_range=(0.8, 2.0),
    healthy_angle_range=(-1.0, 1.0),
)

HALFCHEETAH = LocomotionSpec(
    name="halfcheetah",
    xml_file="half_cheetah.xml",
    frame_skip=5,
    ctrl_cost_weight=0.1,
    reset_noise_scale=0.1,
    qvel_noise="normal",
)

SPECS: dict[str, LocomotionSpec] = {spec.name: spec for spec in (HOPPER, WALKER2D, HALFCHEETAH)}


# ---- model loading --------------------------------------------------------------------------------------------
def gym_xml_text(xml_file: str) -> str:
    """Text of one of Gymnasium's MuJoCo model files (``gymnasium/envs/mujoco/assets/<xml_file>``).

    Raises:
      ImportError: gymnasium is not installed (it carries the model files used by ``physics="gym"``).
    """
    try:
        root = importlib.resources.files("gymnasium")
    except ModuleNotFoundError as err:
        raise ImportError(
            "physics='gym' reads Gymnasium's MuJoCo XML models: install gymnasium (pip install gymnasium)"
        ) from err
    return (root / "envs" / "mujoco" / "assets" / xml_file).read_text()


#: Solver caps of the ``gym-fast`` physics variant (``opt.iterations``, ``opt.ls_iterations``).
FAST_SOLVER: dict[str, int] = {"iterations": 8, "ls_iterations": 8}


def load_gym_model(xml_file: str, solver: dict[str, int] | None = None) -> mujoco.MjModel:
    """Gymnasium's MuJoCo model, compiled by MuJoCo with no changes (no body fusing, options as written).

    ``solver`` overrides ``mjOption`` fields (e.g. :data:`FAST_SOLVER`); ``None`` keeps the XML's options.
    """
    model = mujoco.MjModel.from_xml_string(gym_xml_text(xml_file))
    for field, value in (solver or {}).items():
        if not hasattr(model.opt, field):
            raise ValueError(f"unknown MuJoCo option {field!r} in solver overrides {solver}")
        setattr(model.opt, field, value)
    return model


# ---- pure task functions --------------------------------------------------------------------------------------
def observation(spec: LocomotionSpec, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    """``qpos [nq], qvel [nv] -> obs [nq - 1 + nv]``: positions without the root's x, then velocities."""
    velocity = qvel if spec.qvel_clip is None else jnp.clip(qvel, -spec.qvel_clip, spec.qvel_clip)
    return jnp.concatenate([qpos[1:], velocity])


def _inside(value: jax.Array, bounds: Range) -> jax.Array:
    low, high = bounds
    return jnp.all((low < value) & (value < high))


def is_healthy(spec: LocomotionSpec, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    """``[] bool``: all of the spec's health checks pass (always True when it has none).

    NaNs fail every comparison, so a diverged state is unhealthy wherever a check looks at it.
    """
    healthy = jnp.array(True)
    if spec.healthy_z_range is not None:
        healthy &= _inside(qpos[1], spec.healthy_z_range)
    if spec.healthy_angle_range is not None:
        healthy &= _inside(qpos[2], spec.healthy_angle_range)
    if spec.healthy_state_range is not None:
        healthy &= _inside(jnp.concatenate([qpos[2:], qvel]), spec.healthy_state_range)
    return healthy


def reward_terms(
    spec: LocomotionSpec, x_before: jax.Array, x_after: jax.Array, dt: jax.Array | float, action: jax.Array
) -> dict[str, jax.Array]:
    """Gym's reward terms for one environment step; every value is a float32 scalar ``[]``.

    ``reward = forward_reward_weight * (x_after - x_before) / dt + healthy_reward - ctrl_cost``.
    """
    x_velocity = (x_after - x_before) / dt
    forward = spec.forward_reward_weight * x_velocity
    ctrl_cost = spec.ctrl_cost_weight * jnp.sum(jnp.square(action))
    healthy = jnp.full((), spec.healthy_reward, jnp.float32)
    return {
        "reward": (forward + healthy - ctrl_cost).astype(jnp.float32),
        "reward_forward": forward.astype(jnp.float32),
        "reward_ctrl": (-ctrl_cost).astype(jnp.float32),
        "reward_healthy": healthy,
        "x_position": jnp.asarray(x_after, jnp.float32),
        "x_velocity": x_velocity.astype(jnp.float32),
    }


def reset_noise(
    spec: LocomotionSpec, key: jax.Array, init_qpos: jax.Array, init_qvel: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Initial ``qpos [nq], qvel [nv]``: the model's rest pose plus Gym's reset noise."""
    key_qpos, key_qvel = jax.random.split(key)
    scale = spec.reset_noise_scale
    qpos = init_qpos + jax.random.uniform(key_qpos, init_qpos.shape, minval=-scale, maxval=scale)
    if spec.qvel_noise == "uniform":
        qvel = init_qvel + jax.random.uniform(key_qvel, init_qvel.shape, minval=-scale, maxval=scale)
    else:
        qvel = init_qvel + scale * jax.random.normal(key_qvel, init_qvel.shape)
    return qpos, qvel


_METRIC_KEYS = ("reward_forward", "reward_ctrl", "reward_healthy", "x_position", "x_velocity")


class GymMJXEnv(PipelineEnv):
    """One Gym locomotion task on Gymnasium's XML, stepped by MJX through Brax's ``mjx`` pipeline.

    A plain Brax environment (no step limit, no freezing after ``done``), so Brax's trainers can use it;
    ``wsts_jax.envs.make_env`` wraps it with the episode semantics the evaluation needs.
    ``State.done`` is float32 (1.0 = terminated), ``State.reward`` float32 ``[]``, ``State.obs`` float32
    ``[obs_dim]``; ``State.metrics`` holds the reward terms, ``x_position`` and ``x_velocity``.
    """

    def __init__(self, spec: LocomotionSpec, mj_model: mujoco.MjModel | None = None):
        mj_model = load_gym_model(spec.xml_file) if mj_model is None else mj_model
        with warnings.catch_warnings():  # Brax's "not actively maintained" notice, printed for every model
            warnings.filterwarnings("ignore", message="Brax System", category=UserWarning)
            sys = mjcf.load_model(mj_model)
        super().__init__(sys=sys, backend="mjx", n_frames=spec.frame_skip)
        self.spec = spec
        self._init_qpos = np.asarray(mj_model.qpos0, np.float32)  # [nq]
        self._init_qvel = np.zeros(mj_model.nv, np.float32)  # [nv]
        self._obs_dim = mj_model.nq - 1 + mj_model.nv
        self._action_range = np.asarray(mj_model.actuator_ctrlrange, np.float32)  # [nu, 2]

    @property
    def observation_size(self) -> int:
        return self._obs_dim

    @property
    def action_range(self) -> np.ndarray:
        """``[act_dim, 2]`` float32: the actuators' ``ctrlrange`` (low, high)."""
        return self._action_range

    def reset(self, rng: jax.Array) -> State:
        qpos, qvel = reset_noise(self.spec, rng, jnp.asarray(self._init_qpos), jnp.asarray(self._init_qvel))
        pipeline_state = self.pipeline_init(qpos, qvel)
        zero = jnp.zeros((), jnp.float32)
        return State(
            pipeline_state=pipeline_state,
            obs=observation(self.spec, pipeline_state.qpos, pipeline_state.qvel),
            reward=zero,
            done=zero,
            metrics={key: zero for key in _METRIC_KEYS},
        )

    def step(self, state: State, action: jax.Array) -> State:
        before = state.pipeline_state
        after = self.pipeline_step(before, action)
        terms = reward_terms(self.spec, before.qpos[0], after.qpos[0], self.dt, action)
        if self.spec.terminates:
            done = 1.0 - is_healthy(self.spec, after.qpos, after.qvel).astype(jnp.float32)
        else:
            done = jnp.zeros((), jnp.float32)
        return state.replace(
            pipeline_state=after,
            obs=observation(self.spec, after.qpos, after.qvel),
            reward=terms.pop("reward"),
            done=done,
            metrics={**state.metrics, **terms},
        )

"""Environment tests: MJX vs Gymnasium's CPU MuJoCo, episode semantics, stable types, the toy, layout checks.

MJX compiles take tens of seconds on a small CPU, so each MJX task is compiled exactly once: one jitted
``rollout(key, steps0, actions)`` (reset, then a ``lax.scan`` of ``env.step``) per task, module-scoped and
reused by every test of that task with different inputs of the same shapes.
"""

from __future__ import annotations

import functools
import importlib.resources

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from wsts_jax.envs import (
    D4RL_REF,
    ENV_NAMES,
    SPECS,
    action_bounds_of,
    check_dataset_matches_env,
    make_env,
    normalized_score,
)
from wsts_jax.envs.gym_mjx import reset_noise

HORIZON = 300  # scan length of every MJX rollout below (one compile per task)

# Gymnasium v5 ids configured to match Gym v2/v3 (which generated D4RL): v5's defaults already match in
# frame_skip, reward weights, health ranges, reset noise and observation layout; walker2d needs the
# walker2d.xml model (v5 defaults to walker2d_v5.xml, with a different foot friction). One v5 difference is
# corrected for in the comparison: v5 pays the healthy reward only while healthy, v2/v3 on every step (the
# terminating one included).
GYM_IDS = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5", "halfcheetah": "HalfCheetah-v5"}

# Agreement of physics="gym" (MJX, float32) with Gymnasium (MuJoCo, float64) from the same initial state under
# the same actions. One-step errors are float32-sized (~4e-6 on velocities, up to ~1e-3 when a contact appears
# at the margin), and the gaits are chaotic: violent random actions make the two diverge after ~25 (cheetah)
# to ~50 (walker2d) steps. So each scenario compares a horizon over which the dynamics stay close.
# Measured max |error| (obs entries / rewards) on a 2-core x86 CPU (jax 0.10.2, mujoco 3.17.0) is in the
# comment; tolerances are set about 10x above it.
SCENARIOS = {
    # id: (task, policy kp, noise scale, steps compared, obs atol, reward atol)
    "hopper-pd-300": ("hopper", 3.0, 0.3, 300, 5e-4, 3e-4),  # 300 steps: 3.6e-5 / 2.7e-5
    "hopper-random-fall": ("hopper", 0.0, 1.0, 300, 2e-4, 2e-5),  # falls at step 16: 1.3e-5 / 1.6e-6
    "walker2d-noise-fall": ("walker2d", 0.0, 0.3, 300, 1e-3, 1e-4),  # falls at step 28: 8.9e-5 / 5.1e-6
    "walker2d-pd-40": ("walker2d", 1.0, 0.3, 40, 2e-2, 2e-4),  # 40 steps (falls at 151): 2.2e-3 / 1.8e-5
    "halfcheetah-noise-300": ("halfcheetah", 0.0, 0.3, 300, 6e-4, 6e-5),  # 300 steps: 5.9e-5 / 5.0e-6
    "halfcheetah-random-20": ("halfcheetah", 0.0, 1.0, 20, 2e-3, 2e-4),  # 20 steps: 2.0e-4 / 1.9e-5
    # physics="gym-fast" (MJX's solver capped at 8 + 8 iterations), the behaviour-training variant
    "hopper-pd-300-fast": ("hopper", 3.0, 0.3, 300, 5e-4, 3e-4, "gym-fast"),  # 300 steps: 3.6e-5 / 2.7e-5
}


# ---- helpers --------------------------------------------------------------------------------------------------
def _avals(tree):
    """Shape, dtype and weak type of every leaf (what decides a jit cache hit)."""
    return jax.tree.map(lambda x: (jnp.shape(x), jnp.result_type(x), jax.typeof(x).weak_type), tree)


def _make_rollout(env, seen: dict):
    """Jitted ``(key, steps0 [] int32, actions [T, act_dim]) -> (first, trajectory)``.

    ``first`` holds the reset state's obs, qpos, qvel; ``trajectory`` the per-step obs, reward, done,
    terminated, steps, qpos, qvel (leading axis T). ``steps0`` is added to the reset's step count (to reach
    the step limit quickly). Records the reset and step avals in ``seen`` while tracing.
    """

    def rollout(key, steps0, actions):
        state = env.reset(key)
        seen["reset"] = _avals(state)
        state = state.replace(steps=state.steps + steps0)

        def body(state, action):
            new = env.step(state, action)
            seen["step"] = _avals(new)
            physics = new.brax_state.pipeline_state
            record = dict(obs=new.obs, reward=new.reward, done=new.done, terminated=new.terminated,
                          steps=new.steps, qpos=physics.qpos, qvel=physics.qvel)
            return new, record

        _, trajectory = jax.lax.scan(body, state, actions)
        physics = state.brax_state.pipeline_state
        return dict(obs=state.obs, qpos=physics.qpos, qvel=physics.qvel), trajectory

    return jax.jit(rollout)


class _Task:
    """One MJX task: its env, its compiled rollout, and the avals seen while tracing it."""

    def __init__(self, name: str, physics: str = "gym"):
        self.env = make_env(name, physics)
        self.seen: dict = {}
        self.rollout = _make_rollout(self.env, self.seen)

    def run(self, key, actions, steps0=0):
        first, trajectory = self.rollout(key, jnp.int32(steps0), jnp.asarray(actions, jnp.float32))
        return jax.tree.map(np.asarray, first), jax.tree.map(np.asarray, trajectory)


@functools.cache
def _task(name: str, physics: str = "gym") -> _Task:
    """Module-wide cache: each MJX task is built and compiled once per test session."""
    return _Task(name, physics)


def _gym_env(name: str):
    gym = pytest.importorskip("gymnasium")
    pytest.importorskip("imageio", reason="gymnasium's MuJoCo envs need gymnasium[mujoco]")
    xml = importlib.resources.files("gymnasium") / "envs" / "mujoco" / "assets" / SPECS[name].xml_file
    return gym.make(GYM_IDS[name], xml_file=str(xml)).unwrapped


def _gym_rollout(name, qpos, qvel, kp, noise, horizon, seed):
    """Gymnasium from ``qpos, qvel`` under ``a = clip(-kp q - 0.1 kp qd + noise U(-1, 1), -1, 1)`` on the joints.

    Returns obs [n, obs_dim], v2/v3 rewards [n], terminated [n] (n <= horizon: the steps up to and including
    termination), and actions [horizon, act_dim] (the policy's, then uniform random after termination).
    """
    env = _gym_env(name)
    env.reset(seed=seed)
    env.set_state(np.asarray(qpos, np.float64), np.asarray(qvel, np.float64))
    rng = np.random.default_rng(seed)
    healthy_reward = SPECS[name].healthy_reward
    actions = rng.uniform(-1, 1, (horizon, env.model.nu)).astype(np.float32)
    obs, rewards, terms = [], [], []
    for t in range(horizon):
        joints, joint_vel = env.data.qpos[3:], env.data.qvel[3:]
        action = -kp * joints - 0.1 * kp * joint_vel + noise * rng.uniform(-1, 1, env.model.nu)
        actions[t] = np.clip(action, -1, 1)
        ob, reward, terminated, _, info = env.step(actions[t])
        if healthy_reward:  # v2/v3 pay the healthy reward on the terminating step too
            reward += healthy_reward - info["reward_survive"]
        obs.append(ob)
        rewards.append(reward)
        terms.append(terminated)
        if terminated:
            break
    env.close()
    return np.array(obs), np.array(rewards), np.array(terms), actions


def _reset_qpos_qvel(env, key):
    """The initial qpos, qvel that ``env.reset(key)`` draws (computed eagerly, no compile)."""
    brax_env = env.brax_env
    return reset_noise(brax_env.spec, key, jnp.asarray(brax_env._init_qpos), jnp.asarray(brax_env._init_qvel))


def _assert_frozen_from(traj, end: int):
    """After step ``end`` (done), nothing moves, nothing scores, the step count stops."""
    assert traj["done"][end:].all()
    assert np.all(traj["reward"][end + 1 :] == 0.0)
    for field in ("obs", "qpos", "qvel", "steps", "terminated"):
        tail = traj[field][end + 1 :]
        np.testing.assert_array_equal(tail, np.broadcast_to(traj[field][end], tail.shape), err_msg=field)


# ---- Gym physics vs Gymnasium ---------------------------------------------------------------------------------
@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_gym_physics_matches_gymnasium(scenario):
    name, kp, noise, compared, obs_atol, reward_atol, *physics = SCENARIOS[scenario]
    task = _task(name, *physics)
    key = jax.random.key(3)
    qpos0, qvel0 = _reset_qpos_qvel(task.env, key)
    gym_obs, gym_rewards, gym_terms, actions = _gym_rollout(name, qpos0, qvel0, kp, noise, HORIZON, seed=0)
    first, traj = task.run(key, actions)

    np.testing.assert_allclose(first["qpos"], qpos0, atol=1e-7)  # Gymnasium started from our reset state
    np.testing.assert_allclose(first["obs"], np.concatenate([qpos0[1:], qvel0]), atol=1e-7)
    n = min(len(gym_obs), compared)
    obs_err = np.abs(traj["obs"][:n] - gym_obs[:n]).max(axis=1)  # [n]
    reward_err = np.abs(traj["reward"][:n] - gym_rewards[:n])  # [n]
    print(f"\n{scenario}: {n} steps compared, max |obs err| {obs_err.max():.2e}, "
          f"max |reward err| {reward_err.max():.2e}, terminated {bool(gym_terms[-1])} after {len(gym_terms)}")
    assert obs_err.max() < obs_atol
    assert reward_err.max() < reward_atol
    np.testing.assert_array_equal(traj["terminated"][:n], gym_terms[:n])
    if gym_terms[-1] and len(gym_terms) <= compared:  # both terminated on the same step; ours then freezes
        end = len(gym_terms) - 1
        assert not traj["done"][:end].any() and traj["reward"][end] != 0.0
        assert traj["steps"][end] == end + 1
        _assert_frozen_from(traj, end)
    else:
        assert not traj["done"][:n].any()
        np.testing.assert_array_equal(traj["steps"][:n], np.arange(1, n + 1))


def test_step_limit_sets_done_and_freezes():
    """Starting 10 steps short of the limit, the 10th step sets done (not terminated) and freezes the state."""
    task = _task("halfcheetah")
    env = task.env
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, (HORIZON, env.act_dim))
    _, traj = task.run(jax.random.key(0), actions, steps0=env.max_steps - 10)
    assert env.max_steps == 1000
    assert not traj["done"][:9].any() and traj["done"][9]
    assert traj["steps"][9] == env.max_steps and not traj["terminated"].any()
    _assert_frozen_from(traj, 9)


@pytest.mark.parametrize("name", ["hopper", "walker2d", "halfcheetah"])
def test_reset_types_equal_step_types(name):
    """reset's state has exactly step's shapes, dtypes and weak types, so the scan carry and jit are stable."""
    task = _task(name)
    if "step" not in task.seen:
        task.run(jax.random.key(0), np.zeros((HORIZON, task.env.act_dim)))
    assert task.seen["reset"] == task.seen["step"]
    env = task.env
    obs_aval, reward_aval, done_aval = task.seen["reset"].obs, task.seen["reset"].reward, task.seen["reset"].done
    assert obs_aval == ((env.obs_dim,), jnp.float32, False)
    assert reward_aval == ((), jnp.float32, False) and done_aval == ((), jnp.bool_, False)


def test_env_attributes():
    expected = {"hopper": (11, 3), "walker2d": (17, 6), "halfcheetah": (17, 6)}
    for name, (obs_dim, act_dim) in expected.items():
        env = _task(name).env
        assert (env.name, env.physics, env.obs_dim, env.act_dim, env.max_steps) == (name, "gym", obs_dim, act_dim, 1000)
        np.testing.assert_array_equal(env.action_low, -np.ones(act_dim, np.float32))
        np.testing.assert_array_equal(env.action_high, np.ones(act_dim, np.float32))
        assert env.brax_env.backend == "mjx"
        # the XML's options reach MJX: RK4 (hopper, walker2d) / Euler (halfcheetah), MuJoCo's default solver
        opt = env.brax_env.sys.opt
        integrator = mujoco.mjtIntegrator.mjINT_EULER if name == "halfcheetah" else mujoco.mjtIntegrator.mjINT_RK4
        assert int(opt.integrator) == int(integrator)
        assert (int(opt.iterations), int(opt.ls_iterations)) == (100, 50)
    assert set(ENV_NAMES) == {"hopper", "walker2d", "halfcheetah", "toy"}


# ---- Brax ports -----------------------------------------------------------------------------------------------
def test_brax_halfcheetah_steps_under_jit():
    env = make_env("halfcheetah", physics="brax")
    assert (env.physics, env.obs_dim, env.act_dim) == ("brax", 17, 6)

    @jax.jit
    def three_steps(key, actions):
        state = env.reset(key)
        return state, jax.lax.scan(lambda s, a: (env.step(s, a), s.reward), state, actions)[0]

    state0, state3 = three_steps(jax.random.key(0), 0.5 * jnp.ones((3, env.act_dim)))
    assert int(state3.steps) == 3 and not bool(state3.done)
    assert state3.obs.shape == (17,) and np.isfinite(np.asarray(state3.obs)).all()
    assert np.isfinite(float(state3.reward)) and float(state3.reward) != 0.0
    assert _avals(state0) == _avals(state3)


def test_brax_hopper_reset_types_equal_step_types():
    """Raw Brax hopper changes weak types after its first step; the wrapper's reset already has step's types."""
    env = make_env("hopper", physics="brax")
    key, action = jax.random.key(0), jnp.zeros(env.act_dim)
    raw_reset = jax.eval_shape(env.brax_env.reset, key)
    raw_step = jax.eval_shape(env.brax_env.step, raw_reset, action)
    assert raw_reset.done.weak_type != raw_step.done.weak_type  # the Brax behaviour being fixed
    reset = jax.eval_shape(env.reset, key)
    step = jax.eval_shape(env.step, reset, action)
    assert jax.tree.map(lambda x: (x.shape, x.dtype, x.weak_type), reset) == jax.tree.map(
        lambda x: (x.shape, x.dtype, x.weak_type), step
    )


# ---- the toy --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def toy():
    return make_env("toy")


def _toy_pd(state):
    """A stabilising policy: ``a = -pos - vel`` (keeps the point mass well inside ±1)."""
    return -(state.obs[:1] + state.obs[1:])


def test_toy_vmap_scan_reaches_step_limit(toy):
    """8 seeds under vmap, 1005 scanned steps: done exactly at step 1000 (not terminated), then frozen."""

    @jax.jit
    def run(keys):
        def one(key):
            def body(state, _):
                new = toy.step(state, _toy_pd(state))
                return new, (new.reward, new.done, new.terminated, new.steps, new.obs)

            return jax.lax.scan(body, toy.reset(key), None, length=1005)[1]

        return jax.vmap(one)(keys)

    reward, done, terminated, steps, obs = jax.tree.map(np.asarray, run(jax.random.split(jax.random.key(0), 8)))
    assert reward.shape == (8, 1005) and obs.shape == (8, 1005, 2)
    assert not terminated.any()
    assert not done[:, :999].any() and done[:, 999:].all()
    np.testing.assert_array_equal(steps[:, 999:], 1000)
    assert np.all(reward[:, :1000] > 0.5) and np.all(reward[:, 1000:] == 0.0)
    np.testing.assert_array_equal(obs[:, 1000:], np.broadcast_to(obs[:, 999:1000], obs[:, 1000:].shape))


def test_toy_termination_freezes(toy):
    """From rest, a = +1 gives pos_n = 0.005 n (n + 1): |pos| > 1 first at n = 14; then reward 0 and frozen."""
    state = toy.reset(jax.random.key(0))
    physics = state.brax_state.pipeline_state.replace(pos=jnp.float32(0.0), vel=jnp.float32(0.0))
    state = state.replace(obs=jnp.zeros(2), brax_state=state.brax_state.replace(pipeline_state=physics))
    step = jax.jit(toy.step)
    rewards, dones = [], []
    for _ in range(20):
        state = step(state, jnp.ones(1))
        rewards.append(float(state.reward))
        dones.append(bool(state.done))
        if len(dones) == 14:
            terminal = state
    assert dones == [False] * 13 + [True] * 7
    assert rewards[13] != 0.0 and rewards[14:] == [0.0] * 6
    assert bool(state.terminated) and int(state.steps) == 14
    np.testing.assert_array_equal(np.asarray(state.obs), np.asarray(terminal.obs))
    np.testing.assert_allclose(float(terminal.obs[0]), 0.005 * 14 * 15, rtol=1e-5)
    # reward of step 1: pos = 0.01, a = 1: 1 - 1e-4 - 0.1
    np.testing.assert_allclose(rewards[0], 1.0 - 1e-4 - 0.1, rtol=1e-6)


def test_toy_jit_step_compiles_once_and_scan_carry_is_stable(toy):
    traces = []

    def counted_step(state, action):
        traces.append(1)
        return toy.step(state, action)

    step = jax.jit(counted_step)
    state = toy.reset(jax.random.key(1))
    for _ in range(3):
        state = step(state, jnp.zeros(1))
    assert len(traces) == 1  # the reset state and stepped states hit the same jit cache entry
    reset_avals = _avals(toy.reset(jax.random.key(1)))

    @jax.jit
    def scan3(key):
        return jax.lax.scan(lambda s, _: (toy.step(s, jnp.zeros(1)), None), toy.reset(key), None, length=3)[0]

    assert _avals(scan3(jax.random.key(2))) == reset_avals
    assert int(scan3(jax.random.key(2)).steps) == 3


# ---- registry and layout checks -------------------------------------------------------------------------------
def test_make_env_rejects_unknown():
    with pytest.raises(ValueError, match="unknown environment"):
        make_env("ant")
    with pytest.raises(ValueError, match="unknown physics"):
        make_env("hopper", physics="bullet")
    with pytest.raises(ValueError, match="pure JAX"):
        make_env("toy", physics="brax")


def test_check_dataset_matches_env(toy):
    check_dataset_matches_env(2, 1, (np.array([-1.0]), np.array([1.0])), toy)  # exact bounds are fine
    check_dataset_matches_env(2, 1, None, toy)
    with pytest.raises(ValueError, match=r"observation size: dataset 11 vs env 'toy' \(physics 'jax'\) 2"):
        check_dataset_matches_env(11, 1, None, toy)
    with pytest.raises(ValueError, match=r"action size: dataset 3 vs env 'toy' \(physics 'jax'\) 1"):
        check_dataset_matches_env(2, 3, None, toy)
    actions = np.array([[0.5], [-1.2], [0.9]], np.float32)
    with pytest.raises(ValueError, match=r"outside the env's bounds in dims \[0\]: dataset min \[-1.2"):
        check_dataset_matches_env(2, 1, action_bounds_of(actions), toy)
    with pytest.raises(ValueError) as info:  # both size mismatches are reported together
        check_dataset_matches_env(17, 6, None, toy)
    assert "observation size" in str(info.value) and "action size" in str(info.value)


def test_check_dataset_matches_hopper_layout():
    env = _task("hopper").env
    check_dataset_matches_env(11, 3, (-np.ones(3), np.ones(3)), env)
    with pytest.raises(ValueError, match=r"observation size: dataset 17 vs env 'hopper' \(physics 'gym'\) 11"):
        check_dataset_matches_env(17, 6, None, env)


def test_normalized_score():
    for name, (random_return, expert_return) in D4RL_REF.items():
        np.testing.assert_allclose(normalized_score(name, [random_return, expert_return]), [0.0, 100.0])
    np.testing.assert_allclose(normalized_score("hopper", 3234.3 / 2 - 20.272305 / 2), 50.0)
    with pytest.raises(ValueError):
        normalized_score("toy", 1.0)


def test_importing_the_envs_prints_nothing():
    """mujoco.mjx's "Failed to import warp" lines (Warp is an optional backend) stay off stdout."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", "import wsts_jax.envs, wsts_jax.behavior"], capture_output=True,
                         text=True, check=True)
    assert out.stdout == ""

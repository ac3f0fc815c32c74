"""Soft Actor-Critic for behaviour policies that resumes across processes (issue 33).

Brax's ``sac.train`` keeps its training state inside one process: its restore path brings back only the policy
and the normaliser, so a run cut by a device call's time limit starts again from a fresh critic, optimiser and
replay buffer. :func:`train` is a SAC loop of its own, assembled from Brax's public parts (``sac.networks``,
``sac.losses.make_losses``, ``gradients.gradient_update_fn``, ``replay_buffers.UniformSamplingQueue``,
``acting.actor_step`` / ``acting.Evaluator``, ``acme.running_statistics``, the training wrappers), that saves
its whole state at every evaluation and goes on from it when called again on the same ``run_dir``.

**Algorithm** (Brax's SAC, same hyperparameter names and defaults, see :data:`HYPERPARAMETERS`): a *training step*
is ``num_envs`` environment steps with the current stochastic policy, their transitions inserted into the replay
buffer and the observation normaliser updated with them, then ``grad_updates_per_step`` updates (temperature,
twin critic, actor, Polyak target with ``tau``), each on ``batch_size`` transitions sampled uniformly with
replacement. Before the first update ``ceil(min_replay_size / num_envs)`` steps prefill the buffer (counted in
the env steps, as Brax counts them). The run is ``max(num_evals - 1, 1)`` *epochs* of
``ceil((num_timesteps - prefill) / (epochs * num_envs))`` training steps, one compiled ``lax.scan`` each; an
evaluation (``num_eval_envs`` episodes, Brax's ``Evaluator``) comes before the first epoch (when
``num_evals > 1``, as Brax) and after each. One device: ``jit``, no ``pmap``.

**Run directory** (only with ``run_dir``)::

    checkpoints/<step as 12 digits>/   after each epoch, what Brax's SAC writes there: the orbax tree
                                       (normaliser, policy params) + sac_network_config.json
    state/LATEST.json                  {"folder", "step", "files": {name: bytes}}: the state in force
    state/<step>-<tag>/index.json      meta (hyperparameters, env steps, epochs done, wall time) and where each
                                       array lies in the part files
    state/<step>-<tag>/part-NNN.npz    the arrays, each file at most ``max_file_bytes`` (16 MiB by default:
                                       the size of a file that comes back from the GPU machine)

The state holds the policy, Q and target-Q params, the three Adam states, log-alpha, the normaliser, the PRNG
keys (loop, evaluator, buffer), the env steps and epochs done, the replay buffer's contents and, by default, the
training env states. Order at each evaluation: checkpoint, evaluation, ``progress_fn`` (the caller logs), state.

**Resume**: when ``<run_dir>/state/LATEST.json`` exists, the hyperparameters must equal the saved ones (else
``InputError`` naming each difference), the state is loaded and the loop goes on with the next epoch. With the
env states saved (``save_env_state``, default) and the whole buffer kept, a resumed run computes exactly what an
uninterrupted one does (bitwise on one machine and JAX build). Without them (``save_env_state=False``, or a saved
env state that no longer fits the env) the training envs are reset afresh on resume: every episode running at the
save is cut there (its transitions are in the buffer; the new episodes start from new reset states), which
changes the data from then on but not the algorithm.

**Kill safety**: a new state is written into a new folder, each file atomically (``wsts_jax.io.atomic_path``),
and takes effect only when ``LATEST.json`` is replaced (atomically, after the folder's files reached the disk);
older folders are deleted after that. A kill at any moment leaves either the old or the new state in force, both
complete.

**Buffer, compactly**: only the filled rows are saved; ``next_observation`` is stored only where it differs from
the same env's next row's ``observation`` (Brax's auto-reset makes them equal everywhere else, so about
``num_envs`` rows per save), 0/1 columns (``discount``, ``truncation``) as ``uint8``. Bytes per transition with
float32: ``4 (obs + act + 1) + 2``; hopper (obs 11, act 3) 62 B, walker2d (obs 17, act 6) 98 B. Two options
trade exactness for size (neither changes training, only what a resumed run continues with):

- ``buffer_dtype="float16"``: observations and actions stored as float16 (``2 (obs + act) + 6`` B: hopper 34 B,
  walker2d 52 B a transition). Brax's observations reach tens (velocities) where float16 keeps 3 significant
  digits (relative error <= 2^-11), so a resumed run's old transitions are slightly perturbed copies; rewards
  stay float32.
- ``buffer_keep=N``: only the latest ``N`` transitions are saved; a resumed run starts with an N-row buffer
  (uniform sampling then over those until it refills), so the oldest data are forgotten early.

With either, a resumed run no longer matches an uninterrupted one bitwise. The rest of the state is the policy
(3 copies: params and two Adam moments) and the Q networks (4: params, target, two moments) in float32 (with
256x256 networks ~3 MiB for hopper and walker2d) plus the env states (MJX, 128 envs: hopper ~2.1 MiB, walker2d
~3.3 MiB). So a hopper state is ~11 MiB at 100k transitions and ~64 MiB at 1M (float16: ~8 / ~37 MiB); walker2d
~16 / ~100 MiB (float16: ~11 / ~56 MiB). Writing 1M transitions takes well under a second.

**Time box**: ``budget_s`` counts from the call's start (compiles included); the call stops after the first
evaluation past it, once that evaluation's state is saved.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from wsts_jax.errors import InputError
from wsts_jax.io import atomic_path, fsync_path, write_json_atomic

#: Brax ``sac.train`` keyword arguments this loop takes, with Brax's defaults (``None``: required /
#: ``num_timesteps`` for ``max_replay_size``).
HYPERPARAMETERS: dict[str, Any] = {
    "num_timesteps": None,
    "episode_length": 1000,
    "action_repeat": 1,
    "num_envs": 1,
    "num_eval_envs": 128,
    "learning_rate": 1e-4,
    "discounting": 0.9,
    "seed": 0,
    "batch_size": 256,
    "num_evals": 1,
    "normalize_observations": False,
    "reward_scaling": 1.0,
    "tau": 0.005,
    "min_replay_size": 0,
    "max_replay_size": None,
    "grad_updates_per_step": 1,
    "deterministic_eval": False,
}

#: Options of the saved state, not of training: they may change from one call of a run to the next.
STATE_OPTIONS: dict[str, Any] = {
    "buffer_keep": None,  # save only the latest N transitions (None: all)
    "buffer_dtype": "float32",  # or "float16": observations and actions in the saved buffer
    "save_env_state": True,  # save the training env states (exact resume) or reset them on resume
    "max_file_bytes": 16 * 2**20,  # the largest state file
}

#: Brax's SAC trains log-alpha with Adam at this rate whatever ``learning_rate`` is.
ALPHA_LEARNING_RATE = 3e-4

STATE_DIR = "state"
CHECKPOINTS = "checkpoints"
LATEST = "LATEST.json"
INDEX = "index.json"
STATE_FORMAT = 1
_MEMBER_OVERHEAD = 1024  # zip + npy headers of one array in an npz, generously
_FILE_OVERHEAD = 1024  # the zip's end records


# ---- hyperparameters ----------------------------------------------------------------------------------------
def resolve_kwargs(kwargs: dict) -> tuple[dict, dict]:
    """``kwargs`` -> (hyperparameters, state options), Brax's defaults filled in.

    Raises:
      InputError: an unknown name (all are named), a missing ``num_timesteps``, or values that make no run.
    """
    known = set(HYPERPARAMETERS) | set(STATE_OPTIONS)
    unknown = sorted(set(kwargs) - known)
    if unknown:
        raise InputError(f"SAC: unknown keyword argument(s) {unknown}; known: {sorted(known)}")
    hp = {k: kwargs.get(k, v) for k, v in HYPERPARAMETERS.items()}
    opts = {k: kwargs.get(k, v) for k, v in STATE_OPTIONS.items()}
    if hp["num_timesteps"] is None:
        raise InputError("SAC: num_timesteps is required")
    for name in ("num_timesteps", "episode_length", "action_repeat", "num_envs", "num_eval_envs", "seed",
                 "batch_size", "num_evals", "min_replay_size", "grad_updates_per_step"):
        hp[name] = int(hp[name])
    for name in ("learning_rate", "discounting", "reward_scaling", "tau"):
        hp[name] = float(hp[name])
    hp["normalize_observations"] = bool(hp["normalize_observations"])
    hp["deterministic_eval"] = bool(hp["deterministic_eval"])
    hp["max_replay_size"] = int(hp["num_timesteps"] if hp["max_replay_size"] is None else hp["max_replay_size"])
    problems = [f"{k} = {hp[k]} (must be >= 1)" for k in
                ("num_timesteps", "episode_length", "action_repeat", "num_envs", "num_eval_envs", "batch_size",
                 "num_evals", "grad_updates_per_step") if hp[k] < 1]
    if hp["min_replay_size"] >= hp["num_timesteps"]:
        problems.append(f"min_replay_size {hp['min_replay_size']} >= num_timesteps {hp['num_timesteps']} "
                        "(no training would happen)")
    if hp["max_replay_size"] < max(hp["num_envs"], hp["min_replay_size"]):
        problems.append(f"max_replay_size {hp['max_replay_size']} < max(num_envs, min_replay_size)")
    if opts["buffer_dtype"] not in ("float32", "float16"):
        problems.append(f"buffer_dtype {opts['buffer_dtype']!r} (known: 'float32', 'float16')")
    if opts["buffer_keep"] is not None:
        opts["buffer_keep"] = int(opts["buffer_keep"])
        if opts["buffer_keep"] < 1:
            problems.append(f"buffer_keep {opts['buffer_keep']} (must be >= 1 or None)")
    opts["save_env_state"] = bool(opts["save_env_state"])
    opts["max_file_bytes"] = int(opts["max_file_bytes"])
    if opts["max_file_bytes"] < 64 * 1024:
        problems.append(f"max_file_bytes {opts['max_file_bytes']} (must be >= 65536)")
    if problems:
        raise InputError("SAC: " + "; ".join(problems))
    return hp, opts


@dataclasses.dataclass(frozen=True)
class Schedule:
    """Env steps and epochs of a run (as Brax's ``sac.train`` lays them out)."""

    env_steps_per_step: int  # num_envs * action_repeat
    prefill_steps: int  # training-free steps that fill the buffer to min_replay_size
    epochs: int  # evaluations after the initial one
    steps_per_epoch: int

    @classmethod
    def of(cls, hp: dict) -> Schedule:
        per_step = hp["num_envs"] * hp["action_repeat"]
        prefill = -(-hp["min_replay_size"] // hp["num_envs"])
        epochs = max(hp["num_evals"] - 1, 1)
        steps = -(-(hp["num_timesteps"] - prefill * per_step) // (epochs * per_step))
        return cls(env_steps_per_step=per_step, prefill_steps=prefill, epochs=epochs, steps_per_epoch=max(steps, 0))

    def env_steps_after(self, epochs_done: int) -> int:
        return (self.prefill_steps + epochs_done * self.steps_per_epoch) * self.env_steps_per_step


# ---- the state store ----------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class StoredState:
    """A state on disk (see the module docstring): ``meta`` at once, the arrays on demand."""

    folder: str
    meta: dict
    index: dict

    @property
    def step(self) -> int:
        return int(self.meta["env_steps"])

    def arrays(self) -> dict[str, np.ndarray]:
        by_file: dict[str, list] = {}
        for name, rec in self.index.items():
            for file, member, start, stop in rec["pieces"]:
                by_file.setdefault(file, []).append((name, member, start, stop))
        out = {name: np.empty(rec["shape"], rec["dtype"]) for name, rec in self.index.items()}
        for file, pieces in by_file.items():
            with np.load(os.path.join(self.folder, file)) as npz:
                for name, member, start, stop in pieces:
                    if out[name].ndim == 0:
                        out[name][()] = npz[member]
                    else:
                        out[name][start:stop] = npz[member]
        return out


def _write_npz(path: str, members: dict[str, np.ndarray]) -> None:
    with open(path, "wb") as f:
        np.savez(f, **members)


def _pack(arrays: dict[str, np.ndarray], max_file_bytes: int) -> tuple[list[dict], dict]:
    """Split arrays into pieces (along axis 0) and pack them into files of at most ``max_file_bytes``."""
    room = max_file_bytes - _FILE_OVERHEAD - _MEMBER_OVERHEAD
    files: list[dict] = [{}]
    used = [0]
    index = {}
    for name in sorted(arrays):
        arr = np.asarray(arrays[name])
        arr = np.ascontiguousarray(arr) if arr.ndim else arr  # (ascontiguousarray makes a 0-d array 1-d)
        rows = arr.shape[0] if arr.ndim else 1
        row_bytes = arr.nbytes // max(rows, 1) if arr.ndim else arr.nbytes
        if row_bytes > room:
            raise InputError(f"state array {name!r}: one row is {row_bytes} bytes, over max_file_bytes")
        per_piece = rows if arr.ndim == 0 else max(1, room // max(row_bytes, 1))
        pieces = []
        for start in range(0, max(rows, 1), per_piece):
            stop = min(start + per_piece, rows)
            piece = arr if arr.ndim == 0 else arr[start:stop]
            need = piece.nbytes + _MEMBER_OVERHEAD
            if used[-1] + need > max_file_bytes - _FILE_OVERHEAD and files[-1]:
                files.append({})
                used.append(0)
            member = f"a{sum(len(f) for f in files)}"
            files[-1][member] = piece
            used[-1] += need
            pieces.append([f"part-{len(files) - 1:03d}.npz", member, start, stop])
        index[name] = {"dtype": arr.dtype.str, "shape": list(arr.shape), "pieces": pieces}
    return files, index


def write_state(state_dir: str, arrays: dict[str, np.ndarray], meta: dict,
                max_file_bytes: int = STATE_OPTIONS["max_file_bytes"]) -> str:
    """Write a state (``meta`` must hold ``env_steps``) and make it the one in force; returns its folder.

    Kill-safe: the files go to a new folder; ``LATEST.json`` is replaced only once they are on disk; the older
    folders (and leftovers of an earlier cut write) are deleted after that.
    """
    os.makedirs(state_dir, exist_ok=True)
    folder = tempfile.mkdtemp(prefix=f"{int(meta['env_steps']):012d}-", dir=state_dir)
    os.chmod(folder, 0o755)
    files, index = _pack(arrays, max_file_bytes)
    sizes = {}
    for i, members in enumerate(files):
        name = f"part-{i:03d}.npz"
        with atomic_path(os.path.join(folder, name), suffix=".npz") as tmp:
            _write_npz(tmp, members)
        sizes[name] = os.path.getsize(os.path.join(folder, name))
    write_json_atomic(os.path.join(folder, INDEX), {"format": STATE_FORMAT, "meta": meta, "arrays": index})
    sizes[INDEX] = os.path.getsize(os.path.join(folder, INDEX))
    fsync_path(folder)
    fsync_path(state_dir)
    write_json_atomic(os.path.join(state_dir, LATEST), {"format": STATE_FORMAT, "folder": os.path.basename(folder),
                                                        "step": int(meta["env_steps"]), "files": sizes})
    for entry in os.listdir(state_dir):  # everything but the state in force: older states, cut writes
        if entry in (LATEST, os.path.basename(folder)):
            continue
        path = os.path.join(state_dir, entry)
        if entry[:1].isdigit() and os.path.isdir(path):
            shutil.rmtree(path, ignore_errors=True)
        elif entry.startswith(".tmp-") and os.path.isfile(path):
            os.remove(path)
    return folder


def read_state(state_dir: str) -> StoredState | None:
    """The state in force under ``state_dir`` (``None`` if none was ever completed there).

    Raises:
      InputError: ``LATEST.json`` names files that are missing or of other sizes (the state was damaged after it
        was written: copied in part, edited).
    """
    latest = os.path.join(state_dir, LATEST)
    if not os.path.isfile(latest):
        return None
    with open(latest, encoding="utf-8") as f:
        pointer = json.load(f)
    folder = os.path.join(state_dir, pointer["folder"])
    problems = []
    for name, size in pointer["files"].items():
        path = os.path.join(folder, name)
        if not os.path.isfile(path):
            problems.append(f"{name} missing")
        elif os.path.getsize(path) != size:
            problems.append(f"{name} is {os.path.getsize(path)} bytes, {size} were written")
    if problems:
        raise InputError(f"{state_dir}: the state in force ({LATEST} -> {pointer['folder']}) is damaged: "
                         f"{'; '.join(problems)}. Restore it, or delete {state_dir} to train from scratch")
    with open(os.path.join(folder, INDEX), encoding="utf-8") as f:
        index = json.load(f)
    return StoredState(folder=folder, meta=index["meta"], index=index["arrays"])


def saved_step(run_dir: str) -> int | None:
    """The env step of ``run_dir``'s saved SAC state, ``None`` if it has none."""
    state = read_state(os.path.join(run_dir, STATE_DIR))
    return None if state is None else state.step


def check_resume(run_dir: str, kwargs: dict) -> int | None:
    """The env step :func:`train` on ``run_dir`` with ``kwargs`` would resume from (``None``: a fresh run).

    Raises:
      InputError: bad ``kwargs``, or a saved state of other hyperparameters (each difference named).
    """
    hp, _ = resolve_kwargs(kwargs)
    state_dir = os.path.join(run_dir, STATE_DIR)
    saved = read_state(state_dir)
    if saved is None:
        return None
    _check_hyperparameters(saved, hp, state_dir)
    return saved.step


def _check_hyperparameters(saved: StoredState, hp: dict, state_dir: str) -> None:
    old = saved.meta["hyperparameters"]
    differ = [f"{k}: saved {old.get(k)!r}, now {v!r}" for k, v in hp.items() if old.get(k) != v]
    if differ:
        raise InputError(f"{state_dir}: the saved run has other hyperparameters ({'; '.join(differ)}); "
                         "resume with the same ones, or use a new run_dir")


def state_files(run_dir: str) -> list[str]:
    """Paths of the files of the state in force (each at most ``max_file_bytes``), ``LATEST.json`` first."""
    state_dir = os.path.join(run_dir, STATE_DIR)
    state = read_state(state_dir)
    if state is None:
        return []
    return [os.path.join(state_dir, LATEST)] + sorted(
        os.path.join(state.folder, f) for f in os.listdir(state.folder) if not f.startswith(".tmp-"))


# ---- pytrees <-> named arrays -------------------------------------------------------------------------------
def _key_name(key) -> str:
    for attr in ("name", "key", "idx"):
        if hasattr(key, attr):
            return str(getattr(key, attr))
    return str(key)


def _is_prng_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _key_impl(leaf):
    """The PRNG implementation of a typed key array, or of a ``ShapeDtypeStruct`` of one (None: JAX's default)."""
    if isinstance(leaf, jax.Array):
        return jax.random.key_impl(leaf)
    return getattr(leaf.dtype, "_impl", None)  # the key dtype's implementation (no public accessor)


def tree_to_arrays(tree, prefix: str) -> dict[str, np.ndarray]:
    """``{prefix/path: numpy leaf}`` (typed PRNG keys as their key data)."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = prefix + "/".join(_key_name(k) for k in path)
        out[name] = np.asarray(jax.device_get(jax.random.key_data(leaf) if _is_prng_key(leaf) else leaf))
    return out


def tree_from_arrays(template, arrays: dict[str, np.ndarray], prefix: str, what: str):
    """``template``'s structure with the leaves of :func:`tree_to_arrays` (shapes and dtypes checked).

    Raises:
      InputError: a leaf missing or of another shape or dtype (``what`` names the state in the message).
    """
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    leaves, problems = [], []
    for path, leaf in paths:
        name = prefix + "/".join(_key_name(k) for k in path)
        typed = _is_prng_key(leaf)
        want = jax.eval_shape(jax.random.key_data, leaf) if typed else leaf
        want_shape, want_dtype = tuple(np.shape(want)), np.dtype(want.dtype)
        got = arrays.get(name)
        if got is None:
            problems.append(f"{name} missing")
            continue
        if tuple(got.shape) != want_shape or got.dtype != want_dtype:
            problems.append(f"{name}: saved {got.dtype}{list(got.shape)}, expected {want_dtype}{list(want_shape)}")
            continue
        leaves.append(jax.random.wrap_key_data(got, impl=_key_impl(leaf)) if typed else jnp.asarray(got))
    if problems:
        raise InputError(f"{what} does not fit this run: {'; '.join(problems[:5])}"
                         + (f" (and {len(problems) - 5} more)" if len(problems) > 5 else ""))
    return jax.tree_util.tree_unflatten(treedef, leaves)


# ---- the replay buffer's rows, compactly --------------------------------------------------------------------
def buffer_columns(dummy_transition) -> dict[str, tuple[int, int]]:
    """Column range of each field in the buffer's flat rows (``ravel_pytree``'s order), by path name."""
    out, start = {}, 0
    for path, leaf in jax.tree_util.tree_flatten_with_path(dummy_transition)[0]:
        size = int(np.prod(np.shape(leaf)))
        out["/".join(_key_name(k) for k in path)] = (start, start + size)
        start += size
    return out


def compact_rows(rows: np.ndarray, columns: dict[str, tuple[int, int]], stride: int,
                 dtype: str = "float32") -> dict[str, np.ndarray]:
    """The buffer's flat float32 rows ``[m, width]`` (oldest first) as compact named arrays.

    ``observation`` and ``action`` in ``dtype``; a column block of only 0s and 1s as ``uint8``; others float32.
    ``next_observation`` only at the rows (``next_observation/rows``) where it differs from row ``r + stride``'s
    observation (``stride`` = the rows one insert adds: the same env one step on). :func:`expand_rows` inverts it,
    exactly for float32.
    """
    rows = np.asarray(rows, np.float32)
    m = rows.shape[0]
    out = {}
    for name, (a, b) in columns.items():
        block = rows[:, a:b]
        if name == "next_observation":
            continue
        if name in ("observation", "action"):
            out[name] = block.astype(dtype)
        elif np.all((block == 0) | (block == 1)):
            out[name] = block.astype(np.uint8)
        else:
            out[name] = block
    obs = rows[:, slice(*columns["observation"])]
    nxt = rows[:, slice(*columns["next_observation"])]
    stride = min(stride, m)
    same = np.zeros(m, bool)
    same[: m - stride] = np.all(nxt[: m - stride] == obs[stride:], axis=1)
    exceptions = np.flatnonzero(~same).astype(np.int32)
    out["next_observation/rows"] = exceptions
    out["next_observation/values"] = nxt[exceptions].astype(dtype)
    return out


def expand_rows(arrays: dict[str, np.ndarray], columns: dict[str, tuple[int, int]], stride: int) -> np.ndarray:
    """Inverse of :func:`compact_rows`: float32 rows ``[m, width]``."""
    m = arrays["observation"].shape[0]
    width = max(b for _, b in columns.values())
    rows = np.zeros((m, width), np.float32)
    for name, (a, b) in columns.items():
        if name != "next_observation":
            rows[:, a:b] = arrays[name].reshape(m, b - a).astype(np.float32)
    obs = rows[:, slice(*columns["observation"])]
    nxt = np.zeros_like(obs)
    stride = min(stride, m)
    nxt[: m - stride] = obs[stride:]
    nxt[arrays["next_observation/rows"]] = arrays["next_observation/values"].astype(np.float32)
    rows[:, slice(*columns["next_observation"])] = nxt
    return rows


# ---- the loop -----------------------------------------------------------------------------------------------
@flax.struct.dataclass
class TrainState:
    """Everything the learner updates (one device)."""

    policy_params: Any
    policy_optimizer_state: Any
    q_params: Any
    q_optimizer_state: Any
    target_q_params: Any
    log_alpha: jax.Array
    alpha_optimizer_state: Any
    normalizer_params: Any
    gradient_steps: jax.Array  # [] int32


@dataclasses.dataclass(frozen=True, eq=False)
class SacOutcome:
    """What :func:`train` returns.

    Attributes:
      params: ``(normalizer, policy params)`` at the end, as Brax's ``make_policy`` takes them (numpy).
      train_state: the final :class:`TrainState` (numpy leaves).
      env_steps: env steps done (prefill included, as Brax counts).
      epochs_done: epochs done of ``schedule.epochs``.
      schedule: the run's :class:`Schedule`.
      stopped_by_budget: ``budget_s`` ended this call before the run's last epoch.
      stopped_by_return: an evaluation reached ``stop_return``, ending this call before the run's last epoch.
      resumed_from: the env step this call resumed from (``None``: a fresh run).
      metrics: the last evaluation's metrics (empty if this call evaluated nothing).
    """

    params: tuple
    train_state: TrainState
    env_steps: int
    epochs_done: int
    schedule: Schedule
    stopped_by_budget: bool
    resumed_from: int | None
    metrics: dict
    stopped_by_return: bool = False


class _Sac:
    """The compiled pieces of one run: networks, losses, buffer, env, and the jitted prefill and epoch."""

    def __init__(self, environment, hp: dict, network_factory: Callable):
        from brax.envs.wrappers import training as brax_wrappers
        from brax.training import gradients, replay_buffers
        from brax.training.acme import running_statistics
        from brax.training.agents.sac import losses as sac_losses
        from brax.training.agents.sac import networks as sac_networks
        from brax.training.types import Transition

        self.hp = hp
        self.schedule = Schedule.of(hp)
        self.env = brax_wrappers.wrap(environment, episode_length=hp["episode_length"],
                                      action_repeat=hp["action_repeat"])
        self.eval_env = brax_wrappers.wrap(environment, episode_length=hp["episode_length"],
                                           action_repeat=hp["action_repeat"])
        self.obs_size = int(self.env.observation_size)
        self.act_size = int(self.env.action_size)
        normalize = running_statistics.normalize if hp["normalize_observations"] else (lambda x, y: x)
        self.networks = network_factory(observation_size=self.obs_size, action_size=self.act_size,
                                        preprocess_observations_fn=normalize)
        self.network_factory = network_factory
        self.make_policy = sac_networks.make_inference_fn(self.networks)
        self.policy_optimizer = optax.adam(learning_rate=hp["learning_rate"])
        self.q_optimizer = optax.adam(learning_rate=hp["learning_rate"])
        self.alpha_optimizer = optax.adam(learning_rate=ALPHA_LEARNING_RATE)
        zeros_obs = jnp.zeros((self.obs_size,), jnp.float32)
        scalar = jnp.zeros((), jnp.float32)
        self.dummy = Transition(observation=zeros_obs, action=jnp.zeros((self.act_size,), jnp.float32),
                                reward=scalar, discount=scalar, next_observation=zeros_obs,
                                extras={"policy_extras": {}, "state_extras": {"truncation": scalar}})
        self.columns = buffer_columns(self.dummy)
        self.buffer = replay_buffers.UniformSamplingQueue(
            max_replay_size=hp["max_replay_size"], dummy_data_sample=self.dummy,
            sample_batch_size=hp["batch_size"] * hp["grad_updates_per_step"])
        alpha_loss, critic_loss, actor_loss = sac_losses.make_losses(
            sac_network=self.networks, reward_scaling=hp["reward_scaling"], discounting=hp["discounting"],
            action_size=self.act_size)
        self.alpha_update = gradients.gradient_update_fn(alpha_loss, self.alpha_optimizer, pmap_axis_name=None)
        self.critic_update = gradients.gradient_update_fn(critic_loss, self.q_optimizer, pmap_axis_name=None)
        self.actor_update = gradients.gradient_update_fn(actor_loss, self.policy_optimizer, pmap_axis_name=None)
        self._running_statistics = running_statistics
        self.reset = jax.jit(self.env.reset)
        self.prefill = jax.jit(self._prefill, donate_argnums=(0, 1, 2))
        self.epoch = jax.jit(self._epoch, donate_argnums=(0, 1, 2))

    # -- state ---------------------------------------------------------------------------------------------
    def init_state(self, key: jax.Array) -> TrainState:
        from brax.training.acme import specs

        key_policy, key_q = jax.random.split(key)
        policy_params = self.networks.policy_network.init(key_policy)
        q_params = self.networks.q_network.init(key_q)
        log_alpha = jnp.asarray(0.0, jnp.float32)
        state = TrainState(
            policy_params=policy_params, policy_optimizer_state=self.policy_optimizer.init(policy_params),
            q_params=q_params, q_optimizer_state=self.q_optimizer.init(q_params),
            target_q_params=jax.tree_util.tree_map(jnp.copy, q_params),  # own buffers: the epoch donates them
            log_alpha=log_alpha, alpha_optimizer_state=self.alpha_optimizer.init(log_alpha),
            normalizer_params=self._running_statistics.init_state(
                specs.Array((self.obs_size,), jnp.dtype("float32"))),
            gradient_steps=jnp.zeros((), jnp.int32))
        return jax.tree_util.tree_map(jnp.asarray, state)  # Brax's std_eps is a Python float

    # -- one step ------------------------------------------------------------------------------------------
    def _collect(self, ts: TrainState, env_state, buffer_state, key):
        from brax.training import acting

        policy = self.make_policy((ts.normalizer_params, ts.policy_params))
        env_state, transitions = acting.actor_step(self.env, env_state, policy, key, extra_fields=("truncation",))
        normalizer = self._running_statistics.update(ts.normalizer_params, transitions.observation)
        buffer_state = self.buffer.insert(buffer_state, transitions)
        return ts.replace(normalizer_params=normalizer), env_state, buffer_state

    def _update(self, carry, transitions):
        ts, key = carry
        key, key_alpha, key_critic, key_actor = jax.random.split(key, 4)
        alpha_loss, log_alpha, alpha_opt = self.alpha_update(
            ts.log_alpha, ts.policy_params, ts.normalizer_params, transitions, key_alpha,
            optimizer_state=ts.alpha_optimizer_state)
        alpha = jnp.exp(ts.log_alpha)  # this update's critic and actor use the temperature before it
        critic_loss, q_params, q_opt = self.critic_update(
            ts.q_params, ts.policy_params, ts.normalizer_params, ts.target_q_params, alpha, transitions, key_critic,
            optimizer_state=ts.q_optimizer_state)
        actor_loss, policy_params, policy_opt = self.actor_update(
            ts.policy_params, ts.normalizer_params, ts.q_params, alpha, transitions, key_actor,
            optimizer_state=ts.policy_optimizer_state)
        tau = self.hp["tau"]
        target = jax.tree_util.tree_map(lambda t, q: t * (1 - tau) + q * tau, ts.target_q_params, q_params)
        ts = ts.replace(policy_params=policy_params, policy_optimizer_state=policy_opt, q_params=q_params,
                        q_optimizer_state=q_opt, target_q_params=target, log_alpha=log_alpha,
                        alpha_optimizer_state=alpha_opt, gradient_steps=ts.gradient_steps + 1)
        metrics = {"critic_loss": critic_loss, "actor_loss": actor_loss, "alpha_loss": alpha_loss,
                   "alpha": jnp.exp(log_alpha)}
        return (ts, key), metrics

    def _training_step(self, carry, _):
        ts, env_state, buffer_state, key = carry
        key, key_collect, key_update = jax.random.split(key, 3)
        ts, env_state, buffer_state = self._collect(ts, env_state, buffer_state, key_collect)
        buffer_state, batch = self.buffer.sample(buffer_state)
        updates = self.hp["grad_updates_per_step"]
        batch = jax.tree_util.tree_map(lambda x: x.reshape((updates, -1) + x.shape[1:]), batch)
        (ts, _), metrics = jax.lax.scan(self._update, (ts, key_update), batch)
        metrics = jax.tree_util.tree_map(jnp.mean, metrics)
        metrics["buffer_current_size"] = self.buffer.size(buffer_state).astype(jnp.float32)
        return (ts, env_state, buffer_state, key), metrics

    def _prefill(self, ts, env_state, buffer_state, key):
        def step(carry, _):
            ts, env_state, buffer_state, key = carry
            key, key_collect = jax.random.split(key)
            ts, env_state, buffer_state = self._collect(ts, env_state, buffer_state, key_collect)
            return (ts, env_state, buffer_state, key), None

        (ts, env_state, buffer_state, _), _ = jax.lax.scan(
            step, (ts, env_state, buffer_state, key), None, length=self.schedule.prefill_steps)
        return ts, env_state, buffer_state

    def _epoch(self, ts, env_state, buffer_state, key):
        (ts, env_state, buffer_state, _), metrics = jax.lax.scan(
            self._training_step, (ts, env_state, buffer_state, key), None, length=self.schedule.steps_per_epoch)
        return ts, env_state, buffer_state, jax.tree_util.tree_map(jnp.mean, metrics)

    # -- the buffer on disk --------------------------------------------------------------------------------
    def buffer_arrays(self, buffer_state, keep: int | None, dtype: str) -> tuple[dict, dict]:
        data = np.asarray(jax.device_get(buffer_state.data))
        lo, hi = int(buffer_state.sample_position), int(buffer_state.insert_position)
        rows = data[lo:hi]
        if keep is not None:
            rows = rows[-keep:]
        arrays = {f"buffer/{k}": v for k, v in
                  compact_rows(rows, self.columns, self.hp["num_envs"], dtype).items()}
        arrays["buffer/key"] = np.asarray(jax.device_get(buffer_state.key))
        return arrays, {"filled": hi - lo, "saved": int(rows.shape[0]), "dtype": dtype}

    def restore_buffer(self, arrays: dict, key_template):
        compact = {k.removeprefix("buffer/"): v for k, v in arrays.items() if k.startswith("buffer/")}
        rows = expand_rows(compact, self.columns, self.hp["num_envs"])
        width = max(b for _, b in self.columns.values())
        if rows.shape[1] != width or rows.shape[0] > self.hp["max_replay_size"]:
            raise InputError(f"saved buffer of {list(rows.shape)} rows does not fit this run's buffer "
                             f"[{self.hp['max_replay_size']}, {width}]")
        state = self.buffer.init(key_template)
        data = np.zeros(state.data.shape, np.float32)
        data[: rows.shape[0]] = rows
        return state.replace(data=jnp.asarray(data), insert_position=jnp.asarray(rows.shape[0], jnp.int32),
                             sample_position=jnp.zeros((), jnp.int32), key=jnp.asarray(compact["key"]))

    def checkpoint(self, ckpt_dir: str, step: int, params) -> None:
        from brax.training.agents.sac import checkpoint as sac_checkpoint

        config = sac_checkpoint.network_config(observation_size=self.obs_size, action_size=self.act_size,
                                               normalize_observations=self.hp["normalize_observations"],
                                               network_factory=self.network_factory)
        sac_checkpoint.save(ckpt_dir, step, params, config)


def _evaluator_key(evaluator):
    """The key Brax's Evaluator splits for its next evaluation (kept so that a resumed run evaluates alike)."""
    key = getattr(evaluator, "_key", None)
    return None if key is None else np.asarray(jax.device_get(key))


def _floats(metrics: dict) -> dict:
    return {k: float(np.asarray(v)) for k, v in metrics.items() if np.ndim(v) == 0}


def train(environment, *, network_factory: Callable | None = None, run_dir: str | None = None,
          progress_fn: Callable[[int, dict], None] | None = None,
          params_fn: Callable[[int, tuple], None] | None = None, budget_s: float | None = None,
          stop_return: float | None = None, log: Callable[[str], None] = print, **kwargs) -> SacOutcome:
    """Train SAC on a Brax ``Env``, resumable through ``run_dir`` (see the module docstring).

    Args:
      environment: the plain Brax env (wrapped here by Brax's training wrappers).
      network_factory: ``make_sac_networks`` with the network's keyword arguments bound (its default).
      run_dir: where the checkpoints and the state go; when it holds a state, training goes on from it. ``None``:
        nothing is written.
      progress_fn: ``(env step, metrics)`` at each evaluation (Brax's metric names, plus ``wall_s``: seconds of
        this run over all its calls), before the state of that step is saved.
      params_fn: ``(env step, (normalizer, policy params))`` at each evaluation after training.
      budget_s: this call stops after the first evaluation (and its state) after ``budget_s`` seconds of it.
      stop_return: this call stops after the first evaluation (and its state) whose mean episode return is at
        least this (a run that has reached its target spends no more device time; a later call may go on).
      log: one line on resuming and on stopping.
      **kwargs: :data:`HYPERPARAMETERS` (Brax's ``sac.train`` names) and :data:`STATE_OPTIONS`.

    Raises:
      InputError: bad keyword arguments, or a saved state of other hyperparameters or shapes.
    """
    from brax.training import acting
    from brax.training.agents.sac import networks as sac_networks

    hp, opts = resolve_kwargs(kwargs)
    network_factory = network_factory or sac_networks.make_sac_networks
    progress_fn = progress_fn or (lambda *_: None)
    state_dir = None if run_dir is None else os.path.join(run_dir, STATE_DIR)
    saved = None if state_dir is None else read_state(state_dir)
    if saved is not None:
        _check_hyperparameters(saved, hp, state_dir)
    start = time.perf_counter()
    sac = _Sac(environment, hp, network_factory)
    schedule = sac.schedule
    key_init, key_loop, key_env, key_buffer, key_eval = jax.random.split(jax.random.PRNGKey(hp["seed"]), 5)
    ts = sac.init_state(key_init)
    env_keys = lambda epochs: jax.random.split(jax.random.fold_in(key_env, epochs), hp["num_envs"])  # noqa: E731
    if saved is None:
        env_state = sac.reset(env_keys(0))
        buffer_state = sac.buffer.init(key_buffer)
        epochs_done, wall_before, train_s = 0, 0.0, 0.0
        resumed_from = None
    else:
        arrays = saved.arrays()
        what = f"the state in {saved.folder}"
        ts = tree_from_arrays(ts, arrays, "train/", what)
        buffer_state = sac.restore_buffer(arrays, key_buffer)
        key_loop = jnp.asarray(arrays["key/loop"])
        if "key/eval" in arrays:
            key_eval = jnp.asarray(arrays["key/eval"])
        epochs_done, wall_before = int(saved.meta["epochs_done"]), float(saved.meta["wall_s"])
        train_s = float(saved.meta.get("training_s", 0.0))
        resumed_from = saved.step
        env_state, how = None, "reset afresh (not saved)"
        if saved.meta.get("env_state_saved"):
            template = jax.eval_shape(sac.reset, env_keys(epochs_done))
            try:
                env_state = tree_from_arrays(template, arrays, "env/", what)
                how = "restored"
            except InputError as err:
                how = f"reset afresh ({err})"
        if env_state is None:
            env_state = sac.reset(env_keys(epochs_done))
        buf = saved.meta["buffer"]
        log(f"SAC: resuming from env step {saved.step} (epoch {epochs_done}/{schedule.epochs}; buffer "
            f"{buf['saved']} of {buf['filled']} transitions, {buf['dtype']}; env states {how})")
    metrics: dict = {}
    if epochs_done >= schedule.epochs:
        log(f"SAC: the run is complete ({epochs_done} epochs, env step {saved.step}); nothing to do")
        params = jax.device_get((ts.normalizer_params, ts.policy_params))
        return SacOutcome(params=params, train_state=jax.device_get(ts), env_steps=saved.step,
                          epochs_done=epochs_done, schedule=schedule, stopped_by_budget=False,
                          resumed_from=resumed_from, metrics={}, stopped_by_return=False)

    eval_policy = functools.partial(sac.make_policy, deterministic=hp["deterministic_eval"])
    evaluator = acting.Evaluator(sac.eval_env, eval_policy, num_eval_envs=hp["num_eval_envs"],
                                 episode_length=hp["episode_length"], action_repeat=hp["action_repeat"], key=key_eval)
    wall = lambda: wall_before + time.perf_counter() - start  # noqa: E731

    if saved is None:
        if hp["num_evals"] > 1:
            metrics = _floats(evaluator.run_evaluation((ts.normalizer_params, ts.policy_params), {}))
            progress_fn(0, {**metrics, "wall_s": wall()})
        t0 = time.perf_counter()
        key_prefill, key_loop = jax.random.split(key_loop)
        ts, env_state, buffer_state = sac.prefill(ts, env_state, buffer_state, key_prefill)
        jax.block_until_ready(ts)
        train_s += time.perf_counter() - t0

    stopped = reached = False
    for epoch in range(epochs_done, schedule.epochs):
        t0 = time.perf_counter()
        key_epoch, key_loop = jax.random.split(key_loop)
        ts, env_state, buffer_state, train_metrics = sac.epoch(ts, env_state, buffer_state, key_epoch)
        train_metrics = _floats(jax.device_get(train_metrics))
        epoch_s = time.perf_counter() - t0
        train_s += epoch_s
        epochs_done = epoch + 1
        step = schedule.env_steps_after(epochs_done)
        params = jax.device_get((ts.normalizer_params, ts.policy_params))
        if run_dir is not None:
            sac.checkpoint(os.path.join(run_dir, CHECKPOINTS), step, params)
        if params_fn is not None:
            params_fn(step, params)
        train_metrics = {f"training/{k}": v for k, v in train_metrics.items()}
        train_metrics["training/sps"] = schedule.steps_per_epoch * schedule.env_steps_per_step / max(epoch_s, 1e-9)
        train_metrics["training/walltime"] = train_s
        metrics = _floats(evaluator.run_evaluation(params, train_metrics))
        progress_fn(step, {**metrics, "wall_s": wall()})
        if state_dir is not None:
            arrays = tree_to_arrays(ts, "train/")
            buffer_arrays, buffer_meta = sac.buffer_arrays(buffer_state, opts["buffer_keep"], opts["buffer_dtype"])
            arrays.update(buffer_arrays)
            arrays["key/loop"] = np.asarray(jax.device_get(key_loop))
            eval_key = _evaluator_key(evaluator)
            if eval_key is not None:
                arrays["key/eval"] = eval_key
            if opts["save_env_state"]:
                arrays.update(tree_to_arrays(env_state, "env/"))
            meta = {"env_steps": step, "epochs_done": epochs_done, "epochs": schedule.epochs, "wall_s": wall(),
                    "training_s": train_s, "hyperparameters": hp, "buffer": buffer_meta,
                    "env_state_saved": opts["save_env_state"], "jax": jax.__version__}
            write_state(state_dir, arrays, meta, opts["max_file_bytes"])
        eval_return = metrics.get("eval/episode_reward", float("nan"))
        if stop_return is not None and eval_return >= stop_return and epochs_done < schedule.epochs:
            reached = True
            log(f"SAC: eval return {eval_return:.1f} >= {stop_return:.1f} at env step {step}: stopping"
                + ("; state saved" if state_dir is not None else ""))
            break
        if budget_s is not None and time.perf_counter() - start > budget_s and epochs_done < schedule.epochs:
            stopped = True
            log(f"SAC: time budget of {budget_s:.0f} s reached at env step {step}"
                + ("; state saved, call again to go on" if state_dir is not None else ""))
            break
    return SacOutcome(params=jax.device_get((ts.normalizer_params, ts.policy_params)),
                      train_state=jax.device_get(ts), env_steps=schedule.env_steps_after(epochs_done),
                      epochs_done=epochs_done, schedule=schedule, stopped_by_budget=stopped,
                      resumed_from=resumed_from, metrics=metrics, stopped_by_return=reached)


def reduce_state(run_dir: str, out_state_dir: str, *, buffer_keep: int | None = None,
                 buffer_dtype: str = "float16", save_env_state: bool = False,
                 max_file_bytes: int = STATE_OPTIONS["max_file_bytes"]) -> StoredState:
    """Write a smaller copy of ``run_dir``'s state in force to ``out_state_dir`` (a ``state/`` folder).

    What a device call sends on to a later one when the full state is too big to travel: only the latest
    ``buffer_keep`` transitions, observations and actions in ``buffer_dtype``, the env states dropped unless
    ``save_env_state`` (the envs are then reset on resume). The same trade-offs as the state options of
    :func:`train` (see the module docstring); the train state (networks, optimisers, temperature, normaliser,
    keys) is copied exactly.

    Raises:
      InputError: ``run_dir`` holds no state, or a bad option.
    """
    resolve_kwargs({"num_timesteps": 1, "buffer_keep": buffer_keep, "buffer_dtype": buffer_dtype,
                    "max_file_bytes": max_file_bytes})
    saved = read_state(os.path.join(run_dir, STATE_DIR))
    if saved is None:
        raise InputError(f"{run_dir}: no saved SAC state under {STATE_DIR}/ to reduce")
    arrays = saved.arrays()
    m = arrays["buffer/observation"].shape[0]
    first = 0 if buffer_keep is None else max(m - int(buffer_keep), 0)
    out = {}
    for name, arr in arrays.items():
        if name.startswith("env/") and not save_env_state:
            continue
        if name in ("buffer/next_observation/rows", "buffer/next_observation/values"):
            continue
        if name.startswith("buffer/") and name != "buffer/key":
            arr = arr[first:]
            if name in ("buffer/observation", "buffer/action"):
                arr = arr.astype(buffer_dtype)
        out[name] = arr
    rows = arrays["buffer/next_observation/rows"]
    tail = rows >= first  # the exceptions of the kept rows, renumbered from the first kept one
    out["buffer/next_observation/rows"] = (rows[tail] - first).astype(np.int32)
    out["buffer/next_observation/values"] = arrays["buffer/next_observation/values"][tail].astype(buffer_dtype)
    meta = dict(saved.meta)
    meta["buffer"] = {**meta["buffer"], "saved": int(m - first), "dtype": buffer_dtype}
    meta["env_state_saved"] = bool(save_env_state and saved.meta.get("env_state_saved"))
    write_state(out_state_dir, out, meta, max_file_bytes)
    return read_state(out_state_dir)

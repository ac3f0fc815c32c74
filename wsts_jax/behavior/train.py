"""Behaviour-policy training, time-boxed, keeping a snapshot at every evaluation: Brax's PPO, or SAC through
:mod:`wsts_jax.behavior.sac` (a loop of Brax's parts that resumes across processes).

This is the one impure module of ``behavior`` besides ``sac``: it drives the training loops and writes files.
The environment is ``make_env(env_name, physics).brax_env`` (the plain Brax env, wrapped by Brax's own training
wrappers with 1000-step episodes).

Snapshots: PPO hands the parameters to ``policy_params_fn`` after every epoch and the evaluation metrics to
``progress_fn`` right after; SAC hands them to ``params_fn`` at each evaluation after training and, with a
``run_dir``, writes Brax's SAC checkpoint there (``<run_dir>/checkpoints/<step as 12 digits>/``), from which
the snapshots of every call of the run are read back. Each :class:`Snapshot` keeps the normalizer + policy
parameters (as ``policies.brax_params_to_tree`` lays them out) and the evaluation return (``num_eval_envs``
stochastic episodes unless ``deterministic_eval``).

Time box: when ``budget_s`` of wall time has passed at an evaluation, training stops there (PPO: an exception
raised from ``progress_fn`` and caught here; SAC: after that evaluation's state is saved); the snapshots so far
are the result.

Resume (SAC with ``run_dir``): a call on a ``run_dir`` that holds a saved state (``<run_dir>/state/``) goes on
from it, and the result holds the snapshots of all calls. A call on a ``run_dir`` of an earlier call (its
``run.json``) must have that call's settings (``InputError`` otherwise, before anything is written); the lines of
``progress.jsonl`` and the checkpoints after the saved state (all of them when no state was saved: the run starts
over, from the same seed) are dropped, as the call redoes those evaluations.

Level choice (D4RL's recipe): ``expert`` = the snapshot with the highest evaluation return; ``medium`` = the
earlier snapshot whose return is closest to ``R_random + (R_expert - R_random) / 3``; ``medium-replay`` uses
every snapshot from the first up to the medium one, in order.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from wsts_jax.behavior import policies as pol
from wsts_jax.behavior import sac as sac_loop
from wsts_jax.behavior.brax_compat import brax_jax_compat
from wsts_jax.envs import make_env
from wsts_jax.errors import InputError
from wsts_jax.io import write_json_atomic, write_text_atomic

#: Files of a ``run_dir`` (see :func:`train_behavior_policy`).
RUN_JSON = "run.json"
PROGRESS_JSONL = "progress.jsonl"
CHECKPOINTS = "checkpoints"

#: PPO settings in the style of Brax's published locomotion configs (1000-step episodes, observation
#: normalisation, 2048 parallel envs), used unless overridden; ``num_timesteps`` is an upper bound, the time
#: box usually ends training first.
PPO_DEFAULTS: dict[str, dict[str, Any]] = {
    "halfcheetah": dict(num_timesteps=50_000_000, reward_scaling=1.0, unroll_length=20, num_minibatches=32,
                        num_updates_per_batch=8, discounting=0.95, learning_rate=3e-4, entropy_cost=1e-3,
                        num_envs=2048, batch_size=512),
    "hopper": dict(num_timesteps=50_000_000, reward_scaling=10.0, unroll_length=5, num_minibatches=32,
                   num_updates_per_batch=4, discounting=0.97, learning_rate=3e-4, entropy_cost=1e-2,
                   num_envs=2048, batch_size=1024),
    "walker2d": dict(num_timesteps=50_000_000, reward_scaling=5.0, unroll_length=10, num_minibatches=32,
                     num_updates_per_batch=8, discounting=0.97, learning_rate=6e-4, entropy_cost=1e-2,
                     num_envs=2048, batch_size=1024),
}

#: SAC settings in the style of Brax's published configs for hopper / walker2d.
SAC_DEFAULTS: dict[str, Any] = dict(num_timesteps=5_000_000, reward_scaling=30.0, discounting=0.997,
                                    learning_rate=6e-4, num_envs=128, batch_size=512, grad_updates_per_step=64,
                                    max_replay_size=1_048_576, min_replay_size=8192)

#: Policy-network settings recorded in ``PolicyConfig.network`` (Brax's defaults, written out).
PPO_NETWORK: dict[str, Any] = dict(policy_hidden_layer_sizes=[32, 32, 32, 32],
                                   value_hidden_layer_sizes=[256, 256, 256, 256, 256], activation="swish")
SAC_NETWORK: dict[str, Any] = dict(hidden_layer_sizes=[256, 256], activation="relu")


@dataclasses.dataclass(frozen=True, eq=False)
class Snapshot:
    """Policy parameters at one evaluation of a training run.

    Attributes:
      step: environment steps of training so far.
      wall_s: seconds since training started.
      eval_return: Brax's evaluation mean return (``nan`` if the evaluation did not run).
      eval_return_std: its standard deviation over the evaluation episodes.
      tree: ``{"normalizer": ..., "policy": ...}`` numpy parameters.
    """

    step: int
    wall_s: float
    eval_return: float
    eval_return_std: float
    tree: dict


@dataclasses.dataclass(frozen=True, eq=False)
class TrainResult:
    """A training run: the network config, the snapshots in order, and timings."""

    env_name: str
    physics: str
    algo: str
    config: pol.PolicyConfig
    snapshots: list[Snapshot]
    train_kwargs: dict
    wall_s: float
    stopped_by_budget: bool

    @property
    def returns(self) -> np.ndarray:
        """``[n_snapshots]`` evaluation returns."""
        return np.array([s.eval_return for s in self.snapshots], np.float64)

    def summary(self) -> dict:
        return {"env": self.env_name, "physics": self.physics, "algo": self.algo, "wall_s": self.wall_s,
                "stopped_by_budget": self.stopped_by_budget, "train_kwargs": self.train_kwargs,
                "snapshots": [{"step": s.step, "wall_s": s.wall_s, "eval_return": s.eval_return,
                               "eval_return_std": s.eval_return_std} for s in self.snapshots]}


def snapshots_of(trees: dict[int, dict], records: dict[int, dict]) -> list[Snapshot]:
    """One :class:`Snapshot` per step of ``trees`` (step -> parameter tree), in step order, with what ``records``
    (step -> a progress record: ``wall_s`` and Brax's ``eval/episode_reward``, ``eval/episode_reward_std``) holds
    for that step (``nan`` where it holds nothing)."""
    return [Snapshot(step=s, wall_s=_metric(records.get(s, {}), "wall_s"),
                     eval_return=_metric(records.get(s, {}), "eval/episode_reward"),
                     eval_return_std=_metric(records.get(s, {}), "eval/episode_reward_std"), tree=trees[s])
            for s in sorted(trees)]


class _BudgetReached(Exception):
    """Raised from Brax's progress callback to end a time-boxed run."""


def _metric(metrics: dict, key: str) -> float:
    value = metrics.get(key)
    return float(np.asarray(value)) if value is not None else float("nan")


def train_behavior_policy(env_name: str, physics: str | None = "gym", algo: str = "ppo",
                          train_kwargs: dict | None = None, out_dir: str | None = None,
                          budget_s: float | None = None, num_evals: int = 40, seed: int = 0,
                          network: dict | None = None, env=None, log=print,
                          run_dir: str | None = None, stop_return: float | None = None) -> TrainResult:
    """Train a behaviour policy with Brax's ``ppo.train`` or :func:`wsts_jax.behavior.sac.train` and keep every
    evaluation's snapshot.

    Args:
      env_name: task name (see ``wsts_jax.envs.ENV_NAMES``).
      physics: physics variant for ``make_env``.
      algo: ``"ppo"`` or ``"sac"``.
      train_kwargs: keyword arguments of the trainer over the defaults (``PPO_DEFAULTS[env_name]`` /
        ``SAC_DEFAULTS``); ``episode_length`` defaults to the env's step limit. SAC takes Brax's ``sac.train``
        names (``sac.HYPERPARAMETERS``) and the state options ``buffer_keep``, ``buffer_dtype``,
        ``save_env_state``, ``max_file_bytes`` (``sac.STATE_OPTIONS``); any other name is an ``InputError``.
      out_dir: if given, every snapshot is saved under ``<out_dir>/snapshots/step_<step>/`` (policy layout).
      budget_s: wall-time box of this call; ``None`` runs to ``num_timesteps``.
      stop_return: this call stops at the first evaluation whose mean return is at least this (SAC: its state
        saved, so that a later call may go on).
      num_evals: Brax's ``num_evals`` (snapshots = evaluations, the initial one included).
      seed: Brax's seed.
      network: the factory keyword arguments (``PPO_NETWORK`` / ``SAC_NETWORK`` by default).
      env: an already-made ``FunctionalEnv`` (else ``make_env(env_name, physics)``).
      log: where progress lines go.
      run_dir: if given (SAC only), a folder that survives the process: the checkpoint at every evaluation goes
        to ``<run_dir>/checkpoints/``, the full training state to ``<run_dir>/state/``, each evaluation's metrics
        are appended to ``<run_dir>/progress.jsonl`` as it happens and the run's settings to
        ``<run_dir>/run.json`` first. A run killed mid-way (a device call's time limit) keeps every snapshot
        evaluated so far (:func:`load_run` rebuilds its :class:`TrainResult`), and calling this again with the
        same arguments continues it from its last state; the result then holds the snapshots of all calls.

    Raises:
      InputError: unknown SAC keyword arguments, or a ``run_dir`` holding a state of other settings.
    """
    if algo not in pol.ALGOS:
        raise ValueError(f"unknown algo {algo!r}; known: {pol.ALGOS}")
    env = make_env(env_name, physics) if env is None else env
    defaults = PPO_DEFAULTS.get(env_name, PPO_DEFAULTS["hopper"]) if algo == "ppo" else SAC_DEFAULTS
    kwargs = {**defaults, "episode_length": env.max_steps, "normalize_observations": True,
              "num_evals": num_evals, "seed": seed, **(train_kwargs or {})}
    resume_step = None
    if algo == "sac":  # bad names, or a saved state of other settings, fail here: before anything is written
        sac_loop.resolve_kwargs(kwargs)
        if run_dir is not None and os.path.isdir(run_dir):
            resume_step = sac_loop.check_resume(run_dir, kwargs)
    config = pol.PolicyConfig(algo=algo, obs_dim=env.obs_dim, act_dim=env.act_dim,
                              normalize_observations=bool(kwargs["normalize_observations"]),
                              network=dict(network or (PPO_NETWORK if algo == "ppo" else SAC_NETWORK)))
    if run_dir is not None and algo != "sac":
        raise ValueError("run_dir keeps the SAC loop's checkpoints and state; PPO snapshots come from a callback "
                         "(use out_dir)")
    run_meta = {"env": env_name, "physics": env.physics, "algo": algo, "config": dataclasses.asdict(config),
                "train_kwargs": _plain(kwargs), "budget_s": budget_s}
    if run_dir is not None:
        if os.path.isfile(os.path.join(run_dir, RUN_JSON)):  # an earlier call of this run: same settings only
            _check_same_run(run_dir, run_meta)
            # what came after the saved state (everything if the earlier calls saved none) is redone
            _drop_after(run_dir, -1 if resume_step is None else resume_step)
        os.makedirs(run_dir, exist_ok=True)
        write_json_atomic(os.path.join(run_dir, RUN_JSON), run_meta)
    start = time.perf_counter()
    params_at: dict[int, dict] = {}
    metrics_at: dict[int, dict] = {}
    wall_at: dict[int, float] = {}

    def progress_fn(step, metrics):
        step = int(step)
        metrics = dict(metrics)
        wall = float(metrics.pop("wall_s", time.perf_counter() - start))  # SAC: over all calls of the run
        metrics_at[step] = {k: float(np.asarray(v)) for k, v in metrics.items() if np.ndim(v) == 0}
        wall_at.setdefault(step, wall)
        if run_dir is not None:
            with open(os.path.join(run_dir, PROGRESS_JSONL), "a", encoding="utf-8") as f:
                f.write(json.dumps({"step": step, "wall_s": wall_at[step], **metrics_at[step]}) + "\n")
                f.flush()
                os.fsync(f.fileno())
        log(f"[{env_name}/{algo}] step {step:>10d}  eval return {_metric(metrics, 'eval/episode_reward'):9.1f}"
            f"  t {time.perf_counter() - start:6.1f}s")
        if algo == "ppo" and step > 0 and (
                (budget_s is not None and time.perf_counter() - start > budget_s)
                or (stop_return is not None and _metric(metrics, "eval/episode_reward") >= stop_return)):
            raise _BudgetReached

    def policy_params_fn(step, make_policy, params):
        del make_policy
        params_at[int(step)] = pol.brax_params_to_tree(params[0], params[1])
        wall_at[int(step)] = time.perf_counter() - start

    stopped = False
    if algo == "ppo":
        from brax.training.agents.ppo import train as ppo

        with brax_jax_compat():
            try:
                ppo.train(environment=env.brax_env, network_factory=pol.network_factory(config),
                          progress_fn=progress_fn, policy_params_fn=policy_params_fn, **kwargs)
            except _BudgetReached:
                stopped = True
    else:
        def params_fn(step, params):
            params_at[int(step)] = pol.brax_params_to_tree(*params)

        outcome = sac_loop.train(
            env.brax_env, network_factory=pol.network_factory(config), run_dir=run_dir, progress_fn=progress_fn,
            params_fn=params_fn if run_dir is None else None, budget_s=budget_s, stop_return=stop_return, log=log,
            **kwargs)
        stopped = outcome.stopped_by_budget or outcome.stopped_by_return
    wall = time.perf_counter() - start
    if run_dir is not None:  # every call's snapshots, from the checkpoints and the progress log
        result = dataclasses.replace(load_run(run_dir), stopped_by_budget=stopped)
    else:
        records = {s: {**metrics_at.get(s, {}), "wall_s": wall_at.get(s, float("nan"))} for s in params_at}
        snapshots = snapshots_of(params_at, records)
        result = TrainResult(env_name=env_name, physics=env.physics, algo=algo, config=config, snapshots=snapshots,
                             train_kwargs=_plain(kwargs), wall_s=wall, stopped_by_budget=stopped)
    if out_dir is not None:
        for snap in result.snapshots:
            save_snapshot(os.path.join(out_dir, "snapshots", f"step_{snap.step}"), result, snap)
    return result


def _check_same_run(run_dir: str, run_meta: dict) -> None:
    """Raise unless ``run_meta`` (of the call about to go on with the run in ``run_dir``) has the env, algo,
    config and settings of ``run.json`` there (the SAC state options and ``budget_s`` may differ)."""
    path = os.path.join(run_dir, RUN_JSON)
    with open(path, encoding="utf-8") as f:
        old = json.load(f)
    free = set(sac_loop.STATE_OPTIONS)
    differ = []
    for key in ("env", "physics", "algo", "config"):
        if old.get(key) != run_meta[key]:
            differ.append(f"{key}: saved {old.get(key)!r}, now {run_meta[key]!r}")
    old_kwargs, new_kwargs = old.get("train_kwargs", {}), run_meta["train_kwargs"]
    for key in sorted((set(old_kwargs) | set(new_kwargs)) - free):
        if old_kwargs.get(key) != new_kwargs.get(key):
            differ.append(f"train_kwargs[{key!r}]: saved {old_kwargs.get(key)!r}, now {new_kwargs.get(key)!r}")
    if differ:
        raise InputError(f"{run_dir}: holds a saved run of other settings ({'; '.join(differ)}); resume it with "
                         "the same settings, or use a new run_dir")


def _drop_after(run_dir: str, step: int) -> None:
    """Keep only the ``progress.jsonl`` lines and the checkpoints up to ``step`` (the saved state's): what a killed
    call wrote after its last state (and a line it cut) is redone by the resumed run, so the run folder holds one
    history."""
    ckpt_dir = os.path.join(run_dir, CHECKPOINTS)
    if os.path.isdir(ckpt_dir):
        for name in os.listdir(ckpt_dir):
            if name.isdigit() and int(name) > step:
                shutil.rmtree(os.path.join(ckpt_dir, name), ignore_errors=True)
    path = os.path.join(run_dir, PROGRESS_JSONL)
    if not os.path.isfile(path):
        return
    with open(path, encoding="utf-8") as f:
        lines = f.read().splitlines()
    kept = []
    for line in lines:
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and int(rec.get("step", -1)) <= step:
            kept.append(line)
    if kept != lines:
        write_text_atomic(path, "".join(f"{line}\n" for line in kept))


def load_run(run_dir: str) -> TrainResult:
    """The :class:`TrainResult` of a SAC run from its ``run_dir`` (see :func:`train_behavior_policy`).

    Works on a run that was killed: the snapshots are the checkpoints on disk, each with the evaluation return
    ``progress.jsonl`` logged for its step (``nan`` if the log has none).

    Raises:
      FileNotFoundError: ``run_dir`` has no ``run.json`` or no checkpoint.
    """
    meta_path = os.path.join(run_dir, RUN_JSON)
    if not os.path.isfile(meta_path):
        raise FileNotFoundError(f"{run_dir}: not a behaviour-training run folder (missing {RUN_JSON})")
    with open(meta_path, encoding="utf-8") as f:
        meta = json.load(f)
    progress: dict[int, dict] = {}
    log_path = os.path.join(run_dir, PROGRESS_JSONL)
    if os.path.isfile(log_path):
        with open(log_path, encoding="utf-8") as f:
            for line in f:
                if line.strip():
                    try:
                        rec = json.loads(line)
                    except json.JSONDecodeError:  # a line cut by the kill
                        continue
                    progress[int(rec["step"])] = rec
    ckpt_dir = os.path.join(run_dir, CHECKPOINTS)
    trees = _sac_checkpoints(ckpt_dir, skip_broken=True) if os.path.isdir(ckpt_dir) else {}
    if not trees:
        raise FileNotFoundError(f"{run_dir}: no checkpoint under {CHECKPOINTS}/ (the run ended before its first "
                                "evaluation after step 0)")
    config = pol.PolicyConfig(**meta["config"])
    snapshots = snapshots_of(trees, progress)
    wall = max((r.get("wall_s", 0.0) for r in progress.values()), default=float("nan"))
    return TrainResult(env_name=meta["env"], physics=meta["physics"], algo=meta["algo"], config=config,
                       snapshots=snapshots, train_kwargs=meta["train_kwargs"], wall_s=wall, stopped_by_budget=True)


def _sac_checkpoints(ckpt_dir: str, skip_broken: bool = False) -> dict[int, dict]:
    """SAC's per-evaluation checkpoints (``<ckpt_dir>/<step as 12 digits>/``) as snapshot trees.

    ``skip_broken``: leave out a checkpoint that does not load (one cut by a kill) instead of raising.
    """
    from brax.training import checkpoint as brax_checkpoint

    out = {}
    for name in sorted(os.listdir(ckpt_dir)):
        if name.isdigit():
            try:
                normalizer, policy = brax_checkpoint.load(os.path.join(ckpt_dir, name))[:2]
            except Exception:
                if not skip_broken:
                    raise
                continue
            out[int(name)] = pol.brax_params_to_tree(normalizer, policy)
    return out


def _plain(kwargs: dict) -> dict:
    return {k: (v if isinstance(v, (bool, int, float, str, type(None))) else repr(v)) for k, v in kwargs.items()}


def save_snapshot(directory: str, result: TrainResult, snap: Snapshot, name: str | None = None) -> str:
    """Save one snapshot in the policy layout (``policies.save_policy``) with its training metadata."""
    meta = {"name": name or f"{result.algo}@step={snap.step}", "env": result.env_name, "physics": result.physics,
            "algo": result.algo, "step": snap.step, "wall_s": snap.wall_s, "eval_return": snap.eval_return,
            "eval_return_std": snap.eval_return_std}
    return pol.save_policy(directory, result.config, snap.tree, meta)


@dataclasses.dataclass(frozen=True)
class LevelChoice:
    """Indices into ``TrainResult.snapshots`` for the D4RL levels."""

    expert: int
    medium: int
    replay: tuple[int, ...]  # earliest .. medium, inclusive
    medium_target: float


def choose_levels(returns: Sequence[float], random_return: float, fraction: float = 1.0 / 3.0) -> LevelChoice:
    """Pick expert / medium snapshots from evaluation returns (see the module docstring).

    ``medium`` is the snapshot before the expert whose return is closest to ``random + fraction * (expert -
    random)`` (the expert itself when it is the only one); NaN returns are never picked.
    """
    returns = np.asarray(returns, np.float64)
    if returns.size == 0 or np.all(np.isnan(returns)):
        raise ValueError("no evaluated snapshots to choose levels from")
    scored = np.where(np.isnan(returns), -np.inf, returns)
    expert = int(np.argmax(scored))
    target = random_return + fraction * (returns[expert] - random_return)
    before = np.where(np.isnan(returns[: expert + 1]), np.inf, np.abs(returns[: expert + 1] - target))
    if expert > 0:
        before[expert] = np.inf
    medium = int(np.argmin(before))
    return LevelChoice(expert=expert, medium=medium, replay=tuple(range(medium + 1)), medium_target=float(target))


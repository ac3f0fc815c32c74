"""D4RL-style datasets made in the MJX environments: random, medium, expert, medium-expert, medium-replay.

A dataset is one compiled rollout (:func:`wsts_jax.behavior.rollout.collect_streams`, vmapped over the behaviour
policies that make it: one for random / medium / expert, two for medium-expert, the training snapshots for
medium-replay). Rows are laid out as D4RL's are: each stream's episodes contiguous in time order, streams one
after another, policies in the order given (medium before expert; snapshots from earliest to latest).

Where a stream is cut before its episode ended (the collection budget ran out, not the time limit), the last
kept row is marked as a **timeout**, so no two streams' pieces merge into one episode; the number of such
rows is stored as ``n_forced_timeouts`` (D4RL leaves one such unfinished episode at the very end, unflagged).

The returned :class:`~wsts_jax.data.dataset.OfflineDataset` has ``source="generated"``; its
``metadata["infos"]`` holds ``qpos [N, nq]``, ``qvel [N, nv]`` and ``action_log_probs [N]`` (written as
``infos/*`` by :func:`write_dataset`), and ``metadata["attrs"]`` the file attributes.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import math
import os
from collections.abc import Sequence
from typing import Any

import h5py
import jax
import numpy as np

from wsts_jax.behavior import policies as pol
from wsts_jax.behavior.rollout import collect_streams
from wsts_jax.data.dataset import OfflineDataset, save_d4rl_hdf5
from wsts_jax.data.episodes import episode_returns
from wsts_jax.envs import make_env
from wsts_jax.envs.functional import FunctionalEnv
from wsts_jax.errors import InputError
from wsts_jax.io import atomic_path, content_digest

KINDS = ("random", "medium", "expert", "medium-expert", "medium-replay")
INFO_KEYS = ("qpos", "qvel", "action_log_probs")
DEFAULT_STREAMS = 1000


def streams_for(n_rows: int, max_steps: int) -> int:
    """Parallel streams for a policy's ``n_rows`` transitions such that every stream runs at least ``max_steps``
    steps (the episode limit), as D4RL's data is whole episodes: ``max(1, n_rows // max_steps)``. Fewer, longer
    streams would only cost time; more, shorter ones would cut every episode at ``n_rows / streams`` steps."""
    return max(1, n_rows // max(1, max_steps))


@dataclasses.dataclass(frozen=True, eq=False)
class Policy:
    """A behaviour policy ready for the rollout.

    Attributes:
      act: ``act(params, obs [obs_dim], key) -> (action [act_dim], log_prob [])`` (see ``policies``).
      params: its parameters (a pytree; ``None`` for the random policy).
      name: a label stored in the file attributes (e.g. ``"ppo@step=3276800"``).
      metadata: plain-JSON extras (training step, evaluation return, ...).
    """

    act: Any
    params: Any
    name: str
    metadata: dict = dataclasses.field(default_factory=dict)


def random_policy(env: FunctionalEnv) -> Policy:
    """Uniform random actions within the env's bounds (D4RL's random level)."""
    return Policy(pol.make_random_act(env.action_low, env.action_high), None, "uniform-random")


def brax_policy(config: pol.PolicyConfig, tree: dict, name: str = "brax", metadata: dict | None = None,
                deterministic: bool = False) -> Policy:
    """A trained Brax policy (``tree`` as ``policies.brax_params_to_tree`` makes it), stochastic by default."""
    return Policy(pol.make_brax_act(config, deterministic), tree, name, dict(metadata or {}))


def policy_from_dir(directory: str, deterministic: bool = False, env: FunctionalEnv | None = None,
                    env_name: str = "") -> Policy:
    """A policy saved by ``policies.save_policy``. With ``env``, checked against it first: the network's
    observation and action sizes, and the env its metadata says it was trained in (``env_name``), when it says."""
    config, tree, meta = pol.load_policy(directory)
    if env is not None:
        sizes = (env.obs_dim, env.act_dim)
        if (config.obs_dim, config.act_dim) != sizes:
            raise InputError(f"{directory}: a policy for observations of {config.obs_dim} and actions of "
                             f"{config.act_dim}, but {env_name!r} has {sizes[0]} and {sizes[1]}")
        trained_in = meta.get("env")
        if isinstance(trained_in, str) and trained_in != env_name:
            raise InputError(f"{directory}: policy.json says it was trained in {trained_in!r}, not {env_name!r}")
    return brax_policy(config, tree, name=meta.get("name", os.path.basename(os.path.normpath(directory))),
                       metadata=meta, deterministic=deterministic)


def default_policy_root() -> str:
    """The behaviour-policy tree shipped in the package (``wsts_jax/assets/policies``)."""
    return os.path.join(os.path.dirname(os.path.dirname(__file__)), "assets", "policies")


def behaviour_policies(root: str, env: str, kind: str):
    """The policy argument of :func:`generate_dataset` for a dataset ``kind`` from a policy tree
    ``<root>/<env>/{medium,expert,replay/step_*}`` (the layout ``benchmarks/gen_datasets.py`` writes), and the
    reference returns stored beside it.

    Returns ``(policy, reference_returns, physics)``: ``policy`` None (random), a policy folder (medium, expert),
    two (medium-expert) or the replay snapshots in step order (medium-replay); ``reference_returns``
    ``{"random", "expert"}`` and the ``physics`` they were measured in from ``<root>/<env>/reference_returns.json``
    (None each where it is absent). An InputError names what is missing or malformed.
    """
    base = os.path.join(root, env)
    if kind != "random" and not os.path.isdir(base):
        raise InputError(f"no behaviour policies for {env!r} under {root} (expected {base}/medium, "
                         f"{base}/expert, {base}/replay/step_*); train them with benchmarks/gen_datasets.py"
                         + ("; the toy's offline data comes from `wsts-jax demo` (PD controllers: "
                            "<out>/toy-mixed.hdf5), and --dataset random works here" if env == "toy" else ""))
    refs_path = os.path.join(base, "reference_returns.json")
    record = {}
    if os.path.exists(refs_path):
        try:
            with open(refs_path, encoding="utf-8") as f:
                record = json.load(f)
        except json.JSONDecodeError as err:
            raise InputError(f"{refs_path}: not valid JSON ({err})") from None
        if not isinstance(record, dict):
            raise InputError(f"{refs_path}: expected a JSON object, got {type(record).__name__}")
        if isinstance(record.get("env"), str) and record["env"] != env:
            raise InputError(f"{refs_path}: reference returns measured in {record['env']!r}, not {env!r}")
    refs, physics = record.get("reference_returns"), record.get("physics")
    if refs is not None and not (isinstance(refs, dict) and all(
            isinstance(refs.get(k), int | float) and not isinstance(refs.get(k), bool) for k in ("random", "expert"))):
        raise InputError(f"{refs_path}: key 'reference_returns': expected numbers 'random' and 'expert', got {refs!r}")
    if kind == "random":
        return None, refs, physics
    if kind in ("medium", "expert"):
        return os.path.join(base, kind), refs, physics
    if kind == "medium-expert":
        return (os.path.join(base, "medium"), os.path.join(base, "expert")), refs, physics
    steps = sorted(glob.glob(os.path.join(base, "replay", "step_*")), key=lambda p: int(p.rsplit("_", 1)[1]))
    if not steps:
        raise InputError(f"no training snapshots under {base}/replay for medium-replay")
    return steps, refs, physics


def _stack(trees: Sequence[Any]):
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def _shares(n_total: int, n_parts: int) -> list[int]:
    """``n_total`` rows split as evenly as possible over ``n_parts`` (earlier parts get the smaller shares)."""
    return [n_total * (i + 1) // n_parts - n_total * i // n_parts for i in range(n_parts)]


def streams_per_policy(n_streams: int, rows: Sequence[int]) -> int:
    """Parallel environments each policy of :func:`rollout_policies` runs: an equal share of ``n_streams``, at
    least one and at most the largest row count."""
    return max(1, min(n_streams // len(rows), max(rows)))


def rollout_policies(env: FunctionalEnv, policies: Sequence[Policy], rows: Sequence[int], key: jax.Array,
                     n_streams: int = DEFAULT_STREAMS) -> dict[str, np.ndarray]:
    """Collect ``rows[i]`` transitions with ``policies[i]``, all in one compiled call.

    The policies must share one ``act`` (one network shape); their params are stacked and the collection is
    vmapped over them. Each policy gets ``max(1, n_streams // len(policies))`` streams of
    ``ceil(max(rows) / streams)`` steps. Returns flat numpy arrays (``StepRecord`` fields, ``N = sum(rows)``
    rows in the layout described in the module docstring) plus ``forced_timeouts [N] bool``.
    """
    if len(policies) != len(rows) or not policies:
        raise InputError(f"need one row count per policy, got {len(policies)} policies and {len(rows)} counts")
    act = policies[0].act
    if any(p.act is not act for p in policies):
        raise InputError("the policies of one dataset must share one act function (stack-able parameters)")
    streams = streams_per_policy(n_streams, rows)
    steps = max(1, math.ceil(max(rows) / streams))
    params = _stack([p.params for p in policies]) if policies[0].params is not None else None
    keys = jax.random.split(key, len(policies))

    def run(p, k):
        return collect_streams(env, act, p, k, streams, steps)

    records = jax.jit(jax.vmap(run, in_axes=(None if params is None else 0, 0)))(params, keys)
    records = jax.device_get(records)  # fields [n_policies, streams, steps, ...]
    out: dict[str, list[np.ndarray]] = {}
    for i, n_rows in enumerate(rows):
        part = {f.name: np.asarray(getattr(records, f.name)[i]) for f in dataclasses.fields(records)}
        flat = {k: v.reshape(streams * steps, *v.shape[2:])[:n_rows] for k, v in part.items()}  # [n_rows, ...]
        cut = np.zeros(n_rows, bool)
        ends = np.arange(steps - 1, streams * steps, steps)  # last row of every stream
        cut[ends[ends < n_rows]] = True
        cut[n_rows - 1] = True
        cut &= ~(flat["terminals"] | flat["timeouts"])
        flat["timeouts"] = flat["timeouts"] | cut
        flat["forced_timeouts"] = cut
        for k, v in flat.items():
            out.setdefault(k, []).append(v)
    return {k: np.concatenate(v) for k, v in out.items()}


def _policies_for(kind: str, policy, env: FunctionalEnv, env_name: str) -> list[Policy]:
    if kind == "random":
        return [random_policy(env)]
    if policy is None:
        raise InputError(f"dataset kind {kind!r} needs a behaviour policy")
    items = list(policy) if isinstance(policy, (list, tuple)) else [policy]
    items = [policy_from_dir(p, env=env, env_name=env_name) if isinstance(p, (str, os.PathLike)) else p
             for p in items]
    if kind in ("medium", "expert") and len(items) != 1:
        raise InputError(f"dataset kind {kind!r} takes one policy, got {len(items)}")
    if kind == "medium-expert" and len(items) != 2:
        raise InputError(f"'medium-expert' takes (medium, expert) policies, got {len(items)}")
    if kind == "medium-replay" and len(items) < 1:
        raise InputError("'medium-replay' takes the training snapshots up to the medium one, earliest first")
    return items


def _attr_value(value: Any):
    """A value hdf5 attributes can hold: numbers and strings as they are, anything else as JSON text."""
    if isinstance(value, (bool, int, float, str, np.integer, np.floating)):
        return value
    return json.dumps(value, sort_keys=True, default=float)


def generate_dataset(env_name: str, kind: str, policy=None, n_transitions: int = 1_000_000, seed: int = 0,
                     physics: str | None = "gym", n_streams: int | None = None,
                     reference_returns: dict | None = None, env: FunctionalEnv | None = None) -> OfflineDataset:
    """One D4RL-style dataset of ``n_transitions`` rows.

    Args:
      env_name: ``"hopper" | "walker2d" | "halfcheetah" | "toy"``.
      kind: one of ``KINDS``.
      policy: ``None`` for random; a :class:`Policy` or a policy directory for medium / expert; ``(medium,
        expert)`` for medium-expert (``n_transitions`` split half/half, medium first); the training snapshots
        from the earliest up to the medium one for medium-replay (equal shares, in training order).
      n_transitions: total rows.
      seed: everything random (resets, actions) derives from ``jax.random.key(seed)``.
      physics: the env's physics variant (``"gym"`` by default; ignored for the toy).
      n_streams: parallel environments in the rollout (split over the policies). ``None``: as many as keep
        every stream at least one episode limit long (:func:`streams_for`, per policy), at most
        ``DEFAULT_STREAMS``.
      reference_returns: optional ``{"random": R, "expert": R}`` stored in the attrs (normalized scores).
      env: an already-made env (else ``make_env(env_name, physics)``).

    Returns:
      ``OfflineDataset`` (``source="generated"``, ``env_name="<env>-<kind>"``) with ``metadata["infos"]``
      (qpos, qvel, action_log_probs) and ``metadata["attrs"]`` (env, physics, kind, seed, policies, ...).
    """
    if kind not in KINDS:
        raise InputError(f"unknown dataset kind {kind!r}; known: {KINDS}")
    if n_transitions < 1:
        raise InputError(f"n_transitions must be >= 1, got {n_transitions}")
    if env is None:
        env = make_env(env_name, None if env_name == "toy" else physics)
    items = _policies_for(kind, policy, env, env_name)
    if n_transitions < len(items):
        raise InputError(f"{env_name}-{kind}: n_transitions (--n) = {n_transitions} gives no row to some of its "
                         f"{len(items)} behaviour policies; need at least {len(items)}")
    rows = _shares(n_transitions, len(items))
    if n_streams is None:
        n_streams = min(DEFAULT_STREAMS, len(items) * streams_for(max(rows), env.max_steps))
    arrays = rollout_policies(env, items, rows, jax.random.key(seed), n_streams)
    returns = episode_returns(arrays["rewards"], arrays["terminals"] | arrays["timeouts"])
    attrs = {
        "env": env_name,
        "physics": env.physics,
        "kind": kind,
        "seed": int(seed),
        "n_transitions": int(n_transitions),
        "n_streams": int(n_streams),  # requested; each policy ran streams_per_policy of them
        "streams_per_policy": streams_per_policy(n_streams, rows),
        "max_steps": int(env.max_steps),
        "policies": [p.name for p in items],
        "policy_rows": rows,
        "policy_metadata": [p.metadata for p in items],
        "n_episodes": int(np.count_nonzero(arrays["terminals"] | arrays["timeouts"])),
        "n_terminals": int(np.count_nonzero(arrays["terminals"])),
        "n_timeouts": int(np.count_nonzero(arrays["timeouts"])),
        "n_forced_timeouts": int(np.count_nonzero(arrays["forced_timeouts"])),
        "episode_return_mean": float(np.mean(returns)) if returns.size else float("nan"),
        "episode_return_std": float(np.std(returns)) if returns.size else float("nan"),
        "flags": "timeouts: step limit reached (checked first) or stream cut (n_forced_timeouts); "
                 "terminals: true termination otherwise",
    }
    for level, value in (reference_returns or {}).items():
        attrs[f"ref_{level}_return"] = float(value)
    infos = {"qpos": arrays["qpos"], "qvel": arrays["qvel"], "action_log_probs": arrays["log_probs"]}
    return OfflineDataset.from_arrays(
        arrays["observations"], arrays["actions"], arrays["rewards"], arrays["terminals"], arrays["timeouts"],
        arrays["next_observations"], source="generated", env_name=f"{env_name}-{kind}",
        metadata={"attrs": attrs, "infos": infos},
    )


def write_dataset(path: str | os.PathLike, dataset: OfflineDataset, extra_attrs: dict | None = None) -> str:
    """Write a generated dataset as a D4RL-layout hdf5 file, atomically; ``load_dataset`` reads it back.

    Keys: observations, actions, rewards, terminals, timeouts, next_observations (``save_d4rl_hdf5``), then
    ``infos/qpos``, ``infos/qvel``, ``infos/action_log_probs`` from ``dataset.metadata["infos"]``. File attrs:
    ``metadata["attrs"]`` plus ``extra_attrs`` (non-scalar values as JSON text). The file is written under a
    temporary name in the same directory and renamed into place once complete.
    """
    path = os.fspath(path)
    attrs = {**dataset.metadata.get("attrs", {}), **(extra_attrs or {})}
    with atomic_path(path, suffix=".hdf5") as tmp:
        save_d4rl_hdf5(tmp, dataset, {k: _attr_value(v) for k, v in attrs.items()})
        with h5py.File(tmp, "a") as f:
            for key in INFO_KEYS:
                value = dataset.metadata.get("infos", {}).get(key)
                if value is not None:
                    f.create_dataset(f"infos/{key}", data=np.asarray(value, np.float32))
    return path


def dataset_path(cache_dir: str | os.PathLike, env_name: str, kind: str, physics: str | None, n_transitions: int,
                 seed: int) -> str:
    """Where the cache keeps one dataset: ``<cache_dir>/<env>-<kind>-<physics>-n<N>-s<seed>.hdf5``."""
    if kind not in KINDS:
        raise InputError(f"unknown dataset kind {kind!r}; known: {KINDS}")
    variant = "jax" if env_name == "toy" else (physics or "gym")
    return os.path.join(os.fspath(cache_dir), f"{env_name}-{kind}-{variant}-n{int(n_transitions)}-s{int(seed)}.hdf5")


def cached_dataset(cache_dir: str | os.PathLike, env_name: str, kind: str, policy=None,
                   n_transitions: int = 1_000_000, seed: int = 0, physics: str | None = "gym", **kwargs) -> str:
    """The path of the cached dataset, generating and writing it first if it is not there yet.

    The file records a digest of what made it (the behaviour policies' names and parameters, ``n_streams``, the
    env's step limit) as its ``generation_key`` attribute; a cached file made otherwise is an error naming it,
    never silently reused."""
    path = dataset_path(cache_dir, env_name, kind, physics, n_transitions, seed)
    env = kwargs.get("env")
    if env is None:
        env = kwargs["env"] = make_env(env_name, None if env_name == "toy" else physics)
    items = _policies_for(kind, policy, env, env_name)
    leaves = [np.asarray(leaf) for p in items for leaf in jax.tree_util.tree_leaves(p.params)]
    names = np.frombuffer(json.dumps([p.name for p in items]).encode(), np.uint8)
    key = content_digest([names, np.asarray([kwargs.get("n_streams") or -1, env.max_steps]), *leaves])
    if os.path.isfile(path):
        with h5py.File(path, "r") as f:
            found = f.attrs.get("generation_key")
        if found != key:
            raise InputError(f"{path}: a cached dataset made by other policies or settings (generation_key "
                             f"{found!r}, these give {key!r}); delete it or use another cache directory")
        return path
    dataset = generate_dataset(env_name, kind, items, n_transitions, seed, physics, **kwargs)  # loaded once
    write_dataset(path, dataset, {"generation_key": key})
    return path

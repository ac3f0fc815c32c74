"""Offline datasets: one in-memory type, two on-disk sources (D4RL hdf5 files and Minari directories).

``load_dataset(path)`` reads either source into an :class:`OfflineDataset` of flat transitions. Every construction
path ends in :meth:`OfflineDataset.validate`, so bad input fails with a :class:`DatasetError` whose message names
the file, the key and what was expected -- never a bare h5py traceback.

Episode policy: an episode ends at a row whose ``terminals`` or ``timeouts`` flag is set. Rows after the last
flagged row form a *trailing incomplete segment*; :func:`wsts_jax.data.episodes.split_episodes` drops it with a
warning (the Trajectory Transformer keeps it as an episode; we do not, because its value column would be
truncated). A dataset with no complete episode at all is an error.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import re
from collections.abc import Iterator, Mapping
from typing import Any

import h5py
import numpy as np

from wsts_jax.errors import InputError
from wsts_jax.io import atomic_path

D4RL_REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")
MINARI_EPISODE_KEYS = ("observations", "actions", "rewards", "terminations", "truncations")
SOURCES = ("d4rl-hdf5", "minari", "generated", "memory")
_MINARI_FILE = "main_data.hdf5"
_MINARI_METADATA = "metadata.json"


class DatasetError(InputError):
    """Bad dataset input; the message names the file, the key and what was expected."""


# --------------------------------------------------------------------------------------------------------------
# The in-memory type.


@dataclasses.dataclass(frozen=True, eq=False)
class OfflineDataset:
    """Flat offline transitions, row ``i`` being ``(o_i, a_i, r_i, terminal_i, timeout_i, o'_i)``.

    Attributes:
      observations: ``[N, obs_dim] float32``.
      actions: ``[N, act_dim] float32``.
      rewards: ``[N] float32`` (raw, no termination penalty applied).
      terminals: ``[N] bool``: the environment terminated after step i (a true terminal).
      timeouts: ``[N] bool``: the episode was cut after step i (time limit; no terminal state).
      next_observations: ``[N, obs_dim] float32`` or None when the source has none.
      source: one of ``'d4rl-hdf5' | 'minari' | 'generated' | 'memory'``.
      path: the file the data came from (None in memory).
      env_name: best-effort dataset/environment name (hdf5 attrs, Minari ``dataset_id`` or the file stem).
      metadata: plain-JSON-like extras (hdf5 file attrs, Minari metadata.json, extra keys present).

    Construction validates (see :meth:`validate`); use :meth:`from_arrays` to convert dtypes first.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    next_observations: np.ndarray | None = None
    source: str = "memory"
    path: str | None = None
    env_name: str | None = None
    metadata: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        self.validate()

    # ---- construction --------------------------------------------------------------------------------------
    @classmethod
    def from_arrays(
        cls,
        observations: Any,
        actions: Any,
        rewards: Any,
        terminals: Any,
        timeouts: Any,
        next_observations: Any = None,
        *,
        source: str = "memory",
        path: str | None = None,
        env_name: str | None = None,
        metadata: dict | None = None,
    ) -> OfflineDataset:
        """Build a validated dataset from array-likes, converting dtypes.

        Floats (any float or int dtype) become float32; ``rewards [N, 1]`` is squeezed to ``[N]``; flags may be
        bool, int or float but must hold only 0/1. Everything else is checked by :meth:`validate`.
        """
        where = path if path is not None else "<memory>"
        arrays = dict(
            observations=_as_float32(observations, where, "observations"),
            actions=_as_float32(actions, where, "actions"),
            rewards=_squeeze_column(_as_float32(rewards, where, "rewards")),
            terminals=_as_flags(terminals, where, "terminals"),
            timeouts=_as_flags(timeouts, where, "timeouts"),
            next_observations=(
                None if next_observations is None else _as_float32(next_observations, where, "next_observations")
            ),
        )
        return cls(**arrays, source=source, path=path, env_name=env_name, metadata=dict(metadata or {}))

    # ---- checks --------------------------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise :class:`DatasetError` unless the arrays are a usable dataset.

        Checks: source name; dtypes (float32 / bool); ranks (2, 2, 1, 1, 1, 2); equal lengths ``N >= 1``;
        ``next_observations`` shaped like ``observations``; no NaN or Inf; at least one complete episode (some
        row with ``terminals | timeouts``).
        """
        where = self.where
        if self.source not in SOURCES:
            raise DatasetError(f"{where}: source {self.source!r} is not one of {SOURCES}")
        fields = [
            ("observations", self.observations, 2, np.float32),
            ("actions", self.actions, 2, np.float32),
            ("rewards", self.rewards, 1, np.float32),
            ("terminals", self.terminals, 1, np.bool_),
            ("timeouts", self.timeouts, 1, np.bool_),
        ]
        if self.next_observations is not None:
            fields.append(("next_observations", self.next_observations, 2, np.float32))
        for key, array, rank, dtype in fields:
            if not isinstance(array, np.ndarray):
                raise DatasetError(f"{where}: key '{key}': expected a numpy array, got {type(array).__name__}")
            check_rank(array, rank, where, key)
            if array.dtype != dtype:
                raise DatasetError(
                    f"{where}: key '{key}': expected dtype {np.dtype(dtype).name}, got {array.dtype} "
                    "(OfflineDataset.from_arrays converts)"
                )
        check_lengths({key: array for key, array, _, _ in fields}, where)
        n = self.observations.shape[0]
        if n == 0:
            raise DatasetError(f"{where}: key 'observations': expected at least one transition, got 0 rows")
        for key, width in (("observations", self.observations.shape[1]), ("actions", self.actions.shape[1])):
            if width == 0:
                raise DatasetError(f"{where}: key '{key}': expected at least one column, got shape [{n}, 0]")
        if self.next_observations is not None and self.next_observations.shape != self.observations.shape:
            raise DatasetError(
                f"{where}: key 'next_observations': expected shape {list(self.observations.shape)} like "
                f"'observations', got {list(self.next_observations.shape)}"
            )
        for key, array, _, dtype in fields:
            if dtype == np.float32:
                check_finite(array, where, key)
        if not np.any(self.terminals | self.timeouts):
            raise DatasetError(
                f"{where}: keys 'terminals'/'timeouts': no complete episode: neither flag is set in any of the "
                f"{n} rows; expected at least one terminal or timeout (a trailing segment without one is dropped)"
            )

    # ---- properties ----------------------------------------------------------------------------------------
    @property
    def where(self) -> str:
        """The file name used in error messages (``'<memory>'`` when there is none)."""
        return self.path if self.path is not None else "<memory>"

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def n_transitions(self) -> int:
        return int(self.observations.shape[0])

    @property
    def n_episodes(self) -> int:
        """Complete episodes: rows where ``terminals | timeouts`` (a trailing unflagged segment not counted)."""
        return int(np.count_nonzero(self.terminals | self.timeouts))

    @property
    def n_trailing(self) -> int:
        """Transitions after the last flagged row (the trailing incomplete segment, dropped by episodes)."""
        ends = np.flatnonzero(self.terminals | self.timeouts)
        return self.n_transitions - (int(ends[-1]) + 1 if ends.size else 0)

    def content_digest(self) -> str:
        """A digest of the D4RL keys' contents (:func:`wsts_jax.io.content_digest`): the same rows give the same
        digest whatever file or format held them (``train.json``'s ``dataset_digest``)."""
        from wsts_jax.io import content_digest

        return content_digest(getattr(self, key) for key in D4RL_REQUIRED_KEYS)

    def summary(self) -> str:
        """A few human-readable lines: source, sizes, episode counts, reward range."""
        ends = self.terminals | self.timeouts
        n_term = int(np.count_nonzero(self.terminals))
        n_time = int(np.count_nonzero(self.timeouts & ~self.terminals))
        lines = [
            f"OfflineDataset[{self.source}] {self.env_name or '(unnamed)'} from {self.where}",
            f"  transitions {self.n_transitions}, obs_dim {self.obs_dim}, act_dim {self.act_dim}, "
            f"next_observations {'yes' if self.next_observations is not None else 'no'}",
            f"  episodes {self.n_episodes} ({n_term} terminal, {n_time} timeout), "
            f"mean length {self.n_transitions / max(int(np.count_nonzero(ends)), 1):.1f}, "
            f"trailing incomplete rows {self.n_trailing}",
            f"  rewards min {float(self.rewards.min()):.4g}, mean {float(self.rewards.mean()):.4g}, "
            f"max {float(self.rewards.max()):.4g}",
        ]
        return "\n".join(lines)


# --------------------------------------------------------------------------------------------------------------
# Checks shared by the loaders (each names the file and the key).


def check_rank(array: np.ndarray, rank: int, where: str, key: str) -> None:
    if array.ndim != rank:
        expected = {1: "[N]", 2: "[N, dim]"}.get(rank, f"rank {rank}")
        raise DatasetError(
            f"{where}: key '{key}': expected rank {rank} {expected}, got shape {list(array.shape)}"
        )


def check_lengths(arrays: Mapping[str, np.ndarray], where: str) -> None:
    lengths = {key: int(a.shape[0]) for key, a in arrays.items() if a is not None}
    if len(set(lengths.values())) > 1:
        first = next(iter(lengths))
        bad = [k for k, n in lengths.items() if n != lengths[first]]
        raise DatasetError(
            f"{where}: key '{bad[0]}': unequal lengths: expected {lengths[first]} rows like '{first}', "
            f"got {lengths[bad[0]]} (all lengths: {lengths})"
        )


def check_finite(array: np.ndarray, where: str, key: str) -> None:
    """Raise naming the count of NaN and Inf values and the first bad index."""
    finite = np.isfinite(array)
    if finite.all():
        return
    n_nan = int(np.count_nonzero(np.isnan(array)))
    n_inf = int(np.count_nonzero(np.isinf(array)))
    first = tuple(int(i) for i in np.argwhere(~finite)[0])
    first_str = str(first[0]) if len(first) == 1 else str(first)
    raise DatasetError(
        f"{where}: key '{key}': expected finite values, got {n_nan} NaN and {n_inf} Inf "
        f"(first at index {first_str})"
    )


def _as_float32(array: Any, where: str, key: str) -> np.ndarray:
    array = np.asarray(array)
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)
            or array.dtype == np.bool_):
        raise DatasetError(f"{where}: key '{key}': expected a float array, got dtype {array.dtype}")
    if np.issubdtype(array.dtype, np.floating) and np.finfo(array.dtype).max > np.finfo(np.float32).max:
        with np.errstate(invalid="ignore"):
            too_big = np.isfinite(array) & (np.abs(array) > np.finfo(np.float32).max)
        if too_big.any():
            first = tuple(int(i) for i in np.argwhere(too_big)[0])
            raise DatasetError(f"{where}: key '{key}': expected values within float32's range (|x| <= 3.4e38), "
                               f"got {array[first]:g} at index {first[0] if len(first) == 1 else first}")
    return np.ascontiguousarray(array, dtype=np.float32)


def _squeeze_column(array: np.ndarray) -> np.ndarray:
    """``[N, 1] -> [N]``; anything else unchanged (validate names a wrong rank)."""
    return array[:, 0] if array.ndim == 2 and array.shape[1] == 1 else array


def _as_flags(array: Any, where: str, key: str) -> np.ndarray:
    """bool/int/float flags holding only 0 and 1 -> bool; ``[N, 1]`` squeezed."""
    array = _squeeze_column(np.asarray(array))
    if array.dtype == np.bool_:
        return np.ascontiguousarray(array)
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise DatasetError(f"{where}: key '{key}': expected bool or 0/1 flags, got dtype {array.dtype}")
    bad = ~((array == 0) | (array == 1))
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise DatasetError(
            f"{where}: key '{key}': expected bool or 0/1 flags, got {int(np.count_nonzero(bad))} other values "
            f"(first at index {first[0] if len(first) == 1 else first}: {array[first]!r})"
        )
    return np.ascontiguousarray(array != 0)


# --------------------------------------------------------------------------------------------------------------
# Loading.


def load_dataset(path: str | os.PathLike) -> OfflineDataset:
    """Read a D4RL Gym-MuJoCo hdf5 file or a Minari dataset into an :class:`OfflineDataset`.

    Accepted ``path``:
      * a D4RL hdf5 file with keys observations ``[N, obs]``, actions ``[N, act]``, rewards ``[N]`` (or
        ``[N, 1]``), terminals ``[N]``, timeouts ``[N]``, optional next_observations ``[N, obs]`` (other keys
        such as ``infos/*`` and ``metadata/*`` are listed in ``metadata['extra_keys']``, not loaded);
        float32/float64 values, bool/int/float 0-1 flags;
      * a Minari dataset root (``<root>/data/main_data.hdf5``), its ``data/`` dir, or ``main_data.hdf5`` itself.

    Raises:
      DatasetError: naming the file, the key and what was expected.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise DatasetError(
            f"{path}: path does not exist; expected a D4RL .hdf5 file or a Minari dataset directory"
        )
    if os.path.isdir(path):
        return _load_minari(_find_minari_file(path))
    with _open_hdf5(path) as f:
        if "observations" not in f and any(k.startswith("episode_") for k in f.keys()):
            is_minari = True
        else:
            is_minari = False
    return _load_minari(path) if is_minari else _load_d4rl(path)


def _find_minari_file(directory: str) -> str:
    for candidate in (os.path.join(directory, _MINARI_FILE), os.path.join(directory, "data", _MINARI_FILE)):
        if os.path.isfile(candidate):
            return candidate
    try:
        listing = sorted(os.listdir(directory))[:20]
    except OSError:
        listing = []
    raise DatasetError(
        f"{directory}: directory is not a Minari dataset: expected '{_MINARI_FILE}' in it or in its 'data/' "
        f"subdirectory; found {listing}"
    )


@contextlib.contextmanager
def _open_hdf5(path: str) -> Iterator[h5py.File]:
    """``with _open_hdf5(path) as f``: h5py.File read-only, open failures turned into DatasetError."""
    try:
        f = h5py.File(path, "r")
    except OSError as err:  # not hdf5, truncated, permission...
        kind = "not an HDF5 file" if not _has_hdf5_signature(path) else "unreadable or truncated HDF5 file"
        raise DatasetError(f"{path}: {kind} (h5py: {_first_line(err)}); expected an HDF5 file") from None
    try:
        yield f
    finally:
        f.close()


def _has_hdf5_signature(path: str) -> bool:
    try:
        return bool(h5py.is_hdf5(path))
    except OSError:
        return False


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def _read(f: h5py.File | h5py.Group, key: str, where: str) -> np.ndarray:
    """Read one dataset fully, naming the key on any failure."""
    if key not in f:
        found = sorted(f.keys())[:20]
        raise DatasetError(f"{where}: missing key '{_join(f, key)}': expected it in the file; found keys {found}")
    node = f[key]
    if not isinstance(node, h5py.Dataset):
        raise DatasetError(f"{where}: key '{_join(f, key)}': expected an array dataset, got an hdf5 group")
    try:
        return np.asarray(node[()])
    except (OSError, RuntimeError, ValueError) as err:
        raise DatasetError(
            f"{where}: key '{_join(f, key)}': could not read the array (truncated or corrupt file?): "
            f"{_first_line(err)}"
        ) from None


def _join(f: h5py.File | h5py.Group, key: str) -> str:
    name = f.name.strip("/") if isinstance(f, h5py.Group) and not isinstance(f, h5py.File) else ""
    return f"{name}/{key}" if name else key


def _plain(value: Any) -> Any:
    """hdf5 attribute / numpy value -> plain JSON-like Python."""
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value.tolist()] if value.dtype.kind in "SO" else value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _all_keys(f: h5py.File) -> list[str]:
    keys: list[str] = []
    f.visititems(lambda name, node: keys.append(name) if isinstance(node, h5py.Dataset) else None)
    return sorted(keys)


def _env_name_from(attrs: Mapping[str, Any], path: str) -> str | None:
    for key in ("env_name", "dataset_name", "env_id", "env"):
        if isinstance(attrs.get(key), str) and attrs[key]:
            return attrs[key]
    stem = os.path.splitext(os.path.basename(path))[0]
    # D4RL downloads are named like 'hopper_medium_replay-v2.hdf5'; its registry id is 'hopper-medium-replay-v2'.
    return stem.replace("_", "-") if stem else None


def _load_d4rl(path: str) -> OfflineDataset:
    with _open_hdf5(path) as f:
        arrays = {key: _read(f, key, path) for key in D4RL_REQUIRED_KEYS}
        next_obs = _read(f, "next_observations", path) if "next_observations" in f else None
        attrs = {str(k): _plain(v) for k, v in f.attrs.items()}
        try:
            extra = [k for k in _all_keys(f) if k not in D4RL_REQUIRED_KEYS and k != "next_observations"]
        except (OSError, RuntimeError):
            extra = []
    dtypes = {k: str(v.dtype) for k, v in arrays.items()}
    for key in ("observations", "actions"):
        check_rank(arrays[key], 2, path, key)
    for key in ("rewards", "terminals", "timeouts"):
        arrays[key] = _squeeze_column(arrays[key])
        check_rank(arrays[key], 1, path, key)
    check_lengths({**arrays, "next_observations": next_obs}, path)
    source = "generated" if attrs.get("wsts_source") == "generated" else "d4rl-hdf5"
    metadata = {"attrs": attrs, "extra_keys": extra, "dtypes": dtypes}
    return OfflineDataset.from_arrays(
        **arrays, next_observations=next_obs, source=source, path=path,
        env_name=_env_name_from(attrs, path), metadata=metadata,
    )


def _episode_sort_key(name: str) -> tuple[int, str]:
    match = re.fullmatch(r"episode_(\d+)", name)
    return (int(match.group(1)) if match else -1, name)


def _load_minari(path: str) -> OfflineDataset:
    """Concatenate Minari episodes; ``observations [T+1]`` give obs ``[:-1]`` and next_observations ``[1:]``.

    An episode whose last step has neither a termination nor a truncation still ends there (Minari stores
    episodes explicitly): its last step is marked as a timeout and counted in ``metadata['forced_timeouts']``.
    """
    meta_path = os.path.join(os.path.dirname(path), _MINARI_METADATA)
    metadata: dict[str, Any] = {}
    if os.path.isfile(meta_path):
        try:
            with open(meta_path, encoding="utf-8") as fh:
                metadata = json.load(fh)
        except (OSError, json.JSONDecodeError) as err:
            raise DatasetError(f"{meta_path}: unreadable Minari metadata: {_first_line(err)}; expected JSON") from None
        if not isinstance(metadata, dict):
            raise DatasetError(f"{meta_path}: expected a JSON object, got {type(metadata).__name__}")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "next", "act", "rew", "term", "trunc")}
    forced = 0
    with _open_hdf5(path) as f:
        names = sorted((k for k in f.keys() if k.startswith("episode_")), key=_episode_sort_key)
        if not names:
            raise DatasetError(
                f"{path}: missing key 'episode_0': expected Minari groups 'episode_<id>'; found {sorted(f.keys())[:20]}"
            )
        for name in names:
            group = f[name]
            if not isinstance(group, h5py.Group):
                raise DatasetError(f"{path}: key '{name}': expected an hdf5 group of episode arrays")
            if "observations" in group and isinstance(group["observations"], h5py.Group):
                raise DatasetError(
                    f"{path}: key '{name}/observations': expected an array, got a dict observation space (group)"
                )
            ep = {key: _read(group, key, path) for key in MINARI_EPISODE_KEYS}
            obs, act = ep["observations"], ep["actions"]
            check_rank(obs, 2, path, f"{name}/observations")
            check_rank(act, 2, path, f"{name}/actions")
            steps = act.shape[0]
            for key in ("rewards", "terminations", "truncations"):
                ep[key] = _squeeze_column(ep[key])
                check_rank(ep[key], 1, path, f"{name}/{key}")
                if ep[key].shape[0] != steps:
                    raise DatasetError(
                        f"{path}: key '{name}/{key}': unequal lengths: expected {steps} rows like "
                        f"'{name}/actions', got {ep[key].shape[0]}"
                    )
            if obs.shape[0] != steps + 1:
                raise DatasetError(
                    f"{path}: key '{name}/observations': expected {steps + 1} rows (T+1 for T={steps} actions), "
                    f"got {obs.shape[0]}"
                )
            if steps == 0:
                continue
            term = _as_flags(ep["terminations"], path, f"{name}/terminations")
            trunc = _as_flags(ep["truncations"], path, f"{name}/truncations")
            for key, flags in (("terminations", term), ("truncations", trunc)):
                early = np.flatnonzero(flags[:-1])
                if early.size:  # a Minari episode ends at its last step only
                    raise DatasetError(
                        f"{path}: key '{name}/{key}': expected a flag at the episode's last step only "
                        f"(index {steps - 1}), got one at index {int(early[0])}"
                    )
            if not (term[-1] or trunc[-1]):
                trunc = trunc.copy()
                trunc[-1] = True
                forced += 1
            for key, array in (("observations", obs), ("actions", act), ("rewards", ep["rewards"])):
                if np.issubdtype(array.dtype, np.floating):
                    check_finite(array, path, f"{name}/{key}")
            parts["obs"].append(obs[:-1])
            parts["next"].append(obs[1:])
            parts["act"].append(act)
            parts["rew"].append(ep["rewards"])
            parts["term"].append(term)
            parts["trunc"].append(trunc)
    if not parts["obs"]:
        raise DatasetError(f"{path}: key 'episode_*/actions': expected at least one non-empty episode, got none")
    for key, part in (("observations", parts["obs"]), ("actions", parts["act"])):
        widths = sorted({a.shape[1] for a in part})
        if len(widths) > 1:
            raise DatasetError(f"{path}: key 'episode_*/{key}': expected one width across episodes, got {widths}")
    env_name = metadata.get("dataset_id") if isinstance(metadata.get("dataset_id"), str) else None
    meta = {"minari": metadata, "n_minari_episodes": len(parts["obs"]), "forced_timeouts": forced}
    return OfflineDataset.from_arrays(
        np.concatenate(parts["obs"]), np.concatenate(parts["act"]), np.concatenate(parts["rew"]),
        np.concatenate(parts["term"]), np.concatenate(parts["trunc"]), np.concatenate(parts["next"]),
        source="minari", path=path, env_name=env_name or _env_name_from({}, os.path.dirname(os.path.dirname(path))),
        metadata=meta,
    )


# --------------------------------------------------------------------------------------------------------------
# Saving.


def save_d4rl_hdf5(path: str | os.PathLike, dataset: OfflineDataset, attrs: Mapping[str, Any] | None = None) -> str:
    """Write ``dataset`` in the D4RL layout, atomically (temporary file in the same directory, then os.replace).

    Keys written: observations, actions, rewards, terminals, timeouts and next_observations when present.
    File attributes: ``attrs`` plus ``wsts_source`` (the dataset's source) and ``env_name`` when known.
    Returns the path written.
    """
    path = os.fspath(path)
    with atomic_path(path, suffix=".hdf5") as tmp:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("observations", data=dataset.observations)
            f.create_dataset("actions", data=dataset.actions)
            f.create_dataset("rewards", data=dataset.rewards)
            f.create_dataset("terminals", data=dataset.terminals)
            f.create_dataset("timeouts", data=dataset.timeouts)
            if dataset.next_observations is not None:
                f.create_dataset("next_observations", data=dataset.next_observations)
            f.attrs["wsts_source"] = dataset.source
            if dataset.env_name is not None:
                f.attrs["env_name"] = dataset.env_name
            for key, value in (attrs or {}).items():
                f.attrs[str(key)] = value
    return path

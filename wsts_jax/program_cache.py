"""Traced programs kept on disk beside JAX's compilation cache (``jax.export``), so that a warm start neither
traces nor compiles.

JAX's persistent compilation cache saves XLA's compile, but a new process still traces its Python into a program
before it can look the compile up: for ``wsts-jax evaluate`` on a 2-core CPU that is ~19 s of a ~27 s warm start
(the planner inside the rollout, MJX's step and reset). :class:`StoredProgram` wraps a jitted function: the first
call of each argument signature exports it (``jax.export``: the lowered StableHLO plus its calling convention),
serializes it to ``<compilation cache>/exported/``, and runs the exported program; a later process with the same
key finds the file, deserializes it (milliseconds) and runs it, its compile loaded from the compilation cache.

Both paths run the same exported program, so a result does not depend on whether the file was there. The file's
name digests the caller's key, the argument signature, the backend, the versions of jax, jaxlib, flax, MuJoCo and
Brax, and the source of this package: editing the code, upgrading a library or changing a setting makes a new
file, never a stale program. Where no compilation cache is set (``--no-compile-cache``), where a program cannot
be exported (a host callback, a custom call outside jax.export's stable list), or where a file does not load, the
plain jitted function runs instead (the last two say so once).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import os
import pickle
import re
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from wsts_jax.io import write_bytes_atomic

#: Folder under the compilation cache that holds the exported programs.
SUBDIR = "exported"
_PACKAGES = ("jax", "jaxlib", "flax", "mujoco", "mujoco-mjx", "brax")


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
    """sha256 of this package's Python source and the versions of the libraries its programs are traced from."""
    h = hashlib.sha256()
    root = os.path.dirname(os.path.abspath(__file__))
    for base, dirs, files in os.walk(root):
        dirs.sort()
        for name in sorted(f for f in files if f.endswith(".py")):
            path = os.path.join(base, name)
            h.update(os.path.relpath(path, root).encode())
            with open(path, "rb") as f:
                h.update(f.read())
    for package in _PACKAGES:
        try:
            version = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            version = "absent"
        h.update(f"{package}={version};".encode())
    return h.hexdigest()


def programs_dir() -> str | None:
    """``<JAX's compilation cache folder>/exported``, or None when no compilation cache is set."""
    cache = jax.config.jax_compilation_cache_dir
    return os.path.join(cache, SUBDIR) if cache else None


def _signature(leaves: list, in_tree) -> str:
    """The argument signature: the pytree and each leaf's shape and dtype. Object addresses in the pytree's
    printed static data (MJX's ``Contact`` holds wrapped numpy arrays) are left out: they differ between processes,
    while what they hold is fixed by the caller's key."""
    avals = ";".join(f"{np.shape(x)}:{getattr(x, 'dtype', None) or np.asarray(x).dtype}" for x in leaves)
    return f"{re.sub(r' at 0x[0-9a-fA-F]+', '', str(in_tree))}|{avals}"


class StoredProgram:
    """``fn(*args)`` through an exported program stored on disk (see the module docstring).

    Args:
      name: a readable prefix of the file names (e.g. ``"rollout_chunk"``).
      fn: the function; jitted or not, it is traced once per argument signature when no stored program fits.
      key: everything the program depends on that its arguments' shapes do not say (the static settings it
        closes over): any string; its digest goes into the file name.
      log: where the one line goes when a program cannot be exported or a stored one cannot be read.
    """

    def __init__(self, name: str, fn: Callable, key: str, log: Callable[[str], None] = print):
        self.name, self.fn, self.key, self.log = name, fn, key, log
        self._calls: dict[str, tuple[Callable, Any] | None] = {}  # signature -> (flat call, out tree) / None: fn

    def path(self, signature: str, directory: str) -> str:
        digest = hashlib.sha256("\0".join([self.key, signature, jax.default_backend(),
                                           source_digest()]).encode()).hexdigest()
        return os.path.join(directory, f"{self.name}-{digest[:40]}.pkl")

    def __call__(self, *args):
        leaves, in_tree = jax.tree_util.tree_flatten(args)
        signature = _signature(leaves, in_tree)
        if signature not in self._calls:
            self._calls[signature] = self._prepare(leaves, in_tree, signature)
        prepared = self._calls[signature]
        if prepared is None:
            return self.fn(*args)
        call, out_tree = prepared
        return jax.tree_util.tree_unflatten(out_tree, call(*leaves))

    def _prepare(self, leaves: list, in_tree, signature: str) -> tuple[Callable, Any] | None:
        directory = programs_dir()
        if directory is None:
            return None
        path = self.path(signature, directory)
        if os.path.isfile(path):
            try:
                with open(path, "rb") as f:
                    stored = pickle.load(f)
                exported = jax.export.deserialize(stored["exported"])
                return jax.jit(exported.call), stored["out_tree"]
            except Exception as err:  # noqa: BLE001 (a file cut or of another format: export it again)
                self.log(f"[{self.name}] {path}: not readable ({type(err).__name__}: {err}); exporting it again")
        out_tree = []

        def flat(*xs):
            out = self.fn(*jax.tree_util.tree_unflatten(in_tree, list(xs)))
            values, tree = jax.tree_util.tree_flatten(out)
            out_tree.append(tree)
            return values

        try:
            exported = jax.export.export(jax.jit(flat))(*leaves)
            data = exported.serialize()
        except Exception as err:  # noqa: BLE001 (not exportable: the plain jitted function runs)
            self.log(f"[{self.name}] not exported ({type(err).__name__}: {str(err)[:200]}); tracing it each start")
            return None
        write_bytes_atomic(path, pickle.dumps({"exported": data, "out_tree": out_tree[0], "name": self.name,
                                               "jax": jax.__version__}))
        return jax.jit(exported.call), out_tree[0]

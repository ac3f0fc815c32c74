"""Atomic file writes: nothing the project writes is ever seen half written. Also :func:`content_digest`, which
tells one run's inputs (a dataset, a model's parameters) from another's in the files a run writes.

Every writer goes through :func:`atomic_path`: the content is written to a temporary file in the destination's
directory (same filesystem) and renamed over the destination only once complete; on any error the temporary
file is removed and the destination is left as it was.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np

from wsts_jax.errors import InputError


def content_digest(arrays: Iterable[Any]) -> str:
    """A short sha256 of arrays' dtypes, shapes and bytes, in order (16 hex digits)."""
    digest = hashlib.sha256()
    for array in arrays:
        array = np.ascontiguousarray(array)
        digest.update(f"{array.dtype}{array.shape}".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()[:16]


def file_digest(path: str | os.PathLike) -> str:
    """The sha256 of a file's bytes (64 hex digits): what a generated dataset's record names it by."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def fsync_path(path: str) -> None:
    """Flush ``path`` (a file, or a directory's entries) to disk; a no-op where the OS cannot open it so."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # e.g. a directory on Windows
        return
    try:
        os.fsync(fd)
    except OSError:  # some filesystems refuse fsync on a directory
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[str]:
    """Yield a temporary path beside ``path``; on success it is renamed to ``path`` (mode 0644)."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=directory)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o644)  # mkstemp makes the file private; results are meant to be shared
        fsync_path(tmp)
        os.replace(tmp, path)
        fsync_path(directory)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def save_png_atomic(fig: Any, path: str | os.PathLike, **savefig_kwargs: Any) -> str:
    """Write a matplotlib figure to ``path`` as a PNG, atomically (:func:`atomic_path`); ``savefig_kwargs`` go to
    ``fig.savefig`` (``dpi``, ``bbox_inches``). Returns ``path``."""
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", **savefig_kwargs)
    return os.fspath(path)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> str:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
    return os.fspath(path)


def write_text_atomic(path: str | os.PathLike, text: str) -> str:
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    return os.fspath(path)


def write_json_atomic(path: str | os.PathLike, data: Any) -> str:
    return write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True))


def check_writable(path: str) -> None:
    """Fail now, not after minutes of work, if ``path``'s directory cannot be created or written (an InputError
    naming the path)."""
    if os.path.isdir(path):
        raise InputError(f"{path} is a directory; give the file to write")
    directory = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(directory, exist_ok=True)
        with tempfile.TemporaryFile(dir=directory):
            pass
    except OSError as e:
        raise InputError(f"cannot write {path}: {e.strerror or e} (directory {directory})") from None


#: XLA's flag for run-to-run identical GPU results (deterministic scatter-adds, no atomics; ~5% slower for MJX
#: rollouts on an H100). MJX's GPU step is not reproducible without it: two generations of the same dataset
#: differ from the first step on (``benchmarks/check_determinism.sh``). CPU results are reproducible either way.
DETERMINISTIC_XLA_FLAG = "--xla_gpu_deterministic_ops=true"


def request_deterministic_xla() -> bool:
    """Ask XLA for run-to-run deterministic GPU results (:data:`DETERMINISTIC_XLA_FLAG` added to ``XLA_FLAGS``).

    XLA reads its flags when JAX first starts a backend, so this must run before any computation. Returns True
    when the flag is (now) in effect, False when a backend had already started without it or ``XLA_FLAGS``
    already names it otherwise (``--xla_gpu_deterministic_ops=false``: left as the caller set it)."""
    import os

    from jax._src import xla_bridge

    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_gpu_deterministic_ops" in flags:  # the caller's own choice stands
        return DETERMINISTIC_XLA_FLAG in flags.split()
    if xla_bridge.backends_are_initialized():
        return False
    os.environ["XLA_FLAGS"] = (flags + " " + DETERMINISTIC_XLA_FLAG).strip()
    return True

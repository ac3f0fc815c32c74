"""Atomic writes (wsts_jax.io): all or nothing under the final name, and on disk before the rename."""

from __future__ import annotations

import os

import pytest

from wsts_jax import io


def test_atomic_write_replaces_and_leaves_no_temp_file(tmp_path):
    path = tmp_path / "sub" / "result.json"
    io.write_json_atomic(path, {"a": 1})
    io.write_json_atomic(path, {"a": 2})
    assert path.read_text() == '{\n  "a": 2\n}'
    assert os.listdir(path.parent) == ["result.json"]
    assert (os.stat(path).st_mode & 0o777) == 0o644


def test_atomic_write_failure_keeps_old_content(tmp_path):
    path = tmp_path / "result.txt"
    io.write_text_atomic(path, "old")
    with pytest.raises(RuntimeError), io.atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            f.write("half")
        raise RuntimeError("killed mid-write")
    assert path.read_text() == "old"
    assert os.listdir(tmp_path) == ["result.txt"]


def test_atomic_write_fsyncs_content_before_rename_and_directory_after(tmp_path, monkeypatch, fsync_log):
    events, real_replace = fsync_log, os.replace

    def replace(src, dst):
        events.append(("replace", os.path.realpath(src)))
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    io.write_bytes_atomic(tmp_path / "x.bin", b"data")
    tmp = next(path for kind, path in events if kind == "replace")
    assert events == [("fsync", tmp), ("replace", tmp), ("fsync", os.path.realpath(tmp_path))]


def test_request_deterministic_xla_sets_the_flag_only_before_jax_starts(monkeypatch):
    """Before any computation the flag is added to XLA_FLAGS (a fresh process); once a backend has started, the
    request reports False and leaves XLA_FLAGS alone, unless the flag is already there."""
    import subprocess
    import sys

    import jax.numpy as jnp

    from wsts_jax.io import DETERMINISTIC_XLA_FLAG, request_deterministic_xla

    code = ("import os; os.environ['XLA_FLAGS'] = '--xla_force_host_platform_device_count=1'; "
            "from wsts_jax.io import request_deterministic_xla as r; ok = r(); import jax.numpy as jnp; "
            "print(ok, float(jnp.ones(2).sum()), os.environ['XLA_FLAGS'])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[:2] == ["True", "2.0"] and out[2:] == ["--xla_force_host_platform_device_count=1",
                                                      DETERMINISTIC_XLA_FLAG]

    jnp.zeros(1).block_until_ready()  # this process's backend has started
    monkeypatch.setenv("XLA_FLAGS", "")
    assert request_deterministic_xla() is False
    assert __import__("os").environ["XLA_FLAGS"] == ""
    monkeypatch.setenv("XLA_FLAGS", DETERMINISTIC_XLA_FLAG)
    assert request_deterministic_xla() is True

"""Test-session settings.

The suite runs on pytest-xdist workers (``addopts`` in pyproject.toml). On a machine with a GPU, each worker's JAX
would otherwise preallocate most of the card's memory for itself; the workers allocate on demand instead.
"""

import os

import pytest

if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")


@pytest.fixture
def fsync_log(monkeypatch):
    """A list that records, in order, ``("fsync", realpath)`` for every ``os.fsync`` (which still runs); a test
    appends its own events beside them to check what reached the disk before what."""
    events = []
    real_fsync = os.fsync

    def fsync(fd):
        events.append(("fsync", os.path.realpath(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return events

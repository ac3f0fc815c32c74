"""Test-session settings.

The suite runs on pytest-xdist workers (``addopts`` in pyproject.toml). On a machine with a GPU, each worker's JAX
would otherwise preallocate most of the card's memory for itself; the workers allocate on demand instead.
"""

import os

if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

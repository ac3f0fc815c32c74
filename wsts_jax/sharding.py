"""Spreading a batch of independent episodes (or training examples) over devices with ``jax.sharding``.

The MPC evaluation's batch axis (seeds x deltas) is embarrassingly parallel: placing the rollout carry with a
``NamedSharding`` over a 1-D ``("batch",)`` mesh lets ``jit`` partition the whole compiled rollout, with no
collective inside it. Multi-host runs call :func:`initialize_distributed` first (JAX's own runtime, configured by
the usual ``JAX_COORDINATOR_ADDRESS`` / process-id environment or cluster auto-detection).
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from wsts_jax.errors import InputError


def initialize_distributed() -> None:
    """``jax.distributed.initialize()`` when a multi-process run is configured; a no-op otherwise."""
    if os.environ.get("JAX_COORDINATOR_ADDRESS") or os.environ.get("SLURM_NTASKS"):
        jax.distributed.initialize()


def batch_mesh(n_devices: int | None = None) -> Mesh:
    """A 1-D mesh named ``"batch"`` over the first ``n_devices`` devices (default: all, every host)."""
    devices = jax.devices()
    if n_devices is not None:
        if not 1 <= n_devices <= len(devices):
            raise InputError(f"n_devices={n_devices}, but {len(devices)} devices are visible")
        devices = devices[:n_devices]
    return Mesh(np.asarray(devices), ("batch",))


def padded_size(batch: int, mesh: Mesh) -> int:
    """The batch rounded up to a multiple of the mesh size (extra entries are computed and dropped)."""
    n = mesh.devices.size
    return -(-batch // n) * n


def shard_batch(tree: Any, mesh: Mesh) -> Any:
    """Place every leaf's leading (batch) axis across the mesh; the batch must divide evenly."""
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    n = mesh.devices.size

    def place(x):
        if np.ndim(x) == 0 or x.shape[0] % n:
            raise InputError(f"a leaf of shape {np.shape(x)} cannot be split over {n} devices along axis 0")
        return jax.device_put(x, sharding)

    return jax.tree_util.tree_map(place, tree)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Place a tree (e.g. model parameters) fully replicated on every device of the mesh."""
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))

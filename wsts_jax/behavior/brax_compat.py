"""The one place wsts-jax patches JAX for Brax: ``jax.device_put_replicated`` (removed in jax 0.10).

Brax 0.14.2's PPO and SAC trainers call ``jax.device_put_replicated(training_state, devices)`` to put one
copy of the training state on each local device before their ``pmap``-ed epochs; wsts-jax runs Brax's PPO
trainer (SAC runs in ``behavior.sac``, a ``jit`` loop of Brax's parts, none of which calls it). JAX removed that
function; :func:`device_put_replicated` re-creates it from public APIs (a stacked copy per device, sharded one
slice per device along the leading axis), and :func:`brax_jax_compat` installs it on the ``jax`` module for the
duration of a ``with`` block, only if JAX lacks it, removing it again afterwards. Nothing is patched at import
time.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

_NAME = "device_put_replicated"
_AXIS = "replica"


def device_put_replicated(x, devices: Sequence[jax.Device]):
    """``x`` (a pytree) replicated over ``devices``: every leaf ``[...] -> [len(devices), ...]``.

    Slice ``i`` of every leaf lives on ``devices[i]`` (a ``NamedSharding`` over a 1-D mesh of the devices,
    leading axis split), which is the layout ``jax.pmap`` expects for its mapped inputs; the values of every
    slice equal ``x``'s. Leaves keep their dtypes.

    Raises:
      ValueError: ``devices`` is empty.
    """
    devices = list(devices)
    if not devices:
        raise ValueError("device_put_replicated needs at least one device")
    sharding = NamedSharding(Mesh(np.array(devices), (_AXIS,)), PartitionSpec(_AXIS))

    def replicate(leaf):
        leaf = np.asarray(leaf) if not isinstance(leaf, jax.Array) else leaf
        stacked = jax.numpy.broadcast_to(leaf[None], (len(devices), *np.shape(leaf)))  # [n_devices, ...]
        return jax.device_put(stacked, sharding)

    return jax.tree_util.tree_map(replicate, x)


@contextlib.contextmanager
def brax_jax_compat() -> Iterator[bool]:
    """Provide ``jax.device_put_replicated`` inside the block when this JAX lacks it.

    Yields ``True`` when the shim was installed (and is removed on exit), ``False`` when JAX already had the
    function (left untouched).
    """
    if hasattr(jax, _NAME):
        yield False
        return
    setattr(jax, _NAME, device_put_replicated)
    try:
        yield True
    finally:
        if getattr(jax, _NAME, None) is device_put_replicated:
            delattr(jax, _NAME)

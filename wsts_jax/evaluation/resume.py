"""An evaluation's resume state on disk (impure: files): the batched rollout carry after the last finished chunk,
and the JSON that describes it, as one orbax checkpoint.

Layout, for ``--out results/r.json``: ``results/r.json.state/<steps done>/{carry,meta}``, an orbax
``CheckpointManager`` folder. orbax writes a save into a temporary folder and renames it into place once complete,
so a kill mid-save leaves the previous state in force (its leftover temporary folder is removed by the next
run); one state is kept, the older dropped only after the newer is in place. The carry and its metadata are one
checkpoint, so they never come from different chunks.

The carry is stored as the list of its non-empty array leaves (orbax stores no zero-size array; MJX states have
some), restored against a template of the same pytree: its structure, and the leaves left out, come from there.
"""

from __future__ import annotations

import os
import shutil
from typing import Any

import jax
import numpy as np

from wsts_jax.errors import InputError

SUFFIX = ".state"


def state_dir(out: str) -> str:
    """The resume-state folder of the result file ``out``: ``<out>.state``."""
    return out + SUFFIX


def _manager(directory: str):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(max_to_keep=1, enable_async_checkpointing=False,
                                           cleanup_tmp_directories=True)
    return ocp.CheckpointManager(os.path.abspath(directory), options=options, item_names=("carry", "meta"))


def _stored_leaves(tree: Any) -> list[np.ndarray]:
    """The non-empty leaves of ``tree`` as host arrays, in flattening order."""
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(jax.device_get(tree)) if np.size(x)]


def save_state(directory: str, carry: Any, meta: dict, step: int) -> None:
    """Save ``carry`` (a pytree of arrays) and ``meta`` (JSON-able) as the state at ``step`` (steps done, which
    grows from one save to the next), replacing the previous state once this one is complete."""
    import orbax.checkpoint as ocp

    with _manager(directory) as manager:
        manager.save(step, args=ocp.args.Composite(carry=ocp.args.StandardSave(_stored_leaves(carry)),
                                                   meta=ocp.args.JsonSave(meta)))
        manager.wait_until_finished()


def _latest(directory: str):
    """(manager, latest complete step) of ``directory``, or None where it holds no complete state."""
    if not os.path.isdir(directory):
        return None
    manager = _manager(directory)
    step = manager.latest_step()
    if step is None:
        manager.close()
        return None
    return manager, step


def has_state(directory: str) -> bool:
    """Whether ``directory`` holds a complete saved state."""
    found = _latest(directory)
    if found is not None:
        found[0].close()
    return found is not None


def load_meta(directory: str) -> dict | None:
    """The ``meta`` of the latest complete state in ``directory`` (None where there is none), without the carry."""
    import orbax.checkpoint as ocp

    found = _latest(directory)
    if found is None:
        return None
    manager, step = found
    with manager:
        return dict(manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])


def load_carry(directory: str, template: Any) -> Any:
    """The carry of the latest complete state in ``directory``, as host arrays in ``template``'s pytree (its
    zero-size leaves taken from it); an InputError where the saved arrays do not fit ``template``'s."""
    import orbax.checkpoint as ocp

    found = _latest(directory)
    if found is None:
        raise InputError(f"{directory}: no complete saved state")
    manager, step = found
    leaves, treedef = jax.tree_util.tree_flatten(jax.device_get(template))
    stored = [np.asarray(x) for x in leaves if np.size(x)]
    with manager:
        try:
            got = manager.restore(step, args=ocp.args.Composite(carry=ocp.args.StandardRestore(stored)))["carry"]
        except (ValueError, KeyError, TypeError) as err:
            raise InputError(f"{directory}: the saved state does not fit this evaluation's ({err}); delete it to "
                             "start again") from None
    got = iter(got)
    restored = [next(got) if np.size(want) else want for want in leaves]
    for i, (have, want) in enumerate(zip(restored, leaves, strict=True)):
        if np.shape(have) != np.shape(want) or np.asarray(have).dtype != np.asarray(want).dtype:
            raise InputError(f"{directory}: array {i} is {np.asarray(have).dtype}{list(np.shape(have))}, expected "
                             f"{np.asarray(want).dtype}{list(np.shape(want))}; delete it to start again")
    return jax.tree_util.tree_unflatten(treedef, restored)


def clear_state(directory: str) -> None:
    """Remove the state folder (the evaluation it resumes has completed)."""
    shutil.rmtree(directory, ignore_errors=True)

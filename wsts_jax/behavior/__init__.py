"""Behaviour policies and D4RL-style datasets made in the MJX environments.

- :func:`train_behavior_policy`: Brax's PPO, or SAC (``sac.train``: a loop of Brax's parts whose full state is
  saved at every evaluation, so that a run resumes across processes), time-boxed, a snapshot at every evaluation;
  :func:`choose_levels` picks the expert / medium / medium-replay snapshots as D4RL did.
- :func:`generate_dataset` -> ``OfflineDataset`` (one compiled rollout), :func:`write_dataset` (D4RL hdf5 with
  ``infos/*``), :func:`dataset_path` / :func:`cached_dataset` (make a dataset once); :func:`behaviour_policies`
  reads a policy tree (:func:`default_policy_root`: the one shipped in the package) for a dataset kind.
- :func:`evaluate_policy`: mean return over whole episodes, vmapped.
- ``brax_compat.brax_jax_compat``: the ``jax.device_put_replicated`` shim Brax 0.14.2's PPO needs on jax >= 0.10.
"""

import wsts_jax.quiet_mjx  # noqa: F401  (first: before brax imports mujoco.mjx)
from wsts_jax.behavior.brax_compat import brax_jax_compat, device_put_replicated
from wsts_jax.behavior.datasets import (
    KINDS,
    Policy,
    behaviour_policies,
    brax_policy,
    cached_dataset,
    dataset_path,
    default_policy_root,
    generate_dataset,
    policy_from_dir,
    random_policy,
    write_dataset,
)
from wsts_jax.behavior.evaluate import evaluate_policy
from wsts_jax.behavior.policies import PolicyConfig, load_policy, save_policy
from wsts_jax.behavior.train import LevelChoice, Snapshot, TrainResult, choose_levels, train_behavior_policy

__all__ = [
    "KINDS",
    "LevelChoice",
    "Policy",
    "PolicyConfig",
    "Snapshot",
    "TrainResult",
    "behaviour_policies",
    "brax_jax_compat",
    "brax_policy",
    "cached_dataset",
    "choose_levels",
    "dataset_path",
    "default_policy_root",
    "device_put_replicated",
    "evaluate_policy",
    "generate_dataset",
    "load_policy",
    "policy_from_dir",
    "random_policy",
    "save_policy",
    "train_behavior_policy",
    "write_dataset",
]

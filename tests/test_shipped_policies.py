"""The behaviour policies shipped in ``wsts_jax/assets/policies``: they load, fit their env, carry consistent
reference returns, and regenerate a dataset through ``wsts-jax generate`` with nothing but the package."""

from __future__ import annotations

import glob
import json
import os

import jax
import numpy as np
import pytest

from wsts_jax import cli
from wsts_jax.behavior import default_policy_root, load_policy
from wsts_jax.data import load_dataset
from wsts_jax.envs import make_env

ROOT = default_policy_root()
#: The envs whose policies the package ships (benchmarks/RESULTS.md, "Behaviour policies").
SHIPPED = ("hopper", "halfcheetah", "walker2d")


def _record(env_name: str) -> dict:
    return json.load(open(os.path.join(ROOT, env_name, "reference_returns.json")))


@pytest.mark.parametrize("env_name", SHIPPED)
def test_shipped_policy_tree_fits_its_env(env_name):
    record = _record(env_name)
    assert record["env"] == env_name and record["physics"] in ("gym", "gym-fast")
    refs, levels = record["reference_returns"], record["levels"]
    assert refs["random"] == levels["random"]["mean"] and refs["expert"] == levels["expert"]["mean"]
    assert refs["random"] < levels["medium"]["mean"] < refs["expert"]
    assert all(levels[lvl]["n_episodes"] >= 100 for lvl in ("random", "medium", "expert"))
    env = make_env(env_name, record["physics"])
    replay = sorted(glob.glob(os.path.join(ROOT, env_name, "replay", "step_*")))
    assert replay, "medium-replay needs the training snapshots"
    for directory in [os.path.join(ROOT, env_name, "medium"), os.path.join(ROOT, env_name, "expert"), *replay]:
        config, tree, meta = load_policy(directory)
        assert (config.obs_dim, config.act_dim) == (env.obs_dim, env.act_dim), directory
        assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(tree)), directory
        assert "step" in meta


@pytest.mark.parametrize("env_name", SHIPPED)
def test_generate_from_the_shipped_policies(env_name, tmp_path):
    """medium-expert from the shipped policies, in the physics their reference returns were measured in."""
    record = _record(env_name)
    env = make_env(env_name, record["physics"])
    out = str(tmp_path / f"{env_name}-medium-expert.hdf5")
    assert cli.main(["generate", "--env", env_name, "--dataset", "medium-expert", "--n", "40", "--out", out]) == 0
    ds = load_dataset(out)
    assert (ds.n_transitions, ds.obs_dim, ds.act_dim) == (40, env.obs_dim, env.act_dim)
    assert np.all(np.abs(ds.actions) <= 1.0) and np.all(np.isfinite(ds.rewards))
    if env_name == "halfcheetah":
        assert not ds.terminals.any()  # halfcheetah never terminates
    attrs = ds.metadata["attrs"]
    assert attrs["physics"] == record["physics"] and attrs["kind"] == "medium-expert"
    assert attrs["ref_random_return"] == record["reference_returns"]["random"]
    assert attrs["ref_expert_return"] == record["reference_returns"]["expert"]
    rows, names = (json.loads(attrs[k]) for k in ("policy_rows", "policies"))  # lists are stored as JSON text
    assert rows == [20, 20] and len(names) == 2

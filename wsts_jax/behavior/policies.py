"""Behaviour policies as ``act(params, obs, key) -> (action, log_prob)``, and their files on disk.

Three kinds share one calling convention, so one compiled rollout serves them all (written for one
observation; callers vmap):

- **random**: ``action ~ U(low, high)`` per dimension, ``log_prob = -sum(log(high - low))``; params ``None``.
- **brax**: a policy trained by Brax's PPO or SAC (a tanh-Normal MLP after observation normalisation). The
  networks are rebuilt from a :class:`PolicyConfig` with Brax's own factories (``make_ppo_networks`` /
  ``make_sac_networks``); the action is the network's stochastic sample (as D4RL's data were generated) or
  the distribution's mode when ``deterministic``; ``log_prob`` is of the squashed action (tanh log-det-Jacobian
  included), as Brax computes it.
- **linear** (tests): ``action = clip(W obs + b, low, high)``, ``log_prob = 0``.

A saved brax policy is a directory::

    policy.json   {"config": PolicyConfig, "metadata": {...}}
    params/       orbax checkpoint of {"normalizer": {"mean", "std", "summed_variance", "count", "std_eps"},
                                       "policy": <the policy network's flax params>}

(Brax's own ``ppo.checkpoint.load_policy`` fails for default networks; this layout needs no Brax checkpoint
code, and the value network is not kept.)
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wsts_jax.errors import InputError
from wsts_jax.io import write_json_atomic
from wsts_jax.model.checkpoint import load_params, save_params

#: ``act(params, obs [obs_dim], key) -> (action [act_dim] float32, log_prob [] float32)``.
ActFn = Callable[[Any, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]

POLICY_JSON = "policy.json"
PARAMS_DIR = "params"
ALGOS = ("ppo", "sac")
_ACT_CACHE: dict[tuple[str, bool], ActFn] = {}


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Everything needed to rebuild a Brax policy network (JSON-serialisable).

    Attributes:
      algo: ``"ppo"`` or ``"sac"`` (which Brax factory built the network).
      obs_dim: observation size.
      act_dim: action size.
      normalize_observations: whether the network normalises observations with the stored running statistics.
      network: keyword arguments of the Brax factory (``make_ppo_networks`` / ``make_sac_networks``) besides
        sizes and the preprocessor; ``activation`` is a name from ``brax.training.networks.ACTIVATION``.
        Only the policy-side keys matter for inference.
    """

    algo: str
    obs_dim: int
    act_dim: int
    normalize_observations: bool = True
    network: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.algo not in ALGOS:
            raise InputError(f"unknown algo {self.algo!r}; known: {ALGOS}")


def _factory_kwargs(config: PolicyConfig) -> dict:
    from brax.training import networks as brax_networks

    kwargs = dict(config.network)
    for key in ("policy_hidden_layer_sizes", "value_hidden_layer_sizes", "hidden_layer_sizes"):
        if key in kwargs:
            kwargs[key] = tuple(int(v) for v in kwargs[key])
    if "activation" in kwargs:
        name = kwargs["activation"]
        if name not in brax_networks.ACTIVATION:
            raise InputError(f"unknown activation {name!r}; known: {sorted(brax_networks.ACTIVATION)}")
        kwargs["activation"] = brax_networks.ACTIVATION[name]
    return kwargs


def network_factory(config: PolicyConfig) -> Callable:
    """The Brax network factory for ``config.algo`` with ``config.network`` bound (what the trainer is given)."""
    import functools

    if config.algo == "ppo":
        from brax.training.agents.ppo import networks as ppo_networks

        factory = ppo_networks.make_ppo_networks
    else:
        from brax.training.agents.sac import networks as sac_networks

        factory = sac_networks.make_sac_networks
    return functools.partial(factory, **_factory_kwargs(config))


def make_brax_networks(config: PolicyConfig):
    """Brax's ``PPONetworks`` / ``SACNetworks`` for ``config`` (normaliser as the trainer used it)."""
    from brax.training.acme import running_statistics

    normalize = running_statistics.normalize if config.normalize_observations else (lambda x, y: x)
    return network_factory(config)(config.obs_dim, config.act_dim, preprocess_observations_fn=normalize)


def brax_params_to_tree(normalizer, policy_params) -> dict:
    """Brax's ``(RunningStatisticsState, policy params)`` -> a plain dict of numpy arrays (see module doc)."""
    count = normalizer.count
    count = count.to_numpy() if hasattr(count, "to_numpy") else count  # brax's UInt64 counter
    return {
        "normalizer": {
            "mean": np.asarray(normalizer.mean, np.float32),
            "std": np.asarray(normalizer.std, np.float32),
            "summed_variance": np.asarray(normalizer.summed_variance, np.float32),
            "count": np.asarray(count, np.float64),
            "std_eps": np.asarray(normalizer.std_eps, np.float32),
        },
        "policy": jax.tree_util.tree_map(np.asarray, policy_params),
    }


def _normalizer_of(tree: dict):
    from brax.training.acme import running_statistics

    norm = tree["normalizer"]
    return running_statistics.RunningStatisticsState(
        mean=jnp.asarray(norm["mean"]),
        std=jnp.asarray(norm["std"]),
        count=jnp.asarray(norm["count"], jnp.float32),
        summed_variance=jnp.asarray(norm["summed_variance"]),
        std_eps=jnp.asarray(norm["std_eps"]),
    )


def make_brax_act(config: PolicyConfig, deterministic: bool = False) -> ActFn:
    """``act(tree, obs, key)`` for a Brax policy; ``tree`` as :func:`brax_params_to_tree` makes it.

    The same computation as Brax's ``make_inference_fn(...)(params, deterministic)`` (sample before the tanh,
    log-probability with the tanh correction, then squash), written against the networks so PPO and SAC
    policies both return a log-probability. Deterministic actions have ``log_prob = 0``. Equal configs get
    the same function object (snapshots of one run stack into one rollout and share jit compiles).
    """
    cache_key = (json.dumps(dataclasses.asdict(config), sort_keys=True), bool(deterministic))
    if cache_key in _ACT_CACHE:  # one function per network config: shared by snapshots, one jit compile
        return _ACT_CACHE[cache_key]
    nets = make_brax_networks(config)
    dist = nets.parametric_action_distribution

    def act(tree, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        logits = nets.policy_network.apply(_normalizer_of(tree), tree["policy"], obs)
        if deterministic:
            return dist.mode(logits).astype(jnp.float32), jnp.zeros((), jnp.float32)
        raw = dist.sample_no_postprocessing(logits, key)
        log_prob = dist.log_prob(logits, raw)
        return dist.postprocess(raw).astype(jnp.float32), log_prob.astype(jnp.float32)

    _ACT_CACHE[cache_key] = act
    return act


def make_random_act(action_low, action_high) -> ActFn:
    """Uniform random actions in ``[low, high]`` (D4RL's random level); the params argument is ignored."""
    low = jnp.asarray(action_low, jnp.float32)
    high = jnp.asarray(action_high, jnp.float32)
    log_prob = -jnp.sum(jnp.log(high - low))

    def act(params, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        del params, obs
        return jax.random.uniform(key, low.shape, minval=low, maxval=high), log_prob

    return act


def make_linear_act(action_low, action_high) -> ActFn:
    """``clip(W obs + b)`` with ``params = {"w": [act_dim, obs_dim], "b": [act_dim]}`` (deterministic)."""
    low = jnp.asarray(action_low, jnp.float32)
    high = jnp.asarray(action_high, jnp.float32)

    def act(params, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        del key
        return jnp.clip(params["w"] @ obs + params["b"], low, high), jnp.zeros((), jnp.float32)

    return act


# ---- on disk -------------------------------------------------------------------------------------------------
def save_policy(directory: str, config: PolicyConfig, tree: dict, metadata: dict | None = None) -> str:
    """Write ``policy.json`` and the orbax ``params/`` of a brax policy (see the module docstring)."""
    os.makedirs(directory, exist_ok=True)
    save_params(os.path.join(directory, PARAMS_DIR), tree)
    write_json_atomic(
        os.path.join(directory, POLICY_JSON),
        {"config": dataclasses.asdict(config), "metadata": metadata or {}},
    )
    return directory


def load_policy(directory: str) -> tuple[PolicyConfig, dict, dict]:
    """``(config, params tree, metadata)`` of a policy directory written by :func:`save_policy`.

    Raises:
      FileNotFoundError: ``directory`` has no ``policy.json`` or no ``params/``.
      ValueError: ``policy.json`` lacks the config or names an unknown algorithm.
    """
    path = os.path.join(directory, POLICY_JSON)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{directory}: not a policy directory (missing {POLICY_JSON})")
    try:
        with open(path, encoding="utf-8") as f:
            meta = json.load(f)
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict):
        raise InputError(f"{path}: expected a JSON object with a 'config' object (PolicyConfig's fields)")
    fields = {f.name for f in dataclasses.fields(PolicyConfig)}
    unknown = sorted(set(meta["config"]) - fields)
    required = {f.name for f in dataclasses.fields(PolicyConfig)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    missing = sorted(required - set(meta["config"]))
    if unknown or missing:
        raise InputError(f"{path}: key 'config': unknown fields {unknown}, missing fields {missing} "
                         f"(expected a subset of {sorted(fields)})")
    try:
        config = PolicyConfig(**meta["config"])
    except InputError as err:
        raise InputError(f"{path}: key 'config': {err}") from None
    tree = load_params(os.path.join(directory, PARAMS_DIR))
    return config, tree, meta.get("metadata", {})

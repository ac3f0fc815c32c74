"""Frozen configuration dataclasses, one per concern, and named presets.

Every field has a comment; ``wsts_jax.cli`` turns them into ``--help`` text. Presets reproduce the Trajectory
Transformer's D4RL configs (jannerm/trajectory-transformer ``config/offline.py``) and the risk-aversion values of
the WSTS paper (Elbaz et al. 2023, Table 1).
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from typing import Any, Literal

import numpy as np

from wsts_jax.errors import ConfigError, InputError

D4RL_ENVS = ("hopper", "walker2d", "halfcheetah")
D4RL_DATASETS = ("medium", "medium-replay", "medium-expert")


def _check_fields(config: Any, rules: dict[str, tuple[Any, str]]) -> None:
    """Reject a config whose fields break their type hints or ``rules``.

    Checks, per field: ``None`` only where the hint allows it; a ``Literal`` value among its choices; and for
    every ``rules[name] = (predicate, expected)`` that ``predicate(value)`` holds (skipped for ``None``). The
    error names the class, the field, the value and what was expected.
    """
    cls = type(config)
    hints = typing.get_type_hints(cls)
    for field in dataclasses.fields(cls):
        value, hint = getattr(config, field.name), hints[field.name]
        if not isinstance(value, bool | str | tuple | list) and hasattr(value, "item") and np.ndim(value) == 0:
            value = value.item()  # numpy / JAX scalars (a sweep over np.arange) -> plain Python numbers
            object.__setattr__(config, field.name, value)
        named = (cls.__name__, {field.name: value})
        options = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
        if value is None:
            if type(None) not in options:
                raise ConfigError(*named, f"None is not allowed here (expected {hint})")
            continue
        for option in options:
            if typing.get_origin(option) is Literal and value not in typing.get_args(option):
                raise ConfigError(*named, f"expected one of {typing.get_args(option)}")
        if field.name in rules:
            predicate, expected = rules[field.name]
            try:
                ok = predicate(value)
            except TypeError:
                ok = False
            if not ok:
                raise ConfigError(*named, f"expected {expected}")


def _positive_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and x >= 1


def _number(x) -> bool:
    """A finite real number (not a bool)."""
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


_POSITIVE_INT = (_positive_int, "an integer >= 1")
_POSITIVE = (lambda x: _number(x) and x > 0, "a finite number > 0")
_NON_NEGATIVE = (lambda x: _number(x) and x >= 0, "a finite number >= 0")
_DISCOUNT = (lambda x: _number(x) and 0 < x <= 1, "a discount in (0, 1]")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """How offline episodes become token windows."""

    n_bins: int = 100  # bins per transition column (TT: 100)
    discretizer: Literal["quantile", "uniform"] = "quantile"  # TT uses per-column quantiles
    discount: float = 0.99  # gamma of the reward-to-go column
    termination_penalty: float = -100.0  # replaces the reward at true terminals (None-like: 0 disables)
    seq_transitions: int = 10  # transitions per training window (block size = seq_transitions * T - 1)
    max_path_length: int | None = 1000  # TT's: no loss where the input lies at episode step >= this (None: all)
    holdout_fraction: float = 0.05  # fraction of episodes held out for calibration / validation
    seed: int = 0  # seed of the held-out split

    def __post_init__(self):
        _check_fields(self, {"n_bins": _POSITIVE_INT, "discount": _DISCOUNT, "seq_transitions": _POSITIVE_INT,
                             "max_path_length": _POSITIVE_INT,
                             "holdout_fraction": (lambda x: _number(x) and 0 <= x < 1, "a fraction in [0, 1)")})


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The GPT (TT defaults: 4 layers, 4 heads, width 128, dropout 0.1)."""

    obs_dim: int = 11  # observation width (train: the dataset's)
    act_dim: int = 3  # action width (train: the dataset's)
    n_bins: int = 100  # bins per transition column (train: DataConfig.n_bins)
    seq_transitions: int = 10  # the block size is seq_transitions * T - 1 tokens
    n_layer: int = 4  # transformer blocks
    n_head: int = 4  # attention heads per block
    n_embd: int = 128  # model width (TT's args store width per head; import-tt converts)
    dropout: float = 0.1  # embedding, attention and residual dropout
    dtype: Literal["float32", "bfloat16"] = "float32"  # compute dtype; params stay float32

    def __post_init__(self):
        _check_fields(self, {name: _POSITIVE_INT for name in ("obs_dim", "act_dim", "n_bins", "seq_transitions",
                                                              "n_layer", "n_head", "n_embd")}
                      | {"dropout": (lambda x: _number(x) and 0 <= x < 1, "a probability in [0, 1)")})
        if self.n_embd % self.n_head:
            raise ConfigError("ModelConfig", {"n_embd": self.n_embd, "n_head": self.n_head},
                              "the width must be a multiple of the head count")

    @property
    def transition_dim(self) -> int:
        return self.obs_dim + self.act_dim + 2

    @property
    def block_size(self) -> int:
        return self.seq_transitions * self.transition_dim - 1


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optax AdamW training with TT's schedule."""

    batch_size: int = 256  # training windows per optimizer step (over all devices)
    learning_rate: float = 6e-4  # AdamW's peak learning rate
    betas: tuple[float, float] = (0.9, 0.95)  # AdamW's beta1,beta2
    weight_decay: float = 0.1  # applied to matmul kernels only
    grad_clip: float = 1.0  # clip the gradients' global norm to this
    n_epochs: float = 50.0  # epochs of *tokens*; TT: 50 * 1e6 / dataset size (80 for *-medium-replay hop/walk)
    warmup_epochs: float = 1.0  # linear warm-up length in epochs of tokens
    final_epochs: float = 20.0  # cosine decay reaches 10% of the peak at this many epochs of tokens
    final_lr_fraction: float = 0.1  # the cosine decay's floor, as a fraction of the peak rate
    # after final_epochs: TT's formula goes on ("cycle": the cosine rises again, period 2 (final - warm-up) epochs,
    # never below the floor), or the rate holds at the floor ("hold")
    lr_after_final: Literal["cycle", "hold"] = "cycle"
    action_weight: float = 5.0  # loss weight of the action tokens (TT: 5)
    reward_weight: float = 1.0  # loss weight of the reward tokens
    value_weight: float = 1.0  # loss weight of the value (reward-to-go) tokens
    steps_per_call: int = 100  # optimizer steps fused in one compiled lax.scan
    checkpoint_every: int = 1000  # optimizer steps between checkpoints (rounded up to whole calls)
    max_steps: int | None = None  # hard cap on optimizer steps (None: derived from n_epochs)
    seed: int = 42  # seed of the initial weights, the batches and dropout

    def __post_init__(self):
        betas_ok = (lambda b: isinstance(b, tuple | list) and len(b) == 2 and all(_number(x) and 0 <= x < 1 for x in b),
                    "two numbers in [0, 1), e.g. 0.9,0.95")
        _check_fields(self, {"batch_size": _POSITIVE_INT, "learning_rate": _POSITIVE, "betas": betas_ok,
                             "weight_decay": _NON_NEGATIVE, "grad_clip": _POSITIVE, "n_epochs": _POSITIVE,
                             "warmup_epochs": _NON_NEGATIVE, "final_epochs": _POSITIVE,
                             "final_lr_fraction": (lambda x: _number(x) and 0 <= x <= 1, "a fraction in [0, 1]"),
                             "action_weight": _NON_NEGATIVE, "reward_weight": _NON_NEGATIVE,
                             "value_weight": _NON_NEGATIVE, "steps_per_call": _POSITIVE_INT,
                             "checkpoint_every": _POSITIVE_INT, "max_steps": _POSITIVE_INT})


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Beam-search planning (TT's ``beam_plan``) and the WSTS risk-aware filter.

    ``attention`` and ``unroll`` (:data:`PLANNER_COMPUTE_FIELDS`) pick how a plan is computed, not what it is:
    XLA's ``"dot"`` or ``"reduce"`` decode attention, and how far the token loops unroll. They give the same plans
    up to float rounding (tested), so evaluation results record them but neither resuming nor merging tells them apart;
    their speed is in ``benchmarks/RESULTS.md``. ``cache_dtype`` rounds the KV cache and ``compute_dtype`` the
    model's activations and matmuls (a float32-trained model planned in bf16; its weights stay float32), so both
    are settings of the results."""

    method: Literal["embs", "wsts"] = "wsts"  # embs: TT's beam search (EM-BS); wsts: Wall Street Tree Search
    horizon: int = 15  # planning horizon H in transitions
    beam_width: int = 128  # B: beams kept at each step
    n_expand: int = 2  # E: each beam is tiled E times before sampling actions
    cdf_act: float | None = 0.6  # drop the least likely action tokens holding < this mass (None: off)
    k_act: int | None = None  # optional top-k over action tokens
    temperature: float = 1.0  # action-sampling temperature (on top of the calibrated model temperature)
    context_transitions: int = 5  # TT's window: at most this many transitions minus one token
    discount: float = 0.99  # gamma of the planned returns (the model's DataConfig.discount)
    delta: float = 1.0  # WSTS risk aversion; 0 = greedy argmax of the mean
    # WSTS's covariance of the candidates' returns: "diagonal" (the paper's; closed form), "qp" (the same diagonal
    # problem through the full-covariance solver, a cross-check) or "tree" (beyond the paper: candidates that share
    # ancestors share those steps' reward variances, solved on the simplex with the full covariance)
    covariance: Literal["diagonal", "qp", "tree"] = "diagonal"
    # WSTS's risk of a token: its "variance" (the paper's) or its lower "semivariance" E[(y - E y)^2 1{y < E y}]
    # (the paper's future work: only the risk of low returns is penalised), discounted alike
    risk: Literal["variance", "semivariance"] = "variance"
    # which final candidate's first action is executed: the highest mean "mean" (Algorithm 1's C.max(); EM-BS
    # executes this one too) or WSTS's largest portfolio "weight" (this project's rule before the variants issue)
    execute: Literal["mean", "weight"] = "mean"
    cache_dtype: Literal["float32", "bfloat16"] | None = None  # KV-cache storage (none: the compute dtype)
    compute_dtype: Literal["float32", "bfloat16"] | None = None  # model compute while planning (none: the model's)
    attention: Literal["dot", "reduce"] | None = None  # decode kernel (none: backend's)
    unroll: int = 1  # lax.scan unroll of the per-token loops (0: fully unrolled; fewer kernels, longer compile)

    def __post_init__(self):
        _check_fields(self, {"horizon": _POSITIVE_INT, "beam_width": _POSITIVE_INT, "n_expand": _POSITIVE_INT,
                             "cdf_act": (lambda x: _number(x) and 0 < x <= 1, "a probability mass in (0, 1], or none"),
                             "k_act": _POSITIVE_INT, "temperature": _POSITIVE,
                             "context_transitions": _POSITIVE_INT, "discount": _DISCOUNT,
                             "delta": _NON_NEGATIVE,
                             "unroll": (lambda x: _positive_int(x) or (type(x) is int and x == 0),
                                        "an integer >= 0 (0: full)")})


# PlannerConfig fields that choose how a plan is computed, not what it is (see its docstring)
PLANNER_COMPUTE_FIELDS = ("attention", "unroll")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """MPC evaluation of a planner in an MJX environment."""

    env: str = "hopper"  # environment: hopper, walker2d, halfcheetah or toy
    physics: Literal["gym", "gym-fast", "brax"] | None = "gym"  # None: the env's only physics (the toy)
    n_seeds: int = 15  # episodes, one per seed (seeds seed .. seed + n_seeds - 1)
    max_steps: int = 1000  # environment steps per episode at most (D4RL: 1000)
    chunk_steps: int = 50  # env steps per compiled chunk (progress, partial results and resume points follow each)
    seed: int = 0  # the first episode's seed (an episode's keys come from its seed alone)

    def __post_init__(self):
        _check_fields(self, {"n_seeds": _POSITIVE_INT, "max_steps": _POSITIVE_INT,
                             "chunk_steps": _POSITIVE_INT})


# --------------------------------------------------------------------------------------------------------------
# Presets.

#: TT planning overrides per dataset (ANCHORS section 2); anything not listed uses PlannerConfig's defaults.
_TT_PLAN_OVERRIDES: dict[str, dict[str, Any]] = {
    "halfcheetah-medium": dict(horizon=5, beam_width=32),
    "halfcheetah-medium-replay": dict(horizon=5, beam_width=32),
    "halfcheetah-medium-expert": dict(horizon=15, beam_width=32),
    "walker2d-medium-expert": dict(horizon=5, beam_width=128),
    "walker2d-medium-replay": dict(horizon=20, beam_width=32, k_act=40, cdf_act=None),
}

#: WSTS risk aversion per dataset (Elbaz et al. 2023, Table 1).
WSTS_DELTA: dict[str, float] = {
    "halfcheetah-medium-replay": 1.0,
    "hopper-medium-replay": 2.0,
    "walker2d-medium-replay": 2.0,
    "halfcheetah-medium": 0.1,
    "hopper-medium": 0.5,
    "walker2d-medium": 1.0,
    "halfcheetah-medium-expert": 0.1,
    "hopper-medium-expert": 0.1,
    "walker2d-medium-expert": 0.1,
}

#: The paper's Table 1 (D4RL Gym-MuJoCo v2, normalized score x100, mean and standard error over 15 seeds, one TT
#: model for both planners): dataset -> ((EM-BS mean, s.e.), (WSTS mean, s.e.)) at ``WSTS_DELTA``'s delta.
PAPER_TABLE1: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "halfcheetah-medium-replay": ((41.9, 2.5), (44.8, 0.3)),
    "hopper-medium-replay": ((91.5, 3.6), (94.2, 2.6)),
    "walker2d-medium-replay": ((82.6, 6.9), (86.1, 3.8)),
    "halfcheetah-medium": ((46.9, 0.4), (47.6, 0.2)),
    "hopper-medium": ((67.4, 2.9), (67.0, 4.7)),
    "walker2d-medium": ((79.0, 2.8), (82.1, 0.8)),
    "halfcheetah-medium-expert": ((95.0, 0.2), (94.4, 0.3)),
    "hopper-medium-expert": ((110.0, 2.7), (111.0, 1.6)),
    "walker2d-medium-expert": ((101.9, 6.8), (107.0, 1.5)),
}

#: D4RL's dataset sizes (transitions in its -v2 files), per env where they differ: TT's epoch rule
#: (:func:`train_preset`) and the default size of a generated dataset (``wsts-jax generate --n``).
D4RL_SIZES: dict[str, int | dict[str, int]] = {
    "random": 1_000_000,
    "medium": 1_000_000,
    "medium-replay": {"hopper": 402_000, "walker2d": 302_000, "halfcheetah": 202_000},
    "medium-expert": 2_000_000,
    "expert": 1_000_000,
}

_OBS_ACT = {"hopper": (11, 3), "walker2d": (17, 6), "halfcheetah": (17, 6)}


#: Dtypes a model's floating parameters may be stored in (``TrainedModel.save(params_dtype=...)``,
#: ``wsts-jax train --params-dtype``).
PARAMS_DTYPES = ("float32", "bfloat16", "float16")


def split_dataset_name(name: str) -> tuple[str, str]:
    """``'hopper-medium-replay'`` -> ``('hopper', 'medium-replay')``; a clear error for anything else."""
    name = name.removesuffix("-v2")
    for env in D4RL_ENVS:
        if name.startswith(env + "-"):
            kind = name[len(env) + 1 :]
            if kind in D4RL_DATASETS:
                return env, kind
    raise InputError(
        f"unknown dataset preset {name!r}: expected '<env>-<dataset>' with env in {D4RL_ENVS} "
        f"and dataset in {D4RL_DATASETS}"
    )


def d4rl_size(env: str, kind: str) -> int:
    """Transitions in D4RL's ``<env>-<kind>-v2`` dataset (:data:`D4RL_SIZES`); an InputError where D4RL has no such
    dataset (an env of its own, such as the toy, has a size for the kinds whose size is the same for every env)."""
    size = D4RL_SIZES.get(kind)
    if isinstance(size, dict):
        size = size.get(env)
    if size is None:
        raise InputError(f"D4RL has no {env}-{kind} dataset, so no default size for it: give the number of "
                         "transitions (generate --n)")
    return size


def env_of_dataset(name: str | None) -> str | None:
    """The env a dataset name belongs to (``hopper-medium``, D4RL's file stem ``hopper_medium_replay-v2``, a Minari
    id ``mujoco/hopper/medium-v0``, the demo's ``toy-mixed``): one of :data:`D4RL_ENVS` or ``"toy"``, None where
    the name says none."""
    name = str(name or "").replace("_", "-")
    parts = [name, *name.split("/")]
    return next((e for e in (*D4RL_ENVS, "toy") for part in parts if part == e or part.startswith(e + "-")), None)


def planner_preset(name: str, method: Literal["embs", "wsts"] = "wsts") -> PlannerConfig:
    """TT's planning config for a D4RL dataset, with the paper's delta for WSTS."""
    env, _ = split_dataset_name(name)
    key = name.removesuffix("-v2")
    return PlannerConfig(method=method, delta=WSTS_DELTA[key], **_TT_PLAN_OVERRIDES.get(key, {}))


def model_preset(name: str) -> ModelConfig:
    env, _ = split_dataset_name(name)
    obs_dim, act_dim = _OBS_ACT[env]
    return ModelConfig(obs_dim=obs_dim, act_dim=act_dim)


def train_preset(name: str) -> TrainConfig:
    """TT's epoch rule: 50 * 1e6 / dataset size epochs (80 for hopper/walker2d medium-replay)."""
    env, kind = split_dataset_name(name)
    size = d4rl_size(env, kind)
    scale = 80.0 if (kind == "medium-replay" and env in ("hopper", "walker2d")) else 50.0
    return TrainConfig(n_epochs=scale * 1e6 / size)


# --------------------------------------------------------------------------------------------------------------
# JSON round trip (checkpoints store configs as JSON, never pickles).


def to_dict(config: Any) -> dict[str, Any]:
    return dataclasses.asdict(config)


def from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Build a config from a dict, naming unknown keys instead of ignoring them."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise InputError(f"{cls.__name__}: unknown keys {unknown}; expected a subset of {sorted(names)}")
    kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
    return cls(**kwargs)


def json_changes(before: Any, after: Any, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """Where two JSON trees (e.g. stored configs) differ: ``(dotted path, before, after)`` per differing leaf,
    recursing into dicts only, keys sorted."""
    if isinstance(before, dict) and isinstance(after, dict):
        return [change for k in sorted(set(before) | set(after))
                for change in json_changes(before.get(k), after.get(k), f"{prefix}{k}.")]
    return [] if before == after else [(prefix[:-1], before, after)]


def dumps(config: Any) -> str:
    return json.dumps(to_dict(config), indent=2, sort_keys=True)

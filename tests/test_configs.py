"""Configs reject bad values at construction, naming the class, the field, the value and what was expected."""

import dataclasses

import pytest

from wsts_jax.configs import DataConfig, EvalConfig, ModelConfig, PlannerConfig, TrainConfig, from_dict, to_dict

BAD = [
    (EvalConfig, {"chunk_steps": 0}, r"EvalConfig.chunk_steps = 0: expected an integer >= 1"),
    (EvalConfig, {"n_seeds": -1}, r"EvalConfig.n_seeds = -1"),
    (EvalConfig, {"max_steps": 0}, r"EvalConfig.max_steps = 0"),
    (EvalConfig, {"physics": "mujoco"}, r"physics = 'mujoco': expected one of \('gym', 'gym-fast', 'brax'\)"),
    (PlannerConfig, {"covariance": "bogus"}, r"covariance = 'bogus': expected one of"),
    (PlannerConfig, {"temperature": 0.0}, r"temperature = 0.0: expected a finite number > 0"),
    (PlannerConfig, {"cdf_act": 1.5}, r"cdf_act = 1.5: expected a probability mass in \(0, 1\]"),
    (PlannerConfig, {"delta": -1.0}, r"delta = -1.0: expected a finite number >= 0"),
    (PlannerConfig, {"beam_width": 2.5}, r"beam_width = 2.5: expected an integer >= 1"),
    (PlannerConfig, {"horizon": None}, r"horizon = None: None is not allowed"),
    (ModelConfig, {"dtype": "float16"}, r"dtype = 'float16': expected one of \('float32', 'bfloat16'\)"),
    (ModelConfig, {"n_head": 3, "n_embd": 8}, r"n_embd = 8 and ModelConfig.n_head = 3: the width must be a multiple"),
    (ModelConfig, {"dropout": 1.0}, r"dropout = 1.0"),
    (TrainConfig, {"batch_size": 0}, r"batch_size = 0"),
    (TrainConfig, {"max_steps": -1}, r"max_steps = -1"),
    (TrainConfig, {"betas": (0.9,)}, r"betas = \(0.9,\): expected two numbers"),
    (TrainConfig, {"learning_rate": None}, r"learning_rate = None: None is not allowed"),
    (DataConfig, {"holdout_fraction": 1.0}, r"holdout_fraction = 1.0"),
    (DataConfig, {"discretizer": "kmeans"}, r"discretizer = 'kmeans'"),
]


@pytest.mark.parametrize("cls, fields, message", BAD)
def test_bad_values_are_named(cls, fields, message):
    with pytest.raises(ValueError, match=message):
        cls(**fields)
    with pytest.raises(ValueError, match=message):  # replace() and from_dict() go through the same check
        dataclasses.replace(cls(), **fields)


def test_numpy_and_jax_scalars_become_python_numbers():
    import jax.numpy as jnp
    import numpy as np

    cfg = PlannerConfig(beam_width=np.int64(32), horizon=jnp.int32(5), delta=np.float32(0.5))
    assert (cfg.beam_width, cfg.horizon, cfg.delta) == (32, 5, 0.5)
    assert type(cfg.beam_width) is int and type(cfg.delta) is float
    assert from_dict(PlannerConfig, to_dict(cfg)) == cfg
    for bad, message in (({"delta": float("inf")}, "finite"), ({"delta": True}, "delta = True"),
                         ({"cdf_act": "0.5"}, "cdf_act = '0.5'")):
        with pytest.raises(ValueError, match=message):
            PlannerConfig(**bad)


def test_defaults_and_optional_fields_are_accepted():
    for cls in (DataConfig, ModelConfig, TrainConfig, PlannerConfig, EvalConfig):
        assert from_dict(cls, to_dict(cls())) == cls()
    PlannerConfig(cdf_act=None, k_act=None, delta=0.0)
    TrainConfig(max_steps=None)
    EvalConfig(env="toy", physics=None)


def test_one_table_of_d4rl_sizes():
    """D4RL's sizes come from one table: TT's epoch rule (train presets) and generate's default size read it."""
    from wsts_jax.configs import d4rl_size, train_preset
    from wsts_jax.errors import InputError

    assert d4rl_size("hopper", "medium-replay") == 402_000 and d4rl_size("halfcheetah", "medium-replay") == 202_000
    assert d4rl_size("walker2d", "medium-expert") == 2_000_000 and d4rl_size("toy", "random") == 1_000_000
    hopper_replay = d4rl_size("hopper", "medium-replay")
    assert train_preset("hopper-medium-replay").n_epochs == pytest.approx(80 * 1e6 / hopper_replay)
    assert train_preset("halfcheetah-medium").n_epochs == pytest.approx(50 * 1e6 / d4rl_size("halfcheetah", "medium"))
    with pytest.raises(InputError, match="no toy-medium-replay dataset"):
        d4rl_size("toy", "medium-replay")

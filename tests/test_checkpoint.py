"""Model directories stored with rounded parameters (``TrainedModel.save(params_dtype=...)``, issue 33: committed
models in half the bytes): the stored floats are of that dtype, the loaded model computes in float32 with exactly
the rounded values, and a bad ``params_dtype`` is refused naming the file and the key."""

from __future__ import annotations

import json
import os

import jax
import ml_dtypes
import numpy as np
import pytest

from tests.test_rollout import toy_model
from wsts_jax.errors import InputError
from wsts_jax.model.checkpoint import MODEL_JSON, PARAMS_DIR, load_model, load_params


def test_a_model_stored_in_bfloat16_loads_as_its_rounded_float32_self(tmp_path):
    model = toy_model()
    model.save(str(tmp_path / "m"), params_dtype="bfloat16")
    stored = load_params(str(tmp_path / "m" / PARAMS_DIR))
    assert {np.asarray(x).dtype for x in jax.tree.leaves(stored)} == {np.dtype(ml_dtypes.bfloat16)}
    assert json.load(open(tmp_path / "m" / MODEL_JSON))["params_dtype"] == "bfloat16"
    loaded = load_model(str(tmp_path / "m"))
    rounded = jax.tree.map(lambda x: np.asarray(x).astype(ml_dtypes.bfloat16).astype(np.float32), model.params)
    for got, want in zip(jax.tree.leaves(loaded.params), jax.tree.leaves(rounded), strict=True):
        assert np.asarray(got).dtype == np.float32
        np.testing.assert_array_equal(got, want)
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(rounded), jax.tree.leaves(model.params),
                                                          strict=True))  # the rounding did change values
    tokens = np.random.default_rng(0).integers(0, 10, size=(2, 9))
    np.testing.assert_allclose(loaded.logits(tokens), model.logits(tokens), atol=0.05)
    # a plain save stores float32 and no params_dtype
    model.save(str(tmp_path / "f"))
    assert "params_dtype" not in json.load(open(tmp_path / "f" / MODEL_JSON))


def test_a_bad_params_dtype_is_named(tmp_path):
    model = toy_model()
    with pytest.raises(ValueError, match="params_dtype 'int8'"):
        model.save(str(tmp_path / "x"), params_dtype="int8")
    model.save(str(tmp_path / "m"), params_dtype="bfloat16")
    path = os.path.join(tmp_path, "m", MODEL_JSON)
    meta = json.load(open(path))
    meta["params_dtype"] = "float8"
    json.dump(meta, open(path, "w"))
    with pytest.raises(InputError, match=r"model.json: key 'params_dtype': expected one of .*'float8'"):
        load_model(str(tmp_path / "m"))


def test_train_exports_the_rounded_model_and_calibrates_it(tmp_path):
    from tests.test_training import TINY_DATA, TINY_MODEL, learnable_dataset
    from wsts_jax.configs import TrainConfig
    from wsts_jax.training.loop import train

    cfg = TrainConfig(batch_size=16, n_epochs=2, warmup_epochs=1, final_epochs=1, steps_per_call=10, max_steps=20)
    out = str(tmp_path / "run")
    model = train(learnable_dataset(), out, TINY_DATA, TINY_MODEL, cfg, progress=False, log=lambda *_: None,
                  params_dtype="bfloat16")
    for x in jax.tree.leaves(model.params):  # bf16 values held as float32
        assert np.asarray(x).dtype == np.float32
        np.testing.assert_array_equal(x, np.asarray(x).astype(ml_dtypes.bfloat16).astype(np.float32))
    loaded = load_model(out)
    for a, b in zip(jax.tree.leaves(loaded.params), jax.tree.leaves(model.params), strict=True):
        np.testing.assert_array_equal(a, b)
    calib = json.load(open(os.path.join(out, "calibration.json")))
    assert calib["params_dtype"] == "bfloat16" and loaded.temperature == pytest.approx(calib["temperature"])
    assert abs(calib["nll_after_float32"] - calib["nll_after"]) < 0.05 * calib["nll_after"]

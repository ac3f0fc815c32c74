"""A trained model on disk: weights (orbax), configuration and calibration (JSON), discretizer (npz + JSON).

Layout of a model directory::

    model.json          {"model": ModelConfig, "temperature": float, "metadata": {...}, "params_dtype": ...}
    discretizer.npz     bin edges [T, N + 1]      (+ discretizer.json)
    params/             orbax checkpoint of the parameter tree

``train`` writes this layout (plus its resumable ``train_state/``), ``import-tt`` writes the same, and every
command that needs a model reads it with :func:`load_model`. Nothing is pickled.

``params_dtype`` (optional, e.g. ``"bfloat16"``): the floating parameters are stored rounded to it, half the bytes
of float32 for a model that must travel or be committed; :func:`load_model` reads them back as float32, so the
loaded model is the rounded one, computing as any other.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wsts_jax.configs import PARAMS_DTYPES, ModelConfig, from_dict, to_dict
from wsts_jax.data.discretizer import Discretizer
from wsts_jax.errors import InputError
from wsts_jax.io import fsync_path, write_json_atomic
from wsts_jax.model.gpt import GPT, init_params, layout_of
from wsts_jax.types import TokenLayout

MODEL_JSON = "model.json"
PARAMS_DIR = "params"


def save_params(directory: str, params) -> None:
    """Save a parameter tree to ``directory`` atomically: written beside it (``<directory>.tmp``), then renamed
    into place. An older checkpoint there is first moved aside to ``<directory>.old`` and deleted only once the
    new one is in place, and the renames are flushed to disk first (the parent directory's ``fsync``), so a kill,
    or a crash of the machine, at any point leaves one complete checkpoint (:func:`load_params` falls back to
    ``.old`` when ``directory`` itself is missing)."""
    import orbax.checkpoint as ocp

    directory = os.path.abspath(directory)
    tmp, old = directory + ".tmp", directory + ".old"
    if os.path.exists(tmp):
        shutil.rmtree(tmp)
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(tmp, jax.tree_util.tree_map(np.asarray, params))
    checkpointer.wait_until_finished()
    if os.path.exists(directory):
        if os.path.exists(old):
            shutil.rmtree(old)
        os.replace(directory, old)
    os.replace(tmp, directory)
    fsync_path(os.path.dirname(directory))  # the renames reach the disk before the old checkpoint is deleted
    if os.path.exists(old):
        shutil.rmtree(old)


def load_params(directory: str):
    """The parameter tree :func:`save_params` wrote to ``directory`` (or, if a re-save was cut between its two
    renames, the previous one it had moved to ``<directory>.old``)."""
    import orbax.checkpoint as ocp

    directory = os.path.abspath(directory)
    if not os.path.isdir(directory) and os.path.isdir(directory + ".old"):
        directory += ".old"
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"{directory}: no parameter checkpoint (expected an orbax directory)")
    return ocp.StandardCheckpointer().restore(directory)


def check_params(config: ModelConfig, params, where: str) -> None:
    """Raise :class:`InputError` unless ``params`` has exactly the tree and shapes ``config`` makes, naming
    ``where`` (the checkpoint), the first differing parameter and both shapes."""
    expected = jax.eval_shape(lambda: init_params(config, jax.random.PRNGKey(0)))
    flat_expected = {jax.tree_util.keystr(k): v.shape for k, v in jax.tree_util.tree_leaves_with_path(expected)}
    try:
        flat_got = {jax.tree_util.keystr(k): np.shape(v) for k, v in jax.tree_util.tree_leaves_with_path(params)}
    except Exception as err:  # not a tree of arrays at all
        raise InputError(f"{where}: not a parameter tree ({err})") from None
    missing = sorted(set(flat_expected) - set(flat_got))
    extra = sorted(set(flat_got) - set(flat_expected))
    if missing or extra:
        raise InputError(f"{where}: the parameters do not match the model config {config}: missing "
                         f"{missing[:5]}{' ...' if len(missing) > 5 else ''}, unexpected "
                         f"{extra[:5]}{' ...' if len(extra) > 5 else ''}")
    for key, shape in flat_expected.items():
        if tuple(flat_got[key]) != tuple(shape):
            raise InputError(f"{where}: parameter {key} has shape {list(flat_got[key])}, but the model config "
                             f"expects {list(shape)} ({config})")


def round_params(params, dtype: str | None):
    """``params`` with every floating leaf rounded to ``dtype`` and back to float32 (numpy): the values a model
    stored with ``params_dtype=dtype`` loads with. ``None``: unchanged."""
    if dtype is None:
        return params
    if dtype not in PARAMS_DTYPES:
        raise ValueError(f"params_dtype {dtype!r}: expected one of {list(PARAMS_DTYPES)}")
    return jax.tree_util.tree_map(lambda x: _cast_float(x, dtype).astype(np.float32)
                                  if jnp.issubdtype(np.asarray(x).dtype, jnp.floating) else x, params)


def _cast_float(x, dtype: str) -> np.ndarray:
    x = np.asarray(x)
    return x.astype(jnp.dtype(dtype)) if jnp.issubdtype(x.dtype, jnp.floating) else x


@dataclasses.dataclass(frozen=True)
class TrainedModel:
    """A GPT with its discretizer and calibrated temperature, ready for the planners.

    ``logits(tokens)`` takes raw per-column bin ids ``[batch, length]`` (``0 .. n_bins``, ``n_bins`` = stop,
    ``length <= block_size``, positions counted from a transition-aligned start) and returns the *raw* logits
    ``[batch, length, n_bins + 1]`` (no temperature); the planners divide by ``temperature`` themselves.
    """

    config: ModelConfig
    params: Any
    discretizer: Discretizer
    temperature: float = 1.0
    metadata: dict = dataclasses.field(default_factory=dict)

    @property
    def layout(self) -> TokenLayout:
        return layout_of(self.config)

    @property
    def value_discount(self) -> float | None:
        """The discount the value (reward-to-go) column was trained with, where the model records it:
        ``metadata["value_discount"]`` (``wsts-jax train``) or TT's ``discount`` arg (``wsts-jax import-tt``)."""
        if "value_discount" in self.metadata:
            return float(self.metadata["value_discount"])
        tt_args = self.metadata.get("tt_args") or {}
        return float(tt_args["discount"]) if "discount" in tt_args else None

    def logits(self, tokens) -> jax.Array:
        tokens = jnp.asarray(tokens, jnp.int32)
        if tokens.ndim != 2:
            raise InputError(f"tokens must be [batch, length], got shape {tokens.shape}")
        if tokens.shape[1] > self.config.block_size:
            raise InputError(f"length {tokens.shape[1]} exceeds the block size {self.config.block_size}")
        if tokens.size and (int(tokens.min()) < 0 or int(tokens.max()) > self.config.n_bins):
            raise InputError(f"token ids must lie in 0..{self.config.n_bins} (the last is the stop token)")
        return _forward(self.config, self.params, tokens)

    def save(self, directory: str, params_dtype: str | None = None) -> str:
        """Write the model directory (module docstring); ``params_dtype`` stores the floating parameters rounded
        to that dtype (e.g. ``"bfloat16"``)."""
        os.makedirs(directory, exist_ok=True)
        self.discretizer.save(directory)
        params = self.params
        if params_dtype is not None:
            if params_dtype not in PARAMS_DTYPES:
                raise ValueError(f"params_dtype {params_dtype!r}: expected one of {list(PARAMS_DTYPES)}")
            params = jax.tree_util.tree_map(lambda x: _cast_float(x, params_dtype), params)
        save_params(os.path.join(directory, PARAMS_DIR), params)
        meta = {"model": to_dict(self.config), "temperature": float(self.temperature), "metadata": self.metadata}
        if params_dtype is not None:
            meta["params_dtype"] = str(jnp.dtype(params_dtype))
        write_json_atomic(os.path.join(directory, MODEL_JSON), meta)
        return directory


@functools.lru_cache(maxsize=8)
def _jitted_forward(config: ModelConfig):
    """One compiled full forward per (hashable, frozen) model config."""
    model = GPT(config)
    return jax.jit(lambda p, t: model.apply({"params": p}, t))


def _forward(config: ModelConfig, params, tokens):
    return _jitted_forward(config)(params, tokens)


def read_model_json(directory: str) -> dict:
    """``<directory>/model.json``, checked (a JSON object with a ``model`` object, a numeric ``temperature`` and
    an optional ``metadata`` object), without touching the weights; errors name the file."""
    path = os.path.join(directory, MODEL_JSON)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{directory}: not a wsts-jax model directory (missing {MODEL_JSON})")
    try:
        with open(path, encoding="utf-8") as f:
            meta = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: not valid JSON ({err}); expected the {MODEL_JSON} that train or import-tt "
                         "writes") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    for key in ("model", "temperature"):
        if key not in meta:
            raise InputError(f"{path}: missing key {key!r}")
    expected = {"model": (dict, "an object"), "temperature": (int | float, "a number"), "metadata": (dict, "an object")}
    for key, (kind, name) in expected.items():
        if key in meta and (not isinstance(meta[key], kind) or isinstance(meta[key], bool)):
            raise InputError(f"{path}: key {key!r}: expected {name}, got {meta[key]!r}")
    if meta.get("params_dtype", "float32") not in PARAMS_DTYPES:
        raise InputError(f"{path}: key 'params_dtype': expected one of {list(PARAMS_DTYPES)}, got "
                         f"{meta['params_dtype']!r}")
    return meta


def load_model(directory: str) -> TrainedModel:
    """Load a model directory written by ``train`` or ``import-tt`` (see the module docstring)."""
    meta = read_model_json(directory)
    try:
        config = from_dict(ModelConfig, meta["model"])
    except InputError as err:
        raise InputError(f"{os.path.join(directory, MODEL_JSON)}: key 'model': {err}") from None
    discretizer = Discretizer.load(directory)
    if discretizer.transition_dim != config.transition_dim or discretizer.n_bins != config.n_bins:
        raise InputError(f"{directory}: discretizer is [{discretizer.transition_dim} columns, {discretizer.n_bins} "
                         f"bins] but the model expects [{config.transition_dim}, {config.n_bins}]")
    params = load_params(os.path.join(directory, PARAMS_DIR))
    check_params(config, params, f"{directory} ({MODEL_JSON} + {PARAMS_DIR}/)")
    if meta.get("params_dtype") is not None:  # stored rounded: computed with as float32, as trained
        params = jax.tree_util.tree_map(lambda x: _cast_float(x, "float32"), params)
    return TrainedModel(config=config, params=params, discretizer=discretizer,
                        temperature=float(meta["temperature"]), metadata=meta.get("metadata", {}))

"""Import the Trajectory Transformer's released PyTorch checkpoints as native wsts-jax model directories.

A TT release directory (``logs/<dataset>/gpt/pretrained/``) holds ``state_<epoch>.pt`` (a PyTorch state_dict),
``args.json`` (the training arguments) and pickled config objects, which are *not* read here (they need TT's own
classes). :func:`import_tt` reads ``args.json`` and one state_dict (``torch.load(weights_only=True)``), checks
every key and shape against the :class:`~wsts_jax.configs.ModelConfig` the arguments imply, checks each
``attn.mask`` buffer against :func:`wsts_jax.model.gpt.attention_mask`, converts the weights to the Flax tree of
:class:`wsts_jax.model.gpt.GPT`, refits the discretizer from the user's D4RL hdf5 file and writes a model
directory with :meth:`TrainedModel.save` (temperature 1.0: TT's models are used uncalibrated).

Weight mapping (``D`` width = ``args.n_embd * args.n_head``, ``T`` transition dim, ``N`` bins, ``S`` block size)::

    tok_emb.weight              [N*T+1, D]   -> tok_emb/embedding    [N*T+1, D]
    pos_emb                     [1, S, D]    -> pos_emb              [S, D]
    blocks.i.ln{1,2}.weight     [D]          -> block_i/ln{1,2}/scale
    blocks.i.ln{1,2}.bias       [D]          -> block_i/ln{1,2}/bias
    blocks.i.attn.{query,key,value,proj}.weight [D, D] (out, in) -> block_i/{...}/kernel [D, D] (in, out)
    blocks.i.attn.{query,key,value,proj}.bias   [D]              -> block_i/{...}/bias
    blocks.i.mlp.0.{weight [4D, D], bias [4D]} -> block_i/fc/{kernel [D, 4D], bias}
    blocks.i.mlp.2.{weight [D, 4D], bias [D]}  -> block_i/fc_out/{kernel [4D, D], bias}
    blocks.i.attn.mask          [1, 1, S, S] buffer: checked, not imported
    ln_f.{weight, bias}         [D]          -> ln_f/{scale, bias}
    head.weight                 [T, N+1, D]  -> head                 [T, D, N+1]

Discretizer refit (TT ``trajectory/datasets/sequence.py`` + ``d4rl.py``, replicated by
:func:`tt_discretizer_episodes`): TT fits its ``QuantileDiscretizer`` on ``joined_raw``, the *flat* rows
``[obs, act, penalised reward, value]`` of the loaded transitions -- not on the padded, segmented array, so
neither the zero rows after an episode's end nor the ``sequence_length - 1`` extra padding rows are seen. Two
details of TT's loader differ from :func:`wsts_jax.data.episodes_from_config` on the raw file and are replicated
here: ``qlearning_dataset_with_timeouts`` loops over ``range(n - 1)`` and so drops the file's *last* row, and
TT's ``segment`` keeps a trailing segment with no terminal/timeout flag as an episode (its values do not
bootstrap), which our episode code would drop; we keep it by flagging its last row as a timeout (a timeout neither
penalises nor bootstraps, which is exactly TT's treatment). The edge rule is TT's current ``discretization.py``
(every ``ceil(n/N)``-th sorted value plus the max, :func:`wsts_jax.data.discretizer.quantile_edges`); TT's first
public commit used ``sort(x)[linspace(0, n-1, N+1).astype(int)]`` instead (thresholds shifted by up to one sorted
index), and a release does not record which rule trained it; TT's own ``plan.py`` refits with the code it runs.
Remaining differences: TT sorts float64 rows, we sort float32 (the cast is monotonic, so the edges are the float32
of TT's edges), and TT pads episodes to ``max_path_length = 1000`` (longer ones crash TT; we accept them).

``torch`` is only imported inside functions (``pip install "wsts-jax[torch]"``).
"""

from __future__ import annotations

import glob
import json
import os
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from wsts_jax.configs import DataConfig, ModelConfig
from wsts_jax.data.dataset import OfflineDataset, load_dataset
from wsts_jax.data.discretizer import Discretizer
from wsts_jax.data.episodes import Episodes, episodes_from_config
from wsts_jax.errors import InputError
from wsts_jax.model.checkpoint import TrainedModel, check_params, load_model
from wsts_jax.model.gpt import attention_mask, layout_of

ARGS_JSON = "args.json"
_STATE_RE = re.compile(r"^state_(\d+)\.pt$")
#: args.json keys the import needs (TT's ``scripts/train.py`` arguments).
REQUIRED_ARGS = ("N", "n_layer", "n_head", "n_embd", "discount", "subsampled_sequence_length", "termination_penalty")
_ATTN_LINEARS = ("query", "key", "value", "proj")
_MLP_LINEARS = (("mlp.0", "fc"), ("mlp.2", "fc_out"))


# --------------------------------------------------------------------------------------------------------------
# Reading a release directory.


def require_torch():
    """The ``torch`` module, or an ImportError that says how to install the optional extra."""
    try:
        import torch
    except ImportError as err:
        raise ImportError(
            "import-tt needs PyTorch to read TT's state_<epoch>.pt files: pip install 'wsts-jax[torch]' "
            "(the CPU wheel is enough)"
        ) from err
    return torch


def read_tt_args(checkpoint_dir: str) -> dict[str, Any]:
    """``args.json`` of a TT release as a dict; ValueError naming missing keys, unsupported settings."""
    path = os.path.join(checkpoint_dir, ARGS_JSON)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{checkpoint_dir}: no {ARGS_JSON} (expected a TT 'gpt/pretrained' directory)")
    with open(path) as f:
        args = json.load(f)
    missing = [k for k in REQUIRED_ARGS if k not in args]
    if missing:
        raise InputError(f"{path}: missing keys {missing}; a TT training args.json has {list(REQUIRED_ARGS)}")
    if int(args.get("step", 1)) != 1:
        raise InputError(f"{path}: step = {args['step']}: only models trained on consecutive transitions "
                         "(step 1, TT's default) can plan")
    if args.get("discretizer", "QuantileDiscretizer") != "QuantileDiscretizer":
        raise InputError(f"{path}: discretizer {args['discretizer']!r}: only QuantileDiscretizer is supported")
    return args


def state_epochs(checkpoint_dir: str) -> list[int]:
    """Sorted epochs of the ``state_<epoch>.pt`` files in ``checkpoint_dir``."""
    names = (os.path.basename(p) for p in glob.glob(os.path.join(checkpoint_dir, "state_*.pt")))
    return sorted(int(m.group(1)) for m in map(_STATE_RE.match, names) if m)


def find_state_file(checkpoint_dir: str, epoch: int | None = None) -> tuple[str, int]:
    """``(path, epoch)`` of ``state_<epoch>.pt``: the given epoch, else the newest (TT's 'latest')."""
    epochs = state_epochs(checkpoint_dir)
    if not epochs:
        raise FileNotFoundError(f"{checkpoint_dir}: no state_<epoch>.pt file")
    if epoch is None:
        epoch = epochs[-1]
    elif epoch not in epochs:
        raise FileNotFoundError(f"{checkpoint_dir}: no state_{epoch}.pt; available epochs {epochs}")
    return os.path.join(checkpoint_dir, f"state_{epoch}.pt"), int(epoch)


def load_state_dict(path: str) -> dict[str, np.ndarray]:
    """A PyTorch state_dict file -> ``{key: float32 numpy array}`` (``weights_only``: no pickled code runs)."""
    torch = require_torch()
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, Mapping):
        raise InputError(f"{path}: expected a state_dict (a mapping of tensors), got {type(state).__name__}")
    return {str(k): v.detach().cpu().to(torch.float32).numpy() for k, v in state.items()}


# --------------------------------------------------------------------------------------------------------------
# Configs implied by args.json.


def model_config_from_args(args: Mapping[str, Any], obs_dim: int, act_dim: int) -> ModelConfig:
    """TT args -> ModelConfig; TT's ``n_embd`` is the width *per head*, the model width is ``n_embd * n_head``."""
    n_head = int(args["n_head"])
    return ModelConfig(
        obs_dim=int(obs_dim),
        act_dim=int(act_dim),
        n_bins=int(args["N"]),
        seq_transitions=int(args["subsampled_sequence_length"]),
        n_layer=int(args["n_layer"]),
        n_head=n_head,
        n_embd=int(args["n_embd"]) * n_head,
        dropout=float(args.get("embd_pdrop", 0.1)),
    )


def data_config_from_args(args: Mapping[str, Any]) -> DataConfig:
    """TT args -> DataConfig (bins, discount, penalty; a None penalty becomes 0.0 = off)."""
    penalty = args["termination_penalty"]
    return DataConfig(
        n_bins=int(args["N"]),
        discount=float(args["discount"]),
        termination_penalty=0.0 if penalty is None else float(penalty),
        seq_transitions=int(args["subsampled_sequence_length"]),
    )


# --------------------------------------------------------------------------------------------------------------
# Checks and conversion of the state_dict.


def expected_tt_shapes(config: ModelConfig) -> dict[str, tuple[int, ...]]:
    """Every key of TT's ``GPT.state_dict()`` for ``config`` with its shape (mask buffers included)."""
    layout = layout_of(config)
    d, s = config.n_embd, config.block_size
    shapes: dict[str, tuple[int, ...]] = {
        "tok_emb.weight": (layout.vocab_size, d),
        "pos_emb": (1, s, d),
        "ln_f.weight": (d,),
        "ln_f.bias": (d,),
        "head.weight": (layout.transition_dim, layout.n_classes, d),
    }
    for i in range(config.n_layer):
        p = f"blocks.{i}."
        for ln in ("ln1", "ln2"):
            shapes[p + ln + ".weight"] = (d,)
            shapes[p + ln + ".bias"] = (d,)
        for name in _ATTN_LINEARS:
            shapes[p + f"attn.{name}.weight"] = (d, d)
            shapes[p + f"attn.{name}.bias"] = (d,)
        shapes[p + "attn.mask"] = (1, 1, s, s)
        shapes[p + "mlp.0.weight"] = (4 * d, d)
        shapes[p + "mlp.0.bias"] = (4 * d,)
        shapes[p + "mlp.2.weight"] = (d, 4 * d)
        shapes[p + "mlp.2.bias"] = (d,)
    return shapes


def check_state_dict(state: Mapping[str, np.ndarray], config: ModelConfig, where: str = "state_dict") -> None:
    """ValueError unless ``state`` has exactly the keys and shapes of :func:`expected_tt_shapes`.

    The message names missing and unexpected keys, or the key with the expected and the found shape.
    """
    expected = expected_tt_shapes(config)
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise InputError(f"{where}: keys do not match a TT GPT with {_describe(config)}: "
                         f"missing keys {missing}, unexpected keys {unexpected}")
    for key, shape in expected.items():
        got = tuple(state[key].shape)
        if got != shape:
            raise InputError(f"{where}: key '{key}': expected shape {list(shape)} for {_describe(config)}, "
                             f"got {list(got)}")


def check_attention_masks(state: Mapping[str, np.ndarray], config: ModelConfig, where: str = "state_dict") -> None:
    """ValueError unless every ``blocks.i.attn.mask [1, 1, S, S]`` equals our mask (causal, value columns hidden).

    TT's buffer holds 1 where a key is visible and 0 where it is masked.
    """
    ours = np.asarray(attention_mask(layout_of(config), config.block_size, config.block_size))  # [S, S] bool
    for i in range(config.n_layer):
        key = f"blocks.{i}.attn.mask"
        theirs = state[key][0, 0] != 0  # [S, S]
        if not np.array_equal(theirs, ours):
            bad = np.argwhere(theirs != ours)
            q, k = (int(x) for x in bad[0])
            raise InputError(
                f"{where}: key '{key}': the attention mask differs from ours (causal, every value column "
                f"{layout_of(config).value_col} mod {config.transition_dim} hidden) at {len(bad)} entries, first "
                f"at query {q}, key {k}: TT's buffer says {'visible' if theirs[q, k] else 'hidden'}"
            )


def convert_state_dict(state: Mapping[str, np.ndarray], config: ModelConfig) -> dict[str, Any]:
    """TT state_dict (checked) -> the Flax parameter tree of :class:`~wsts_jax.model.gpt.GPT` (float32 numpy).

    Linear weights ``[out, in]`` become kernels ``[in, out]``; ``head [T, N+1, D] -> [T, D, N+1]``;
    ``pos_emb [1, S, D] -> [S, D]``.
    """
    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    dense = lambda prefix: {"kernel": f32(state[prefix + ".weight"].T), "bias": f32(state[prefix + ".bias"])}  # noqa: E731
    norm = lambda prefix: {"scale": f32(state[prefix + ".weight"]), "bias": f32(state[prefix + ".bias"])}  # noqa: E731
    params: dict[str, Any] = {
        "tok_emb": {"embedding": f32(state["tok_emb.weight"])},
        "pos_emb": f32(state["pos_emb"][0]),  # [1, S, D] -> [S, D]
        "ln_f": norm("ln_f"),
        "head": f32(np.transpose(state["head.weight"], (0, 2, 1))),  # [T, N+1, D] -> [T, D, N+1]
    }
    for i in range(config.n_layer):
        p = f"blocks.{i}."
        block = {"ln1": norm(p + "ln1"), "ln2": norm(p + "ln2")}
        block.update({name: dense(p + "attn." + name) for name in _ATTN_LINEARS})
        block.update({ours: dense(p + theirs) for theirs, ours in _MLP_LINEARS})
        params[f"block_{i}"] = block
    return params


def _describe(config: ModelConfig) -> str:
    return (f"T {config.transition_dim} (obs {config.obs_dim}, act {config.act_dim}), N {config.n_bins}, "
            f"width {config.n_embd}, {config.n_layer} layers, block {config.block_size}")


# --------------------------------------------------------------------------------------------------------------
# The discretizer, refitted as TT does at load time.


def tt_loaded_dataset(dataset: OfflineDataset, termination_penalty: float | None) -> OfflineDataset:
    """The transitions TT's loader keeps, as a dataset our episode code splits exactly as TT's ``segment``.

    * ``qlearning_dataset_with_timeouts`` keeps rows ``0 .. n-2`` (the last row of the file is dropped);
    * TT keeps a trailing segment without terminal/timeout: flagging the last kept row as a timeout makes our
      code keep it too, with no penalty and no bootstrap (TT's treatment);
    * a penalty of exactly 0 (TT: reward := 0 at terminals; ours: 0 = off) is applied here.
    Result: ``n - 1`` rows, ``[n - 1, obs_dim]`` etc.
    """
    n = dataset.n_transitions - 1
    if n < 1:
        raise InputError(f"{dataset.where}: {dataset.n_transitions} transition(s); TT's loader drops the last row, "
                         "so at least 2 are needed")
    rewards = dataset.rewards[:n].copy()
    terminals = dataset.terminals[:n]
    if termination_penalty is not None and float(termination_penalty) == 0.0:
        rewards[terminals] = 0.0
    timeouts = dataset.timeouts[:n].copy()
    timeouts[-1] = True  # end the trailing segment (if any) as TT's segment() does
    return OfflineDataset.from_arrays(
        dataset.observations[:n], dataset.actions[:n], rewards, terminals, timeouts,
        source=dataset.source, path=dataset.path, env_name=dataset.env_name, metadata=dataset.metadata)


def tt_discretizer_episodes(dataset: OfflineDataset, args: Mapping[str, Any]) -> Episodes:
    """Episodes whose ``rows [n - 1, T]`` are TT's ``joined_raw``: the rows its discretizer is fitted on."""
    data_config = data_config_from_args(args)
    return episodes_from_config(tt_loaded_dataset(dataset, args["termination_penalty"]), data_config)


def fit_tt_discretizer(dataset: OfflineDataset, args: Mapping[str, Any]) -> Discretizer:
    """TT's quantile discretizer ``edges [T, N+1]`` refitted on ``dataset`` with the args' N, discount, penalty."""
    rows = tt_discretizer_episodes(dataset, args).rows
    return Discretizer.fit_quantile(rows, int(args["N"]))


# --------------------------------------------------------------------------------------------------------------
# The import.


def import_tt(checkpoint_dir: str, dataset_path: str, out_dir: str, epoch: int | None = None) -> TrainedModel:
    """Convert a TT release directory plus its D4RL hdf5 into a wsts-jax model directory at ``out_dir``.

    Args:
      checkpoint_dir: TT's ``logs/<dataset>/gpt/pretrained`` (``args.json`` + ``state_<epoch>.pt``).
      dataset_path: the D4RL hdf5 file the model was trained on (the discretizer is refitted from it).
      out_dir: where to write the model directory (``model.json``, ``discretizer.*``, ``params/``).
      epoch: which ``state_<epoch>.pt``; None takes the newest.

    Returns:
      the model as read back by :func:`wsts_jax.model.checkpoint.load_model` from ``out_dir``: ``logits(tokens)``
      on raw ids ``[B, L]`` equal TT's ``GPT(tokens)[0]`` ``[B, L, N+1]`` to float32 rounding.

    Raises:
      ImportError without torch; FileNotFoundError for a missing file/epoch; ValueError for a key, shape, mask or
      args.json mismatch (the message names the key and both shapes).
    """
    args = read_tt_args(checkpoint_dir)
    state_path, epoch = find_state_file(checkpoint_dir, epoch)
    dataset = load_dataset(dataset_path)
    config = model_config_from_args(args, dataset.obs_dim, dataset.act_dim)
    state = load_state_dict(state_path)
    check_state_dict(state, config, where=state_path)
    check_attention_masks(state, config, where=state_path)
    params = convert_state_dict(state, config)
    check_params(config, params, f"{state_path} (converted to the Flax GPT)")
    discretizer = fit_tt_discretizer(dataset, args)
    metadata = {
        "imported": True,
        "source": "trajectory-transformer",
        "checkpoint_dir": os.path.abspath(checkpoint_dir),
        "state_file": os.path.basename(state_path),
        "epoch": epoch,
        "tt_dataset": args.get("dataset"),
        "dataset_path": os.path.abspath(dataset_path),
        "discretizer_rows": int(dataset.n_transitions - 1),
        "discretizer_rule": "TT joined_raw (last file row dropped, trailing segment kept); ceil(n/N) quantiles",
        "temperature": "uncalibrated (TT's models are used at temperature 1)",
        "tt_args": {k: args[k] for k in REQUIRED_ARGS},
    }
    model = TrainedModel(config=config, params=params, discretizer=discretizer, temperature=1.0, metadata=metadata)
    model.save(out_dir)
    return load_model(out_dir)

"""Pure training pieces: TT's loss, the Optax AdamW chain with TT's schedule, and a scanned train step.

Nothing here touches the host: ``train_steps`` runs many optimizer steps in one compiled ``lax.scan``,
sampling its batches on device from a :class:`~wsts_jax.data.windows.TokenStore`.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import optax
from flax import struct

from wsts_jax.configs import ModelConfig, TrainConfig
from wsts_jax.data.windows import TokenStore, sample_batch
from wsts_jax.model.gpt import GPT, layout_of


@struct.dataclass
class TrainState:
    """Everything a resumed run needs.

    Attributes:
      step: ``[]`` int32 optimizer steps taken.
      params: model parameters.
      opt_state: Optax state.
      key: PRNG key for batches and dropout.
    """

    step: jax.Array
    params: dict
    opt_state: optax.OptState
    key: jax.Array


# ---- schedule -------------------------------------------------------------------------------------------------


def schedule_steps(config: TrainConfig, n_windows: int) -> tuple[int, int, int]:
    """(warm-up steps, decay-end steps, total steps) from TT's token counts.

    TT counts ``batch * block_size`` tokens per step; one epoch of tokens is ``n_windows * block_size``, so an
    epoch is ``n_windows / batch`` steps whatever the block size.
    """
    steps_per_epoch = max(1.0, n_windows / config.batch_size)
    warmup = max(1, round(config.warmup_epochs * steps_per_epoch))
    final = max(warmup + 1, round(config.final_epochs * steps_per_epoch))
    total = max(1, math.ceil(config.n_epochs * steps_per_epoch))
    if config.max_steps is not None:
        total = min(total, config.max_steps)
    return warmup, final, total


def learning_rate_schedule(config: TrainConfig, n_windows: int) -> optax.Schedule:
    """Linear warm-up over one epoch of tokens, cosine decay to ``final_lr_fraction`` at ``final_epochs``.

    Past ``final_epochs``, ``lr_after_final="cycle"`` (the default) is TT's own formula
    ``max(floor, 0.5 (1 + cos(pi progress)))`` with ``progress`` unclipped (minGPT's schedule, which TT runs for
    more epochs than its decay): the rate rises again, back to the peak at ``2 final - warm-up`` epochs, and so on.
    ``"hold"`` keeps it at the floor instead.
    """
    warmup, final, _ = schedule_steps(config, n_windows)
    peak, floor = config.learning_rate, config.final_lr_fraction
    cycle = config.lr_after_final == "cycle"

    def schedule(step):
        step = jnp.asarray(step, jnp.float32)
        warm = step / warmup
        progress = (step - warmup) / (final - warmup)
        progress = jnp.maximum(progress, 0.0) if cycle else jnp.clip(progress, 0.0, 1.0)
        cosine = jnp.maximum(floor, 0.5 * (1.0 + jnp.cos(jnp.pi * progress)))
        return peak * jnp.where(step < warmup, warm, cosine)

    return schedule


def decay_mask(params) -> dict:
    """Weight decay on matmul weights only (Dense kernels and the per-column heads), as TT's optimizer groups."""

    def is_matmul(path, leaf):
        name = path[-1].key if hasattr(path[-1], "key") else str(path[-1])
        return name in ("kernel", "head")

    return jax.tree_util.tree_map_with_path(is_matmul, params)


def make_optimizer(config: TrainConfig, n_windows: int) -> optax.GradientTransformation:
    return optax.chain(
        optax.clip_by_global_norm(config.grad_clip),
        optax.adamw(learning_rate_schedule(config, n_windows), b1=config.betas[0], b2=config.betas[1],
                    weight_decay=config.weight_decay, mask=decay_mask),
    )


# ---- loss ----------------------------------------------------------------------------------------------------


def column_weights(model_config: ModelConfig, train_config: TrainConfig) -> jax.Array:
    """Loss weight of every transition column ``[T]``: observation 1, action 5, reward 1, value 1 (TT)."""
    lay = layout_of(model_config)
    w = jnp.ones((lay.transition_dim,), jnp.float32)
    w = w.at[lay.act_slice].set(train_config.action_weight)
    return w.at[lay.reward_col].set(train_config.reward_weight).at[lay.value_col].set(train_config.value_weight)


def token_loss(logits: jax.Array, targets: jax.Array, weights: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """TT's loss: column-weighted cross-entropy times the loss mask, averaged over all positions (masked ones
    count as zeros, as TT's ``(loss * mask).mean()``; stop tokens are ordinary targets).

    logits ``[B, L, K]``, targets ``[B, L]``, weights ``[T]``, mask ``[B, L]`` bool (``None``: all ones); target
    position ``p`` holds column ``(p + 1) mod T`` of its window.
    """
    ce = optax.softmax_cross_entropy_with_integer_labels(logits, targets)  # [B, L]
    columns = (jnp.arange(targets.shape[-1]) + 1) % weights.shape[0]
    weighted = ce * weights[columns]
    return jnp.mean(weighted if mask is None else jnp.where(mask, weighted, 0.0))


def loss_fn(params, model: GPT, inputs, targets, mask, weights, dropout_key, deterministic: bool = False):
    logits = model.apply({"params": params}, inputs, deterministic=deterministic, rngs={"dropout": dropout_key})
    return token_loss(logits, targets, weights, mask)


# ---- steps ---------------------------------------------------------------------------------------------------


def train_step(state: TrainState, store: TokenStore, model: GPT, tx: optax.GradientTransformation,
               weights: jax.Array, batch_size: int, batch_sharding=None) -> tuple[TrainState, dict]:
    """One optimizer step on a batch sampled on device. Returns (state, metrics).

    ``batch_sharding``: a ``NamedSharding`` splitting the batch axis over a device mesh (data parallelism: the
    compiler partitions the forward/backward and all-reduces the gradients); None on one device.
    """
    key, key_batch, key_dropout = jax.random.split(state.key, 3)
    inputs, targets, mask = sample_batch(store, key_batch, batch_size)
    if batch_sharding is not None:
        inputs, targets, mask = jax.lax.with_sharding_constraint((inputs, targets, mask), batch_sharding)
    loss, grads = jax.value_and_grad(loss_fn)(state.params, model, inputs, targets, mask, weights, key_dropout)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {"train/loss": loss, "train/grad_norm": optax.global_norm(grads)}
    return TrainState(step=state.step + 1, params=params, opt_state=opt_state, key=key), metrics


def train_steps(state: TrainState, store: TokenStore, model: GPT, tx: optax.GradientTransformation,
                weights: jax.Array, batch_size: int, n_steps: int, batch_sharding=None) -> tuple[TrainState, dict]:
    """``n_steps`` train steps in one ``lax.scan``; metrics are averaged over them."""

    def body(state, _):
        return train_step(state, store, model, tx, weights, batch_size, batch_sharding)

    state, metrics = jax.lax.scan(body, state, None, length=n_steps)
    return state, jax.tree_util.tree_map(jnp.mean, metrics)


def eval_loss(params, model: GPT, inputs: jax.Array, targets: jax.Array, mask: jax.Array,
              weights: jax.Array) -> jax.Array:
    """Deterministic (no dropout) loss on fixed windows (``inputs, targets, mask`` of ``gather_windows``)."""
    return loss_fn(params, model, inputs, targets, mask, weights, jax.random.PRNGKey(0), deterministic=True)


def init_train_state(params, tx: optax.GradientTransformation, key: jax.Array) -> TrainState:
    return TrainState(step=jnp.asarray(0, jnp.int32), params=params, opt_state=tx.init(params), key=key)

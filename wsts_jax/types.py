"""Shared types: the token layout of a transition and the planner protocol.

A transition is one row ``[obs (obs_dim), action (act_dim), reward, value]`` of ``T = obs_dim + act_dim + 2``
columns. Each column is discretized into ``n_bins`` bins; the raw token of column ``d`` is its bin id in
``0 .. n_bins - 1``, and ``n_bins`` itself is the shared stop token that pads a window after an episode's end.

The GPT sees *model ids*: ``d * n_bins + bin`` for an ordinary token of column ``d``, and ``n_bins * T`` for
the stop token (one id shared by all columns), so the embedding table has ``n_bins * T + 1`` rows.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class TokenLayout:
    """Owns the layout of one transition row; every index into a row goes through it.

    Attributes:
      obs_dim: observation size.
      act_dim: action size.
      n_bins: bins per column (TT: 100). The raw stop token is ``n_bins``.
    """

    obs_dim: int
    act_dim: int
    n_bins: int = 100

    def __post_init__(self):
        for name in ("obs_dim", "act_dim", "n_bins"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"TokenLayout.{name} must be a positive int, got {value!r}")

    # ---- columns -------------------------------------------------------------------------------------------
    @property
    def transition_dim(self) -> int:
        """T: columns in one transition row."""
        return self.obs_dim + self.act_dim + 2

    @property
    def obs_slice(self) -> slice:
        return slice(0, self.obs_dim)

    @property
    def act_slice(self) -> slice:
        return slice(self.obs_dim, self.obs_dim + self.act_dim)

    @property
    def reward_col(self) -> int:
        return self.obs_dim + self.act_dim

    @property
    def value_col(self) -> int:
        return self.obs_dim + self.act_dim + 1

    # ---- vocabulary ----------------------------------------------------------------------------------------
    @property
    def stop_token(self) -> int:
        """Raw stop token (one past the last bin), shared by all columns."""
        return self.n_bins

    @property
    def n_classes(self) -> int:
        """Classes per output head: the bins plus the stop token."""
        return self.n_bins + 1

    @property
    def vocab_size(self) -> int:
        """Rows of the embedding table: ``n_bins * T`` offset ids plus one shared stop id."""
        return self.n_bins * self.transition_dim + 1

    @property
    def context_value_bin(self) -> int:
        """Raw value token written into real past transitions of a planning context.

        TT discretizes a huge placeholder value there, which lands in the top bin; the value column is hidden
        from every query, so only the token's own position (as a query) ever sees it.
        """
        return self.n_bins - 1

    def column_of(self, position: jax.Array | np.ndarray | int) -> Any:
        """Column index of a token position counted from a transition-aligned window start."""
        return position % self.transition_dim

    def is_value_position(self, position: jax.Array | np.ndarray) -> Any:
        """True where a position (counted from an aligned window start) holds a value token."""
        return self.column_of(position) == self.value_col

    def to_model_ids(self, tokens: jax.Array, start_position: int | jax.Array = 0) -> jax.Array:
        """Raw per-column bin ids ``[..., L]`` -> model ids ``[..., L]`` (per-column offsets, shared stop id).

        ``start_position`` is the position of ``tokens[..., 0]`` within an aligned window.
        """
        length = tokens.shape[-1]
        columns = self.column_of(jnp.arange(length) + start_position)
        offset = tokens + columns * self.n_bins
        return jnp.where(tokens == self.stop_token, self.n_bins * self.transition_dim, offset)

    def max_window(self, context_transitions: int) -> int:
        """TT's window: at most ``context_transitions * T - 1`` tokens are fed to the model."""
        return context_transitions * self.transition_dim - 1


class Planner(Protocol):
    """``plan(params, context, key) -> (action, info)`` for one environment; callers vmap it."""

    def __call__(self, params: Any, context: Any, key: jax.Array) -> tuple[jax.Array, Any]: ...

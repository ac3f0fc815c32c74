"""Device-resident token store and pure-jnp window sampling for training.

Layout of ``TokenStore.tokens [R, T]``: for each episode in order, its ``L_e`` rows of raw bin ids followed by
``seq_transitions - 1`` rows of the stop token (``n_bins``), so
``R = sum_e (L_e + seq_transitions - 1)``. A window is ``seq_transitions`` consecutive rows starting at one of
``starts [S]`` = every real step of every episode (``S = sum_e L_e``); a window that runs past its episode's end
therefore reads stop rows, never the next episode.

A window flattened row-major is ``L = seq_transitions * T`` tokens; the model is trained on
``inputs = window[:-1]`` and ``targets = window[1:]`` (``L - 1`` tokens each, TT's block size), with a loss mask
``[L - 1]`` over the inputs' rows (TT's ``DiscretizedDataset``): ``loss_rows`` marks the store rows at episode step
``< max_path_length``, so the stop padding after an episode of ``max_path_length`` steps (a 1000-step timeout)
is no target, except the first stop token, whose input is the episode's last token, as in TT. Stop padding after
a shorter episode stays in the loss.

TT starts a window at every step but an episode's last (``range(length - 1)``); here the last step starts one too
(its real transition, then stop rows), so each episode has one window more.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from wsts_jax.data.discretizer import Discretizer
from wsts_jax.data.episodes import Episodes


@struct.dataclass
class TokenStore:
    """Attributes:
    tokens: ``[R, T]`` uint8 (n_bins <= 255) or int32 raw bin ids; stop rows hold ``n_bins``.
    starts: ``[S] int32`` row index of every valid window start.
    seq_transitions: static, rows per window.
    n_bins: static, N (the stop token's value).
    loss_rows: ``[R] bool`` whether a row's tokens, as inputs, count in the loss (episode step
      ``< max_path_length``); ``None``: all rows count.
    """

    tokens: jax.Array
    starts: jax.Array
    seq_transitions: int = struct.field(pytree_node=False)
    n_bins: int = struct.field(pytree_node=False)
    loss_rows: jax.Array | None = None

    @property
    def transition_dim(self) -> int:
        return int(self.tokens.shape[1])

    @property
    def n_windows(self) -> int:
        """S: number of valid window starts."""
        return int(self.starts.shape[0])

    @property
    def window_tokens(self) -> int:
        """L = seq_transitions * T (the model sees L - 1)."""
        return self.seq_transitions * self.transition_dim

    @property
    def stop_token(self) -> int:
        return self.n_bins


def store_layout(lengths: np.ndarray, seq_transitions: int) -> tuple[np.ndarray, np.ndarray]:
    """``(episode_offsets [n_ep], window_starts [S])`` of the store rows for episodes of ``lengths``."""
    lengths = np.asarray(lengths, np.int64)
    padded = lengths + seq_transitions - 1
    offsets = np.concatenate([[0], np.cumsum(padded)[:-1]]).astype(np.int64)
    return offsets, _ranges(offsets, lengths)


def _ranges(firsts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(first, first + length)`` for each pair, ``[sum(lengths)] int64``."""
    lengths = np.asarray(lengths, np.int64)
    begin = np.cumsum(lengths) - lengths  # where each range starts in the output
    return np.arange(int(lengths.sum()), dtype=np.int64) + np.repeat(np.asarray(firsts, np.int64) - begin, lengths)


def build_store_tokens(
    episode_tokens: np.ndarray, lengths: np.ndarray, seq_transitions: int, n_bins: int
) -> tuple[np.ndarray, np.ndarray]:
    """Host-side layout: ``(tokens [R, T], starts [S])`` from concatenated episode tokens ``[N, T]``."""
    if seq_transitions < 1:
        raise ValueError(f"seq_transitions must be >= 1, got {seq_transitions}")
    lengths = np.asarray(lengths, np.int64)
    dtype = np.uint8 if n_bins <= np.iinfo(np.uint8).max else np.int32
    offsets, starts = store_layout(lengths, seq_transitions)
    n_rows = int(lengths.sum() + lengths.size * (seq_transitions - 1))
    tokens = np.full((n_rows, episode_tokens.shape[1]), n_bins, dtype)
    # Row r of episode e (0 <= r < L_e) goes to offsets[e] + r: these are exactly the window starts.
    tokens[starts] = episode_tokens
    return tokens, starts.astype(np.int32)


def store_row_steps(lengths: np.ndarray, seq_transitions: int) -> np.ndarray:
    """Episode step of every store row ``[R]``: ``0 .. L_e + seq_transitions - 2`` for episode ``e``'s rows and
    its stop padding."""
    lengths = np.asarray(lengths, np.int64)
    padded = lengths + seq_transitions - 1
    return _ranges(np.zeros_like(padded), padded)


def make_token_store(
    episodes: Episodes, discretizer: Discretizer, seq_transitions: int, *, max_path_length: int | None = None,
    device: Any = None,
) -> TokenStore:
    """Encode ``episodes.rows`` with ``discretizer`` and lay them out for sampling (see module docstring).

    Args:
      episodes: rows ``[N, T]``.
      discretizer: fitted on rows of the same width T.
      seq_transitions: rows per window (``DataConfig.seq_transitions``, TT: 10).
      max_path_length: rows at episode step ``>=`` this are no loss inputs (``DataConfig.max_path_length``,
        TT: 1000); ``None``: every row counts.
      device: optional ``jax.Device`` for the arrays (default: jax's default device).
    """
    if discretizer.transition_dim != episodes.transition_dim:
        raise ValueError(
            f"make_token_store: discretizer has {discretizer.transition_dim} columns, episodes have "
            f"{episodes.transition_dim}"
        )
    if episodes.n_episodes == 0:
        raise ValueError("make_token_store: no episodes")
    rows = np.asarray(episodes.rows)[_ranges(episodes.starts, episodes.lengths)]  # episodes in order, [N, T]
    raw = np.asarray(discretizer.encode(rows))
    tokens, starts = build_store_tokens(raw, episodes.lengths, seq_transitions, discretizer.n_bins)
    loss_rows = None
    if max_path_length is not None:
        loss_rows = store_row_steps(episodes.lengths, seq_transitions) < max_path_length
    put = (lambda a: jax.device_put(a, device)) if device is not None else jnp.asarray
    return TokenStore(
        tokens=put(tokens), starts=put(starts), loss_rows=None if loss_rows is None else put(loss_rows),
        seq_transitions=seq_transitions, n_bins=discretizer.n_bins,
    )


def gather_windows(store: TokenStore, window_ids: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Windows ``window_ids [B]`` (indices into ``store.starts``) -> ``(inputs, targets)`` int32 ``[B, L-1]`` and
    the loss mask ``[B, L-1]`` bool (an input's row in ``store.loss_rows``; all true without it)."""
    rows = store.starts[window_ids]  # [B]
    t, seq = store.transition_dim, store.seq_transitions

    def one(row):
        return jax.lax.dynamic_slice(store.tokens, (row, 0), (seq, t))  # [seq, T]

    windows = jax.vmap(one)(rows).astype(jnp.int32)  # [B, seq, T]
    flat = windows.reshape(windows.shape[0], seq * t)  # [B, L] row-major
    if store.loss_rows is None:
        mask = jnp.ones(flat[:, :-1].shape, bool)
    else:
        row_mask = jax.vmap(lambda row: jax.lax.dynamic_slice(store.loss_rows, (row,), (seq,)))(rows)  # [B, seq]
        mask = jnp.repeat(row_mask, t, axis=1)[:, :-1]  # every input token takes its row's flag
    return flat[:, :-1], flat[:, 1:], mask


def sample_batch(store: TokenStore, key: jax.Array, batch_size: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Uniform windows with replacement: ``(inputs [B, L-1], targets [B, L-1])`` int32 and their loss mask
    ``[B, L-1]`` bool (:func:`gather_windows`), pure jnp.

    Every start in ``store.starts`` has probability ``1/S`` per draw. ``batch_size`` must be static under jit;
    the store is an ordinary pytree argument (or closed-over constant), so this runs inside a jitted
    ``lax.scan`` training step without host transfers.
    """
    window_ids = jax.random.randint(key, (batch_size,), 0, store.starts.shape[0])
    return gather_windows(store, window_ids)

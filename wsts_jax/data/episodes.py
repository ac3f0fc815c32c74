"""Episodes and the reward-to-go column: flat transitions -> rows ``[obs, action, reward, value]``.

Rules (the Trajectory Transformer's, ANCHORS section 2):
  * an episode ends at a row with ``terminals | timeouts``; a trailing segment with neither flag is dropped with
    a warning (see :mod:`wsts_jax.data.dataset`);
  * at true terminals (not timeouts) the reward is *replaced* by the termination penalty (default -100);
    ``None`` or ``0`` disable the replacement (``DataConfig``'s convention);
  * ``V_t = sum_{k>t} gamma^(k-t-1) r_k`` over the penalised rewards of the same episode: it excludes ``r_t``,
    is 0 at an episode's last step, and never bootstraps at timeouts.
"""

from __future__ import annotations

import warnings

import numpy as np
from flax import struct

from wsts_jax.configs import DataConfig
from wsts_jax.data.dataset import OfflineDataset
from wsts_jax.types import TokenLayout

#: Bound on the cells of one padded ``[episodes, max_length]`` block in :func:`discounted_values`.
_MAX_BLOCK_CELLS = 1 << 22


@struct.dataclass
class Episodes:
    """Episodes concatenated along the rows (host numpy arrays; a pytree).

    Attributes:
      rows: ``[N, T] float32``, T = obs_dim + act_dim + 2, columns ``[obs, action, reward, value]``.
      starts: ``[n_ep] int64`` first row of each episode.
      lengths: ``[n_ep] int64`` steps of each episode (>= 1).
      terminated: ``[n_ep] bool`` True where the episode ended at a true terminal (penalised).
      obs_dim, act_dim: static sizes.
    """

    rows: np.ndarray
    starts: np.ndarray
    lengths: np.ndarray
    terminated: np.ndarray
    obs_dim: int = struct.field(pytree_node=False)
    act_dim: int = struct.field(pytree_node=False)

    @property
    def n_episodes(self) -> int:
        return int(self.lengths.shape[0])

    @property
    def n_transitions(self) -> int:
        return int(self.rows.shape[0])

    @property
    def transition_dim(self) -> int:
        return self.obs_dim + self.act_dim + 2

    def layout(self, n_bins: int = 100) -> TokenLayout:
        return TokenLayout(self.obs_dim, self.act_dim, n_bins)

    def episode(self, i: int) -> np.ndarray:
        """Rows ``[lengths[i], T]`` of episode ``i``."""
        start = int(self.starts[i])
        return self.rows[start : start + int(self.lengths[i])]

    def returns(self) -> np.ndarray:
        """``[n_ep]`` undiscounted sum of the (penalised) reward column per episode."""
        layout = self.layout()
        if self.n_episodes == 0:
            return np.zeros((0,), np.float64)
        return np.add.reduceat(self.rows[:, layout.reward_col].astype(np.float64), self.starts)


def episode_bounds(dataset: OfflineDataset, *, warn: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``(starts [n_ep], lengths [n_ep])`` of the complete episodes, splitting after each terminal/timeout.

    A trailing segment without a flag is not included (a warning says how many rows are dropped).
    """
    ends = np.flatnonzero(dataset.terminals | dataset.timeouts)
    starts = np.concatenate([[0], ends[:-1] + 1]).astype(np.int64)
    lengths = (ends + 1 - starts).astype(np.int64)
    trailing = dataset.n_transitions - (int(ends[-1]) + 1)
    if trailing and warn:
        warnings.warn(
            f"{dataset.where}: dropped a trailing incomplete segment of {trailing} transitions "
            f"(rows {int(ends[-1]) + 1}..{dataset.n_transitions - 1}) with no terminal or timeout",
            UserWarning,
            stacklevel=3,
        )
    return starts, lengths


def episode_returns(rewards: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """``[n_ep] float64`` undiscounted returns of the complete episodes of a flat array.

    Args:
      rewards: ``[N]`` per-row rewards.
      ends: ``[N] bool``, True on an episode's last row (``terminals | timeouts``). Rows after the last flagged
        row (a trailing incomplete segment) belong to no episode, as in :func:`episode_bounds`.
    """
    stops = np.flatnonzero(ends) + 1
    if stops.size == 0:
        return np.zeros((0,), np.float64)
    csum = np.concatenate([[0.0], np.cumsum(np.asarray(rewards[: stops[-1]], np.float64))])
    return csum[stops] - csum[np.concatenate([[0], stops[:-1]])]


def penalised_rewards(
    rewards: np.ndarray, terminals: np.ndarray, termination_penalty: float | None
) -> np.ndarray:
    """``[N] float64`` rewards with ``r_t := penalty`` where ``terminals[t]`` (None or 0: unchanged)."""
    out = np.asarray(rewards, np.float64).copy()
    if termination_penalty is not None and termination_penalty != 0:
        out[np.asarray(terminals, bool)] = float(termination_penalty)
    return out


def discounted_values(rewards: np.ndarray, starts: np.ndarray, lengths: np.ndarray, discount: float) -> np.ndarray:
    """Reward-to-go ``[sum(lengths)] float64`` for episodes laid end to end.

    For an episode with rewards ``r_0..r_{L-1}``: ``V_t = sum_{k=t+1}^{L-1} gamma^(k-t-1) r_k``, computed by the
    recursion ``V_{L-1} = 0``, ``V_t = r_{t+1} + gamma V_{t+1}``. Episodes are processed in blocks of similar
    length as padded ``[n, max_len]`` matrices (zero padding leaves the sums unchanged).

    Args:
      rewards: ``[M]`` rewards of the episodes, episode ``e`` at ``rewards[starts[e] : starts[e] + lengths[e]]``.
      starts, lengths: ``[n_ep]``.
      discount: gamma.
    """
    rewards = np.asarray(rewards, np.float64)
    values = np.zeros_like(rewards)
    order = np.argsort(lengths, kind="stable")
    i = 0
    while i < order.size:
        # Grow a block of episodes sorted by length while the padded matrix stays small.
        j = i + 1
        while j < order.size and (j + 1 - i) * int(lengths[order[j]]) <= _MAX_BLOCK_CELLS:
            j += 1
        block = order[i:j]
        max_len = int(lengths[block].max())
        steps = np.arange(max_len)
        valid = steps[None, :] < lengths[block, None]  # [n, max_len]
        index = np.where(valid, starts[block, None] + steps[None, :], 0)
        padded = np.where(valid, rewards[index], 0.0)  # [n, max_len]
        v = np.zeros_like(padded)
        for t in range(max_len - 2, -1, -1):
            v[:, t] = padded[:, t + 1] + discount * v[:, t + 1]
        values[index[valid]] = v[valid]
        i = j
    return values


def split_episodes(
    dataset: OfflineDataset,
    *,
    discount: float = 0.99,
    termination_penalty: float | None = -100.0,
) -> Episodes:
    """Flat dataset -> :class:`Episodes` with rows ``[obs, action, penalised reward, value]`` (float32).

    Only complete episodes are kept (a trailing unflagged segment is dropped with a warning). See the module
    docstring for the penalty and value rules.
    """
    starts, lengths = episode_bounds(dataset)
    n_kept = int(starts[-1] + lengths[-1])
    rewards = penalised_rewards(dataset.rewards[:n_kept], dataset.terminals[:n_kept], termination_penalty)
    values = discounted_values(rewards, starts, lengths, discount)
    layout = TokenLayout(dataset.obs_dim, dataset.act_dim)
    rows = np.empty((n_kept, layout.transition_dim), np.float32)
    rows[:, layout.obs_slice] = dataset.observations[:n_kept]
    rows[:, layout.act_slice] = dataset.actions[:n_kept]
    rows[:, layout.reward_col] = rewards
    rows[:, layout.value_col] = values
    terminated = dataset.terminals[starts + lengths - 1].copy()
    return Episodes(rows, starts, lengths, terminated, obs_dim=dataset.obs_dim, act_dim=dataset.act_dim)


def episodes_from_config(dataset: OfflineDataset, config: DataConfig) -> Episodes:
    """:func:`split_episodes` with ``config.discount`` and ``config.termination_penalty``."""
    return split_episodes(dataset, discount=config.discount, termination_penalty=config.termination_penalty)


def select_episodes(episodes: Episodes, indices: np.ndarray) -> Episodes:
    """The episodes ``indices`` (in that order) as a new, contiguous :class:`Episodes`."""
    indices = np.asarray(indices, np.int64)
    lengths = episodes.lengths[indices]
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64) if indices.size else lengths
    if indices.size:
        rows = np.concatenate([episodes.episode(int(i)) for i in indices])
    else:
        rows = np.zeros((0, episodes.transition_dim), np.float32)
    return Episodes(
        rows, starts, lengths, episodes.terminated[indices], obs_dim=episodes.obs_dim, act_dim=episodes.act_dim
    )


def split_holdout(episodes: Episodes, fraction: float, seed: int = 0) -> tuple[Episodes, Episodes]:
    """Split by whole episodes: ``(train, holdout)``, each keeping the original episode order.

    ``n_holdout = round(fraction * n_ep)``, raised to 1 when ``fraction > 0`` and ``n_ep >= 2`` and capped at
    ``n_ep - 1`` (train is never empty). ``fraction == 0`` or a single episode gives an empty holdout. The
    choice of episodes is a permutation drawn from ``numpy.random.default_rng(seed)``.
    """
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"split_holdout: fraction must be in [0, 1), got {fraction}")
    n_ep = episodes.n_episodes
    n_hold = int(round(fraction * n_ep))
    if fraction > 0 and n_ep >= 2:
        n_hold = min(max(n_hold, 1), n_ep - 1)
    else:
        n_hold = 0
    perm = np.random.default_rng(seed).permutation(n_ep)
    hold = np.sort(perm[:n_hold])
    train = np.sort(perm[n_hold:])
    return select_episodes(episodes, train), select_episodes(episodes, hold)

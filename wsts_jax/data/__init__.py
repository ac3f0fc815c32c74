"""wsts_jax.data: offline datasets -> episodes with reward-to-go -> discretized tokens -> training windows."""

from wsts_jax.data.dataset import DatasetError, OfflineDataset, load_dataset, save_d4rl_hdf5
from wsts_jax.data.discretizer import Discretizer, fit, fit_quantile, fit_uniform, from_edges
from wsts_jax.data.episodes import (
    Episodes,
    discounted_values,
    episode_returns,
    episodes_from_config,
    split_episodes,
    split_holdout,
)
from wsts_jax.data.windows import TokenStore, gather_windows, make_token_store, sample_batch

__all__ = [
    "DatasetError",
    "Discretizer",
    "Episodes",
    "OfflineDataset",
    "TokenStore",
    "discounted_values",
    "episode_returns",
    "episodes_from_config",
    "fit",
    "fit_quantile",
    "fit_uniform",
    "from_edges",
    "gather_windows",
    "load_dataset",
    "make_token_store",
    "sample_batch",
    "save_d4rl_hdf5",
    "split_episodes",
    "split_holdout",
]

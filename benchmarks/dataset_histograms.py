"""Episode-return histograms of generated (or D4RL) datasets: one panel per file, one PNG.

    python -m benchmarks.dataset_histograms /tmp/gen/hopper/datasets/*.hdf5 --out benchmarks/results/hopper_datasets.png

An episode is a run of rows ending at ``terminals | timeouts``; a trailing unflagged segment is left out, as
the loader's episode count does.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from wsts_jax.data import episode_returns, load_dataset
from wsts_jax.io import save_png_atomic


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("datasets", nargs="+", help="hdf5 files (D4RL layout) or Minari directories")
    parser.add_argument("--out", required=True, help="PNG path")
    parser.add_argument("--bins", type=int, default=40)
    args = parser.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(args.datasets)
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 3.2), squeeze=False)
    for ax, path in zip(axes[0], args.datasets, strict=True):
        ds = load_dataset(path)
        returns = episode_returns(ds.rewards, ds.terminals | ds.timeouts)
        name = ds.env_name or os.path.basename(path)
        ax.hist(returns, bins=args.bins)
        ax.set_title(f"{name}\n{ds.n_transitions:,} rows, {returns.size:,} episodes", fontsize=9)
        ax.set_xlabel("episode return")
        print(f"{path}: {returns.size} episodes, return mean {returns.mean():.1f} median {np.median(returns):.1f} "
              f"min {returns.min():.1f} max {returns.max():.1f}")
    axes[0][0].set_ylabel("episodes")
    fig.tight_layout()
    save_png_atomic(fig, args.out, dpi=80)
    plt.close(fig)


if __name__ == "__main__":
    main()

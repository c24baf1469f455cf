"""Trajectory plots in the layout of the paper's Fig. 3 and Fig. 4, and Fig. 5/6 distance plots.

Matplotlib runs on the Agg backend; nothing needs a display.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_trajectory(
    gt: np.ndarray, est: np.ndarray, out: str | Path, title: str | None = None, labels: Sequence[str] = ("gt", "pred")
) -> list[Path]:
    """One PNG: Fig. 3 (x, y, z over frames, left) and Fig. 4 (bird's-eye x-z path, right)."""
    plt = _pyplot()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(13, 6.5), dpi=110)
    grid = fig.add_gridspec(3, 2, width_ratios=(1.25, 1.0))
    frames = np.arange(len(gt))
    for row, (axis, name) in enumerate(zip((0, 1, 2), ("x", "y", "z"), strict=True)):
        ax = fig.add_subplot(grid[row, 0])
        ax.plot(frames, gt[:, axis, 3], label=labels[0], color="black", lw=1.2)
        ax.plot(np.arange(len(est)), est[:, axis, 3], label=labels[1], color="tab:red", lw=1.0)
        ax.set_ylabel(f"{name} [m]")
        ax.grid(alpha=0.3)
        if row == 0:
            ax.set_title("Fig. 3: x, y, z over frames")
            ax.legend(loc="best", fontsize=8)
        if row == 2:
            ax.set_xlabel("frame")
    ax = fig.add_subplot(grid[:, 1])
    ax.plot(gt[:, 0, 3], gt[:, 2, 3], label=labels[0], color="black", lw=1.2)
    ax.plot(est[:, 0, 3], est[:, 2, 3], label=labels[1], color="tab:red", lw=1.0)
    ax.plot(gt[0, 0, 3], gt[0, 2, 3], "o", color="tab:green", label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_title("Fig. 4: bird's-eye x-z path")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return [out]


def plot_embedding_distances(
    distances: np.ndarray,
    keyframe_indices: np.ndarray,
    out: str | Path,
    title: str,
    best: int | None = None,
    bins: int = 50,
) -> Path:
    """The paper's Fig. 5/6: distance to every keyframe by keyframe index (top), histogram (bottom)."""
    plt = _pyplot()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 6.5), dpi=110)
    top.plot(keyframe_indices, distances, lw=0.8, color="tab:blue")
    if best is not None:
        top.plot(keyframe_indices[best], distances[best], "o", color="tab:red", label="best match")
        top.legend(loc="best", fontsize=8)
    top.set_xlabel("keyframe frame index")
    top.set_ylabel("embedding distance")
    top.grid(alpha=0.3)
    top.set_title(title)
    bottom.hist(distances, bins=bins, color="tab:blue", alpha=0.8)
    bottom.axvline(float(np.min(distances)), color="tab:red", ls="--", label="minimum")
    bottom.axvline(float(np.mean(distances)), color="black", ls=":", label="mean")
    bottom.set_xlabel("embedding distance")
    bottom.set_ylabel("keyframes")
    bottom.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out

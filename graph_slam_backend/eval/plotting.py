"""PNG plots of a trajectory before and after optimization (matplotlib, Agg, no pyplot).

:mod:`~graph_slam_backend.eval.plot_worker` draws them in a child process.

The figure has two panels sharing their axes: the keyframes at their raw odometry poses
(before) and at their optimized poses (after).  Accepted loop closures are drawn as lines
between the keyframes they link, rejected ones (when known) in red, and the ground truth,
if given, as a dashed line.  3D trajectories are shown in plan view (x, y).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["import_matplotlib", "plot_trajectory"]


def import_matplotlib() -> None:
    """Import what :func:`plot_trajectory` draws with (most of its first call's time)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: F401
    from matplotlib.collections import LineCollection  # noqa: F401
    from matplotlib.figure import Figure  # noqa: F401


def _xy(points: np.ndarray | None) -> np.ndarray | None:
    if points is None:
        return None
    a = np.asarray(points, dtype=float)
    if a.ndim != 2 or a.shape[1] < 2:
        raise ValueError(f"expected positions (N, 2|3), got shape {a.shape}")
    return a[:, :2]


def _segments(xy: np.ndarray, pairs: np.ndarray | None) -> np.ndarray:
    if pairs is None or len(pairs) == 0 or xy.shape[0] == 0:
        return np.zeros((0, 2, 2))
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    p = p[(p >= 0).all(axis=1) & (p < xy.shape[0]).all(axis=1)]
    return np.stack([xy[p[:, 0]], xy[p[:, 1]]], axis=1)


def plot_trajectory(
    path: str | Path,
    odometry: np.ndarray,
    optimized: np.ndarray,
    loops: np.ndarray | None = None,
    rejected: np.ndarray | None = None,
    ground_truth: np.ndarray | None = None,
    title: str = "",
    labels: tuple[str, str] = ("before optimization (odometry)", "after optimization"),
) -> Path:
    """Write a before/after PNG of a keyframe trajectory.

    Parameters
    ----------
    path
        Output PNG file.
    odometry, optimized
        Keyframe positions ``(N, 2|3)`` before and after optimization (same frame as
        ``ground_truth`` if that is given: align them first).
    loops
        ``(L, 2)`` keyframe index pairs of accepted loop closures.
    rejected
        ``(R, 2)`` keyframe index pairs of rejected loop closures.
    ground_truth
        ``(N', 2|3)`` true positions, drawn dashed in both panels.
    title
        Figure title.
    labels
        Panel titles.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    before, after, truth = _xy(odometry), _xy(optimized), _xy(ground_truth)
    # Fixed margins (room for tick labels, the axis labels and a two-line title): the
    # constrained layout engine found the same ones in ~40 % of the drawing time.
    fig = Figure(figsize=(12, 6.4), dpi=100)
    fig.subplots_adjust(left=0.065, right=0.99, bottom=0.085, top=0.87, wspace=0.08)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2, sharex=True, sharey=True)
    for ax, xy, label in zip(axes, (before, after), labels, strict=True):
        if truth is not None and truth.shape[0]:
            ax.plot(truth[:, 0], truth[:, 1], "--", color="0.3", lw=1.0, label="ground truth")
        loop_seg = _segments(xy, loops)
        if loop_seg.shape[0]:
            ax.add_collection(LineCollection(loop_seg, colors=(0.1, 0.7, 0.2, 0.5), lw=0.6,
                                             label=f"loop closures ({loop_seg.shape[0]})"))
        rej_seg = _segments(xy, rejected)
        if rej_seg.shape[0]:
            ax.add_collection(LineCollection(rej_seg, colors=(0.9, 0.1, 0.1, 0.6), lw=0.6,
                                             label=f"rejected closures ({rej_seg.shape[0]})"))
        if xy.shape[0]:
            ax.plot(xy[:, 0], xy[:, 1], "-", color=(0.1, 0.35, 0.9), lw=1.2,
                    label=f"keyframes ({xy.shape[0]})")
            ax.plot(xy[:1, 0], xy[:1, 1], "o", color="k", ms=4)
        ax.set_title(label)
        ax.set_xlabel("x [m]")
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, lw=0.3)
        ax.legend(loc="upper left", fontsize=8, framealpha=0.8)
    axes[0].set_ylabel("y [m]")
    if title:
        fig.suptitle(title)
    path = Path(path)
    fig.savefig(path, format="png")
    return path

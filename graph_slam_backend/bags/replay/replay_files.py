"""Replay's files: the output folder, TUM trajectories, the g2o graph and the PNG."""

from __future__ import annotations

import shutil
from contextlib import nullcontext
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from graph_slam_backend.eval.plot_worker import PlotWorker
from graph_slam_backend.geometry import pose7_to_pose, pose_to_pose7
from graph_slam_backend.graph.pose_graph import EdgeKind

if TYPE_CHECKING:
    from graph_slam_backend.bags.replay.replay import ReplayOptions, ReplayResult

__all__ = [
    "plot_title",
    "png_worker",
    "prepare_out_dir",
    "reasons",
    "write_files",
    "write_tum",
]

NS = 1_000_000_000


def write_tum(path: str | Path, stamps_ns: np.ndarray, poses7: np.ndarray) -> Path:
    """Write a TUM trajectory file: ``stamp_s x y z qx qy qz qw`` per line (9 decimals)."""
    path = Path(path)
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    poses = np.asarray(poses7, dtype=float)
    sec, nsec = np.divmod(stamps, NS)
    lines = [
        f"{s}.{n:09d} " + " ".join(f"{v:.9f}" for v in row)
        for s, n, row in zip(sec.tolist(), nsec.tolist(), poses.tolist(), strict=True)
    ]
    path.write_text("# stamp_s x y z qx qy qz qw\n" + "\n".join(lines) + ("\n" if lines else ""))
    return path


def png_worker(out_dir: Path | None, opts: ReplayOptions) -> PlotWorker | nullcontext:
    """Return the PNG's :class:`PlotWorker` (its child started now if ``opts.png_worker``).

    A context manager; ``nullcontext(None)`` when no PNG is written.
    """
    if out_dir is None or not opts.write_png:
        return nullcontext(None)
    return PlotWorker(start=opts.png_worker)


def prepare_out_dir(out_dir: Path, overwrite: bool) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    ours = ("output_bag", "graph.g2o", "trajectory.tum", "odometry.tum", "ground_truth.tum",
            "trajectory.png", "summary.json")
    existing = [name for name in ours if (out_dir / name).exists()]
    if existing and not overwrite:
        raise FileExistsError(
            f"{out_dir} already holds replay outputs ({', '.join(existing)}); pass "
            f"--overwrite to replace them"
        )
    for name in existing:
        target = out_dir / name
        if target.is_dir():
            shutil.rmtree(target)
        else:
            target.unlink()


def write_files(out_dir: Path, result: ReplayResult, opts: ReplayOptions,
                plotter: PlotWorker | None = None) -> dict[str, Path]:
    """Write the graph, the TUM files and (with ``plotter``, or in this process) the PNG."""
    from graph_slam_backend.io.g2o import write_g2o

    b = result.backend
    files: dict[str, Path] = {}
    if opts.write_bag:
        files["bag"] = out_dir / "output_bag"
    write_g2o(b.graph, out_dir / "graph.g2o")
    files["g2o"] = out_dir / "graph.g2o"
    files["trajectory_tum"] = write_tum(out_dir / "trajectory.tum", result.keyframe_stamps_ns,
                                        pose_to_pose7(result.optimized, b.dim))
    files["odometry_tum"] = write_tum(out_dir / "odometry.tum", result.keyframe_stamps_ns,
                                      pose_to_pose7(result.odometry, b.dim))
    if result.ground_truth_at_keyframes is not None:
        files["ground_truth_tum"] = write_tum(out_dir / "ground_truth.tum",
                                              *result.ground_truth_at_keyframes)
    if opts.write_png:
        files["png"] = _plot(out_dir / "trajectory.png", result, plotter or PlotWorker(False))
    return files


def _plot(path: Path, result: ReplayResult, plotter: PlotWorker) -> Path:
    from graph_slam_backend.eval.trajectory_metrics import (
        align_trajectory,
        interpolate_reference,
    )

    b = result.backend
    g = b.graph
    loops = np.stack([g.edge_i, g.edge_j], 1)[g.edge_kind == EdgeKind.LOOP_CLOSURE]
    rejected = np.array([(k, l_) for k, l_, _ in b.rejected_closures()], dtype=np.int64)
    odometry, optimized = result.odometry, result.optimized
    truth = None
    if result.ground_truth is not None and result.keyframe_stamps_ns.size >= 2:
        gt_stamps, gt7 = result.ground_truth
        gt = pose7_to_pose(gt7, b.dim)
        mask, ref = interpolate_reference(result.keyframe_stamps_ns, gt_stamps, gt)
        if mask.sum() >= 2:  # draw everything in the ground-truth frame
            from graph_slam_backend.eval.trajectory_metrics import apply_alignment

            _, a_odo = align_trajectory(odometry[mask], ref)
            _, a_opt = align_trajectory(optimized[mask], ref)
            odometry, optimized = apply_alignment(odometry, a_odo), apply_alignment(
                optimized, a_opt)
            truth = gt[:, :2] if b.dim == 2 else gt[:, :3]
    k = 2 if b.dim == 2 else 3
    n = optimized.shape[0]
    loops, rejected = _drawable(loops, n), _drawable(rejected, n)
    return plotter.plot(path, odometry[:, :k], optimized[:, :k], loops, rejected, truth,
                        title=plot_title(n, len(loops), len(rejected), result.summary))


def _drawable(pairs: np.ndarray, n: int) -> np.ndarray:
    """Keep the keyframe index pairs that can be drawn (both ends among ``n`` keyframes)."""
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    return p[((p >= 0) & (p < n)).all(axis=1)]


def plot_title(keyframes: int, loops: int, rejected: int, summary: dict) -> str:
    """Build the PNG's title: the counts drawn (as the legend), all rejected, the ATE."""
    total = (summary.get("closures") or {}).get("rejected", rejected)
    text = (f"{keyframes} keyframes, {loops} loop closures in the graph, {rejected} rejected "
            f"drawn")
    if total > rejected:
        text += f" ({total} rejected in all; the recent ones between keyframes are drawn)"
    ate = (summary.get("accuracy") or {}).get("ate_rmse_m")
    if ate:
        text += (f"\nATE RMSE (aligned): raw odometry {ate['raw_odometry']:.3f} m -> "
                 f"optimized {ate['optimized']:.3f} m")
    return text


def reasons(counters: dict[str, int], prefix: str) -> dict[str, int]:
    return {name[len(prefix):]: v for name, v in sorted(counters.items())
            if name.startswith(prefix) and v}


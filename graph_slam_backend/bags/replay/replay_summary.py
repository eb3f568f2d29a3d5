"""``summary.json`` of a replay, and its console digest."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from graph_slam_backend.backend import OptimizationSummary
from graph_slam_backend.bags.bag_io.mcap_salvage import SalvageReport
from graph_slam_backend.bags.replay.replay_files import reasons
from graph_slam_backend.bags.replay.replay_params import ReplayTopics
from graph_slam_backend.session.driver import Session
from graph_slam_backend.solver.residuals import chi2

__all__ = ["RunRecord", "build_summary", "print_summary"]


@dataclass
class RunRecord:
    """What a replay loop recorded, for :func:`build_summary`.

    Attributes
    ----------
    bag, params_path
        The inputs (as given).
    topics, names
        Topic names: configured, and those found in the bag (``odometry``,
        ``loop_closure``, ``ground_truth``; ``None`` if absent).
    counts
        Messages read per bag topic.
    optimizations
        Every optimization run, in order.
    ticks
        Emulated timer ticks.
    published, paths, paths_recorded
        Output publications, those with an ``optimized_path``, and the paths recorded in
        the output bag (:class:`~graph_slam_backend.bags.replay.replay_outputs.GraphRecording`).
    timing
        ``wall_s``, ``optimize_s``, ``outputs_s``, ``ingest_s``, ``bag_duration_s``.
    accuracy
        :func:`~graph_slam_backend.bags.replay.replay_truth.accuracy` (empty without ground truth).
    bag_warnings, damage
        How a damaged bag was read (:attr:`BagReader.warnings`, :attr:`BagReader.damage`).
    """

    bag: str | Path
    params_path: str | Path | None
    topics: ReplayTopics
    names: dict[str, str | None]
    counts: dict[str, int] = field(default_factory=dict)
    optimizations: list[OptimizationSummary] = field(default_factory=list)
    ticks: int = 0
    published: int = 0
    paths: int = 0
    paths_recorded: int = 0
    timing: dict[str, float] = field(default_factory=dict)
    accuracy: dict[str, Any] = field(default_factory=dict)
    bag_warnings: list[str] = field(default_factory=list)
    damage: SalvageReport | None = None


def build_summary(session: Session, run: RunRecord) -> dict:
    """Build the ``summary.json`` content; counters from :meth:`Session.stats` (as ``~/stats``)."""
    stats = session.stats()
    c = session.counters()
    config = session.backend.config
    counts, names, topics, optimizations = run.counts, run.names, run.topics, run.optimizations
    odo_read = counts.get(names["odometry"], 0) if names["odometry"] else 0
    accepted_runs = [s for s in optimizations if s.accepted]
    final = optimizations[-1] if optimizations else None
    timing = dict(run.timing)
    timing["odometry_messages_per_s"] = odo_read / timing["wall_s"] if timing["wall_s"] else None
    timing["odometry_messages_per_s_ingest"] = (
        odo_read / timing["ingest_s"] if timing["ingest_s"] else None)
    closures_rejected = reasons(c, "closures_rejected_")
    odometry_rejected = reasons(c, "odometry_rejected_")
    return {
        "bag": str(run.bag),
        "bag_read": {"warnings": list(run.bag_warnings),
                     "damage": None if run.damage is None else run.damage.as_dict()},
        "params": None if run.params_path is None else str(run.params_path),
        "mode": config.mode,
        "topics": {**names, "optimized_path": topics.optimized_path,
                   "corrected_pose": topics.corrected_pose, "map_to_odom": topics.map_to_odom},
        "messages_read": {"total": sum(counts.values()), **dict(sorted(counts.items()))},
        "odometry": {
            "received": c.get("odometry_received", 0),
            "accepted": c.get("odometry_accepted", 0),
            "rejected": sum(odometry_rejected.values()),
            "rejected_by_reason": odometry_rejected,
            "default_covariance_edges": c.get("odometry_default_covariance", 0),
        },
        "keyframes": stats["keyframes"],
        "edges": stats["edges"],
        "closures": {
            "received": c.get("closures_received", 0),
            "accepted": c.get("closures_accepted", 0),
            "rejected": sum(closures_rejected.values()),
            "rejected_by_reason": closures_rejected,
            "queued": c.get("closures_queued", 0),
            "pending_at_end": stats["pending_closures"],
            "default_covariance": c.get("closures_default_covariance", 0),
        },
        "optimization": {
            "period_s": config.optimization_period,
            "timer_ticks": run.ticks,
            "runs": len(optimizations),
            "accepted": len(accepted_runs),
            "failed": c.get("optimizations_failed", 0),
            "solver_time_s": sum(s.time_ms for s in optimizations) / 1e3,
            "run_ms": stats["optimization_run_ms"],
            "published": run.published,
            "paths_published": run.paths,
            "paths_recorded": run.paths_recorded,
        },
        "final": None if final is None else {
            "status": final.status,
            "accepted": final.accepted,
            "iterations": final.iterations,
            # what the written graph.g2o's estimate scores on that graph (plain chi2, as g2o
            # reports it); the last run's own objective (with robust kernels the sum of
            # rho(e^T Omega e), which is less) before and after it beside
            "chi2_final": chi2(session.backend.graph),
            "objective_initial": final.chi2_initial,
            "objective_final": final.chi2_final,
            "keyframes": final.keyframes,
            "edges": final.edges,
        },
        "accuracy": run.accuracy or None,
        "counters": c,
        "timing": timing,
    }



def print_summary(summary: dict, out_dir: Path) -> None:
    """Print the digest of a summary (closures, optimizations, ATE, timing)."""
    cl = summary["closures"]
    lines = [
        f"messages read: {summary['messages_read']['total']}, keyframes: {summary['keyframes']}",
        f"loop closures: {cl['accepted']} accepted, {cl['rejected']} rejected"
        + (f" ({', '.join(f'{k}: {v}' for k, v in cl['rejected_by_reason'].items())})"
           if cl["rejected_by_reason"] else ""),
        f"optimizations: {summary['optimization']['runs']}"
        + (f", final chi2 {summary['final']['chi2_final']:.6g} ({summary['final']['status']})"
           if summary["final"] else "") + _run_times(summary["optimization"]["run_ms"]),
    ]
    damage = (summary.get("bag_read") or {}).get("damage")
    if damage:
        lines.insert(0, f"damaged bag: read {damage['messages']} messages, "
                     f"{damage['skipped_bytes']} of {damage['file_bytes']} bytes lost"
                     + (" (index only, no message lost)" if damage["data_complete"] else ""))
    acc = summary.get("accuracy") or {}
    if "ate_rmse_m" in acc:
        ate = acc["ate_rmse_m"]
        lines.append(f"ATE RMSE: raw odometry {ate['raw_odometry']:.4f} m, optimized "
                     f"{ate['optimized']:.4f} m")
    t = summary["timing"]
    lines.append(f"wall time {t['wall_s']:.2f} s ({t['odometry_messages_per_s'] or 0:.0f} "
                 f"odometry msg/s)")
    lines.append(f"outputs in {out_dir}")
    print("\n".join(lines))


def _run_times(run_ms: dict) -> str:
    """``, wall p50 / p95 / max ... ms`` of the optimizations (empty when none ran)."""
    if not run_ms["count"]:
        return ""
    return (f", wall p50 {run_ms['p50_ms']:.1f} / p95 {run_ms['p95_ms']:.1f} / max "
            f"{run_ms['max_ms']:.1f} ms, {run_ms['total_ms'] / 1e3:.2f} s in all")

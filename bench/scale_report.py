"""The markdown report of ``bench_scale.py``: a summary row per stream, then each stream.

Input: the runs as ``bench_scale.run_stream`` returns them (plain dicts, as in the JSON).
Benchmark harness only.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

TENTHS = 10


def _pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else math.nan


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}" if b and not (math.isnan(a) or math.isnan(b)) else "-"


def _mb(value: float) -> str:
    return f"{value:.0f}" if value == value else "-"


def _times(role: dict | None) -> np.ndarray:
    if not role or "ticks" not in role:
        return np.zeros(0)
    return np.array([t["wall_ms"] for t in role["ticks"]], dtype=float)


def tenths(count: int) -> list[np.ndarray]:
    """Tick indices of each tenth of a stream of ``count`` ticks (by tick order)."""
    return [idx for idx in np.array_split(np.arange(count), TENTHS) if idx.size]


def _ok(run: dict, role: str) -> dict | None:
    r = run["roles"].get(role)
    return r if r and "error" not in r else None


def _total_s(role: dict | None) -> float:
    return float(_times(role).sum() / 1e3) if role else math.nan


def _first_last(times: np.ndarray) -> tuple[float, float]:
    parts = tenths(times.size)
    return (_pct(times[parts[0]], 50), _pct(times[parts[-1]], 50)) if parts else (math.nan,) * 2


# ------------------------------------------------------------------------------ summary
def summary_table(runs: list[dict]) -> list[str]:
    """One row per stream: the headline numbers."""
    lines = ["| drive | keyframes | seed | closures | ours total s | iSAM2 total s | ours / "
             "iSAM2 | ours p95 ms | iSAM2 p95 ms | ours p50 last / first tenth | ours peak "
             "RSS MB | true closures kept | written chi2 vs optimum (rel) | batch s ours / "
             "g2o / GTSAM | batch chi2 / dof ours / g2o / GTSAM |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for run in runs:
        g, ours, isam = run["graph"], _ok(run, "ours-stream"), _ok(run, "isam2-stream")
        ot, it = _times(ours), _times(isam)
        first, last = _first_last(ot)
        kept = (f"{ours['closures']['true_kept']} / {ours['closures']['true']}" if ours
                else "-")
        rel = f"{ours['written']['rel']:+.1e}" if ours else "-"
        batch = [_ok(run, r) for r in ("ours-batch", "g2o-gn", "gtsam-gn")]
        secs = " / ".join(f"{b['time_s']:.1f}" if b else "-" for b in batch)
        fits = " / ".join(f"{b['chi2'] / g['dof']:.3g}" if b else "-" for b in batch)
        lines.append(
            f"| {g['kind']} | {g['poses']} | {g['seed']} | {g['closures']} | "
            f"{_total_s(ours):.1f} | {_total_s(isam):.1f} | "
            f"{_ratio(_total_s(ours), _total_s(isam))} | {_pct(ot, 95):.0f} | "
            f"{_pct(it, 95):.0f} | {_ratio(last, first)} | "
            f"{_mb(ours['peak_rss_mb']) if ours else '-'} | {kept} | {rel} | {secs} | {fits} |")
    return lines


# ------------------------------------------------------------------------------ a stream
def tenth_table(run: dict) -> list[str]:
    """Per-tick wall time (p50 / p95 / max) for each tenth of the stream, both solvers."""
    ours, isam = _ok(run, "ours-stream"), _ok(run, "isam2-stream")
    ot, it = _times(ours), _times(isam)
    keyframes = [t["keyframes"] for t in ours["ticks"]] if ours else []
    lines = ["| tenth | keyframes | ticks | ours p50 | ours p95 | ours max | iSAM2 p50 | "
             "iSAM2 p95 | iSAM2 max | p50 ours / iSAM2 |",
             "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    parts = tenths(ot.size)
    rows = [(str(k + 1), idx) for k, idx in enumerate(parts)] + [("all", np.arange(ot.size))]
    for label, idx in rows:
        if not idx.size:
            continue
        o = ot[idx]
        i = it[idx] if it.size == ot.size else np.zeros(0)
        span = f"{keyframes[idx[0]]}-{keyframes[idx[-1]]}"
        cells = [f"{_pct(o, 50):.1f}", f"{_pct(o, 95):.1f}", f"{o.max():.1f}"]
        cells += ([f"{_pct(i, 50):.1f}", f"{_pct(i, 95):.1f}", f"{i.max():.1f}"] if i.size
                  else ["-"] * 3)
        cells.append(_ratio(_pct(o, 50), _pct(i, 50)) if i.size else "-")
        lines.append(f"| {label} | {span} | {idx.size} | " + " | ".join(cells) + " |")
    return lines


def totals_table(run: dict) -> list[str]:
    """Solver totals side by side, memory, refinement, ingestion, final chi2."""
    ours, isam = _ok(run, "ours-stream"), _ok(run, "isam2-stream")
    ot, it = _times(ours), _times(isam)
    cpu = [sum(t["cpu_ms"] for t in r["ticks"]) / 1e3 if r else math.nan for r in (ours, isam)]
    rows = [("solver total s (sum of tick wall)", _total_s(ours), _total_s(isam), "{:.2f}"),
            ("solver total CPU s", cpu[0], cpu[1], "{:.2f}"),
            ("tick p50 ms", _pct(ot, 50), _pct(it, 50), "{:.1f}"),
            ("tick p95 ms", _pct(ot, 95), _pct(it, 95), "{:.1f}"),
            ("tick max ms", ot.max() if ot.size else math.nan,
             it.max() if it.size else math.nan, "{:.1f}"),
            ("peak RSS MB (own process)", ours["peak_rss_mb"] if ours else math.nan,
             isam["peak_rss_mb"] if isam else math.nan, "{:.0f}"),
            ("RSS after imports MB", ours["rss_start_mb"] if ours else math.nan,
             isam["rss_start_mb"] if isam else math.nan, "{:.0f}"),
            ("RSS after input set up MB", ours["rss_setup_mb"] if ours else math.nan,
             isam["rss_setup_mb"] if isam else math.nan, "{:.0f}"),
            ("final chi2 on the generated graph", ours["final_chi2_file_graph"] if ours
             else math.nan, isam["final_chi2_file_graph"] if isam else math.nan, "{:.6g}"),
            ("final ATE RMSE m", ours["ate_m"] if ours else math.nan,
             isam["ate_m"] if isam else math.nan, "{:.3f}")]
    lines = ["| | ours | iSAM2 | ours / iSAM2 |", "|---|---:|---:|---:|"]
    for label, a, b, fmt in rows:
        cell = [fmt.format(v) if v == v else "-" for v in (a, b)]
        lines.append(f"| {label} | {cell[0]} | {cell[1]} | {_ratio(a, b)} |")
    if ours:
        ref = ours["refinement"]
        lines.append(f"| final refinement wall ms | {ref['wall_ms']:.1f} ({ref['iterations']} "
                     f"it, {ref['status']}) | none | - |")
        lines.append(f"| ingestion s (add_odometry + add_loop_closure, not in the ticks) | "
                     f"{ours['feed_wall_s']:.2f} | - | - |")
    return lines


def closure_lines(run: dict) -> list[str]:
    """Closures kept by our gate, and the written graph against its optimum."""
    ours = _ok(run, "ours-stream")
    if not ours:
        return ["- ours: " + run["roles"].get("ours-stream", {}).get("error", "not run")]
    c, w = ours["closures"], ours["written"]
    reasons = ", ".join(f"{k}={v}" for k, v in sorted(ours["counters"].items())
                        if "closure" in k) or "none"
    runs = "; ".join(f"{k}: {v['chi2']:.9g} ({v['iterations']} it, {v['status']}, "
                     f"{v['time_s']:.1f} s)" for k, v in w["runs"].items())
    share = c["true_kept"] / c["true"] if c["true"] else math.nan
    return [f"- true closures kept by our gate: {c['true_kept']} of {c['true']} ({share:.1%});"
            f" closure counters: {reasons}",
            f"- written graph: {w['edges']} edges, residual dof {w['dof']}; its estimate's "
            f"chi2 {w['chi2']:.9g}; the final refinement reported "
            f"{ours['refinement']['chi2_final']:.9g}",
            f"- batch optimum of the written graph: {w['optimum']:.9g} (from the "
            f"{w['optimum_from']} start; {runs}); written vs optimum {w['rel']:+.2e}"]


def batch_table(run: dict) -> list[str]:
    """Batch solves of the generated graph from its odometry estimate."""
    g = run["graph"]
    ours = _ok(run, "ours-batch")
    lines = ["| solver | time s | ours / this | iterations | status | chi2 (our metric) | "
             "chi2 / dof | ATE RMSE m | peak RSS MB |",
             "|---|---:|---:|---:|---|---:|---:|---:|---:|"]
    for role in ("ours-batch", "g2o-gn", "gtsam-gn"):
        r = run["roles"].get(role)
        if r is None:
            continue
        if "error" in r:
            lines.append(f"| {role} | error ({r['error']}) | | | | | | | |")
            continue
        lines.append(f"| {role} | {r['time_s']:.2f} | "
                     f"{_ratio(ours['time_s'], r['time_s']) if ours else '-'} | "
                     f"{r['iterations']} | {r['status']} | {r['chi2']:.6g} | "
                     f"{r['chi2'] / g['dof']:.4g} | {r['ate_m']:.3f} | {r['peak_rss_mb']:.0f} |")
    return lines


def stream_section(run: dict) -> list[str]:
    """Everything about one stream."""
    g = run["graph"]
    sigma = math.sqrt(2.0 * g["chi2_truth_dof"])
    head = [f"## {g['kind']} ({g['dim']}D), {g['poses']} keyframes, seed {g['seed']}", "",
            f"- graph: {g['poses']} poses, {g['edges']} edges, {g['closures']} loop closures; "
            f"block {g['block_side_m']:.0f} m; a keyframe every {g['node_period_s']:.3f} s; "
            f"generated in {g['generate_s']:.2f} s",
            f"- chi2 at the ground truth {g['chi2_truth']:.0f} (expected {g['chi2_truth_dof']}"
            f" +- {sigma:.0f}); residual dof at the optimum {g['dof']}; chi2 of the odometry "
            f"start {g['chi2_odometry_start']:.4g}"]
    errors = [f"- {role}: {r['error']}" for role, r in run["roles"].items() if "error" in r]
    ours = _ok(run, "ours-stream")
    if not ours:
        return head + errors
    lines = head + errors + ["", "Per-tick wall time (ms), by tenth of the stream:", "",
                             *tenth_table(run), "", *totals_table(run), "",
                             *closure_lines(run), "", "Batch from the odometry start:", "",
                             *batch_table(run)]
    for key, text in ours.get("profile", {}).items():
        lines += ["", f"cProfile of our ticks (all of them), by {key}:", "", "```", text, "```"]
    return lines


def format_report(args: argparse.Namespace, env: list[str], runs: list[dict]) -> str:
    """The markdown report."""
    lines = ["# Scale: " + ", ".join(args.kinds) + f" at {', '.join(map(str, args.sizes))} "
             f"keyframes, a tick every {args.every}", "", "## Environment", "", *env, "",
             "## Setup", ""]
    first = next((r["roles"]["ours-stream"] for r in runs if _ok(r, "ours-stream")), None)
    if first:
        lines.append("- ours: Backend(" + ", ".join(f"{k}={v}" for k, v in
                                                    first["settings"].items())
                     + "), other parameters default")
        k = first.get("kernels", {})
        lines.append(f"- our per-edge kernels: {k.get('active', '?')} ({k.get('reason', '')}), "
                     "chosen at the child's start-up")
    isam = next((r["roles"]["isam2-stream"] for r in runs if _ok(r, "isam2-stream")), None)
    if isam:
        lines.append(f"- iSAM2: {isam['params']}; prior on pose 0; one update + one "
                     f"calculateEstimate per tick")
    lines.append(f"- batch: max_iterations {args.max_iterations}, relative tolerance "
                 f"{args.rel_tol:g}, from the file's odometry estimate (ours: chordal start)")
    lines += ["", "## Summary", "", *summary_table(runs)]
    for run in runs:
        lines += ["", *stream_section(run)]
    return "\n".join(lines) + "\n"

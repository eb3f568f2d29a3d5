"""Benchmark: offline replay throughput on a long bag (not a test; CI never runs it).

``python bench/bench_replay.py [--duration 3600] [--rate 20] [--scenario manhattan]
[--period 1.0] [--full-duration 600] [--outputs node|optimizations] [--skip-full]
[--keep DIR] [--json FILE]``

Makes a long bag with :mod:`graph_slam_backend.bags.simulated.make_bag` (default: 1 hour of 20 Hz
odometry = 72 001 messages, one graph node per second, loop closures), then measures, each
as one ``time.perf_counter()`` interval:

1. ``read``: iterating the raw messages with rosbags (:class:`BagReader`);
2. ``decode``: per-message cost of ``typestore.deserialize_cdr`` + the msg_adapters reader
   against :func:`~graph_slam_backend.bags.bag_io.decode_pose_with_covariance`;
3. ``ingest``: the replay with only the final optimization and no output bag: reading,
   decoding and :meth:`Backend.add_odometry` / ``add_loop_closure`` for every message
   (the "odometry messages per second" figure; target >= 20 000/s), best of ``--repeat``,
   with the odometry fed in runs (:meth:`Backend.add_odometry_batch`, what replay does) and
   one message at a time (:meth:`Backend.add_odometry`, the node's path), printed side by
   side;
4. ``full``: the replay as ``replay BAG`` runs it, on the first ``--full-duration`` seconds
   (default 600; the whole hour takes ~20 minutes, dominated by the 3600 optimizations
   and the marginal covariance of every ``corrected_pose``): optimization timer every
   ``--period`` s of bag time, the node's outputs recorded when the node would publish
   them (``--outputs``), g2o / TUM / PNG / summary.

The back-end parameters are ``config/backend.yaml`` (its odometry history is unbounded, so
closures to old places are re-anchored).  Prints a markdown report on stdout.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from graph_slam_backend.bags.bag_io import BagReader, decode_pose_with_covariance  # noqa: E402
from graph_slam_backend.bags.replay.replay import ReplayOptions, load_parameters, replay  # noqa: E402
from graph_slam_backend.bags.simulated.make_bag import MakeBagConfig, simulate_source, write_bag  # noqa: E402

PWC = "geometry_msgs/msg/PoseWithCovarianceStamped"


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def bench_decode(bag: Path, count: int = 20000) -> dict:
    """Per-message decoding cost (us) of the first ``count`` odometry messages."""
    from msg_adapters import pose_with_covariance_to_arrays

    with BagReader(bag) as reader:
        raws = []
        for msg in reader.messages(["odometry"]):
            raws.append(bytes(msg.data))
            if len(raws) >= count:
                break
        store = reader.typestore
    t0 = time.perf_counter()
    msgs = [store.deserialize_cdr(r, PWC) for r in raws]
    t1 = time.perf_counter()
    for m in msgs:
        pose_with_covariance_to_arrays(m)
    t2 = time.perf_counter()
    for r in raws:
        decode_pose_with_covariance(r, PWC)
    t3 = time.perf_counter()
    n = len(raws)
    return {
        "messages": n,
        "rosbags_deserialize_cdr_us": 1e6 * (t1 - t0) / n,
        "msg_adapters_reader_us": 1e6 * (t2 - t1) / n,
        "fast_decode_us": 1e6 * (t3 - t2) / n,
    }


def bench_read(bag: Path) -> dict:
    """Raw message iteration with rosbags, then iteration + fast decoding of every message."""
    t0 = time.perf_counter()
    with BagReader(bag) as reader:
        n = sum(1 for _ in reader.messages())
    t1 = time.perf_counter()
    with BagReader(bag) as reader:
        for msg in reader.messages(["odometry", "loop_closure"]):
            decode_pose_with_covariance(msg.data, msg.msgtype)
    t2 = time.perf_counter()
    return {"messages": n, "seconds": t1 - t0, "messages_per_s": n / (t1 - t0),
            "read_decode_messages_per_s": n / (t2 - t1)}


def best_ingest(bag: Path, config, topics, repeat: int, per_message: bool):
    """The fastest of ``repeat`` ingest replays; ``per_message``: odometry one at a time.

    One at a time is the replay loop with its odometry runs switched off (as when it writes
    an output bag with ``--outputs node``).
    """
    from graph_slam_backend.bags.replay import replay as replay_module

    runs = replay_module.OdometryRun
    best = None
    try:
        if per_message:
            replay_module.OdometryRun = lambda: None
        for _ in range(max(1, repeat)):
            res = replay(bag, config, topics, ReplayOptions(quiet=True, final_optimization=False))
            if best is None or res.summary["timing"]["wall_s"] < best.summary["timing"]["wall_s"]:
                best = res
    finally:
        replay_module.OdometryRun = runs
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3600.0, metavar="S")
    parser.add_argument("--rate", type=float, default=20.0, metavar="HZ")
    parser.add_argument("--scenario", choices=("manhattan", "helix"), default="manhattan")
    parser.add_argument("--period", type=float, default=1.0, metavar="S",
                        help="optimization period of the full replay (bag time)")
    parser.add_argument("--full-duration", type=float, default=600.0, metavar="S",
                        help="bag duration of the full replay (default 600 s)")
    parser.add_argument("--outputs", choices=("node", "optimizations"), default="node",
                        help="when the full replay records the node's outputs")
    parser.add_argument("--skip-full", action="store_true", help="skip the full replay")
    parser.add_argument("--repeat", type=int, default=3, help="ingest runs (best is reported)")
    parser.add_argument("--keep", metavar="DIR", help="keep the bag and outputs in DIR")
    parser.add_argument("--json", metavar="FILE", help="also write the numbers as JSON")
    args = parser.parse_args(argv)

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_replay_"))
    work.mkdir(parents=True, exist_ok=True)
    bag = work / "bag"
    report: dict = {"python": platform.python_version(), "machine": platform.machine()}

    _log(f"simulating {args.duration:g} s of {args.scenario} at {args.rate:g} Hz ...")
    t0 = time.perf_counter()
    graph, truth = simulate_source(args.scenario, int(args.duration) + 1, seed=11)
    t1 = time.perf_counter()
    if bag.exists():
        import shutil

        shutil.rmtree(bag)
    made = write_bag(graph, bag, MakeBagConfig(rate_hz=args.rate, node_period_s=1.0,
                                               closure_delay_s=0.5, seed=11), truth)
    t2 = time.perf_counter()
    report["bag"] = {
        "odometry_messages": made.odometry_messages,
        "closures": made.closure_messages,
        "nodes": made.graph.num_poses,
        "size_mb": sum(p.stat().st_size for p in bag.iterdir()) / 1e6,
        "simulate_s": t1 - t0,
        "write_bag_s": t2 - t1,
    }
    _log(f"  {made.odometry_messages} odometry messages, {made.closure_messages} closures, "
         f"written in {t2 - t1:.1f} s")

    config, topics = load_parameters(REPO / "config" / "backend.yaml")
    config = config.replace(mode="2d" if graph.dim == 2 else "3d")

    _log("reading ...")
    report["read"] = bench_read(bag)
    _log("decoding ...")
    report["decode"] = bench_decode(bag)

    _log("ingest (final optimization only, no output bag) ...")
    ingest_cfg = config.replace(optimization_period=10.0 * args.duration)
    for label, per_message in (("ingest", False), ("ingest_per_message", True)):
        res = best_ingest(bag, ingest_cfg, topics, args.repeat, per_message)
        t = res.summary["timing"]
        report[label] = {
            "odometry_messages": res.summary["messages_read"].get("odometry", 0),
            "keyframes": res.summary["keyframes"],
            "closures_accepted": res.summary["closures"]["accepted"],
            "seconds": t["wall_s"],
            "odometry_messages_per_s": t["odometry_messages_per_s"],
        }
        _log(f"  {label}: {t['odometry_messages_per_s']:.0f} odometry msg/s")
    for label, fast in (("ingest_rosbags_decode", False),):
        r = replay(bag, ingest_cfg, topics,
                   ReplayOptions(quiet=True, final_optimization=False, fast_decode=fast))
        report[label] = {"seconds": r.summary["timing"]["wall_s"],
                         "odometry_messages_per_s": r.summary["timing"][
                             "odometry_messages_per_s"]}

    if not args.skip_full:
        full_bag = bag
        if args.full_duration < args.duration:
            full_bag = work / "bag_full"
            if full_bag.exists():
                import shutil

                shutil.rmtree(full_bag)
            g2, t2 = simulate_source(args.scenario, int(args.full_duration) + 1, seed=11)
            write_bag(g2, full_bag, MakeBagConfig(rate_hz=args.rate, node_period_s=1.0,
                                                  closure_delay_s=0.5, seed=11), t2)
        _log(f"full replay of {min(args.full_duration, args.duration):g} s (optimization every "
             f"{args.period:g} s of bag time, outputs: {args.outputs}) ...")
        out = work / "replay"
        full_cfg = config.replace(optimization_period=args.period)
        res = replay(full_bag, full_cfg, topics, ReplayOptions(
            out_dir=out, overwrite=True, quiet=False, outputs=args.outputs))
        s = res.summary
        report["full"] = {
            "duration_s": min(args.full_duration, args.duration),
            "outputs": args.outputs,
            "odometry_messages": s["messages_read"].get("odometry", 0),
            "period_s": args.period,
            "keyframes": s["keyframes"],
            "closures_accepted": s["closures"]["accepted"],
            "closures_rejected": s["closures"]["rejected"],
            "closures_rejected_by_reason": s["closures"]["rejected_by_reason"],
            "optimizations": s["optimization"]["runs"],
            "published": s["optimization"]["published"],
            "solver_s": s["optimization"]["solver_time_s"],
            **{k: s["timing"][k] for k in ("wall_s", "optimize_s", "outputs_s", "ingest_s",
                                            "odometry_messages_per_s",
                                            "odometry_messages_per_s_ingest")},
            "ate_rmse_m": (s.get("accuracy") or {}).get("ate_rmse_m"),
            "output_bag_mb": sum(p.stat().st_size for p in (out / "output_bag").iterdir()) / 1e6,
        }
    print(render(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2, default=float) + "\n")
    if not args.keep:
        _log(f"(temporary files in {work}; pass --keep DIR to choose the place)")
    return 0


def render(r: dict) -> str:
    """Markdown report."""
    b, d, rd, ing = r["bag"], r["decode"], r["read"], r["ingest"]
    lines = [
        "# Offline replay benchmark",
        "",
        f"Bag: {b['odometry_messages']} odometry messages, {b['closures']} loop closures, "
        f"{b['nodes']} simulated nodes, {b['size_mb']:.1f} MB (written in "
        f"{b['write_bag_s']:.1f} s).",
        "",
        "| stage | result |",
        "|---|---|",
        f"| read raw messages (rosbags) | {rd['messages_per_s']:,.0f} msg/s |",
        f"| read + fast decode (replay's own share) | "
        f"{rd['read_decode_messages_per_s']:,.0f} msg/s |",
        f"| decode: rosbags deserialize_cdr | {d['rosbags_deserialize_cdr_us']:.1f} us/msg |",
        f"| decode: + msg_adapters reader | {d['msg_adapters_reader_us']:.1f} us/msg |",
        f"| decode: fast CDR decoder | {d['fast_decode_us']:.1f} us/msg |",
        f"| ingest (read + decode + back-end), fast decoder, odometry in runs | "
        f"{ing['odometry_messages_per_s']:,.0f} odometry msg/s ({ing['seconds']:.1f} s, "
        f"{ing['keyframes']} keyframes) |",
    ]
    if "ingest_per_message" in r:
        x = r["ingest_per_message"]
        lines.append(f"| ingest, odometry one message at a time | "
                     f"{x['odometry_messages_per_s']:,.0f} odometry msg/s ({x['seconds']:.1f} s) |")
    if "ingest_rosbags_decode" in r:
        x = r["ingest_rosbags_decode"]
        lines.append(f"| ingest, rosbags decoder | {x['odometry_messages_per_s']:,.0f} "
                     f"odometry msg/s ({x['seconds']:.1f} s) |")
    if "full" in r:
        f = r["full"]
        ate = f["ate_rmse_m"] or {}
        lines += [
            f"| full replay of {f['duration_s']:g} s ({f['odometry_messages']} odometry msgs), "
            f"optimize every {f['period_s']:g} s, outputs: {f['outputs']} | {f['wall_s']:.1f} s "
            f"wall: {f['optimize_s']:.1f} s optimizing ({f['optimizations']} runs), "
            f"{f['outputs_s']:.1f} s outputs ({f['published']} publications), "
            f"{f['ingest_s']:.1f} s ingest; {f['odometry_messages_per_s']:,.0f} odometry msg/s "
            f"overall |",
            f"| full replay result | {f['keyframes']} keyframes, {f['closures_accepted']} "
            f"closures accepted, {f['closures_rejected']} rejected "
            f"{f['closures_rejected_by_reason'] or ''}, ATE raw "
            f"{ate.get('raw_odometry', float('nan')):.3f} m -> optimized "
            f"{ate.get('optimized', float('nan')):.3f} m, output bag "
            f"{f['output_bag_mb']:.0f} MB |",
        ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())

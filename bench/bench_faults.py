"""Clock and odometry faults: keyframes mapped and ATE against the same stream without them.

Not a test; CI never runs it.  From the repository root::

    .venv/bin/python bench/bench_faults.py            # 2D manhattan and 3D helix
    .venv/bin/python bench/bench_faults.py --nodes 200

A stream with ground truth is made with make_bag's machinery without writing a bag
(:func:`graph_slam_backend.bags.simulated.bag_messages.bag_messages` on the bag form of a
:mod:`graph_slam_backend.eval.simulation` graph: 10 Hz odometry, ``delta`` covariances, loop
closures between odometry stamps, each recorded 0.5 s after its newer stamp).  It is fed to
a :class:`~graph_slam_backend.backend.facade.Backend` (defaults) in record order, optimizing
every 20 odometry messages and once at the end.  One fault is injected at 40 % of the
odometry messages:

* ``+3h stamp``: that one message is stamped 3 hours later;
* ``clock reset``: from there on the stamps start again at 1 s (the loop closures carry
  the stamps their messages were sent with);
* ``front-end restart``: a clock reset and the odometry starting again at the identity;
* ``teleport 5 m`` / ``teleport 50 m``: from there on every odometry pose is shifted by that
  much (a scan matcher that jumped and stayed);
* ``spike 1e5 m``: that one message is 1e5 m off.

Reported: keyframes mapped (relative to the clean run), segments started, the rejection
counters, and ATE (position RMSE after alignment, keyframes against the ground truth
interpolated at their true stamps) with its ratio to the clean run's.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from graph_slam_backend.backend import Backend  # noqa: E402
from graph_slam_backend.bags.simulated.bag_form import bag_form  # noqa: E402
from graph_slam_backend.bags.simulated.bag_messages import bag_messages  # noqa: E402
from graph_slam_backend.bags.simulated.make_bag_config import MakeBagConfig  # noqa: E402
from graph_slam_backend.eval.simulation import SimulationConfig, simulate  # noqa: E402
from graph_slam_backend.eval.trajectory_metrics import (  # noqa: E402
    absolute_trajectory_error,
    interpolate_reference,
)
from graph_slam_backend.geometry import group  # noqa: E402
from graph_slam_backend.params.config import BackendConfig  # noqa: E402

HOURS_3_NS = 3 * 3600 * 10**9
FAULTS = ("clean", "+3h stamp", "clock reset", "front-end restart", "teleport 5 m",
          "teleport 50 m", "spike 1e5 m")
OPTIMIZE_EVERY = 20


def stream(scenario: str, nodes: int, seed: int):
    """Simulate a stream: ``(messages, truth stamps, truth poses, dim)``."""
    sim = simulate(SimulationConfig(scenario=scenario, num_poses=nodes, seed=seed))
    graph = bag_form(sim.graph)
    messages = bag_messages(graph, MakeBagConfig(seed=seed), np.random.default_rng(seed))
    return messages, messages.node_stamps_ns, sim.ground_truth, graph.dim


def inject(fault: str, stamps: np.ndarray, poses7: np.ndarray, dim: int, at: int):
    """Faulted copies of the odometry stamps and poses."""
    stamps, poses7 = stamps.copy(), poses7.copy()
    g = group(dim)
    if fault == "+3h stamp":
        stamps[at] += HOURS_3_NS
    elif fault in ("clock reset", "front-end restart"):
        stamps[at:] = stamps[at:] - stamps[at] + 10**9
        if fault == "front-end restart":
            poses = g.from_pose7(poses7)
            poses7[at:] = g.to_pose7(g.between(poses[at], poses[at:]))
    elif fault.startswith("teleport"):
        poses7[at:, 0] += float(fault.split()[1])
    elif fault == "spike 1e5 m":
        poses7[at, 0] += 1e5
    return stamps, poses7


def run(fault: str, messages, truth_stamps, truth, dim: int) -> dict:
    """Feed one (faulted) stream to a Backend; return its keyframes, ATE and counters."""
    at = int(0.4 * messages.odometry_stamps_ns.size)
    original = messages.odometry_stamps_ns
    stamps, poses7 = inject(fault, original, messages.odometry_poses7, dim, at)
    to_original = dict(zip(stamps.tolist(), original.tolist(), strict=True))
    events = sorted(
        [(int(t), 0, i) for i, t in enumerate(original.tolist())]
        + [(int(t), 1, c) for c, t in enumerate(messages.closure_log_ns.tolist())]
    )
    backend = Backend(BackendConfig(mode=f"{dim}d"))
    start = time.perf_counter()
    for count, (_, kind, i) in enumerate(events):
        if kind == 0:
            backend.add_odometry(int(stamps[i]), poses7[i], messages.odometry_covariances[i])
        else:
            backend.add_loop_closure(
                int(stamps[messages.closure_older[i]]), int(stamps[messages.closure_newer[i]]),
                messages.closure_poses7[i], messages.closure_covariances[i],
            )
        if count % OPTIMIZE_EVERY == 0 and backend.needs_optimization:
            backend.optimize_now()
    if backend.needs_optimization:
        backend.optimize_now()
    seconds = time.perf_counter() - start
    kf_stamps = np.array([to_original.get(int(t), -1) for t in backend.keyframe_stamps()])
    mask, reference = interpolate_reference(kf_stamps, truth_stamps, truth)
    estimate = backend.keyframe_poses()[mask]
    ate = absolute_trajectory_error(estimate, reference).translation.rmse
    return {"keyframes": backend.num_keyframes, "ate": float(ate), "seconds": seconds,
            "counters": backend.counters}


def interesting(counters: dict) -> str:
    """The fault-related counters, as text."""
    keys = sorted(k for k, v in counters.items() if v and (
        k.startswith("odometry_rejected") or k.startswith("odometry_segments")
        or k in ("odometry_held", "odometry_clock_resets", "closures_rejected_inconsistent")
        or k.startswith("closures_rejected")))
    return ", ".join(f"{k.removeprefix('odometry_')}={counters[k]}" for k in keys)


def main(argv: list[str] | None = None) -> int:
    """Run every fault on the 2D and 3D streams; print a markdown table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, default=300)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    logging.getLogger("graph_slam_backend").setLevel(logging.ERROR)
    print("| stream | fault | keyframes | mapped | ATE [m] | x clean | time [s] | counters |")
    print("|---|---|---|---|---|---|---|---|")
    for scenario in ("manhattan", "helix"):
        messages, truth_stamps, truth, dim = stream(scenario, args.nodes, args.seed)
        clean = None
        for fault in FAULTS:
            result = run(fault, messages, truth_stamps, truth, dim)
            clean = clean or result
            print(
                f"| {scenario} {dim}D | {fault} | {result['keyframes']} | "
                f"{100.0 * result['keyframes'] / clean['keyframes']:.1f} % | "
                f"{result['ate']:.3f} | {result['ate'] / clean['ate']:.2f} | "
                f"{result['seconds']:.1f} | {interesting(result['counters'])} |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

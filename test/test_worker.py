"""The node's worker (``graph_slam_backend.ros.worker``, rclpy-free): no output waits for a solve.

A session holding a 3D helix of 1000 keyframes with its loop closures, never optimized, gets
a forced optimization (the ``~/optimize`` path); while it runs, odometry keeps arriving. The
publisher thread must publish those messages' corrected poses, and the map with the new
keyframe placed by odometry, before the solve's result; the result is published before the
future completes; the run is counted as lagging (``optimization_lag_ms`` in ``~/stats``).
The publication callable records what the node's ``OutputPublisher.publish`` would send.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future

import numpy as np

from graph_slam_backend.backend import Backend, OptimizationSummary
from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.geometry import group, pose_to_pose7
from graph_slam_backend.graph.pose_graph import EdgeKind
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.ros.worker import Worker
from graph_slam_backend.session.driver import Outputs, Session, SessionConfig
from msg_adapters import parse_frame_id_stamp

COV = np.diag([2.5e-3, 2.5e-3, 2.5e-3, 1e-4, 1e-4, 1e-4]).tolist()
STEP_NS = 100_000_000
T0 = 1_000_000_000
POSES = 500


def _stamp(k: int) -> int:
    return T0 + k * STEP_NS


def _helix_session() -> tuple[Session, np.ndarray]:
    """A session fed the helix's odometry and closures (no optimization yet)."""
    graph = simulate(SimulationConfig(scenario="helix", num_poses=POSES, seed=3)).graph
    odometry = np.flatnonzero(graph.edge_kind == EdgeKind.ODOMETRY)
    steps = graph.measurements[odometry[np.argsort(graph.edge_j[odometry])]]
    g = group(3)
    poses = np.empty((POSES, 7))
    poses[0] = graph.poses[0]
    for k, z in enumerate(steps, start=1):
        poses[k] = g.compose(poses[k - 1][None], z[None])[0]
    backend = Backend(BackendConfig(mode="3d", keyframe_distance=0.0, keyframe_angle=0.0,
                                    optimizer="batch", max_linear_speed=float("inf"),
                                    max_angular_speed=float("inf"),
                                    max_step_mahalanobis=float("inf")))
    session = Session(backend, parse_frame_id_stamp, SessionConfig(pose_per_message=True))
    backend.add_odometry_batch(np.array([_stamp(k) for k in range(POSES)]), poses,
                               np.repeat(np.asarray(COV)[None], POSES, axis=0))
    loops = np.flatnonzero(graph.edge_kind == EdgeKind.LOOP_CLOSURE)
    for e in loops.tolist():
        i, j = sorted((int(graph.edge_i[e]), int(graph.edge_j[e])))
        z = graph.measurements[e] if graph.edge_i[e] == i else g.inverse(graph.measurements[e])
        stamp_i = _stamp(i)
        session.loop_closure(_stamp(j), f"{stamp_i // 10**9}.{stamp_i % 10**9:09d}",
                             pose_to_pose7(z, 3), COV)
    session.take_outputs()
    return session, poses


class _Recorder:
    """What the worker published, with the monotonic time of each publication."""

    def __init__(self) -> None:
        self.sent: list[tuple[float, Outputs]] = []
        self.lock = threading.Lock()

    def __call__(self, outputs: Outputs) -> int:
        with self.lock:
            self.sent.append((time.monotonic(), outputs))
        return 1000 if outputs.graph else 0


def test_outputs_go_out_while_a_solve_runs_and_the_result_before_the_future():
    session, poses = _helix_session()
    lock = threading.Lock()
    sent = _Recorder()
    errors: list[str] = []
    worker = Worker(session, lock, sent, lambda: None, lambda: None,
                    type("Log", (), {"error": lambda self, m: errors.append(m)})(),
                    lambda: True)
    worker.start()
    future: Future = Future()
    submitted = time.monotonic()
    worker.submit(future)
    k, last = POSES, poses[-1].copy()
    try:
        while not future.done():  # odometry keeps arriving during the solve
            last[0] += 0.05
            with lock:
                session.odometry(_stamp(k), last, COV)
            worker.notify()
            k += 1
            time.sleep(0.005)
            assert time.monotonic() - submitted < 100.0, "the solve did not end"
        done = time.monotonic()
        summary = future.result()
    finally:
        worker.stop()
    assert not errors
    assert isinstance(summary, OptimizationSummary) and summary.keyframes >= POSES
    with sent.lock:
        log = list(sent.sent)
    result_at = max(t for t, out in log if out.graph and t <= done)  # the result's publication
    before = [out for t, out in log if submitted < t < result_at]
    assert any(out.poses for out in before), "corrected poses waited for the solve"
    assert any(out.graph for out in before), "the map with the new keyframes waited"
    assert sum(len(out.poses) for _, out in log) <= k - POSES  # each at most once
    lag = worker.lag.as_dict()
    assert lag["count"] == 1 and lag["max_ms"] > 0.0

"""A simulated graph streamed through the back-end as a bag would be: shared by the benches.

The graph is brought into bag form and its messages are computed as ``make_bag`` writes them
(:func:`graph_slam_backend.bags.simulated.bag_messages.bag_messages`: odometry at ``rate_hz``,
closures
at stamps between the nodes, each recorded ``closure_delay`` after its newer stamp), then fed
in record-time order into a :class:`~graph_slam_backend.session.driver.Session`, which
optimizes on its timer (``optimization_period`` of bag time) exactly as ``bags.replay`` does,
plus one final optimization.  Every node becomes a keyframe, so the keyframe poses compare
with the ground truth one to one.  The back-end runs with the shipped robust defaults
(``BackendConfig``'s kernel and gate) unless overridden.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graph_slam_backend.backend import Backend
from graph_slam_backend.bags.simulated.bag_form import bag_form
from graph_slam_backend.bags.simulated.bag_from_graph import MakeBagResult
from graph_slam_backend.bags.simulated.bag_messages import bag_messages
from graph_slam_backend.bags.simulated.make_bag_config import MakeBagConfig
from graph_slam_backend.eval.trajectory_metrics import absolute_trajectory_error
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.session.driver import Session, SessionConfig

#: The robust settings of the shipped configuration (``make_bag`` turns them off).
ROBUST_FIELDS = ("loop_closure_kernel", "loop_closure_kernel_width", "odometry_kernel",
                 "loop_closure_max_error", "loop_closure_verify")


@dataclass
class StreamOutcome:
    """What streaming a graph did: the estimate, its ATE and the closure decisions."""

    poses: np.ndarray
    ate: float
    counters: dict[str, int]
    wrong_rejected: int
    wrong_total: int
    true_rejected: int
    true_total: int
    optimizations: int
    seconds: float
    run_ms: dict


def _parse_stamp(frame_id: str) -> int:
    return int(frame_id)


def bag_session(graph: PoseGraph, truth: np.ndarray, node_period_s: float,
                optimization_period: float, session_config: SessionConfig,
                seed: int = 0, **overrides: object):  # noqa: ANN201 - (Session, BagMessages)
    """Return a session as ``replay`` makes it for ``graph``'s bag, and the bag's messages.

    The replay parameters of the bag, the robust defaults, ``overrides`` on top; the
    messages as ``make_bag`` writes them (:func:`events` orders them, :func:`take` feeds one).
    """
    cfg = MakeBagConfig(node_period_s=node_period_s, seed=seed)
    bg = bag_form(graph)
    messages = bag_messages(bg, cfg, np.random.default_rng(cfg.seed))
    made = MakeBagResult(
        path=Path("."), graph=bg, ground_truth=truth, node_stamps_ns=messages.node_stamps_ns,
        node_period_ns=messages.node_period_ns, messages_per_node=messages.messages_per_node,
        odometry_messages=int(messages.odometry_stamps_ns.size),
        closure_messages=int(messages.closure_log_ns.size),
        wrong_closures=np.zeros(0, np.int64), closure_stamps_ns=messages.closure_stamps_ns,
        config=cfg)
    defaults = {f.name: f.default for f in dataclasses.fields(BackendConfig)
                if f.name in ROBUST_FIELDS}
    config = made.backend_config(optimization_period=optimization_period,
                                 **{**defaults, **overrides})
    return Session(Backend(config), _parse_stamp, session_config), messages


def events(messages) -> list[tuple[int, int, int]]:  # noqa: ANN001 - BagMessages
    """``(log time, 0 odometry / 1 closure, index)`` of the bag's messages, in record order."""
    out = [(int(t), 0, k) for k, t in enumerate(messages.odometry_stamps_ns.tolist())]
    out += [(int(t), 1, k) for k, t in enumerate(messages.closure_log_ns.tolist())]
    out.sort()
    return out


def take(session: Session, messages, kind: int, k: int) -> None:  # noqa: ANN001
    """Give the session one message of :func:`events`."""
    stamps = messages.odometry_stamps_ns
    if kind == 0:
        session.odometry(int(stamps[k]), messages.odometry_poses7[k],
                         messages.odometry_covariances[k])
    else:
        session.loop_closure(int(stamps[messages.closure_newer[k]]),
                             str(int(stamps[messages.closure_older[k]])),
                             messages.closure_poses7[k], messages.closure_covariances[k])


def stream_graph(graph: PoseGraph, truth: np.ndarray, wrong: np.ndarray | None = None,
                 node_period_s: float = 0.5, optimization_period: float = 2.0,
                 **overrides: object) -> StreamOutcome:
    """Stream ``graph`` through a back-end (see the module docstring) and score the result.

    ``wrong`` marks the edges known to be wrong (for the rejection counts); ``overrides`` are
    :class:`BackendConfig` fields on top of the replay parameters and the robust defaults.
    """
    start = time.perf_counter()
    session, messages = bag_session(graph, truth, node_period_s, optimization_period,
                                    SessionConfig(outputs_on_input=False), **overrides)
    optimizations = _feed(session, messages)
    session.backend.end_of_input()  # as bags.replay does after the last message
    if session.optimize_now(force=True) is not None:
        optimizations += 1
    backend = session.backend
    poses = backend.keyframe_poses()
    ate = absolute_trajectory_error(poses, truth).translation.rmse
    counters = backend.counters
    kept = _kept_pairs(backend.graph)
    pairs = np.stack([np.minimum(graph.edge_i, graph.edge_j),
                      np.maximum(graph.edge_i, graph.edge_j)], 1)
    loops = graph.edge_kind == EdgeKind.LOOP_CLOSURE
    wrong = np.zeros(graph.num_edges, bool) if wrong is None else np.asarray(wrong, bool)
    hit = loops & np.array([tuple(p) not in kept for p in pairs.tolist()], dtype=bool)
    return StreamOutcome(
        poses=poses, ate=float(ate), counters=counters,
        wrong_rejected=int((hit & wrong).sum()), wrong_total=int(wrong.sum()),
        true_rejected=int((hit & loops & ~wrong).sum()), true_total=int((loops & ~wrong).sum()),
        optimizations=optimizations, seconds=time.perf_counter() - start,
        run_ms=session.stats()["optimization_run_ms"])


def _kept_pairs(graph: PoseGraph) -> set[tuple[int, int]]:
    """Pose pairs ``(older, newer)`` of the graph's loop closures."""
    loops = graph.edge_kind == EdgeKind.LOOP_CLOSURE
    return {(min(a, b), max(a, b)) for a, b in zip(graph.edge_i[loops].tolist(),
                                                     graph.edge_j[loops].tolist(), strict=True)}


def _feed(session: Session, messages) -> int:
    """Feed the odometry and closures in record order, ticking the timer; return the runs."""
    runs = 0
    for log_time, kind, k in events(messages):
        for tick in session.timer_ticks(log_time):
            session.tick(tick)
            if session.optimize_now() is not None:
                runs += 1
        take(session, messages, kind, k)
    return runs

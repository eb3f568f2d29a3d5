"""Writing the bag of a pose graph: :func:`write_bag` and what it wrote, :class:`MakeBagResult`.

The graph is brought into bag form (:mod:`~graph_slam_backend.bags.simulated.bag_form`), some
closures
are made wrong if asked, its messages are computed
(:mod:`~graph_slam_backend.bags.simulated.bag_messages`)
and written in record-time order with :class:`~graph_slam_backend.bags.bag_io.bag_writer.BagWriter`,
together with the ground truth if given.  The bag's content is described in
:mod:`graph_slam_backend.bags.simulated.make_bag`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from graph_slam_backend.bags.simulated.bag_form import bag_form, corrupt_closures, edge_covariances
from graph_slam_backend.bags.simulated.bag_messages import BagMessages, bag_messages
from graph_slam_backend.bags.simulated.make_bag_config import NS, MakeBagConfig
from graph_slam_backend.geometry import group
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.params.parameters_file import parameters_yaml
from msg_adapters import POSE_WITH_COVARIANCE_TYPE

__all__ = ["MakeBagResult", "write_bag"]

# Kinds of the record-time schedule; at equal times they are written in this order.
_ODOMETRY, _CLOSURE, _TRUTH_POSE, _TRUTH_PATH = range(4)


@dataclass
class MakeBagResult:
    """What :func:`write_bag` wrote.

    Attributes
    ----------
    path
        The bag folder.
    graph
        The graph in bag form (see :func:`~graph_slam_backend.bags.simulated.bag_form.bag_form`):
        what
        a replay with :meth:`backend_parameters` rebuilds; compare with
        ``solver.optimize(graph)``.
    ground_truth
        True node poses ``(N, 3|7)`` or ``None``.
    node_stamps_ns
        ``(N,)`` stamps of the nodes.
    node_period_ns, messages_per_node
        Timing of the odometry.
    odometry_messages, closure_messages
        Message counts.
    wrong_closures
        Edge indices (in :attr:`graph`) of the closures made wrong on purpose.
    closure_stamps_ns
        ``(L, 2)`` stamps ``(t_i, t_j)`` of the closure messages.
    config
        The settings used.
    """

    path: Path
    graph: PoseGraph
    ground_truth: np.ndarray | None
    node_stamps_ns: np.ndarray
    node_period_ns: int
    messages_per_node: int
    odometry_messages: int
    closure_messages: int
    wrong_closures: np.ndarray
    closure_stamps_ns: np.ndarray
    config: MakeBagConfig = field(default_factory=MakeBagConfig)

    def backend_parameters(self, **overrides: object) -> dict[str, object]:
        """Back-end parameters under which the replay rebuilds :attr:`graph` exactly.

        Every node becomes a keyframe (time criterion = node period; distance and angle
        criteria off), the whole odometry is kept for re-anchoring, the variance limits are
        wide enough not to clamp any edge covariance, and the optimization is plain least
        squares (no robust kernel, no loop-closure consistency gate), as
        ``solver.optimize(graph)``.

        Parameters
        ----------
        **overrides
            Parameters to set on top (any :class:`BackendConfig` field).

        Returns
        -------
        dict
            ``{name: value}`` for :class:`BackendConfig` or a ``ros__parameters`` mapping.
        """
        covs = edge_covariances(self.graph)
        diag = np.diagonal(covs, axis1=1, axis2=2) if covs.size else np.ones((1, 1))
        params: dict[str, object] = {
            "mode": f"{self.graph.dim}d",
            "odom_frame": self.config.odom_frame,
            "base_frame": self.config.base_frame,
            "map_frame": self.config.map_frame,
            "keyframe_distance": math.inf,
            "keyframe_angle": 4.0,
            "keyframe_time": self.node_period_ns / NS,
            "odometry_covariance": self.config.odometry_covariance,
            "closure_queue_size": max(100, self.closure_messages + 1),
            "min_variance": float(min(1e-9, 0.01 * diag.min())),
            "max_variance": float(max(1e6, 100.0 * diag.max())),
            "relative_covariance_floor": float(min(1e-6, 1e-4 * diag.min())),
            "max_iterations": 100,
            # plain least squares, as solver.optimize on the graph: no kernel, no gate
            "loop_closure_kernel": "none",
            "odometry_kernel": "none",
            "loop_closure_max_error": 0.0,
        }
        params.update(overrides)
        return params

    def backend_config(self, **overrides: object) -> BackendConfig:
        """:meth:`backend_parameters` as a back-end configuration (``BackendConfig``)."""
        return BackendConfig(**self.backend_parameters(**overrides))

    def write_parameters(self, path: str | Path, **overrides: object) -> Path:
        """Write :meth:`backend_parameters` as a ROS 2 parameters file (``/**`` key)."""
        path = Path(path)
        path.write_text(parameters_yaml(self.backend_config(**overrides)))
        return path


def write_bag(
    graph: PoseGraph,
    out: str | Path,
    config: MakeBagConfig | None = None,
    ground_truth: np.ndarray | None = None,
    source: str = "",
) -> MakeBagResult:
    """Write the bag of a pose graph (see :mod:`graph_slam_backend.bags.simulated.make_bag`).

    Parameters
    ----------
    graph
        Source graph; it is brought into :func:`bag_form` first (not modified).
    out
        Bag folder to create (must not exist).
    config
        Settings; ``wrong_closure_fraction`` corrupts closures of the bag-form copy.
    ground_truth
        True node poses ``(N, 3|7)`` (written as the ground-truth topic), or ``None``.
    source
        Description recorded in ``metadata.yaml``'s ``custom_data``.

    Returns
    -------
    MakeBagResult

    Raises
    ------
    ValueError
        If the graph has fewer than two poses, is not in order (see :func:`bag_form`), or
        the ground truth has the wrong shape.
    """
    cfg = config or MakeBagConfig()
    rng = np.random.default_rng(cfg.seed)
    bg = bag_form(graph)
    wrong = corrupt_closures(bg, cfg.wrong_closure_fraction, rng)
    if bg.num_poses < 2:
        raise ValueError("the graph needs at least two poses")
    messages = bag_messages(bg, cfg, rng)
    truth = None if ground_truth is None else np.asarray(ground_truth, dtype=float)
    if truth is not None and truth.shape != (bg.num_poses, bg.pose_size):
        raise ValueError(
            f"ground truth must be ({bg.num_poses}, {bg.pose_size}), got {truth.shape}"
        )
    closures = int(np.count_nonzero(bg.edge_kind == EdgeKind.LOOP_CLOSURE))
    custom = {
        "generator": "graph_slam_backend.bags.make_bag",  # a format tag, kept
        "source": source or "graph",
        "mode": f"{bg.dim}d",
        "nodes": str(bg.num_poses),
        "node_period_ns": str(messages.node_period_ns),
        "messages_per_node": str(messages.messages_per_node),
        "odometry_covariance": cfg.odometry_covariance,
        "closures": str(closures),
        "wrong_closures": str(wrong.size),
        "seed": str(cfg.seed),
    }
    truth7 = None if truth is None else group(bg.dim).to_pose7(truth)
    out = Path(out)
    _write_messages(out, cfg, messages, truth7, custom)
    return MakeBagResult(
        path=out,
        graph=bg,
        ground_truth=truth,
        node_stamps_ns=messages.node_stamps_ns,
        node_period_ns=messages.node_period_ns,
        messages_per_node=messages.messages_per_node,
        odometry_messages=int(messages.odometry_stamps_ns.size),
        closure_messages=closures,
        wrong_closures=wrong,
        closure_stamps_ns=messages.closure_stamps_ns,
        config=cfg,
    )


def _schedule(
    messages: BagMessages, truth_format: str | None
) -> list[tuple[int, int, int]]:
    """``(record time, kind, index)`` of every message, sorted (ties: by kind, index).

    ``truth_format`` ``'poses'``: one ground-truth pose per node at its stamp; ``'path'``:
    one path after the last odometry or closure; ``None``: no ground truth.
    """
    stamps, closure_log = messages.odometry_stamps_ns, messages.closure_log_ns
    events = [(t, _ODOMETRY, i) for i, t in enumerate(stamps.tolist())]
    events += [(t, _CLOSURE, i) for i, t in enumerate(closure_log.tolist())]
    if truth_format == "poses":
        events += [(t, _TRUTH_POSE, i) for i, t in enumerate(messages.node_stamps_ns.tolist())]
    elif truth_format == "path":
        events.append((int(max(stamps[-1], closure_log.max(initial=0))), _TRUTH_PATH, 0))
    events.sort()
    return events


def _write_messages(
    out: Path,
    cfg: MakeBagConfig,
    messages: BagMessages,
    truth7: np.ndarray | None,
    custom: dict[str, str],
) -> None:
    """Write the odometry, closures and ground truth (``(N, 7)`` or ``None``) to ``out``."""
    from graph_slam_backend.bags.bag_io import LATCHED_QOS, BagWriter, make_qos
    from msg_adapters import (
        RosbagsTypes,
        format_frame_id_stamp,
        make_path,
        make_pose_stamped,
        make_pose_with_covariance_stamped,
    )

    types = RosbagsTypes()
    truth_format = None if truth7 is None else cfg.ground_truth_format
    stamps = messages.odometry_stamps_ns.tolist()
    node_stamps = messages.node_stamps_ns
    with BagWriter(out, typestore=types.typestore, custom_data=custom) as writer:
        writer.add_topic(cfg.odometry_topic, POSE_WITH_COVARIANCE_TYPE)
        writer.add_topic(cfg.loop_closure_topic, POSE_WITH_COVARIANCE_TYPE, make_qos(depth=100))
        if truth_format == "poses":
            writer.add_topic(cfg.ground_truth_topic, "geometry_msgs/msg/PoseStamped")
        elif truth_format == "path":
            writer.add_topic(cfg.ground_truth_topic, "nav_msgs/msg/Path", LATCHED_QOS)
        for log_time, kind, idx in _schedule(messages, truth_format):
            if kind == _ODOMETRY:
                msg = make_pose_with_covariance_stamped(
                    types, stamps[idx], cfg.odom_frame, messages.odometry_poses7[idx],
                    messages.odometry_covariances[idx])
                writer.write(cfg.odometry_topic, log_time, msg)
            elif kind == _CLOSURE:
                older = format_frame_id_stamp(stamps[messages.closure_older[idx]])
                msg = make_pose_with_covariance_stamped(
                    types, stamps[messages.closure_newer[idx]], older,
                    messages.closure_poses7[idx], messages.closure_covariances[idx])
                writer.write(cfg.loop_closure_topic, log_time, msg)
            elif kind == _TRUTH_POSE:
                msg = make_pose_stamped(types, int(node_stamps[idx]), cfg.map_frame, truth7[idx])
                writer.write(cfg.ground_truth_topic, log_time, msg)
            else:
                msg = make_path(types, log_time, cfg.map_frame, node_stamps, truth7)
                writer.write(cfg.ground_truth_topic, log_time, msg)

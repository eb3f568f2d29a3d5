"""Replay's parameters: back-end configuration and topic names from the node's parameters file.

The file is resolved as the node resolves it, by the one reader of parameters files
(:func:`~graph_slam_backend.params.parameters_file.node_parameters`, rcl's rules: the
sections whose key names the node, ``/graph_slam_backend`` by default, or a wildcard that
matches it, applied in the order of the file).  ROS-level parameters (``use_sim_time``,
``qos_overrides``, ``start_type_description_service``) and the node's own (``graph_file``,
``autosave_period``, ``reset_archives``) do not apply offline: accepted, and named once in
the log.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.params.parameter_table import (
    ROS_BUILTIN_PARAMETERS,
    config_from_parameters,
)
from graph_slam_backend.params.parameters_file import (
    DEFAULT_NODE,
    node_parameters,
    read_parameters_file,
)

__all__ = ["DEFAULT_NODE_NAME", "ReplayTopics", "load_parameters", "node_parameters"]

#: The bags.replay logger (warnings of a replay come from one logger).
LOG = logging.getLogger("graph_slam_backend.bags.replay")
#: The live node's full name (``ros2 run graph_slam_backend node``), whose entries replay reads.
DEFAULT_NODE_NAME = DEFAULT_NODE
#: Parameters of the node that an offline replay has no use for.
NODE_ONLY_PARAMETERS = frozenset({"graph_file", "autosave_period", "reset_archives"})


@dataclass
class ReplayTopics:
    """Topic names: inputs (from the parameters) and the outputs the node publishes."""

    odometry: str = "odometry"
    loop_closure: str = "loop_closure"
    ground_truth: str = "ground_truth"
    optimized_path: str = "optimized_path"
    corrected_pose: str = "corrected_pose"
    map_to_odom: str = "map_to_odom"
    graph_markers: str = "graph_markers"

    @staticmethod
    def _canonical(name: str) -> str:
        return name.lstrip("/")

    def find(self, wanted: str, available: dict) -> str | None:
        """Find the bag topic matching ``wanted`` with or without a leading slash."""
        for name in available:
            if self._canonical(name) == self._canonical(wanted):
                return name
        return None


def load_parameters(
    path: str | Path | None, node_name: str | None = None
) -> tuple[BackendConfig, ReplayTopics]:
    """Back-end configuration and topic names from the node's ROS 2 parameters file.

    Parameters
    ----------
    path
        The parameters YAML (``None``: defaults).
    node_name
        The node whose entries to read: its full name (``/robot/graph_slam_backend``) or its
        name in the root namespace (default :data:`DEFAULT_NODE_NAME`); see
        :func:`~graph_slam_backend.params.parameters_file.node_parameters`.

    Notes
    -----
    Topic parameters (``odometry_topic``, ``loop_closure_topic``, ``ground_truth_topic``,
    ``optimized_path_topic``, ``corrected_pose_topic``, ``map_to_odom_topic``,
    ``graph_markers_topic``) are taken from the file when present; every other key must be
    a parameter of the table or one of the ROS-level ones.
    """
    topics = ReplayTopics()
    if path is None:
        return BackendConfig(), topics
    merged = node_parameters(read_parameters_file(path), node_name or DEFAULT_NODE_NAME)
    topic_keys = {f"{name}_topic": name for name in topics.__dataclass_fields__}
    known = set(BackendConfig.__dataclass_fields__)
    for key, attr in topic_keys.items():
        value = merged.get(key)
        if key not in known:
            merged.pop(key, None)
        if isinstance(value, str) and value:
            setattr(topics, attr, value)
    defaults = BackendConfig()
    ignored = sorted(k for k in merged if k in ROS_BUILTIN_PARAMETERS
                     or k.startswith("qos_overrides.")
                     or (k in NODE_ONLY_PARAMETERS and merged[k] != getattr(defaults, k)))
    if ignored:
        LOG.warning("parameters file %s: %s do not apply offline (replay runs on bag time, "
                 "without DDS, and saves no graph file): ignored", path, ", ".join(ignored))
    config = config_from_parameters(
        {k: v for k, v in merged.items() if not k.startswith("qos_overrides.")})
    return config, topics

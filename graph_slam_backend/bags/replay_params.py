"""Replay's parameters: back-end configuration and topic names from the node's parameters file.

The file is resolved as the node resolves it: the sections that apply to the node are the
wildcard ones (``/**``, ``/**/graph_slam_backend``, ``graph_slam_*``...) and then those that
name it (``graph_slam_backend``, ``/graph_slam_backend``, ``/ns/graph_slam_backend``, or a
namespace mapping holding the node's entry, as ``ros2 param dump`` and nested files write
it), merged in that order.  ROS-level parameters (``use_sim_time``, ``qos_overrides``,
``start_type_description_service``) and the node's own (``graph_file``,
``autosave_period``, ``reset_archives``) do not apply offline: accepted, and named once in the log.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from graph_slam_backend.backend.config import BackendConfig, ConfigError
from graph_slam_backend.backend.parameter_table import (
    ROS_BUILTIN_PARAMETERS,
    config_from_parameters,
)

__all__ = ["DEFAULT_NODE_NAME", "ReplayTopics", "load_parameters", "node_parameters"]

#: The bags.replay logger (warnings of a replay come from one logger).
LOG = logging.getLogger("graph_slam_backend.bags.replay")
#: The live node's name (``ros2 run graph_slam_backend node``), whose entry replay reads.
DEFAULT_NODE_NAME = "graph_slam_backend"
#: Parameters of the node that an offline replay has no use for.
NODE_ONLY_PARAMETERS = frozenset({"graph_file", "autosave_period", "reset_archives"})
_PARAMS = "ros__parameters"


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


def _sections(data: Any, prefix: str = "") -> list[tuple[str, Any]]:
    """Every ``(node key, ros__parameters)`` of a parameters file, namespaces joined, in order."""
    if not isinstance(data, dict):
        raise ConfigError("parameters file: top level must be a mapping of node names")
    found: list[tuple[str, Any]] = []
    for key, entry in data.items():
        name = f"{prefix}/{str(key).strip('/')}" if prefix else str(key)
        if not isinstance(entry, dict):
            raise ConfigError(f"parameters file: entry {name!r} has no {_PARAMS!r}")
        if _PARAMS in entry:
            found.append((name, entry[_PARAMS]))
        else:  # a namespace: its entries are nodes (or deeper namespaces)
            found.extend(_sections(entry, name))
    return found


def _key_pattern(key: str) -> re.Pattern[str]:
    """Compile a node key (``**`` any segments, ``*`` any characters of one segment)."""
    parts = key.strip("/").split("/")
    regex = "/".join(".*" if p == "**" else "[^/]*".join(map(re.escape, p.split("*")))
                     for p in parts)
    return re.compile(regex.replace(".*/", "(?:.*/)?"))


def _applies(key: str, node_name: str) -> tuple[bool, bool]:
    """Tell whether a node key applies to ``node_name`` and whether it is a wildcard."""
    wildcard = "*" in key
    target = node_name.strip("/")
    if wildcard:
        names = [target] if "/" in target else [target, f"any/{target}"]
        return any(_key_pattern(key).fullmatch(n) for n in names), True
    key = key.strip("/")
    if "/" in target:  # a fully qualified name: that node only
        return key == target, False
    return key == target or key.endswith("/" + target), False


def node_parameters(data: Any, node_name: str = DEFAULT_NODE_NAME) -> dict[str, Any]:
    """Merge the parameters that apply to ``node_name``: wildcard sections, then its own.

    Parameters
    ----------
    data
        The parsed parameters file.
    node_name
        The node's name (``graph_slam_backend``: in any namespace) or its fully qualified
        name (``/robot/graph_slam_backend``).

    Returns
    -------
    dict
        ``{parameter: value}``.

    Raises
    ------
    ConfigError
        Malformed file, or no section that applies to the node while others exist.
    """
    if data is None:
        return {}
    sections = _sections(data)
    wild: list[dict] = []
    own: list[dict] = []
    for key, params in sections:
        applies, wildcard = _applies(key, node_name)
        if not applies:
            continue
        if params is None:
            params = {}
        if not isinstance(params, dict):
            raise ConfigError(f"parameters file: {key!r}.{_PARAMS} must be a mapping")
        (wild if wildcard else own).append(params)
    if sections and not (wild or own):
        raise ConfigError(
            f"parameters file: no entry applies to node {node_name!r} (entries: "
            f"{', '.join(k for k, _ in sections)}); pass --node-name to choose one")
    merged: dict[str, Any] = {}
    for params in wild + own:
        merged.update(params)
    return merged


def load_parameters(
    path: str | Path | None, node_name: str | None = None
) -> tuple[BackendConfig, ReplayTopics]:
    """Back-end configuration and topic names from the node's ROS 2 parameters file.

    Parameters
    ----------
    path
        The parameters YAML (``None``: defaults).
    node_name
        The node whose entries to read (default :data:`DEFAULT_NODE_NAME`); see
        :func:`node_parameters`.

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
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"parameters file {path}: {exc}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"parameters file {path}: invalid YAML: {exc}") from exc
    merged = node_parameters(data, node_name or DEFAULT_NODE_NAME)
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

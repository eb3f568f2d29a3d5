"""Replay's parameters: back-end configuration and topic names from a parameters file."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from graph_slam_backend.backend.config import BackendConfig, ConfigError
from graph_slam_backend.backend.parameters_file import config_from_yaml_dict

__all__ = ["ReplayTopics", "load_parameters"]


@dataclass
class ReplayTopics:
    """Topic names: inputs (from the parameters) and the outputs the node publishes."""

    odometry: str = "odometry"
    loop_closure: str = "loop_closure"
    ground_truth: str = "ground_truth"
    optimized_path: str = "optimized_path"
    corrected_pose: str = "corrected_pose"
    map_to_odom: str = "map_to_odom"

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
    """Back-end configuration and topic names from a ROS 2 parameters file.

    Parameters
    ----------
    path
        The parameters YAML (``None``: defaults).
    node_name
        Node entry to read (see :func:`graph_slam_backend.backend.config.config_from_yaml_dict`).

    Notes
    -----
    Topic parameters (``odometry_topic``, ``loop_closure_topic``, ``ground_truth_topic``,
    ``optimized_path_topic``, ``corrected_pose_topic``, ``map_to_odom_topic``) are taken
    from the configuration if it declares them, else from the file's ``ros__parameters``.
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
    names = {f"{name}_topic": name for name in topics.__dataclass_fields__}
    raw: dict[str, Any] = {}
    if isinstance(data, dict):
        for key, entry in data.items():
            if isinstance(entry, dict) and isinstance(entry.get("ros__parameters"), dict):
                if key == "/**" or node_name is None or key.strip("/").endswith(
                        node_name.strip("/")):
                    raw.update(entry["ros__parameters"])
    known = set(BackendConfig.__dataclass_fields__)
    unknown_topics = {k for k in raw if k in names and k not in known}
    if unknown_topics:  # topic parameters the config table does not declare
        stripped = {
            key: {**entry, "ros__parameters": {
                k: v for k, v in entry["ros__parameters"].items() if k not in unknown_topics
            }} if isinstance(entry, dict) and isinstance(entry.get("ros__parameters"), dict)
            else entry
            for key, entry in data.items()
        }
        config = config_from_yaml_dict(stripped, node_name=node_name)
    else:
        config = config_from_yaml_dict(data, node_name=node_name)
    for key, attr in names.items():
        value = getattr(config, key, None) if key in known else raw.get(key)
        if isinstance(value, str) and value:
            setattr(topics, attr, value)
    return config, topics


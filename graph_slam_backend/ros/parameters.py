"""The node's parameters: declared from the configuration table, validated by it.

No rclpy import: the node is passed in (``declare_parameter``, ``get_parameter``); the
result type of the set-parameters callback comes from ``rcl_interfaces``.
"""

from __future__ import annotations

from typing import Any

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult

from graph_slam_backend.backend.config import BackendConfig, ConfigError, parameter_descriptors

__all__ = ["LIVE_CONFIG_FIELDS", "NodeParameters"]

#: Configuration fields that the node applies at once when changed at run time.
LIVE_CONFIG_FIELDS = frozenset(
    {"optimization_period", "publish_tf", "graph_file", "autosave_period", "odometry_timeout",
     "odometry_message_type", "odometry_reliability", "tf_publish_period",
     "transform_timeout"}
)


class NodeParameters:
    """Every :func:`parameter_descriptors` entry as a dynamically typed node parameter.

    Dynamic typing lets ``-p keyframe_distance:=1`` (an integer) through; the
    configuration's validation checks types and ranges.

    Parameters
    ----------
    node
        The ``rclpy.node.Node`` to declare them on.
    """

    def __init__(self, node: Any) -> None:
        self._node = node
        self.names = [d.name for d in parameter_descriptors()]
        for d in parameter_descriptors():
            node.declare_parameter(d.name, d.default, ParameterDescriptor(
                description=d.description, dynamic_typing=True))

    def values(self) -> dict[str, Any]:
        """``{name: value}`` of the declared parameters."""
        return {name: self._node.get_parameter(name).value for name in self.names}

    def config(self, changes: dict[str, Any] | None = None) -> BackendConfig:
        """Build the configuration of the current values, with ``changes`` (raises ConfigError)."""
        values = {**self.values(), **(changes or {})}
        return BackendConfig(**{name: values[name] for name in self.names})

    def check(self, parameters: list[Any]) -> SetParametersResult:
        """Set-parameters callback: refuse a change that makes the configuration invalid."""
        changes = {p.name: p.value for p in parameters if p.name in self.names}
        if not changes:
            return SetParametersResult(successful=True)
        try:
            self.config(changes)
        except ConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def changed(self, parameters: list[Any]) -> tuple[set[str], list[str]]:
        """Names among ``parameters`` that are ours, and those applied only at a reset."""
        names = {p.name for p in parameters} & set(self.names)
        return names, sorted(names - LIVE_CONFIG_FIELDS)

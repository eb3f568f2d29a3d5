"""The node's parameters: declared from the configuration table, validated by it.

The table's read-only fields (:func:`~graph_slam_backend.params.live_config.read_only_fields`:
frames, ``mode``, ``graph_file``, ...) are declared ``read_only``, so ``ros2 param describe``
shows it and rclpy itself refuses to set them; their values come from the start-up
parameters (``-p``, a parameters file).  rclpy's own refusal (``Trying to set a read-only
parameter``) does not say how to change one, so the parameter services' entry point
(``set_parameters_atomically``, which ``~/set_parameters`` calls for each parameter) asks
:meth:`NodeParameters.refuse_read_only` first, whose reason says to restart the node
(:func:`~graph_slam_backend.params.live_config.read_only_reason`).  Every other parameter is
live: the node applies an accepted change at once.

No rclpy import: the node is passed in (``declare_parameter``, ``get_parameter``); the
result type of the set-parameters callback comes from ``rcl_interfaces``.
"""

from __future__ import annotations

from typing import Any

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult

from graph_slam_backend.params.config import BackendConfig, ConfigError
from graph_slam_backend.params.live_config import read_only_fields, read_only_reason
from graph_slam_backend.params.parameter_table import parameter_descriptors

__all__ = ["READ_ONLY_FIELDS", "NodeParameters", "ReadOnlyRefusal"]

#: Configuration fields declared read-only: rclpy refuses to change them while the node runs.
READ_ONLY_FIELDS = read_only_fields()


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
        descriptors = parameter_descriptors()
        self.names = [d.name for d in descriptors]
        for d in descriptors:
            node.declare_parameter(d.name, d.default, ParameterDescriptor(
                description=d.description, dynamic_typing=True,
                read_only=d.name in READ_ONLY_FIELDS))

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

    def refuse_read_only(self, parameters: list[Any]) -> SetParametersResult | None:
        """Return the refusal of a set naming read-only parameters (how to change them), or None.

        Any set of one is refused, as rclpy refuses it, even to its current value.
        """
        frozen = [p.name for p in parameters if p.name in READ_ONLY_FIELDS]
        if not frozen:
            return None
        return SetParametersResult(successful=False, reason=read_only_reason(frozen))

    def changed(self, parameters: list[Any]) -> set[str]:
        """Return the names among ``parameters`` that are ours."""
        return {p.name for p in parameters} & set(self.names)


class ReadOnlyRefusal:
    """Mixin of the node classes: refuse read-only parameters with how to change them.

    Listed before rclpy's ``Node`` (or ``LifecycleNode``) among the bases; the node keeps
    its :class:`~graph_slam_backend.ros.node_core.NodeCore` in ``_core``.
    """

    def set_parameters_atomically(self, parameter_list: list[Any]) -> Any:
        """Refuse read-only parameters with how to change them, else set as rclpy does.

        The entry point of the ``~/set_parameters`` and ``~/set_parameters_atomically``
        services (:meth:`NodeParameters.refuse_read_only`; rclpy's own refusal does not say
        how to change them).
        """
        core = getattr(self, "_core", None)
        refused = None if core is None else core.refuse_read_only(parameter_list)
        return refused or super().set_parameters_atomically(parameter_list)

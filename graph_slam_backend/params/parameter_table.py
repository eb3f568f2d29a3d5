"""The parameter table as rows, and a configuration from a ``ros__parameters`` mapping.

Both read :class:`~graph_slam_backend.params.config.BackendConfig`'s field metadata: the ROS
node declares its parameters from :func:`parameter_descriptors`, and the parameters files
(node, replay) are turned into a configuration by :func:`config_from_parameters`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, NamedTuple

from graph_slam_backend.params.config import BackendConfig, ConfigError
from graph_slam_backend.params.live_config import read_only_fields

__all__ = [
    "ROS_BUILTIN_PARAMETERS",
    "ParameterDescriptor",
    "config_from_parameters",
    "parameter_descriptors",
]

#: ``ros__parameters`` keys that belong to rclpy itself, not to the back-end; ignored.
ROS_BUILTIN_PARAMETERS = frozenset(
    {"use_sim_time", "qos_overrides", "start_type_description_service"}
)



class ParameterDescriptor(NamedTuple):
    """One row of the parameter table: unpacks as ``name, default, description``."""

    name: str
    default: Any
    description: str


def parameter_descriptors() -> list[ParameterDescriptor]:
    """Return the parameter table: ``(name, default, description)`` for every parameter.

    Defaults are fresh copies (lists of float for ``double[]`` parameters).  Allowed
    values are appended to the description of choice parameters.
    """
    out, read_only = [], read_only_fields()
    for f in dataclasses.fields(BackendConfig):
        default = f.default_factory() if f.default is dataclasses.MISSING else f.default
        description = f.metadata["description"]
        choices = f.metadata.get("choices")
        if choices is not None:
            description = f"{description} One of: {', '.join(choices)}."
        if f.name in read_only:
            description += " Read-only: fixed when the node starts (-p, parameters file)."
        out.append(ParameterDescriptor(f.name, default, description))
    return out


def config_from_parameters(values: Mapping[str, Any], strict: bool = True) -> BackendConfig:
    """Build a :class:`BackendConfig` from ``{name: value}``; missing names keep defaults.

    ``strict``: refuse unknown names (rclpy built-ins such as ``use_sim_time`` are ignored).
    """
    if not isinstance(values, Mapping):
        raise ConfigError(f"ros__parameters: must be a mapping (got {type(values).__name__})")
    names = {f.name for f in dataclasses.fields(BackendConfig)}
    kwargs = {}
    for key, value in values.items():
        if key in names:
            kwargs[key] = value
        elif strict and key not in ROS_BUILTIN_PARAMETERS:
            raise ConfigError(f"{key}: unknown parameter")
    return BackendConfig(**kwargs)

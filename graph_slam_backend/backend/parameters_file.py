"""ROS 2 parameters files of the back-end: reading them and generating ``config/backend.yaml``.

A ROS 2 parameters file maps node keys to ``{ros__parameters: {...}}``; ``'/**'`` applies
to every node, other keys name one node (``name``, ``/name`` or ``/namespace/name``).

* :func:`config_from_yaml_dict` resolves those sections for one node (wildcard first, then
  the node's own entries) into a validated
  :class:`~graph_slam_backend.backend.config.BackendConfig`;
* :func:`load_config` reads such a file (``yaml`` is imported only there);
* :func:`parameters_yaml` writes one with every parameter of the table, commented, which is
  ``config/backend.yaml`` (``make config`` regenerates it).

Every name here is also importable from :mod:`graph_slam_backend.backend.config`.
"""

from __future__ import annotations

import dataclasses
import math
import textwrap
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from graph_slam_backend.backend.config import BackendConfig, ConfigError
from graph_slam_backend.backend.parameter_table import (
    config_from_parameters,
    parameter_descriptors,
)

__all__ = ["config_from_yaml_dict", "load_config", "parameters_yaml"]

#: The node key that applies to every node.
WILDCARD_KEY = "/**"


def _node_key_matches(key: str, node_name: str) -> bool:
    """Whether a parameters-file key (``name``, ``/name``, ``/ns/name``) names ``node_name``."""
    key = key.strip("/")
    node_name = node_name.strip("/")
    return key == node_name or key.endswith("/" + node_name)


def _selected_keys(data: Mapping[Any, Any], node_name: str | None) -> list[str]:
    """Select the node keys that apply, in the order they are merged (wildcard first)."""
    keys = [k for k in data if isinstance(k, str)]
    selected = [k for k in keys if k == WILDCARD_KEY]
    others = [k for k in keys if k != WILDCARD_KEY]
    if node_name is not None:
        selected += [k for k in others if _node_key_matches(k, node_name)]
    elif len(others) == 1:
        selected += others
    elif len(others) > 1:
        raise ConfigError(
            f"parameters file: several node entries {others}; pass node_name to choose one"
        )
    return selected


def config_from_yaml_dict(
    data: Any, node_name: str | None = None, strict: bool = True
) -> BackendConfig:
    """Build a configuration from a parsed ROS 2 parameters file.

    Parameters
    ----------
    data
        ``{node_key: {'ros__parameters': {...}}}``.  ``'/**'`` applies to every node and
        is applied first; then the entries whose key names ``node_name`` (``name``,
        ``/name`` or ``/namespace/name``).  With ``node_name=None`` the wildcard and, if
        the file has exactly one other node key, that one are used.
    node_name
        Name of the node whose parameters to read.
    strict
        Refuse unknown parameter names.

    Returns
    -------
    BackendConfig
        The merged, validated configuration.

    Raises
    ------
    ConfigError
        Malformed file structure, ambiguous node entries, unknown parameter or invalid value.
    """
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError("parameters file: top level must be a mapping of node names")
    merged: dict[str, Any] = {}
    for key in _selected_keys(data, node_name):
        entry = data[key]
        if not isinstance(entry, Mapping) or "ros__parameters" not in entry:
            raise ConfigError(f"parameters file: entry {key!r} has no 'ros__parameters'")
        params = entry["ros__parameters"] or {}
        if not isinstance(params, Mapping):
            raise ConfigError(f"parameters file: {key!r}.ros__parameters must be a mapping")
        merged.update(params)
    return config_from_parameters(merged, strict=strict)


def load_config(
    path: str | Path, node_name: str | None = None, strict: bool = True
) -> BackendConfig:
    """Read a ROS 2 parameters YAML file into a validated :class:`BackendConfig`.

    Parameters
    ----------
    path
        The parameters file.
    node_name, strict
        As :func:`config_from_yaml_dict`.

    Returns
    -------
    BackendConfig

    Raises
    ------
    ConfigError
        Unreadable/invalid YAML, no usable entry, unknown parameter or invalid value.
    """
    import yaml

    try:
        with open(path, encoding="utf-8") as stream:
            data = yaml.safe_load(stream)
    except OSError as exc:
        raise ConfigError(f"parameters file {path}: {exc}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"parameters file {path}: invalid YAML: {exc}") from exc
    return config_from_yaml_dict(data, node_name=node_name, strict=strict)


def _yaml_scalar(value: Any) -> str:
    """Format a YAML 1.1 literal that both PyYAML and the rcl parser read back as the same type."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        if math.isinf(value):
            return ".inf" if value > 0 else "-.inf"
        text = repr(value)
        if "e" in text and "." not in text.split("e")[0]:
            mantissa, exponent = text.split("e")
            text = f"{mantissa}.0e{exponent}"
        return text if ("." in text or "e" in text) else text + ".0"
    if isinstance(value, list):
        return "[" + ", ".join(_yaml_scalar(v) for v in value) + "]"
    return str(value)


def parameters_yaml(config: BackendConfig | None = None, node_key: str = WILDCARD_KEY) -> str:
    """Generate a commented ROS 2 parameters file with every parameter (``config/backend.yaml``).

    Parameters
    ----------
    config
        Values to write (default: the defaults).
    node_key
        Top-level key: ``'/**'`` (any node) or a node name.

    Returns
    -------
    str
        The file's text: a header, then one commented entry per parameter in table order,
        with a heading where the table opens a section.
    """
    config = config or BackendConfig()
    lines = [
        "# Parameters of the graph SLAM back-end (graph_slam_backend.backend.config).",
        "# Every parameter is listed with its default. '/**' applies to any node name; put",
        "# the node's name instead (e.g. 'graph_slam_backend:') to target one node.",
        "# Offline: graph_slam_backend.backend.parameters_file.load_config(path, node_name=None).",
        f"{node_key}:",
        "  ros__parameters:",
    ]
    sections = {f.name: f.metadata.get("section") for f in dataclasses.fields(BackendConfig)}
    for name, _, description in parameter_descriptors():
        if sections[name]:
            title = f"    # --- {sections[name]} "
            lines.extend(["", title + "-" * max(3, 92 - len(title))])
        lines.extend("    # " + text for text in textwrap.wrap(description, 88))
        lines.append(f"    {name}: {_yaml_scalar(getattr(config, name))}")
    return "\n".join(lines) + "\n"

"""ROS 2 parameters files of the back-end: reading them and generating ``config/backend.yaml``.

A ROS 2 parameters file maps node keys to ``{ros__parameters: {...}}``.  This module reads
them with the rules of rcl, the parser the live node's ``--params-file`` goes through, so
that every offline reader (``replay``, :func:`load_config`) gives a node the values the
node itself gets from the same file (``test/test_params_file_rules.py`` starts the
node on the same files):

* a key is a node's fully qualified name, ``/namespace/name``; a key without a leading
  ``/`` is the same (``graph_slam_backend`` is ``/graph_slam_backend``: the root
  namespace, not any namespace), and a nested mapping is a namespace
  (``robot: {graph_slam_backend: ...}`` is ``/robot/graph_slam_backend``);
* each segment is a name of letters, digits and ``_``, or a wildcard: ``*`` is exactly one
  segment, ``**`` any number of them (none too): ``/**`` applies to every node,
  ``/**/graph_slam_backend`` to the node in any namespace, ``/*`` to every node of the root
  namespace.  rcl refuses a file with another segment (``graph_slam_*``), and so do we;
* every section that applies is applied in the order of the file, a later one overriding
  an earlier one (a ``/**`` written after the node's own section wins over it).

:func:`node_parameters` resolves a parsed file for one node, :func:`config_from_yaml_dict`
and :func:`load_config` into a validated
:class:`~graph_slam_backend.params.config.BackendConfig`; :func:`read_parameters_file`
reads the YAML (``yaml`` is imported only there); :func:`parameters_yaml` writes a file with
every parameter of the table, commented, which is ``config/backend.yaml`` (``make config``
regenerates it).

Every name here is also importable from :mod:`graph_slam_backend.params.config`.
"""

from __future__ import annotations

import dataclasses
import math
import re
import textwrap
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from graph_slam_backend.params.config import BackendConfig, ConfigError
from graph_slam_backend.params.parameter_table import (
    config_from_parameters,
    parameter_descriptors,
)

__all__ = [
    "DEFAULT_NODE",
    "config_from_yaml_dict",
    "fully_qualified",
    "load_config",
    "node_key_applies",
    "node_parameters",
    "parameter_sections",
    "parameters_yaml",
    "read_parameters_file",
]

#: The node key that applies to every node.
WILDCARD_KEY = "/**"
#: The live node as ``ros2 run graph_slam_backend node`` starts it (root namespace).
DEFAULT_NODE = "/graph_slam_backend"
_PARAMS = "ros__parameters"
#: A segment of a node key that rcl accepts: a name, ``*`` or ``**``.
_SEGMENT = re.compile(r"[A-Za-z0-9_]+|\*\*?")
#: A name segment of a fully qualified node name, in a key's regular expression.
_NAME = "/[A-Za-z0-9_]+"


def fully_qualified(node_name: str) -> str:
    """``/namespace/name`` of a node given as that or as a name in the root namespace."""
    return "/" + node_name.strip("/")


def parameter_sections(data: Any, prefix: str = "") -> list[tuple[str, Any]]:
    """Every ``(node key, ros__parameters)`` of a parsed file, fully qualified, in file order.

    Raises
    ------
    ConfigError
        Not a mapping of node keys, an entry without ``ros__parameters``, or a key segment
        rcl refuses.
    """
    if not isinstance(data, Mapping):
        raise ConfigError("parameters file: top level must be a mapping of node names")
    found: list[tuple[str, Any]] = []
    for key, entry in data.items():
        name = f"{prefix}{fully_qualified(str(key))}"
        bad = [seg for seg in name.strip("/").split("/") if not _SEGMENT.fullmatch(seg)]
        if bad:
            raise ConfigError(
                f"parameters file: node key {name!r}: segment {bad[0]!r} is neither a name "
                "(letters, digits, '_') nor a wildcard ('*' one segment, '**' any number); "
                "rcl refuses such a file")
        if not isinstance(entry, Mapping):
            raise ConfigError(f"parameters file: entry {name!r} has no {_PARAMS!r}")
        if _PARAMS in entry:
            found.append((name, entry[_PARAMS]))
        else:  # a namespace: its entries are nodes (or deeper namespaces)
            found.extend(parameter_sections(entry, name))
    return found


def node_key_applies(key: str, node: str) -> bool:
    """Whether the node key ``key`` applies to the node whose full name is ``node``."""
    regex = "".join("(?:" + _NAME + ")*" if seg == "**" else _NAME if seg == "*"
                    else "/" + re.escape(seg) for seg in key.strip("/").split("/"))
    return re.fullmatch(regex, fully_qualified(node)) is not None


def node_parameters(data: Any, node_name: str | None = None) -> dict[str, Any]:
    """Merge the parameters that apply to one node, in the order of the file (rcl's rules).

    Parameters
    ----------
    data
        The parsed parameters file (``None``: empty).
    node_name
        The node's fully qualified name (``/robot/graph_slam_backend``) or its name in the
        root namespace (``graph_slam_backend``).  ``None``: the one node the file names
        (its wildcard sections apply to any), :data:`DEFAULT_NODE` when it names none.

    Returns
    -------
    dict
        ``{parameter: value}``.

    Raises
    ------
    ConfigError
        Malformed file; ``node_name=None`` and several nodes named; no section that
        applies to the node while others exist.
    """
    if data is None:
        return {}
    sections = parameter_sections(data)
    if node_name is None:
        named = list(dict.fromkeys(k for k, _ in sections if "*" not in k))
        if len(named) > 1:
            raise ConfigError(f"parameters file: several node entries ({', '.join(named)}); "
                              "pass node_name to choose one")
        node_name = named[0] if named else DEFAULT_NODE
    node = fully_qualified(node_name)
    merged: dict[str, Any] = {}
    applied = False
    for key, params in sections:
        if not node_key_applies(key, node):
            continue
        if not isinstance(params, Mapping | None):
            raise ConfigError(f"parameters file: {key!r}.{_PARAMS} must be a mapping")
        merged.update(params or {})
        applied = True
    if sections and not applied:
        raise ConfigError(
            f"parameters file: no entry applies to node {node!r} (entries: "
            f"{', '.join(k for k, _ in sections)}); pass the node's full name, e.g. "
            "/robot/graph_slam_backend (node_name; replay: --node-name)")
    return merged


def config_from_yaml_dict(
    data: Any, node_name: str | None = None, strict: bool = True
) -> BackendConfig:
    """Build a configuration from a parsed ROS 2 parameters file.

    Parameters
    ----------
    data
        ``{node_key: {'ros__parameters': {...}}}``, resolved by :func:`node_parameters`.
    node_name
        The node whose parameters to read, as :func:`node_parameters` takes it.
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
    return config_from_parameters(node_parameters(data, node_name), strict=strict)


def read_parameters_file(path: str | Path) -> Any:
    """Parse a parameters YAML file (raises ConfigError naming the file when it cannot)."""
    import yaml

    try:
        with open(path, encoding="utf-8") as stream:
            return yaml.safe_load(stream)
    except OSError as exc:
        raise ConfigError(f"parameters file {path}: {exc}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"parameters file {path}: invalid YAML: {exc}") from exc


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
    return config_from_yaml_dict(read_parameters_file(path), node_name=node_name, strict=strict)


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
        "# Parameters of the graph SLAM back-end (graph_slam_backend.params.config).",
        "# Every parameter is listed with its default. '/**' applies to any node; put the",
        "# node's full name instead (e.g. '/graph_slam_backend:') to target one node.",
        "# Offline: graph_slam_backend.params.parameters_file.load_config(path, node_name=None).",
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

"""How a parameter of the table is declared and how its value is checked.

:func:`declare` makes a :class:`~graph_slam_backend.params.config.BackendConfig` field that
carries its description and its checks in the field metadata; :func:`check_field`
validates (and normalizes the type of) a value against them, raising :class:`ConfigError`
with a message naming the parameter.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import field
from typing import Any

__all__ = ["MIN_AUTOSAVE_PERIOD", "ConfigError", "check_combinations", "check_field", "copy_value",
           "declare"]

#: The shortest autosave period (seconds; 0 is off): a save rewrites the whole graph.
MIN_AUTOSAVE_PERIOD = 1.0


class ConfigError(ValueError):
    """A configuration value (or file) is invalid; the message names the parameter."""


def declare(default: Any, description: str, **extra: Any) -> Any:
    """Declare a dataclass field carrying its description (and optional checks).

    Parameters
    ----------
    default
        Default value (a list default is copied for every instance).
    description
        What the parameter does (written to the parameters file and the ROS descriptor).
    **extra
        Field metadata read by the checks: ``choices`` (allowed strings), ``kind='frame'``
        (a frame id), ``kind='path'`` (a file path: always read-only while the node runs,
        see ``live_config.read_only_fields``), ``minimum`` (inclusive lower bound),
        ``positive`` (``> 0``; for a list, every item), ``allow_inf`` (accept ``inf``
        floats), ``length`` (list length), and ``section`` (heading opened by this field in
        the generated parameters file).
    """
    metadata = {"description": description, **extra}
    if isinstance(default, list):
        value = list(default)
        return field(default_factory=lambda: list(value), metadata=metadata)
    return field(default=default, metadata=metadata)


def copy_value(value: Any) -> Any:
    """Copy a list value (other values are immutable and returned as they are)."""
    return list(value) if isinstance(value, list) else value


def _field_type(f: dataclasses.Field) -> str:
    """Return a field's declared type name ('str', 'float', 'int', 'bool', 'list[float]')."""
    return f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))


def _check_float(name: str, value: Any, meta: Mapping[str, Any]) -> float:
    """Validate a number as ``float``: not NaN, finite unless ``allow_inf``, within its bound."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{name}: must be a number (got {value!r})")
    value = float(value)
    if math.isnan(value) or (math.isinf(value) and not meta.get("allow_inf", False)):
        raise ConfigError(f"{name}: must be finite (got {value!r})")
    _check_minimum(name, value, meta)
    return value


def _check_int(name: str, value: Any, meta: Mapping[str, Any]) -> int:
    """Validate an integer (an integral float is accepted) as ``int``, within its bound."""
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise ConfigError(f"{name}: must be an integer (got {value!r})")
    _check_minimum(name, value, meta)
    return int(value)


def _check_minimum(name: str, value: float, meta: Mapping[str, Any]) -> None:
    """Check the lower bound of a number: ``positive`` (``> 0``) or ``minimum`` (inclusive)."""
    if meta.get("positive", False):
        if not value > 0.0:
            raise ConfigError(f"{name}: must be > 0.0 (got {value!r})")
        return
    minimum = meta.get("minimum")
    if minimum is not None and not value >= minimum:
        raise ConfigError(f"{name}: must be >= {minimum} (got {value!r})")


def _check_float_list(name: str, value: Any, meta: Mapping[str, Any]) -> list[float]:
    """Validate a sequence of finite numbers as ``list[float]``.

    It must have ``length`` items (when set), each ``> 0`` if ``positive``.
    """
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise ConfigError(f"{name}: must be a list of numbers (got {value!r})")
    items = list(value)
    length = meta.get("length")
    if length is not None and len(items) != length:
        raise ConfigError(f"{name}: must have {length} values (got {len(items)})")
    out = []
    for k, item in enumerate(items):
        if isinstance(item, bool) or not isinstance(item, (int, float)):
            raise ConfigError(f"{name}[{k}]: must be a number (got {item!r})")
        item = float(item)
        if not math.isfinite(item):
            raise ConfigError(f"{name}[{k}]: must be finite (got {item!r})")
        if meta.get("positive", False) and item <= 0.0:
            raise ConfigError(f"{name}[{k}]: must be > 0 (got {item!r})")
        out.append(item)
    return out


def check_field(f: dataclasses.Field, value: Any) -> Any:
    """Validate (and normalize the type of) one field value."""
    name, meta, kind = f.name, f.metadata, _field_type(f)
    if kind == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{name}: must be a string (got {value!r})")
        choices = meta.get("choices")
        if choices is not None and value not in choices:
            allowed = ", ".join(repr(c) for c in choices)
            raise ConfigError(f"{name}: unknown value {value!r} (allowed: {allowed})")
        if meta.get("kind") == "frame" and (not value or value.startswith("/")):
            raise ConfigError(f"{name}: must be a non-empty frame id without '/' (got {value!r})")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{name}: must be true or false (got {value!r})")
        return value
    if kind == "float":
        return _check_float(name, value, meta)
    if kind == "int":
        return _check_int(name, value, meta)
    if kind == "list[float]":
        return _check_float_list(name, value, meta)
    raise ConfigError(f"{name}: unsupported parameter type {kind}")  # pragma: no cover


def check_combinations(cfg: Any) -> None:
    """Check the rules that tie a ``BackendConfig``'s fields together (each valid alone)."""
    frames = (cfg.map_frame, cfg.odom_frame, cfg.base_frame)
    if len(set(frames)) != 3:
        raise ConfigError(f"map_frame, odom_frame, base_frame: must be distinct (got {frames})")
    if 0.0 < cfg.autosave_period < MIN_AUTOSAVE_PERIOD:
        raise ConfigError(
            f"autosave_period: must be 0 (off) or at least {MIN_AUTOSAVE_PERIOD} s "
            f"(got {cfg.autosave_period})"
        )
    if cfg.odometry_history_size == 1:
        raise ConfigError("odometry_history_size: must be 0 (unbounded) or >= 2 (got 1)")
    if cfg.min_variance >= cfg.max_variance:
        raise ConfigError(
            f"min_variance: must be below max_variance "
            f"(got {cfg.min_variance} >= {cfg.max_variance})"
        )

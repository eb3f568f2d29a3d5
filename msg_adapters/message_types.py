"""Message-type namespaces: one interface over rclpy and rosbags message classes.

The builders in :mod:`msg_adapters.builders` construct output messages through
a namespace object so that the same code produces real rclpy messages (for
the node) or ``rosbags`` dataclasses (for offline bag tools):

>>> types = RosbagsTypes()                       # doctest: +SKIP
>>> types.Pose                                   # the class            # doctest: +SKIP
>>> types.new("Time", sec=1, nanosec=2)          # filled with defaults # doctest: +SKIP

Short names (``"Pose"``, ``"Marker"``...) listed in :data:`SHORT_NAMES` are
available as attributes and may be used with :meth:`MessageTypes.new`; any full
name ``"pkg/msg/Name"`` works with :meth:`MessageTypes.get` and ``new``.

Nothing is imported at module import time: :class:`RclpyTypes` imports the
``*_msgs`` Python packages on first use of a type, :class:`RosbagsTypes`
imports :mod:`rosbags.typesys` when instantiated.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = [
    "ODOMETRY_TYPE",
    "POSE_WITH_COVARIANCE_TYPE",
    "SHORT_NAMES",
    "MessageTypes",
    "RclpyTypes",
    "RosbagsTypes",
    "msgtype_of",
]

#: Short attribute name -> full ROS 2 message type name.
SHORT_NAMES: dict[str, str] = {
    "Time": "builtin_interfaces/msg/Time",
    "Duration": "builtin_interfaces/msg/Duration",
    "Header": "std_msgs/msg/Header",
    "ColorRGBA": "std_msgs/msg/ColorRGBA",
    "Point": "geometry_msgs/msg/Point",
    "Quaternion": "geometry_msgs/msg/Quaternion",
    "Vector3": "geometry_msgs/msg/Vector3",
    "Pose": "geometry_msgs/msg/Pose",
    "PoseStamped": "geometry_msgs/msg/PoseStamped",
    "PoseWithCovariance": "geometry_msgs/msg/PoseWithCovariance",
    "PoseWithCovarianceStamped": "geometry_msgs/msg/PoseWithCovarianceStamped",
    "Twist": "geometry_msgs/msg/Twist",
    "TwistWithCovariance": "geometry_msgs/msg/TwistWithCovariance",
    "Transform": "geometry_msgs/msg/Transform",
    "TransformStamped": "geometry_msgs/msg/TransformStamped",
    "Path": "nav_msgs/msg/Path",
    "Odometry": "nav_msgs/msg/Odometry",
    "Marker": "visualization_msgs/msg/Marker",
    "MarkerArray": "visualization_msgs/msg/MarkerArray",
    "Clock": "rosgraph_msgs/msg/Clock",
    "TFMessage": "tf2_msgs/msg/TFMessage",
}
#: Full names of the two input message types (odometry may be either; closures the first).
POSE_WITH_COVARIANCE_TYPE = SHORT_NAMES["PoseWithCovarianceStamped"]
ODOMETRY_TYPE = SHORT_NAMES["Odometry"]


def _full_name(name: str) -> str:
    if "/" in name:
        return name
    try:
        return SHORT_NAMES[name]
    except KeyError:
        raise KeyError(f"unknown short message name {name!r}; use 'pkg/msg/Name'") from None


def msgtype_of(msg: object) -> str:
    """Full type name (``'pkg/msg/Name'``) of an rclpy or rosbags message.

    Parameters
    ----------
    msg
        A message instance (or class) of either family.

    Returns
    -------
    str
        E.g. ``'geometry_msgs/msg/PoseStamped'``.
    """
    name = getattr(msg, "__msgtype__", None)
    if isinstance(name, str):
        return name
    cls = msg if isinstance(msg, type) else type(msg)
    pkg = cls.__module__.split(".", 1)[0]
    return f"{pkg}/msg/{cls.__name__}"


class MessageTypes:
    """Base class of the message-type namespaces.

    Attributes
    ----------
    family : str
        ``'rclpy'`` or ``'rosbags'``.
    """

    family: str = ""

    def __init__(self) -> None:
        self._classes: dict[str, type] = {}

    # -- lookup ------------------------------------------------------------ #
    def get(self, name: str) -> type:
        """Message class for a short or full type name (cached)."""
        full = _full_name(name)
        cls = self._classes.get(full)
        if cls is None:
            cls = self._load(full)
            self._classes[full] = cls
        return cls

    def __getattr__(self, name: str) -> type:
        if name in SHORT_NAMES:
            return self.get(name)
        raise AttributeError(f"{type(self).__name__} has no attribute {name!r}")

    def _load(self, full: str) -> type:  # pragma: no cover - abstract
        raise NotImplementedError

    # -- construction / (de)serialization ---------------------------------- #
    def new(self, name: str, **fields: Any) -> Any:
        """Construct a message; fields not given take their ROS defaults."""
        raise NotImplementedError  # pragma: no cover

    def serialize(self, msg: object) -> bytes:
        """CDR-serialize a message of this family (ROS 2 wire / bag format)."""
        raise NotImplementedError  # pragma: no cover

    def deserialize(self, raw: bytes | memoryview, name: str) -> Any:
        """Deserialize CDR bytes into a message of this family."""
        raise NotImplementedError  # pragma: no cover

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class RclpyTypes(MessageTypes):
    """Namespace of real rclpy (rosidl-generated) message classes."""

    family = "rclpy"

    def _load(self, full: str) -> type:
        pkg, kind, cls_name = full.split("/")
        module = importlib.import_module(f"{pkg}.{kind}")
        return getattr(module, cls_name)

    def new(self, name: str, **fields: Any) -> Any:
        """Construct ``cls(**fields)``; rosidl classes default missing fields."""
        return self.get(name)(**fields)

    def serialize(self, msg: object) -> bytes:
        """``rclpy.serialization.serialize_message``."""
        from rclpy.serialization import serialize_message

        return serialize_message(msg)

    def deserialize(self, raw: bytes | memoryview, name: str) -> Any:
        """``rclpy.serialization.deserialize_message`` into ``get(name)``."""
        from rclpy.serialization import deserialize_message

        return deserialize_message(bytes(raw), self.get(name))


_NUMPY_DTYPES = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
    "int8": np.int8,
    "int16": np.int16,
    "int32": np.int32,
    "int64": np.int64,
    "uint8": np.uint8,
    "uint16": np.uint16,
    "uint32": np.uint32,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}
_SCALAR_DEFAULTS: dict[str, Any] = {"bool": False, "string": "", "wstring": ""}

# ROS 2 default values that differ from "zero" (from the .msg definitions).
_FIELD_DEFAULT_OVERRIDES: dict[tuple[str, str], Any] = {
    ("geometry_msgs/msg/Quaternion", "w"): 1.0,
}


class RosbagsTypes(MessageTypes):
    """Namespace of ``rosbags`` message dataclasses.

    Parameters
    ----------
    typestore
        An existing :class:`rosbags.typesys.store.Typestore` (e.g. one with
        custom types registered).  Default: ``get_typestore(Stores.ROS2_JAZZY)``.
    """

    family = "rosbags"

    def __init__(self, typestore: Any = None) -> None:
        super().__init__()
        if typestore is None:
            from rosbags.typesys import Stores, get_typestore

            typestore = get_typestore(Stores.ROS2_JAZZY)
        self.typestore = typestore
        self._defaults: dict[str, list[tuple[str, Callable[[], Any]]]] = {}

    def _load(self, full: str) -> type:
        try:
            return self.typestore.types[full]
        except KeyError:
            raise KeyError(f"message type {full!r} is not in the rosbags typestore") from None

    # -- defaults ----------------------------------------------------------- #
    def _factory(self, owner: str, field: str, desc: tuple[Any, Any]) -> Callable[[], Any]:
        """Return a zero-argument callable producing the default of a field."""
        override = _FIELD_DEFAULT_OVERRIDES.get((owner, field))
        if override is not None:
            return lambda: override
        node, arg = desc
        kind = getattr(node, "name", str(node))
        if kind == "BASE":
            base = arg[0]
            value = _SCALAR_DEFAULTS.get(base, 0.0 if base.startswith("float") else 0)
            return lambda: value
        if kind == "NAME":
            return lambda: self.new(arg)
        if kind in ("ARRAY", "SEQUENCE"):
            (sub_node, sub_arg), count = arg
            length = int(count) if kind == "ARRAY" else 0
            sub_kind = getattr(sub_node, "name", str(sub_node))
            if sub_kind == "BASE" and sub_arg[0] in _NUMPY_DTYPES:
                dtype = _NUMPY_DTYPES[sub_arg[0]]
                return lambda: np.zeros(length, dtype=dtype)
            element = self._factory(owner, field + "[]", (sub_node, sub_arg))
            return lambda: [element() for _ in range(length)]
        raise TypeError(f"unsupported field kind {kind!r} in {owner}.{field}")

    def _field_defaults(self, full: str) -> list[tuple[str, Callable[[], Any]]]:
        cached = self._defaults.get(full)
        if cached is None:
            _, fields = self.typestore.fielddefs[full]
            cached = [(fname, self._factory(full, fname, desc)) for fname, desc in fields]
            self._defaults[full] = cached
        return cached

    def new(self, name: str, **fields: Any) -> Any:
        """Construct a dataclass, filling fields not given with ROS defaults.

        Numeric arrays / sequences default to empty or zero numpy arrays (the
        representation rosbags itself uses), nested messages to their own
        defaults, ``Quaternion.w`` to 1.
        """
        full = _full_name(name)
        cls = self.get(full)
        for fname, factory in self._field_defaults(full):
            if fname not in fields:
                fields[fname] = factory()
        return cls(**fields)

    def serialize(self, msg: object) -> bytes:
        """``typestore.serialize_cdr`` (little endian), as bytes."""
        return bytes(self.typestore.serialize_cdr(msg, msgtype_of(msg)))

    def deserialize(self, raw: bytes | memoryview, name: str) -> Any:
        """``typestore.deserialize_cdr``."""
        return self.typestore.deserialize_cdr(raw, _full_name(name))

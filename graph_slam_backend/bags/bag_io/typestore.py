"""The ``rosbags`` typestore of ROS 2 Jazzy, and message types read from a bag's definitions.

One Jazzy typestore is shared by the whole process (:func:`jazzy_typestore`); it is never
extended.  A bag may carry types the store does not know (custom messages): their
definitions, stored with each connection (``ros2msg`` text or IDL), are parsed by
:func:`definition_types` and registered by :func:`with_types` into a private copy.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["definition_types", "jazzy_typestore", "with_types"]

#: Separator between the sections of a stored message definition (80 ``=``).
_SECTION = "=" * 80 + "\n"
_TYPESTORE: Any = None


def jazzy_typestore() -> Any:
    """Return the shared ``rosbags`` typestore of ROS 2 Jazzy (created on first use)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def definition_types(msgtype: str, text: str) -> dict[str, Any]:
    r"""Parse a message definition stored in a bag into types for ``typestore.register``.

    Parameters
    ----------
    msgtype
        Full type name of the connection (``pkg/msg/Name``).
    text
        Its stored definition: IDL (``=====\nIDL: pkg/msg/Name\n...`` sections) or
        ``ros2msg`` (the main definition, then ``=====\nMSG: pkg/Name\n...`` sections for the
        types it uses).

    Returns
    -------
    dict
        Type name -> ``rosbags`` field definition, every type of the text.
    """
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    types: dict[str, Any] = {}
    if text.startswith(_SECTION + "IDL: "):
        for part in text.split(_SECTION)[1:]:
            types.update(get_types_from_idl(part.split("\n", 1)[1]))
        return types
    sections = text.split(_SECTION)
    types.update(get_types_from_msg(sections[0], msgtype))
    for section in sections[1:]:
        header, _, body = section.partition("\n")
        name = header.removeprefix("MSG: ").strip()
        if "/msg/" not in name:
            name = name.replace("/", "/msg/", 1)
        types.update(get_types_from_msg(body, name))
    return types


def with_types(store: Any, types: Mapping[str, Any]) -> Any:
    """``store`` with ``types`` registered (those it lacks); the shared store is not changed.

    Parameters
    ----------
    store
        A ``rosbags`` typestore.
    types
        Type name -> field definition (as :func:`definition_types` returns).

    Returns
    -------
    Any
        ``store`` itself, or, if it is the shared :func:`jazzy_typestore` and ``types`` is
        not empty, a new private Jazzy typestore holding them.
    """
    if not types:
        return store
    if store is _TYPESTORE:  # never extend the shared store: use a private one
        from rosbags.typesys import Stores, get_typestore

        store = get_typestore(Stores.ROS2_JAZZY)
    store.register({k: v for k, v in types.items() if k not in store.types})
    return store

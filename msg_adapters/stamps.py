"""Time stamps: ``builtin_interfaces/Time`` <-> integer nanoseconds.

All arithmetic is on Python integers; no float ever touches a stamp.

Loop-closure messages carry the stamp of the older keyframe ``t_i`` in
``header.frame_id`` as decimal seconds with nine decimals, e.g.
``"1712.250000000"``.  :func:`parse_frame_id_stamp` and
:func:`format_frame_id_stamp` convert that text exactly.
"""

from __future__ import annotations

import re
from numbers import Integral
from typing import Any

import numpy as np

__all__ = [
    "NS_PER_S",
    "format_frame_id_stamp",
    "ns_to_sec_nanosec",
    "ns_to_stamp",
    "parse_frame_id_stamp",
    "stamp_to_ns",
]

NS_PER_S = 1_000_000_000
_INT32_MIN = -(2**31)
_INT32_MAX = 2**31 - 1

# Digits are ASCII only (re.ASCII): "\d" would otherwise accept e.g. Arabic-Indic digits.
_FRAME_ID_STAMP = re.compile(r"([0-9]+)(?:\.([0-9]{1,9}))?", re.ASCII)


def _as_int(value: Any, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (Integral, np.integer)):
        raise TypeError(f"{what} must be an integer, got {type(value).__name__} {value!r}")
    return int(value)


def stamp_to_ns(stamp: Any) -> int:
    """Integer nanoseconds of a ``builtin_interfaces/Time`` (either family).

    Parameters
    ----------
    stamp
        Object with integer ``sec`` and ``nanosec`` attributes.

    Returns
    -------
    int
        ``sec * 1_000_000_000 + nanosec``.

    Raises
    ------
    ValueError
        If ``nanosec`` is outside ``[0, 1e9)``.
    """
    sec = _as_int(stamp.sec, "stamp.sec")
    nanosec = _as_int(stamp.nanosec, "stamp.nanosec")
    if not 0 <= nanosec < NS_PER_S:
        raise ValueError(f"stamp.nanosec = {nanosec} is outside [0, 1e9)")
    return sec * NS_PER_S + nanosec


def ns_to_sec_nanosec(ns: Any) -> tuple[int, int]:
    """Split nanoseconds into ``(sec, nanosec)`` with ``0 <= nanosec < 1e9``.

    Raises
    ------
    ValueError
        If ``sec`` does not fit ``int32`` (the ``builtin_interfaces/Time`` field).
    """
    value = _as_int(ns, "ns")
    sec, nanosec = divmod(value, NS_PER_S)
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise ValueError(
            f"stamp {value} ns is outside the int32 seconds range of builtin_interfaces/Time"
        )
    return sec, nanosec


def ns_to_stamp(ns: Any, time_cls: Any) -> Any:
    """Build a ``builtin_interfaces/Time`` from integer nanoseconds.

    Parameters
    ----------
    ns
        Integer nanoseconds (Python or numpy integer; floats are rejected).
    time_cls
        The ``Time`` class of the message family (``types.Time``).

    Returns
    -------
    Any
        ``time_cls(sec=..., nanosec=...)``.
    """
    sec, nanosec = ns_to_sec_nanosec(ns)
    return time_cls(sec=sec, nanosec=nanosec)


def parse_frame_id_stamp(frame_id: str) -> int:
    """Parse a stamp written as decimal seconds into integer nanoseconds.

    Accepts ``"<digits>"`` or ``"<digits>.<1 to 9 digits>"`` (ASCII digits
    only, no sign, no exponent, no whitespace).  Fewer than nine decimals are
    right-padded: ``"1712.25"`` -> ``1712250000000``.

    Parameters
    ----------
    frame_id
        The text, e.g. ``"1712.250000000"``.

    Returns
    -------
    int
        Nanoseconds, exact.

    Raises
    ------
    ValueError
        If the text does not have that form; the message quotes the text.
    """
    if not isinstance(frame_id, str):
        raise ValueError(
            f"frame_id stamp must be a str, got {type(frame_id).__name__} {frame_id!r}"
        )
    match = _FRAME_ID_STAMP.fullmatch(frame_id)
    if match is None:
        raise ValueError(
            f"frame_id {frame_id!r} is not a stamp of the form '<sec>.<up to 9 decimals>' "
            f"(e.g. '1712.250000000')"
        )
    sec_text, frac_text = match.group(1), match.group(2) or ""
    return int(sec_text) * NS_PER_S + int(frac_text.ljust(9, "0") or "0")


def format_frame_id_stamp(ns: Any) -> str:
    """Format non-negative integer nanoseconds as ``"<sec>.<9 decimals>"``.

    Inverse of :func:`parse_frame_id_stamp`: ``1712250000000`` ->
    ``"1712.250000000"``.
    """
    value = _as_int(ns, "ns")
    if value < 0:
        raise ValueError(f"cannot format negative stamp {value} ns as a frame_id stamp")
    sec, nanosec = divmod(value, NS_PER_S)
    return f"{sec}.{nanosec:09d}"

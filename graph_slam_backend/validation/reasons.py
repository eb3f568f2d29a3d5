"""One enumeration of why an input is refused (numpy-free).

Each value is also the suffix of a counter: ``odometry_rejected_<reason>``,
``closures_rejected_<reason>``, and the ``detail`` of an ``invalid_pose`` rejection.
:class:`Reason` is a :class:`enum.StrEnum`, so a member compares equal to its string.
"""

from __future__ import annotations

from enum import StrEnum

__all__ = ["Reason"]


class Reason(StrEnum):
    """Why an input was refused."""

    # stamps
    ZERO_STAMP = "zero_stamp"
    NEGATIVE_STAMP = "negative_stamp"
    DUPLICATE_STAMP = "duplicate_stamp"
    OUT_OF_ORDER = "out_of_order"
    # detail of DUPLICATE_STAMP (and counter odometry_duplicate_stamp_conflict): same stamp,
    # another pose; the first message wins
    DUPLICATE_STAMP_CONFLICT = "duplicate_stamp_conflict"
    STAMP_JUMP = "stamp_jump"  # a held jump in the stamps that later messages contradicted
    HELD = "held"  # not a rejection: waits for later messages to confirm a jump (see intake)
    CLOCK_RESET = "clock_reset"  # a queued closure's clock epoch ended before it was covered
    STAMP_ORDER = "stamp_order"
    UNKNOWN_STAMP = "unknown_stamp"
    TOO_OLD = "too_old"
    TOO_NEW = "too_new"
    FUTURE_STAMP = "future_stamp"
    IN_GAP = "in_gap"  # a closure stamp between odometry messages too far apart to interpolate
    # frames and messages
    BAD_FRAME = "bad_frame"
    BAD_FRAME_ID_STAMP = "bad_frame_id_stamp"
    INVALID_POSE = "invalid_pose"
    INVALID_MESSAGE = "invalid_message"
    INTERNAL_ERROR = "internal_error"
    # pose details (of INVALID_POSE)
    NOT_NUMERIC = "not_numeric"
    BAD_SHAPE = "bad_shape"
    NON_FINITE = "non_finite"
    TRANSLATION_TOO_LARGE = "translation_too_large"
    ZERO_QUATERNION = "zero_quaternion"
    NON_UNIT_QUATERNION = "non_unit_quaternion"
    # odometry steps
    TELEPORT = "teleport"  # an implausible step that the next messages contradicted (a spike)
    # covariances
    NOT_SYMMETRIC = "not_symmetric"
    NEGATIVE_VARIANCE = "negative_variance"
    NOT_POSITIVE_SEMIDEFINITE = "not_positive_semidefinite"
    SINGULAR = "singular"  # semi-definite, but it must be inverted (information matrices)
    ALL_ZERO = "all_zero"
    # loop closures
    DUPLICATE = "duplicate"
    QUEUE_FULL = "queue_full"
    SELF_LOOP = "self_loop"
    INCONSISTENT = "inconsistent"
    ALIASED = "aliased"  # matches a group of closures the gate already rejected

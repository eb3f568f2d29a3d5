"""The exceptions of refused input, each carrying a :class:`~.reasons.Reason` (numpy-free)."""

from __future__ import annotations

from graph_slam_backend.validation.reasons import Reason

__all__ = ["InvalidCovarianceError", "InvalidInputError", "InvalidPoseError"]


class InvalidInputError(ValueError):
    """An input that cannot be used.

    Parameters
    ----------
    reason
        Why, a :class:`~.reasons.Reason` (or its string, which is converted).
    message
        Human readable description naming the field / element.
    index
        Position in a batch (``None`` for a single input).

    Attributes
    ----------
    reason : Reason
        The machine readable code (compares equal to its string).
    index : int | None
        As the parameter.
    """

    def __init__(self, reason: str, message: str, index: int | None = None) -> None:
        super().__init__(message)
        self.reason = Reason(reason)
        self.index = index


class InvalidPoseError(InvalidInputError):
    """A pose that cannot be used.

    ``reason`` is ``not_numeric``, ``bad_shape``, ``non_finite``, ``translation_too_large``,
    ``zero_quaternion`` or ``non_unit_quaternion``.
    """


class InvalidCovarianceError(InvalidInputError):
    """A covariance (or information) matrix that cannot be used.

    ``reason`` is ``bad_shape``, ``non_finite``, ``all_zero``, ``negative_variance``,
    ``not_symmetric``, ``not_positive_semidefinite`` or ``singular`` (positive
    semi-definite but numerically singular, so it cannot be inverted).
    """

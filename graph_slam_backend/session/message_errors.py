"""What a message whose reading raised is rejected as (ROS-free).

The node's callbacks and replay's decoder both count such a message through
:meth:`~graph_slam_backend.session.driver.Session.reject_error`, with the reason
:func:`rejection_of` gives.
"""

from __future__ import annotations

from graph_slam_backend.validation.reasons import Reason

__all__ = ["rejection_of"]


def rejection_of(exc: BaseException, undecodable: bool = False) -> tuple[Reason, str | None]:
    """Rejection reason and detail of a message whose reading raised ``exc``.

    Parameters
    ----------
    exc
        What the message reader raised.  A :class:`ValueError` with a ``reason`` (the
        readers' ``InvalidPoseError``) is ``invalid_pose`` with that detail; another
        ``ValueError`` / ``TypeError`` is ``invalid_message``.
    undecodable
        ``exc`` came from decoding serialized data: any exception is ``invalid_message``
        (else one that is neither of the above is ``internal_error``: a bug).
    """
    detail = getattr(exc, "reason", None)
    if isinstance(exc, ValueError) and isinstance(detail, str) and detail:
        return Reason.INVALID_POSE, detail
    if undecodable or isinstance(exc, (ValueError, TypeError)):
        return Reason.INVALID_MESSAGE, None
    return Reason.INTERNAL_ERROR, None

"""Which parameters a running back-end takes at once, and how it takes them.

The parameter table (:class:`~graph_slam_backend.params.config.BackendConfig`) marks a
field ``read_only=True`` when a change would alter the meaning of what the back-end already
holds, or cannot happen while it runs:

* ``map_frame``, ``odom_frame``, ``base_frame``: the frames the graph, the odometry and the
  published outputs are in;
* ``mode``: the dimension of every pose and edge in the graph;
* ``odometry_covariance``: the meaning of the covariances already accumulated since the
  last keyframe;
* ``odometry_history_seconds``, ``odometry_history_size``: the odometry history's caps (a
  larger cap cannot bring back odometry already dropped, a smaller one would drop odometry
  that queued closures need);
* ``resume_odometry``: used once, when the node resumes from ``graph_file`` at start-up;
* every path (``kind='path'``: ``graph_file``), read-only whether or not the table says
  so: without ROS 2 security any participant in the domain may set parameters, and a path
  set at run time would make the node write (and replace) a file of the caller's choosing;
* ``reset_archives``: how many of the maps ``~/reset`` archived are kept, that is which
  files on disk a reset removes (a smaller value set at run time would remove archives).

A refused change says how to make it: restart the node with the new value
(:func:`read_only_reason`).

Every other field is *live*: ``Session.apply_config`` hands it to a running session and
its back-end (``Backend.apply_config``) at once, without touching the graph, the odometry or
the queues.  Most parts read ``self.config`` at use time; those that derive values from it
at construction (nanosecond thresholds, the keyframe policy, covariances made from standard
deviations, the variance limits) derive them again in their ``reconfigure`` method
(:meth:`~graph_slam_backend.backend.shared_state.BackendPart.reconfigure`).  That the result
equals a back-end freshly built with the new configuration is tested field by field
(``test/test_params_live.py``), so a part that starts caching another value fails there.
"""

from __future__ import annotations

import dataclasses

from graph_slam_backend.params.config import BackendConfig, ConfigError

__all__ = ["changed_fields", "check_live_change", "read_only_fields", "read_only_reason"]


def read_only_fields() -> frozenset[str]:
    """Return the names of the fields the table marks ``read_only``, and of every path."""
    return frozenset(f.name for f in dataclasses.fields(BackendConfig)
                     if f.metadata.get("read_only", False) or f.metadata.get("kind") == "path")


def read_only_reason(names: list[str]) -> str:
    """Why a run-time change of the read-only fields ``names`` is refused, and how to make it."""
    listed = ", ".join(names)
    return (f"{listed}: read-only while the node runs; to change "
            f"{'it' if len(names) == 1 else 'them'}, restart the node with the new value "
            f"(-p {names[0]}:=<value> or a parameters file)")


def changed_fields(old: BackendConfig, new: BackendConfig) -> set[str]:
    """Return the names of the fields whose values differ between two configurations."""
    return {f.name for f in dataclasses.fields(BackendConfig)
            if getattr(old, f.name) != getattr(new, f.name)}


def check_live_change(old: BackendConfig, new: BackendConfig) -> set[str]:
    """Return the changed fields; raise if one of them is read-only.

    Raises
    ------
    ConfigError
        ``new`` changes a read-only field (the message names them).
    """
    changed = changed_fields(old, new)
    frozen = sorted(changed & read_only_fields())
    if frozen:
        raise ConfigError(read_only_reason(frozen))
    return changed

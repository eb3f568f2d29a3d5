"""The levels of the node's diagnostics statuses, rule by rule (``ros/diagnostics.py``).

:class:`~graph_slam_backend.ros.diagnostics.DiagnosticsReport` judges successive ``~/stats``
snapshots on a clock the test drives; the snapshots are the counters a real
:class:`~graph_slam_backend.session.driver.Session` keeps, changed as the messages would
change them.  The DDS test (``test_diagnostics_pause.py``) checks the node end to end.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from graph_slam_backend.backend.facade import Backend
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.ros.diagnostics import (
    ERROR,
    OK,
    WARN,
    WINDOW_S,
    DiagnosticsReport,
    Limits,
    text,
    to_message,
)
from graph_slam_backend.ros.pause import PauseGate
from graph_slam_backend.session.driver import ODOMETRY, Session
from msg_adapters import parse_frame_id_stamp

LIMITS = Limits(odometry_timeout=5.0, odometry_error_timeout=30.0, optimization_period=1.0,
                optimization_time_budget=float("inf"))
COV = np.diag([1e-4, 1e-4, 1e6, 1e6, 1e6, 1e-5]).ravel()


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def report() -> tuple[DiagnosticsReport, Clock]:
    clock = Clock()
    return DiagnosticsReport("backend", clock), clock


def streamed(k: int = 20) -> Session:
    session = Session(Backend(BackendConfig()), parse_frame_id_stamp)
    for i in range(k):
        session.odometry(10**12 + i * 10**8, [0.1 * i, 0, 0, 0, 0, 0, 1], COV, "odom", None)
    return session


def snapshot(session: Session, silent: float | None = 0.1, **extra: Any) -> dict[str, Any]:
    stats = session.stats()
    stats.update(odometry_silent_s=silent, odometry_timeouts=0, optimization_last_ms=None,
                 last_optimization=None, paused=False, paused_s=None)
    stats.update(extra)
    return stats


def by_name(statuses: list[Any]) -> dict[str, Any]:
    return {s.name.removeprefix("backend: "): s for s in statuses}


def test_odometry_levels_follow_the_silence(report) -> None:
    rep, clock = report
    session = streamed()
    assert by_name(rep.statuses(snapshot(session, silent=None), LIMITS))["odometry"].level == WARN
    ok = by_name(rep.statuses(snapshot(session), LIMITS))["odometry"]
    assert ok.level == OK and ok.message.endswith("Hz")
    clock.t += 6.0
    warn = by_name(rep.statuses(snapshot(session, silent=6.0), LIMITS))["odometry"]
    assert warn.level == WARN and warn.message == "no message for 6.0 s"
    clock.t += 25.0
    error = by_name(rep.statuses(snapshot(session, silent=31.0), LIMITS))["odometry"]
    assert error.level == ERROR and error.message == "no message for 31.0 s"
    never = Limits(0.0, 0.0, 1.0, float("inf"))
    assert by_name(rep.statuses(snapshot(session, silent=1e4), never))["odometry"].level == OK


def test_odometry_rejections_warn_and_only_rejections_are_an_error(report) -> None:
    rep, clock = report
    session = streamed()
    rep.statuses(snapshot(session), LIMITS)
    clock.t += 1.0
    session.odometry(10**12 + 20 * 10**8, [2.0, 0, 0, 0, 0, 0, 1], COV, "laser", None)  # frame
    session.odometry(10**12 + 21 * 10**8, [2.1, 0, 0, 0, 0, 0, 1], COV, "odom", None)
    warn = by_name(rep.statuses(snapshot(session), LIMITS))["odometry"]
    assert warn.level == WARN and warn.message.startswith("1 rejected, 0 lost"), warn.message
    assert ("rejected_bad_frame", "1") in warn.values
    clock.t += 1.0
    for i in range(22, 25):  # nothing gets through
        session.odometry(10**12 + i * 10**8, [0.1 * i, 0, 0, 0, 0, 0, 1], COV, "laser", None)
    assert by_name(rep.statuses(snapshot(session), LIMITS))["odometry"].level == WARN  # 1 taken
    clock.t += WINDOW_S + 1.0
    rep.statuses(snapshot(session), LIMITS)  # the window moves past the accepted message
    clock.t += 1.0
    session.odometry(10**12 + 25 * 10**8, [2.5, 0, 0, 0, 0, 0, 1], COV, "laser", None)
    error = by_name(rep.statuses(snapshot(session), LIMITS))["odometry"]
    assert error.level == ERROR and "rejected" in error.message, error.message


def test_odometry_losses_in_the_window_warn(report) -> None:
    rep, clock = report
    session = streamed()
    rep.statuses(snapshot(session), LIMITS)
    clock.t += 1.0
    session.messages_lost(ODOMETRY, 3)
    warn = by_name(rep.statuses(snapshot(session), LIMITS))["odometry"]
    assert warn.level == WARN and "3 lost" in warn.message
    clock.t += WINDOW_S + 1.0
    rep.statuses(snapshot(session), LIMITS)
    clock.t += 1.0
    assert by_name(rep.statuses(snapshot(session), LIMITS))["odometry"].level == OK


def test_closures_warn_when_most_of_the_window_is_rejected(report) -> None:
    rep, clock = report
    session = streamed(60)
    rep.statuses(snapshot(session), LIMITS)

    def closure(i: int, frame_id: str) -> None:
        stamp = 10**12 + (40 + i) * 10**8
        session.loop_closure(stamp, frame_id, [0, 0, 0, 0, 0, 0, 1], COV)

    for i in range(2):  # unparsable t_i: rejected, but fewer than MIN_REJECTED_CLOSURES
        closure(i, "not a stamp")
    clock.t += 1.0
    assert by_name(rep.statuses(snapshot(session), LIMITS))["loop_closure"].level == OK
    closure(2, "not a stamp")
    clock.t += 1.0
    warn = by_name(rep.statuses(snapshot(session), LIMITS))["loop_closure"]
    assert warn.level == WARN and warn.message.startswith("3 of 3 closures rejected")
    assert ("rejected_bad_frame_id_stamp", "3") in warn.values


def test_optimizer_failed_run_is_an_error_and_a_slow_tick_a_warning(report) -> None:
    rep, _ = report
    session = streamed()
    last = {"status": "converged", "accepted": True, "iterations": 3, "chi2_initial": 2.0,
            "chi2_final": 1.25, "message": ""}
    ok = by_name(rep.statuses(snapshot(session, optimization_last_ms=12.5,
                                        last_optimization=last), LIMITS))["optimizer"]
    assert ok.level == OK and ("chi2", "1.25") in ok.values and ("tick_ms", "12.5") in ok.values
    slow = by_name(rep.statuses(snapshot(session, optimization_last_ms=1500.0,
                                          last_optimization=last), LIMITS))["optimizer"]
    assert slow.level == WARN and "over its budget of 1000 ms" in slow.message
    budget = Limits(5.0, 30.0, 1.0, 2.0)  # optimization_time_budget 2 s
    assert by_name(rep.statuses(snapshot(session, optimization_last_ms=1500.0,
                                         last_optimization=last), budget))["optimizer"].level == OK
    failed = dict(last, status="diverged", accepted=False, message="chi2 rose")
    error = by_name(rep.statuses(snapshot(session, last_optimization=failed), LIMITS))
    assert error["optimizer"].level == ERROR and "chi2 rose" in error["optimizer"].message


def test_pause_shows_in_every_status(report) -> None:
    rep, _ = report
    session, gate = streamed(), PauseGate(clock=lambda: 7.0)
    gate.pause(session.counters(), session.backend.num_keyframes)
    session.set_aside(ODOMETRY)
    statuses = by_name(rep.statuses(snapshot(session, **gate.stats()), LIMITS))
    assert statuses["optimizer"].level == WARN
    assert statuses["optimizer"].message.startswith("paused for 0.0 s")
    assert statuses["odometry"].message.startswith("paused (messages counted, not added)")
    assert ("paused_messages", "1") in statuses["odometry"].values
    assert all(("paused", "true") in s.values for s in statuses.values())


def test_values_are_plain_decimal_text_and_the_message_carries_them() -> None:
    assert [text(v) for v in (None, True, 3, 1.5, 1e-7, float("inf"))] == [
        "n/a", "true", "3", "1.5", "0", "inf"]
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    statuses = DiagnosticsReport("backend").statuses({}, LIMITS)
    msg = to_message(statuses, 5_250_000_000, "/backend", DiagnosticArray, DiagnosticStatus,
                     KeyValue)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (5, 250_000_000)
    assert [s.name for s in msg.status] == [
        "backend: odometry", "backend: loop_closure", "backend: optimizer"]
    assert [s.level for s in msg.status] == [DiagnosticStatus.WARN, DiagnosticStatus.OK,
                                             DiagnosticStatus.OK]
    assert {s.hardware_id for s in msg.status} == {"/backend"}

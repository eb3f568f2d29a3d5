"""The node's worker thread: optimizations off the lock, outputs, autosave (rclpy-free).

The worker waits until the :class:`~graph_slam_backend.backend.session.Session` has
something due (a timer-requested optimization, outputs whose coalescing interval is over,
outputs requested at once), an ``~/optimize`` future, an autosave, or the stop.  Then it
optimizes (snapshot under the lock, :func:`~graph_slam_backend.backend.facade.run_optimization`
without it, result applied under it), publishes the pending outputs, saves, and completes
the ``~/optimize`` futures after publishing (so the caller's next read sees the new path),
waking the executor.

Lock order: ``_wake`` may be held while taking the back-end lock, never the reverse (the
callbacks release the back-end lock before :meth:`Worker.notify`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from graph_slam_backend.backend.facade import OptimizationSummary, run_optimization
from graph_slam_backend.backend.session import Outputs, Session, StaleOptimization

__all__ = ["Worker", "describe"]


class Worker:
    """The worker thread of the node (see the module docstring).

    Parameters
    ----------
    session, lock
        The driver and the lock that guards it.
    publish
        Publishes the outputs and returns the bytes of the path and markers sent
        (:meth:`~graph_slam_backend.ros.outputs.OutputPublisher.publish`; ``None``: 0).
    autosave
        Saves if the graph changed (called on the worker thread).
    wake_executor
        Wakes the executor after ``~/optimize`` futures are completed.
    logger
        The node's logger (``error``).
    running
        False once ROS shuts down (errors are then expected and not logged).
    clock_ns
        The session's clock (monotonic nanoseconds).
    """

    def __init__(
        self, session: Session, lock: threading.Lock, publish: Callable[[Outputs], int | None],
        autosave: Callable[[], Any], wake_executor: Callable[[], None], logger: Any,
        running: Callable[[], bool], clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self._session = session
        self._lock = lock
        self._publish = publish
        self._autosave = autosave
        self._wake_executor = wake_executor
        self._logger = logger
        self._running = running
        self._clock_ns = clock_ns
        self._wake = threading.Condition()
        self._futures: list[Any] = []
        self._save = False
        self._stop = False
        self._thread: threading.Thread | None = None

    # ----------------------------------------------------------------- requests
    def start(self) -> None:
        """Start the thread (daemon, named ``optimizer``)."""
        self._thread = threading.Thread(target=self._run, name="optimizer", daemon=True)
        self._thread.start()

    def notify(self) -> None:
        """Tell the worker the session has news (call without holding the back-end lock)."""
        with self._wake:
            self._wake.notify()

    def submit(self, future: Any) -> None:
        """Optimize now (forced) and complete ``future`` with the summary or the error."""
        with self._wake:
            self._futures.append(future)
            self._wake.notify()

    def request_save(self) -> None:
        """Autosave (if the graph changed)."""
        with self._wake:
            self._save = True
            self._wake.notify()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the thread and wait for it (not from the worker itself)."""
        with self._wake:
            self._stop = True
            self._wake.notify()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=timeout)

    # ----------------------------------------------------------------- the thread
    def _wait(self) -> tuple[list[Any], bool] | None:
        """Block until work is due: ``(futures, save)``, or ``None`` to stop."""
        with self._wake:
            while True:
                if self._stop:
                    return None
                if self._futures or self._save:
                    break
                with self._lock:
                    wait = self._session.wait_ns(self._clock_ns())
                if wait == 0:
                    break
                self._wake.wait(None if wait is None else wait / 1e9)
            futures, self._futures = self._futures, []
            save, self._save = self._save, False
        return futures, save

    def _run(self) -> None:
        while True:
            work = self._wait()
            if work is None:
                return
            futures, save = work
            summary: OptimizationSummary | Exception | None = None
            try:
                summary = self._optimize(force=bool(futures))
                with self._lock:
                    if summary is not None:  # a run (even a failed one) publishes at once
                        self._session.request_outputs(now=True)
                    outputs = self._session.take_outputs(self._clock_ns())
                if outputs:
                    began = self._clock_ns()
                    size = self._publish(outputs)
                    took = self._clock_ns() - began
                    if outputs.graph or outputs.pose:  # not the per-message poses alone
                        with self._lock:
                            self._session.published(began, took, size or 0)
                if save:
                    self._autosave()
            except Exception as exc:
                if not self._running():
                    return  # shutting down: publishers are gone
                self._logger.error(f"worker: {exc!r}")
                summary = summary if summary is not None else exc
            if futures:  # after publishing, so the caller's next read sees the new path
                for future in futures:
                    future.set_result(summary)
                self._wake_executor()

    def _optimize(self, force: bool) -> OptimizationSummary | Exception | None:
        """One optimization if due: snapshot under the lock, solve without it, apply under it."""
        with self._lock:
            prepared = self._session.prepare_optimization(force)
        if prepared is None:
            return None
        try:
            result = run_optimization(prepared.snapshot)
        except Exception as exc:
            self._logger.error(f"optimization raised: {exc!r}")
            return exc
        with self._lock:
            try:
                return self._session.apply_optimization(prepared, result)
            except StaleOptimization as exc:
                return exc


def describe(summary: OptimizationSummary) -> str:
    """One-line summary of an optimization for the ``~/optimize`` response."""
    return (
        f"{summary.status}: {summary.keyframes} keyframes, {summary.edges} edges, "
        f"{summary.iterations} iterations, chi2 {summary.chi2_initial:.9g} -> "
        f"{summary.chi2_final:.9g}, {summary.time_ms:.1f} ms"
        + (f", {summary.rebased} newer keyframes re-based" if summary.rebased else "")
        + (f" ({summary.message})" if summary.message else "")
    )

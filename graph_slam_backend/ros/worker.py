"""The node's worker threads: optimizations off the lock, outputs, autosave (rclpy-free).

Two threads, so that no output waits for a solve:

* ``optimizer`` waits for a timer-requested optimization or an ``~/optimize`` future,
  optimizes (snapshot under the lock,
  :func:`~graph_slam_backend.backend.facade.run_optimization` without it, result applied
  under it), publishes the result at once and completes the futures after that (so the
  caller's next read sees the new path), waking the executor.
* ``publisher`` waits until the :class:`~graph_slam_backend.session.driver.Session` has
  outputs due (the per-message ``corrected_pose``, outputs whose coalescing interval is
  over), an autosave, or the stop, and publishes or saves, while a solve runs too: then the
  graph outputs hold the last applied estimate with the keyframes since placed by odometry
  (never an estimate worse than the last one published), and the run is counted as
  *lagging* (:attr:`Worker.lag`, ``optimization_lag_ms`` in ``~/stats``: how often and for
  how long the published map trailed the exact one).

One publication at a time (both threads publish). Lock order: ``_wake`` may be held while
taking the back-end lock, never the reverse (the callbacks release the back-end lock before
:meth:`Worker.notify`); the publication lock is taken before the back-end lock.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

from graph_slam_backend.backend import OptimizationSummary, run_optimization
from graph_slam_backend.session.driver import Outputs, Session, StaleOptimization
from graph_slam_backend.session.run_times import RunTimes

__all__ = ["Worker", "describe"]

T = TypeVar("T")


class Worker:
    """The worker threads of the node (see the module docstring).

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

    Attributes
    ----------
    lag
        Wall times (ms) of the optimizations during which outputs went out ahead of their
        result.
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
        self._publishing = threading.Lock()
        self._futures: list[Any] = []
        self._save = False
        self._stop = False
        self._solving = False  # a solve is running ...
        self._ahead = False  # ... and outputs went out before its result
        self.lag = RunTimes()
        self._threads: list[threading.Thread] = []

    # ----------------------------------------------------------------- requests
    def start(self) -> None:
        """Start the threads (daemons, named ``optimizer`` and ``publisher``)."""
        for name, target in (("optimizer", self._solve_loop), ("publisher", self._output_loop)):
            thread = threading.Thread(target=target, name=name, daemon=True)
            self._threads.append(thread)
            thread.start()

    def notify(self) -> None:
        """Tell the worker the session has news (call without holding the back-end lock)."""
        with self._wake:
            self._wake.notify_all()

    def submit(self, future: Any) -> None:
        """Optimize now (forced) and complete ``future`` with the summary or the error."""
        with self._wake:
            self._futures.append(future)
            self._wake.notify_all()

    def request_save(self) -> None:
        """Autosave (if the graph changed)."""
        with self._wake:
            self._save = True
            self._wake.notify_all()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the threads and wait for them (not from a worker thread)."""
        with self._wake:
            self._stop = True
            self._wake.notify_all()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=timeout)

    # ----------------------------------------------------------------- waiting
    def _next(self, due: Callable[[], float | None], take: Callable[[], T]) -> T | None:
        """Wait until ``due()`` is 0, then return ``take()``; ``None`` once stopped.

        ``due()`` gives the seconds to wait, or ``None`` to wait until woken (:meth:`notify`
        and the requests).  Both run with ``_wake`` held, so ``take``, which claims the
        requests that ended the wait, sees every request made up to then.
        """
        with self._wake:
            while not self._stop:
                wait = due()
                if wait == 0:
                    return take()
                self._wake.wait(wait)
        return None

    # ----------------------------------------------------------------- optimizer
    def _solve_due(self) -> float | None:
        if self._futures:
            return 0.0
        with self._lock:
            return 0.0 if self._session.optimization_requested else None

    def _take_futures(self) -> list[Any]:
        """Take the ``~/optimize`` futures to complete with the next solve (none: not forced)."""
        futures, self._futures = self._futures, []
        return futures

    def _solve_loop(self) -> None:
        while True:
            futures = self._next(self._solve_due, self._take_futures)
            if futures is None:
                return
            summary: OptimizationSummary | Exception | None = None
            try:
                summary = self._optimize(force=bool(futures))
                if summary is not None:  # a run (even a failed one) publishes at once
                    self._publish_due()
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
            self._solving, self._ahead = True, False
        began = self._clock_ns()
        try:
            result = run_optimization(prepared.snapshot)
        except Exception as exc:
            self._logger.error(f"optimization raised: {exc!r}")
            return exc
        finally:
            with self._lock:
                self._solving = False
                if self._ahead:
                    self.lag.add((self._clock_ns() - began) / 1e6)
        with self._lock:
            try:
                return self._session.apply_optimization(prepared, result)
            except StaleOptimization as exc:
                return exc

    # ----------------------------------------------------------------- publisher
    def _outputs_due(self) -> float | None:
        if self._save:
            return 0.0
        with self._lock:
            wait = self._session.wait_ns(self._clock_ns(), optimization=False)
        return None if wait is None else wait / 1e9

    def _take_save(self) -> bool:
        """Take the save request: whether a save was asked since the last take."""
        save, self._save = self._save, False
        return save

    def _output_loop(self) -> None:
        while True:
            save = self._next(self._outputs_due, self._take_save)
            if save is None:
                return
            try:
                self._publish_due()
                if save:
                    self._autosave()
            except Exception as exc:
                if not self._running():
                    return
                self._logger.error(f"worker: {exc!r}")

    def _publish_due(self) -> None:
        """Publish the outputs the session has due, and report them to its pacing."""
        with self._publishing:
            with self._lock:
                outputs = self._session.take_outputs(self._clock_ns())
                if outputs.graph or outputs.pose:
                    self._ahead = self._ahead or self._solving
            if not outputs:
                return
            began = self._clock_ns()
            size = self._publish(outputs)
            took = self._clock_ns() - began
            if outputs.graph or outputs.pose:  # not the per-message poses alone
                with self._lock:
                    self._session.published(began, took, size or 0)


def describe(summary: OptimizationSummary) -> str:
    """One-line summary of an optimization for the ``~/optimize`` response."""
    return (
        f"{summary.status}: {summary.keyframes} keyframes, {summary.edges} edges, "
        f"{summary.iterations} iterations, chi2 {summary.chi2_initial:.9g} -> "
        f"{summary.chi2_final:.9g}, {summary.time_ms:.1f} ms"
        + (f", {summary.rebased} newer keyframes re-based" if summary.rebased else "")
        + (f" ({summary.message})" if summary.message else "")
    )

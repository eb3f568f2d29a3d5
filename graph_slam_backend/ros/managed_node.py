"""The back-end as a managed (lifecycle) node: ``ros2 run graph_slam_backend node --managed``.

The same body as the plain node (:class:`~graph_slam_backend.ros.node_core.NodeCore`), driven
by the lifecycle transitions (``~/change_state``, ``~/get_state``, ... from
``lifecycle_msgs``, as nav2's lifecycle manager or ``ros2 lifecycle set`` call them):

==============  ==============================================================================
transition      what happens
==============  ==============================================================================
configure       parameters read, back-end built (or resumed from ``graph_file``), publishers
                (lifecycle publishers: silent until activated), services, worker thread
activate        subscriptions and timers created, outputs published (latched ones again)
deactivate      subscriptions and timers destroyed: inputs are not received, nothing is
                published; the graph is kept
cleanup         worker stopped, graph autosaved (``autosave_period`` > 0, to ``graph_file``),
                publishers and services destroyed, back-end dropped
shutdown        from any state: deactivate and clean up (autosave included); then ``main``
                exits with status 0 (a signal runs this transition too)
==============  ==============================================================================

A transition that fails (an invalid parameter, an unusable ``graph_file``) is logged and
reported as failed; the node stays unconfigured.  The parameters are declared at
construction (an invalid start-up value is a :class:`StartupError`, exit status 2).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from graph_slam_backend.ros.graph_file import StartupError
from graph_slam_backend.ros.node import NODE_NAME
from graph_slam_backend.ros.node_core import NodeCore
from graph_slam_backend.ros.parameters import ReadOnlyRefusal

__all__ = ["ManagedBackendNode"]


class ManagedBackendNode(ReadOnlyRefusal, LifecycleNode):
    """The back-end node as a lifecycle node (see the module docstring).

    Parameters
    ----------
    node_name
        Node name (default :data:`~graph_slam_backend.ros.node.NODE_NAME`).
    on_finalized
        Called after the shutdown transition (``main`` stops spinning then).
    **kwargs
        Passed to :class:`rclpy.lifecycle.LifecycleNode`.

    Raises
    ------
    StartupError
        A parameter given at start-up is invalid; the node is destroyed.
    """

    def __init__(self, node_name: str = NODE_NAME,
                 on_finalized: Callable[[], None] | None = None, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._on_finalized = on_finalized
        try:
            self._core = NodeCore(self, lifecycle=True)
        except StartupError:
            LifecycleNode.destroy_node(self)
            raise

    def _transition(self, name: str, step: Callable[[], None]) -> TransitionCallbackReturn:
        """Run one phase of the core; a failure is logged (rclpy would swallow it)."""
        try:
            step()
        except StartupError as exc:
            self.get_logger().error(f"{name} failed: {exc}")
            self._core.cleanup()
            return TransitionCallbackReturn.FAILURE
        except Exception as exc:
            self.get_logger().error(f"{name} failed: {exc!r}")
            return TransitionCallbackReturn.ERROR
        self.get_logger().info(f"{name}: done")
        return TransitionCallbackReturn.SUCCESS

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Build the back-end, publishers, services and worker."""
        result = self._transition("configure", self._core.configure)
        return result if result != TransitionCallbackReturn.SUCCESS else super().on_configure(
            state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Enable the lifecycle publishers, then subscribe and start the timers."""
        result = super().on_activate(state)
        if result != TransitionCallbackReturn.SUCCESS:
            return result
        return self._transition("activate", self._core.activate)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Unsubscribe and stop the timers, then silence the publishers."""
        result = self._transition("deactivate", self._core.deactivate)
        return result if result != TransitionCallbackReturn.SUCCESS else super().on_deactivate(
            state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Drop the back-end and what configure made."""
        return self._transition("cleanup", self._core.cleanup)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Deactivate, autosave if enabled, clean up; then tell ``main`` to exit."""
        result = self._transition("shutdown", self._core.shutdown)
        if self._on_finalized is not None:
            self._on_finalized()
        return result

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """After a failed transition: clean up, back to unconfigured."""
        self.get_logger().error(f"error in state {state.label}: cleaning up")
        return self._transition("error recovery", self._core.cleanup)

    def stats(self) -> dict[str, Any]:
        """Return the core's ``~/stats`` (only while configured)."""
        return self._core.stats()

    def destroy_node(self) -> None:
        """Shut down first (autosave) unless the shutdown transition already ran."""
        core = getattr(self, "_core", None)
        if core is not None and core.configured:
            self.trigger_shutdown()  # the shutdown transition, as ~/change_state runs it
        super().destroy_node()

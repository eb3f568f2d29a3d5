"""Start the graph SLAM back-end node: ``ros2 launch graph_slam_backend backend.launch.py``.

Launch arguments (``name:=value``)
----------------------------------
params_file
    ROS 2 parameters file (default: the installed ``config/backend.yaml``, every parameter
    at its default; its ``/**`` key applies to any node name and namespace).
namespace
    Namespace of the node and of its relative topics and services (default: none).
odometry_topic, loop_closure_topic
    Where the inputs come from (defaults ``odometry`` and ``loop_closure``, relative to the
    namespace): remaps of the node's two subscriptions.
use_sim_time
    ``true`` to run on ``/clock`` (e.g. with ``ros2 run graph_slam_backend play BAG --clock``).
log_level
    Log level of the node (``debug``, ``info``, ``warn``, ``error``, ``fatal``).
managed
    ``true`` to start the managed (lifecycle) node (``node --managed``, as launch_ros's
    ``LifecycleNode`` action): it starts unconfigured and waits for ``configure`` and
    ``activate`` (``ros2 lifecycle set /graph_slam_backend configure``, or a lifecycle
    manager such as nav2's ``lifecycle_manager`` with ``node_names: [graph_slam_backend]``).

The ``launch`` / ``launch_ros`` imports are inside :func:`generate_launch_description`, so
that :func:`default_params_file` can be used (and tested) where only the package is installed.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from ament_index_python.packages import get_package_share_directory

if TYPE_CHECKING:
    from launch import LaunchContext, LaunchDescription
    from launch_ros.actions import Node as NodeAction

PACKAGE = "graph_slam_backend"
EXECUTABLE = "node"
#: The executable's flag that starts the managed node (graph_slam_backend.ros.main).
MANAGED_FLAG = "--managed"


def default_params_file() -> str:
    """Return the path of the installed ``config/backend.yaml`` (all parameter defaults)."""
    return os.path.join(get_package_share_directory(PACKAGE), "config", "backend.yaml")


def backend_node(context: LaunchContext) -> list[NodeAction]:
    """Return the ``node`` action: launch_ros's ``LifecycleNode`` with ``managed:=true``."""
    from launch.substitutions import LaunchConfiguration
    from launch_ros import actions
    from launch_ros.parameter_descriptions import ParameterValue

    managed = LaunchConfiguration("managed").perform(context).lower() == "true"
    # The same arguments for both actions (LifecycleNode is a Node that launch can also
    # drive and watch through lifecycle events).
    Node = actions.LifecycleNode if managed else actions.Node
    return [Node(
        package=PACKAGE,
        executable=EXECUTABLE,
        name=PACKAGE,
        namespace=LaunchConfiguration("namespace"),
        parameters=[
            LaunchConfiguration("params_file"),
            {"use_sim_time": ParameterValue(LaunchConfiguration("use_sim_time"), value_type=bool)},
        ],
        remappings=[
            ("odometry", LaunchConfiguration("odometry_topic")),
            ("loop_closure", LaunchConfiguration("loop_closure_topic")),
        ],
        arguments=[*([MANAGED_FLAG] if managed else []),
                   "--ros-args", "--log-level", LaunchConfiguration("log_level")],
        output="screen",
        emulate_tty=True,
    )]


def generate_launch_description() -> LaunchDescription:
    """Return the launch description: the arguments above and the ``node`` executable."""
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction

    arguments = [
        DeclareLaunchArgument(
            "params_file", default_value=default_params_file(),
            description="ROS 2 parameters file of the back-end node",
        ),
        DeclareLaunchArgument(
            "namespace", default_value="", description="Namespace of the node and its topics",
        ),
        DeclareLaunchArgument(
            "odometry_topic", default_value="odometry",
            description="Topic of the odometry constraints (remap of 'odometry')",
        ),
        DeclareLaunchArgument(
            "loop_closure_topic", default_value="loop_closure",
            description="Topic of the loop-closure constraints (remap of 'loop_closure')",
        ),
        DeclareLaunchArgument(
            "use_sim_time", default_value="false", choices=["true", "false"],
            description="Use the /clock topic as the time source",
        ),
        DeclareLaunchArgument(
            "log_level", default_value="info",
            choices=["debug", "info", "warn", "error", "fatal"],
            description="Log level of the node",
        ),
        DeclareLaunchArgument(
            "managed", default_value="false", choices=["true", "false"],
            description="Start the managed (lifecycle) node; it waits for configure/activate",
        ),
    ]
    return LaunchDescription([*arguments, OpaqueFunction(function=backend_node)])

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

The ``launch`` / ``launch_ros`` imports are inside :func:`generate_launch_description`, so
that :func:`default_params_file` can be used (and tested) where only the package is installed.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from ament_index_python.packages import get_package_share_directory

if TYPE_CHECKING:
    from launch import LaunchDescription

PACKAGE = "graph_slam_backend"
EXECUTABLE = "node"


def default_params_file() -> str:
    """Return the path of the installed ``config/backend.yaml`` (all parameter defaults)."""
    return os.path.join(get_package_share_directory(PACKAGE), "config", "backend.yaml")


def generate_launch_description() -> LaunchDescription:
    """Return the launch description: the arguments above and the ``node`` executable."""
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node
    from launch_ros.parameter_descriptions import ParameterValue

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
    ]
    node = Node(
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
        arguments=["--ros-args", "--log-level", LaunchConfiguration("log_level")],
        output="screen",
        emulate_tty=True,
    )
    return LaunchDescription([*arguments, node])

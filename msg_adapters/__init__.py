"""ROS 2 messages <-> numpy arrays for graph_slam_backend.

Works on real rclpy messages and on ``rosbags`` dataclass messages alike:
readers access fields by attribute (duck typing), builders construct through a
message-type namespace (:class:`RclpyTypes` or :class:`RosbagsTypes`).  No ROS
package is imported when this package is imported.

Modules
-------
message_types
    :class:`RclpyTypes`, :class:`RosbagsTypes`, :func:`msgtype_of`.
stamps
    ``Time`` <-> integer ns; loop-closure ``frame_id`` stamps.
pose
    ``Pose`` <-> ``(7,)`` arrays with validation; 2D (yaw) helpers.
covariance
    ``float64[36]`` <-> ``(6, 6)``.
builders
    Output messages (pose with covariance, path, TF, markers, clock).
readers
    Input messages -> arrays.
"""

from .builders import (
    MARKER_NAMESPACES,
    MarkerStyle,
    make_clock,
    make_header,
    make_marker_array,
    make_odometry,
    make_path,
    make_pose_stamped,
    make_pose_with_covariance_stamped,
    make_tf_message,
    make_transform_stamped,
)
from .covariance import covariance_from_msg, covariance_to_msg, covariance_to_msg_array
from .message_types import SHORT_NAMES, MessageTypes, RclpyTypes, RosbagsTypes, msgtype_of
from .pose import (
    DEFAULT_POSE_LIMITS,
    InvalidPoseError,
    PoseLimits,
    array_to_pose,
    array_to_transform,
    pose2d_to_pose7,
    pose7_to_pose2d,
    pose_to_array,
    quaternion_from_yaw,
    transform_to_array,
    validate_pose7,
    wrap_angle,
    yaw_from_quaternion,
)
from .readers import odometry_to_arrays, path_to_arrays, pose_with_covariance_to_arrays
from .stamps import (
    NS_PER_S,
    format_frame_id_stamp,
    ns_to_sec_nanosec,
    ns_to_stamp,
    parse_frame_id_stamp,
    stamp_to_ns,
)

__all__ = [
    "DEFAULT_POSE_LIMITS",
    "MARKER_NAMESPACES",
    "NS_PER_S",
    "SHORT_NAMES",
    "InvalidPoseError",
    "MarkerStyle",
    "MessageTypes",
    "PoseLimits",
    "RclpyTypes",
    "RosbagsTypes",
    "array_to_pose",
    "array_to_transform",
    "covariance_from_msg",
    "covariance_to_msg",
    "covariance_to_msg_array",
    "format_frame_id_stamp",
    "make_clock",
    "make_header",
    "make_marker_array",
    "make_odometry",
    "make_path",
    "make_pose_stamped",
    "make_pose_with_covariance_stamped",
    "make_tf_message",
    "make_transform_stamped",
    "msgtype_of",
    "ns_to_sec_nanosec",
    "ns_to_stamp",
    "odometry_to_arrays",
    "parse_frame_id_stamp",
    "path_to_arrays",
    "pose2d_to_pose7",
    "pose7_to_pose2d",
    "pose_to_array",
    "pose_with_covariance_to_arrays",
    "quaternion_from_yaw",
    "stamp_to_ns",
    "transform_to_array",
    "validate_pose7",
    "wrap_angle",
    "yaw_from_quaternion",
]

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
serialized
    Large outputs (path, graph markers) straight to CDR bytes with numpy.
"""

from . import builders, covariance, message_types, pose, readers, serialized, stamps
from .builders import *  # noqa: F403  (each module's __all__ is the package's)
from .covariance import *  # noqa: F403
from .message_types import *  # noqa: F403
from .pose import *  # noqa: F403
from .readers import *  # noqa: F403
from .serialized import *  # noqa: F403
from .stamps import *  # noqa: F403

__all__ = sorted(
    {*builders.__all__, *covariance.__all__, *message_types.__all__, *pose.__all__,
     *readers.__all__, *serialized.__all__, *stamps.__all__}
)

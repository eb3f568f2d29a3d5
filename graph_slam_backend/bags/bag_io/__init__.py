"""rosbag2 bags (MCAP storage, CDR) read and written with ``rosbags``: no ROS installation.

The public face of bag I/O; every name is defined in one of the modules below and
re-exported here, so ``from graph_slam_backend.bags.bag_io import ...`` is the import to use.

* :mod:`~.bag_reader`: :class:`BagReader` (a rosbag2 folder, a folder
  with one ``.mcap``, or a bare ``.mcap``; raw CDR messages in recorded order),
  :class:`RawMessage`, :class:`TopicInfo`; a damaged bag is read as far as it is readable
  (:mod:`~.bag_open`, :mod:`~.mcap_salvage`:
  :class:`SalvageReport`);
* :mod:`~.bag_writer`: :class:`BagWriter` (a version 9 MCAP bag folder
  with the ``metadata.yaml`` rosbag2 Jazzy's reader requires);
* :mod:`~.bag_file`: the open/close/``with`` lifetime both share;
* :mod:`~.qos`: :func:`make_qos`, :data:`DEFAULT_QOS`,
  :data:`LATCHED_QOS`, :func:`qos_to_dict`;
* :mod:`~.typestore`: :func:`jazzy_typestore` and the types a bag
  defines itself;
* :mod:`~.cdr_codec`: the fast codecs :func:`decode_pose_with_covariance`
  and :func:`encode_path` (numpy, byte-compatible with rosbags).
"""

from __future__ import annotations

from graph_slam_backend.bags.bag_io.bag_reader import BagReader, RawMessage, TopicInfo
from graph_slam_backend.bags.bag_io.bag_writer import BagWriter
from graph_slam_backend.bags.bag_io.cdr_codec import (
    POSE_WITH_COVARIANCE_TYPES,
    decode_pose_with_covariance,
    encode_path,
)
from graph_slam_backend.bags.bag_io.mcap_salvage import SalvageReport
from graph_slam_backend.bags.bag_io.qos import DEFAULT_QOS, LATCHED_QOS, make_qos, qos_to_dict
from graph_slam_backend.bags.bag_io.typestore import jazzy_typestore

__all__ = [
    "DEFAULT_QOS",
    "LATCHED_QOS",
    "POSE_WITH_COVARIANCE_TYPES",
    "BagReader",
    "BagWriter",
    "RawMessage",
    "SalvageReport",
    "TopicInfo",
    "decode_pose_with_covariance",
    "encode_path",
    "jazzy_typestore",
    "make_qos",
    "qos_to_dict",
]

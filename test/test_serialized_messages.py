"""The node's large outputs as CDR bytes (``msg_adapters.serialized``) equal the built messages.

``encode_path`` and ``encode_marker_array`` are the fast paths of ``make_path`` and
``make_marker_array``: deserialized by each message family's own deserializer (rclpy's,
as a subscriber does, and rosbags', as a bag reader does), the bytes must give the message
the builder makes, for frame names of every length modulo the CDR alignment, for empty and
one-element sequences, and for markers that are sent as ``DELETE`` (no points).
"""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.bags.bag_io.typestore import jazzy_typestore
from msg_adapters import (
    RclpyTypes,
    RosbagsTypes,
    encode_marker_array,
    encode_path,
    make_marker_array,
    make_path,
)

FRAMES = ["", "m", "ma", "map", "abcd", "a_longer_frame_name"]


def _families():
    return [("rclpy", RclpyTypes()), ("rosbags", RosbagsTypes(jazzy_typestore()))]


def _deserialize(family: str, types, raw: bytes, name: str):
    if family == "rclpy":
        from rclpy.serialization import deserialize_message

        return deserialize_message(raw, types.get(name))
    return jazzy_typestore().deserialize_cdr(raw, types.get(name).__msgtype__)


def _graph(rng: np.random.Generator, n: int):
    return (rng.normal(size=(n, 3)), rng.normal(size=(max(n - 1, 0), 2, 3)),
            rng.normal(size=(n // 2, 2, 3)), rng.normal(size=(n // 3, 2, 3)))


@pytest.mark.parametrize("family,types", _families(), ids=["rclpy", "rosbags"])
@pytest.mark.parametrize("frame", FRAMES)
@pytest.mark.parametrize("n", [0, 1, 2, 7])
def test_encoded_markers_deserialize_to_the_built_message(family, types, frame, n):
    rng = np.random.default_rng(n + len(frame))
    arrays = _graph(rng, n)
    built = make_marker_array(types, 1_234_567_890_123, frame, *arrays)
    raw = encode_marker_array(types, 1_234_567_890_123, frame, *arrays)
    back = _deserialize(family, types, raw, "MarkerArray")
    if family == "rclpy":
        assert back == built
    else:  # rosbags dataclasses hold numpy arrays: compare field by field
        assert len(back.markers) == len(built.markers) == 4
        for got, want in zip(back.markers, built.markers, strict=True):
            assert (got.ns, got.id, got.type, got.action) == (want.ns, want.id, want.type,
                                                              want.action)
            assert got.header == want.header and got.color == want.color
            assert got.points == want.points
    actions = [m.action for m in back.markers]
    assert actions == [0 if len(a) else 2 for a in arrays]  # empty: DELETE


@pytest.mark.parametrize("frame", FRAMES)
@pytest.mark.parametrize("n", [0, 1, 2, 7])
def test_encoded_path_deserializes_in_rclpy_to_the_built_message(frame, n):
    rng = np.random.default_rng(n)
    types = RclpyTypes()
    stamps = rng.integers(0, 2**40, size=n)
    poses = rng.normal(size=(n, 7))
    raw = encode_path(987_654_321_000, frame, stamps, poses)
    built = make_path(types, 987_654_321_000, frame, stamps, poses)
    assert _deserialize("rclpy", types, raw, "Path") == built


def test_encoded_markers_refuse_bad_shapes_as_the_builder_does():
    types = RclpyTypes()
    good = _graph(np.random.default_rng(0), 4)
    for k, bad in enumerate([np.zeros((3, 2)), np.zeros((3, 3)), np.zeros((3, 3, 2)),
                             np.zeros((2, 3))]):
        arrays = list(good)
        arrays[k] = bad
        with pytest.raises(ValueError, match="expected shape") as built:
            make_marker_array(types, 0, "map", *arrays)
        with pytest.raises(ValueError, match="expected shape") as encoded:
            encode_marker_array(types, 0, "map", *arrays)
        assert str(built.value) == str(encoded.value)

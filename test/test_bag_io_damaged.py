"""Replay of damaged bags: an undecodable payload, a cut MCAP file, a bad metadata.yaml, no input.

Bags are made with ``make_bag`` and copied (never modified in place) before they are damaged.
A cut bag replays its readable prefix: the messages read are the first ones of the intact
bag, and the estimate equals the replay of an intact bag holding just that prefix.  Every
replay checks that the input bag is not written.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from graph_slam_backend.bags.bag_io import BagReader, BagWriter, encode_path
from graph_slam_backend.bags.bag_io.mcap_salvage import SalvagedMcap
from graph_slam_backend.bags.replay.replay import NoInputMessagesError, ReplayOptions, replay
from graph_slam_backend.bags.simulated.make_bag import MakeBagConfig, simulate_source, write_bag

REPO = Path(__file__).resolve().parents[1]
INPUTS = ["odometry", "loop_closure", "ground_truth"]
PATH = "nav_msgs/msg/Path"
PWC = "geometry_msgs/msg/PoseWithCovarianceStamped"


def messages(bag: Path, topics: list[str] | None = INPUTS) -> list[tuple[str, int, bytes]]:
    """``(topic, log time, bytes)`` of a bag's messages in recorded order."""
    with BagReader(bag) as reader:
        return [(m.topic, m.log_time_ns, bytes(m.data)) for m in reader.messages(topics)]


def snapshot(bag: Path) -> dict[str, tuple[str, int]]:
    """Content hash and mtime of every file of a bag (folder or file)."""
    files = sorted(bag.rglob("*")) if bag.is_dir() else [bag]
    return {str(f): (hashlib.sha256(f.read_bytes()).hexdigest(), f.stat().st_mtime_ns)
            for f in files if f.is_file()}


def replay_untouched(bag: Path, config, **options):
    """Replay ``bag`` and check that nothing of it was written."""
    before = snapshot(bag)
    result = replay(bag, config, options=ReplayOptions(**options))
    assert snapshot(bag) == before
    return result


def write_messages(path: Path, msgs: list[tuple[str, int, bytes]], types: dict[str, str]) -> Path:
    """An intact bag with ``msgs`` (raw copies) on topics of ``types``."""
    with BagWriter(path) as writer:
        for topic, msgtype in types.items():
            writer.add_topic(topic, msgtype)
        for topic, log_time, data in msgs:
            writer.write_raw(topic, log_time, data)
    return path


def same_estimate(a, b, keys=("keyframes", "edges", "odometry", "closures", "final")) -> None:
    """Two replays produced the same graph and estimate, bit for bit (and summary ``keys``)."""
    assert np.array_equal(a.keyframe_stamps_ns, b.keyframe_stamps_ns)
    assert np.array_equal(a.optimized, b.optimized)
    for key in keys:
        assert a.summary[key] == b.summary[key], key


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A small simulated bag (60 nodes, 5 Hz odometry, closures, ground-truth poses)."""
    graph, truth = simulate_source("manhattan", 60, seed=2)
    return write_bag(graph, tmp_path_factory.mktemp("made") / "bag", MakeBagConfig(rate_hz=5.0),
                     truth)


@pytest.fixture(scope="module")
def chunked(made, tmp_path_factory):
    """The made bag with a ~290 kB ``camera`` message every 25 messages: several MCAP chunks."""
    msgs = messages(made.path, None)
    poses = np.tile([0.0, 0, 0, 0, 0, 0, 1], (4000, 1))
    filler = encode_path(0, "map", np.arange(4000, dtype=np.int64), poses)
    mixed = []
    for k, msg in enumerate(msgs):
        mixed.append(msg)
        if k % 25 == 0:
            mixed.append(("camera", msg[1], filler))
    with BagReader(made.path) as reader:
        types = {name: info.msgtype for name, info in reader.topics.items()}
    path = write_messages(tmp_path_factory.mktemp("chunked") / "bag", mixed,
                          {**types, "camera": PATH})
    assert (path / "bag.mcap").stat().st_size > 3 * 2**20  # chunks close at 1 MiB
    return path


def cut_copy(bag: Path, dst: Path, size: int, metadata: bool) -> Path:
    """Copy of ``bag`` with its ``.mcap`` cut to ``size`` bytes (and ``metadata.yaml`` or not)."""
    dst.mkdir()
    with (bag / "bag.mcap").open("rb") as src:
        (dst / "bag.mcap").write_bytes(src.read(size))
    if metadata:
        shutil.copy(bag / "metadata.yaml", dst / "metadata.yaml")
    return dst


# ----------------------------------------------------------------- undecodable payload
@pytest.mark.parametrize("fast", [True, False], ids=["fast_decode", "slow_decode"])
@pytest.mark.parametrize("topic", ["odometry", "loop_closure"])
def test_undecodable_payload_is_counted_and_skipped(made, tmp_path, caplog, fast, topic):
    msgs = messages(made.path, None)
    k = [i for i, m in enumerate(msgs) if m[0] == topic][3]
    raw = (made.path / "bag.mcap").read_bytes()
    assert raw.count(msgs[k][2]) == 1
    at = raw.index(msgs[k][2]) + 12  # the frame_id length after the stamp
    damaged = tmp_path / "damaged"
    shutil.copytree(made.path, damaged)
    (damaged / "bag.mcap").write_bytes(raw[:at] + struct.pack("<I", 2**31 - 1) + raw[at + 4:])
    config = made.backend_config()
    with caplog.at_level(logging.WARNING):
        result = replay_untouched(damaged, config, fast_decode=fast)
    role, other = ("odometry", "closures") if topic == "odometry" else ("closures", "odometry")
    s = result.summary
    assert s[role]["rejected_by_reason"] == {"invalid_message": 1}
    assert s[other]["rejected_by_reason"] == {}
    assert s[role]["received"] == sum(m[0] == topic for m in msgs)
    assert any("undecodable message" in r.getMessage() for r in caplog.records)
    # the same as a bag without that message
    with BagReader(made.path) as reader:
        types = {name: info.msgtype for name, info in reader.topics.items()}
    without = write_messages(tmp_path / "without", msgs[:k] + msgs[k + 1:], types)
    reference = replay(without, config, options=ReplayOptions(fast_decode=fast))
    same_estimate(result, reference, keys=("keyframes", "edges", "final"))


# ----------------------------------------------------------------- cut MCAP files
@pytest.mark.parametrize(("fraction", "metadata"), [
    (0.0002, True), (0.3, False), (0.62, True), (0.9, False), (0.99, True), (0.999, False)])
def test_cut_bag_replays_its_readable_prefix(chunked, tmp_path, caplog, fraction, metadata):
    size = (chunked / "bag.mcap").stat().st_size
    bag = cut_copy(chunked, tmp_path / "cut", int(fraction * size), metadata)
    intact = messages(chunked)
    with caplog.at_level(logging.WARNING):
        with BagReader(bag) as reader:
            got = [(m.topic, m.log_time_ns, bytes(m.data)) for m in reader.messages(INPUTS)]
            damage = reader.damage
            counts = {name: info.count for name, info in reader.topics.items()}
    assert damage is not None
    assert got == intact[:len(got)]  # a prefix of the recorded order
    assert damage.data_complete == (got == intact)  # cut in the summary: nothing lost
    assert damage.file_bytes == int(fraction * size) and 0 < damage.read_bytes <= damage.file_bytes
    assert damage.skipped_bytes == damage.file_bytes - damage.read_bytes
    assert damage.messages == sum(counts.values())  # the camera messages too
    assert any("damaged MCAP file" in r.getMessage() for r in caplog.records)
    config = made_config(chunked)
    if not got or got[0][0] != "odometry":
        with pytest.raises(NoInputMessagesError, match="damaged MCAP file"):
            replay_untouched(bag, config)
        return
    result = replay_untouched(bag, config)
    assert result.summary["bag_read"]["damage"]["messages"] == damage.messages
    assert result.summary["messages_read"]["total"] == len(got)
    with BagReader(chunked) as reader:
        types = {name: reader.topics[name].msgtype for name in INPUTS}
    prefix = write_messages(tmp_path / "prefix", got, types)
    same_estimate(result, replay(prefix, config))
    if 0.9 <= fraction < 0.999:
        assert damage.recovered > 0  # the messages of the cut chunk before the cut


def made_config(bag: Path):
    """Default parameters with every other message a keyframe (fast, deterministic)."""
    from graph_slam_backend.params.config import BackendConfig

    return BackendConfig(keyframe_time=0.4, optimization_period=5.0)


def test_bag_cut_in_its_summary_loses_no_message(chunked, tmp_path):
    raw = (chunked / "bag.mcap").read_bytes()
    footer = raw[-37:]
    assert footer[:1] == b"\x02"
    summary_start = struct.unpack_from("<Q", footer, 9)[0]
    bag = cut_copy(chunked, tmp_path / "cut", summary_start + 40, True)
    with BagReader(bag) as reader:
        assert reader.damage.data_complete
        assert reader.damage.recovered == 0
        assert reader.custom_data == {k: str(v) for k, v in yaml.safe_load(
            (chunked / "metadata.yaml").read_text())["rosbag2_bagfile_information"][
            "custom_data"].items()}
    assert messages(bag, None) == messages(chunked, None)
    config = made_config(chunked)
    same_estimate(replay_untouched(bag, config), replay(chunked, config))


def test_zstd_chunks_with_checksums(made, tmp_path):
    """MCAP as rosbag2's own writer makes it: zstd chunks, CRCs, top-level schemas."""
    from mcap.writer import CompressionType, Writer

    with BagReader(made.path) as reader:
        conns = {c.topic: c for c in reader._handle.connections}
    msgs = messages(made.path, None)
    path = tmp_path / "zstd.mcap"
    with path.open("wb") as f:
        writer = Writer(f, chunk_size=8192, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="test")
        ids = {}
        for topic, conn in conns.items():
            sid = writer.register_schema(conn.msgtype, "ros2msg", conn.msgdef.data.encode())
            ids[topic] = writer.register_channel(topic, "cdr", sid)
        for seq, (topic, log_time, data) in enumerate(msgs):
            writer.add_message(ids[topic], log_time, data, log_time, seq)
        writer.finish()
    raw = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[:int(0.7 * len(raw))])
    handle = SalvagedMcap(cut)
    handle.open()
    got = [(c.topic, t, bytes(d)) for c, t, d in handle.messages()]
    handle.close()
    assert 0 < len(got) < len(msgs) and got == msgs[:len(got)]
    # a flipped byte in the third chunk: its checksum fails, it is dropped with what follows
    chunk_starts = _chunk_offsets(raw)
    flipped = bytearray(raw)
    flipped[chunk_starts[2] + 9 + 60] ^= 0xFF
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(flipped))
    with BagReader(bad) as reader:
        got = [(m.topic, m.log_time_ns, bytes(m.data)) for m in reader.messages()]
        assert reader.damage.read_bytes == chunk_starts[2]
        assert "chunk record at byte" in reader.damage.problem
    assert 0 < len(got) < len(msgs) and got == msgs[:len(got)]


def _chunk_offsets(raw: bytes) -> list[int]:
    """File offsets of the chunk records of an intact MCAP file (walking the records)."""
    pos, out = 8, []
    while pos < len(raw) - 8:
        op, length = struct.unpack_from("<BQ", raw, pos)
        if op == 0x06:
            out.append(pos)
        if op == 0x02:
            break
        pos += 9 + length
    return out


# ----------------------------------------------------------------- metadata.yaml
@pytest.mark.parametrize("damage", ["missing", "bad_yaml", "not_a_mapping", "wrong_file"])
def test_bad_metadata_yaml_reads_the_mcap(made, tmp_path, caplog, damage):
    bag = tmp_path / "bag"
    shutil.copytree(made.path, bag)
    meta = bag / "metadata.yaml"
    if damage == "missing":
        meta.unlink()
    elif damage == "bad_yaml":
        meta.write_text(meta.read_text()[:200] + "\n  - [unclosed\n")
    elif damage == "not_a_mapping":
        meta.write_text("just a string\n")
    else:
        meta.write_text(meta.read_text().replace("bag.mcap", "other.mcap"))
    config = made.backend_config()
    with caplog.at_level(logging.WARNING):
        result = replay_untouched(bag, config)
    assert any("metadata.yaml" in r.getMessage() and "reading bag.mcap directly" in
               r.getMessage() for r in caplog.records)
    assert result.summary["bag_read"]["warnings"] and result.summary["bag_read"]["damage"] is None
    same_estimate(result, replay(made.path, config))


# ----------------------------------------------------------------- nothing to replay
def _odometry_free_bags(tmp_path: Path, made) -> dict[str, Path]:
    with BagWriter(tmp_path / "empty") as w:
        w.add_topic("odometry", PWC)
        w.add_topic("loop_closure", PWC)
    with BagWriter(tmp_path / "no_topics"):
        pass
    msgs = [m for m in messages(made.path, None) if m[0] != "odometry"]
    write_messages(tmp_path / "wrong_topics", msgs,
                   {"loop_closure": PWC, "ground_truth": "geometry_msgs/msg/PoseStamped"})
    (tmp_path / "zero.mcap").write_bytes(b"")
    return {"empty": tmp_path / "empty", "no_topics": tmp_path / "no_topics",
            "wrong_topics": tmp_path / "wrong_topics", "zero": tmp_path / "zero.mcap"}


def test_bag_without_odometry_is_refused(made, tmp_path):
    bags = _odometry_free_bags(tmp_path, made)
    for name, bag in bags.items():
        with pytest.raises(NoInputMessagesError) as info:
            replay_untouched(bag, made.backend_config(), out_dir=tmp_path / f"out_{name}")
        assert not (tmp_path / f"out_{name}").exists()
        err = info.value
        assert err.odometry_topic == "odometry"
        if name == "wrong_topics":
            assert set(err.found) == {"loop_closure", "ground_truth"}
            assert "loop_closure (geometry_msgs/msg/PoseWithCovarianceStamped" in str(err)
            assert "has no message on the odometry topic 'odometry'" in str(err)
        else:
            assert "is empty" in str(err)
    assert "topics found: none" in str(pytest.raises(
        NoInputMessagesError, replay, bags["no_topics"]).value)


def test_cli_exit_status_and_messages(made, chunked, tmp_path):
    bags = _odometry_free_bags(tmp_path, made)
    done = subprocess.run(
        [sys.executable, "-m", "graph_slam_backend.replay", str(bags["wrong_topics"]), "--out",
         str(tmp_path / "out_wrong"), "--quiet"], capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 2 and done.stdout == ""
    assert "has no message on the odometry topic 'odometry'" in done.stderr
    assert "topics found: ground_truth (geometry_msgs/msg/PoseStamped" in done.stderr
    size = (chunked / "bag.mcap").stat().st_size
    cut = cut_copy(chunked, tmp_path / "cut", int(0.8 * size), False)
    done = subprocess.run(
        [sys.executable, "-m", "graph_slam_backend.replay", str(cut), "--out",
         str(tmp_path / "out_cut"), "--no-png", "--no-bag"],
        capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert "has no metadata.yaml" in done.stderr and "damaged MCAP file" in done.stderr
    assert done.stdout.startswith("damaged bag: read ")
    summary = json.loads((tmp_path / "out_cut" / "summary.json").read_text())
    assert summary["bag_read"]["damage"]["skipped_bytes"] > 0
    assert len(summary["bag_read"]["warnings"]) == 2

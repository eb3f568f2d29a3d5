"""A ``kill -9`` of the node during an autosave, then a restart, resumes from the last save.

The node runs as its own process (``installed_prefix.ros2_run("node")``, as ``ros2 run``)
with ``graph_file`` in a temporary folder and ``autosave_period`` 1 s (the least allowed),
while this process
streams 2D odometry along a circle (every message is a keyframe).  The node starts from a
graph of :data:`SEED_KEYFRAMES` keyframes written by :meth:`Backend.save` here, so that one
save takes some 100 ms and can be hit on purpose.

:meth:`Backend.save` first copies a complete current pair to ``graph.g2o.prev`` /
``graph.g2o.prev.json`` (hard links), then writes ``graph.g2o`` then ``graph.g2o.json``
(the resume data), each as a temporary file ``<name>.<random>.tmp`` in the same folder that
is then renamed over the old one.  A watcher thread polls the folder and sends SIGKILL at
a chosen moment of a save (:class:`Phase`); afterwards the inode numbers of the two files
tell where the kill landed (:func:`classify`): before the g2o rename, between the two
renames, or after both.

After every kill:

* ``graph.g2o`` parses (``read_g2o``) and the pair loads (``Backend.load``): never a partial
  file; the stray ``*.tmp`` files keep names that cannot be mistaken for the graph;
* the saved graph is the trajectory so far, unbroken: keyframe ``k`` at the circle's pose
  ``k``, odometry edges ``k -> k + 1`` that agree with it, and every keyframe resumed
  before is still there;
* the restarted node resumes it (``~/stats`` and the latched ``optimized_path`` show exactly
  the saved keyframes) and the next odometry continues the trajectory: new keyframes are
  appended after the resumed ones, the first linked to the resumed last pose.

The first test kills while the g2o temporary file is written and right after a save; the
second kills between the two renames, then at random moments: there the new g2o file stands
beside the previous resume data, and :meth:`Backend.load` resumes from the previous complete
pair (``graph.g2o.prev`` beside it).  After such a kill the probe node is killed again
between the renames of its own first autosave (two interrupted saves in a row: the case
that left ``graph_file`` unloadable before the two-slot saves), and the node must still
start from the newest complete pair.  Every start removes the stray temporary files.

Peers: a SIGKILLed node's subscription stays in the DDS discovery data until its lease
expires (Fast DDS: 20 s), so "the publisher has a matched subscription" proves nothing after
a restart and ``wait_for_all_acked`` would wait for the dead reader.  The publisher counts
its matches instead (``matched`` event, ``total_count``): a restarted node is reached once
the total has grown; delivery is confirmed through the node's ``~/stats`` counters.
"""

from __future__ import annotations

import contextlib
import enum
import os
import random
import re
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

import ros_harness  # noqa: E402
from ros_harness import NodeProcess, ros_client  # noqa: E402

import msg_adapters  # noqa: E402
from graph_slam_backend.backend import Backend  # noqa: E402
from graph_slam_backend.geometry import se2  # noqa: E402
from graph_slam_backend.graph.pose_graph import EdgeKind  # noqa: E402
from graph_slam_backend.io.g2o import read_g2o  # noqa: E402
from graph_slam_backend.params.config import BackendConfig  # noqa: E402

GRAPH_NAME = "graph.g2o"
SIDECAR_NAME = GRAPH_NAME + ".json"
#: ``tempfile.mkstemp(prefix=name + ".", suffix=".tmp")``: the random part has no dot.
G2O_TMP = re.compile(re.escape(GRAPH_NAME) + r"\.[^.]+\.tmp")
SIDECAR_TMP = re.compile(re.escape(SIDECAR_NAME) + r"\.[^.]+\.tmp")
#: ``keep_previous``'s hard links to the previous slot: ``<name>.prev[.json].<pid>.link.tmp``.
LINK_TMP = re.compile(re.escape(GRAPH_NAME) + r"\.prev(?:\.json)?\.\d+\.link\.tmp")

T0_NS = 1_000_000_000_000  # stamp of trajectory pose 0: 1000 s
DT_NS = 10_000_000  # 10 ms between poses (stamp time)
STEP_M = 0.01  # arc length between poses
RADIUS_M = 20.0
SEED_KEYFRAMES = 6000  # one save: ~60 ms formatting g2o text, then fsyncs (~100 ms in all)
STREAM_HZ = 400.0  # publish rate while waiting for a save to kill
AUTOSAVE_PERIOD_S = 1.0  # the least autosave_period the node accepts
POSE_TOLERANCE = 1e-6
STARTUP_S = 30.0  # node start-up incl. loading the graph, on a busy 2-core machine
SAVE_WAIT_S = 20.0  # for the save to kill in
COVARIANCE = np.diag([1e-4, 1e-4, 1e6, 1e6, 1e6, 1e-4])  # 2D: block (x, y, yaw)

TYPES = msg_adapters.RclpyTypes()

#: ``-p`` parameters of the node besides ``graph_file``; ``CONFIG`` is the same for
#: :meth:`Backend.load` here.  No optimization timer in practice (the chain is consistent,
#: an optimization would not move it anyway): the CPU goes to intake and saving.
NODE_PARAMETERS = (
    "mode:=2d", "keyframe_distance:=0.005", "keyframe_angle:=0.05",
    "optimization_period:=1000.0", f"autosave_period:={AUTOSAVE_PERIOD_S}",
)
CONFIG = BackendConfig(mode="2d", keyframe_distance=0.005, keyframe_angle=0.05,
                       optimization_period=1000.0)


# --------------------------------------------------------------------------- trajectory
def trajectory(k: np.ndarray | int) -> np.ndarray:
    """Pose ``k`` of the robot, ``(..., 3)``: counter-clockwise on a circle, ``STEP_M`` apart."""
    angle = np.asarray(k, dtype=float) * (STEP_M / RADIUS_M)
    return np.stack([RADIUS_M * np.sin(angle), RADIUS_M * (1.0 - np.cos(angle)),
                     se2.wrap_angle(angle)], axis=-1)


def stamp_of(k: int) -> int:
    return T0_NS + DT_NS * k


def index_of(stamps: np.ndarray) -> np.ndarray:
    """Trajectory indices of stamps (which must lie on the ``DT_NS`` grid)."""
    offsets = np.asarray(stamps, dtype=np.int64) - T0_NS
    assert np.all(offsets % DT_NS == 0), "a keyframe stamp is not a published stamp"
    return offsets // DT_NS


def odometry_pose7(k: int) -> np.ndarray:
    return msg_adapters.pose2d_to_pose7(trajectory(k))


def pose_error(a: np.ndarray, b: np.ndarray) -> float:
    """Largest translation / heading difference between 2D pose arrays (0 when empty)."""
    if a.size == 0:
        return 0.0
    return float(max(np.abs(a[:, :2] - b[:, :2]).max(),
                     np.abs(se2.wrap_angle(a[:, 2] - b[:, 2])).max()))


# ------------------------------------------------------------------------- saved state
@dataclass(frozen=True)
class Saved:
    """What ``graph_file`` holds: the back-end :meth:`Backend.load` makes of it."""

    stamps: np.ndarray  # (N,) keyframe stamps
    poses: np.ndarray  # (N, 3)
    last_odometry_stamp: int

    @property
    def num_keyframes(self) -> int:
        return int(self.stamps.shape[0])


def stray_temp_files(folder: Path) -> list[str]:
    """Names of left-over temporary files of :meth:`Backend.save` in ``folder``."""
    return sorted(n for n in os.listdir(folder)
                  if G2O_TMP.fullmatch(n) or SIDECAR_TMP.fullmatch(n) or LINK_TMP.fullmatch(n))


def check_folder(folder: Path) -> list[str]:
    """The saved pair is there; returns the stray temporary files (never named like it)."""
    names = set(os.listdir(folder))
    strays = stray_temp_files(folder)
    assert {GRAPH_NAME, SIDECAR_NAME} <= names, f"the saved pair is missing: {sorted(names)}"
    for name in strays:  # cannot be taken for graph_file or its resume data
        assert name not in (GRAPH_NAME, SIDECAR_NAME) and name.endswith(".tmp"), name
    return strays


def check_saved(graph_file: Path, previous: Saved | None) -> Saved:
    """The file on disk is complete and holds the trajectory so far, unbroken.

    Parameters
    ----------
    graph_file
        The node's ``graph_file``.
    previous
        The state the node last resumed from (or started with): still saved, as a prefix.
    """
    graph = read_g2o(graph_file)  # a partial g2o file would not parse
    try:
        backend = Backend.load(graph_file, CONFIG)
    except ValueError as exc:
        raise AssertionError(f"Backend.load refuses the saved pair: {exc}") from None
    stamps, poses = backend.keyframe_stamps(), backend.keyframe_poses()
    n = stamps.shape[0]
    # the g2o file may be newer than the pair Backend.load chose (a save interrupted after
    # writing it), never older, and it is the same graph so far
    assert graph.num_poses >= n, f"g2o has {graph.num_poses} poses, resume data {n}"
    assert pose_error(graph.poses[:n], poses) < POSE_TOLERANCE, "g2o differs from the resume"
    k = index_of(stamps)
    assert np.all(np.diff(k) > 0), "keyframe stamps are not increasing"
    err = pose_error(poses, trajectory(k))
    assert err < POSE_TOLERANCE, f"saved keyframes are off the trajectory by {err:.3g}"
    g = backend.graph
    odometry = g.edge_kind == EdgeKind.ODOMETRY
    assert np.array_equal(g.edge_i[odometry], np.arange(n - 1)), "odometry chain broken"
    assert np.array_equal(g.edge_j[odometry], np.arange(1, n)), "odometry chain broken"
    expected = se2.between(trajectory(k[:-1]), trajectory(k[1:]))
    err = pose_error(g.measurements[odometry], expected)
    assert err < POSE_TOLERANCE, f"an odometry edge disagrees with the trajectory by {err:.3g}"
    if previous is not None:
        assert n >= previous.num_keyframes, (
            f"the save went back: {n} keyframes, {previous.num_keyframes} resumed before"
        )
        assert np.array_equal(stamps[: previous.num_keyframes], previous.stamps), (
            "keyframes resumed before are no longer saved"
        )
    last = backend.last_odometry_stamp
    assert last is not None and last >= stamps[-1]
    return Saved(stamps, poses, int(last))


@pytest.fixture(scope="module")
def seed_graph(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``graph.g2o`` (+ sidecar) of the first :data:`SEED_KEYFRAMES` trajectory poses."""
    path = tmp_path_factory.mktemp("seed") / GRAPH_NAME
    backend = Backend(CONFIG)
    for k in range(SEED_KEYFRAMES):
        outcome = backend.add_odometry(stamp_of(k), odometry_pose7(k), COVARIANCE, "odom")
        assert outcome.accepted, outcome
    assert backend.num_keyframes == SEED_KEYFRAMES
    backend.save(path)
    return path


def copy_seed(seed_graph: Path, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy2(seed_graph, folder / GRAPH_NAME)
    shutil.copy2(Backend.sidecar_path(seed_graph), folder / SIDECAR_NAME)
    return folder / GRAPH_NAME


# ------------------------------------------------------------------------ node process
def start_node(installed_prefix: Any, graph_file: Path, run: int) -> NodeProcess:
    return ros_harness.start_node(installed_prefix, graph_file.parent / f"node-{run}.log",
                                  (*NODE_PARAMETERS, f"graph_file:={graph_file}"))


# ------------------------------------------------------------------------ kill watcher
class Phase(enum.Enum):
    """When, during the node's saves, the watcher sends SIGKILL."""

    G2O_WRITE = "while the g2o temporary file is being written"
    BETWEEN_RENAMES = "after the g2o rename, before the sidecar rename"
    AFTER_SAVE = "right after a save completed"
    RANDOM = "at a random moment while autosaving every second"


class Landed(enum.Enum):
    """Where in a save the kill landed, from the inodes of the two files."""

    BEFORE_G2O_RENAME = "before the g2o rename (the previous pair is intact)"
    BETWEEN_RENAMES = "between the g2o rename and the sidecar rename"
    AFTER_SAVE = "after the save (the new pair is complete)"
    DURING_SAVE = "during a save (it left a temporary file)"


def _inode(path: Path) -> int | None:
    try:
        return path.stat().st_ino
    except FileNotFoundError:
        return None


@dataclass
class KillWatcher:
    """Polls ``folder`` in a thread and SIGKILLs ``pid`` at ``phase`` of a save."""

    folder: Path
    pid: int
    phase: Phase
    random_delay_s: float = 0.0
    known: set[str] = field(default_factory=set)  # temp files left by earlier kills
    killing: threading.Event = field(default_factory=threading.Event)  # set before SIGKILL
    killed: threading.Event = field(default_factory=threading.Event)  # set after it
    stop: threading.Event = field(default_factory=threading.Event)
    inodes_at_save_start: tuple[int | None, int | None] | None = None
    saves_seen: int = 0
    error: BaseException | None = None

    def __post_init__(self) -> None:
        self.known = set(stray_temp_files(self.folder))
        self._thread = threading.Thread(target=self._run, name="kill-watcher", daemon=True)

    def __enter__(self) -> KillWatcher:
        # A short GIL switch interval so that this thread reacts within ~1 ms although
        # the main thread keeps publishing.
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(1e-4)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self._thread.join(5.0)
        sys.setswitchinterval(self._switch_interval)

    def _new_temp_files(self) -> tuple[bool, bool]:
        names = set(stray_temp_files(self.folder)) - self.known
        return (any(G2O_TMP.fullmatch(n) for n in names),
                any(SIDECAR_TMP.fullmatch(n) for n in names))

    def _inodes(self) -> tuple[int | None, int | None]:
        return _inode(self.folder / GRAPH_NAME), _inode(self.folder / SIDECAR_NAME)

    def _kill(self) -> None:
        self.killing.set()
        try:
            os.kill(self.pid, signal.SIGKILL)
        except ProcessLookupError:  # it died by itself: the test reports its exit code
            pass
        self.killed.set()

    def _run(self) -> None:
        try:
            self._watch()
        except BaseException as exc:  # reported by the test
            self.error = exc

    def _poll(self, condition: Callable[[], bool]) -> bool:
        while not self.stop.is_set():
            if condition():
                return True
            time.sleep(2e-4)
        return False

    def _watch(self) -> None:
        if self.phase is Phase.RANDOM:
            if not self.stop.wait(self.random_delay_s):
                self._kill()
            return
        while True:
            # a save starts: its g2o temporary file appears
            if not self._poll(lambda: self._new_temp_files()[0]):
                return
            inodes = self._inodes()
            if self.phase is Phase.G2O_WRITE:
                self.inodes_at_save_start = inodes
                self._kill()
                return
            # the g2o file is renamed into place (a new inode)
            if not self._poll(lambda i=inodes: self._inodes()[0] != i[0]):
                return
            if self.phase is Phase.BETWEEN_RENAMES:
                self.inodes_at_save_start = inodes
                self._kill()
                return
            # the sidecar too, and no temporary file is left: the save is complete
            if not self._poll(lambda i=inodes: self._inodes()[1] != i[1]
                              and not any(self._new_temp_files())):
                return
            self.saves_seen += 1
            if self.saves_seen >= 2:  # the second one: resumed data plus new keyframes
                self.inodes_at_save_start = inodes
                self._kill()
                return


def classify(folder: Path, inodes_at_save_start: tuple[int | None, int | None]) -> Landed:
    """Where the kill landed in the save that was under way (see :class:`Landed`)."""
    g2o, sidecar = _inode(folder / GRAPH_NAME), _inode(folder / SIDECAR_NAME)
    if g2o == inodes_at_save_start[0]:
        return Landed.BEFORE_G2O_RENAME
    if sidecar == inodes_at_save_start[1]:
        return Landed.BETWEEN_RENAMES
    return Landed.AFTER_SAVE


# ------------------------------------------------------------------------------ client
@dataclass
class Client(ros_harness.Client):
    """The harness client with one odometry publisher that streams the trajectory."""

    publisher: Any = None
    next_index: int = 0  # trajectory index of the next odometry message

    def make_publisher(self) -> None:
        self.publisher = self.input_publisher("odometry")

    def publish(self, count: int) -> None:
        for _ in range(count):
            k = self.next_index
            self.publisher.publish(msg_adapters.make_pose_with_covariance_stamped(
                TYPES, stamp_of(k), "odom", odometry_pose7(k), COVARIANCE
            ))
            self.next_index += 1

    def stream_until(self, watcher: KillWatcher, timeout: float, what: str,
                     node: NodeProcess) -> None:
        """Publish at :data:`STREAM_HZ` until ``watcher`` has killed the node."""
        start = time.monotonic()
        sent = 0
        while not watcher.killed.is_set():
            now = time.monotonic()
            if now - start > timeout:
                raise AssertionError(
                    f"timed out after {timeout} s streaming odometry, waiting for {what}"
                    f"\nnode output:\n{node.tail()}"
                )
            if not watcher.killing.is_set() and node.process.poll() is not None:
                node.assert_alive()  # died before the kill
            due = int((now - start) * STREAM_HZ) - sent
            if due > 0:
                self.publish(due)
                sent += due
            self.executor.spin_once(timeout_sec=0.002)


def path_arrays(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    stamps, poses7 = msg_adapters.path_to_arrays(msg)
    return np.asarray(stamps, dtype=np.int64), msg_adapters.pose7_to_pose2d(poses7)


@pytest.fixture(scope="module")
def client(ros_env: dict[str, str]) -> Iterator[Client]:
    with ros_client("test_restart_client", Client, discovery_s=STARTUP_S,
                    spin_step=0.02) as c:
        yield c


# ----------------------------------------------------------------------- the cycle
@dataclass
class Cycle:
    """State carried from one node run to the next."""

    installed_prefix: Any
    client: Client
    graph_file: Path
    run: int = 0
    resumed: Saved | None = None
    report: list[str] = field(default_factory=list)


def start_and_check_resume(cycle: Cycle, saved: Saved) -> NodeProcess:
    """Start the node on ``graph_file``; it must show exactly ``saved`` and continue it."""
    client = cycle.client
    cycle.run += 1
    matched_before = client.matched_total(client.publisher)
    left_by_kills = stray_temp_files(cycle.graph_file.parent)  # a start removes these
    node = start_node(cycle.installed_prefix, cycle.graph_file, cycle.run)
    try:
        n = saved.num_keyframes
        path = client.latest_path(
            node, lambda m: len(m.poses) == n,
            f"the restarted node's optimized_path with the {n} saved keyframes",
        )
        stamps, poses = path_arrays(path)
        assert np.array_equal(stamps, saved.stamps), "resumed keyframe stamps differ"
        err = pose_error(poses, saved.poses)
        assert err < POSE_TOLERANCE, f"resumed keyframes differ from the file by {err:.3g}"
        stats = client.stats(node)
        assert stats["keyframes"] == n, f"resumed {stats['keyframes']} keyframes, saved {n}"
        assert f"resumed from {cycle.graph_file}: {n} keyframes" in node.output(), node.tail()
        still = set(left_by_kills) & set(stray_temp_files(cycle.graph_file.parent))
        assert not still, f"stray temporaries not removed at start-up: {sorted(still)}"
        cycle.resumed = saved

        # The next odometry continues the trajectory (the robot kept moving while the node
        # was down: the messages since the last save are lost, the odometry frame is the
        # same).  The dead node's reader may still be matched: wait for a new match.
        client.wait_matched(client.publisher, node, after=matched_before)
        first = client.next_index
        assert stamp_of(first) > saved.last_odometry_stamp
        more = 20
        client.publish(more)
        client.wait_stats(node, lambda s: s["keyframes"] >= n + more,
                          f"{more} new keyframes after the {n} resumed ones", timeout=30.0)
        path = client.latest_path(node, lambda m: len(m.poses) >= n + more,
                                  f"an optimized_path with at least {n + more} keyframes")
        stamps, poses = path_arrays(path)
        assert np.array_equal(stamps[:n], saved.stamps), "resumed keyframes were changed"
        assert pose_error(poses[:n], saved.poses) < POSE_TOLERANCE
        new = index_of(stamps[n:])
        assert new[0] == first, f"first new keyframe is pose {new[0]}, expected {first}"
        assert np.all(np.diff(new) == 1), "new keyframes are not consecutive"
        err = pose_error(poses[n:], trajectory(new))
        assert err < POSE_TOLERANCE, (
            f"new keyframes do not continue the trajectory from the resumed last pose "
            f"(off by {err:.3g})"
        )
        return node
    except BaseException:
        node.kill()
        raise


def kill_during_save(cycle: Cycle, node: NodeProcess, phase: Phase,
                     rng: random.Random) -> Landed | None:
    """Stream odometry and SIGKILL the node at ``phase`` of a save; where it landed."""
    watcher = KillWatcher(cycle.graph_file.parent, node.process.pid, phase,
                          random_delay_s=rng.uniform(0.1, 1.0))
    try:
        with watcher:
            cycle.client.stream_until(watcher, SAVE_WAIT_S, f"a save to kill {phase.value}",
                                      node)
    finally:
        node.kill()
    if watcher.error is not None:
        raise watcher.error
    assert node.process.returncode == -signal.SIGKILL, (
        f"exit code {node.process.returncode}:\n{node.tail()}"
    )
    if watcher.inodes_at_save_start is None:  # a random kill: was a save under way?
        left = set(stray_temp_files(cycle.graph_file.parent)) - watcher.known
        return Landed.DURING_SAVE if left else None
    return classify(cycle.graph_file.parent, watcher.inodes_at_save_start)


def after_kill(cycle: Cycle, phase: Phase, landed: Landed | None) -> Saved:
    """Checks of the files a kill left behind; returns what is saved."""
    strays = check_folder(cycle.graph_file.parent)
    saved = check_saved(cycle.graph_file, cycle.resumed)
    cycle.report.append(
        f"run {cycle.run}: killed {phase.value}; landed "
        f"{landed.value if landed else 'between saves or unknown'}; "
        f"{saved.num_keyframes} keyframes saved; "
        f"stray temp files: {len(strays)}"
    )
    return saved


@contextlib.contextmanager
def restart_cycles(
    installed_prefix: Any, client: Client, seed_graph: Path, tmp_path: Path
) -> Iterator[tuple[Cycle, Saved]]:
    """Set-up of a kill-and-restart test: the seed graph copied to ``tmp_path / "run"``.

    Yields the :class:`Cycle` over that file (the client publishing, continuing after the
    seed's keyframes) and what the seed holds; afterwards the publisher is destroyed and
    the cycle's report printed.
    """
    graph_file = copy_seed(seed_graph, tmp_path / "run")
    cycle = Cycle(installed_prefix, client, graph_file)
    client.make_publisher()
    client.next_index = SEED_KEYFRAMES
    saved = check_saved(graph_file, None)
    try:
        yield cycle, saved
    finally:
        client.node.destroy_publisher(client.publisher)
        print("\n".join(cycle.report))


# ----------------------------------------------------------------------------- tests
def test_kill_during_autosave_then_restart_resumes(
    installed_prefix: Any, client: Client, seed_graph: Path, tmp_path: Path
) -> None:
    """Kills while the g2o file is written and between saves; every restart resumes."""
    rng = random.Random(11)
    with restart_cycles(installed_prefix, client, seed_graph, tmp_path) as (cycle, saved):
        graph_file = cycle.graph_file
        for phase in (Phase.G2O_WRITE, Phase.AFTER_SAVE, Phase.G2O_WRITE):
            node = start_and_check_resume(cycle, saved)
            landed = kill_during_save(cycle, node, phase, rng)
            expected = (Landed.BEFORE_G2O_RENAME if phase is Phase.G2O_WRITE
                        else Landed.AFTER_SAVE)
            assert landed is expected, (
                f"the kill {phase.value} landed {landed.value if landed else 'nowhere'} "
                "(the machine delayed the watcher?)"
            )
            before = saved
            saved = after_kill(cycle, phase, landed)
            if landed is Landed.BEFORE_G2O_RENAME:
                # the save under way is lost: the file is the previous complete one, and
                # the stray temporary g2o file (newer, partial) was not taken for it
                assert any(G2O_TMP.fullmatch(n) for n in stray_temp_files(graph_file.parent))
                assert saved.num_keyframes >= before.num_keyframes
            else:
                assert saved.num_keyframes > before.num_keyframes, "no new keyframe saved"

        # a last restart: resumes again, and a clean shutdown saves everything
        node = start_and_check_resume(cycle, saved)
        try:
            total = client.stats(node)["keyframes"]
            node.process.send_signal(signal.SIGINT)
            assert node.process.wait(30.0) == 0, node.tail()
        finally:
            node.kill()
        final = check_saved(graph_file, saved)
        assert final.num_keyframes == total, (final.num_keyframes, total)
        assert "Traceback" not in "".join(
            p.read_text(errors="replace") for p in graph_file.parent.glob("node-*.log")
        )


class NodeRefusedToResume(AssertionError):
    """The restarted node exited instead of resuming (the expected failure below)."""


def probe_starts(cycle: Cycle, run: int, kill_first_save: bool) -> Landed | None:
    """Start a node on ``graph_file``: it must get ready (not exit); then kill it.

    ``kill_first_save``: a watcher armed before the start SIGKILLs it between the renames
    of its first autosave; returns where that kill landed (``None``: no kill).
    """
    folder = cycle.graph_file.parent
    probe = start_node(cycle.installed_prefix, cycle.graph_file, run)
    watcher = KillWatcher(folder, probe.process.pid, Phase.BETWEEN_RENAMES)
    try:
        with watcher if kill_first_save else contextlib.nullcontext():
            cycle.client.spin_until(
                lambda: "ready:" in probe.output() or probe.process.poll() is not None,
                STARTUP_S, "the node to start on the files of a kill between the renames",
            )
            if probe.process.poll() is not None and not watcher.killing.is_set():
                raise NodeRefusedToResume(
                    f"after a kill between the renames the node exited with code "
                    f"{probe.process.returncode}:\n{probe.tail()}"
                )
            if kill_first_save:
                cycle.client.spin_until(
                    lambda: watcher.killed.is_set() or probe.process.poll() is not None,
                    SAVE_WAIT_S, "the probe's first autosave to kill between its renames",
                )
    finally:
        probe.kill()
    if watcher.error is not None:
        raise watcher.error
    if not kill_first_save or watcher.inodes_at_save_start is None:
        return None
    return classify(folder, watcher.inodes_at_save_start)


def test_kill_between_g2o_and_sidecar_rename_then_restart_resumes(
    installed_prefix: Any, client: Client, seed_graph: Path, tmp_path: Path
) -> None:
    """Kills between the two renames of a save, then at random moments; restarts resume."""
    rng = random.Random(23)
    with restart_cycles(installed_prefix, client, seed_graph, tmp_path) as (cycle, saved):
        graph_file = cycle.graph_file
        hits = 0
        phases = [Phase.BETWEEN_RENAMES] * 3 + [Phase.RANDOM]
        for phase in phases:
            if phase is Phase.RANDOM and not hits:
                pytest.skip("no kill landed between the two renames in 3 tries")
            node = start_and_check_resume(cycle, saved)
            landed = kill_during_save(cycle, node, phase, rng)
            hits += landed is Landed.BETWEEN_RENAMES
            check_folder(graph_file.parent)
            read_g2o(graph_file)  # the g2o file alone is complete in any case
            if landed is Landed.BETWEEN_RENAMES:
                # the node must start again, from a complete pair; killed again between
                # the renames of its first autosave, it must still start
                again = probe_starts(cycle, 100 + cycle.run, kill_first_save=True)
                cycle.report.append(f"probe killed in its first autosave: landed "
                                    f"{again.value if again else 'nowhere'}")
                check_folder(graph_file.parent)
                if again is Landed.BETWEEN_RENAMES:
                    probe_starts(cycle, 200 + cycle.run, kill_first_save=False)
            saved = after_kill(cycle, phase, landed)

"""The PNG drawn in a child process (plot_worker) is the PNG drawn in this process.

* :class:`PlotWorker`: the child's file is byte-identical to ``plot_trajectory``'s here; when
  the child cannot start, dies or fails, the figure is drawn here (same file), and an error
  in the arguments is raised here as without the worker; a worker never asked is stopped.
* ``replay``: the PNG of ``png_worker=True`` (the default) equals that of ``png_worker=False``,
  and a replay that fails before the end leaves no child behind.
"""

from __future__ import annotations

import numpy as np
import pytest
from simulated_bags import manhattan_bag

from graph_slam_backend.bags.replay.replay import ReplayOptions, replay
from graph_slam_backend.eval import plot_worker
from graph_slam_backend.eval.plot_worker import PlotWorker
from graph_slam_backend.eval.plotting import plot_trajectory


def _args():
    rng = np.random.default_rng(3)
    xy = np.cumsum(rng.normal(size=(80, 2)), axis=0)
    return (xy, xy + 0.2, np.array([[0, 40], [10, 70]]), np.array([[5, 60]]), xy - 0.1)


def test_child_png_is_the_in_process_png(tmp_path):
    plot_trajectory(tmp_path / "here.png", *_args(), title="t")
    with PlotWorker() as worker:
        assert worker.plot(tmp_path / "child.png", *_args(), title="t") == tmp_path / "child.png"
    assert worker.used_child
    assert (tmp_path / "child.png").read_bytes() == (tmp_path / "here.png").read_bytes()


def test_no_child_draws_here(tmp_path, monkeypatch):
    plot_trajectory(tmp_path / "here.png", *_args(), title="t")
    monkeypatch.setattr(plot_worker.sys, "executable", str(tmp_path / "no-such-python"))
    worker = PlotWorker()
    assert worker._proc is None
    worker.plot(tmp_path / "fallback.png", *_args(), title="t")
    assert not worker.used_child
    assert (tmp_path / "fallback.png").read_bytes() == (tmp_path / "here.png").read_bytes()
    off = PlotWorker(start=False)
    off.plot(tmp_path / "off.png", *_args(), title="t")
    assert not off.used_child and (tmp_path / "off.png").is_file()


def test_child_that_died_or_failed_draws_here(tmp_path):
    worker = PlotWorker()
    worker._proc.kill()
    worker._proc.wait()
    worker.plot(tmp_path / "after_kill.png", *_args())
    assert not worker.used_child and (tmp_path / "after_kill.png").is_file()
    # bad arguments: the child fails, the error is raised here as without the worker
    with PlotWorker() as worker, pytest.raises(ValueError, match="expected positions"):
        worker.plot(tmp_path / "bad.png", np.zeros(5), np.zeros(5))
    assert not worker.used_child


def test_worker_never_asked_is_stopped():
    worker = PlotWorker()
    proc = worker._proc
    worker.close()
    assert proc.returncode is not None
    worker.close()  # twice is fine


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    return manhattan_bag(tmp_path_factory.mktemp("plot"), 60, seed=5, rate_hz=10.0)


def test_replay_png_is_the_same_with_and_without_the_worker(made, tmp_path):
    config = made.backend_config(optimization_period=2.0)
    pngs = []
    for flag in (True, False):
        out = tmp_path / f"worker_{flag}"
        result = replay(made.path, config, options=ReplayOptions(
            out_dir=out, quiet=True, write_bag=False, png_worker=flag))
        assert result.outputs["png"] == out / "trajectory.png"
        pngs.append((out / "trajectory.png").read_bytes())
    assert pngs[0][:8] == b"\x89PNG\r\n\x1a\n"
    assert pngs[0] == pngs[1]


def test_failed_replay_stops_the_worker(made, tmp_path, monkeypatch):
    started = []
    original = plot_worker._spawn

    def spawn():
        proc = original()
        started.append(proc)
        return proc

    monkeypatch.setattr(plot_worker, "_spawn", spawn)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "summary.json").write_text("{}")  # an earlier replay's, no --overwrite
    with pytest.raises(FileExistsError):
        replay(made.path, options=ReplayOptions(out_dir=tmp_path / "out", quiet=True))
    assert len(started) == 1 and started[0].returncode is not None

"""Replay's progress bar (tqdm, on stderr): over every message read, held back on short runs.

Forced on, it counts the messages read up to the total; ``quiet`` (and forced off) prints
none; by default tqdm holds it back for ``_PROGRESS_DELAY_S`` (set beyond any run here, so
no bar) and the replay's results do not depend on it.
"""

from __future__ import annotations

import re

import pytest
from simulated_bags import manhattan_bag

from graph_slam_backend.bags.replay import replay as replay_module
from graph_slam_backend.bags.replay.replay import ReplayOptions, replay


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    return manhattan_bag(tmp_path_factory.mktemp("progress"), 120, seed=6, rate_hz=10.0)


def test_forced_bar_counts_every_message(made, capsys):
    result = replay(made.path, made.backend_config(), options=ReplayOptions(progress=True))
    err = capsys.readouterr().err
    total = result.summary["messages_read"]["total"]
    assert total > replay_module._PROGRESS_STEP  # the bar is updated on the way, then at the end
    counts = [int(n) for n in re.findall(rf"(\d+)/{total}\b", err)]
    assert counts and counts[-1] == total and err.lstrip("\r").startswith("replay:")


@pytest.mark.parametrize("options", [dict(quiet=True), dict(progress=False),
                                     dict(quiet=False)])
def test_no_bar_when_quiet_off_or_short(made, capsys, monkeypatch, options):
    monkeypatch.setattr(replay_module, "_PROGRESS_DELAY_S", 1e6)  # "short": done before it
    reference = replay(made.path, made.backend_config(), options=ReplayOptions(progress=True))
    capsys.readouterr()
    result = replay(made.path, made.backend_config(), options=ReplayOptions(**options))
    assert "replay:" not in capsys.readouterr().err
    assert result.summary["messages_read"] == reference.summary["messages_read"]
    assert result.summary["final"] == reference.summary["final"]

"""The bags of simulated drives that the replay and play tests share (not a test module)."""

from __future__ import annotations

from pathlib import Path

from graph_slam_backend.bags.simulated.make_bag import (
    MakeBagConfig,
    MakeBagResult,
    simulate_source,
    write_bag,
)


def manhattan_bag(folder: Path, num_poses: int, seed: int, **config) -> MakeBagResult:  # noqa: ANN003
    """A Manhattan-grid drive of ``num_poses`` poses written as ``folder / "bag"``.

    ``seed`` seeds both the simulation and the bag (closure stamps, wrong closures);
    ``config``: the other :class:`MakeBagConfig` fields (``rate_hz``, ``closure_delay_s``...).
    """
    graph, truth = simulate_source("manhattan", num_poses, seed=seed)
    return write_bag(graph, folder / "bag", MakeBagConfig(seed=seed, **config), truth)

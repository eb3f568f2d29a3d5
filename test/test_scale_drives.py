"""The scale bench's generator: a 2D city walk and a 3D multi-level drive of any size.

Sizes and edge layout, determinism per seed, physical rates (1 m steps at 1.5 m/s, turns
well below 10 rad/s, ramps below 20 %), closures between poses within the radius and far
enough apart along the drive, noise consistent with the written information (chi2 of the
ground truth within a few sigma of its degrees of freedom), and the vectorised dead
reckoning the generator's graph starts from.
"""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.eval.scale_drives import (
    SCALE_DRIVE_KINDS,
    ScaleDriveConfig,
    simulate_scale_drive,
)
from graph_slam_backend.eval.simulation import dead_reckoning
from graph_slam_backend.geometry import se2, se3
from graph_slam_backend.graph.pose_graph import EdgeKind
from graph_slam_backend.solver.residuals import chi2

KINDS = sorted(SCALE_DRIVE_KINDS)
SIZE = 6000


@pytest.fixture(scope="module", params=KINDS)
def drive(request):
    cfg = ScaleDriveConfig(kind=request.param, num_poses=SIZE, seed=3)
    return cfg, simulate_scale_drive(cfg)


def _rotation_steps(truth: np.ndarray) -> np.ndarray:
    """Rotation angle between consecutive poses (rad)."""
    if truth.shape[1] == 3:
        return np.abs(se2.wrap_angle(np.diff(truth[:, 2])))
    q = se3.quat_multiply(se3.quat_conjugate(truth[:-1, 3:]), truth[1:, 3:])
    return np.linalg.norm(se3.to_rotation_vector(q), axis=1)


def test_size_and_edge_layout(drive):
    cfg, d = drive
    g, n = d.graph, cfg.num_poses
    assert g.dim == cfg.dim and g.num_poses == n
    assert d.ground_truth.shape == (n, 3 if cfg.dim == 2 else 7)
    assert np.array_equal(g.edge_i[:n - 1], np.arange(n - 1))
    assert np.array_equal(g.edge_j[:n - 1], np.arange(1, n))
    assert (g.edge_kind[:n - 1] == EdgeKind.ODOMETRY).all()
    loops = g.edge_kind == EdgeKind.LOOP_CLOSURE
    assert np.array_equal(d.true_closures, loops)  # no wrong closures asked for
    assert 0.2 * n < loops.sum() < 0.8 * n  # a place is revisited, not every time
    assert np.array_equal(g.poses[0], d.ground_truth[0])
    assert d.travel_m.shape == (n,) and d.node_period_s == pytest.approx(1.0 / 1.5)


def test_block_grows_with_the_size():
    """The block holds about 1 m^2 of street grid per pose: the issue's walk at 100,000."""
    for n in (2000, 100_000):
        d = simulate_scale_drive(ScaleDriveConfig(num_poses=n, seed=0))
        assert np.sqrt(n) <= d.block_side_m < np.sqrt(n) + 16.0
        # the turning bulbs reach past the edge streets by up to 2.5 turnaround radii
        assert (d.ground_truth[:, :2].min(0) > -5.0).all()
        assert (d.ground_truth[:, :2].max(0) < d.block_side_m + 5.0).all()
    # 100,000 poses in a 320 m block: about half of them revisit a place (the issue: 44 %)
    assert 0.35 * n < d.true_closures.sum() < 0.6 * n


@pytest.mark.parametrize("kind", KINDS)
def test_deterministic_per_seed(kind):
    a, b, c = (simulate_scale_drive(ScaleDriveConfig(kind=kind, num_poses=1500, seed=s))
               for s in (5, 5, 6))
    for name in ("poses", "edge_i", "edge_j", "measurements", "information"):
        assert np.array_equal(getattr(a.graph, name), getattr(b.graph, name)), name
    assert np.array_equal(a.ground_truth, b.ground_truth)
    assert not np.array_equal(a.ground_truth, c.ground_truth)


def test_physical_rates(drive):
    cfg, d = drive
    truth, dt = d.ground_truth, d.node_period_s
    assert np.allclose(np.diff(d.travel_m), cfg.step_m)
    step = np.linalg.norm(np.diff(truth[:, :cfg.dim], axis=0), axis=1)
    # 1 m of travel a keyframe: chords of the arcs are a little shorter, ramps a little longer
    assert np.median(step) == pytest.approx(1.0, abs=1e-3)
    assert step.min() > 0.7 and step.max() < 1.05
    speed = step / dt
    assert speed.min() > 1.0 and speed.max() < 2.0
    turn_rate = _rotation_steps(truth) / dt
    assert turn_rate.max() < 3.0  # well below 10 rad/s
    if cfg.dim == 3:
        z = truth[:, 2]
        assert np.unique(np.round(z[np.abs(np.diff(z, append=z[-1])) < 1e-9], 6)).size >= 2
        assert np.abs(np.diff(z)).max() / cfg.step_m < 0.2  # ramps below 20 %


def test_closures_link_poses_within_the_radius(drive):
    cfg, d = drive
    g = d.graph
    loops = np.flatnonzero(g.edge_kind == EdgeKind.LOOP_CLOSURE)
    older, newer = g.edge_i[loops], g.edge_j[loops]
    dist = np.linalg.norm(d.ground_truth[older, :cfg.dim] - d.ground_truth[newer, :cfg.dim],
                          axis=1)
    assert dist.max() <= cfg.closure_radius_m
    assert (d.travel_m[newer] - d.travel_m[older] >= cfg.min_gap_m).all()
    assert np.unique(newer).size == newer.size  # one closure per newer pose at most
    if cfg.dim == 3:  # floors 3 m apart never close to each other
        assert np.abs(d.ground_truth[older, 2] - d.ground_truth[newer, 2]).max() < 0.5


def test_noise_consistent_with_the_information(drive):
    _, d = drive
    g = d.graph
    dof = g.num_edges * g.tangent_size
    value = chi2(g, d.ground_truth)
    assert abs(value - dof) < 4.0 * np.sqrt(2.0 * dof), (value, dof)
    assert chi2(g) > 10 * dof  # dead reckoning has drifted: the closures disagree with it


def test_wrong_closures_are_marked():
    d = simulate_scale_drive(ScaleDriveConfig(num_poses=2000, seed=1, wrong_fraction=0.2))
    loops = d.graph.edge_kind == EdgeKind.LOOP_CLOSURE
    wrong = loops & ~d.true_closures
    assert wrong.sum() == round(0.2 * d.true_closures.sum())
    assert not d.true_closures[~loops].any()


@pytest.mark.parametrize("settings", [dict(kind="helix"), dict(num_poses=1),
                                      dict(street_spacing_m=8.0),
                                      dict(kind="multilevel_drive", levels=1)])
def test_refuses_settings_it_cannot_drive(settings):
    with pytest.raises(ValueError):
        ScaleDriveConfig(**settings)


@pytest.mark.parametrize("lie,make", [
    (se2, lambda rng, n: np.column_stack([rng.normal(1, 0.1, n), rng.normal(0, 0.1, (n, 2))])),
    (se3, lambda rng, n: np.column_stack([rng.normal(1, 0.1, (n, 3)),
                                          se3.from_rotation_vector(rng.normal(0, 0.1, (n, 3)))])),
])
def test_dead_reckoning_composes_the_steps(lie, make):
    rng = np.random.default_rng(0)
    steps = make(rng, 300)
    start = lie.compose(lie.identity(), steps[0])
    expected = [start]
    for z in steps:
        expected.append(lie.compose(expected[-1], z))
    assert np.allclose(dead_reckoning(start, steps), np.array(expected), atol=1e-9)

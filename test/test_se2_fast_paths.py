"""The SE(2) single-pose path of ``compose`` gives bit for bit the batch formula's numbers.

One pose ``(3,)`` against one goes through plain floats with numpy's ``cos``, ``sin`` and
:func:`~graph_slam_backend.geometry.se2.wrap_angle`; the result must equal, not merely be
close to, the batch formula's, for single poses and against the rows of a batch.
"""

import numpy as np

from graph_slam_backend.geometry import se2


def _ref_compose(a, b):
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, se2.wrap_angle(a[..., 2] + b[..., 2])], -1)


def _poses(rng, n):
    out = rng.normal(scale=50.0, size=(n, 3))
    out[:, 2] = rng.uniform(-4.0, 4.0, n)  # past +-pi too: the wrap is part of the formula
    out[:5, 2] = [np.pi, -np.pi, 0.0, np.pi / 2, -3 * np.pi / 2]
    return out


def test_single_pose_compose_matches_the_batch_bit_for_bit():
    rng = np.random.default_rng(7)
    a, b = _poses(rng, 500), _poses(rng, 500)
    batch = se2.compose(a, b)
    np.testing.assert_array_equal(batch, _ref_compose(a, b))
    for k in range(a.shape[0]):
        one = se2.compose(a[k], b[k])
        assert one.shape == (3,) and one.dtype == np.float64
        np.testing.assert_array_equal(one, batch[k])
        np.testing.assert_array_equal(one, _ref_compose(a[k], b[k]))


def test_single_pose_compose_takes_lists_and_broadcasts_as_before():
    a, b = [1.0, 2.0, 0.5], [0.3, -0.2, 3.0]
    np.testing.assert_array_equal(se2.compose(a, b), _ref_compose(np.array(a), np.array(b)))
    many = np.array([b, b])
    np.testing.assert_array_equal(se2.compose(np.array(a), many),
                                  _ref_compose(np.array(a), many))

"""Intake, third round: odometry prepared once across closures, 3D closure information deferred.

* :meth:`Backend.prepare_odometry_batch` once over many messages, then consecutive rows
  (:meth:`OdometryBatch.rows`) through :meth:`Backend.add_prepared_odometry` between the loop
  closures, gives the graph, counters and outcomes of :meth:`Backend.add_odometry` per message;
* :func:`is_clearly_definite_6x6` never clears a covariance that the reference
  (:func:`covariance_to_information`) refuses, and clears the ordinary ones;
* a 3D closure whose information is converted at the flush gives the graph of the immediate
  conversion, bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_odometry_run_intake import _close, assert_same_backend, feed_per_message, stream

from graph_slam_backend.backend import Backend
from graph_slam_backend.backend.closures import book as closures_module
from graph_slam_backend.noise.information import InvalidCovarianceError, covariance_to_information
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.validation.covariance import covariance_problem, is_clearly_definite_6x6


def _feed_prepared(b: Backend, messages: list[dict], closures: list, stretch: int) -> list:
    """The stream prepared ``stretch`` messages at a time, rows taken between the closures."""
    after = dict(closures)
    outcomes = []
    for first in range(0, len(messages), stretch):
        part = [(i, m) for i, m in enumerate(messages[first:first + stretch], first)
                if m["cov"] is not None]
        rows = {i: r for r, (i, _) in enumerate(part)}
        batch = b.prepare_odometry_batch(
            [m["stamp"] for _, m in part], np.array([m["pose7"] for _, m in part]),
            np.array([m["cov"] for _, m in part]), [m["frame"] for _, m in part])
        start = None
        for i in range(first, min(first + stretch, len(messages))):
            if i in rows:
                start = rows[i] if start is None else start
            else:  # an unknown covariance goes in on its own
                m = messages[i]
                outcomes.append(b.add_odometry(m["stamp"], m["pose7"], m["cov"], m["frame"]))
            if start is not None and (i in after or i + 1 not in rows):
                outcomes.extend(b.add_prepared_odometry(batch.rows(start, rows[i] + 1)))
                start = None
            if i in after:
                outcomes.append(_close(b, after[i]))
    return outcomes


@pytest.mark.parametrize("mode", ["2d", "3d"])
@pytest.mark.parametrize("stretch", [1, 37, 1000])
def test_prepared_rows_between_closures_equal_per_message(mode, stretch):
    config = BackendConfig(mode=mode)
    messages, closures = stream(config.dim)
    a, b = Backend(config), Backend(config)
    assert feed_per_message(a, messages, closures) == _feed_prepared(b, messages, closures,
                                                                      stretch)
    assert a.counters["closures_accepted"] > 5
    assert_same_backend(a, b)


def _adversarial_covariances(rng: np.random.Generator) -> list[np.ndarray]:
    """6x6 covariances around every boundary of the reference, and ordinary ones."""
    out = []
    for _ in range(300):
        a = rng.normal(size=(6, 6)) * 10.0 ** rng.uniform(-3, 1, (6, 1))
        out.append(a @ a.T)  # ordinary
        u = rng.normal(size=(6, 5))
        singular = u @ u.T
        for ridge in (1e-4, 1e-6, 1e-8, 1e-9, 1e-10, 1e-11, 1e-13, 0.0, -1e-9):
            out.append(singular + ridge * np.trace(singular) * np.eye(6))
        c = a @ a.T
        i, j = rng.choice(6, 2, replace=False)
        scale = np.sqrt(c[i, i] * c[j, j])
        for rtol in (0.5e-6, 0.99e-6, 1.01e-6, 2e-6):  # asymmetric around the tolerance
            d = c.copy()
            d[i, j] += rtol * scale
            out.append(d)
        d = c.copy()
        d[i, i] = -d[i, i]
        out.append(d)
        d = c.copy()
        d[i, i] = 0.0
        out.append(d)
        d = c.copy()
        d[i, j] = d[j, i] = 1e3 * scale  # a correlation far above one
        out.append(d)
        d = c.copy()
        d[i, j] = rng.choice([np.nan, np.inf, -np.inf])
        out.append(d)
        d = np.diag(np.diag(c))
        d[i, i] = 1e-300  # tiny variances
        out.append(d)
    return out


def test_clearly_definite_6x6_never_clears_what_the_reference_refuses():
    rng = np.random.default_rng(8)
    cleared = refused_by_reference = 0
    for cov in _adversarial_covariances(rng):
        try:
            covariance_to_information(cov, "3d")
            accepted = True
        except InvalidCovarianceError:
            accepted = False
            refused_by_reference += 1
        if is_clearly_definite_6x6(cov.tolist()):
            cleared += 1
            assert accepted and covariance_problem(cov) is None, cov
    assert cleared > 600 and refused_by_reference > 600  # both sides well exercised
    assert not is_clearly_definite_6x6([[1.0] * 5] * 6)  # not 6x6: not surely


def test_deferred_3d_closure_information_equals_the_immediate_conversion(monkeypatch):
    config = BackendConfig(mode="3d")
    messages, closures = stream(config.dim)
    deferred = Backend(config)
    checks = {3: is_clearly_definite_6x6}
    calls = []

    def counting(m):
        calls.append(is_clearly_definite_6x6(m))
        return calls[-1]

    monkeypatch.setattr(closures_module, "_CLEARLY_DEFINITE", {2: checks[3], 3: counting})
    out_deferred = feed_per_message(deferred, messages, closures)
    monkeypatch.setattr(closures_module, "_CLEARLY_DEFINITE", {2: checks[3], 3: lambda m: False})
    immediate = Backend(config)
    assert feed_per_message(immediate, messages, closures) == out_deferred
    assert sum(calls) == deferred.counters["closures_accepted"] > 5  # every one deferred
    assert_same_backend(deferred, immediate)

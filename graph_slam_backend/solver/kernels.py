"""Robust kernels for wrong loop closures: Huber, Cauchy and DCS, by edge kind.

A kernel maps an edge's squared Mahalanobis error ``s = e^T Omega e`` to a cost ``rho(s)``;
iteratively reweighted Gauss-Newton then weights each edge's contribution to ``H`` and ``b``
by ``w = rho'(s)`` at every linearization (as g2o does, without the second-order term). The
``width`` is in the units of ``sqrt(s)`` (Mahalanobis distance), for DCS it is ``phi`` in the
units of ``s``. DCS (Agarwal et al. 2013) is used as the M-estimator whose IRLS weight is
the square of its scale factor: ``rho(s) = phi (3 s - phi) / (phi + s)`` above ``phi``.
With kernels the solver minimizes ``sum rho(s)`` and reports that sum as chi2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from graph_slam_backend.graph.pose_graph import EdgeKind

KERNELS = ("none", "huber", "cauchy", "dcs")


@dataclass(frozen=True)
class RobustKernel:
    """One robust kernel.

    Attributes
    ----------
    name : str
        ``"none"`` (least squares), ``"huber"``, ``"cauchy"`` or ``"dcs"``.
    width : float
        Huber's ``delta`` and Cauchy's ``c`` (Mahalanobis distance); DCS's ``phi``.

    """

    name: str = "none"
    width: float = 1.0

    def __post_init__(self) -> None:
        """Validate the kernel."""
        if self.name not in KERNELS:
            raise ValueError(f"unknown robust kernel {self.name!r}: expected one of {KERNELS}")
        if not (np.isfinite(self.width) and self.width > 0):
            raise ValueError(f"robust kernel width must be positive, got {self.width!r}")

    def cost_and_weight(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return ``rho(s)`` and the IRLS weight ``rho'(s)`` per edge."""
        s = np.maximum(s, 0.0)
        if self.name == "none":
            return s, np.ones_like(s)
        if self.name == "huber":
            delta2 = self.width**2
            root = np.sqrt(np.maximum(s, delta2))
            inside = s <= delta2
            return (np.where(inside, s, 2.0 * self.width * root - delta2),
                    np.where(inside, 1.0, self.width / root))
        if self.name == "cauchy":
            c2 = self.width**2
            return c2 * np.log1p(s / c2), 1.0 / (1.0 + s / c2)
        # Dynamic covariance scaling scales the error by min(1, 2 phi / (phi + s)): the IRLS
        # weight is that scale squared, and integrating it gives the bounded cost below.
        phi = self.width
        inside = s <= phi
        return (np.where(inside, s, phi * (3.0 * s - phi) / (phi + s)),
                np.where(inside, 1.0, (2.0 * phi / (phi + s)) ** 2))


@dataclass(frozen=True)
class RobustKernels:
    """Which kernel applies to which edge kind (default: none for all).

    ``priors`` applies to the pose and position priors of a factor graph
    (:mod:`graph_slam_backend.solver.factor_linearization`); :attr:`active` and
    :meth:`cost_and_weight` are about the pose-pose edges.
    """

    odometry: RobustKernel = RobustKernel()
    loop_closure: RobustKernel = RobustKernel()
    priors: RobustKernel = RobustKernel()

    @property
    def active(self) -> bool:
        """Whether any kernel other than least squares is set on the pose-pose edges."""
        return self.odometry.name != "none" or self.loop_closure.name != "none"

    def cost_and_weight(self, s: np.ndarray, kind: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return per-edge cost and weight, each edge by its kind's kernel."""
        cost_o, weight_o = self.odometry.cost_and_weight(s)
        cost_l, weight_l = self.loop_closure.cost_and_weight(s)
        loop = kind == EdgeKind.LOOP_CLOSURE
        return np.where(loop, cost_l, cost_o), np.where(loop, weight_l, weight_o)


@dataclass(frozen=True)
class RobustPipelineConfig:
    """Settings of :func:`optimize_robust`.

    Attributes
    ----------
    dcs_schedule : tuple of float
        DCS ``phi`` of each warm-started stage on the loop closures, in order.
    inlier_probability : float
        After the stages, a loop closure whose chi2 is below this quantile of the chi-square
        distribution (as many degrees of freedom as a pose) is an inlier.

    """

    dcs_schedule: tuple[float, ...] = (1.0, 10.0)
    inlier_probability: float = 0.999999

    def __post_init__(self) -> None:
        """Validate the settings."""
        if not self.dcs_schedule or min(self.dcs_schedule) <= 0:
            raise ValueError("dcs_schedule needs at least one positive phi")
        if not 0.0 < self.inlier_probability < 1.0:
            raise ValueError("inlier_probability must be in (0, 1)")

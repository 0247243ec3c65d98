"""Experts: log-densities on vectors u ∈ R^d, batched as U (N, d), with analytic gradients in u and in
their named parameters (see pinvi.experts.base for the interface and per-sample parameters)."""

from pinvi.experts.base import Expert
from pinvi.experts.bingham import MatrixBinghamVonMisesFisher, rotation_gaussian
from pinvi.experts.gaussian import Gaussian
from pinvi.experts.maximum import BestOf
from pinvi.experts.mixture import GaussianMixtureExpert
from pinvi.experts.inequality import (ConvexPolygon, HalfPlane, HalfPlanes, LowerBound, SoftBox, UpperBound,
                                      log_ndtr_and_ratio)
from pinvi.experts.unigauss import UniGauss

__all__ = [
    "Expert",
    "Gaussian",
    "MatrixBinghamVonMisesFisher",
    "rotation_gaussian",
    "HalfPlane",
    "HalfPlanes",
    "UpperBound",
    "LowerBound",
    "SoftBox",
    "ConvexPolygon",
    "UniGauss",
    "BestOf",
    "GaussianMixtureExpert",
    "log_ndtr_and_ratio",
]

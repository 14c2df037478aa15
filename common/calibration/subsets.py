"""Repeated fitting on subsets, keeping the fit of least algebraic distance (Cui et al., sec. 3.3).

Each subset is fitted with the constrained ellipsoid fit; its algebraic distance per sample
(λ / n, with N normalised to k J − I² = 1) ranks it. Subsets free of outliers have the least
distance. The chosen fit then classifies every sample (radial residual against the fitted
ellipsoid) and the constrained fit is repeated on the inliers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.calibration.conic import K_PAPER, Quadric, fit_quadric
from common.calibration.ellipsoid import ellipsoid_from_quadric

MIN_SUBSET = 30


@dataclass(frozen=True)
class SubsetFit:
    """The inlier refit, the best subset's fit, the inlier mask and how many subsets were tried."""

    quadric: Quadric
    best_subset: Quadric
    inliers: np.ndarray
    subsets_tried: int


def relative_radial_residual(samples: np.ndarray, quadric: Quadric) -> np.ndarray:
    """√((m − b)ᵀ A (m − b)) − 1 per sample for the ellipsoid of `quadric` (A normalised to 1)."""
    ellipsoid = ellipsoid_from_quadric(quadric)
    e = samples - ellipsoid.centre
    return np.sqrt(np.maximum(np.einsum("ij,ij->i", e @ ellipsoid.shape, e), 0.0)) - 1.0


def robust_scale(values: np.ndarray) -> float:
    """1.4826 × median absolute deviation (σ of a Gaussian core)."""
    return float(1.4826 * np.median(np.abs(values - np.median(values))))


def fit_on_subsets(
    samples: np.ndarray,
    subsets: int = 60,
    subset_size: int | None = None,
    k: float = K_PAPER,
    inlier_sigmas: float = 4.0,
    inlier_floor: float = 0.005,
    seed: int = 0,
) -> SubsetFit:
    """Fit random subsets, keep the least algebraic distance per sample, refit on its inliers.

    A sample is an inlier when its relative radial residual against the best subset fit is within
    max(inlier_sigmas × robust σ, inlier_floor).
    """
    samples = np.asarray(samples, dtype=float)
    n = len(samples)
    size = subset_size or max(MIN_SUBSET, min(n // 20, 200))
    size = min(size, n)
    rng = np.random.default_rng(seed)
    best: Quadric | None = None
    best_score = np.inf
    tried = 0
    for _ in range(subsets):
        index = rng.choice(n, size=size, replace=False)
        try:
            quadric = fit_quadric(samples[index], k=k)
        except np.linalg.LinAlgError:
            continue
        tried += 1
        if not quadric.is_ellipsoid():
            continue
        score = quadric.algebraic_distance / size
        if score < best_score:
            best, best_score = quadric, score
    if best is None:
        raise np.linalg.LinAlgError("no subset gave an ellipsoid")
    residual = relative_radial_residual(samples, best)
    threshold = max(inlier_sigmas * robust_scale(residual), inlier_floor)
    inliers = np.abs(residual - np.median(residual)) <= threshold
    refit = fit_quadric(samples[inliers], k=k) if inliers.sum() >= MIN_SUBSET else best
    if not refit.is_ellipsoid():
        refit = best
    residual = relative_radial_residual(samples, refit)
    threshold = max(inlier_sigmas * robust_scale(residual), inlier_floor)
    inliers = np.abs(residual - np.median(residual)) <= threshold
    return SubsetFit(quadric=refit, best_subset=best, inliers=inliers, subsets_tried=tried)

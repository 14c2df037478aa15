"""Quality figures of a calibration: residuals, orientation coverage, shape and conditioning."""

from __future__ import annotations

import numpy as np

COVERAGE_BINS = 100
OUTLIER_RELATIVE = 0.10


def sphere_bins(count: int = COVERAGE_BINS) -> np.ndarray:
    """Centres (count, 3) of nearly equal-area bins on the unit sphere (Fibonacci lattice)."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    azimuth = np.pi * (1.0 + 5.0**0.5) * i
    r = np.sqrt(1.0 - z * z)
    return np.column_stack((r * np.cos(azimuth), r * np.sin(azimuth), z))


def bin_indices(vectors: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Index of the nearest bin centre (largest cosine) for each vector (n, 3)."""
    return np.argmax(vectors @ centres.T, axis=1)


def coverage(vectors: np.ndarray, bins: int = COVERAGE_BINS) -> float:
    """Fraction of `bins` equal-area bins of the sphere that hold at least one direction."""
    vectors = np.asarray(vectors, dtype=float)
    if len(vectors) == 0:
        return 0.0
    occupied = np.bincount(bin_indices(vectors, sphere_bins(bins)), minlength=bins) > 0
    return float(occupied.sum() / bins)


def radial_errors(corrected: np.ndarray, field: float) -> np.ndarray:
    """‖corrected‖ − B per sample."""
    return np.linalg.norm(corrected, axis=1) - field


def design_condition_number(samples: np.ndarray) -> float:
    """2-norm condition number of the column-equilibrated conic design matrix of the samples.

    Large when the samples do not determine an ellipsoid (planar, partial coverage).
    """
    from common.calibration.conic import normalisation, scatter_matrix

    centre, scale = normalisation(samples)
    s = scatter_matrix(samples, centre, scale)
    d = np.sqrt(np.diag(s))
    eigenvalues = np.linalg.eigvalsh(s / np.outer(d, d))
    if eigenvalues[0] <= 0:
        return float("inf")
    return float(np.sqrt(eigenvalues[-1] / eigenvalues[0]))


def angle_to_gravity_deg(mag: np.ndarray, acc: np.ndarray) -> np.ndarray:
    """Angle (deg) between each field vector and the accelerometer's specific force."""
    cos = np.einsum("ij,ij->i", mag, acc) / (
        np.linalg.norm(mag, axis=1) * np.linalg.norm(acc, axis=1)
    )
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def quality_report(
    raw: np.ndarray,
    corrected: np.ndarray,
    field: float,
    method: str,
    axis_ratio: float,
    acc: np.ndarray | None = None,
    static: np.ndarray | None = None,
) -> dict:
    """Every figure that judges a fit (see the keys); residuals in the field's unit and percent."""
    errors = radial_errors(corrected, field)
    magnitude = np.linalg.norm(corrected, axis=1)
    rms = float(np.sqrt(np.mean(errors**2)))
    report = {
        "method": method,
        "sample_count": int(len(raw)),
        "residual_rms": rms,
        "residual_rms_percent": 100.0 * rms / field,
        "magnitude_mean": float(magnitude.mean()),
        "magnitude_spread_percent": float(100.0 * magnitude.std() / magnitude.mean()),
        "outlier_fraction": float(np.mean(np.abs(errors) > OUTLIER_RELATIVE * field)),
        "coverage": coverage(corrected),
        "coverage_bins": COVERAGE_BINS,
        "axis_ratio": float(axis_ratio),
        "condition_number": design_condition_number(raw),
    }
    if acc is not None:
        mask = static if static is not None else np.ones(len(raw), dtype=bool)
        raw_angle = angle_to_gravity_deg(raw[mask], acc[mask])
        corrected_angle = angle_to_gravity_deg(corrected[mask], acc[mask])
        report["static_sample_count"] = int(mask.sum())
        report["gravity_angle_std_deg_raw"] = float(raw_angle.std())
        report["gravity_angle_std_deg"] = float(corrected_angle.std())
        report["gravity_angle_mean_deg"] = float(corrected_angle.mean())
    return report

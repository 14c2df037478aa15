"""Gates: refuse a sample set or a fit that cannot give a trustworthy calibration, saying why."""

from __future__ import annotations

import numpy as np

from common.calibration.errors import (
    NonFiniteSamples,
    NotAnEllipsoid,
    OutlierDominated,
    PlanarSamples,
    TooFewSamples,
)

MIN_SAMPLES = 100
PLANAR_THICKNESS = 0.05
MAX_OUTLIER_FRACTION = 0.25
MAX_AXIS_RATIO = 10.0
MIN_COVERAGE = 0.1


def planarity(samples: np.ndarray) -> float:
    """√(λ_min / λ_max) of the samples' covariance: thickness over width (0 for a plane)."""
    eigenvalues = np.linalg.eigvalsh(np.cov(samples.T))
    if eigenvalues[-1] <= 0:
        return 0.0
    return float(np.sqrt(max(eigenvalues[0], 0.0) / eigenvalues[-1]))


def check_samples(mag: np.ndarray, acc: np.ndarray | None = None) -> None:
    """Refuse non-finite, too few or planar sets (raises a CalibrationRefused subclass)."""
    mag = np.asarray(mag, dtype=float)
    if mag.ndim != 2 or mag.shape[1] != 3:
        raise ValueError(f"magnetometer samples must be (n, 3), got shape {mag.shape}")
    bad = ~np.all(np.isfinite(mag), axis=1)
    if acc is not None:
        acc = np.asarray(acc, dtype=float)
        if acc.shape != mag.shape:
            raise ValueError(
                f"accelerometer shape {acc.shape} differs from magnetometer {mag.shape}"
            )
        bad |= ~np.all(np.isfinite(acc), axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise NonFiniteSamples(f"{int(bad.sum())} of {len(mag)} samples, first at index {first}")
    if len(mag) < MIN_SAMPLES:
        raise TooFewSamples(f"{len(mag)} samples, at least {MIN_SAMPLES} needed")
    thickness = planarity(mag)
    if thickness < PLANAR_THICKNESS:
        raise PlanarSamples(f"thickness/width {thickness:.3f} < {PLANAR_THICKNESS}")


def check_fit(quality: dict, is_ellipsoid: bool) -> None:
    """Refuse a fit that is not a plausible ellipsoid or that leaves too many outliers."""
    if not is_ellipsoid:
        raise NotAnEllipsoid("the fitted quadric is not a real ellipsoid")
    if not quality["axis_ratio"] <= MAX_AXIS_RATIO:
        raise NotAnEllipsoid(
            f"axis ratio {quality['axis_ratio']:.1f} > {MAX_AXIS_RATIO}: degenerate fit"
        )
    if quality["coverage"] < MIN_COVERAGE:
        raise NotAnEllipsoid(
            f"the samples cover only {100 * quality['coverage']:.0f} % of the fitted surface, "
            f"at least {100 * MIN_COVERAGE:.0f} % needed"
        )
    if quality["outlier_fraction"] > MAX_OUTLIER_FRACTION:
        raise OutlierDominated(
            f"{100 * quality['outlier_fraction']:.0f} % of samples off the field magnitude by "
            f"more than 10 %, at most {100 * MAX_OUTLIER_FRACTION:.0f} % allowed"
        )

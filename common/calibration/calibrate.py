"""One entry point: from magnetometer (and accelerometer) samples to a judged Calibration.

Methods:
- `paper`: the constrained ellipsoid fit with k = 4 (Cui et al.), with Li & Griffiths' k search
  when it gives a tighter fit (sensors whose ellipsoid k = 4 does not admit);
- `robust`: the paper's repeated fitting on subsets, least algebraic distance, inlier refit;
- `ml`: maximum-likelihood refinement of the paper (or robust) fit, min Σ(‖G(m − b)‖ − B)²;
- `accel`: joint fit with the accelerometer for partial rotations (tilts ≤ ~40°), which also
  estimates the rotation from the magnetometer to the accelerometer frame;
- `auto`: robust when the paper fit leaves outliers, then ml; accel when an accelerometer is given
  and the orientations cover less than PARTIAL_COVERAGE of the sphere;
- `walk`: in-use calibration from a walk, aided by the navigation filter's attitude; it needs
  the inertial samples as well, so its entry point is `common.calibration.walk.calibrate_walk`
  (`magstep calib fit --method walk FILE`; live: the calibration service's in-use estimator).
The corrected field is `soft_iron @ (m − hard_iron)` (for `accel`, in the accelerometer frame).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from dataclasses import field as dataclass_field
from functools import cached_property
from typing import Any

import numpy as np

from common.calibration.conic import K_PAPER, Quadric, fit_quadric, prepare, search_k
from common.calibration.ellipsoid import Ellipsoid, ellipsoid_from_quadric, sphere_fit
from common.calibration.errors import NotAnEllipsoid
from common.calibration.field import GeomagneticField, normalised_field
from common.calibration.gates import check_fit, check_samples
from common.calibration.inertial import calibrate_with_gravity, static_mask
from common.calibration.quality import OUTLIER_RELATIVE, coverage, quality_report
from common.calibration.refine import refine_maximum_likelihood
from common.calibration.subsets import fit_on_subsets, relative_radial_residual

log = logging.getLogger(__name__)

METHODS = ("paper", "robust", "ml", "accel", "auto", "walk")
SESSION_METHODS = METHODS[:-1]
"""The methods that fit a collected set of magnetometer (and accelerometer) samples."""
PARTIAL_COVERAGE = 0.6
AUTO_OUTLIER_FRACTION = 0.01


def json_ready(value: Any) -> Any:
    """Numbers, lists and maps with NaN and infinities replaced by None (strict JSON, msgpack)."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


@dataclass
class Calibration:
    """Hard iron b and correction matrix S: corrected = S (m − b), in `field.unit`."""

    hard_iron: np.ndarray
    soft_iron: np.ndarray
    field: GeomagneticField
    method: str
    quality: dict = dataclass_field(default_factory=dict)
    misalignment: np.ndarray = dataclass_field(default_factory=lambda: np.eye(3))
    notes: list[str] = dataclass_field(default_factory=list)

    def apply(self, mag: np.ndarray) -> np.ndarray:
        """Corrected field soft_iron @ (m − hard_iron) for (n, 3) or (3,) readings."""
        mag = np.asarray(mag, dtype=float)
        return (mag - self.hard_iron) @ self.soft_iron.T

    @cached_property
    def _coefficients(self) -> tuple[float, ...]:
        return (*self.hard_iron.tolist(), *self.soft_iron.ravel().tolist())

    def apply_one(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """``apply`` of one reading given as three floats, in floats: the per-sample path,
        without arrays (equal to ``apply`` to rounding)."""
        bx, by, bz, s00, s01, s02, s10, s11, s12, s20, s21, s22 = self._coefficients
        dx, dy, dz = x - bx, y - by, z - bz
        return (
            s00 * dx + s01 * dy + s02 * dz,
            s10 * dx + s11 * dy + s12 * dz,
            s20 * dx + s21 * dy + s22 * dz,
        )

    def as_dict(self) -> dict:
        """JSON-ready mapping (the `magstep calib fit --json` object)."""
        return {
            "hard_iron": [float(v) for v in self.hard_iron],
            "soft_iron": [[float(v) for v in row] for row in self.soft_iron],
            "field": float(self.field.magnitude),
            "unit": self.field.unit,
            "method": self.method,
            "quality": json_ready(self.quality),
            "misalignment": [[float(v) for v in row] for row in self.misalignment],
            "field_source": self.field.source,
            "inclination_deg": self.field.inclination_deg,
            "declination_deg": self.field.declination_deg,
            "notes": list(self.notes),
        }

    @classmethod
    def from_dict(cls, data: dict) -> Calibration:
        """Inverse of as_dict; ValueError on missing or malformed fields."""
        try:
            hard_iron = np.asarray(data["hard_iron"], dtype=float)
            soft_iron = np.asarray(data["soft_iron"], dtype=float)
            magnitude = float(data["field"])
            unit = str(data["unit"])
            method = str(data["method"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a calibration: {exc!r}") from exc
        if hard_iron.shape != (3,) or soft_iron.shape != (3, 3):
            raise ValueError("hard_iron must have 3 values and soft_iron 3×3")
        if not (np.all(np.isfinite(hard_iron)) and np.all(np.isfinite(soft_iron))):
            raise ValueError("calibration values must be finite")
        if not np.isfinite(magnitude) or magnitude <= 0:
            raise ValueError("field must be a positive number")
        misalignment = np.asarray(data.get("misalignment", np.eye(3)), dtype=float)
        return cls(
            hard_iron=hard_iron,
            soft_iron=soft_iron,
            field=GeomagneticField(
                magnitude,
                unit,
                str(data.get("field_source", "")),
                data.get("inclination_deg"),
                data.get("declination_deg"),
            ),
            method=method,
            quality=dict(data.get("quality", {})),
            misalignment=misalignment,
            notes=list(data.get("notes", [])),
        )


@dataclass(frozen=True)
class _MagOnly:
    ellipsoid: Ellipsoid
    quadric: Quadric
    inliers: np.ndarray
    stage: str


def paper_fit(samples: np.ndarray, k_search: bool = True) -> Quadric:
    """Constrained fit with k = 4; with k_search, Li & Griffiths' search result when it fits the
    samples more tightly (smaller RMS relative radial residual)."""
    q4: Quadric | None
    prepared = prepare(samples)
    try:
        q4 = fit_quadric(prepared, k=K_PAPER)
        if not q4.is_ellipsoid():
            q4 = None
    except np.linalg.LinAlgError:
        q4 = None
    if not k_search:
        if q4 is None:
            raise NotAnEllipsoid("the k = 4 fit is not a real ellipsoid (k search off)")
        return q4
    try:
        qk, _ = search_k(prepared)
    except np.linalg.LinAlgError:
        qk = None
    candidates = [q for q in (q4, qk) if q is not None]
    if not candidates:
        raise NotAnEllipsoid("neither k = 4 nor the k search gave a real ellipsoid")
    rms = [float(np.sqrt(np.mean(relative_radial_residual(samples, q) ** 2))) for q in candidates]
    return candidates[int(np.argmin(rms))]


def _sphere_quadric(sphere: Ellipsoid) -> Quadric:
    """The quadric ‖m − c‖² − r² = 0 of a sphere fit, normalised to 4J − I² = 1."""
    alpha = 1.0 / np.sqrt(3.0)
    c = sphere.centre
    radius_sq = 1.0 / sphere.shape[0, 0]
    coefficients = alpha * np.array([1, 1, 1, 0, 0, 0, *(-c), c @ c - radius_sq])
    return Quadric(coefficients, float("nan"), K_PAPER, 0)


def _mag_only(samples: np.ndarray, method: str, seed: int) -> _MagOnly:
    everyone = np.ones(len(samples), dtype=bool)
    if method != "robust":
        try:
            quadric = paper_fit(samples)
            residual = relative_radial_residual(samples, quadric)
            outliers = float(np.mean(np.abs(residual) > OUTLIER_RELATIVE))
            if method == "paper" or outliers <= AUTO_OUTLIER_FRACTION:
                return _MagOnly(ellipsoid_from_quadric(quadric), quadric, everyone, "paper")
            log.info("paper_fit_outliers fraction=%.3f switching=robust", outliers)
        except NotAnEllipsoid:
            if method == "paper":
                raise
    try:
        k = search_k(samples)[0].k
    except np.linalg.LinAlgError:
        k = K_PAPER
    try:
        subset_fit = fit_on_subsets(samples, k=k, seed=seed)
    except np.linalg.LinAlgError as exc:
        raise NotAnEllipsoid(str(exc)) from exc
    return _MagOnly(
        ellipsoid_from_quadric(subset_fit.quadric),
        subset_fit.quadric,
        subset_fit.inliers,
        "robust",
    )


def calibrate(
    mag: np.ndarray,
    acc: np.ndarray | None = None,
    field: GeomagneticField | None = None,
    method: str = "auto",
    seed: int = 0,
) -> Calibration:
    """Fit, judge and return a Calibration of (n, 3) magnetometer samples.

    `acc` (n, 3), in g or m/s², enables `accel` (and `auto` choosing it). Without `field` the
    corrected readings are scaled to the mean radius of the raw ellipsoid (device units).
    Raises a CalibrationRefused subclass when a gate refuses the set or the fit.
    """
    if method == "walk":
        raise ValueError(
            "method walk needs the inertial samples (t, acc, gyr) as well: use "
            "common.calibration.walk.calibrate_walk"
        )
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}, choose one of {', '.join(METHODS)}")
    mag = np.asarray(mag, dtype=float)
    acc = None if acc is None else np.asarray(acc, dtype=float)
    check_samples(mag, acc)
    if method == "accel" and acc is None:
        raise ValueError("method accel needs accelerometer samples (columns ax, ay, az)")
    notes: list[str] = []
    try:
        base = _mag_only(mag, method, seed)
    except NotAnEllipsoid:
        if acc is None or method not in ("accel", "auto"):
            raise
        sphere = sphere_fit(mag)
        base = _MagOnly(sphere, _sphere_quadric(sphere), np.ones(len(mag), dtype=bool), "sphere")
    if field is None:
        field = normalised_field(base.ellipsoid.mean_radius)
        notes.append(
            f"field magnitude unknown: corrected readings normalised to the mean radius "
            f"{field.magnitude:.6g} of the raw readings (device units)"
        )
    magnitude = field.magnitude
    hard_iron = base.ellipsoid.centre
    soft_iron = base.ellipsoid.soft_iron(magnitude)
    misalignment = np.eye(3)
    used = base.stage
    details: dict = {"k": base.quadric.k, "algebraic_distance": base.quadric.algebraic_distance}
    partial = coverage((mag - hard_iron) @ soft_iron.T) < PARTIAL_COVERAGE
    use_accel = acc is not None and (method == "accel" or (method == "auto" and partial))
    if method == "ml" or (method == "auto" and not partial) or use_accel:
        refined = refine_maximum_likelihood(mag[base.inliers], magnitude, hard_iron, soft_iron)
        hard_iron, soft_iron = refined.hard_iron, refined.soft_iron
        used = f"{used}+ml"
        details["ml_iterations"] = refined.iterations
    if use_accel:
        starts = [
            (hard_iron, soft_iron),
            (base.ellipsoid.centre, base.ellipsoid.soft_iron(magnitude)),
        ]
        try:
            sphere = sphere_fit(mag)
            starts.append((sphere.centre, sphere.soft_iron(magnitude)))
        except ValueError:
            pass
        inertial = calibrate_with_gravity(mag, acc, magnitude, starts)
        hard_iron, soft_iron = inertial.hard_iron, inertial.correction
        misalignment = inertial.misalignment
        used = "accel"
        details["gravity_dot"] = inertial.dot
        details["gravity_dot_rms"] = inertial.dot_rms
        details["accel_iterations"] = inertial.iterations
    elif partial:
        notes.append(
            "orientations cover only part of the sphere: a magnetometer-only fit is poorly "
            "determined; give accelerometer columns (ax, ay, az) for the partial-rotation method"
            + ("" if method != "auto" else "; auto kept the constrained fit without refinement")
        )
    corrected = (mag - hard_iron) @ soft_iron.T
    symmetric = soft_iron if used != "accel" else inertial.soft_iron
    eigenvalues = np.linalg.eigvalsh(0.5 * (symmetric + symmetric.T))
    axis_ratio = float(eigenvalues[-1] / eigenvalues[0]) if eigenvalues[0] > 0 else float("inf")
    quality = quality_report(
        mag,
        corrected,
        magnitude,
        used,
        axis_ratio,
        acc=acc,
        static=static_mask(acc) if acc is not None else None,
    )
    quality.update(details)
    if acc is not None and field.inclination_deg is not None:
        quality["gravity_angle_expected_deg"] = 90.0 + field.inclination_deg
    quality["inlier_count"] = int(base.inliers.sum())
    check_fit(quality, base.quadric.is_ellipsoid() and eigenvalues[0] > 0)
    return Calibration(
        hard_iron=np.asarray(hard_iron, dtype=float),
        soft_iron=np.asarray(soft_iron, dtype=float),
        field=field,
        method=used,
        quality=quality,
        misalignment=misalignment,
        notes=notes,
    )

"""Calibration from partial rotations with the accelerometer (after Kok & Schön 2016,
Vasconcelos et al. 2011).

At rest the accelerometer gives the vertical in its own frame, ĝᵢ = fᵢ/‖fᵢ‖, and the angle between
the vertical and the Earth field is constant, so with the corrected field in the accelerometer
frame hᵢ = K (mᵢ − b), K = R G (R: rotation magnetometer → accelerometer frame, G symmetric soft
iron): ‖hᵢ‖ = B for every sample and ĝᵢᵀ hᵢ = δ (= −B sin I) for every sample at rest. Both
residual sets are minimised jointly over K (9), b (3), δ (1), each weighted by its own noise
level; R and G follow from the polar decomposition of K. The dot-product rows fix the directions
that a sensor tilted only ±40° leaves undetermined in a magnitude-only fit.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from common.calibration.lm import levenberg_marquardt

STATIC_TOLERANCE = 0.05
MIN_STATIC = 20
BOOTSTRAP_SAMPLES = 3000
COARSE_SAMPLES = 5000


@dataclass(frozen=True)
class InertialCalibration:
    """Hard iron b, K = R G, the rotation R (mag → acc), symmetric G, δ, residual levels."""

    hard_iron: np.ndarray
    correction: np.ndarray
    misalignment: np.ndarray
    soft_iron: np.ndarray
    dot: float
    magnitude_rms: float
    dot_rms: float
    iterations: int


def static_mask(acc: np.ndarray, tolerance: float = STATIC_TOLERANCE) -> np.ndarray:
    """Samples whose specific-force magnitude is within `tolerance` (relative) of the median.

    Works in g or m/s² alike.
    """
    norm = np.linalg.norm(acc, axis=1)
    return np.abs(norm / np.median(norm) - 1.0) < tolerance


def polar(k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K = R G with R a proper rotation and G symmetric (SVD polar decomposition)."""
    u, s, vt = np.linalg.svd(k)
    if np.linalg.det(u @ vt) < 0:
        u[:, -1] = -u[:, -1]
        s = s.copy()
        s[-1] = -s[-1]
    return u @ vt, (vt.T * s) @ vt


def signed_permutations() -> list[np.ndarray]:
    """The 24 proper rotations that permute and flip axes."""
    rotations = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            r = np.zeros((3, 3))
            r[range(3), perm] = signs
            if np.linalg.det(r) > 0:
                rotations.append(r)
    return rotations


def _residuals(
    x: np.ndarray,
    mag: np.ndarray,
    mag_static: np.ndarray,
    up: np.ndarray,
    field: float,
    w_magnitude: float,
    w_dot: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted [‖K e‖ − B over all samples; ĝᵀ K e − δ over static ones] and the Jacobian."""
    k = x[:9].reshape(3, 3)
    b = x[9:12]
    e = mag - b
    y = e @ k.T
    norm = np.sqrt(np.einsum("ij,ij->i", y, y))
    u = y / norm[:, None]
    n = len(mag)
    e_s = mag_static - b
    n_s = len(mag_static)
    jac = np.empty((n + n_s, 13))
    j_mag, j_dot = jac[:n], jac[n:]
    j_mag[:, :9].reshape(n, 3, 3)[:] = u[:, :, None] * e[:, None, :]
    j_mag[:, :9] *= w_magnitude
    np.multiply(u @ k, -w_magnitude, out=j_mag[:, 9:12])
    j_mag[:, 12] = 0.0
    j_dot[:, :9].reshape(n_s, 3, 3)[:] = up[:, :, None] * e_s[:, None, :]
    j_dot[:, :9] *= w_dot
    np.multiply(up @ k, -w_dot, out=j_dot[:, 9:12])
    j_dot[:, 12] = -w_dot
    r = np.empty(n + n_s)
    np.multiply(norm - field, w_magnitude, out=r[:n])
    np.multiply(np.einsum("ij,ij->i", up, e_s @ k.T) - x[12], w_dot, out=r[n:])
    return r, jac


def _levels(x: np.ndarray, mag: np.ndarray, mag_static: np.ndarray, up: np.ndarray, field: float):
    """RMS of the magnitude and of the dot-product residuals (field units) at x."""
    r, _ = _residuals(x, mag, mag_static, up, field, 1.0, 1.0)
    n = len(mag)
    return float(np.sqrt(np.mean(r[:n] ** 2))), float(np.sqrt(np.mean(r[n:] ** 2)))


def _refine(
    x: np.ndarray, mag: np.ndarray, m_s: np.ndarray, up: np.ndarray, field: float, rounds: int
) -> tuple[np.ndarray, int]:
    iterations = 0
    for _ in range(rounds):
        level_mag, level_dot = _levels(x, mag, m_s, up, field)
        w_mag = 1.0 / max(level_mag, 1e-9 * field)
        w_dot = 1.0 / max(level_dot, 1e-9 * field)
        result = levenberg_marquardt(
            lambda p, wm=w_mag, wd=w_dot: _residuals(p, mag, m_s, up, field, wm, wd), x
        )
        x = result.x
        iterations += result.iterations
    return x, iterations


def _noise_free(x: np.ndarray, mag: np.ndarray, up_all: np.ndarray, mask: np.ndarray, field: float):
    """Readings the model at x would give without noise: each corrected direction pushed onto
    ‖h‖ = B (and ĝᵀh = δ at rest), mapped back through K⁻¹."""
    k = x[:9].reshape(3, 3)
    h = (mag - x[9:12]) @ k.T
    u = h / np.linalg.norm(h, axis=1)[:, None]
    g = up_all[mask]
    along = np.clip(x[12] / field, -1.0, 1.0)
    perp = u[mask] - np.einsum("ij,ij->i", u[mask], g)[:, None] * g
    perp /= np.maximum(np.linalg.norm(perp, axis=1), 1e-12)[:, None]
    u[mask] = along * g + np.sqrt(1.0 - along**2) * perp
    return (field * u) @ np.linalg.inv(k).T + x[9:12]


def _raw_noise(x: np.ndarray, mag: np.ndarray, field: float) -> float:
    """Per-axis noise of the raw readings implied by the magnitude residuals (first order)."""
    k = x[:9].reshape(3, 3)
    h = (mag - x[9:12]) @ k.T
    norm = np.linalg.norm(h, axis=1)
    gain = np.linalg.norm((h / norm[:, None]) @ k, axis=1)
    return float(np.sqrt(np.mean(((norm - field) / gain) ** 2)))


def calibrate_with_gravity(
    mag: np.ndarray,
    acc: np.ndarray,
    field: float,
    starts: list[tuple[np.ndarray, np.ndarray]],
    rounds: int = 3,
    bias_rounds: int = 4,
    seed: int = 0,
) -> InertialCalibration:
    """Joint estimate of K, b, δ from mag (n, 3) and acc (n, 3).

    `starts` are initial (hard_iron, symmetric soft iron) pairs from magnitude-only fits; each is
    combined with the signed axis permutation that makes ĝᵀh most constant, refined, and the one
    of least residual kept. Magnitude rows use every sample, dot-product rows the samples at rest
    (see `static_mask`); weights are re-estimated from the residual levels `rounds` times, on at
    most COARSE_SAMPLES samples, then one final refinement uses every sample.

    With partial rotations the least-squares estimate carries a second-order errors-in-variables
    bias (∝ σ², several tenths of a µT at 0.3 µT noise along the vertical); it is removed by a
    parametric bootstrap: `bias_rounds` noise-free reconstructions (of at most BOOTSTRAP_SAMPLES
    samples: the bias does not shrink with n) plus noise of the estimated level are refitted and
    the mean shift subtracted (Efron & Tibshirani 1993, ch. 10).
    ValueError when fewer than MIN_STATIC samples are at rest.
    """
    mag = np.asarray(mag, dtype=float)
    mask = static_mask(acc)
    if mask.sum() < MIN_STATIC:
        raise ValueError(f"only {int(mask.sum())} samples at rest, {MIN_STATIC} needed")
    up_all = acc / np.linalg.norm(acc, axis=1)[:, None]
    m_s = mag[mask]
    up = up_all[mask]
    rotations = signed_permutations()
    rng = np.random.default_rng(seed)
    coarse = np.sort(rng.choice(len(mag), min(len(mag), COARSE_SAMPLES), replace=False))
    c_mag, c_mask = mag[coarse], mask[coarse]
    c_static, c_up = c_mag[c_mask], up_all[coarse][c_mask]
    best: tuple[float, np.ndarray, int] | None = None
    for hard_iron, soft_iron in starts:
        h = (c_static - hard_iron) @ soft_iron.T
        spreads = [np.std(np.einsum("ij,ij->i", c_up, h @ r.T)) for r in rotations]
        r0 = rotations[int(np.argmin(spreads))]
        delta = float(np.mean(np.einsum("ij,ij->i", c_up, h @ r0.T)))
        x = np.concatenate(((r0 @ soft_iron).ravel(), hard_iron, [delta]))
        x, iterations = _refine(x, c_mag, c_static, c_up, field, rounds)
        level_mag, level_dot = _levels(x, c_mag, c_static, c_up, field)
        score = level_mag**2 + level_dot**2
        if best is None or score < best[0]:
            best = (score, x, iterations)
    assert best is not None
    _, x, iterations = best
    if len(coarse) < len(mag):
        x, more = _refine(x, mag, m_s, up, field, 1)
        iterations += more
    if bias_rounds > 0:
        keep = np.sort(rng.choice(len(mag), min(len(mag), BOOTSTRAP_SAMPLES), replace=False))
        sub_mask = mask[keep]
        clean = _noise_free(x, mag[keep], up_all[keep], sub_mask, field)
        sigma = _raw_noise(x, mag, field)
        sub_up = up_all[keep][sub_mask]
        shifts = []
        for _ in range(bias_rounds):
            noisy = clean + rng.normal(0.0, sigma, clean.shape)
            x_b, _ = _refine(x.copy(), noisy, noisy[sub_mask], sub_up, field, 1)
            shifts.append(x_b - x)
        x = x - np.mean(shifts, axis=0)
    level_mag, level_dot = _levels(x, mag, m_s, up, field)
    rotation, g = polar(x[:9].reshape(3, 3))
    return InertialCalibration(
        hard_iron=x[9:12].copy(),
        correction=x[:9].reshape(3, 3).copy(),
        misalignment=rotation,
        soft_iron=g,
        dot=float(x[12]),
        magnitude_rms=level_mag,
        dot_rms=level_dot,
        iterations=iterations,
    )

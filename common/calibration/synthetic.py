"""Synthetic calibration sets with known truth: m = F R_bn h_n + b + noise (µT).

Frames as in the simulator contract: ENU navigation frame, body z up when flat, field
h_n = B [cos I sin D, cos I cos D, −sin I], accelerometer at rest f_b = R_bn [0, 0, g].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.sim import rotation
from common.sim.sensors import earth_field_enu
from common.sim.trajectory import STANDARD_GRAVITY_M_S2


@dataclass(frozen=True)
class SyntheticSet:
    """Readings (n, 3) with the truth that produced them."""

    mag: np.ndarray
    acc: np.ndarray
    hard_iron: np.ndarray
    soft_iron: np.ndarray
    field_ut: float
    inclination_deg: float
    rotations_bn: np.ndarray
    noise_ut: float


def random_distortion(
    rng: np.random.Generator, hard_iron_max_ut: float = 40.0, soft_iron_max: float = 0.2
) -> tuple[np.ndarray, np.ndarray]:
    """Hard iron uniform in ±hard_iron_max_ut per axis; F = I + E, E uniform in ±soft_iron_max."""
    hard_iron = rng.uniform(-hard_iron_max_ut, hard_iron_max_ut, 3)
    soft_iron = np.eye(3) + rng.uniform(-soft_iron_max, soft_iron_max, (3, 3))
    return hard_iron, soft_iron


def _axis_angle(axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) of unit axes (n, 3) by angles (n,)."""
    return rotation.to_matrix(rotation.from_axis_angle(axes, angles))


def full_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """n attitudes R_bn uniformly distributed over SO(3) (normalised Gaussian quaternions)."""
    return rotation.to_matrix(rotation.normalize(rng.normal(size=(n, 4))))


def tilted_rotations(rng: np.random.Generator, n: int, max_tilt_deg: float = 40.0) -> np.ndarray:
    """n attitudes R_bn with any heading and a tilt from level of at most max_tilt_deg."""
    heading = rng.uniform(0, 2 * np.pi, n)
    yaw = _axis_angle(np.tile([0.0, 0.0, 1.0], (n, 1)), heading)
    tilt = np.radians(max_tilt_deg) * np.sqrt(rng.uniform(0, 1, n))
    azimuth = rng.uniform(0, 2 * np.pi, n)
    axes = np.column_stack((np.cos(azimuth), np.sin(azimuth), np.zeros(n)))
    r_nb = yaw @ _axis_angle(axes, tilt)
    return np.transpose(r_nb, (0, 2, 1))


def planar_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """n attitudes R_bn that differ only by a rotation about the vertical (heading only)."""
    heading = rng.uniform(0, 2 * np.pi, n)
    return np.transpose(_axis_angle(np.tile([0.0, 0.0, 1.0], (n, 1)), heading), (0, 2, 1))


def synthetic_set(
    rotations_bn: np.ndarray,
    rng: np.random.Generator,
    hard_iron: np.ndarray,
    soft_iron: np.ndarray,
    field_ut: float = 50.0,
    inclination_deg: float = 64.0,
    declination_deg: float = 3.0,
    noise_ut: float = 0.3,
    acc_noise_m_s2: float = 0.02,
    misalignment: np.ndarray | None = None,
) -> SyntheticSet:
    """Readings m = F R_bn h_n + b + noise and f = R_acc,b R_bn [0, 0, g] + noise at rest.

    `misalignment` (3×3 rotation) maps the magnetometer frame to the accelerometer frame.
    """
    h_n = earth_field_enu(field_ut, inclination_deg, declination_deg)
    h_b = rotations_bn @ h_n
    n = len(rotations_bn)
    mag = h_b @ soft_iron.T + hard_iron + rng.normal(0, noise_ut, (n, 3))
    up_b = rotations_bn @ np.array([0.0, 0.0, STANDARD_GRAVITY_M_S2])
    if misalignment is not None:
        up_b = up_b @ misalignment.T
    acc = up_b + rng.normal(0, acc_noise_m_s2, (n, 3))
    return SyntheticSet(
        mag, acc, hard_iron, soft_iron, field_ut, inclination_deg, rotations_bn, noise_ut
    )

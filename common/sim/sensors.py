"""Sensor models: an MTi-like IMU and a distorted magnetometer along a ground-truth trajectory.

IMU (per axis, sample k over [t_k, t_k + dt], see `common.sim.trajectory`):
    gyr_k = ω_k + b_g(t_k) + n_g,   acc_k = f_k + b_a(t_k) + n_a
with white noise of density N (unit/√Hz) giving σ = N √rate_hz per sample (the mean of white
noise over dt), a constant bias (fixed plus drawn turn-on part) and a bias random walk of
density K (unit/s/√Hz): b(t_{k+1}) = b(t_k) + K √dt ξ.

Magnetometer (µT, at t_k): m_b = F R(q)ᵀ (h_n + Σ d_n(p)) + hard_iron + n, the model
H_m = F H_e + H_p of the paper, with the Earth field
h_n = B [cos I sin D, cos I cos D, -sin I] (inclination I positive down, declination D east of
north) and local disturbances d_n near given ENU places.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from common.sim import rotation
from common.sim.trajectory import Trajectory

_DEG = math.pi / 180.0
_MICRO_G_M_S2 = 9.80665e-6


def _vector(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} must be finite, got {value!r}")
    return array


def _scalar(name: str, value: float, low: float = 0.0) -> float:
    number = float(value)
    if not math.isfinite(number) or number < low:
        raise ValueError(f"{name} must be finite and >= {low}, got {value!r}")
    return number


@dataclass(frozen=True)
class ImuModel:
    """Accelerometer and gyroscope errors, per axis. Densities per √Hz, biases in SI units.

    gyro_noise_density_rad_s_rthz, acc_noise_density_m_s2_rthz: white noise densities.
    gyro_bias_rad_s, acc_bias_m_s2: fixed constant biases (3-vectors).
    gyro_turn_on_bias_rad_s, acc_turn_on_bias_m_s2: standard deviation of an extra constant bias
    drawn per run. gyro_bias_walk_rad_s2_rthz, acc_bias_walk_m_s3_rthz: bias random-walk densities.
    """

    gyro_noise_density_rad_s_rthz: float = 0.0
    acc_noise_density_m_s2_rthz: float = 0.0
    gyro_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    acc_bias_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_turn_on_bias_rad_s: float = 0.0
    acc_turn_on_bias_m_s2: float = 0.0
    gyro_bias_walk_rad_s2_rthz: float = 0.0
    acc_bias_walk_m_s3_rthz: float = 0.0

    def __post_init__(self) -> None:
        for name in (
            "gyro_noise_density_rad_s_rthz",
            "acc_noise_density_m_s2_rthz",
            "gyro_turn_on_bias_rad_s",
            "acc_turn_on_bias_m_s2",
            "gyro_bias_walk_rad_s2_rthz",
            "acc_bias_walk_m_s3_rthz",
        ):
            _scalar(name, getattr(self, name))
        _vector("gyro_bias_rad_s", self.gyro_bias_rad_s, (3,))
        _vector("acc_bias_m_s2", self.acc_bias_m_s2, (3,))

    @classmethod
    def mti_g710(cls) -> ImuModel:
        """MTi-G-710 datasheet figures: gyro noise 0.01 °/s/√Hz, in-run bias stability 10 °/h;
        accelerometer noise 60 µg/√Hz, in-run bias stability 15 µg. The in-run stability sets
        the random walk so that the bias wanders by that much in 100 s; the turn-on biases
        (0.1 °/s, 2 mg) are assumed, typical of a factory-calibrated MEMS unit."""
        walk_window_s = 100.0
        return cls(
            gyro_noise_density_rad_s_rthz=0.01 * _DEG,
            acc_noise_density_m_s2_rthz=60.0 * _MICRO_G_M_S2,
            gyro_turn_on_bias_rad_s=0.1 * _DEG,
            acc_turn_on_bias_m_s2=2000.0 * _MICRO_G_M_S2,
            gyro_bias_walk_rad_s2_rthz=10.0 * _DEG / 3600.0 / math.sqrt(walk_window_s),
            acc_bias_walk_m_s3_rthz=15.0 * _MICRO_G_M_S2 / math.sqrt(walk_window_s),
        )


@dataclass(frozen=True)
class Disturbance:
    """A local magnetic disturbance at position_enu (m): at the place itself the extra field is
    strength_ut (µT) along direction_enu; around it the pattern of a dipole, regularised at the
    centre, weighted by the window (1 - (d / radius_m)²)³, so it is exactly zero from radius_m on
    and smooth everywhere."""

    position_enu: tuple[float, float, float]
    strength_ut: float
    radius_m: float
    direction_enu: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        _vector("position_enu", self.position_enu, (3,))
        _scalar("strength_ut", self.strength_ut)
        if _scalar("radius_m", self.radius_m) <= 0.0:
            raise ValueError(f"radius_m must be > 0, got {self.radius_m!r}")
        direction = _vector("direction_enu", self.direction_enu, (3,))
        if np.linalg.norm(direction) == 0.0:
            raise ValueError("direction_enu must be non-zero")

    def field_enu(self, position_enu: np.ndarray) -> np.ndarray:
        """Extra field (µT, ENU) at positions (N, 3)."""
        offset = np.asarray(position_enu, dtype=float) - np.asarray(self.position_enu)
        direction = np.asarray(self.direction_enu, dtype=float)
        direction = direction / np.linalg.norm(direction)
        distance2 = np.einsum("ij,ij->i", offset, offset)
        core2 = (0.1 * self.radius_m) ** 2
        along = offset @ direction
        pattern = direction - 3.0 * (along / (distance2 + core2))[:, None] * offset
        window = np.clip(1.0 - distance2 / self.radius_m**2, 0.0, 1.0) ** 3
        return self.strength_ut * window[:, None] * pattern


def earth_field_enu(field_ut: float, inclination_deg: float, declination_deg: float) -> np.ndarray:
    """h_n = B [cos I sin D, cos I cos D, -sin I] (µT, ENU)."""
    inclination = math.radians(inclination_deg)
    declination = math.radians(declination_deg)
    return field_ut * np.array(
        [
            math.cos(inclination) * math.sin(declination),
            math.cos(inclination) * math.cos(declination),
            -math.sin(inclination),
        ]
    )


@dataclass(frozen=True)
class MagnetometerModel:
    """m_b = F R(q)ᵀ (h_n + disturbances) + hard_iron + noise, in µT.

    hard_iron (3,) µT; soft_iron F (3, 3); field_ut B, inclination_deg I (positive down),
    declination_deg D (east of north) of the Earth field; noise_ut white noise σ per sample and
    axis; disturbances near given places."""

    hard_iron: Sequence[float] = (0.0, 0.0, 0.0)
    soft_iron: Sequence[Sequence[float]] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    field_ut: float = 50.0
    inclination_deg: float = 60.0
    declination_deg: float = 0.0
    noise_ut: float = 0.0
    disturbances: Sequence[Disturbance] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        _vector("hard_iron", self.hard_iron, (3,))
        soft_iron = _vector("soft_iron", self.soft_iron, (3, 3))
        if abs(np.linalg.det(soft_iron)) < 1e-9:
            raise ValueError("soft_iron must be invertible")
        _scalar("field_ut", self.field_ut)
        inclination = float(self.inclination_deg)
        if not math.isfinite(inclination) or abs(inclination) > 90.0:
            raise ValueError(f"inclination_deg must be in [-90, 90], got {self.inclination_deg!r}")
        if not math.isfinite(float(self.declination_deg)):
            raise ValueError(f"declination_deg must be finite, got {self.declination_deg!r}")
        _scalar("noise_ut", self.noise_ut)
        for disturbance in self.disturbances:
            if not isinstance(disturbance, Disturbance):
                raise ValueError(f"disturbances must be Disturbance objects, got {disturbance!r}")

    @property
    def earth_field_enu(self) -> np.ndarray:
        """The Earth field h_n (µT, ENU)."""
        return earth_field_enu(self.field_ut, self.inclination_deg, self.declination_deg)

    def field_enu(self, position_enu: np.ndarray) -> np.ndarray:
        """Total undistorted field (µT, ENU) at positions (N, 3): Earth plus disturbances."""
        position = np.asarray(position_enu, dtype=float)
        total = np.broadcast_to(self.earth_field_enu, position.shape).copy()
        for disturbance in self.disturbances:
            total += disturbance.field_enu(position)
        return total

    def distort(self, field_body_ut: np.ndarray) -> np.ndarray:
        """F m + hard_iron for body-frame fields (N, 3), without noise."""
        soft_iron = np.asarray(self.soft_iron, dtype=float)
        return field_body_ut @ soft_iron.T + np.asarray(self.hard_iron, dtype=float)


@dataclass(frozen=True)
class SensorData:
    """Simulated sensor output at the trajectory's samples.

    t (N,) s; acc (N, 3) m/s², gyr (N, 3) rad/s, body frame, interval convention; mag (N, 3) µT
    or None; truth the trajectory; mag_true (N, 3) µT the undistorted field in the body frame
    (Earth plus disturbances: what a perfect calibration returns, without noise) or None;
    mag_earth (N, 3) µT the Earth field alone in the body frame or None; gyr_bias, acc_bias
    (N, 3) the true biases; rate_hz."""

    t: np.ndarray
    acc: np.ndarray
    gyr: np.ndarray
    mag: np.ndarray | None
    truth: Trajectory
    mag_true: np.ndarray | None
    mag_earth: np.ndarray | None
    gyr_bias: np.ndarray
    acc_bias: np.ndarray
    rate_hz: float


def _bias(
    rng: np.random.Generator,
    count: int,
    rate_hz: float,
    fixed: Sequence[float],
    turn_on: float,
    walk_density: float,
) -> np.ndarray:
    start = np.asarray(fixed, dtype=float) + turn_on * rng.standard_normal(3)
    steps = walk_density / math.sqrt(rate_hz) * rng.standard_normal((count, 3))
    steps[0] = 0.0
    return start + np.cumsum(steps, axis=0)


def simulate(
    trajectory: Trajectory,
    imu: ImuModel | None = None,
    mag: MagnetometerModel | None = None,
    seed: int = 0,
) -> SensorData:
    """Sensor output along a trajectory. imu None: the exact inertial signals; mag None: no
    magnetometer. Deterministic for a given seed; the IMU and magnetometer draw from independent
    streams, so adding one does not change the other."""
    imu = imu or ImuModel()
    count = len(trajectory)
    rate = trajectory.rate_hz
    imu_stream, mag_stream = (
        np.random.default_rng(child) for child in np.random.SeedSequence(seed).spawn(2)
    )
    root_rate = math.sqrt(rate)
    gyr_bias = _bias(
        imu_stream,
        count,
        rate,
        imu.gyro_bias_rad_s,
        imu.gyro_turn_on_bias_rad_s,
        imu.gyro_bias_walk_rad_s2_rthz,
    )
    acc_bias = _bias(
        imu_stream,
        count,
        rate,
        imu.acc_bias_m_s2,
        imu.acc_turn_on_bias_m_s2,
        imu.acc_bias_walk_m_s3_rthz,
    )
    gyr_noise = imu.gyro_noise_density_rad_s_rthz * root_rate
    acc_noise = imu.acc_noise_density_m_s2_rthz * root_rate
    gyr = trajectory.angular_rate + gyr_bias + gyr_noise * imu_stream.standard_normal((count, 3))
    acc = trajectory.specific_force + acc_bias + acc_noise * imu_stream.standard_normal((count, 3))

    mag_out = mag_true = mag_earth = None
    if mag is not None:
        mag_true = rotation.rotate_inverse(
            trajectory.quaternion, mag.field_enu(trajectory.position)
        )
        mag_earth = rotation.rotate_inverse(
            trajectory.quaternion, np.broadcast_to(mag.earth_field_enu, (count, 3))
        )
        mag_out = mag.distort(mag_true) + mag.noise_ut * mag_stream.standard_normal((count, 3))
    return SensorData(
        t=trajectory.t.copy(),
        acc=acc,
        gyr=gyr,
        mag=mag_out,
        truth=trajectory,
        mag_true=mag_true,
        mag_earth=mag_earth,
        gyr_bias=gyr_bias,
        acc_bias=acc_bias,
        rate_hz=rate,
    )


def random_distortion(
    rng: np.random.Generator,
    hard_iron_max_ut: float = 40.0,
    soft_iron_max: float = 0.2,
    symmetric: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """(hard_iron (3,) µT, soft_iron (3, 3)) for calibration tests: hard iron uniform in the ball
    of radius hard_iron_max_ut; soft iron I + E with entries of E uniform in ±soft_iron_max
    (E symmetric unless symmetric=False), redrawn until positive definite (symmetric part for a
    general E; always so for soft_iron_max < 1/3 by Gershgorin's theorem)."""
    radius = _scalar("hard_iron_max_ut", hard_iron_max_ut)
    spread = _scalar("soft_iron_max", soft_iron_max)
    if spread >= 1.0:
        raise ValueError(f"soft_iron_max must be < 1, got {soft_iron_max!r}")
    direction = rng.standard_normal(3)
    direction /= np.linalg.norm(direction)
    hard_iron = radius * rng.uniform() ** (1.0 / 3.0) * direction
    while True:
        perturbation = rng.uniform(-spread, spread, size=(3, 3))
        if symmetric:
            perturbation = np.triu(perturbation) + np.triu(perturbation, 1).T
        soft_iron = np.eye(3) + perturbation
        if np.linalg.eigvalsh(0.5 * (soft_iron + soft_iron.T)).min() > 0.0:
            return hard_iron, soft_iron

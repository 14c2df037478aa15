"""Ground-truth trajectories and the exact strapdown integration that their inertial signals obey.

Interval convention (the same as the MTi's DeltaQ/DeltaV outputs): sample k holds the pose at
t_k = k / rate_hz and the inertial signals over the interval [t_k, t_k + dt], dt = 1 / rate_hz:

- ``angular_rate[k] = Log(q_k* ⊗ q_{k+1}) / dt`` — the constant body rate that turns q_k into
  q_{k+1} (rad/s, body frame);
- ``specific_force[k] = R(q_k)ᵀ ((v_{k+1} - v_k) / dt - g_n)`` — the velocity increment over the
  interval, resolved in the body frame at t_k, divided by dt (m/s², body frame).

so that the integration (`strapdown`)

    q_{k+1} = q_k ⊗ Exp(ω_k dt)
    v_{k+1} = v_k + (R(q_k) f_k + g_n) dt
    p_{k+1} = p_k + (v_k + v_{k+1}) dt / 2

returns attitude and velocity to rounding error (< 1e-14 rad, < 1e-11 m/s), and position to the
trapezoid error of the smooth velocity: within a swing at most about dt²/12 times the change of
acceleration (0.3 mm at 100 Hz, 15 µm at 400 Hz), at each stance about 10 µm per step at 100 Hz
(0.1 mm at the end of the 12 m walk; 8 nm at 400 Hz).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.sim import rotation

STANDARD_GRAVITY_M_S2 = 9.80665


def gravity_enu(gravity_m_s2: float = STANDARD_GRAVITY_M_S2) -> np.ndarray:
    """Gravity vector g_n in ENU (m/s²): [0, 0, -g]."""
    return np.array([0.0, 0.0, -gravity_m_s2])


@dataclass(frozen=True)
class Trajectory:
    """Sampled ground truth of a sensor's motion, N samples at rate_hz from t = 0.

    t (N,) s; position (N, 3) m ENU; velocity (N, 3) m/s ENU; quaternion (N, 4) wxyz body→ENU;
    angular_rate (N, 3) rad/s body and specific_force (N, 3) m/s² body, over [t_k, t_k + dt]
    (see the module docstring); stance (N,) bool, true when the sensor is still over the whole
    interval [t_k, t_k + dt]; name of the scenario; gravity_m_s2 used for the specific force.
    """

    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    quaternion: np.ndarray
    angular_rate: np.ndarray
    specific_force: np.ndarray
    stance: np.ndarray
    rate_hz: float
    name: str = ""
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2

    def __len__(self) -> int:
        return len(self.t)

    @property
    def duration_s(self) -> float:
        """Time span covered by the inertial signals: N / rate_hz."""
        return len(self.t) / self.rate_hz

    @property
    def heading_rad(self) -> np.ndarray:
        """ENU yaw of the body x axis (rad), from east counter-clockwise."""
        return rotation.heading(self.quaternion)

    def stance_intervals(self) -> list[tuple[int, int]]:
        """Runs of stance samples as (first, last + 1) index pairs."""
        edges = np.diff(np.concatenate([[0], self.stance.astype(np.int8), [0]]))
        starts = np.flatnonzero(edges == 1)
        ends = np.flatnonzero(edges == -1)
        return list(zip(starts.tolist(), ends.tolist(), strict=True))


def validate_rate(rate_hz: float) -> float:
    """The sample rate as float; ValueError unless finite and within (0, 4000] Hz."""
    rate = float(rate_hz)
    if not math.isfinite(rate) or rate <= 0.0 or rate > 4000.0:
        raise ValueError(f"rate_hz must be finite and in (0, 4000], got {rate_hz!r}")
    return rate


def from_poses(
    rate_hz: float,
    position: np.ndarray,
    velocity: np.ndarray,
    quaternion: np.ndarray,
    stance: np.ndarray,
    name: str = "",
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
) -> Trajectory:
    """Trajectory from N+1 poses at t_k = k / rate_hz, k = 0..N (the last closes interval N-1).

    position, velocity (N+1, 3) with velocity the exact time derivative of position; quaternion
    (N+1, 4); stance (N+1,) true where the sensor is still at t_k. The returned trajectory has N
    samples; its stance[k] is true only when the sensor is still at both t_k and t_{k+1}.
    """
    position = np.asarray(position, dtype=float)
    velocity = np.asarray(velocity, dtype=float)
    quaternion = rotation.make_continuous(rotation.normalize(quaternion))
    stance = np.asarray(stance, dtype=bool)
    count = len(position) - 1
    if count < 1:
        raise ValueError("a trajectory needs at least two poses")
    for label, array, width in (("position", position, 3), ("velocity", velocity, 3)):
        if array.shape != (count + 1, width):
            raise ValueError(f"{label} must have shape ({count + 1}, {width}), got {array.shape}")
    if quaternion.shape != (count + 1, 4) or stance.shape != (count + 1,):
        raise ValueError("quaternion must be (N+1, 4) and stance (N+1,)")
    if not (np.isfinite(position).all() and np.isfinite(velocity).all()):
        raise ValueError("position and velocity must be finite")
    dt = 1.0 / rate_hz
    increment = rotation.multiply(rotation.conjugate(quaternion[:-1]), quaternion[1:])
    angular_rate = rotation.log(increment) / dt
    acceleration = (velocity[1:] - velocity[:-1]) / dt
    specific_force = rotation.rotate_inverse(
        quaternion[:-1], acceleration - gravity_enu(gravity_m_s2)
    )
    return Trajectory(
        t=np.arange(count) / rate_hz,
        position=position[:-1],
        velocity=velocity[:-1],
        quaternion=quaternion[:-1],
        angular_rate=angular_rate,
        specific_force=specific_force,
        stance=stance[:-1] & stance[1:],
        rate_hz=rate_hz,
        name=name,
        gravity_m_s2=gravity_m_s2,
    )


def concatenate(*parts: Trajectory) -> Trajectory:
    """One trajectory of several that join: each part starts at rest where the previous one
    ends. Same rate and gravity throughout (ValueError otherwise); the name is the parts' names
    joined with "+"."""
    if not parts:
        raise ValueError("concatenate needs at least one trajectory")
    first = parts[0]
    for part in parts[1:]:
        if part.rate_hz != first.rate_hz or part.gravity_m_s2 != first.gravity_m_s2:
            raise ValueError(
                f"cannot join {part.name!r} ({part.rate_hz} Hz, g = {part.gravity_m_s2}) to "
                f"{first.name!r} ({first.rate_hz} Hz, g = {first.gravity_m_s2})"
            )

    def joined(name: str) -> np.ndarray:
        return np.concatenate([getattr(part, name) for part in parts])

    count = sum(len(part) for part in parts)
    return Trajectory(
        t=np.arange(count) / first.rate_hz,
        position=joined("position"),
        velocity=joined("velocity"),
        quaternion=rotation.make_continuous(joined("quaternion")),
        angular_rate=joined("angular_rate"),
        specific_force=joined("specific_force"),
        stance=joined("stance"),
        rate_hz=first.rate_hz,
        name="+".join(part.name for part in parts),
        gravity_m_s2=first.gravity_m_s2,
    )


def strapdown(
    angular_rate: np.ndarray,
    specific_force: np.ndarray,
    rate_hz: float,
    quaternion0: np.ndarray,
    velocity0: np.ndarray | None = None,
    position0: np.ndarray | None = None,
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact strapdown integration of interval-convention signals (see the module docstring).

    angular_rate (N, 3) rad/s and specific_force (N, 3) m/s², body frame. Returns position
    (N+1, 3), velocity (N+1, 3) and quaternion (N+1, 4) at t_0..t_N; element k matches sample k
    of the trajectory the signals came from.
    """
    rate = validate_rate(rate_hz)
    dt = 1.0 / rate
    omega = np.asarray(angular_rate, dtype=float)
    force = np.asarray(specific_force, dtype=float)
    if omega.ndim != 2 or omega.shape[1] != 3 or force.shape != omega.shape:
        raise ValueError("angular_rate and specific_force must both have shape (N, 3)")
    velocity0 = np.zeros(3) if velocity0 is None else np.asarray(velocity0, dtype=float)
    position0 = np.zeros(3) if position0 is None else np.asarray(position0, dtype=float)
    quaternion = rotation.cumulative_product(
        rotation.normalize(quaternion0), rotation.exp(omega * dt)
    )
    acceleration = rotation.rotate(quaternion[:-1], force) + gravity_enu(gravity_m_s2)
    velocity = velocity0 + np.concatenate([np.zeros((1, 3)), np.cumsum(acceleration * dt, 0)])
    steps = 0.5 * (velocity[:-1] + velocity[1:]) * dt
    position = position0 + np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
    return position, velocity, quaternion

"""Quaternion algebra and strapdown mechanisation in a local ENU frame (z up).

Attitude q = [w, x, y, z] (Hamilton, scalar first) rotates body vectors into ENU: v_n = R(q) v_b.
Yaw is the ENU azimuth of the body x axis, counter-clockwise from east. Reference: Solà,
*Quaternion kinematics for the error-state Kalman filter* (2017), §4 and §5.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

STANDARD_GRAVITY_M_S2 = 9.80665


def normal_gravity_m_s2(latitude_deg: float, height_m: float = 0.0) -> float:
    """WGS84 normal gravity (Somigliana) at a latitude and ellipsoidal height, in m/s²."""
    s2 = math.sin(math.radians(latitude_deg)) ** 2
    g0 = 9.7803253359 * (1.0 + 0.00193185265241 * s2) / math.sqrt(1.0 - 0.00669437999013 * s2)
    return g0 - 3.086e-6 * height_m


@njit(cache=True, error_model="numpy")
def quat_multiply(p: np.ndarray, q: np.ndarray, out: np.ndarray) -> None:
    """out = p ⊗ q (Hamilton product)."""
    pw, px, py, pz = p[0], p[1], p[2], p[3]
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    out[0] = pw * qw - px * qx - py * qy - pz * qz
    out[1] = pw * qx + px * qw + py * qz - pz * qy
    out[2] = pw * qy - px * qz + py * qw + pz * qx
    out[3] = pw * qz + px * qy - py * qx + pz * qw


@njit(cache=True, error_model="numpy")
def quat_to_matrix(q: np.ndarray, R: np.ndarray) -> None:
    """R (3×3) of the unit quaternion q, body→ENU."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    R[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[0, 1] = 2.0 * (x * y - w * z)
    R[0, 2] = 2.0 * (x * z + w * y)
    R[1, 0] = 2.0 * (x * y + w * z)
    R[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[1, 2] = 2.0 * (y * z - w * x)
    R[2, 0] = 2.0 * (x * z - w * y)
    R[2, 1] = 2.0 * (y * z + w * x)
    R[2, 2] = 1.0 - 2.0 * (x * x + y * y)


@njit(cache=True, error_model="numpy")
def quat_normalize(q: np.ndarray) -> None:
    """Normalise q in place, with a non-negative scalar part."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[0] < 0.0:
        n = -n
    for i in range(4):
        q[i] /= n


@njit(cache=True, error_model="numpy")
def rotation_vector_to_quat(rx: float, ry: float, rz: float, out: np.ndarray) -> None:
    """Quaternion exp(θ/2) of the rotation vector θ = [rx, ry, rz] (rad)."""
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-12:
        out[0] = 1.0
        out[1] = 0.5 * rx
        out[2] = 0.5 * ry
        out[3] = 0.5 * rz
        return
    s = math.sin(0.5 * angle) / angle
    out[0] = math.cos(0.5 * angle)
    out[1] = rx * s
    out[2] = ry * s
    out[3] = rz * s


@njit(cache=True, error_model="numpy")
def euler_zyx_to_quat(roll: float, pitch: float, yaw: float, out: np.ndarray) -> None:
    """Quaternion of R = Rz(yaw) Ry(pitch) Rx(roll) (rad)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    out[0] = cr * cp * cy + sr * sp * sy
    out[1] = sr * cp * cy - cr * sp * sy
    out[2] = cr * sp * cy + sr * cp * sy
    out[3] = cr * cp * sy - sr * sp * cy
    quat_normalize(out)


@njit(cache=True, error_model="numpy")
def yaw_of_quat(q: np.ndarray) -> float:
    """ENU yaw (rad) of the body x axis: atan2(R[1,0], R[0,0])."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return math.atan2(2.0 * (x * y + w * z), 1.0 - 2.0 * (y * y + z * z))


@njit(cache=True, error_model="numpy")
def strapdown_step(
    position: np.ndarray,
    velocity: np.ndarray,
    q: np.ndarray,
    specific_force_b: np.ndarray,
    angular_rate_b: np.ndarray,
    dt: float,
    gravity_m_s2: float,
    R_mid: np.ndarray,
    a_n: np.ndarray,
    scratch: np.ndarray,
) -> None:
    """One mechanisation step over dt (s), in place; scratch holds 8 values.

    Attitude: q ← q ⊗ exp(ω dt / 2); acceleration a_n = R(q_mid) f_b + g_n with q_mid the attitude
    half way through the step; v ← v + a_n dt; p ← p + v dt + a_n dt²/2. R_mid and a_n are left
    holding the values used (the error-state transition needs them).
    """
    half = scratch[4:8]
    rotation_vector_to_quat(
        0.5 * angular_rate_b[0] * dt,
        0.5 * angular_rate_b[1] * dt,
        0.5 * angular_rate_b[2] * dt,
        scratch,
    )
    quat_multiply(q, scratch, half)
    quat_normalize(half)
    quat_to_matrix(half, R_mid)
    quat_multiply(half, scratch, q)
    quat_normalize(q)
    for i in range(3):
        a_n[i] = (
            R_mid[i, 0] * specific_force_b[0]
            + R_mid[i, 1] * specific_force_b[1]
            + R_mid[i, 2] * specific_force_b[2]
        )
    a_n[2] -= gravity_m_s2
    for i in range(3):
        position[i] += velocity[i] * dt + 0.5 * a_n[i] * dt * dt
        velocity[i] += a_n[i] * dt

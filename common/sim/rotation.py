"""Unit quaternions [w, x, y, z] (Hamilton, scalar first) over arrays of shape (..., 4).

A quaternion q rotates body vectors into the navigation frame (ENU): v_n = R(q) v_b.
Rotation vectors are axis times angle (rad). Reference: Solà, *Quaternion kinematics for the
error-state Kalman filter* (2017), eqs. 12 (product), 101 (exponential), 105 (logarithm).
"""

from __future__ import annotations

import numpy as np

_SMALL_ANGLE_RAD = 1e-8


def multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p ⊗ q, broadcasting over leading axes."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate [w, -x, -y, -z] (the inverse of a unit quaternion)."""
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion of the same direction."""
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def exp(rotation_vector: np.ndarray) -> np.ndarray:
    """Quaternion of the rotation by |r| rad about r/|r| (Solà eq. 101)."""
    r = np.asarray(rotation_vector, dtype=float)
    angle = np.linalg.norm(r, axis=-1, keepdims=True)
    half = 0.5 * angle
    small = angle < _SMALL_ANGLE_RAD
    safe = np.where(small, 1.0, angle)
    scale = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / safe)
    return np.concatenate([np.cos(half), scale * r], axis=-1)


def log(q: np.ndarray) -> np.ndarray:
    """Rotation vector of a unit quaternion, angle in [0, π] (q and -q give the same result)."""
    q = np.asarray(q, dtype=float)
    q = np.where(q[..., :1] < 0.0, -q, q)
    w = q[..., :1]
    v = q[..., 1:]
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    small = n < _SMALL_ANGLE_RAD
    safe = np.where(small, 1.0, n)
    scale = np.where(small, 2.0 / w * (1.0 - n**2 / (3.0 * w**2)), 2.0 * np.arctan2(n, w) / safe)
    return scale * v


def from_axis_angle(axis: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    """Quaternion of the rotation by angle_rad about the unit vector axis."""
    axis = np.asarray(axis, dtype=float)
    angle = np.asarray(angle_rad, dtype=float)[..., None]
    return np.concatenate([np.cos(0.5 * angle), np.sin(0.5 * angle) * axis], axis=-1)


def from_yaw_pitch_roll(
    yaw_rad: np.ndarray, pitch_rad: np.ndarray, roll_rad: np.ndarray
) -> np.ndarray:
    """q = Rz(yaw) ⊗ Ry(-pitch) ⊗ Rx(roll): ENU yaw from east counter-clockwise, pitch positive
    with the body x axis above the horizon, roll about body x (right-handed)."""
    yaw = np.asarray(yaw_rad, dtype=float)
    pitch = np.asarray(pitch_rad, dtype=float)
    roll = np.asarray(roll_rad, dtype=float)
    qz = from_axis_angle(np.array([0.0, 0.0, 1.0]), yaw)
    qy = from_axis_angle(np.array([0.0, 1.0, 0.0]), -pitch)
    qx = from_axis_angle(np.array([1.0, 0.0, 0.0]), roll)
    return multiply(multiply(qz, qy), qx)


def to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix R(q), shape (..., 3, 3), with v_n = R v_b."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def rotate(q: np.ndarray, v_body: np.ndarray) -> np.ndarray:
    """Body vectors into the navigation frame: R(q) v."""
    return np.einsum("...ij,...j->...i", to_matrix(q), v_body)


def rotate_inverse(q: np.ndarray, v_nav: np.ndarray) -> np.ndarray:
    """Navigation-frame vectors into the body frame: R(q)ᵀ v."""
    return np.einsum("...ji,...j->...i", to_matrix(q), v_nav)


def heading(q: np.ndarray) -> np.ndarray:
    """ENU yaw (rad, (-π, π]): direction of the body x axis projected on the horizontal plane,
    from east, counter-clockwise."""
    r = to_matrix(q)
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


def angle_between(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Angle (rad) of the rotation taking attitude p to attitude q."""
    return np.linalg.norm(log(multiply(conjugate(p), q)), axis=-1)


def make_continuous(q: np.ndarray) -> np.ndarray:
    """Flip signs along axis 0 so that consecutive quaternions have a non-negative dot product."""
    q = np.array(q, dtype=float)
    dots = np.einsum("ij,ij->i", q[1:], q[:-1])
    flips = np.concatenate([[False], dots < 0.0])
    sign = np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)
    return q * sign[:, None]


def cumulative_product(q0: np.ndarray, increments: np.ndarray) -> np.ndarray:
    """[q0, q0⊗d0, q0⊗d0⊗d1, ...] for increments d of shape (N, 4); shape (N+1, 4).

    Computed as a parallel prefix scan (log2 N vectorised passes)."""
    scan = np.array(increments, dtype=float)
    offset = 1
    while offset < len(scan):
        scan[offset:] = multiply(scan[:-offset], scan[offset:])
        offset *= 2
    result = multiply(np.asarray(q0, dtype=float), scan)
    return np.concatenate([np.asarray(q0, dtype=float)[None, :], result], axis=0)

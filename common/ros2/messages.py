"""magstep's samples as ROS 2 standard messages, CDR-encoded (ROS 2 Humble definitions).

- a pose → ``geometry_msgs/msg/PoseStamped`` (ENU, the frame ``map``), the track of poses →
  ``nav_msgs/msg/Path``;
- an imu sample → ``sensor_msgs/msg/Imu`` (orientation unknown: its covariance[0] is −1, as
  the message definition says);
- a corrected magnetometer sample → ``sensor_msgs/msg/MagneticField`` in tesla.

Quaternions are magstep's [w x y z] turned into ROS's (x, y, z, w). A time that a stamp cannot
hold (``stamp``) raises ValueError before anything is written.
"""

from __future__ import annotations

import math
import re

import numpy as np

from common.ros2.cdr import CdrWriter

UNKNOWN_COVARIANCE = np.zeros(9)
ORIENTATION_UNKNOWN = np.array([-1.0, 0, 0, 0, 0, 0, 0, 0, 0])
MICROTESLA = 1e-6

TYPES = {
    "pose": "geometry_msgs/msg/PoseStamped",
    "path": "nav_msgs/msg/Path",
    "imu": "sensor_msgs/msg/Imu",
    "mag": "sensor_msgs/msg/MagneticField",
}


def ros_name(text: str, prefix: str = "dev_") -> str:
    """A ROS 2 name token for ``text``: letters, digits and underscores, not starting with a
    digit or an underscore (``077005A1`` → ``dev_077005A1``, ``foot-1.l`` → ``foot_1_l``)."""
    token = re.sub(r"[^A-Za-z0-9_]", "_", text)
    token = re.sub(r"_+", "_", token)
    if not token or not token[0].isalpha():
        token = prefix + token.lstrip("_")
    return token.rstrip("_") or prefix.rstrip("_")


STAMP_MAX_S = 2**31 - 1
"""The last second builtin_interfaces/Time holds (``sec`` is an int32)."""


def stamp(t_s: float) -> tuple[int, int]:
    """builtin_interfaces/Time (sec, nanosec) of a time ``t_s`` (s since the Unix epoch).

    ValueError for a time it cannot hold: NaN, infinite, before the epoch (rclcpp refuses a
    negative time) or past STAMP_MAX_S (int32 ``sec``)."""
    if not (0.0 <= t_s < STAMP_MAX_S + 1):
        raise ValueError(f"time {t_s!r} s is outside builtin_interfaces/Time [0, 2**31) s")
    seconds = math.floor(t_s)
    return int(seconds), min(int(round((t_s - seconds) * 1e9)), 999_999_999)


def _header(writer: CdrWriter, t_s: float, frame_id: str) -> None:
    seconds, nanoseconds = stamp(t_s)
    writer.int32(seconds)
    writer.uint32(nanoseconds)
    writer.string(frame_id)


def _pose(writer: CdrWriter, position: np.ndarray, quaternion_wxyz: np.ndarray) -> None:
    w, x, y, z = (float(v) for v in quaternion_wxyz)
    writer.float64(*(float(v) for v in position))
    writer.float64(x, y, z, w)


def pose_stamped(
    t_s: float, position: np.ndarray, quaternion_wxyz: np.ndarray, frame_id: str = "map"
) -> bytes:
    """geometry_msgs/msg/PoseStamped: position (m, ENU) and attitude at time ``t_s`` (s)."""
    writer = CdrWriter()
    _header(writer, t_s, frame_id)
    _pose(writer, position, quaternion_wxyz)
    return bytes(writer)


def path(
    t_s: float, times: np.ndarray, positions: np.ndarray, quaternions: np.ndarray,
    frame_id: str = "map",
) -> bytes:  # fmt: skip
    """nav_msgs/msg/Path: the poses (times s, positions m, quaternions [w x y z]) of a track."""
    writer = CdrWriter()
    _header(writer, t_s, frame_id)
    writer.sequence_length(len(times))
    for t, position, quaternion in zip(times, positions, quaternions, strict=True):
        _header(writer, float(t), frame_id)
        _pose(writer, position, quaternion)
    return bytes(writer)


def imu(t_s: float, acc: np.ndarray, gyr: np.ndarray, frame_id: str) -> bytes:
    """sensor_msgs/msg/Imu: rate of turn (rad/s) and specific force (m/s²) in the sensor frame,
    orientation unknown."""
    writer = CdrWriter()
    _header(writer, t_s, frame_id)
    writer.float64(0.0, 0.0, 0.0, 1.0)
    writer.float64_array(ORIENTATION_UNKNOWN)
    writer.float64(*(float(v) for v in gyr))
    writer.float64_array(UNKNOWN_COVARIANCE)
    writer.float64(*(float(v) for v in acc))
    writer.float64_array(UNKNOWN_COVARIANCE)
    return bytes(writer)


def magnetic_field(t_s: float, field_ut: np.ndarray, frame_id: str) -> bytes:
    """sensor_msgs/msg/MagneticField: the corrected field, given in µT, sent in tesla."""
    writer = CdrWriter()
    _header(writer, t_s, frame_id)
    writer.float64(*(float(v) * MICROTESLA for v in field_ut))
    writer.float64_array(UNKNOWN_COVARIANCE)
    return bytes(writer)

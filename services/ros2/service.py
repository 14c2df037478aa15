"""The ROS 2 adapter: subscribes to the wire contract, republishes CDR under ROS-style keys.

For a device ``DEV`` and the prefix ``ros/magstep`` (``--ros-prefix``):

| key (= ROS 2 topic without its leading ``/``) | type |
|---|---|
| ``ros/magstep/dev_DEV/pose`` | geometry_msgs/msg/PoseStamped, one per pose sample |
| ``ros/magstep/dev_DEV/path`` | nav_msgs/msg/Path, the track so far, once a second |
| ``ros/magstep/dev_DEV/imu`` | sensor_msgs/msg/Imu, one per imu sample |
| ``ros/magstep/dev_DEV/mag`` | sensor_msgs/msg/MagneticField, one per corrected sample |

zenoh-bridge-ros2dds maps a ROS 2 topic ``/a/b`` to the key ``a/b`` with CDR payloads, so a ROS 2
graph bridged to the same zenoh network sees these as topics. Stamps are the host receive time; a
sample whose host time a stamp cannot hold (before the epoch, past 2038) is left out and counted
in ``skipped``, the rest of its block is sent.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np
import zenoh

from common import keys, messages
from common.bus import BusSettings
from common.limits import DEFAULT_LIMITS, Limits
from common.ros2 import messages as ros
from services.devices import DeviceTable
from services.runtime import Service

DEFAULT_PREFIX = "ros/magstep"
PATH_PERIOD_S = 1.0
PATH_MAX_POSES = 5000
PATH_MIN_STEP_M = 0.05


@dataclass
class Track:
    """The decimated track of one device for nav_msgs/Path (at most PATH_MAX_POSES poses)."""

    times: list[float] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)
    quaternions: list[np.ndarray] = field(default_factory=list)
    changed: bool = False

    def add(self, t: float, position: np.ndarray, quaternion: np.ndarray) -> None:
        """Keep the pose when it moved PATH_MIN_STEP_M from the last one kept."""
        if self.positions and np.linalg.norm(position - self.positions[-1]) < PATH_MIN_STEP_M:
            return
        self.times.append(t)
        self.positions.append(position)
        self.quaternions.append(quaternion)
        if len(self.times) > PATH_MAX_POSES:
            del self.times[0], self.positions[0], self.quaternions[0]
        self.changed = True


class Ros2Adapter:
    """One adapter process: CDR publishers per device and stream, and the tracks."""

    def __init__(
        self,
        bus: BusSettings | None = None,
        *,
        instance: str | None = None,
        prefix: str = DEFAULT_PREFIX,
        limits: Limits = DEFAULT_LIMITS,
    ) -> None:
        self.service = Service("ros2", bus, instance=instance, limits=limits)
        for chunk in prefix.split("/"):
            keys.validate_name(chunk, "ROS key prefix chunk")
        self.prefix = prefix
        self.devices: DeviceTable[dict] = DeviceTable(limits.max_devices, limits.device_idle_s)
        self.lock = threading.Lock()

    def topic(self, device: str, stream: str) -> str:
        """The key (ROS 2 topic without the leading slash) of a device's stream."""
        return f"{self.prefix}/{ros.ros_name(device)}/{stream}"

    def _state(self, key: str) -> tuple[str, dict]:
        parsed = keys.parse_device_key(self.service.namespace, key)
        if parsed is None:
            raise ValueError(f"not a device key: {key}")
        device = parsed[0]
        state, _ = self.devices.get(device, lambda: {"track": Track()})
        return device, state

    def _publisher(self, device: str, state: dict, stream: str):
        publisher = state.get(stream)
        if publisher is None:
            session = self.service.session
            assert session is not None
            publisher = state[stream] = session.declare_publisher(
                self.topic(device, stream), encoding=zenoh.Encoding.APPLICATION_CDR
            )
        return publisher

    def _stamped(self, key: str, t_host: np.ndarray) -> list[tuple[int, float]]:
        """(index, host time) of the samples whose host time a ROS 2 stamp holds; each other
        one is left out, counted in ``skipped`` and as a ``time_out_of_range`` rejection."""
        kept = []
        for k, t in enumerate(t_host.tolist()):
            try:
                ros.stamp(t)
            except ValueError as exc:
                self.service.count("skipped")
                self.service.rejections.record(key, "time_out_of_range", str(exc))
                continue
            kept.append((k, t))
        return kept

    def on_pose(self, key: str, block: messages.PoseBlock) -> None:
        """One PoseStamped per sample; the track takes the poses."""
        device, state = self._state(key)
        publisher = self._publisher(device, state, "pose")
        kept = self._stamped(key, block.t_host)
        with self.lock:
            for k, t in kept:
                publisher.put(ros.pose_stamped(t, block.position[k], block.quaternion[k]))
                state["track"].add(t, block.position[k].copy(), block.quaternion[k].copy())
        self.service.count("poses", len(kept))

    def on_imu(self, key: str, block: messages.ImuBlock) -> None:
        """One Imu message per sample, in the device's frame ``{device}_imu``."""
        device, state = self._state(key)
        publisher = self._publisher(device, state, "imu")
        frame = f"{ros.ros_name(device)}_imu"
        kept = self._stamped(key, block.t_host)
        for k, t in kept:
            publisher.put(ros.imu(t, block.acc[k], block.gyr[k], frame))
        self.service.count("imu_samples", len(kept))

    def on_mag(self, key: str, block: messages.MagBlock) -> None:
        """One MagneticField message per corrected sample (µT blocks only: tesla on the wire)."""
        if block.unit != "uT":
            self.service.count("mag_not_ut", len(block))
            return
        device, state = self._state(key)
        publisher = self._publisher(device, state, "mag")
        frame = f"{ros.ros_name(device)}_imu"
        kept = self._stamped(key, block.t_host)
        for k, t in kept:
            publisher.put(ros.magnetic_field(t, block.magnetic_field[k], frame))
        self.service.count("mag_samples", len(kept))

    def publish_paths(self) -> None:
        """Each device's track as a Path, when it changed."""
        for device, state in self.devices.items():
            track: Track = state["track"]
            with self.lock:
                if not track.changed:
                    continue
                payload = ros.path(
                    track.times[-1],
                    np.array(track.times),
                    np.array(track.positions),
                    np.array(track.quaternions),
                )
                track.changed = False
            self._publisher(device, state, "path").put(payload)
            self.service.count("paths")

    def expire(self) -> None:
        """Forget idle devices and undeclare their publishers."""
        for _, state in self.devices.expire():
            for stream in ("pose", "imu", "mag", "path"):
                if stream in state:
                    state[stream].undeclare()

    def run(self) -> int:
        """Subscribe and republish until SIGINT or SIGTERM."""
        ns = self.service.namespace
        self.service.add_details(lambda: {"prefix": self.prefix, "devices": len(self.devices)})
        with self.service:
            self.service.add_periodic(self.publish_paths)
            self.service.add_periodic(self.expire)
            self.service.subscribe(keys.all_devices(ns, "pose"), self.on_pose, kind="pose")
            self.service.subscribe(keys.all_devices(ns, "imu"), self.on_imu, kind="imu")
            self.service.subscribe(keys.all_devices(ns, "mag/corrected"), self.on_mag, kind="mag")
            self.service.log.info("republishing prefix=%s", self.prefix)
            self.service.wait()
        return 0

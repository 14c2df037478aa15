"""What the page shows, kept in bounded memory: decimated tracks, services, calibrations.

No I/O. The web service feeds it decoded messages and status answers from the bus (or a
recording); each page connection reads it at its own pace through a cursor and gets only what is
new (``LiveView.frame``).

Decimation: a track keeps a point when the device has moved at least TRACK_STEP_M from the last
kept point, at each stance onset, and always the newest pose (shown as the current position); each
device keeps at most MAX_TRACK_POINTS points (older ones fall off the start) and the view at most
MAX_DEVICES devices. A pose rate of 400 Hz per device becomes a few points per metre walked.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from common import messages
from common.foxglove import json_safe

TRACK_STEP_M = 0.05
MAX_TRACK_POINTS = 20_000
MAX_DEVICES = 64
MAX_SERVICES = 256
GONE_KEEP_S = 600.0
HEADING_RECENT_S = 3.0
STATUS_COUNTERS = ("received", "published", "rejected", "lost_samples")


@dataclass
class DeviceTrack:
    """One device: its decimated track (with a running sequence number), newest pose, calibration
    and session state."""

    device: str
    points: deque = field(default_factory=lambda: deque(maxlen=MAX_TRACK_POINTS))
    next_seq: int = 0
    pose: dict[str, Any] | None = None
    poses: int = 0
    last_stance: bool = False
    calibration: dict[str, Any] | None = None
    session: dict[str, Any] | None = None
    session_commands: int = 0
    calibration_version_seen: int | None = None
    last_heading_update_t: float = -math.inf

    def command_answered(self, answer: dict[str, Any] | None) -> None:
        """A session command's answer: the newest session state."""
        self.session = answer
        self.session_commands += 1

    def status_answered(self, answer: dict[str, Any] | None, commands_before: int) -> bool:
        """A polled session status, asked when ``session_commands`` was ``commands_before``.
        It is kept only if no command was answered since: an older status must not hide the
        state a command left. True when kept."""
        if commands_before != self.session_commands:
            return False
        self.session = answer
        return True

    def first_seq(self) -> int:
        """Sequence number of the oldest point kept."""
        return self.next_seq - len(self.points)

    def add_pose_block(self, block: messages.PoseBlock) -> None:
        """Decimate a block of poses into the track and keep the newest as the current pose."""
        position = block.position
        for k in range(len(block)):
            x, y = float(position[k, 0]), float(position[k, 1])
            stance = bool(block.stance[k])
            onset = stance and not self.last_stance
            self.last_stance = stance
            if self.points:
                last = self.points[-1]
                if not onset and math.hypot(x - last[0], y - last[1]) < TRACK_STEP_M:
                    continue
            self.points.append((round(x, 3), round(y, 3), round(float(block.t_host[k]), 3)))
            self.next_seq += 1
        self.poses += len(block)
        updates = block.t_device[block.heading_update]
        if len(updates):
            self.last_heading_update_t = float(updates[-1])
        self.pose = pose_summary(block, len(block) - 1, self.last_heading_update_t)

    def points_since(self, seq: int) -> tuple[bool, list[tuple[float, float, float]], int]:
        """(reset, points, next cursor): the points after cursor ``seq``; ``reset`` when the cursor
        fell off the start of the track (the points are then the whole track)."""
        first = self.first_seq()
        if seq < first or seq > self.next_seq:
            return True, list(self.points), self.next_seq
        skip = seq - first
        return False, [self.points[i] for i in range(skip, len(self.points))], self.next_seq


def pose_summary(block: messages.PoseBlock, k: int, last_heading_update_t: float) -> dict[str, Any]:
    """Sample ``k`` of a pose block as the page shows it: position (m, ENU), heading (rad),
    horizontal 1-sigma radius (m), speed, stance, whether a magnetometer heading update was
    accepted within HEADING_RECENT_S of device time, whether mag/corrected is received. A
    figure that overflows (finite values near the float limit) is None, as JSON shows it."""
    std = block.position_std[k]
    t_device = float(block.t_device[k])
    summary = {
        "t_host": float(block.t_host[k]),
        "t_device": t_device,
        "x": float(block.position[k, 0]),
        "y": float(block.position[k, 1]),
        "z": float(block.position[k, 2]),
        "heading": float(block.heading[k]),
        "heading_std": float(block.heading_std[k]),
        "position_std": float(math.hypot(std[0], std[1])),
        "speed": math.hypot(*block.velocity[k].tolist()),
        "stance": bool(block.stance[k]),
        "heading_updates": 0 <= t_device - last_heading_update_t <= HEADING_RECENT_S,
        "mag_aided": bool(block.mag_aided),
    }
    return json_safe(summary)


def calibration_summary(record: messages.CalibrationRecord) -> dict[str, Any]:
    """What the page shows of a fit: version, method, spread of ‖B‖, creation time, coverage."""
    quality = record.quality or {}
    return json_safe(
        {
            "version": record.version,
            "method": record.method,
            "spread_percent": _number(quality.get("magnitude_spread_percent")),
            "coverage": _number(quality.get("coverage")),
            "created": record.created,
            "field": record.field,
            "unit": record.unit,
        }
    )


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


@dataclass
class ServiceEntry:
    """One service instance as the page lists it."""

    service: str
    instance: str
    host: str | None = None
    uptime_s: float | None = None
    counters: dict[str, int] = field(default_factory=dict)
    rates: dict[str, float] = field(default_factory=dict)
    alive: bool = True
    gone_at: float | None = None
    seen_at: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "service": self.service,
            "instance": self.instance,
            "host": self.host,
            "uptime_s": self.uptime_s,
            "counters": {c: self.counters.get(c, 0) for c in STATUS_COUNTERS},
            "rates": self.rates,
            "alive": self.alive,
            "gone_at": self.gone_at,
        }


class LiveView:
    """Tracks, calibrations, sessions and services of one namespace; bounded."""

    def __init__(self) -> None:
        self.devices: dict[str, DeviceTrack] = {}
        self.services: dict[tuple[str, str], ServiceEntry] = {}
        self.refused_devices = 0
        self.services_version = 0
        self.changes = 0

    def add_pose(self, device: str, block: messages.PoseBlock) -> None:
        """A pose block of ``device`` into its track (ignored past MAX_DEVICES)."""
        track = self.device(device)
        if track is not None:
            track.add_pose_block(block)
            self.changes += 1

    def device(self, name: str) -> DeviceTrack | None:
        """The device's track, made on first sight; None once MAX_DEVICES are known."""
        track = self.devices.get(name)
        if track is None:
            if len(self.devices) >= MAX_DEVICES:
                self.refused_devices += 1
                return None
            track = self.devices[name] = DeviceTrack(name)
        return track

    # services -----------------------------------------------------------------------------
    def service_alive(self, service: str, instance: str, now: float) -> None:
        """A liveliness token appeared (or was listed)."""
        entry = self.services.get((service, instance))
        if entry is None:
            if len(self.services) >= MAX_SERVICES:
                self._drop_oldest_gone()
                if len(self.services) >= MAX_SERVICES:
                    return
            entry = self.services[(service, instance)] = ServiceEntry(service, instance)
        if not entry.alive:
            entry.alive, entry.gone_at = True, None
        entry.seen_at = now
        self.services_version += 1

    def service_gone(self, service: str, instance: str, now: float) -> None:
        """A liveliness token went away: the entry stays, marked gone, for GONE_KEEP_S."""
        entry = self.services.get((service, instance))
        if entry is None or not entry.alive:
            return
        entry.alive, entry.gone_at = False, now
        self.services_version += 1

    def service_status(self, status: dict[str, Any], now: float) -> None:
        """A status answer (an entry of ``services.status.collect_status``): counters and rates."""
        key = (status["service"], status["instance"])
        entry = self.services.get(key)
        if entry is None or status.get("uptime_s") is None:
            return
        counters = {k: int(v) for k, v in status.get("counters", {}).items() if isinstance(v, int)}
        dt = now - entry.seen_at if entry.counters else 0.0
        if dt > 0:
            entry.rates = {
                c: round(max(0, counters.get(c, 0) - entry.counters.get(c, 0)) / dt, 1)
                for c in ("received", "published")
            }
        entry.host, entry.uptime_s, entry.counters, entry.seen_at = (
            status.get("host"),
            float(status["uptime_s"]),
            counters,
            now,
        )
        self.services_version += 1

    def expire(self, now: float) -> None:
        """Forget services gone for more than GONE_KEEP_S."""
        old = [
            k
            for k, e in self.services.items()
            if not e.alive and e.gone_at is not None and now - e.gone_at > GONE_KEEP_S
        ]
        for key in old:
            del self.services[key]
        if old:
            self.services_version += 1

    def _drop_oldest_gone(self) -> None:
        gone = [(e.gone_at or 0.0, k) for k, e in self.services.items() if not e.alive]
        if gone:
            del self.services[min(gone)[1]]

    def service_list(self) -> list[dict[str, Any]]:
        """Services, sorted by name and instance."""
        return [self.services[k].as_dict() for k in sorted(self.services)]

    # frames -------------------------------------------------------------------------------
    def frame(self, cursor: dict[str, int], services_seen: int | None) -> dict[str, Any]:
        """What is new for one page since ``cursor`` (device -> next point sequence, updated in
        place) and since it last got the services at version ``services_seen``."""
        devices = {}
        for name, track in self.devices.items():
            reset, points, cursor[name] = track.points_since(cursor.get(name, 0))
            devices[name] = {
                "reset": reset,
                "points": points,
                "total_points": len(track.points),
                "poses": track.poses,
                "pose": track.pose,
                "calibration": track.calibration,
                "session": track.session,
            }
        frame: dict[str, Any] = {
            "type": "frame",
            "t_server": time.time(),
            "changes": self.changes,
            "devices": devices,
        }
        if services_seen != self.services_version:
            frame["services"] = self.service_list()
            frame["services_version"] = self.services_version
        return frame

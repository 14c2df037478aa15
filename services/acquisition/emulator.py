"""An emulated MTi: the device's protocol behaviour, its samples from a simulated motion, and a
pseudo-terminal to talk to it through, with fault injection.

The device (:class:`EmulatedMTi`) is a state machine without I/O: bytes in, bytes out, as the MT
Low Level Communication Protocol describes (configuration and measurement states, WakeUp at
power-up, acknowledgements, Error 0x42 for what it refuses). Its samples come from a
:class:`SimulatedMotion`: a common/sim scenario seen by an MTi-G-710 sensor model, with the
magnetometer in Xsens units (normalised to the Earth field at the factory, so |B| is about 1)
and distorted by hard and soft iron. Orientation outputs are given in ENU whatever coordinate
bits are asked for; vectors in the navigation frame (VelocityXYZ, FreeAcceleration) follow them.

:class:`PtyLink` runs it on a pty reached through a stable symlink; an unplug closes the pty and
a new one appears at the same symlink later, the device still running (its counters go on).
"""

from __future__ import annotations

import errno
import logging
import math
import os
import random
import select
import termios
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.mt import commands, mtdata2, tables
from common.mt.commands import OutputSetting
from common.mt.frame import Frame, FrameParser, encode_frame
from common.sim import rotation, scenarios, sensors
from common.sim.trajectory import gravity_enu

log = logging.getLogger("magstep.emulator")

MTDATA2 = tables.mid("MTData2")
TICKS_PER_SECOND = 10_000
WAKEUP_WINDOW_S = 0.5

SCENARIOS = (
    "calibrate_and_walk", "walk_rectangle", "walk_straight", "walk_figure_eight", "calibration",
    "tumble",
)  # fmt: skip
"""calibrate_and_walk: the paper's calibration rotation at the origin, a rectangle walk of two
laps back to it, and a turn in place to the starting heading (so that the loop joins)."""


def default_output(
    rate_hz: int = 100,
    inertial_rate_hz: int | None = None,
    precision: int = mtdata2.FLOAT32,
    deltas: bool = False,
) -> list[OutputSetting]:
    """The acquisition defaults: Acceleration, RateOfTurn (at ``inertial_rate_hz``, default
    ``rate_hz``), MagneticField (at ``rate_hz``), SampleTimeFine, PacketCounter, StatusWord;
    with ``deltas`` also DeltaV and DeltaQ at the inertial rate."""
    inertial = inertial_rate_hz or rate_hz
    output = [
        OutputSetting(mtdata2.xdi("PacketCounter"), commands.RATE_MAX),
        OutputSetting(mtdata2.xdi("SampleTimeFine"), commands.RATE_MAX),
        OutputSetting(mtdata2.xdi("Acceleration", precision), inertial),
        OutputSetting(mtdata2.xdi("RateOfTurn", precision), inertial),
        OutputSetting(mtdata2.xdi("MagneticField", precision), rate_hz),
        OutputSetting(mtdata2.xdi("StatusWord"), commands.RATE_MAX),
    ]
    if deltas:
        output[4:4] = [
            OutputSetting(mtdata2.xdi("DeltaV", precision), inertial),
            OutputSetting(mtdata2.xdi("DeltaQ", precision), inertial),
        ]
    return output


def packet_rate(settings: list[OutputSetting]) -> int:
    """Packets per second: the highest rate asked for (100 Hz when every item says "max")."""
    rates = [s.rate_hz for s in settings if s.rate_hz not in (0, commands.RATE_MAX)]
    return max(rates) if rates else 100


def _euler_deg(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q.T
    roll = np.degrees(np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))
    pitch = np.degrees(np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0)))
    yaw = np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
    return np.column_stack([roll, pitch, yaw])


ORIGIN_LAT_DEG, ORIGIN_LON_DEG, ORIGIN_ALTITUDE_M, GEOID_HEIGHT_M = 52.0, 5.0, 45.0, 43.0
"""Where the emulated device stands at the scenario's origin (WGS-84 degrees, metres)."""
EARTH_RADIUS_M = 6_371_000.0
WGS84_A_M = 6_378_137.0
WGS84_E2 = 6.69437999014e-3


def _ecef(lat_lon_deg: np.ndarray, altitude_m: np.ndarray) -> np.ndarray:
    """WGS-84 geodetic to Earth-centred Earth-fixed coordinates (m)."""
    lat, lon = np.radians(lat_lon_deg[:, 0]), np.radians(lat_lon_deg[:, 1])
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.column_stack(
        [
            (n + altitude_m) * np.cos(lat) * np.cos(lon),
            (n + altitude_m) * np.cos(lat) * np.sin(lon),
            (n * (1.0 - WGS84_E2) + altitude_m) * np.sin(lat),
        ]
    )


def _from_enu(vectors: np.ndarray, coordinates: int) -> np.ndarray:
    if coordinates == mtdata2.NED:
        return np.column_stack([vectors[:, 1], vectors[:, 0], -vectors[:, 2]])
    if coordinates == mtdata2.NWU:
        return np.column_stack([vectors[:, 1], -vectors[:, 0], vectors[:, 2]])
    return vectors


@dataclass
class MotionSettings:
    """What the emulated device measures: scenario, seed, magnetometer distortion and field."""

    scenario: str = "calibrate_and_walk"
    seed: int = 0
    hard_iron_ut: tuple[float, float, float] | None = None
    soft_iron: tuple[tuple[float, ...], ...] | None = None
    field_ut: float = 50.0
    inclination_deg: float = 60.0
    declination_deg: float = 0.0
    noise: bool = True


class SimulatedMotion:
    """Per-packet values of every real-valued MTData2 quantity along a looped sim scenario."""

    def __init__(self, settings: MotionSettings, rate_hz: int) -> None:
        self.settings = settings
        self.rate_hz = rate_hz
        make = {
            "calibrate_and_walk": lambda: scenarios.calibrate_and_walk(rate_hz),
            "walk_rectangle": lambda: scenarios.walk_rectangle(laps=2, rate_hz=rate_hz),
            "walk_straight": lambda: scenarios.walk_straight(rate_hz=rate_hz),
            "walk_figure_eight": lambda: scenarios.walk_figure_eight(rate_hz=rate_hz),
            "calibration": lambda: scenarios.calibration_rotation(rate_hz=rate_hz),
            "tumble": lambda: scenarios.tumble(rate_hz=rate_hz, seed=settings.seed),
        }
        if settings.scenario not in make:
            raise ValueError(f"unknown scenario {settings.scenario!r}; choose from {SCENARIOS}")
        truth = make[settings.scenario]()
        rng = np.random.default_rng(settings.seed)
        hard_iron, soft_iron = sensors.random_distortion(rng)
        if settings.hard_iron_ut is not None:
            hard_iron = np.asarray(settings.hard_iron_ut, dtype=float)
        if settings.soft_iron is not None:
            soft_iron = np.asarray(settings.soft_iron, dtype=float)
        self.hard_iron_ut = hard_iron
        self.soft_iron = soft_iron
        mag_model = sensors.MagnetometerModel(
            hard_iron=tuple(hard_iron),
            soft_iron=tuple(map(tuple, soft_iron)),
            field_ut=settings.field_ut,
            inclination_deg=settings.inclination_deg,
            declination_deg=settings.declination_deg,
            noise_ut=0.05 if settings.noise else 0.0,
        )
        imu_model = sensors.ImuModel.mti_g710() if settings.noise else None
        data = sensors.simulate(truth, imu=imu_model, mag=mag_model, seed=settings.seed)
        dt = 1.0 / rate_hz
        q = truth.quaternion
        free_acc = rotation.rotate(q, data.acc) + gravity_enu(truth.gravity_m_s2)
        self.length = len(truth)
        latitude = ORIGIN_LAT_DEG + np.degrees(truth.position[:, 1] / EARTH_RADIUS_M)
        longitude = ORIGIN_LON_DEG + np.degrees(
            truth.position[:, 0] / (EARTH_RADIUS_M * math.cos(math.radians(ORIGIN_LAT_DEG)))
        )
        lat_lon = np.column_stack([latitude, longitude])
        altitude = ORIGIN_ALTITUDE_M + truth.position[:, 2]
        self._real: dict[str, np.ndarray] = {
            "Acceleration": data.acc,
            "AccelerationHR": data.acc,
            "RateOfTurn": data.gyr,
            "RateOfTurnHR": data.gyr,
            "MagneticField": data.mag / settings.field_ut,
            "MagneticFieldCorrected": data.mag_true / settings.field_ut,
            "DeltaV": data.acc * dt,
            "DeltaQ": rotation.exp(data.gyr * dt),
            "Quaternion": q,
            "EulerAngles": _euler_deg(q),
            "RotationMatrix": rotation.to_matrix(q).reshape(-1, 9),
            "FreeAcceleration": free_acc,
            "VelocityXYZ": truth.velocity,
            "Temperature": np.full(self.length, 25.0),
            "AltitudeEllipsoid": altitude,
            "AltitudeMsl": altitude - GEOID_HEIGHT_M,
            "LatLon": lat_lon,
            "PositionEcef": _ecef(lat_lon, altitude),
        }
        self._frames = {"VelocityXYZ", "FreeAcceleration"}

    def series(self, name: str) -> np.ndarray:
        """All samples of one quantity along the scenario (ENU), one row per packet."""
        return self._real[name]

    def value(self, name: str, index: int, coordinates: int = mtdata2.ENU) -> Any:
        """Value of a real-valued item in the packet of counter ``index`` (packets since power-up;
        the scenario repeats)."""
        series = self._real.get(name)
        if series is None:
            spec = mtdata2.SPEC_BY_NAME[name]
            return 0.0 if spec.count == 1 else (0.0,) * spec.count
        row = series[index % self.length]
        if name in self._frames and coordinates != mtdata2.ENU:
            row = _from_enu(row[None, :], coordinates)[0]
        if np.ndim(row) == 0:
            return float(row)
        return tuple(float(v) for v in row)


@dataclass
class DeviceIdentity:
    """What the emulated device answers to ReqDID, ReqProductCode and ReqFWRev."""

    device_id: int = 0x077005A1
    product_code: str = "MTi-G-710-2A8G4"
    firmware: commands.FirmwareRevision = field(
        default_factory=lambda: commands.FirmwareRevision(1, 7, 2, 41, 86263)
    )


class EmulatedMTi:
    """The protocol behaviour of an MTi, without I/O.

    :meth:`receive` takes bytes from the host and returns the device's answers; :meth:`tick`
    returns the MTData2 frames due at a time. Device time runs from its power-up at 10 kHz.
    """

    def __init__(
        self,
        motion: MotionSettings | None = None,
        identity: DeviceIdentity | None = None,
        baud: int = tables.DEFAULT_BAUD,
        output: list[OutputSetting] | None = None,
        now: float | None = None,
        on_frame_sent: Callable[[int, dict[str, Any]], None] | None = None,
    ) -> None:
        self.motion_settings = motion or MotionSettings()
        self.identity = identity or DeviceIdentity()
        self.baud = baud
        self._pending_baud: int | None = None
        self.output = output or default_output()
        self._motion: SimulatedMotion | None = None
        self._parser = FrameParser()
        self.on_frame_sent = on_frame_sent
        self.state = "config"
        self.packets = 0
        self.commands_received = 0
        self._reset_requested = False
        self._power_up(time.monotonic() if now is None else now)

    # state ------------------------------------------------------------------------------
    def _power_up(self, now: float) -> None:
        self.powered_at = now
        self.state = "wakeup"
        self._wakeup_deadline = now + WAKEUP_WINDOW_S
        self._outbox = [encode_frame(tables.mid("WakeUp"))]
        self._measure_start: float | None = None
        self._next_index = 0

    @property
    def rate_hz(self) -> int:
        """Packets per second of the current output configuration."""
        return packet_rate(self.output)

    @property
    def motion(self) -> SimulatedMotion:
        """The simulated motion at the current packet rate (built on first use)."""
        if self._motion is None or self._motion.rate_hz != self.rate_hz:
            self._motion = SimulatedMotion(self.motion_settings, self.rate_hz)
        return self._motion

    def _enter_measurement(self, now: float) -> None:
        self.state = "measurement"
        self._measure_start = now
        self._next_index = 0

    def _enter_config(self) -> None:
        self.state = "config"
        self._measure_start = None

    # host -> device -------------------------------------------------------------------------
    def receive(self, data: bytes, now: float) -> list[bytes]:
        """Answers to the bytes the host sent."""
        out = self.take_outbox()
        for frame in self._parser.feed(data):
            self.commands_received += 1
            out += self.handle(frame, now)
        return out

    def take_outbox(self) -> list[bytes]:
        """Frames queued by the device itself (WakeUp at power-up), emptying the queue."""
        out, self._outbox = self._outbox, []
        return out

    def _reply(self, name: str, payload: bytes = b"") -> list[bytes]:
        return [encode_frame(tables.mid(name), payload)]

    def _error(self, code: int) -> list[bytes]:
        return self._reply("Error", tables.encode_error(code))

    def handle(self, frame: Frame, now: float) -> list[bytes]:
        """The device's answer to one message from the host."""
        name = tables.MESSAGE_NAMES.get(frame.mid)
        payload = frame.payload
        if name == "WakeUpAck":
            if self.state == "wakeup":
                self._enter_config()
            return []
        if name == "GoToConfig":
            self._enter_config()
            return self._reply("GoToConfigAck")
        if name == "Reset":
            self._reset_requested = True
            return self._reply("ResetAck")
        if name == "ReqDID":
            return self._reply("DeviceID", commands.encode_device_id(self.identity.device_id))
        if name == "InitMT":
            return self._reply("InitMTResults", commands.encode_device_id(self.identity.device_id))
        if name == "ReqProductCode":
            return self._reply("ProductCode", self.identity.product_code.encode("ascii"))
        if name == "ReqFWRev":
            return self._reply("FirmwareRev", commands.encode_firmware(self.identity.firmware))
        if self.state != "config":
            return self._error(4)
        if name == "GoToMeasurement":
            self._enter_measurement(now)
            return self._reply("GoToMeasurementAck")
        if name == "ReqOutputConfiguration":
            if payload:
                return self._set_output(payload)
            return self._reply(
                "ReqOutputConfigurationAck", commands.encode_output_configuration(self.output)
            )
        if name == "ReqBaudrate":
            if not payload:
                return self._reply("ReqBaudrateAck", commands.encode_baudrate(self.baud))
            try:
                self._pending_baud = commands.decode_baudrate(payload)
            except ValueError:
                return self._error(32)
            return self._reply("ReqBaudrateAck")
        return self._error(4)

    def _set_output(self, payload: bytes) -> list[bytes]:
        try:
            settings = commands.decode_output_configuration(payload)
        except ValueError:
            return self._error(33)
        if not settings or len(settings) > 32:
            return self._error(33)
        for setting in settings:
            spec = mtdata2.SPEC_BY_TYPE.get(setting.identifier & mtdata2.TYPE_MASK)
            max_rate = setting.rate_hz in (0, commands.RATE_MAX)
            if spec is None or spec.kind == mtdata2.SATINFO or spec.name == "GnssPvtData":
                return self._error(33)
            if not max_rate and not (1 <= setting.rate_hz <= 2000 and 2000 % setting.rate_hz == 0):
                return self._error(33)
            if setting.identifier & mtdata2.COORDINATES_MASK == 0xC:
                return self._error(33)
        self.output = settings
        self._motion = None
        return self._reply(
            "ReqOutputConfigurationAck", commands.encode_output_configuration(settings)
        )

    # device -> host ---------------------------------------------------------------------------
    def tick(self, now: float, max_frames: int = 100) -> list[bytes]:
        """Frames due by ``now``: the outbox, then MTData2 packets in measurement."""
        if self._reset_requested:
            self._reset_requested = False
            if self._pending_baud is not None:
                self.baud, self._pending_baud = self._pending_baud, None
            self._power_up(now)
        out = self.take_outbox()
        if self.state == "wakeup" and now >= self._wakeup_deadline:
            self._enter_measurement(now)
        if self.state != "measurement" or self._measure_start is None:
            return out
        due = math.floor((now - self._measure_start) * self.rate_hz + 1e-6) + 1
        if due - self._next_index > max_frames:
            skipped = due - max_frames - self._next_index
            self._next_index += skipped
            self.packets += skipped
        while self._next_index < due:
            out.append(self._packet(self._next_index))
            self._next_index += 1
        return out

    def next_due(self) -> float | None:
        """Monotonic time of the next packet, None when not measuring."""
        if self._reset_requested:
            return 0.0
        if self.state == "wakeup":
            return self._wakeup_deadline
        if self.state != "measurement" or self._measure_start is None:
            return None
        return self._measure_start + self._next_index / self.rate_hz

    def packet_items(self, index: int) -> list[tuple[int, Any]]:
        """The (identifier, value) items of the packet at ``index`` since measurement started."""
        rate = self.rate_hz
        elapsed_ticks = round((self._measure_start - self.powered_at) * TICKS_PER_SECOND)
        fine = elapsed_ticks + index * TICKS_PER_SECOND // rate
        counter = self.packets
        motion = self.motion
        sample = counter
        items: list[tuple[int, Any]] = []
        for setting in self.output:
            spec = mtdata2.SPEC_BY_TYPE[setting.identifier & mtdata2.TYPE_MASK]
            if setting.rate_hz not in (0, commands.RATE_MAX) and index % (rate // setting.rate_hz):
                continue
            name = spec.name
            if spec.kind == mtdata2.REAL:
                coordinates = setting.identifier & mtdata2.COORDINATES_MASK
                value = motion.value(name, sample, coordinates)
            elif name == "PacketCounter":
                value = counter & 0xFFFF
            elif name == "SampleTimeFine":
                value = fine & 0xFFFFFFFF
            elif name == "SampleTimeCoarse":
                value = fine // TICKS_PER_SECOND
            elif name == "StatusWord":
                value = 0x00000003
            elif name == "StatusByte":
                value = 0x03
            elif name == "BaroPressure":
                value = 101325
            elif name == "DeviceId":
                value = self.identity.device_id
            elif name == "UtcTime":
                t = time.gmtime()
                value = (0, t.tm_year, t.tm_mon, t.tm_mday, t.tm_hour, t.tm_min, t.tm_sec, 0)
            else:
                value = 0 if len(spec.fields) == 1 else (0,) * len(spec.fields)
            items.append((setting.identifier, value))
        return items

    def _packet(self, index: int) -> bytes:
        items = self.packet_items(index)
        self.packets += 1
        if self.on_frame_sent is not None:
            self.on_frame_sent(self.packets - 1, dict(items))
        return encode_frame(MTDATA2, mtdata2.encode_mtdata2(items))


@dataclass
class Faults:
    """Fault injection: per-frame probabilities, and scheduled pauses and unplugs (seconds)."""

    drop_byte_probability: float = 0.0
    corrupt_checksum_probability: float = 0.0
    pause_every_s: float = 0.0
    pause_s: float = 0.5
    unplug_every_s: float = 0.0
    unplug_s: float = 2.0
    seed: int = 0


_BAUD_CONSTANTS = {
    getattr(termios, f"B{rate}"): rate
    for rate in (4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600, 2000000)
    if hasattr(termios, f"B{rate}")
}


class PtyLink:
    """Runs an :class:`EmulatedMTi` on a pseudo-terminal reachable through ``link_path``.

    The host must use the baud rate of the device: at another rate (read from the pty's line
    settings) the device receives noise and the host reads noise, as on a real line.
    """

    def __init__(self, device: EmulatedMTi, link_path: str, faults: Faults | None = None) -> None:
        self.device = device
        self.link_path = os.path.abspath(link_path)
        self.faults = faults or Faults()
        self._rng = random.Random(self.faults.seed)
        self.master: int | None = None
        self.slave: int | None = None
        self.slave_name = ""
        self._unplug_requested = False
        self._pause_requested = False
        self._paused_until = 0.0
        self._unplugged_until = 0.0
        self._out = bytearray()
        self.unplugs = 0
        self.frames_dropped = 0
        self.frames_corrupted = 0
        self.bytes_dropped = 0
        self.on_plug: Callable[[str], None] | None = None

    # pty --------------------------------------------------------------------------------
    def plug(self) -> str:
        """Create a new pty and point the symlink at it; returns the slave path."""
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.master, self.slave = master, slave
        self.slave_name = os.ttyname(slave)
        tmp = f"{self.link_path}.{os.getpid()}.tmp"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(self.slave_name, tmp)
        os.replace(tmp, self.link_path)
        self._out.clear()
        log.info("plugged link=%s pty=%s", self.link_path, self.slave_name)
        if self.on_plug is not None:
            self.on_plug(self.slave_name)
        return self.slave_name

    def unplug(self) -> None:
        """Close the pty (the host sees the port vanish) and remove the symlink."""
        if os.path.lexists(self.link_path):
            os.unlink(self.link_path)
        for fd in (self.master, self.slave):
            if fd is not None:
                os.close(fd)
        self.master = self.slave = None
        self.unplugs += 1
        log.info("unplugged link=%s", self.link_path)

    def request_unplug(self) -> None:
        """Unplug at the next loop turn (safe from a signal handler)."""
        self._unplug_requested = True

    def request_pause(self) -> None:
        """Pause the output (for ``faults.pause_s``) at the next loop turn."""
        self._pause_requested = True

    def host_baud(self) -> int | None:
        """The baud rate the host set on the pty, None when unplugged or not a standard rate."""
        if self.master is None:
            return None
        try:
            speed = termios.tcgetattr(self.master)[5]
        except termios.error:
            return None
        return _BAUD_CONSTANTS.get(speed)

    # faults ----------------------------------------------------------------------------
    def _damage(self, frame: bytes) -> bytes:
        faults = self.faults
        if faults.drop_byte_probability and self._rng.random() < faults.drop_byte_probability:
            i = self._rng.randrange(len(frame))
            self.bytes_dropped += 1
            return frame[:i] + frame[i + 1 :]
        if faults.corrupt_checksum_probability and (
            self._rng.random() < faults.corrupt_checksum_probability
        ):
            self.frames_corrupted += 1
            return frame[:-1] + bytes(((frame[-1] + 1 + self._rng.randrange(255)) & 0xFF,))
        return frame

    def _send(self, frames: list[bytes], now: float) -> None:
        if self.master is None or now < self._paused_until:
            self.frames_dropped += len(frames)
            return
        noise = self.host_baud() not in (None, self.device.baud)
        for frame in frames:
            data = self._damage(frame)
            if noise:
                data = bytes(self._rng.randrange(256) for _ in data)
            if len(self._out) + len(data) > 1 << 16:
                self.frames_dropped += 1
                continue
            self._out += data
        self._flush()

    def _flush(self) -> None:
        if self.master is None or not self._out:
            return
        try:
            written = os.write(self.master, self._out)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno == errno.EIO:
                return
            raise
        del self._out[:written]

    def _schedule(self, now: float) -> None:
        faults = self.faults
        if self.master is not None:
            since = now - self._plugged_at
            if self._unplug_requested or (faults.unplug_every_s and since >= faults.unplug_every_s):
                self._unplug_requested = False
                self.unplug()
                self._unplugged_until = now + faults.unplug_s
                return
            if self._pause_requested or (
                faults.pause_every_s and now - self._last_pause >= faults.pause_every_s
            ):
                self._pause_requested = False
                self._last_pause = now
                self._paused_until = now + faults.pause_s
                log.info("pause s=%.3f", faults.pause_s)
        elif now >= self._unplugged_until:
            self.plug()
            self._plugged_at = now

    # loop ------------------------------------------------------------------------------
    def run(self, stop: Callable[[], bool]) -> None:
        """Serve until ``stop()`` is true."""
        now = time.monotonic()
        self.plug()
        self._plugged_at = self._last_pause = now
        try:
            while not stop():
                now = time.monotonic()
                self._schedule(now)
                due = self.device.next_due()
                timeout = 0.05 if due is None else min(0.05, max(0.0, due - now))
                if self.master is None:
                    time.sleep(timeout or 0.001)
                    self.device.tick(time.monotonic())
                    continue
                want_write = [self.master] if self._out else []
                readable, _, _ = select.select([self.master], want_write, [], timeout)
                now = time.monotonic()
                if readable:
                    try:
                        data = os.read(self.master, 4096)
                    except OSError:
                        data = b""
                    if data:
                        if self.host_baud() not in (None, self.device.baud):
                            data = b""
                        self._send(self.device.receive(data, now), now)
                self._send(self.device.tick(now), now)
        finally:
            if self.master is not None:
                self.unplug()

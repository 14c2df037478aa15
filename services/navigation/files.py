"""Reading foot-mounted IMU recordings and writing tracks (the CSV formats of the command line)."""

from __future__ import annotations

import csv
import logging
import math
import pathlib
from dataclasses import dataclass

import numpy as np

from common.ins.filter import NavTrack

REQUIRED_COLUMNS = ("t", "ax", "ay", "az", "gx", "gy", "gz")
MAG_COLUMNS = ("mx", "my", "mz")
TRACK_COLUMNS = (
    "t", "x", "y", "z", "vx", "vy", "vz", "qw", "qx", "qy", "qz", "yaw", "stance",
)  # fmt: skip
ACC_UNITS = {"m/s2": 1.0, "g": 9.80665}
GYRO_UNITS = {"rad/s": 1.0, "deg/s": math.pi / 180.0}
MIN_SAMPLES = 20

log = logging.getLogger("magstep.navigation")


class InputError(Exception):
    """A recording that cannot be navigated: the message says what is wrong and where."""


@dataclass
class ImuRecording:
    """t (s), acc (n,3) m/s², gyr (n,3) rad/s, mag (n,3) or None, in the sensor's axes."""

    t: np.ndarray
    acc: np.ndarray
    gyr: np.ndarray
    mag: np.ndarray | None
    source: str


def read_foot_csv(
    path: str | pathlib.Path, acc_unit: str = "m/s2", gyro_unit: str = "rad/s"
) -> ImuRecording:
    """Read `t,ax,ay,az,gx,gy,gz[,mx,my,mz]` (header line, then numbers), converting units.

    Raises InputError for a missing file, missing columns, a non-numeric value (with its line
    number) or fewer than MIN_SAMPLES rows.
    """
    path = pathlib.Path(path)
    if acc_unit not in ACC_UNITS:
        raise InputError(f"unknown acceleration unit {acc_unit!r}; use one of {list(ACC_UNITS)}")
    if gyro_unit not in GYRO_UNITS:
        raise InputError(f"unknown angular-rate unit {gyro_unit!r}; use one of {list(GYRO_UNITS)}")
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        with open(path, newline="", encoding="utf-8") as handle:
            reader = csv.reader(handle)
            header = next(reader, None)
            if header is None:
                raise InputError(f"{path}: empty file")
            names = [h.strip().lower() for h in header]
            missing = [c for c in REQUIRED_COLUMNS if c not in names]
            if missing:
                raise InputError(
                    f"{path}: missing column(s) {', '.join(missing)}; header is {header}, "
                    f"expected {','.join(REQUIRED_COLUMNS)}[,{','.join(MAG_COLUMNS)}]"
                )
            has_mag = all(c in names for c in MAG_COLUMNS)
            wanted = list(REQUIRED_COLUMNS) + (list(MAG_COLUMNS) if has_mag else [])
            index = [names.index(c) for c in wanted]
            rows = []
            for line_number, row in enumerate(reader, start=2):
                if not row or all(not cell.strip() for cell in row):
                    continue
                try:
                    rows.append([float(row[i]) for i in index])
                except (ValueError, IndexError) as exc:
                    raise InputError(
                        f"{path}:{line_number}: not a row of numbers for {','.join(wanted)}: "
                        f"{','.join(row)[:80]!r}"
                    ) from exc
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not a text CSV file ({exc.reason})") from exc
    if len(rows) < MIN_SAMPLES:
        raise InputError(f"{path}: {len(rows)} samples, at least {MIN_SAMPLES} are needed")
    data = np.asarray(rows, dtype=np.float64)
    if not np.all(np.isfinite(data[:, :7])):
        bad = int(np.flatnonzero(~np.all(np.isfinite(data[:, :7]), axis=1))[0])
        raise InputError(f"{path}: non-finite value in data row {bad + 1}")
    return ImuRecording(
        t=data[:, 0],
        acc=data[:, 1:4] * ACC_UNITS[acc_unit],
        gyr=data[:, 4:7] * GYRO_UNITS[gyro_unit],
        mag=data[:, 7:10] if has_mag else None,
        source=str(path),
    )


MCAP_MAGIC = b"\x89MCAP"
MT_PREAMBLE = b"\xfa\xff"


def read_recording_file(
    path: str | pathlib.Path, acc_unit: str = "m/s2", gyro_unit: str = "rad/s"
) -> ImuRecording:
    """A foot CSV, an MT byte log (MTData2 frames) or an MCAP recording, told by content."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    with open(path, "rb") as handle:
        head = handle.read(4096)
    if head.startswith(MCAP_MAGIC):
        return read_mcap_recording(path)
    if MT_PREAMBLE in head and b"\x00" in head:
        return read_mt_log(path)
    return read_foot_csv(path, acc_unit=acc_unit, gyro_unit=gyro_unit)


def _finish(t, acc, gyr, mag, source: str, what: str) -> ImuRecording:
    if len(t) < MIN_SAMPLES:
        raise InputError(f"{source}: {len(t)} {what}, at least {MIN_SAMPLES} are needed")
    mag_arr = np.asarray(mag, dtype=np.float64)
    has_mag = bool(np.isfinite(mag_arr).all(axis=1).any())
    return ImuRecording(
        t=np.asarray(t, dtype=np.float64),
        acc=np.asarray(acc, dtype=np.float64),
        gyr=np.asarray(gyr, dtype=np.float64),
        mag=mag_arr if has_mag else None,
        source=source,
    )


def read_mt_log(path: str | pathlib.Path) -> ImuRecording:
    """Samples of an MT byte log: Acceleration (m/s²), RateOfTurn (rad/s) and MagneticField
    (device units, uncalibrated) of each MTData2 packet, on the unwrapped SampleTimeFine clock.
    Damage (bad frames, bytes between frames, packets that do not decode) is skipped and logged
    as a warning with its counts."""
    import time

    from common.mt.frame import FrameParser
    from common.mt.mtdata2 import MTData2Decoder
    from common.mt.samples import SampleAssembler
    from common.mt.tables import mid

    parser = FrameParser()
    decoder = MTData2Decoder()
    assembler = SampleAssembler()
    t, acc, gyr, mag = [], [], [], []
    mtdata2 = mid("MTData2")
    nan3 = (np.nan, np.nan, np.nan)
    undecodable = 0
    with open(path, "rb") as stream:
        while True:
            chunk = stream.read(1 << 16)
            frames = parser.feed(chunk) if chunk else parser.finish()
            for frame in frames:
                if frame.mid != mtdata2:
                    continue
                try:
                    sample = assembler.add(decoder.decode(frame.payload), time.time())
                except ValueError:
                    undecodable += 1
                    continue
                if sample is None or sample.acc is None or sample.gyr is None:
                    continue
                t.append(sample.t_device)
                acc.append(sample.acc)
                gyr.append(sample.gyr)
                mag.append(sample.mag if sample.mag is not None else nan3)
            if not chunk:
                break
    if parser.bad_frames or parser.skipped_bytes or undecodable:
        log.warning(
            "mt_log_damage path=%s bad_frames=%d skipped_bytes=%d undecodable_packets=%d",
            path,
            parser.bad_frames,
            parser.skipped_bytes,
            undecodable,
        )
    return _finish(t, acc, gyr, np.reshape(mag, (-1, 3)), str(path), "inertial MTData2 packets")


def read_mcap_recording(path: str | pathlib.Path, device: str | None = None) -> ImuRecording:
    """imu blocks of one device (the first seen, unless named) from an MCAP recording, with its
    mag/corrected samples matched by packet counter when the recording has them."""
    from common import messages
    from services.recorder.mcapio import read_device_blocks

    try:
        found, _skipped = read_device_blocks(path, {"imu": "imu", "mag/corrected": "mag"})
    except ValueError as exc:
        raise InputError(str(exc)) from exc
    if device is None and found["imu"]:
        device = next(iter(found["imu"]))
    imu_blocks = found["imu"].get(device, [])
    mag_by_counter = {}
    for block in found["mag/corrected"].get(device, []):
        for counter, field in zip(block.counter, block.magnetic_field, strict=True):
            mag_by_counter[int(counter)] = field
    if not imu_blocks:
        raise InputError(f"{path}: no imu messages in the recording")
    imu = messages.concatenate(imu_blocks)
    mag = np.array(
        [mag_by_counter.get(int(c), (np.nan, np.nan, np.nan)) for c in imu.counter], dtype=float
    ).reshape(-1, 3)
    return _finish(imu.t_device, imu.acc, imu.gyr, mag, f"{path} device {device}", "imu samples")


def write_track_csv(path: str | pathlib.Path, track: NavTrack) -> None:
    """Write TRACK_COLUMNS: t s, position m, velocity m/s, quaternion wxyz, yaw rad, stance 0/1."""
    table = np.column_stack(
        [
            track.t,
            track.position,
            track.velocity,
            track.quaternion,
            track.yaw,
            track.stance.astype(float),
        ]
    )
    fmt = ["%.6f"] + ["%.5f"] * 6 + ["%.7f"] * 4 + ["%.5f", "%d"]
    np.savetxt(path, table, delimiter=",", header=",".join(TRACK_COLUMNS), comments="", fmt=fmt)


def read_truth(path: str | pathlib.Path, required: bool = False) -> np.ndarray | None:
    """The truth track `t,x,y` (header line, then rows of numbers: s, m, m) as an (n, 3+) array;
    None when the file is absent and not ``required``.

    Raises InputError for a required file that is missing, or a table that is not at least two
    rows of at least three numbers.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        if required:
            raise InputError(f"{path}: no such file")
        return None
    try:
        table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as exc:
        raise InputError(f"{path}: not a truth table t,x,y of numbers ({exc})") from exc
    if table.shape[0] < 2 or table.shape[1] < 3:
        raise InputError(
            f"{path}: {table.shape[0]} row(s) of {table.shape[1]} column(s); a truth table needs "
            "at least 2 rows of t,x,y"
        )
    return table

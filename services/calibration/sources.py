"""Sample sets for an offline fit: a CSV file, an MT byte log, or an MCAP recording.

CSV: the header line names the columns `mx,my,mz` and optionally `ax,ay,az` (any order, other
columns ignored, case-insensitive); lines before the header that do not name them (such as
`Fs,50.00`) and lines starting with `#` are skipped. MT byte log: raw MTData2 frames as read from
the serial port (MagneticField, and Acceleration when present). Recording: the `mag/raw` (and `imu`)
messages of one device in an MCAP file written by `magstep record`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MAG_COLUMNS = ("mx", "my", "mz")
ACC_COLUMNS = ("ax", "ay", "az")
MCAP_MAGIC = b"\x89MCAP0\r\n"
MT_PREAMBLE = 0xFA


class SourceError(ValueError):
    """A file that cannot be read as a sample set; the message says where and why."""


@dataclass
class SampleSet:
    """Magnetometer readings (n, 3), accelerometer (n, 3) or None, device time (n,) or None."""

    mag: np.ndarray
    acc: np.ndarray | None
    t: np.ndarray | None
    source: str
    unit: str = "device"
    device: str | None = None


def _split(line: str) -> list[str]:
    return [cell.strip() for cell in line.strip().split(",")]


def read_csv(path: Path) -> SampleSet:
    """Samples from a CSV with a header naming mx,my,mz (and ax,ay,az); see the module doc."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise SourceError(f"{path}: not a text file ({exc.reason} at byte {exc.start})") from None
    header: dict[str, int] | None = None
    rows: list[list[float]] = []
    wanted: tuple[str, ...] = ()
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        cells = _split(stripped)
        if header is None:
            names = [c.lower() for c in cells]
            if all(c in names for c in MAG_COLUMNS):
                header = {name: names.index(name) for name in names}
                wanted = MAG_COLUMNS + (ACC_COLUMNS if all(c in names for c in ACC_COLUMNS) else ())
            continue
        try:
            values = [float(cells[header[name]]) for name in wanted]
        except IndexError:
            raise SourceError(
                f"{path}:{number}: {len(cells)} columns, the header has {len(header)}"
            ) from None
        except ValueError as exc:
            raise SourceError(f"{path}:{number}: not a number ({exc})") from None
        if not all(math.isfinite(v) for v in values):
            raise SourceError(f"{path}:{number}: non-finite value in {', '.join(wanted)}")
        rows.append(values)
    if header is None:
        raise SourceError(f"{path}: no header line naming the columns mx,my,mz")
    if not rows:
        raise SourceError(f"{path}: header found but no data rows")
    data = np.asarray(rows, dtype=float)
    acc = data[:, 3:6] if len(wanted) == 6 else None
    return SampleSet(mag=data[:, :3], acc=acc, t=None, source=f"csv:{path}")


def read_mt_log(path: Path) -> SampleSet:
    """Samples from a raw MT byte stream (MTData2 frames with MagneticField)."""
    from common.mt.frame import FrameParser
    from common.mt.mtdata2 import MTData2Decoder
    from common.mt.tables import MESSAGE_IDS

    parser = FrameParser()
    frames = parser.feed(path.read_bytes()) + parser.finish()
    decoder = MTData2Decoder()
    mag, acc, t = [], [], []
    for frame in frames:
        if frame.mid != MESSAGE_IDS["MTData2"]:
            continue
        items = decoder.decode(frame.payload)
        if items.get("MagneticField") is None:
            continue
        mag.append(items["MagneticField"])
        acc.append(items.get("Acceleration"))
        fine = items.get("SampleTimeFine")
        t.append(np.nan if fine is None else fine / 10_000.0)
    if not mag:
        raise SourceError(f"{path}: no MTData2 frame with MagneticField in the byte log")
    acc_array = None if any(a is None for a in acc) else np.asarray(acc, dtype=float)
    return SampleSet(
        mag=np.asarray(mag, dtype=float),
        acc=acc_array,
        t=np.asarray(t, dtype=float),
        source=f"mt:{path}",
        unit="normalised",
    )


def read_recording(path: Path, device: str | None = None) -> SampleSet:
    """mag/raw (and imu, matched by packet counter) of one device from an MCAP recording."""
    from common import messages
    from services.recorder.mcapio import read_device_blocks

    found, _skipped = read_device_blocks(path, {"mag/raw": "mag", "imu": "imu"})
    mags, imus = found["mag/raw"], found["imu"]
    if not mags:
        raise SourceError(f"{path}: the recording holds no mag/raw messages")
    if device is None:
        if len(mags) > 1:
            raise SourceError(f"{path}: several devices ({', '.join(sorted(mags))}); give --dev")
        device = next(iter(mags))
    if device not in mags:
        raise SourceError(f"{path}: no mag/raw of device {device!r} ({', '.join(sorted(mags))})")
    mag = messages.concatenate(mags[device])
    acc = None
    if device in imus:
        imu = messages.concatenate(imus[device])
        index = {int(c): i for i, c in enumerate(imu.counter)}
        rows = [index.get(int(c)) for c in mag.counter]
        if all(r is not None for r in rows):
            acc = imu.acc[np.asarray(rows, dtype=int)]
    return SampleSet(
        mag=np.asarray(mag.magnetic_field, dtype=float),
        acc=acc,
        t=np.asarray(mag.t_device, dtype=float),
        source=f"mcap:{path}",
        unit=mag.unit,
        device=device,
    )


def read_samples(path: str | Path, device: str | None = None) -> SampleSet:
    """Whichever of CSV, MT byte log or MCAP recording `path` is (by its first bytes)."""
    path = Path(path)
    if not path.is_file():
        raise SourceError(f"{path}: no such file")
    with open(path, "rb") as f:
        head = f.read(4096)
    if head.startswith(MCAP_MAGIC):
        return read_recording(path, device)
    if head[:1] == bytes([MT_PREAMBLE]) or (b"\xfa\xff" in head and b"\x00" in head):
        return read_mt_log(path)
    return read_csv(path)

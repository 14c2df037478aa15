"""Replay sources: a raw MT byte log (.bin, MT Manager .mtb) or the plain foot-walk CSV.

A raw log is the byte stream a serial port gave; an MT Manager ``.mtb`` log is read the same way,
as a stream of MT messages. The CSV is ``t,ax,ay,az,gx,gy,gz`` (s, m/s², rad/s), one sample per
row, as in ``../shared/data/foot``. Either is given back in batches of samples, paced at the
recorded rate (device time against the wall clock, optionally sped up) or as fast as possible.
"""

from __future__ import annotations

import pathlib
import re
import time
import warnings
from collections.abc import Callable, Iterator

import numpy as np

from common.mt import commands, tables
from common.mt.frame import FrameParser
from common.mt.mtdata2 import MTData2Decoder
from common.mt.samples import Sample, SampleAssembler

CSV_HEADER = ["t", "ax", "ay", "az", "gx", "gy", "gz"]
READ_CHUNK = 1 << 16


class ReplayError(ValueError):
    """A replay file that cannot be read as what it claims to be."""


def device_name_from_path(path: str | pathlib.Path) -> str:
    """A key-safe device name from a file name (letters, digits, ``_ . -``)."""
    stem = pathlib.Path(path).stem
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", stem) or "replay"


class Pacer:
    """Sleeps so that device times come out at ``speed`` times the recorded rate."""

    def __init__(self, speed: float | None, stop: Callable[[], bool]) -> None:
        self.speed = speed
        self.stop = stop
        self._origin: tuple[float, float] | None = None

    def wait_for(self, t_device: float) -> None:
        """Sleep until the sample of device time ``t_device`` (s) is due; at once when unpaced."""
        if self.speed is None:
            return
        now = time.monotonic()
        if self._origin is None:
            self._origin = (now, t_device)
            return
        target = self._origin[0] + (t_device - self._origin[1]) / self.speed
        while not self.stop():
            remaining = target - time.monotonic()
            if remaining <= 0:
                return
            time.sleep(min(remaining, 0.05))


class MTLogReplay:
    """Samples of an MT byte log, with the same assembly and counters as a live device."""

    def __init__(self, path: str, speed: float | None = 1.0, batch: int = 1) -> None:
        self.path = path
        self.speed = speed
        self.batch = max(1, batch)
        self.parser = FrameParser()
        self.decoder = MTData2Decoder()
        self.assembler = SampleAssembler()
        self.device_id: int | None = None
        if not pathlib.Path(path).is_file():
            raise ReplayError(f"replay file not found: {path}")

    def device_name(self) -> str:
        """DeviceID from the log when it holds one (read ahead), else the file name."""
        parser = FrameParser()
        with open(self.path, "rb") as log:
            while chunk := log.read(READ_CHUNK):
                for frame in parser.feed(chunk):
                    if frame.mid in (tables.mid("DeviceID"), tables.mid("InitMTResults")):
                        try:
                            self.device_id = commands.decode_device_id(frame.payload)
                        except ValueError:
                            continue
                        return commands.device_id_hex(self.device_id)
                if parser.frames > 1000:
                    break
        return device_name_from_path(self.path)

    def batches(self, stop: Callable[[], bool] = lambda: False) -> Iterator[list[Sample]]:
        """The log's MTData2 samples in batches of ``batch``, paced, until the end or ``stop()``."""
        pacer = Pacer(self.speed, stop)
        pending: list[Sample] = []
        with open(self.path, "rb") as log:
            while not stop():
                chunk = log.read(READ_CHUNK if self.speed is None else 4096)
                frames = self.parser.feed(chunk) if chunk else self.parser.finish()
                for frame in frames:
                    if frame.mid != tables.mid("MTData2"):
                        continue
                    sample = self.assembler.add(self.decoder.decode(frame.payload), time.time())
                    if sample is None:
                        continue
                    pacer.wait_for(sample.t_device)
                    sample.t_host = time.time()
                    pending.append(sample)
                    if len(pending) >= self.batch:
                        yield pending
                        pending = []
                if not chunk:
                    break
        if pending:
            yield pending


def read_foot_csv(path: str | pathlib.Path) -> np.ndarray:
    """The (N, 7) array of a foot-walk CSV; ReplayError naming the problem otherwise."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ReplayError(f"replay file not found: {path}")
    with open(path) as csv:
        header = csv.readline().strip().split(",")
        if header != CSV_HEADER:
            raise ReplayError(f"{path}: header must be {','.join(CSV_HEADER)}, got {header}")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                data = np.loadtxt(csv, delimiter=",", ndmin=2)
        except ValueError as exc:
            raise ReplayError(f"{path}: {exc}") from exc
    if data.size == 0:
        raise ReplayError(f"{path}: no samples")
    if data.shape[1] != 7:
        raise ReplayError(f"{path}: rows need 7 columns, got {data.shape[1]}")
    if not np.all(np.isfinite(data)):
        row = int(np.argwhere(~np.isfinite(data))[0][0]) + 2
        raise ReplayError(f"{path}: line {row} has a value that is not a finite number")
    return data


class FootCsvReplay:
    """Samples of a foot-walk CSV: counter is the row number, device time the ``t`` column."""

    def __init__(self, path: str, speed: float | None = 1.0, batch: int = 1) -> None:
        self.path = path
        self.data = read_foot_csv(path)
        self.speed = speed
        self.batch = max(1, batch)
        self.samples = 0

    def device_name(self) -> str:
        """The file name, made key-safe."""
        return device_name_from_path(self.path)

    def batches(self, stop: Callable[[], bool] = lambda: False) -> Iterator[list[Sample]]:
        """The rows as samples in batches of ``batch``, paced, until the end or ``stop()``."""
        pacer = Pacer(self.speed, stop)
        pending: list[Sample] = []
        for index, row in enumerate(self.data):
            if stop():
                return
            pacer.wait_for(float(row[0]))
            pending.append(
                Sample(
                    counter=index,
                    sample_time_fine=round(row[0] * 10_000),
                    t_device=float(row[0]),
                    t_host=time.time(),
                    acc=(float(row[1]), float(row[2]), float(row[3])),
                    gyr=(float(row[4]), float(row[5]), float(row[6])),
                )
            )
            self.samples += 1
            if len(pending) >= self.batch:
                yield pending
                pending = []
        if pending:
            yield pending


def open_replay(
    path: str, speed: float | None = 1.0, batch: int = 1
) -> MTLogReplay | FootCsvReplay:
    """The replay source for a file: CSV by its ``.csv`` suffix, an MT byte log otherwise."""
    if path.lower().endswith(".csv"):
        return FootCsvReplay(path, speed, batch)
    return MTLogReplay(path, speed, batch)

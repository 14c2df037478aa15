"""The acquisition service: one device (serial, emulated or replayed) to ``imu`` and ``mag/raw``.

Live devices are configured through :class:`MTDriver`; when the port goes away the service
reconnects with a doubling backoff (0.1 s to 5 s) and configures the device again. Samples carry
the unwrapped SampleTimeFine and PacketCounter and the host receive time; counter gaps are
counted as ``lost_samples`` in the status.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass

import numpy as np
import serial

from common import keys, messages
from common.bus import BusSettings
from common.imu_payload import ImuEncoder
from common.limits import CATCH_UP_S, DEFAULT_LIMITS
from common.mt import commands, mtdata2, tables
from common.mt.mtdata2 import MTData2Decoder
from common.mt.output import default_output
from common.mt.samples import Sample, SampleAssembler
from services.acquisition import emulator
from services.acquisition.driver import MTDriver
from services.acquisition.replay import ReplayError, open_replay
from services.runtime import Service

PRECISIONS = {
    "float32": mtdata2.FLOAT32,
    "fp1220": mtdata2.FP1220,
    "fp1632": mtdata2.FP1632,
    "float64": mtdata2.FLOAT64,
}
MAX_INERTIAL_HZ = 400
MAX_MAG_HZ = 100
BACKOFF_MIN_S = 0.1
BACKOFF_MAX_S = 5.0


@dataclass(frozen=True)
class AcquisitionSettings:
    """What `magstep acquire` is asked to do (see its flags for each field's meaning)."""

    device: str
    name: str | None = None
    rate: int = 100
    inertial_rate: int | None = None
    precision: str = "float32"
    deltas: bool = False
    output: str | None = None
    baud: int = tables.DEFAULT_BAUD
    baud_search: bool = True
    block: int = 1
    speed: float = 1.0
    fast: bool = False
    exit_after_replay: bool = False
    wait_subscriber_s: float = 0.0
    scenario: str = emulator.SCENARIOS[0]
    devices: int = 1
    faults: emulator.Faults | None = None


EMULATED_WALKS = ("calibrate_and_walk", "walk_rectangle", "walk_figure_eight", "walk_straight")
"""The scenarios the emulated devices after the first walk in turn (each with its own seed)."""
FIRST_DEVICE_ID = 0x077005A1
MAX_EMULATED_DEVICES = 256


def emulated_device(settings: AcquisitionSettings, index: int) -> emulator.EmulatedMTi:
    """The ``index``-th emulated MTi: DeviceID FIRST_DEVICE_ID + index, the scenario asked for
    (the first) or the next of EMULATED_WALKS, seeded by its index."""
    scenario = settings.scenario if index == 0 else EMULATED_WALKS[index % len(EMULATED_WALKS)]
    return emulator.EmulatedMTi(
        emulator.MotionSettings(scenario=scenario, seed=index),
        emulator.DeviceIdentity(device_id=FIRST_DEVICE_ID + index),
        baud=settings.baud,
    )


def validate_rate(rate_hz: int, maximum: int, what: str) -> int:
    """A rate the MTi accepts: a divisor of its 2000 Hz base rate, at most ``maximum``."""
    if not 1 <= rate_hz <= maximum or 2000 % rate_hz:
        raise ValueError(f"{what} {rate_hz} Hz: must divide 2000 Hz and be at most {maximum} Hz")
    return rate_hz


def _time_columns(device: str, samples: list[Sample]) -> dict[str, object]:
    """Device, device time, unwrapped counter and host time: the columns every block carries."""
    return {
        "device": device,
        "t_device": np.array([s.t_device for s in samples]),
        "counter": np.array([s.counter for s in samples], dtype=np.int64),
        "t_host": np.array([s.t_host for s in samples]),
    }


def _optional_column(
    samples: list[Sample], name: str, dtype: type | None = None
) -> np.ndarray | None:
    """The column of an optional sample field, or None unless every sample has it."""
    values = [getattr(s, name) for s in samples]
    if any(v is None for v in values):
        return None
    return np.array(values, dtype=dtype)


def backlog_blocks(
    samples: list[Sample], block: int = 1, span_s: float = CATCH_UP_S
) -> list[list[Sample]]:
    """What one serial read returned, as the live blocks to publish: each of at least ``block``
    samples (but the last), and beyond that spanning less than ``span_s`` of device time, so
    that the backlog of a stall goes as blocks of CATCH_UP_S and not as one; never more than
    the largest imu block a service accepts."""
    most = max(1, DEFAULT_LIMITS.max_block["imu"])
    out: list[list[Sample]] = []
    chunk: list[Sample] = []
    for sample in samples:
        if chunk and (
            len(chunk) >= most
            or (len(chunk) >= block and sample.t_device - chunk[0].t_device >= span_s - 1e-6)
        ):
            out.append(chunk)
            chunk = []
        chunk.append(sample)
    if chunk:
        out.append(chunk)
    return out


def blocks(
    device: str, samples: list[Sample]
) -> tuple[messages.ImuBlock | None, messages.MagBlock | None]:
    """The ``imu`` and ``mag/raw`` blocks of a batch of samples (None when a block is empty)."""
    inertial = [s for s in samples if s.acc is not None and s.gyr is not None]
    magnetic = [s for s in samples if s.mag is not None]
    imu = mag = None
    if inertial:
        imu = messages.ImuBlock(
            **_time_columns(device, inertial),
            acc=np.array([s.acc for s in inertial]),
            gyr=np.array([s.gyr for s in inertial]),
            delta_v=_optional_column(inertial, "delta_v"),
            delta_q=_optional_column(inertial, "delta_q"),
            status=_optional_column(inertial, "status", np.int64),
        )
    if magnetic:
        mag = mag_block(device, magnetic)
    return imu, mag


def mag_block(device: str, magnetic: list[Sample]) -> messages.MagBlock:
    """The ``mag/raw`` block of samples that each have a magnetometer reading."""
    return messages.MagBlock(
        **_time_columns(device, magnetic),
        magnetic_field=np.array([s.mag for s in magnetic]),
        unit="normalised",
    )


class Acquisition:
    """The service's work: read samples from the source, publish them, keep the counters."""

    def __init__(
        self, service: Service, settings: AcquisitionSettings, details: bool = True
    ) -> None:
        self.service = service
        self.settings = settings
        self.name: str | None = settings.name and keys.validate_name(settings.name, "device name")
        self._publishers: dict[str, object] = {}
        self._imu_encoder: ImuEncoder | None = None
        self.info: dict[str, object] = {"source": settings.device}
        if details:
            service.add_details(lambda: dict(self.info))
        self._assembler_counts = dict.fromkeys(
            ("lost_samples", "duplicates", "resets", "unknown_items", "malformed_items"), 0
        )

    def _ensure_publishers(self) -> None:
        if not self._publishers and self.name is not None:
            ns = self.service.namespace
            self._publishers["imu"] = self.service.publisher(keys.imu(ns, self.name))
            self._publishers["mag"] = self.service.publisher(keys.mag_raw(ns, self.name))
            self._imu_encoder = ImuEncoder(self.name)
            self.info["device"] = self.name

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        """Wait until someone subscribes to ``imu`` or ``mag/raw`` (at most ``timeout_s``)."""
        self._ensure_publishers()
        deadline = time.monotonic() + timeout_s
        while not self.service.stopping.is_set():
            if any(p.zenoh_publisher.matching_status.matching for p in self._publishers.values()):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.05)
        return False

    def _publish(self, samples: list[Sample]) -> None:
        if not samples or self.name is None:
            return
        self._ensure_publishers()
        if len(samples) == 1 and self._publish_lone(samples[0]):
            return
        try:
            imu, mag = blocks(self.name, samples)
        except (ValueError, messages.PayloadError) as exc:
            self.service.count("rejected", len(samples))
            self.service.log.warning("samples_rejected n=%d reason=%s", len(samples), exc)
            return
        for kind, block in (("imu", imu), ("mag", mag)):
            if block is None:
                continue
            try:
                self._publishers[kind].put(block)
            except messages.PayloadError as exc:
                self._rejected(kind, len(block), exc)
        self.service.count("samples", len(samples))

    def _rejected(self, kind: str, samples: int, exc: Exception) -> None:
        """Count and log a message of ``kind`` (imu or mag) that could not be published."""
        self.service.count("rejected", samples)
        self.service.log.warning("block_rejected kind=%s reason=%s", kind, exc)

    def _publish_lone(self, sample: Sample) -> bool:
        """Publish a sample that is a message of its own, its imu payload packed directly
        (common.imu_payload, the same bytes as its one-sample block) and its magnetometer
        field, if any, as a block; False, with nothing published, for a sample the packed
        payload does not cover (no acc or gyr, or DeltaV/DeltaQ)."""
        if (
            sample.acc is None
            or sample.gyr is None
            or sample.delta_v is not None
            or sample.delta_q is not None
        ):
            return False
        assert self._imu_encoder is not None and self.name is not None
        try:
            payload = self._imu_encoder.encode(sample.t_device, sample.counter, sample.t_host,
                                               sample.acc, sample.gyr, sample.status)  # fmt: skip
        except (ValueError, TypeError, OverflowError, messages.PayloadError) as exc:
            self._rejected("imu", 1, exc)
        else:
            self._publishers["imu"].put(payload, sample.counter)
        if sample.mag is not None:
            try:
                self._publishers["mag"].put(mag_block(self.name, [sample]))
            except (ValueError, TypeError, messages.PayloadError) as exc:
                self._rejected("mag", 1, exc)
        self.service.count("samples", 1)
        return True

    def _publish_live(self, samples: list[Sample]) -> None:
        for block in backlog_blocks(samples, self.settings.block):
            self._publish(block)

    def _count_assembler(self, assembler: SampleAssembler, decoder: MTData2Decoder) -> None:
        for counter in self._assembler_counts:
            source = decoder if counter.endswith("_items") else assembler
            value = getattr(source, counter)
            delta = value - self._assembler_counts[counter]
            if delta:
                self.service.count(counter, delta)
                self._assembler_counts[counter] = value

    # live ------------------------------------------------------------------------------
    def output_configuration(self) -> list:
        """The output configuration asked for: ``--output``, else the defaults with ``--rate``,
        ``--inertial-rate``, ``--precision`` and ``--deltas``."""
        if self.settings.output:
            settings = commands.parse_output_spec(self.settings.output)
            names = [mtdata2.SPEC_BY_TYPE[s.identifier & mtdata2.TYPE_MASK].name for s in settings]
            for required in ("SampleTimeFine", "PacketCounter"):
                if required not in names:
                    settings.insert(0, commands.OutputSetting(mtdata2.xdi(required), 0xFFFF))
            for setting in settings:
                if setting.rate_hz != commands.RATE_MAX:
                    validate_rate(setting.rate_hz, MAX_INERTIAL_HZ, str(setting))
            return settings
        precision = PRECISIONS[self.settings.precision]
        rate = validate_rate(self.settings.rate, MAX_MAG_HZ, "--rate")
        inertial = validate_rate(
            self.settings.inertial_rate or rate, MAX_INERTIAL_HZ, "--inertial-rate"
        )
        return default_output(rate, inertial, precision, deltas=self.settings.deltas)

    def run_live(self, device: str) -> None:
        """Configure the device and publish its samples until stopped, reconnecting when the
        port goes away (backoff BACKOFF_MIN_S doubling to BACKOFF_MAX_S)."""
        driver = MTDriver(
            device,
            baud=self.settings.baud,
            output=self.output_configuration(),
            find_baud=self.settings.baud_search,
        )
        assembler = SampleAssembler()
        decoder = MTData2Decoder()
        stopping = self.service.stopping
        backoff = BACKOFF_MIN_S
        connections = 0
        bad_frames_before = 0
        pending: list[Sample] = []
        connected = False
        while not stopping.is_set():
            try:
                info = driver.start()
                connected = True
                bad_frames_before = driver.parser.bad_frames
                connections += 1
                if connections > 1:
                    self.service.count("reconnects")
                backoff = BACKOFF_MIN_S
                if self.name is None:
                    self.name = info.name
                self.info.update(
                    device_id=info.name, product_code=info.product_code, firmware=info.firmware,
                    baud=info.baud, state="measurement",
                    output=[str(s) for s in driver.output],
                )  # fmt: skip
                self.service.log.info("measuring device=%s url=%s", self.name, driver.url)
                while not stopping.is_set():
                    frames = driver.read_data()
                    t_host = time.time()
                    for frame in frames:
                        sample = assembler.add(decoder.decode(frame.payload), t_host)
                        if sample is not None:
                            pending.append(sample)
                    if pending and (len(pending) >= self.settings.block or not frames):
                        self._publish_live(pending)
                        pending = []
                    self._count_assembler(assembler, decoder)
                    bad = driver.parser.bad_frames
                    if bad != bad_frames_before:
                        self.service.count("bad_frames", bad - bad_frames_before)
                        bad_frames_before = bad
            except (serial.SerialException, OSError, ConnectionError, tables.MTDeviceError) as exc:
                self._publish_live(pending)
                pending = []
                self.info["state"] = "disconnected"
                self.service.count("disconnects" if connected else "failed_connects")
                connected = False
                self.service.log.warning(
                    "device_lost url=%s reason=%s retry_s=%.1f", driver.url, exc, backoff
                )
                driver.close()
                bad_frames_before = 0
                stopping.wait(backoff)
                backoff = min(backoff * 2, BACKOFF_MAX_S)
        self._publish_live(pending)
        driver.close()

    # replay ----------------------------------------------------------------------------
    def run_replay(self, path: str) -> None:
        """Publish the samples of a replay file, paced by ``--speed`` or as fast as possible."""
        speed = None if self.settings.fast else self.settings.speed
        batch = self.settings.block if not self.settings.fast else max(self.settings.block, 1000)
        source = open_replay(path, speed, batch)
        if self.name is None:
            self.name = source.device_name()
        if self.settings.wait_subscriber_s > 0 and not self.wait_for_subscribers(
            self.settings.wait_subscriber_s
        ):
            self.service.log.warning("no_subscriber waited_s=%.1f", self.settings.wait_subscriber_s)
        self.info.update(state="replaying", file=path)
        assembler = getattr(source, "assembler", None)
        decoder = getattr(source, "decoder", None)
        for samples in source.batches(self.service.stopping.is_set):
            self._publish(samples)
            if assembler is not None:
                self._count_assembler(assembler, decoder)
        self.info["state"] = "finished"
        self.service.log.info("replay_finished file=%s samples=%s", path, self.service.counters())


def _start_embedded_emulator(
    service: Service, settings: AcquisitionSettings, index: int = 0
) -> tuple[str, threading.Thread]:
    directory = tempfile.mkdtemp(prefix="magstep-emulated-")
    service.add_closer(lambda: shutil.rmtree(directory, ignore_errors=True))
    link = os.path.join(directory, "mti")
    faults = settings.faults
    if faults is not None and index:
        faults = dataclasses.replace(faults, seed=faults.seed + index)
    pty = emulator.PtyLink(emulated_device(settings, index), link, faults)
    thread = threading.Thread(
        target=pty.run, args=(service.stopping.is_set,), name=f"emulator-{index}", daemon=True
    )
    thread.start()
    deadline = time.monotonic() + 5.0
    while not os.path.exists(link) and time.monotonic() < deadline:
        time.sleep(0.01)
    return link, thread


def _run_emulated_devices(service: Service, settings: AcquisitionSettings) -> None:
    """N emulated MTis, each on its own pty read by its own thread; status lists them all."""
    acquisitions: list[Acquisition] = []
    threads = []
    service.add_details(
        lambda: {"devices": {a.name or f"#{i}": dict(a.info) for i, a in enumerate(acquisitions)}}
    )
    for index in range(settings.devices):
        link, emulator_thread = _start_embedded_emulator(service, settings, index)
        acquisition = Acquisition(service, settings, details=False)
        acquisitions.append(acquisition)
        reader = threading.Thread(
            target=acquisition.run_live, args=(link,), name=f"acquire-{index}", daemon=True
        )
        reader.start()
        threads += [emulator_thread, reader]
    service.log.info("emulating devices=%d", settings.devices)
    service.wait()
    for thread in threads:
        thread.join(timeout=2.0)


def run(settings: AcquisitionSettings, bus: BusSettings, instance: str | None = None) -> int:
    """`magstep acquire`: the exit status."""
    service = Service("acquisition", bus, instance=instance)
    acquisition = Acquisition(service, settings)
    if settings.device.startswith("replay:"):
        try:
            open_replay(settings.device[len("replay:") :], None, 1)
        except ReplayError as exc:
            service.log.error("replay_unreadable reason=%s", exc)
            return 2
    else:
        try:
            acquisition.output_configuration()
            if not 1 <= settings.devices <= MAX_EMULATED_DEVICES:
                raise ValueError(f"--devices must be 1 to {MAX_EMULATED_DEVICES}")
            if settings.devices > 1 and (settings.device != "emulate" or settings.name):
                raise ValueError("--devices N (N > 1) needs --device emulate and no --name")
        except ValueError as exc:
            service.log.error("bad_arguments reason=%s", exc)
            return 2
    with service:
        if settings.device.startswith("replay:"):
            acquisition.run_replay(settings.device[len("replay:") :])
            if not settings.exit_after_replay:
                service.wait()
        elif settings.device == "emulate" and settings.devices > 1:
            _run_emulated_devices(service, settings)
        elif settings.device == "emulate":
            link, thread = _start_embedded_emulator(service, settings)
            acquisition.run_live(link)
            thread.join(timeout=2.0)
        else:
            acquisition.run_live(settings.device)
    return 0

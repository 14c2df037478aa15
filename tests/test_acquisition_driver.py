"""The pyserial driver against the emulated MTi on a real pty (emulator in a thread)."""

from __future__ import annotations

import os
import time

import pytest
from conftest import RunningEmulator, wait_until

from common.mt import commands, mtdata2, tables
from common.mt.frame import Frame, encode_frame
from common.mt.mtdata2 import MTData2Decoder
from common.mt.output import default_output
from common.mt.samples import SampleAssembler
from services.acquisition import emulator
from services.acquisition.driver import DeviceNotResponding, MalformedReply, MTDriver, port_url
from services.acquisition.emulator.device import WAKEUP_WINDOW_S


@pytest.fixture
def make_emulator(tmp_path):
    running = []

    def make(baud=115200, faults=None, scenario="calibration", **kwargs):
        link = str(tmp_path / f"mti{len(running)}")
        device = emulator.EmulatedMTi(
            emulator.MotionSettings(scenario=scenario, noise=False), baud=baud, **kwargs
        )
        running.append(RunningEmulator(link, device, faults))
        return link, running[-1]

    yield make
    for item in running:
        item.close()


def collect(driver: MTDriver, count: int, limit_s: float = 30.0) -> list:
    frames = []
    deadline = time.monotonic() + limit_s
    while len(frames) < count and time.monotonic() < deadline:
        frames += driver.read_data()
    return frames


def test_configures_while_streaming_and_reads_identity(make_emulator):
    link, emu = make_emulator()
    assert wait_until(lambda: emu.device.state == "measurement", 10)
    assert wait_until(lambda: emu.device.packets > 10, 10)
    driver = MTDriver(f"serial://{link}")
    try:
        info = driver.start()
        assert info.name == "077005A1" and info.product_code == "MTi-G-710-2A8G4"
        assert info.firmware.startswith("1.7.2") and info.baud == 115200
        assert emu.device.output == driver.output == default_output()
        decoder = MTData2Decoder()
        items = [decoder.decode(f.payload) for f in collect(driver, 20)]
        assert len(items) >= 20
        assert all(
            set(i) == {"PacketCounter", "SampleTimeFine", "Acceleration", "RateOfTurn",
                       "MagneticField", "StatusWord"} for i in items
        )  # fmt: skip
    finally:
        driver.close()


def test_inertial_rate_above_magnetometer_rate_and_fixed_point(make_emulator):
    link, emu = make_emulator()
    output = default_output(100, 400, mtdata2.FP1632)
    driver = MTDriver(link, output=output)
    try:
        driver.start()
        assert emu.device.rate_hz == 400
        decoder = MTData2Decoder()
        packets = [decoder.items(f.payload) for f in collect(driver, 40)]
        counters = [next(i.value for i in p if i.name == "PacketCounter") for p in packets]
        with_mag = [c for c, p in zip(counters, packets, strict=True)
                    if any(i.name == "MagneticField" for i in p)]  # fmt: skip
        assert all(any(i.name == "Acceleration" for i in p) for p in packets)
        assert with_mag and all(
            (b - a) % 4 == 0 for a, b in zip(with_mag, with_mag[1:], strict=False)
        )
        acc = next(i for i in packets[0] if i.name == "Acceleration")
        assert acc.precision == "Fp1632"
        motion = emu.device.motion
        expected = motion.value("Acceleration", counters[0])
        assert acc.value == pytest.approx(expected, abs=2**-32)
    finally:
        driver.close()


def test_finds_the_baud_rate(make_emulator):
    link, emu = make_emulator(baud=460800)
    driver = MTDriver(link, baud=115200)
    try:
        info = driver.connect()
        assert info.baud == 460800 == driver.baud
    finally:
        driver.close()
    driver = MTDriver(link, baud=115200, find_baud=False)
    try:
        with pytest.raises(DeviceNotResponding):
            driver.connect()
    finally:
        driver.close()


def test_set_baudrate_and_reset_with_wakeup(make_emulator):
    link, emu = make_emulator()
    driver = MTDriver(link)
    try:
        driver.connect()
        driver.set_baudrate(921600)
        assert emu.device.baud == 921600 and driver.baud == 921600
        assert commands.decode_device_id(driver.transact("ReqDID").payload) == 0x077005A1
        driver.transact("Reset")
        driver.transact("ReqDID")
        time.sleep(WAKEUP_WINDOW_S + 0.3)
        assert emu.device.state == "config"
    finally:
        driver.close()


def test_device_errors_are_clear_exceptions(make_emulator):
    link, emu = make_emulator()
    driver = MTDriver(link)
    try:
        driver.connect()
        bad = [commands.OutputSetting(mtdata2.xdi("Acceleration"), 7)]
        with pytest.raises(tables.MTDeviceError) as error:
            driver.configure(bad)
        assert error.value.code == 33 and "parameter" in str(error.value)
        with pytest.raises(tables.MTDeviceError):
            driver.transact("SetBaudrate", b"\x77")
        driver.start_measurement()
        with pytest.raises(tables.MTDeviceError) as error:
            driver.transact("GoToMeasurement")
        assert error.value.code == 4
    finally:
        driver.close()


def test_faults_cost_only_damaged_frames_and_gaps_are_counted(make_emulator):
    faults = emulator.Faults(drop_byte_probability=0.05, corrupt_checksum_probability=0.05)
    link, emu = make_emulator(faults=faults)
    driver = MTDriver(link)
    try:
        driver.start()
        assembler = SampleAssembler()
        decoder = MTData2Decoder()
        samples = []
        for frame in collect(driver, 300):
            sample = assembler.add(decoder.decode(frame.payload), time.time())
            if sample is not None:
                samples.append(sample)
        assert len(samples) >= 300
        assert driver.parser.bad_frames > 0
        counters = [s.counter for s in samples]
        gaps = sum(b - a - 1 for a, b in zip(counters, counters[1:], strict=False))
        assert gaps > 0 and assembler.lost_samples == gaps
        motion = emu.device.motion
        for sample in samples:
            expected = motion.value("RateOfTurn", sample.counter)
            assert sample.gyr == pytest.approx(expected, rel=1e-6, abs=1e-6)
    finally:
        driver.close()


def test_port_url_forms():
    assert port_url("serial:///dev/ttyUSB0") == "/dev/ttyUSB0"
    assert port_url("socket://localhost:7000") == "socket://localhost:7000"
    assert port_url("/dev/ttyS1") == "/dev/ttyS1"


def test_no_device_on_a_loop_url_is_a_clear_error():
    driver = MTDriver("loop://", find_baud=False, reply_timeout_s=0.05)
    try:
        with pytest.raises(DeviceNotResponding, match="GoToConfigAck"):
            driver.connect()
    finally:
        driver.close()


def test_a_serial_line_with_no_device_on_it_is_a_clear_error():
    """A pseudo-terminal nobody serves (a cable with no MTi at its end): nothing answers the
    GoToConfig, and connect says so instead of hanging."""
    master, slave = os.openpty()
    driver = MTDriver(os.ttyname(slave), find_baud=False, reply_timeout_s=0.05)
    try:
        with pytest.raises(DeviceNotResponding, match="GoToConfigAck"):
            driver.connect()
    finally:
        driver.close()
        os.close(slave)
        os.close(master)


class ShortDeviceIdMTi(emulator.EmulatedMTi):
    """An MTi whose DeviceID reply is three bytes long."""

    def handle(self, frame: Frame, now: float) -> list[bytes]:
        if frame.mid == tables.mid("ReqDID"):
            return [encode_frame(tables.mid("DeviceID"), b"\x07\x70\x05")]
        return super().handle(frame, now)


def test_malformed_reply_is_a_clear_connection_error(tmp_path):
    link = str(tmp_path / "mti")
    device = ShortDeviceIdMTi(emulator.MotionSettings(scenario="calibration", noise=False))
    running = RunningEmulator(link, device)
    driver = MTDriver(link)
    try:
        with pytest.raises(MalformedReply, match="malformed DeviceID from .*: .*3 bytes") as error:
            driver.connect()
        assert isinstance(error.value, ConnectionError)  # the service reconnects, not dies
    finally:
        driver.close()
        running.close()

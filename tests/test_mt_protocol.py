"""MT protocol: framing, MTData2 tables, decoder and encoder, against real captures."""

from __future__ import annotations

import datetime
import itertools
import math
import random
import struct

import pytest
from conftest import shared_data_path
from mt_golden import (
    PVT_FIELDS,
    SAT_FIELDS,
    parse_mtmanager_info,
    read_mti300_packets,
    read_output_golden,
    read_outputconfig_golden,
    utc_from_iso,
)

from common.mt import commands, mtdata2, tables
from common.mt.frame import FrameParser, checksum, encode_frame
from common.mt.mtdata2 import (
    COORDINATES,
    DATA_IDENTIFIERS,
    FIXED,
    PRECISIONS,
    REAL,
    SATINFO,
    MTData2Decoder,
    encode_item,
    encode_mtdata2,
)

CAPTURES = ("mtig710-float32-imu", "mtig710-float32-mag")


def parse_all(data: bytes, chunk: int | None = None) -> tuple[list, FrameParser]:
    parser = FrameParser()
    frames = []
    if chunk is None:
        frames += parser.feed(data)
    else:
        for i in range(0, len(data), chunk):
            frames += parser.feed(data[i : i + chunk])
    frames += parser.finish()
    return frames, parser


def check_golden_item(item: mtdata2.DataItem, golden: tuple) -> None:
    name, coordinates, precision, lines = golden
    assert item.name == name
    if coordinates is not None:
        assert item.coordinates == coordinates
    if precision is not None:
        assert item.precision == precision
    value = item.value
    if name == "UtcTime":
        expected = utc_from_iso(lines[0])
        got = datetime.datetime(
            value["year"], value["month"], value["day"], value["hour"], value["minute"],
            value["second"], value["ns"] // 1000, tzinfo=datetime.UTC,
        )  # fmt: skip
        assert got == expected
    elif name == "StatusWord":
        assert value == int(lines[0], 2)
    elif name == "GnssPvtData":
        fields = dict(line.split(":") for line in lines)
        assert {PVT_FIELDS[k]: int(v) for k, v in fields.items()} == value
    elif name == "GnssSatInfo":
        fields = dict(line.split(":") for line in lines)
        for key, text in fields.items():
            assert value[SAT_FIELDS[key]] == int(text)
        assert len(value["satellites"]) == value["numSvs"]
    elif isinstance(value, tuple):
        assert list(value) == [float(line.split(":")[1]) for line in lines]
    elif isinstance(value, float):
        assert value == float(lines[0])
    else:
        assert value == int(lines[0])


@pytest.mark.data
@pytest.mark.parametrize("capture", CAPTURES)
def test_capture_decodes_to_golden_values(capture):
    data = shared_data_path(f"xsens/{capture}/output.bin").read_bytes()
    golden = read_output_golden(shared_data_path(f"xsens/{capture}/output.golden"))
    frames, parser = parse_all(data)
    assert parser.bad_frames == 0 and parser.skipped_bytes == 0
    assert len(frames) == len(golden) == 100
    decoder = MTData2Decoder()
    compared = 0
    for frame, golden_items in zip(frames, golden, strict=True):
        assert frame.mid == tables.mid("MTData2")
        items = decoder.items(frame.payload)
        assert [i.name for i in items] == [g[0] for g in golden_items]
        for item, golden_item in zip(items, golden_items, strict=True):
            check_golden_item(item, golden_item)
            compared += 1
        fast = decoder.decode(frame.payload)
        assert fast == {i.name: i.value for i in items}
    assert decoder.unknown_items == 0 and decoder.malformed_items == 0
    assert compared > 900


@pytest.mark.data
@pytest.mark.parametrize("capture", CAPTURES)
def test_capture_chunked_one_byte_gives_same_frames(capture):
    data = shared_data_path(f"xsens/{capture}/output.bin").read_bytes()
    whole, _ = parse_all(data)
    bytewise, parser = parse_all(data, chunk=1)
    assert whole == bytewise
    assert parser.bad_frames == 0


@pytest.mark.data
@pytest.mark.parametrize("capture", CAPTURES)
def test_output_configuration_decodes_to_golden(capture):
    payload = shared_data_path(f"xsens/{capture}/outputconfig.bin").read_bytes()
    golden = read_outputconfig_golden(shared_data_path(f"xsens/{capture}/outputconfig.golden"))
    settings = commands.decode_output_configuration(payload)
    assert len(settings) == len(golden)
    for setting, (name, coordinates, rate) in zip(settings, golden, strict=True):
        spec = mtdata2.SPEC_BY_TYPE[setting.identifier & mtdata2.TYPE_MASK]
        assert spec.name == name
        if coordinates:
            assert COORDINATES[setting.identifier & mtdata2.COORDINATES_MASK] == coordinates
        assert setting.rate_hz == rate
    assert commands.encode_output_configuration(settings) == payload


@pytest.mark.data
def test_mti300_payloads_match_mt_manager_values():
    packets = read_mti300_packets(shared_data_path("xsens/mti300-mtmanager-packets.md"))
    assert len(packets) == 6
    decoder = MTData2Decoder()
    for payload, info in packets:
        expected = parse_mtmanager_info(info)
        got = decoder.decode(payload)
        assert set(got) == set(expected)
        for name, value in expected.items():
            if name == "StatusWord":
                assert got[name] == int(value, 2)
            elif isinstance(value, list):
                assert got[name] == pytest.approx(value, abs=6e-9, rel=1e-7)
            else:
                assert got[name] == pytest.approx(value, abs=1e-8)
    assert decoder.unknown_items == 0


def test_mti300_configuration_message_checksums():
    """Bytes written by MT Manager in the MTi-300 session (GoToConfig, SetOutputConfiguration)."""
    go_to_config = bytes.fromhex("FAFF3000D1")
    assert go_to_config == commands.request("GoToConfig")
    config = bytes.fromhex(
        "10 20 FF FF 10 60 FF FF 20 10 01 90 40 20 01 90 40 10 01 90 40 30 01 90 80 20 01 90"
        " 80 30 01 90 C0 20 00 64 08 10 00 0A 30 10 00 32 E0 20 FF FF"
    )
    frame = commands.request("SetOutputConfiguration", config)
    assert frame[-1] == 0x99
    settings = commands.decode_output_configuration(config)
    assert [str(s) for s in settings][2] == "Quaternion|Float32|ENU@400 Hz"
    assert commands.request("GoToMeasurement") == bytes.fromhex("FAFF1000F1")
    assert commands.request("ReqFWRev") == bytes.fromhex("FAFF1200EF")


def sample_value(spec: mtdata2.DataSpec, precision: int, rng: random.Random):
    """A value exactly representable in ``precision`` (decoding must give it back unchanged)."""
    if spec.kind == REAL:
        if precision == mtdata2.FLOAT32:
            values = [struct.unpack(">f", struct.pack(">f", rng.uniform(-1e3, 1e3)))[0]]
        elif precision == mtdata2.FP1220:
            values = [rng.randrange(-(1 << 31), 1 << 31) / (1 << 20)]
        elif precision == mtdata2.FP1632:
            values = [rng.randrange(-(1 << 47), 1 << 47) / (1 << 32)]
        else:
            values = [rng.uniform(-1e6, 1e6)]
        values = [values[0] * (k + 1) / spec.count for k in range(spec.count)]
        values = (
            [struct.unpack(">f", struct.pack(">f", v))[0] for v in values]
            if (precision == mtdata2.FLOAT32)
            else values
        )
        if precision == mtdata2.FP1220:
            values = [round(v * (1 << 20)) / (1 << 20) for v in values]
        if precision == mtdata2.FP1632:
            values = [round(v * (1 << 32)) / (1 << 32) for v in values]
        return values[0] if spec.count == 1 else tuple(values)
    if spec.kind == FIXED:
        fields = []
        for code in spec.fmt:
            lo, hi = {
                "B": (0, 255), "b": (-128, 127), "H": (0, 65535), "h": (-32768, 32767),
                "I": (0, 2**32 - 1), "i": (-(2**31), 2**31 - 1),
            }[code]  # fmt: skip
            fields.append(rng.randint(lo, hi))
        if len(spec.fields) == 1:
            return fields[0]
        return dict(zip(spec.fields, fields, strict=True))
    satellites = [
        {"gnssId": rng.randint(0, 6), "svId": rng.randint(1, 200), "cno": rng.randint(0, 60),
         "flags": rng.randint(0, 255)}
        for _ in range(rng.randint(0, 40))
    ]  # fmt: skip
    return {"iTOW": rng.randint(0, 2**32 - 1), "numSvs": len(satellites), "res1": 0, "res2": 0,
            "res3": 0, "satellites": satellites}  # fmt: skip


def all_identifiers():
    for spec in DATA_IDENTIFIERS:
        if spec.kind == REAL:
            for precision, coordinates in itertools.product(PRECISIONS, COORDINATES):
                yield spec, spec.type_id | precision | coordinates
        else:
            yield spec, spec.type_id


@pytest.mark.parametrize(
    ("spec", "identifier"),
    list(all_identifiers()),
    ids=lambda v: mtdata2.describe(v) if isinstance(v, int) else "",
)
def test_round_trip_every_identifier(spec, identifier):
    rng = random.Random(identifier)
    decoder = MTData2Decoder()
    for _ in range(20):
        value = sample_value(spec, identifier & mtdata2.PRECISION_MASK, rng)
        payload = encode_mtdata2([(0x1020, 7), (identifier, value)])
        items = decoder.items(payload)
        assert [(i.identifier, i.name) for i in items] == [(0x1020, "PacketCounter"),
                                                           (identifier, spec.name)]  # fmt: skip
        got = items[1].value
        if spec.kind == REAL and spec.count == 1:
            assert isinstance(got, float)
        assert got == value
        # the first decode compiles this layout, the second takes the compiled path
        assert decoder.decode(payload) == {"PacketCounter": 7, spec.name: value}
        assert decoder.decode(payload) == {"PacketCounter": 7, spec.name: value}
    assert decoder.unknown_items == decoder.malformed_items == 0


def test_table_is_consistent():
    names = [spec.name for spec in DATA_IDENTIFIERS]
    ids = [spec.type_id for spec in DATA_IDENTIFIERS]
    assert len(set(names)) == len(names) and len(set(ids)) == len(ids)
    assert all(i & 0x000F == 0 for i in ids)
    expected = {
        "PacketCounter": 0x1020, "SampleTimeFine": 0x1060, "SampleTimeCoarse": 0x1070,
        "UtcTime": 0x1010, "Quaternion": 0x2010, "RotationMatrix": 0x2020, "EulerAngles": 0x2030,
        "BaroPressure": 0x3010, "DeltaV": 0x4010, "Acceleration": 0x4020,
        "FreeAcceleration": 0x4030, "AccelerationHR": 0x4040, "AltitudeEllipsoid": 0x5020,
        "PositionEcef": 0x5030, "LatLon": 0x5040, "GnssPvtData": 0x7010, "GnssSatInfo": 0x7020,
        "RateOfTurn": 0x8020, "DeltaQ": 0x8030, "RateOfTurnHR": 0x8040, "MagneticField": 0xC020,
        "VelocityXYZ": 0xD010, "StatusByte": 0xE010, "StatusWord": 0xE020, "Temperature": 0x0810,
        "AnalogIn1": 0xB010,
    }  # fmt: skip
    for name, type_id in expected.items():
        assert mtdata2.SPEC_BY_NAME[name].type_id == type_id
    assert any(spec.kind == SATINFO for spec in DATA_IDENTIFIERS)


def test_fixed_point_encodings_are_the_documented_bit_patterns():
    fp1220 = encode_item(mtdata2.xdi("Temperature", mtdata2.FP1220), 1.5)
    assert fp1220[3:] == struct.pack(">i", 3 << 19)
    fp1632 = encode_item(mtdata2.xdi("Temperature", mtdata2.FP1632), -1.25)
    assert fp1632[3:] == struct.pack(">Ih", 0xC0000000, -2)
    with pytest.raises(ValueError):
        encode_item(mtdata2.xdi("Temperature", mtdata2.FP1220), 4096.0)
    with pytest.raises(ValueError):
        encode_item(mtdata2.xdi("Temperature", mtdata2.FP1632), math.nan)


def test_unknown_and_malformed_items_are_skipped_and_counted():
    acc = (mtdata2.xdi("Acceleration"), (1.0, 2.0, 3.0))
    unknown = struct.pack(">HB", 0x9990, 5) + b"\x01\x02\x03\x04\x05"
    payload = encode_mtdata2([(0x1020, 1)]) + unknown + encode_mtdata2([acc])
    decoder = MTData2Decoder()
    for _ in range(3):
        assert decoder.decode(payload) == {"PacketCounter": 1, "Acceleration": (1.0, 2.0, 3.0)}
    assert decoder.unknown_items == 3 and decoder.unknown_identifiers[0x9990] == 3
    wrong_size = struct.pack(">HB", 0x4020, 8) + bytes(8)
    assert decoder.decode(wrong_size + encode_mtdata2([(0x1020, 9)])) == {"PacketCounter": 9}
    assert decoder.malformed_items == 1
    assert decoder.decode(encode_mtdata2([(0x1020, 9)]) + b"\x40\x20\x0c\x00") == {
        "PacketCounter": 9
    }
    assert decoder.decode(b"\x10") == {}
    assert decoder.malformed_items == 3


def frames_of(n: int, rng: random.Random) -> list[bytes]:
    out = []
    for k in range(n):
        payload = encode_mtdata2(
            [(0x1020, k & 0xFFFF), (0x1060, k * 100), (mtdata2.xdi("Acceleration"),
             (rng.random(), rng.random(), 9.8))]
        )  # fmt: skip
        out.append(encode_frame(0x36, payload))
    return out


def test_extended_length_frames():
    rng = random.Random(1)
    big = bytes(rng.randrange(256) for _ in range(1320))
    frame = encode_frame(0x91, big)
    assert frame[3] == 0xFF and frame[4:6] == (1320).to_bytes(2, "big")
    assert sum(frame[1:]) % 256 == 0
    exactly_255 = encode_frame(0x91, bytes(255))
    assert exactly_255[3] == 0xFF and len(exactly_255) == 255 + 7
    small = frames_of(3, rng)
    stream = small[0] + frame + small[1] + exactly_255 + small[2]
    for chunk in (None, 1, 7):
        frames, parser = parse_all(stream, chunk)
        assert [f.mid for f in frames] == [0x36, 0x91, 0x36, 0x91, 0x36]
        assert frames[1].payload == big and frames[3].payload == bytes(255)
        assert parser.bad_frames == 0


def test_garbage_bad_checksum_and_truncation_are_reported_with_offsets():
    rng = random.Random(2)
    good = frames_of(4, rng)
    corrupt = bytearray(good[1])
    corrupt[10] ^= 0x55
    garbage = b"\x00\x11\xfa\x22\xfa\xff"
    stream = good[0] + garbage + bytes(corrupt) + good[2] + good[3][:-5]
    frames, parser = parse_all(stream, chunk=3)
    assert [f.payload for f in frames] == [encode_payload(good[0]), encode_payload(good[2])]
    errors = parser.take_errors()
    reasons = [(e.reason, e.offset) for e in errors]
    g0 = len(good[0])
    assert ("garbage", g0) in reasons
    assert any(r == "checksum" for r, _ in reasons)
    assert ("truncated", g0 + len(garbage) + len(corrupt) + len(good[2])) in reasons
    assert frames[1].offset == g0 + len(garbage) + len(corrupt)
    assert parser.bad_frames == len(errors)


def encode_payload(frame: bytes) -> bytes:
    return frame[4:-1]


def test_checksum_definition():
    body = bytes((0xFF, 0x30, 0x00))
    assert checksum(body) == 0xD1
    with pytest.raises(ValueError):
        encode_frame(0x36, bytes(70000))


def test_error_message_becomes_a_clear_exception():
    error = tables.decode_error(tables.encode_error(32))
    assert isinstance(error, tables.MTDeviceError) and error.code == 32
    assert "baud rate" in str(error)
    assert "unknown" in str(tables.decode_error(b"\x99"))
    frame = FrameParser().feed(encode_frame(0x42, b"\x21"))[0]
    described = commands.describe_message(frame)
    assert described["mid"] == "Error" and described["code"] == 33


def test_command_payloads_round_trip():
    assert commands.decode_device_id(commands.encode_device_id(0x037003F8)) == 0x037003F8
    assert commands.device_id_hex(0x037003F8) == "037003F8"
    fw = commands.decode_firmware(bytes.fromhex("01 08 02 00 00 00 25 00 01 15 34"))
    assert (fw.major, fw.minor, fw.revision, fw.build, fw.svn_revision) == (1, 8, 2, 37, 70964)
    assert commands.encode_firmware(fw) == bytes.fromhex("01 08 02 00 00 00 25 00 01 15 34")
    for baud in tables.BAUD_CODES:
        assert commands.decode_baudrate(commands.encode_baudrate(baud)) == baud
    with pytest.raises(ValueError):
        commands.encode_baudrate(12345)
    with pytest.raises(ValueError):
        commands.decode_output_configuration(b"\x10\x20\xff")
    assert commands.decode_product_code(b"MTi-G-710-2A8G4 \x00") == "MTi-G-710-2A8G4"
    assert tables.ack_of(tables.mid("GoToConfig")) == tables.mid("GoToConfigAck")
    assert tables.mid("SetOutputConfiguration") == 0xC0


def test_output_spec_parsing():
    settings = commands.parse_output_spec(
        "Acceleration|Fp1632@400, Quaternion|Float64|NED@100 Hz,StatusWord@max"
    )
    assert [str(s) for s in settings] == [
        "Acceleration|Fp1632|ENU@400 Hz",
        "Quaternion|Float64|NED@100 Hz",
        "StatusWord@Max",
    ]
    assert commands.parse_output_spec(",".join(str(s) for s in settings)) == settings
    for bad, message in [
        ("Accel@100", "unknown data identifier"),
        ("Acceleration|Fp99@100", "neither a precision"),
        ("Acceleration", "needs a rate"),
        ("Acceleration@fast", "not a whole number"),
        ("Acceleration@0", "out of range"),
        ("", "empty"),
    ]:
        with pytest.raises(ValueError, match=message):
            commands.parse_output_spec(bad)


def test_compiled_layouts_tell_apart_payloads_of_equal_length():
    decoder = MTData2Decoder()
    a = encode_mtdata2([(0x1020, 1), (mtdata2.xdi("Acceleration"), (1.0, 2.0, 3.0))])
    b = encode_mtdata2([(0x1020, 2), (mtdata2.xdi("RateOfTurn"), (4.0, 5.0, 6.0))])
    c = encode_mtdata2([(0x1020, 3), (mtdata2.xdi("Acceleration", mtdata2.FP1220), (1.5, 0, 0))])
    d = encode_mtdata2([(0x1060, 4), (mtdata2.xdi("Acceleration"), (7.0, 8.0, 9.0))])
    assert len(a) == len(b) == len(c)
    for _ in range(3):
        assert decoder.decode(a) == {"PacketCounter": 1, "Acceleration": (1.0, 2.0, 3.0)}
        assert decoder.decode(b) == {"PacketCounter": 2, "RateOfTurn": (4.0, 5.0, 6.0)}
        assert decoder.decode(c) == {"PacketCounter": 3, "Acceleration": (1.5, 0.0, 0.0)}
        assert decoder.decode(d) == {"SampleTimeFine": 4, "Acceleration": (7.0, 8.0, 9.0)}


@pytest.mark.parametrize(
    ("name", "payload", "message"),
    [
        ("DeviceID", b"\x01\x02\x03", "3 bytes, expected 4 or 8"),
        ("FirmwareRev", b"\x01", "1 bytes, expected 3 or 11"),
        ("ReqOutputConfigurationAck", b"\x10\x20\xff", "not whole 4-byte pairs"),
        ("ReqBaudrateAck", b"\x77", "not a baud rate code"),
    ],
)
def test_malformed_command_payloads_are_described_with_the_reason(name, payload, message):
    frame = FrameParser().feed(encode_frame(tables.mid(name), payload))[0]
    described = commands.describe_message(frame)
    assert described["payload"] == payload.hex()
    assert message in described["error"]

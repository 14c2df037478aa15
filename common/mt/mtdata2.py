"""MTData2 (MID 0x36): the data identifier table, the decoder and the encoder.

An MTData2 payload is a sequence of items, each a 16-bit data identifier (XDI), a one-byte size
and that many bytes of big-endian data (MT Low Level Communication Protocol, "MTData2"). The XDI's
high 12 bits name the quantity (group in the high byte, type in the next nibble); its low nibble
gives, for real-valued data, the precision (bits 0-1: Float32, Fp1220, Fp1632, Float64) and the
coordinate system (bits 2-3: ENU, NED, NWU).

Names are those of the Xsens documentation. Values: a number, a tuple of numbers in the order
the device sends them, or for compound items (UtcTime, GnssPvtData ...) a dict of named fields.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

TYPE_MASK = 0xFFF0
PRECISION_MASK = 0x0003
COORDINATES_MASK = 0x000C

FLOAT32, FP1220, FP1632, FLOAT64 = 0x0, 0x1, 0x2, 0x3
PRECISIONS: dict[int, str] = {
    FLOAT32: "Float32",
    FP1220: "Fp1220",
    FP1632: "Fp1632",
    FLOAT64: "Float64",
}
PRECISION_SIZES: dict[int, int] = {FLOAT32: 4, FP1220: 4, FP1632: 6, FLOAT64: 8}

ENU, NED, NWU = 0x0, 0x4, 0x8
COORDINATES: dict[int, str] = {ENU: "ENU", NED: "NED", NWU: "NWU"}

REAL = "real"
FIXED = "fixed"
SATINFO = "satinfo"

_FP1220_SCALE = float(1 << 20)
_FP1632_SCALE = float(1 << 32)


@dataclass(frozen=True)
class DataSpec:
    """One row of the data identifier table.

    ``kind`` REAL: ``count`` real components, precision and coordinate bits apply.
    ``kind`` FIXED: a fixed struct ``fmt`` (big-endian) with named ``fields``; one field gives a
    plain number. ``kind`` SATINFO: the variable-length GnssSatInfo layout.
    """

    type_id: int
    name: str
    group: str
    kind: str
    count: int = 0
    fmt: str = ""
    fields: tuple[str, ...] = ()

    def size(self, xdi: int) -> int | None:
        """Payload size of this item for the full identifier ``xdi`` (None: variable)."""
        if self.kind == REAL:
            return self.count * PRECISION_SIZES[xdi & PRECISION_MASK]
        if self.kind == FIXED:
            return struct.calcsize(">" + self.fmt)
        return None


def _real(type_id: int, name: str, group: str, count: int) -> DataSpec:
    return DataSpec(type_id, name, group, REAL, count=count)


def _fixed(type_id: int, name: str, group: str, fmt: str, *fields: str) -> DataSpec:
    return DataSpec(type_id, name, group, FIXED, fmt=fmt, fields=fields or (name,))


GNSS_PVT_FIELDS = (
    "iTOW", "year", "month", "day", "hour", "min", "sec", "valid", "tAcc", "nano", "fixType",
    "flags", "numSV", "reserved1", "lon", "lat", "height", "hMSL", "hAcc", "vAcc", "velN", "velE",
    "velD", "gSpeed", "headMot", "sAcc", "headAcc", "headVeh", "gdop", "pdop", "tdop", "vdop",
    "hdop", "ndop", "edop",
)  # fmt: skip
GNSS_SAT_HEADER = ("iTOW", "numSvs", "res1", "res2", "res3")
GNSS_SAT_FIELDS = ("gnssId", "svId", "cno", "flags")
UTC_TIME_FIELDS = ("ns", "year", "month", "day", "hour", "minute", "second", "flags")

DATA_IDENTIFIERS: tuple[DataSpec, ...] = (
    _real(0x0810, "Temperature", "Temperature", 1),
    _fixed(0x1010, "UtcTime", "Timestamp", "IHBBBBBB", *UTC_TIME_FIELDS),
    _fixed(0x1020, "PacketCounter", "Timestamp", "H"),
    _fixed(0x1030, "Itow", "Timestamp", "I"),
    _fixed(0x1040, "GnssAge", "Timestamp", "B"),
    _fixed(0x1050, "PressureAge", "Timestamp", "B"),
    _fixed(0x1060, "SampleTimeFine", "Timestamp", "I"),
    _fixed(0x1070, "SampleTimeCoarse", "Timestamp", "I"),
    _fixed(0x1080, "FrameRange", "Timestamp", "HH", "start", "end"),
    _real(0x2010, "Quaternion", "Orientation", 4),
    _real(0x2020, "RotationMatrix", "Orientation", 9),
    _real(0x2030, "EulerAngles", "Orientation", 3),
    _fixed(0x3010, "BaroPressure", "Pressure", "I"),
    _real(0x4010, "DeltaV", "Acceleration", 3),
    _real(0x4020, "Acceleration", "Acceleration", 3),
    _real(0x4030, "FreeAcceleration", "Acceleration", 3),
    _real(0x4040, "AccelerationHR", "Acceleration", 3),
    _real(0x5010, "AltitudeMsl", "Position", 1),
    _real(0x5020, "AltitudeEllipsoid", "Position", 1),
    _real(0x5030, "PositionEcef", "Position", 3),
    _real(0x5040, "LatLon", "Position", 2),
    _fixed(0x7010, "GnssPvtData", "GNSS", "IHBBBBBBIiBBBBiiiiIIiiiiiIIiHHHHHHH", *GNSS_PVT_FIELDS),
    DataSpec(0x7020, "GnssSatInfo", "GNSS", SATINFO),
    _fixed(0x7030, "GnssPvtPulse", "GNSS", "I"),
    _real(0x8020, "RateOfTurn", "AngularVelocity", 3),
    _real(0x8030, "DeltaQ", "AngularVelocity", 4),
    _real(0x8040, "RateOfTurnHR", "AngularVelocity", 3),
    _fixed(
        0xA010,
        "RawAccGyrMagTemp",
        "RawSensor",
        "HHHHHHHHHh",
        "accX",
        "accY",
        "accZ",
        "gyrX",
        "gyrY",
        "gyrZ",
        "magX",
        "magY",
        "magZ",
        "temp",
    ),  # fmt: skip
    _fixed(0xA020, "RawGyroTemp", "RawSensor", "hhh", "gyrTempX", "gyrTempY", "gyrTempZ"),
    _fixed(0xB010, "AnalogIn1", "Analog", "H"),
    _fixed(0xB020, "AnalogIn2", "Analog", "H"),
    _real(0xC020, "MagneticField", "Magnetic", 3),
    _real(0xC030, "MagneticFieldCorrected", "Magnetic", 3),
    _real(0xD010, "VelocityXYZ", "Velocity", 3),
    _fixed(0xE010, "StatusByte", "Status", "B"),
    _fixed(0xE020, "StatusWord", "Status", "I"),
    _fixed(0xE040, "Rssi", "Status", "b"),
    _fixed(0xE080, "DeviceId", "Status", "I"),
)
"""Every MTData2 identifier of the MTi 1-, 600- and 100-series and the MTi-G-710."""

SPEC_BY_TYPE: dict[int, DataSpec] = {spec.type_id: spec for spec in DATA_IDENTIFIERS}
SPEC_BY_NAME: dict[str, DataSpec] = {spec.name: spec for spec in DATA_IDENTIFIERS}


def xdi(name: str, precision: int = FLOAT32, coordinates: int = ENU) -> int:
    """Full identifier of ``name`` with precision and coordinate bits (real-valued data only)."""
    spec = SPEC_BY_NAME[name]
    if spec.kind != REAL:
        return spec.type_id
    return spec.type_id | (precision & PRECISION_MASK) | (coordinates & COORDINATES_MASK)


def describe(identifier: int) -> str:
    """Readable form of a full identifier: ``Quaternion|Float32|ENU``, or ``0x1234`` if unknown."""
    spec = SPEC_BY_TYPE.get(identifier & TYPE_MASK)
    if spec is None:
        return f"0x{identifier:04X}"
    if spec.kind != REAL:
        return spec.name
    coordinates = COORDINATES.get(identifier & COORDINATES_MASK, "Coord?")
    return f"{spec.name}|{PRECISIONS[identifier & PRECISION_MASK]}|{coordinates}"


@dataclass(frozen=True, slots=True)
class DataItem:
    """One decoded MTData2 item with its full identifier."""

    identifier: int
    name: str
    value: Any

    @property
    def precision(self) -> str:
        """Name of the precision bits (Float32, Fp1220, Fp1632, Float64)."""
        return PRECISIONS[self.identifier & PRECISION_MASK]

    @property
    def coordinates(self) -> str:
        """Name of the coordinate-system bits (ENU, NED, NWU, or reserved)."""
        return COORDINATES.get(self.identifier & COORDINATES_MASK, "reserved")


def _real_format(precision: int, count: int) -> str:
    if precision == FLOAT32:
        return "f" * count
    if precision == FP1220:
        return "i" * count
    if precision == FP1632:
        return "Ih" * count
    return "d" * count


_M_TUPLE, _M_SCALAR, _M_FP1220, _M_FP1632, _M_FIELDS, _M_FP1220_1, _M_FP1632_1 = range(7)


def _plan_item(spec: DataSpec, identifier: int) -> tuple[str, int, int]:
    """(struct format, number of struct values, decoding mode) of one fixed-size item."""
    if spec.kind == REAL:
        precision = identifier & PRECISION_MASK
        fmt = _real_format(precision, spec.count)
        single = spec.count == 1
        if precision == FP1220:
            mode = _M_FP1220_1 if single else _M_FP1220
        elif precision == FP1632:
            mode = _M_FP1632_1 if single else _M_FP1632
        else:
            mode = _M_SCALAR if single else _M_TUPLE
        return fmt, len(fmt), mode
    if len(spec.fields) == 1:
        return spec.fmt, 1, _M_SCALAR
    return spec.fmt, len(spec.fmt), _M_FIELDS


def _fp1632_values(flat: tuple, a: int, b: int) -> tuple[float, ...]:
    return tuple(flat[i + 1] + flat[i] / _FP1632_SCALE for i in range(a, b, 2))


class _Layout:
    """A compiled item sequence: one struct for the whole payload, checked by its item headers.

    ``fast(payload)`` is generated Python (one header comparison per item, one struct call, one
    dict display) returning the decoded dict, or None when the payload has another layout.
    """

    __slots__ = ("headers", "struct", "plan", "fast")

    def __init__(self, headers: list[tuple[int, bytes]], fmt: str, plan: list[tuple]) -> None:
        self.headers = headers
        self.struct = struct.Struct(">" + fmt)
        self.plan = plan
        self.fast = self._generate() if headers else None

    def _generate(self):
        """The fast decoder: a struct that also reads every item header as (H, B), checked
        against this layout's identifiers and sizes before the values are used. Headers and
        plan entries correspond one to one (layouts with skipped items are not compiled)."""
        checked = struct.Struct(">" + self.struct.format[1:].replace("3x", "HB"))
        namespace: dict[str, Any] = {"unpack": checked.unpack_from, "zip": zip}
        checks = []
        plan = []
        for k, ((_pos, header), (name, a, b, mode, fields)) in enumerate(
            zip(self.headers, self.plan, strict=True)
        ):
            identifier, size = struct.unpack(">HB", header)
            at = a + 2 * k
            checks.append(f"f[{at}] != {identifier} or f[{at + 1}] != {size}")
            plan.append((name, at + 2, b + 2 * k + 2, mode, fields))
        values = []
        for k, (name, a, b, mode, fields) in enumerate(plan):
            namespace[f"n{k}"] = name
            namespace[f"fields{k}"] = fields
            if mode == _M_TUPLE:
                value = f"f[{a}:{b}]"
            elif mode == _M_SCALAR:
                value = f"f[{a}]"
            elif mode == _M_FIELDS:
                value = f"dict(zip(fields{k}, f[{a}:{b}]))"
            elif mode == _M_FP1220:
                value = "(" + "".join(f"f[{i}] / {_FP1220_SCALE!r}, " for i in range(a, b)) + ")"
            elif mode == _M_FP1220_1:
                value = f"f[{a}] / {_FP1220_SCALE!r}"
            elif mode == _M_FP1632:
                parts = (f"f[{i + 1}] + f[{i}] / {_FP1632_SCALE!r}, " for i in range(a, b, 2))
                value = "(" + "".join(parts) + ")"
            else:
                value = f"f[{a + 1}] + f[{a}] / {_FP1632_SCALE!r}"
            values.append(f"n{k}: {value}")
        source = (
            "def fast(payload):\n"
            "    f = unpack(payload)\n"
            f"    if {' or '.join(checks)}:\n"
            "        return None\n"
            f"    return {{{', '.join(values)}}}\n"
        )
        exec(source, namespace)  # noqa: S102 (generated from the identifier table only)
        return namespace["fast"]

    def decode(self, payload: bytes) -> dict[str, Any]:
        flat = self.struct.unpack_from(payload)
        out: dict[str, Any] = {}
        for name, a, b, mode, fields in self.plan:
            if mode == _M_TUPLE:
                out[name] = flat[a:b]
            elif mode == _M_SCALAR:
                out[name] = flat[a]
            elif mode == _M_FIELDS:
                out[name] = dict(zip(fields, flat[a:b], strict=True))
            elif mode == _M_FP1220:
                out[name] = tuple(v / _FP1220_SCALE for v in flat[a:b])
            elif mode == _M_FP1220_1:
                out[name] = flat[a] / _FP1220_SCALE
            elif mode == _M_FP1632:
                out[name] = _fp1632_values(flat, a, b)
            else:
                out[name] = flat[a + 1] + flat[a] / _FP1632_SCALE
        return out


def _decode_satinfo(data: bytes) -> dict[str, Any] | None:
    if len(data) < 8 or (len(data) - 8) % 4:
        return None
    header = dict(zip(GNSS_SAT_HEADER, struct.unpack_from(">IBBBB", data), strict=True))
    satellites = [
        dict(zip(GNSS_SAT_FIELDS, data[i : i + 4], strict=True)) for i in range(8, len(data), 4)
    ]
    if header["numSvs"] != len(satellites):
        return None
    header["satellites"] = satellites
    return header


class MTData2Decoder:
    """Decoder of MTData2 payloads with counters; compiles each new item layout once.

    ``unknown_items`` counts items whose identifier is not in the table (skipped by their size),
    ``malformed_items`` items whose size does not match their identifier or runs past the payload.
    """

    def __init__(self) -> None:
        self._layouts: dict[int, list[_Layout]] = {}
        self.unknown_items = 0
        self.malformed_items = 0
        self.unknown_identifiers: Counter[int] = Counter()

    def decode(self, payload: bytes) -> dict[str, Any]:
        """Item name -> value for one payload; damaged or unknown items are skipped and counted."""
        layouts = self._layouts.get(len(payload))
        if layouts is not None:
            for layout in layouts:
                out = layout.fast(payload)
                if out is not None:
                    return out
        return {item.name: item.value for item in self.items(payload, compile_layout=True)}

    def items(self, payload: bytes, compile_layout: bool = False) -> list[DataItem]:
        """Every decodable item of one payload, in order, with its full identifier."""
        items: list[DataItem] = []
        headers: list[tuple[int, bytes]] = []
        fmt_parts: list[str] = []
        plan: list[tuple] = []
        flat_count = 0
        cacheable = compile_layout
        pos = 0
        n = len(payload)
        while pos < n:
            if n - pos < 3:
                self.malformed_items += 1
                cacheable = False
                break
            identifier = (payload[pos] << 8) | payload[pos + 1]
            size = payload[pos + 2]
            start, stop = pos + 3, pos + 3 + size
            if stop > n:
                self.malformed_items += 1
                cacheable = False
                break
            spec = SPEC_BY_TYPE.get(identifier & TYPE_MASK)
            if spec is None:
                self.unknown_items += 1
                self.unknown_identifiers[identifier] += 1
                cacheable = False
                pos = stop
                continue
            data = bytes(payload[start:stop])
            if spec.kind == SATINFO:
                value = _decode_satinfo(data)
                cacheable = False
                if value is None:
                    self.malformed_items += 1
                else:
                    items.append(DataItem(identifier, spec.name, value))
                pos = stop
                continue
            if spec.size(identifier) != size:
                self.malformed_items += 1
                cacheable = False
                pos = stop
                continue
            fmt, count, mode = _plan_item(spec, identifier)
            fmt_parts.append("3x" + fmt)
            headers.append((pos, bytes(payload[pos:start])))
            plan.append((spec.name, flat_count, flat_count + count, mode, spec.fields))
            flat_count += count
            layout = _Layout([], fmt, [(spec.name, 0, count, mode, spec.fields)])
            items.append(DataItem(identifier, spec.name, layout.decode(data)[spec.name]))
            pos = stop
        if cacheable and headers and len(self._layouts) < 256:
            self._layouts.setdefault(n, []).append(_Layout(headers, "".join(fmt_parts), plan))
        return items


def decode_mtdata2(payload: bytes) -> dict[str, Any]:
    """Item name -> value of one MTData2 payload (see :class:`MTData2Decoder`)."""
    return MTData2Decoder().decode(payload)


def _encode_real(precision: int, values: Sequence[float]) -> bytes:
    if precision == FLOAT32:
        return struct.pack(f">{len(values)}f", *values)
    if precision == FLOAT64:
        return struct.pack(f">{len(values)}d", *values)
    if precision == FP1220:
        fixed = [_fixed_point(v, 1 << 20, 1 << 31) for v in values]
        return struct.pack(f">{len(values)}i", *fixed)
    out = bytearray()
    for v in values:
        fixed = _fixed_point(v, 1 << 32, 1 << 47)
        out += struct.pack(">Ih", fixed & 0xFFFFFFFF, fixed >> 32)
    return bytes(out)


def _fixed_point(value: float, scale: int, limit: int) -> int:
    if not math.isfinite(value):
        raise ValueError(f"fixed point cannot represent {value}")
    fixed = round(value * scale)
    if not -limit <= fixed < limit:
        raise ValueError(f"{value} is out of range of the fixed point format")
    return fixed


def encode_item(identifier: int, value: Any) -> bytes:
    """One MTData2 item (identifier, size, data) for a full identifier and a decoder-style value."""
    spec = SPEC_BY_TYPE.get(identifier & TYPE_MASK)
    if spec is None:
        raise KeyError(f"unknown data identifier 0x{identifier:04X}")
    if spec.kind == REAL:
        values = [float(value)] if spec.count == 1 and not _is_sequence(value) else list(value)
        if len(values) != spec.count:
            raise ValueError(f"{spec.name} needs {spec.count} values, got {len(values)}")
        data = _encode_real(identifier & PRECISION_MASK, values)
    elif spec.kind == FIXED:
        if isinstance(value, Mapping):
            fields = [value[f] for f in spec.fields]
        elif _is_sequence(value):
            fields = list(value)
        else:
            fields = [value]
        data = struct.pack(">" + spec.fmt, *fields)
    else:
        satellites = value.get("satellites", [])
        data = struct.pack(
            ">IBBBB", value["iTOW"], len(satellites), value.get("res1", 0), value.get("res2", 0),
            value.get("res3", 0),
        )  # fmt: skip
        for sat in satellites:
            data += bytes(sat[f] for f in GNSS_SAT_FIELDS)
    if len(data) > 255:
        raise ValueError(f"{spec.name} item of {len(data)} bytes does not fit one size byte")
    return struct.pack(">HB", identifier, len(data)) + data


def encode_mtdata2(items: Iterable[tuple[int, Any]]) -> bytes:
    """MTData2 payload of (full identifier, value) pairs, in the given order."""
    return b"".join(encode_item(identifier, value) for identifier, value in items)


def _is_sequence(value: Any) -> bool:
    return (
        isinstance(value, Sequence | tuple)
        and not isinstance(value, str | bytes)
        or hasattr(value, "__array__")
    )

"""MT command messages: builders of the host's requests and decoders of the device's replies.

Payload layouts from the MT Low Level Communication Protocol: DeviceID (4 bytes), ProductCode
(ASCII), FirmwareRev (major, minor, revision, then optionally build number and SVN revision as
32-bit integers), SetOutputConfiguration (pairs of 16-bit data identifier and 16-bit rate in Hz,
0xFFFF or 0 meaning "every sample" for timestamps and status), SetBaudrate (one baud code byte).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

from common.mt import mtdata2
from common.mt.frame import Frame, encode_frame
from common.mt.mtdata2 import MTData2Decoder, describe
from common.mt.tables import BAUD_CODES, BAUD_RATES, MESSAGE_NAMES, decode_error, mid

RATE_MAX = 0xFFFF
"""Output configuration rate meaning "with every packet" (timestamps, status)."""


def request(name: str, payload: bytes = b"") -> bytes:
    """Wire bytes of a message by name (``GoToConfig``, ``ReqDID``, ``SetBaudrate`` ...)."""
    return encode_frame(mid(name), payload)


@dataclass(frozen=True)
class OutputSetting:
    """One output configuration entry: full data identifier and output rate in Hz."""

    identifier: int
    rate_hz: int

    def __str__(self) -> str:
        rate = "Max" if self.rate_hz in (RATE_MAX, 0) else f"{self.rate_hz} Hz"
        return f"{describe(self.identifier)}@{rate}"


def parse_output_spec(text: str) -> list[OutputSetting]:
    """Output configuration from ``NAME[|PRECISION][|COORDINATES]@RATE`` entries separated by
    commas (``Acceleration|Fp1632@400,Quaternion|Float64|NED@100,StatusWord@max``), the form
    :class:`OutputSetting` prints. RATE is in Hz, or ``max`` for every packet."""
    precisions = {name.lower(): code for code, name in mtdata2.PRECISIONS.items()}
    frames = {name.lower(): code for code, name in mtdata2.COORDINATES.items()}
    settings = []
    for entry in (e.strip() for e in text.split(",")):
        if not entry:
            continue
        head, at, rate_text = entry.partition("@")
        parts = [p.strip() for p in head.split("|")]
        spec = mtdata2.SPEC_BY_NAME.get(parts[0])
        if spec is None:
            raise ValueError(f"unknown data identifier {parts[0]!r} in {entry!r}")
        precision, coordinates = mtdata2.FLOAT32, mtdata2.ENU
        for part in parts[1:]:
            if part.lower() in precisions:
                precision = precisions[part.lower()]
            elif part.lower() in frames:
                coordinates = frames[part.lower()]
            else:
                raise ValueError(f"{part!r} in {entry!r} is neither a precision nor a frame")
        rate_text = rate_text.strip().removesuffix("Hz").strip()
        if not at or not rate_text:
            raise ValueError(f"{entry!r} needs a rate: NAME@HZ or NAME@max")
        if rate_text.lower() == "max":
            rate = RATE_MAX
        else:
            try:
                rate = int(rate_text)
            except ValueError:
                raise ValueError(f"rate {rate_text!r} in {entry!r} is not a whole number") from None
            if not 1 <= rate < RATE_MAX:
                raise ValueError(f"rate {rate} in {entry!r} is out of range")
        settings.append(OutputSetting(mtdata2.xdi(spec.name, precision, coordinates), rate))
    if not settings:
        raise ValueError("empty output configuration")
    return settings


def encode_output_configuration(settings: list[OutputSetting]) -> bytes:
    """Payload of SetOutputConfiguration."""
    return b"".join(struct.pack(">HH", s.identifier, s.rate_hz) for s in settings)


def decode_output_configuration(payload: bytes) -> list[OutputSetting]:
    """Entries of a SetOutputConfiguration payload or of its acknowledgement."""
    if len(payload) % 4:
        raise ValueError(f"output configuration of {len(payload)} bytes is not whole 4-byte pairs")
    return [
        OutputSetting(identifier, rate) for identifier, rate in struct.iter_unpack(">HH", payload)
    ]


def decode_device_id(payload: bytes) -> int:
    """DeviceID as an integer (4 bytes, or 8 on devices with extended identifiers)."""
    if len(payload) not in (4, 8):
        raise ValueError(f"DeviceID payload has {len(payload)} bytes, expected 4 or 8")
    return int.from_bytes(payload, "big")


def encode_device_id(device_id: int) -> bytes:
    """DeviceID payload: 4 bytes, big-endian."""
    return device_id.to_bytes(4, "big")


def device_id_hex(device_id: int) -> str:
    """Device name as printed by Xsens tools: 8 upper-case hex digits."""
    return f"{device_id:08X}"


def decode_product_code(payload: bytes) -> str:
    """ProductCode payload as text (ASCII, trailing spaces and NULs removed)."""
    return payload.decode("ascii", errors="replace").strip(" \x00")


@dataclass(frozen=True)
class FirmwareRevision:
    """FirmwareRev fields: major.minor.revision, and on newer devices build and SVN revision."""

    major: int
    minor: int
    revision: int
    build: int | None = None
    svn_revision: int | None = None

    def __str__(self) -> str:
        text = f"{self.major}.{self.minor}.{self.revision}"
        if self.build is not None:
            text += f" build {self.build} rev {self.svn_revision}"
        return text


def decode_firmware(payload: bytes) -> FirmwareRevision:
    """FirmwareRev payload (3 or 11 bytes); ValueError for any other length."""
    if len(payload) == 3:
        return FirmwareRevision(*payload)
    if len(payload) == 11:
        major, minor, revision, build, svn = struct.unpack(">BBBII", payload)
        return FirmwareRevision(major, minor, revision, build, svn)
    raise ValueError(f"FirmwareRev payload has {len(payload)} bytes, expected 3 or 11")


def encode_firmware(firmware: FirmwareRevision) -> bytes:
    """FirmwareRev payload: 3 bytes, or 11 with build and SVN revision."""
    head = bytes((firmware.major, firmware.minor, firmware.revision))
    if firmware.build is None:
        return head
    return head + struct.pack(">II", firmware.build, firmware.svn_revision or 0)


def encode_baudrate(baud: int) -> bytes:
    """Payload of SetBaudrate for a rate in bit/s."""
    if baud not in BAUD_CODES:
        raise ValueError(f"{baud} bit/s is not an MT baud rate; choose one of {sorted(BAUD_CODES)}")
    return bytes((BAUD_CODES[baud],))


def decode_baudrate(payload: bytes) -> int:
    """Baud rate in bit/s of a one-byte baud code payload; ValueError for an unknown code."""
    if len(payload) != 1 or payload[0] not in BAUD_RATES:
        raise ValueError(f"not a baud rate code: {payload.hex()}")
    return BAUD_RATES[payload[0]]


def message_name(message_id: int) -> str:
    """Name of a MID, or ``0xNN`` for one not in the table."""
    return MESSAGE_NAMES.get(message_id, f"0x{message_id:02X}")


def describe_message(frame: Frame, decoder: MTData2Decoder | None = None) -> dict[str, Any]:
    """JSON-ready description of any message: ``{"mid": NAME, ...decoded fields}``.

    MTData2 gives ``{"mid": "MTData2", "items": {NAME: VALUE}}``; payloads that do not decode
    as their message says are given as ``{"mid": NAME, "payload": HEX, "error": WHY}``.
    """
    name = message_name(frame.mid)
    payload = frame.payload
    out: dict[str, Any] = {"mid": name}
    try:
        if name == "MTData2":
            out["items"] = (decoder or MTData2Decoder()).decode(payload)
        elif name == "Error":
            error = decode_error(payload)
            out.update(code=error.code, text=str(error))
        elif name == "DeviceID" or name == "InitMTResults":
            out["device_id"] = device_id_hex(decode_device_id(payload))
        elif name == "ProductCode":
            out["product_code"] = decode_product_code(payload)
        elif name == "FirmwareRev":
            out["firmware"] = str(decode_firmware(payload))
        elif name in ("ReqOutputConfiguration", "ReqOutputConfigurationAck") and payload:
            out["mid"] = (
                "SetOutputConfiguration" if name.startswith("Req") else "OutputConfiguration"
            )
            out["output_configuration"] = [
                {"identifier": describe(s.identifier), "rate_hz": s.rate_hz}
                for s in decode_output_configuration(payload)
            ]
        elif name in ("ReqBaudrate", "ReqBaudrateAck") and payload:
            out["baud"] = decode_baudrate(payload)
        elif payload:
            out["payload"] = payload.hex()
    except (ValueError, struct.error) as exc:
        out["payload"] = payload.hex()
        out["error"] = str(exc)
    return out

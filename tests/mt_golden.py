"""Readers of the reference values shipped with the real MT captures (../shared/data/xsens)."""

from __future__ import annotations

import datetime
import pathlib
import re

GOLDEN_NAMES = {
    "UTCTime": "UtcTime",
    "PositionECEF": "PositionEcef",
    "GNSSPVTData": "GnssPvtData",
    "GNSSSatInfo": "GnssSatInfo",
}
PVT_FIELDS = {
    "ITOW": "iTOW", "Year": "year", "Month": "month", "Day": "day", "Hour": "hour", "Min": "min",
    "Sec": "sec", "Valid": "valid", "TAcc": "tAcc", "Nano": "nano", "FixType": "fixType",
    "Flags": "flags", "NumSV": "numSV", "Reserved1": "reserved1", "Lon": "lon", "Lat": "lat",
    "Height": "height", "HMSL": "hMSL", "HAcc": "hAcc", "VAcc": "vAcc", "VelN": "velN",
    "VelE": "velE", "VelD": "velD", "GSpeed": "gSpeed", "HeadMot": "headMot", "SAcc": "sAcc",
    "HeadAcc": "headAcc", "HeadVeh": "headVeh", "GDOP": "gdop", "PDOP": "pdop", "TDOP": "tdop",
    "VDOP": "vdop", "HDOP": "hdop", "NDOP": "ndop", "EDOP": "edop",
}  # fmt: skip
SAT_FIELDS = {"ITOW": "iTOW", "NumSVS": "numSvs", "Res1": "res1", "Res2": "res2", "Res3": "res3"}
COORDINATES = {"EastNorthUp": "ENU", "NorthEastDown": "NED", "NorthWestUp": "NWU"}


def _header(line: str) -> tuple[str, str | None, str | None]:
    match = re.fullmatch(r"(\w+)(?:\(([^)]*)\))?:", line)
    assert match, f"unexpected golden header {line!r}"
    name, attrs = match.group(1), match.group(2)
    coordinates = precision = None
    for attr in (attrs or "").split(","):
        if attr in COORDINATES:
            coordinates = COORDINATES[attr]
        elif attr:
            precision = attr
    return GOLDEN_NAMES.get(name, name), coordinates, precision


def read_output_golden(path: pathlib.Path) -> list[list[tuple[str, str | None, str | None, list]]]:
    """Frames, each a list of (name, coordinates, precision, [value lines]) in frame order."""
    frames = []
    for block in path.read_text().strip().split("\n\n"):
        items = []
        for line in block.splitlines():
            if not line.startswith(" "):
                items.append((*_header(line), []))
            else:
                items[-1][3].append(line.strip())
        frames.append(items)
    return frames


def utc_from_iso(text: str) -> datetime.datetime:
    return datetime.datetime.fromisoformat(text.replace("Z", "+00:00"))


def read_outputconfig_golden(path: pathlib.Path) -> list[tuple[str, str | None, int]]:
    """(name, coordinates, rate Hz; 0xFFFF for "Max") in order."""
    out = []
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    for header, rate in zip(lines[0::2], lines[1::2], strict=True):
        name, coordinates, _ = _header(header)
        rate = rate.strip()
        out.append((name, coordinates, 0xFFFF if rate == "Max" else int(rate.split()[0])))
    return out


def read_mti300_packets(path: pathlib.Path) -> list[tuple[bytes, str]]:
    """(MTData2 payload, MT Manager's decoded-info line) of every example packet."""
    text = path.read_text()
    out = []
    for section in re.split(r"\n# Packet ", text)[1:]:
        blocks = re.findall(r"```\n(.*?)\n```", section, flags=re.S)
        if len(blocks) >= 2:
            out.append((bytes.fromhex(blocks[0]), blocks[1]))
    return out


def parse_mtmanager_info(info: str) -> dict[str, list[float] | int | str]:
    """Values of MT Manager's ``{(Name|..., n bytes, values), ...}`` line, by item name."""
    out: dict[str, list[float] | int | str] = {}
    for match in re.finditer(r"\((\w+)[^,]*, \d+ bytes, (\([^)]*\)|[^)]*)\)", info):
        name, raw = match.group(1), match.group(2).strip()
        if name == "StatusWord":
            out[name] = raw
        elif raw.startswith("("):
            out[name] = [float(v.split(":")[1]) for v in raw.strip("()").split(",")]
        elif ":" in raw:
            out[name] = float(raw.split(":")[1])
        else:
            out[name] = int(raw)
    return out

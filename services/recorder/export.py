"""CSV export of a recording: one file per key, the message fields as columns.

Blocks (imu, mag, pose) give one row per sample: per-sample fields become columns (3-vectors as
``name_x, name_y, name_z``, other widths as ``name_0 .. name_{k-1}``, matrices as ``name_i_j``),
message-level fields (device, unit, ...) repeat on every row. Records (calibration, status) give one
row per message, maps as JSON text (``common.strict_json.json_ready``). Every row starts
with the message's ``log_time_ns`` and ``publish_time_ns``. A payload that does not decode under
``common.messages`` goes to ``{key}.raw.csv`` as hex with the reason, so nothing is left out.
"""

from __future__ import annotations

import csv
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from tqdm import tqdm

from common import messages
from common.strict_json import json_ready
from services.recorder import replay, schemas
from services.recorder.chunks import MESSAGE_RECORD_OVERHEAD

log = logging.getLogger("magstep.export")

TIME_COLUMNS = ("log_time_ns", "publish_time_ns")
RAW_COLUMNS = (*TIME_COLUMNS, "reason", "payload_hex")
_AXES = ("x", "y", "z")


def field_columns(spec: messages.Field) -> list[str]:
    """The CSV columns of one field."""
    if spec.width is None or spec.kind == "map":
        return [spec.name]
    if isinstance(spec.width, tuple):
        rows, cols = spec.width
        return [f"{spec.name}_{i}_{j}" for i in range(rows) for j in range(cols)]
    if spec.width == 3:
        return [f"{spec.name}_{axis}" for axis in _AXES]
    return [f"{spec.name}_{i}" for i in range(spec.width)]


def columns(kind: str) -> list[str]:
    """The CSV header of a message kind."""
    out = list(TIME_COLUMNS)
    for spec in messages.FIELDS[kind]:
        out += field_columns(spec)
    return out


def _cell(value: Any) -> Any:
    if isinstance(value, dict):
        return json.dumps(json_ready(value), sort_keys=True, allow_nan=False)
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, np.generic):
        return value.item()
    return value


def rows(message: messages.Message, log_time_ns: int, publish_time_ns: int) -> list[list[Any]]:
    """The CSV rows of one decoded message (n rows for a block of n samples)."""
    n = len(message)
    per_row: list[list[Any]] = [[log_time_ns, publish_time_ns] for _ in range(n)]
    for spec in messages.FIELDS[message.KIND]:
        value = getattr(message, spec.name)
        width = len(field_columns(spec))
        if value is None:
            for row in per_row:
                row += [""] * width
        elif spec.per_sample and message.KIND in messages.BLOCK_KINDS:
            flat = np.asarray(value).reshape(n, width)
            for row, values in zip(per_row, flat.tolist(), strict=True):
                row += [_cell(v) for v in values]
        else:
            cells = (
                [_cell(value)]
                if width == 1
                else [_cell(v) for v in np.asarray(value).reshape(-1).tolist()]
            )
            for row in per_row:
                row += cells
    return per_row


@dataclass
class _Sink:
    path: Path
    handle: TextIO
    writer: Any
    rows: int = 0


@dataclass
class ExportResult:
    """Files written with their row counts, and whether the recording was read to its end."""

    files: dict[Path, int] = field(default_factory=dict)
    messages: int = 0
    raw: int = 0
    complete: bool = True


def file_stem(topic: str) -> str:
    """A file name for a key: its chunks joined by dots."""
    return topic.replace("/", ".")


def export_csv(path: Path, out_dir: Path, progress: bool = True) -> ExportResult:
    """Write one CSV per key (and kind, when a key carries several) of the recording at ``path``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    reader, selected = replay.bus_messages(path)
    sinks: dict[tuple[str, str], _Sink] = {}
    kinds_per_topic: dict[str, str] = {}
    result = ExportResult()
    total = path.stat().st_size

    def sink_for(topic: str, kind: str) -> _Sink:
        sink = sinks.get((topic, kind))
        if sink is not None:
            return sink
        if kind == schemas.RAW_KIND:
            name = f"{file_stem(topic)}.raw.csv"
            header = list(RAW_COLUMNS)
        else:
            first = kinds_per_topic.setdefault(topic, kind)
            name = f"{file_stem(topic)}.csv" if first == kind else f"{file_stem(topic)}.{kind}.csv"
            header = columns(kind)
        target = out_dir / name
        handle = open(target, "w", newline="", encoding="utf-8")  # noqa: SIM115 - closed below
        writer = csv.writer(handle)
        writer.writerow(header)
        sink = sinks[(topic, kind)] = _Sink(target, handle, writer)
        return sink

    bar = tqdm(total=total, unit="B", unit_scale=True, disable=not progress, desc=path.name)
    try:
        for recorded in selected:
            result.messages += 1
            bar.update(len(recorded.data) + MESSAGE_RECORD_OVERHEAD)
            try:
                message = messages.decode(recorded.data)
            except messages.PayloadError as exc:
                sink = sink_for(recorded.topic, schemas.RAW_KIND)
                sink.writer.writerow(
                    [recorded.log_time_ns, recorded.publish_time_ns, str(exc), recorded.data.hex()]
                )
                sink.rows += 1
                result.raw += 1
                continue
            sink = sink_for(recorded.topic, message.KIND)
            block = rows(message, recorded.log_time_ns, recorded.publish_time_ns)
            sink.writer.writerows(block)
            sink.rows += len(block)
    finally:
        bar.close()
        for sink in sinks.values():
            sink.handle.close()
            result.files[sink.path] = sink.rows
    result.complete = reader.result.complete
    if not result.complete:
        log.warning(
            "recording_truncated path=%s stopped_at=%d reason=%s",
            path,
            reader.result.stopped_at,
            reader.result.reason,
        )
    log.info(
        "exported path=%s messages=%d files=%d raw=%d",
        path,
        result.messages,
        len(result.files),
        result.raw,
    )
    return result

"""Command-line entry points of acquisition: `magstep mt decode`, `emulate`, `acquire`."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, TextIO

from common.mt.commands import describe_message
from common.mt.frame import BadFrame, FrameParser
from common.mt.mtdata2 import MTData2Decoder

READ_CHUNK = 1 << 16


def decode_log(path: str, out: TextIO, err: TextIO, as_json: bool) -> tuple[int, int]:
    """Print every frame of a raw MT byte log in order; bad frames go to ``err`` with offsets.

    Returns (frames, bad frames).
    """
    parser = FrameParser()
    decoder = MTData2Decoder()

    def report(errors: list[BadFrame]) -> None:
        for bad in errors:
            err.write(f"bad frame at offset {bad.offset}: {bad.reason} ({bad.size} bytes)\n")

    def emit(frames) -> None:
        for frame in frames:
            described = describe_message(frame, decoder)
            if as_json:
                out.write(json.dumps(described) + "\n")
            else:
                out.write(f"{frame.offset:>10} {format_message(described)}\n")

    with open(path, "rb") as log:
        while chunk := log.read(READ_CHUNK):
            emit(parser.feed(chunk))
            report(parser.take_errors())
    emit(parser.finish())
    report(parser.take_errors())
    if decoder.unknown_items:
        unknown = ", ".join(f"0x{i:04X}" for i in sorted(decoder.unknown_identifiers))
        err.write(f"skipped {decoder.unknown_items} items with unknown identifiers: {unknown}\n")
    if decoder.malformed_items:
        err.write(f"skipped {decoder.malformed_items} malformed items\n")
    return parser.frames, parser.bad_frames


def format_message(described: dict[str, Any]) -> str:
    fields = described.get("items", {k: v for k, v in described.items() if k != "mid"})
    parts = [described["mid"]]
    for name, value in fields.items():
        if isinstance(value, tuple | list):
            value = "[" + ", ".join(f"{v:.9g}" if isinstance(v, float) else str(v) for v in value)
            value += "]"
        elif isinstance(value, float):
            value = f"{value:.9g}"
        parts.append(f"{name}={value}")
    return " ".join(parts)


def _mt_decode(args: argparse.Namespace) -> int:
    try:
        frames, bad = decode_log(args.file, sys.stdout, sys.stderr, args.json)
    except BrokenPipeError:
        return 0
    except OSError as exc:
        print(f"magstep mt decode: cannot read {args.file}: {exc}", file=sys.stderr)
        return 2
    print(f"{frames} frames, {bad} bad", file=sys.stderr)
    return 0


def register(commands: argparse._SubParsersAction, reports: argparse._SubParsersAction) -> None:
    """Add this service's sub-commands to `magstep` and its `magstep report` kinds."""
    mt = commands.add_parser("mt", help="Xsens MT protocol tools")
    mt_commands = mt.add_subparsers(dest="mt_command", metavar="COMMAND", required=True)
    decode = mt_commands.add_parser("decode", help="decode a raw MT byte log (.bin, .mtb)")
    decode.add_argument("file", help="raw MT byte log")
    decode.add_argument("--json", action="store_true", help="one JSON object per frame")
    decode.set_defaults(func=_mt_decode)

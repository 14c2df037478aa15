"""Filter, detector and gate parameters as a TOML file: what `--print-params` writes and
`--params FILE` reads, for `magstep navigate` and the navigation service alike.

Three tables, ``[filter]``, ``[detector]`` and ``[magnetometer]``, holding the NavParams fields by
name (a field not listed in SECTIONS goes to ``[filter]``, so a new parameter needs no edit here).
A field left out keeps its default; ``field_ut`` and ``gravity_m_s2`` left out mean "learnt at
the alignment" (TOML has no null).
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing

from common.ins.filter import NavParams

SECTIONS = {
    "detector": (
        "detector", "window", "window_s", "threshold", "detector_acc_std", "detector_gyro_std",
        "auto_threshold", "auto_factor", "auto_memory_s", "auto_max", "auto_alpha",
        "auto_peak_memory_s", "min_swing_s", "min_stance_s", "stance_hold", "stance_release_ratio",
    ),
    "magnetometer": (
        "mag", "field_ut", "inclination_deg", "declination_deg", "mag_heading_std_rad",
        "mag_norm_tolerance", "mag_inclination_tolerance_deg", "mag_gate_chi2", "mag_gate",
        "mag_min_samples",
    ),
}  # fmt: skip
"""The table of each field that is not in [filter]."""


def _section_of(name: str) -> str:
    return next((table for table, names in SECTIONS.items() if name in names), "filter")


def _kinds() -> dict[str, tuple[type, ...]]:
    """Accepted TOML value types per NavParams field (None-able fields: their type)."""
    hints = typing.get_type_hints(NavParams)
    out = {}
    for f in dataclasses.fields(NavParams):
        hint = hints[f.name]
        args = [a for a in typing.get_args(hint) if a is not type(None)] or [hint]
        kind = args[0]
        out[f.name] = (int, float) if kind is float else (kind,)
    return out


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(value)


def params_to_toml(params: NavParams) -> str:
    """The parameters as a TOML document (every field, in three tables)."""
    tables: dict[str, list[str]] = {"filter": [], "detector": [], "magnetometer": []}
    for f in dataclasses.fields(NavParams):
        value = getattr(params, f.name)
        line = (
            f"# {f.name} =   (not set: learnt at the alignment)"
            if value is None
            else f"{f.name} = {_toml_value(value)}"
        )
        tables[_section_of(f.name)].append(line)
    text = ["# magstep navigation parameters (magstep navigate --print-params)"]
    for table, lines in tables.items():
        text += ["", f"[{table}]", *lines]
    return "\n".join(text) + "\n"


def params_from_toml(text: str, source: str = "parameter file") -> NavParams:
    """NavParams from a TOML document; ValueError naming the table, key or value that is wrong
    (unknown table or key, wrong type, or a value the filter refuses)."""
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{source}: not TOML ({exc})") from None
    kinds = _kinds()
    values: dict[str, object] = {}
    for table, entries in document.items():
        if table not in ("filter", "detector", "magnetometer"):
            raise ValueError(f"{source}: unknown table [{table}]; use [filter], [detector], "
                             "[magnetometer]")  # fmt: skip
        if not isinstance(entries, dict):
            raise ValueError(f"{source}: {table} must be a table ([{table}])")
        for name, value in entries.items():
            if name not in kinds:
                raise ValueError(f"{source}: [{table}] {name}: no such parameter")
            if _section_of(name) != table:
                raise ValueError(f"{source}: {name} belongs in [{_section_of(name)}]")
            accepted = kinds[name]
            if isinstance(value, bool) and bool not in accepted:
                raise ValueError(f"{source}: [{table}] {name} must be a number, not {value}")
            if not isinstance(value, accepted):
                what = " or ".join(k.__name__ for k in accepted)
                raise ValueError(f"{source}: [{table}] {name} must be {what}, not {value!r}")
            values[name] = float(value) if float in accepted and bool not in accepted else value
    params = NavParams(**values)
    try:
        params.to_array()
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None
    return params

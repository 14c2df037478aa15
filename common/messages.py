"""Message types of the wire contract, msgpack encoding with a schema version, validation.

Every payload is a msgpack map ``{"v": SCHEMA_VERSION, "type": KIND, ...}``. Data messages (imu,
mag, pose) are blocks of ``n >= 1`` samples in columns: ``"n"`` gives the count and every per-sample
field is an array of n values (or n rows of a fixed width), so a live device may send one sample per
message and a replay thousands. Records (calibration, status) hold single values.

Any payload that is not msgpack, lacks a required field, has a mistyped field, a wrong array shape,
a non-finite number where one is not allowed, or an unknown schema version raises PayloadError with
a message that says which field is wrong and how.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from itertools import chain
from typing import Any, ClassVar

import msgpack
import numpy as np

SCHEMA_VERSION = 1
ENCODING = f"application/msgpack;magstep-v{SCHEMA_VERSION}"
"""The zenoh encoding every magstep payload declares: msgpack, with the schema version."""


class PayloadError(ValueError):
    """A payload that does not follow the wire contract; the message says what is wrong."""


@dataclass(frozen=True)
class Field:
    """One field of a message type.

    kind: ``float``, ``int``, ``bool`` or ``str`` for values; ``map`` for a nested msgpack map.
    width: None for one value (per sample for block fields), k for k values, (r, c) for a matrix.
    per_sample: True for block columns (n rows), False for single values.
    finite: refuse NaN and infinities.
    """

    name: str
    kind: str
    unit: str = ""
    width: int | tuple[int, int] | None = None
    per_sample: bool = True
    required: bool = True
    finite: bool = True
    doc: str = ""


_TIME_FIELDS = (
    Field("t_device", "float", "s", doc="device clock: SampleTimeFine / 10 kHz, unwrapped"),
    Field("counter", "int", "", doc="packet counter, unwrapped"),
    Field("t_host", "float", "s", doc="host receive time, Unix epoch"),
)

FIELDS: dict[str, tuple[Field, ...]] = {
    "imu": (
        Field("device", "str", per_sample=False),
        *_TIME_FIELDS,
        Field("acc", "float", "m/s^2", 3, doc="specific force, sensor axes"),
        Field("gyr", "float", "rad/s", 3, doc="rate of turn, sensor axes"),
        Field("delta_v", "float", "m/s", 3, required=False, doc="DeltaV over the sample interval"),
        Field("delta_q", "float", "", 4, required=False, doc="DeltaQ [w x y z] over the interval"),
        Field("status", "int", "", required=False, doc="StatusWord"),
    ),
    "mag": (
        Field("device", "str", per_sample=False),
        *_TIME_FIELDS,
        Field("magnetic_field", "float", "see unit", 3, doc="sensor axes"),
        Field("unit", "str", per_sample=False, doc="'normalised' (device units) or 'uT'"),
        Field(
            "calibration_version",
            "int",
            per_sample=False,
            required=False,
            doc="version of the fit applied (mag/corrected only)",
        ),
    ),
    "pose": (
        Field("device", "str", per_sample=False),
        Field("t_device", "float", "s"),
        Field("t_host", "float", "s"),
        Field("position", "float", "m", 3, doc="ENU from the start point"),
        Field("velocity", "float", "m/s", 3, doc="ENU"),
        Field("quaternion", "float", "", 4, doc="[w x y z], sensor to ENU"),
        Field("heading", "float", "rad", doc="yaw from east, counter-clockwise"),
        Field("position_std", "float", "m", 3),
        Field("velocity_std", "float", "m/s", 3),
        Field("attitude_std", "float", "rad", 3),
        Field("heading_std", "float", "rad"),
        Field("stance", "bool"),
        Field("heading_update", "bool", doc="a magnetometer heading update was used"),
        Field("mag_aided", "bool", per_sample=False, doc="mag/corrected is being received"),
    ),
    "nav_state": (
        Field("device", "str", per_sample=False),
        Field("t_device", "float", "s", per_sample=False, doc="the last sample the filter ran"),
        Field("position", "float", "m", 3, per_sample=False, doc="ENU from the start point"),
        Field("velocity", "float", "m/s", 3, per_sample=False),
        Field("quaternion", "float", "", 4, per_sample=False, doc="[w x y z], sensor to ENU"),
        Field("acc_bias", "float", "m/s^2", 3, per_sample=False),
        Field("gyro_bias", "float", "rad/s", 3, per_sample=False),
        Field(
            "covariance",
            "float",
            "",
            (15, 15),
            per_sample=False,
            doc="error state: position, velocity, attitude, acc bias, gyro bias",
        ),
        Field("nominal_dt_s", "float", "s", per_sample=False),
        Field("half_window", "int", per_sample=False, doc="stance detector half window, samples"),
        Field("stance", "bool", per_sample=False),
        Field("swing_s", "float", "s", per_sample=False),
        Field("stance_threshold", "float", per_sample=False),
        Field("statistic_floor", "float", per_sample=False),
        Field("field_ut", "float", "see unit", per_sample=False, doc="reference field magnitude"),
        Field("inclination", "float", "rad", per_sample=False),
        Field("field_azimuth", "float", "rad", per_sample=False),
        Field("mounting", "int", per_sample=False, doc="1 z up, -1 z down"),
        Field("heading_from_mag", "bool", per_sample=False),
        Field("path_m", "float", "m", per_sample=False),
        Field("instance", "str", per_sample=False, doc="the navigation instance that ran it"),
        Field(
            "last_pose_t",
            "float",
            "s",
            per_sample=False,
            required=False,
            doc="device time of the newest pose this instance published of the device; the next "
            "owner publishes none up to it",
        ),
        Field(
            "given_to",
            "str",
            per_sample=False,
            required=False,
            doc="in the final state of an instance that gave the device away, the instance it "
            "gave it to",
        ),
        Field(
            "stance_field",
            "float",
            "see unit",
            3,
            per_sample=False,
            required=False,
            doc="sum of the body-frame corrected fields of the stance going on, its samples run "
            "so far (the heading update's mean at the stance's end)",
        ),
        Field(
            "stance_field_count",
            "int",
            per_sample=False,
            required=False,
            doc="fields in stance_field",
        ),
        Field(
            "stance_counter0",
            "int",
            per_sample=False,
            required=False,
            doc="packet counter of the first sample of the stance going on",
        ),
        Field(
            "counters",
            "map",
            per_sample=False,
            required=False,
            doc="the filter's counters at this sample (name -> count, "
            "common.ins.filter.CARRIED_COUNTERS), which the next owner counts on from",
        ),
    ),
    "calibration": (
        Field("device", "str", per_sample=False),
        Field("version", "int", per_sample=False),
        Field("created", "float", "s", per_sample=False, doc="Unix epoch"),
        Field("hard_iron", "float", "device units", 3, per_sample=False),
        Field("soft_iron", "float", "", (3, 3), per_sample=False, doc="corrected = G (m - b)"),
        Field("field", "float", "see unit", per_sample=False, doc="local field magnitude"),
        Field("unit", "str", per_sample=False),
        Field("method", "str", per_sample=False),
        Field("quality", "map", per_sample=False),
        Field("source", "str", per_sample=False),
        Field("active", "bool", per_sample=False),
    ),
    "calibration_health": (
        Field("device", "str", per_sample=False),
        Field("t_device", "float", "s", per_sample=False, doc="end of the stance checked"),
        Field("t_host", "float", "s", per_sample=False, doc="Unix epoch"),
        Field("state", "str", per_sample=False, doc="uncalibrated, ok or stale"),
        Field("active_version", "int", per_sample=False, doc="fit checked; -1: none stored"),
        Field("unit", "str", per_sample=False),
        Field("norm", "float", "see unit", per_sample=False, doc="stance mean of |corrected|"),
        Field("norm_std", "float", "see unit", per_sample=False),
        Field("expected_norm", "float", "see unit", per_sample=False, doc="field magnitude"),
        Field("angle_deg", "float", "deg", per_sample=False, finite=False, doc="field to up"),
        Field("angle_std_deg", "float", "deg", per_sample=False, finite=False),
        Field("expected_angle_deg", "float", "deg", per_sample=False, finite=False),
        Field("passed", "bool", per_sample=False, doc="this stance within both bands"),
        Field("failing_fraction", "float", "", per_sample=False, doc="over the alarm window"),
        Field("stale_since_s", "float", "s", per_sample=False, finite=False, doc="NaN: not"),
        Field("stances_checked", "int", per_sample=False),
        Field("alarms", "int", per_sample=False),
    ),
    "status": (
        Field("service", "str", per_sample=False),
        Field("instance", "str", per_sample=False),
        Field("host", "str", per_sample=False),
        Field("pid", "int", per_sample=False),
        Field("started", "float", "s", per_sample=False, doc="Unix epoch"),
        Field("uptime_s", "float", "s", per_sample=False),
        Field("counters", "map", per_sample=False, doc="name -> count"),
        Field("details", "map", per_sample=False, required=False),
    ),
}

BLOCK_KINDS = ("imu", "mag", "pose")

_DTYPES = {"float": np.float64, "int": np.int64, "bool": np.bool_}
_INT64_MAX = int(np.iinfo(np.int64).max)
_SCALAR_TYPES: dict[str, tuple[type, ...]] = {
    "float": (float, int),
    "int": (int,),
    "bool": (bool,),
    "str": (str,),
    "map": (dict,),
}


@dataclass
class Message:
    """Base of the message types; ``KIND`` names the entry of FIELDS that describes it."""

    KIND: ClassVar[str] = ""

    def __len__(self) -> int:
        if self.KIND not in BLOCK_KINDS:
            return 1
        return int(len(getattr(self, FIELDS[self.KIND][1].name)))


@dataclass
class ImuBlock(Message):
    """n inertial samples of one device."""

    KIND: ClassVar[str] = "imu"
    device: str
    t_device: np.ndarray
    counter: np.ndarray
    t_host: np.ndarray
    acc: np.ndarray
    gyr: np.ndarray
    delta_v: np.ndarray | None = None
    delta_q: np.ndarray | None = None
    status: np.ndarray | None = None


@dataclass
class MagBlock(Message):
    """n magnetometer samples of one device, raw or corrected."""

    KIND: ClassVar[str] = "mag"
    device: str
    t_device: np.ndarray
    counter: np.ndarray
    t_host: np.ndarray
    magnetic_field: np.ndarray
    unit: str
    calibration_version: int | None = None


@dataclass
class PoseBlock(Message):
    """n navigation solutions of one device."""

    KIND: ClassVar[str] = "pose"
    device: str
    t_device: np.ndarray
    t_host: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    quaternion: np.ndarray
    heading: np.ndarray
    position_std: np.ndarray
    velocity_std: np.ndarray
    attitude_std: np.ndarray
    heading_std: np.ndarray
    stance: np.ndarray
    heading_update: np.ndarray
    mag_aided: bool


@dataclass
class NavState(Message):
    """The filter state of one device at one sample: what another navigation instance needs to
    carry the track on (``{ns}/dev/{dev}/nav/state``)."""

    KIND: ClassVar[str] = "nav_state"
    device: str
    t_device: float
    position: np.ndarray
    velocity: np.ndarray
    quaternion: np.ndarray
    acc_bias: np.ndarray
    gyro_bias: np.ndarray
    covariance: np.ndarray
    nominal_dt_s: float
    half_window: int
    stance: bool
    swing_s: float
    stance_threshold: float
    statistic_floor: float
    field_ut: float
    inclination: float
    field_azimuth: float
    mounting: int
    heading_from_mag: bool
    path_m: float
    instance: str
    last_pose_t: float | None = None
    given_to: str | None = None
    stance_field: np.ndarray | None = None
    stance_field_count: int | None = None
    stance_counter0: int | None = None
    counters: dict | None = None


@dataclass
class CalibrationRecord(Message):
    """One stored magnetometer fit: corrected = soft_iron @ (raw - hard_iron)."""

    KIND: ClassVar[str] = "calibration"
    device: str
    version: int
    created: float
    hard_iron: list[float]
    soft_iron: list[list[float]]
    field: float
    unit: str
    method: str
    quality: dict[str, Any]
    source: str
    active: bool


@dataclass
class CalibrationHealth(Message):
    """The drift check of a device's active calibration after one stance
    (`common.calibration.drift`)."""

    KIND: ClassVar[str] = "calibration_health"
    device: str
    t_device: float
    t_host: float
    state: str
    active_version: int
    unit: str
    norm: float
    norm_std: float
    expected_norm: float
    angle_deg: float
    angle_std_deg: float
    expected_angle_deg: float
    passed: bool
    failing_fraction: float
    stale_since_s: float
    stances_checked: int
    alarms: int


@dataclass
class Status(Message):
    """What a running service says of itself on its status queryable."""

    KIND: ClassVar[str] = "status"
    service: str
    instance: str
    host: str
    pid: int
    started: float
    uptime_s: float
    counters: dict[str, int]
    details: dict[str, Any] = field(default_factory=dict)


TYPES: dict[str, type[Message]] = {
    cls.KIND: cls
    for cls in (
        ImuBlock,
        MagBlock,
        PoseBlock,
        NavState,
        CalibrationRecord,
        CalibrationHealth,
        Status,
    )  # fmt: skip
}


def _fixed_shape(spec: Field) -> tuple[int, ...]:
    if spec.width is None:
        return ()
    if isinstance(spec.width, tuple):
        return spec.width
    return (spec.width,)


def _encode_value(spec: Field, value: Any) -> Any:
    if spec.kind in _DTYPES and (spec.per_sample or spec.width is not None):
        return np.asarray(value, dtype=_DTYPES[spec.kind]).tolist()
    if spec.kind in ("float",):
        return float(value)
    if spec.kind in ("int",):
        return int(value)
    if spec.kind == "bool":
        return bool(value)
    return value


def encode(message: Message) -> bytes:
    """msgpack bytes of a message, checked against its field table first."""
    kind = message.KIND
    payload: dict[str, Any] = {"v": SCHEMA_VERSION, "type": kind}
    if kind in BLOCK_KINDS:
        n = payload["n"] = len(message)
        if n < 1:
            raise PayloadError(f"field 'n': expected a sample count >= 1, got {n!r}")
        unchecked = []
        for spec, name, dtype, shape, finite, flat in _ENCODE_PLANS[kind]:
            value = getattr(message, name)
            if value is None:
                if spec.required:
                    raise PayloadError(f"missing field {name!r} in {kind!r} message")
                continue
            if (
                dtype is not None
                and type(value) is np.ndarray
                and value.dtype == dtype
                and value.shape == (n, *shape)
            ):
                listed = value.tolist()
                if not finite or math.isfinite(sum(listed) if flat else sum(map(sum, listed))):
                    payload[name] = listed
                    continue
            payload[name] = _encode_value(spec, value)
            unchecked.append(spec)
        _check_columns(payload, unchecked)
        return msgpack.packb(payload, use_bin_type=True)
    for spec in FIELDS[kind]:
        value = getattr(message, spec.name)
        if value is None:
            continue
        payload[spec.name] = _encode_value(spec, value)
    raw = msgpack.packb(payload, use_bin_type=True)
    decode(raw, kind)
    return raw


def _encode_plan(kind: str) -> tuple[tuple[Any, ...], ...]:
    """Per field of a block kind, what encode takes as checked when it comes as an array: the
    field, its name, the array's dtype and row shape (dtype None: not such a column), whether
    its values must be finite, and whether a row is one value."""
    plan = []
    for spec in FIELDS[kind]:
        column = spec.per_sample and spec.kind in _DTYPES and not isinstance(spec.width, tuple)
        dtype = _DTYPES[spec.kind] if column else None
        shape = () if spec.width is None else (spec.width,)
        finite = spec.finite and spec.kind == "float"
        plan.append((spec, spec.name, dtype, shape, finite, spec.width is None))
    return tuple(plan)


def _check_columns(payload: dict[str, Any], specs: list[Field]) -> None:
    """PayloadError unless each of these fields of an encoded block (n rows of its width, of
    its kind, finite where asked) is what decode would take: checked on the lists before
    packing, so that a block is not decoded again to check it."""
    n = payload["n"]
    for spec in specs:
        value = payload[spec.name]
        if spec.per_sample or spec.width is not None:
            if not _small_column_ok(spec, value, n if spec.per_sample else None):
                _check_array(spec, value, n)
        else:
            _check_scalar(spec, value)


SMALL_BLOCK = 8
"""Blocks of up to this many samples (a live device sends one) are checked value by value in
Python, which is several times faster than building and testing NumPy arrays of that size."""
_ACCEPTED_TYPES = {"float": {float, int}, "int": {int}, "bool": {bool}}


def _small_column_ok(spec: Field, value: Any, n: int | None) -> bool:
    """Whether a column is a small one (n <= SMALL_BLOCK) of the right shape whose every value
    has an accepted type (and is finite where asked); False also when it is not small, for
    _check_array to take over and say what is wrong."""
    width = spec.width
    if n is None or n > SMALL_BLOCK or type(value) is not list or len(value) != n:
        return False
    if width is None:
        flat = value
    elif type(width) is int:
        if n == 1:
            flat = value[0]
            if type(flat) is not list or len(flat) != width:
                return False
        else:
            for row in value:
                if type(row) is not list or len(row) != width:
                    return False
            flat = list(chain.from_iterable(value))
    else:
        return False
    if not set(map(type, flat)) <= _ACCEPTED_TYPES[spec.kind]:
        return False
    return not (spec.finite and spec.kind == "float" and not math.isfinite(sum(flat)))


def _column(spec: Field, value: Any) -> np.ndarray:
    """A column already checked for shape and types as an array of its field's dtype;
    PayloadError for an integer beyond the 64-bit signed range of an integer column."""
    try:
        return np.array(value, dtype=_DTYPES[spec.kind])
    except OverflowError:
        raise PayloadError(f"field {spec.name!r}: an integer beyond 64 bits signed") from None


def _check_array(spec: Field, value: Any, n: int | None) -> np.ndarray:
    shape = ((n,) if spec.per_sample else ()) + _fixed_shape(spec)
    if not isinstance(value, list):
        raise PayloadError(
            f"field {spec.name!r}: expected an array of shape {shape}, got {type(value).__name__}"
        )
    try:
        array = np.asarray(value)
    except ValueError as exc:
        raise PayloadError(f"field {spec.name!r}: ragged array ({exc})") from None
    if array.shape != shape:
        raise PayloadError(f"field {spec.name!r}: expected shape {shape}, got {array.shape}")
    if array.size:
        if spec.kind == "bool" and array.dtype != np.bool_:
            raise PayloadError(f"field {spec.name!r}: expected booleans, got {array.dtype}")
        if spec.kind == "int" and array.dtype.kind not in "iu":
            raise PayloadError(f"field {spec.name!r}: expected integers, got {array.dtype}")
        if spec.kind == "int" and array.dtype.kind == "u" and array.max() > _INT64_MAX:
            raise PayloadError(f"field {spec.name!r}: an integer beyond 64 bits signed")
        if spec.kind == "float" and array.dtype.kind not in "iuf":
            raise PayloadError(f"field {spec.name!r}: expected numbers, got {array.dtype}")
    array = array.astype(_DTYPES[spec.kind], copy=False)
    if spec.kind == "float" and spec.finite and array.size and not np.isfinite(array).all():
        bad = int(np.count_nonzero(~np.isfinite(array)))
        raise PayloadError(f"field {spec.name!r}: {bad} non-finite value(s) (NaN or inf)")
    return array


def _check_scalar(spec: Field, value: Any) -> Any:
    accepted = _SCALAR_TYPES[spec.kind]
    if isinstance(value, bool) and spec.kind in ("float", "int"):
        raise PayloadError(f"field {spec.name!r}: expected {spec.kind}, got bool")
    if not isinstance(value, accepted):
        raise PayloadError(f"field {spec.name!r}: expected {spec.kind}, got {type(value).__name__}")
    if spec.kind == "float":
        value = float(value)
        if spec.finite and not math.isfinite(value):
            raise PayloadError(f"field {spec.name!r}: non-finite value {value}")
    if spec.kind == "map" and not all(isinstance(k, str) for k in value):
        raise PayloadError(f"field {spec.name!r}: map keys must be strings")
    return value


def kind_of(payload: bytes) -> str:
    """The ``type`` of a payload, after checking it is a map with a known schema version."""
    return _unpack(payload)["type"]


def _unpack(payload: bytes) -> dict[str, Any]:
    try:
        obj = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on corrupt input
        raise PayloadError(f"not a msgpack payload: {exc.__class__.__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise PayloadError(f"payload must be a msgpack map, got {type(obj).__name__}")
    version = obj.get("v")
    if version != SCHEMA_VERSION:
        raise PayloadError(
            f"unknown schema version {version!r} (this build reads {SCHEMA_VERSION})"
        )
    kind = obj.get("type")
    if type(kind) is not str or kind not in FIELDS:
        raise PayloadError(f"unknown message type {kind!r}; one of {', '.join(FIELDS)}")
    return obj


def _one_sample_plan(kind: str) -> tuple[tuple[Any, ...], ...]:
    """Per field of a block kind, what _one_sample_fields checks: name, required, column
    width (0: one value per sample, None: not a column), accepted types, finite, dtype."""
    plan = []
    for spec in FIELDS[kind]:
        width = (spec.width or 0) if spec.per_sample else None
        finite = spec.finite and spec.kind == "float"
        accepted = frozenset(_ACCEPTED_TYPES.get(spec.kind, ()))
        plan.append((spec, spec.name, spec.required, width, accepted, finite))
    return tuple(plan)


def _one_sample_fields(kind: str, obj: dict[str, Any]) -> dict[str, Any] | None:
    """The fields of a one-sample block map when each is well formed, a column as decode
    returns it (an array of one row); None otherwise (the general path then says what is
    wrong). A live device sends one sample per message, so this is the path of most payloads
    decoded one at a time (common.bulk_decode reads many at once)."""
    values: dict[str, Any] = {}
    for spec, name, required, width, accepted, finite in _ONE_SAMPLE_PLANS[kind]:
        value = obj.get(name)
        if value is None:
            if required:
                return None
            continue
        if width is None:
            values[name] = _check_scalar(spec, value)
            continue
        if type(value) is not list or len(value) != 1:
            return None
        row = value[0] if width else value
        if width and (type(row) is not list or len(row) != width):
            return None
        if not set(map(type, row)) <= accepted:
            return None
        if finite and not math.isfinite(sum(row)):
            return None
        values[name] = _column(spec, value)
    return values


_ONE_SAMPLE_PLANS = {kind: _one_sample_plan(kind) for kind in BLOCK_KINDS}
_ENCODE_PLANS = {kind: _encode_plan(kind) for kind in BLOCK_KINDS}


def decode(payload: bytes, expected: str | None = None) -> Message:
    """The message in a payload; ``expected`` (a KIND) refuses any other type."""
    obj = _unpack(payload)
    kind = obj["type"]
    if expected is not None and kind != expected:
        raise PayloadError(f"expected a {expected!r} message, got {kind!r}")
    n: int | None = None
    if kind in BLOCK_KINDS:
        n = obj.get("n")
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise PayloadError(f"field 'n': expected a sample count >= 1, got {n!r}")
        if n == 1:
            fast = _one_sample_fields(kind, obj)
            if fast is not None:
                return TYPES[kind](**fast)
    values: dict[str, Any] = {}
    for spec in FIELDS[kind]:
        if spec.name not in obj or obj[spec.name] is None:
            if spec.required:
                raise PayloadError(f"missing field {spec.name!r} in {kind!r} message")
            continue
        value = obj[spec.name]
        if spec.per_sample or spec.width is not None:
            if _small_column_ok(spec, value, n if spec.per_sample else None):
                values[spec.name] = _column(spec, value)
            else:
                values[spec.name] = _check_array(spec, value, n)
        else:
            values[spec.name] = _check_scalar(spec, value)
    cls = TYPES[kind]
    if kind == "calibration":
        values["hard_iron"] = values["hard_iron"].tolist()
        values["soft_iron"] = values["soft_iron"].tolist()
    return cls(**values)


def concatenate(blocks: list[Message]) -> Message:
    """One block holding the samples of several blocks of the same kind and device, in order."""
    if not blocks:
        raise ValueError("no blocks to concatenate")
    first = blocks[0]
    values = {}
    for spec in FIELDS[first.KIND]:
        parts = [getattr(b, spec.name) for b in blocks]
        if spec.per_sample and parts[0] is not None:
            values[spec.name] = np.concatenate(parts)
        else:
            values[spec.name] = parts[0]
    return dataclasses.replace(first, **values)


def take(block: Message, rows: slice | np.ndarray) -> Message:
    """The samples ``rows`` of a block (a slice or an index array), as a block of the same kind."""
    values = {}
    for spec in FIELDS[block.KIND]:
        value = getattr(block, spec.name)
        values[spec.name] = value[rows] if spec.per_sample and value is not None else value
    return dataclasses.replace(block, **values)


def json_schema(kind: str) -> dict[str, Any]:
    """A JSON schema of a message type's payload, for readers of recordings."""
    props: dict[str, Any] = {
        "v": {"const": SCHEMA_VERSION},
        "type": {"const": kind},
    }
    if kind in BLOCK_KINDS:
        props["n"] = {"type": "integer", "minimum": 1, "description": "samples in the block"}
    json_types = {
        "float": "number",
        "int": "integer",
        "bool": "boolean",
        "str": "string",
        "map": "object",
    }
    for spec in FIELDS[kind]:
        item: dict[str, Any] = {"type": json_types[spec.kind]}
        for dim in reversed(_fixed_shape(spec)):
            item = {"type": "array", "items": item, "minItems": dim, "maxItems": dim}
        if spec.per_sample:
            item = {"type": "array", "items": item, "description": "one entry per sample"}
        desc = "; ".join(x for x in (spec.unit and f"unit: {spec.unit}", spec.doc) if x)
        if desc:
            item["description"] = desc
        props[spec.name] = item
    required = ["v", "type"] + (["n"] if kind in BLOCK_KINDS else [])
    required += [s.name for s in FIELDS[kind] if s.required]
    return {"title": f"magstep.{kind}", "type": "object", "properties": props, "required": required}

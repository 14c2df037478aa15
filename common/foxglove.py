"""magstep messages as Foxglove-decodable messages: JSON with a JSON schema per channel.

Pure conversion, no I/O: a payload map received on a bus key becomes messages on topics under
``{key}/foxglove``, each with its schema. Both the recorder (MCAP channels beside the msgpack ones)
and `magstep foxglove` (the live WebSocket server) use it.

- pose: ``{key}/foxglove`` ``foxglove.PoseInFrame``, ``{key}/foxglove/tf``
  ``foxglove.FrameTransform`` (parent ``enu``, child the device name), ``{key}/foxglove/track``
  ``foxglove.SceneUpdate`` (the track as line-strip segments, one entity per block, kept
  forever), ``{key}/foxglove/state`` (heading in degrees, stance, heading update, uncertainty)
  for plots;
- imu, mag/raw, mag/corrected: ``{key}/foxglove``, one JSON message per sample (at most
  SENSOR_MAX_RATE_HZ per key) with the vectors as ``{x, y, z}`` and their norms (‖B‖ before and
  after calibration);
- calibration: ``{key}/foxglove``, the fit as JSON with its spread of ‖B‖.

Times are the host times ``t_host`` (Unix epoch) as Foxglove ``{sec, nsec}``; quaternions go from
magstep's ``[w x y z]`` to Foxglove's ``{x, y, z, w}``. Schemas follow the Foxglove message
reference (docs.foxglove.dev/docs/visualization/message-schemas).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

TOPIC_SUFFIX = "/foxglove"
ENU_FRAME = "enu"
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
TRACK_RGBA = (0.1, 0.5, 1.0, 1.0)
TRACK_THICKNESS_PX = 3.0
SENSOR_MAX_RATE_HZ = 100.0
TIME_SLACK_S = 1e-5


@dataclass(frozen=True)
class FoxgloveSchema:
    """A channel schema: name, schema encoding, JSON schema bytes, and the messages' encoding
    (the attributes of the recorder's schema records)."""

    name: str
    data: bytes
    encoding: str = SCHEMA_ENCODING
    message_encoding: str = MESSAGE_ENCODING


@dataclass(frozen=True)
class FoxgloveMessage:
    """One message for a Foxglove channel: topic, schema, log time (ns since the epoch), JSON."""

    topic: str
    schema: FoxgloveSchema
    log_time_ns: int
    data: bytes


def _obj(**props: Any) -> dict[str, Any]:
    return {"type": "object", "properties": props}


def _num() -> dict[str, str]:
    return {"type": "number"}


def _arr(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


_TIME = _obj(sec={"type": "integer", "minimum": 0}, nsec={"type": "integer", "minimum": 0})
_VEC3 = _obj(x=_num(), y=_num(), z=_num())
_QUAT = _obj(x=_num(), y=_num(), z=_num(), w=_num())
_POSE = _obj(position=_VEC3, orientation=_QUAT)
_COLOR = _obj(r=_num(), g=_num(), b=_num(), a=_num())
_STR = {"type": "string"}
_INT = {"type": "integer"}
_BOOL = {"type": "boolean"}
_LINE = _obj(
    type={"type": "integer", "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
    pose=_POSE,
    thickness=_num(),
    scale_invariant=_BOOL,
    points=_arr(_VEC3),
    color=_COLOR,
    colors=_arr(_COLOR),
    indices=_arr(_INT),
)
_ENTITY = _obj(
    timestamp=_TIME,
    frame_id=_STR,
    id=_STR,
    lifetime=_obj(sec=_INT, nsec=_INT),
    frame_locked=_BOOL,
    metadata=_arr(_obj(key=_STR, value=_STR)),
    **{
        kind: _arr({"type": "object"})
        for kind in ("arrows", "cubes", "spheres", "cylinders", "triangles", "texts", "models")
    },
    lines=_arr(_LINE),
)
_SAMPLE = {"timestamp": _TIME, "device": _STR, "t_device": _num(), "counter": _INT}

SCHEMA_DEFINITIONS: dict[str, dict[str, Any]] = {
    "foxglove.PoseInFrame": _obj(timestamp=_TIME, frame_id=_STR, pose=_POSE),
    "foxglove.FrameTransform": _obj(
        timestamp=_TIME,
        parent_frame_id=_STR,
        child_frame_id=_STR,
        translation=_VEC3,
        rotation=_QUAT,
    ),
    "foxglove.SceneUpdate": _obj(
        deletions=_arr(_obj(timestamp=_TIME, type=_INT, id=_STR)), entities=_arr(_ENTITY)
    ),
    "magstep.foxglove.pose_state": _obj(
        timestamp=_TIME,
        device=_STR,
        t_device=_num(),
        x_m=_num(),
        y_m=_num(),
        z_m=_num(),
        speed_m_s=_num(),
        heading_deg=_num(),
        heading_std_deg=_num(),
        position_std_m=_num(),
        stance={"type": "integer", "description": "1 in stance (zero velocity), else 0"},
        heading_update={"type": "integer", "description": "1 when a mag heading update was used"},
        mag_aided={"type": "integer", "description": "1 while mag/corrected is received"},
    ),
    "magstep.foxglove.imu": _obj(
        **_SAMPLE,
        acc_m_s2=_VEC3,
        gyr_rad_s=_VEC3,
        acc_norm_m_s2=_num(),
        gyr_norm_rad_s=_num(),
    ),
    "magstep.foxglove.mag": _obj(
        **_SAMPLE,
        field=_VEC3,
        norm=_num(),
        unit=_STR,
        calibration_version={"type": ["integer", "null"]},
    ),
    "magstep.foxglove.calibration": _obj(
        timestamp=_TIME,
        device=_STR,
        version=_INT,
        method=_STR,
        field=_num(),
        unit=_STR,
        active=_BOOL,
        source=_STR,
        hard_iron=_VEC3,
        soft_iron=_arr(_arr(_num())),
        spread_percent={"type": ["number", "null"]},
        quality={"type": "object"},
    ),
}


def _schema(name: str) -> FoxgloveSchema:
    body = {"title": name, **SCHEMA_DEFINITIONS[name]}
    return FoxgloveSchema(name, json.dumps(body, sort_keys=True, separators=(",", ":")).encode())


SCHEMAS: dict[str, FoxgloveSchema] = {name: _schema(name) for name in SCHEMA_DEFINITIONS}


_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)


def _dumps(value: dict[str, Any]) -> bytes:
    return _ENCODER.encode(value).encode()


LAST_TIME_S = 18_446_744_073.0
"""The last whole second an unsigned 64-bit count of ns since the epoch holds (2**64 ns)."""


def stamp(t_s: float) -> tuple[dict[str, int], int]:
    """A Unix time in seconds as a Foxglove time ``{sec, nsec}`` and as ns since the epoch.
    ValueError for a time that is not finite, before the epoch or past what an unsigned 64-bit
    count of ns holds (Foxglove times and MCAP log times are unsigned)."""
    if not 0.0 <= t_s < LAST_TIME_S:
        raise ValueError(f"host time {t_s!r} s is not a time an MCAP log time can hold")
    total = int(round(t_s * 1e9))
    sec, nsec = divmod(total, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}, total


def _vec(v: Any) -> dict[str, float]:
    x, y, z = v
    return {"x": float(x), "y": float(y), "z": float(z)}


def _quat(q_wxyz: Any) -> dict[str, float]:
    w, x, y, z = q_wxyz
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def _norm(v: dict[str, float]) -> float:
    return math.sqrt(v["x"] ** 2 + v["y"] ** 2 + v["z"] ** 2)


_BAD_SAMPLE = (TypeError, ValueError, KeyError, IndexError)


class FoxgloveConverter:
    """Turns magstep payload maps (msgpack-unpacked, as on the bus) into Foxglove messages.

    A sample whose fields are missing, mistyped or not finite is left out and counted in
    ``skipped``; nothing in a payload makes ``convert`` raise. imu and mag samples are decimated
    to at most ``sensor_max_rate_hz`` per key by host time (counted in ``decimated``; the msgpack
    channels keep every sample): plots stay faithful and the recorder keeps its throughput. Per
    pose key it keeps the last point of the track and a segment counter, so consecutive
    SceneUpdate segments join.
    """

    def __init__(self, sensor_max_rate_hz: float = SENSOR_MAX_RATE_HZ) -> None:
        self.skipped = 0
        self.decimated = 0
        self.sensor_interval_s = 1.0 / sensor_max_rate_hz
        self._track_end: dict[str, dict[str, float]] = {}
        self._segments: dict[str, int] = {}
        self._last_sensor_t: dict[str, float] = {}

    def due(self, key: str, t_host: Any) -> bool:
        """Whether a sensor sample at host time ``t_host`` (s) is due on ``key`` (the first, one
        at least sensor_interval_s after the last converted, one after time went backwards, or
        one without a numeric time); one that is not is counted in ``decimated``."""
        return self.first_due(key, [t_host]) == 0

    def first_due(self, key: str, times: list[float], start: int = 0) -> int:
        """The index of the first sample of ``times`` (host times, s) from ``start`` that is due
        on ``key`` (``due``), ``len(times)`` when none is; those before it are counted in
        ``decimated``."""
        last = self._last_sensor_t.get(key)
        if last is None:
            return start if start < len(times) else len(times)
        window = self.sensor_interval_s - TIME_SLACK_S
        for at in range(start, len(times)):
            t_host = times[at]
            if type(t_host) not in (float, int) or not 0.0 <= t_host - last < window:
                self.decimated += at - start
                return at
        self.decimated += len(times) - start
        return len(times)

    def convert(self, key: str, body: dict[str, Any]) -> list[FoxgloveMessage]:
        """The Foxglove messages of one payload map received on bus ``key`` (empty for status
        and for what is not a magstep map)."""
        kind = body.get("type") if isinstance(body, dict) else None
        if kind in ("pose", "imu", "mag"):
            n = body.get("n")
            if type(n) is not int or n < 1:
                self.skipped += 1
                return []
            convert = {"pose": self._pose_sample, "imu": _imu_sample, "mag": _mag_sample}[kind]
            out: list[FoxgloveMessage] = []
            points: list[dict[str, float]] = []
            times = body.get("t_host") if kind != "pose" else None
            for k in range(n):
                if isinstance(times, list) and k < len(times) and not self.due(key, times[k]):
                    continue
                try:
                    out.extend(convert(key, body, k, points))
                except _BAD_SAMPLE:
                    self.skipped += 1
                    continue
                if times is not None:
                    self._last_sensor_t[key] = times[k]
            if points:
                try:
                    out.append(self._track(key + TOPIC_SUFFIX, body, points))
                except _BAD_SAMPLE:
                    self.skipped += 1
            return out
        if kind == "calibration":
            try:
                return [_calibration(key, body)]
            except _BAD_SAMPLE:
                self.skipped += 1
        return []

    @staticmethod
    def _pose_sample(
        key: str, body: dict[str, Any], k: int, points: list[dict[str, float]]
    ) -> list[FoxgloveMessage]:
        topic = key + TOPIC_SUFFIX
        ts, ns = stamp(float(body["t_host"][k]))
        position, orientation = _vec(body["position"][k]), _quat(body["quaternion"][k])
        std = body["position_std"][k]
        state = {
            "timestamp": ts,
            "device": str(body["device"]),
            "t_device": float(body["t_device"][k]),
            "x_m": position["x"],
            "y_m": position["y"],
            "z_m": position["z"],
            "speed_m_s": _norm(_vec(body["velocity"][k])),
            "heading_deg": math.degrees(float(body["heading"][k])),
            "heading_std_deg": math.degrees(float(body["heading_std"][k])),
            "position_std_m": math.hypot(float(std[0]), float(std[1])),
            "stance": int(bool(body["stance"][k])),
            "heading_update": int(bool(body["heading_update"][k])),
            "mag_aided": int(bool(body["mag_aided"])),
        }
        transform = {
            "timestamp": ts,
            "parent_frame_id": ENU_FRAME,
            "child_frame_id": state["device"],
            "translation": position,
            "rotation": orientation,
        }
        pose = {"position": position, "orientation": orientation}
        encoded = [
            FoxgloveMessage(
                topic,
                SCHEMAS["foxglove.PoseInFrame"],
                ns,
                _dumps({"timestamp": ts, "frame_id": ENU_FRAME, "pose": pose}),
            ),
            FoxgloveMessage(
                topic + "/tf", SCHEMAS["foxglove.FrameTransform"], ns, _dumps(transform)
            ),
            FoxgloveMessage(
                topic + "/state", SCHEMAS["magstep.foxglove.pose_state"], ns, _dumps(state)
            ),
        ]
        points.append(position)
        return encoded

    def _track(
        self, topic: str, body: dict[str, Any], points: list[dict[str, float]]
    ) -> FoxgloveMessage:
        ts, ns = stamp(float(body["t_host"][-1]))
        device = str(body["device"])
        previous = self._track_end.get(topic)
        self._track_end[topic] = points[-1]
        segment = self._segments.get(topic, 0)
        self._segments[topic] = segment + 1
        r, g, b, a = TRACK_RGBA
        line = {
            "type": 0,
            "pose": {
                "position": {"x": 0.0, "y": 0.0, "z": 0.0},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            },
            "thickness": TRACK_THICKNESS_PX,
            "scale_invariant": True,
            "points": ([previous] if previous else []) + points,
            "color": {"r": r, "g": g, "b": b, "a": a},
            "colors": [],
            "indices": [],
        }
        entity = {
            "timestamp": ts,
            "frame_id": ENU_FRAME,
            "id": f"{device}/track/{segment}",
            "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False,
            "metadata": [{"key": "device", "value": device}],
            **{kind: [] for kind in ("arrows", "cubes", "spheres", "cylinders")},
            "lines": [line],
            **{kind: [] for kind in ("triangles", "texts", "models")},
        }
        update = {"deletions": [], "entities": [entity]}
        return FoxgloveMessage(
            topic + "/track", SCHEMAS["foxglove.SceneUpdate"], ns, _dumps(update)
        )


def _sample_head(body: dict[str, Any], k: int) -> tuple[dict[str, Any], int]:
    ts, ns = stamp(float(body["t_host"][k]))
    head = {
        "timestamp": ts,
        "device": str(body["device"]),
        "t_device": float(body["t_device"][k]),
        "counter": int(body["counter"][k]),
    }
    return head, ns


def _imu_sample(key: str, body: dict[str, Any], k: int, _points: list) -> list[FoxgloveMessage]:
    head, ns = _sample_head(body, k)
    acc, gyr = _vec(body["acc"][k]), _vec(body["gyr"][k])
    sample = {
        **head,
        "acc_m_s2": acc,
        "gyr_rad_s": gyr,
        "acc_norm_m_s2": _norm(acc),
        "gyr_norm_rad_s": _norm(gyr),
    }
    return [
        FoxgloveMessage(key + TOPIC_SUFFIX, SCHEMAS["magstep.foxglove.imu"], ns, _dumps(sample))
    ]


def _mag_sample(key: str, body: dict[str, Any], k: int, _points: list) -> list[FoxgloveMessage]:
    head, ns = _sample_head(body, k)
    field = _vec(body["magnetic_field"][k])
    version = body.get("calibration_version")
    sample = {
        **head,
        "field": field,
        "norm": _norm(field),
        "unit": str(body["unit"]),
        "calibration_version": int(version) if version is not None else None,
    }
    return [
        FoxgloveMessage(key + TOPIC_SUFFIX, SCHEMAS["magstep.foxglove.mag"], ns, _dumps(sample))
    ]


def _calibration(key: str, body: dict[str, Any]) -> FoxgloveMessage:
    ts, ns = stamp(float(body["created"]))
    quality = body.get("quality") or {}
    spread = quality.get("magnitude_spread_percent") if isinstance(quality, dict) else None
    record = {
        "timestamp": ts,
        "device": str(body["device"]),
        "version": int(body["version"]),
        "method": str(body["method"]),
        "field": float(body["field"]),
        "unit": str(body["unit"]),
        "active": bool(body["active"]),
        "source": str(body["source"]),
        "hard_iron": _vec(body["hard_iron"]),
        "soft_iron": [[float(v) for v in row] for row in body["soft_iron"]],
        "spread_percent": float(spread) if isinstance(spread, (int, float)) else None,
        "quality": json_safe(quality),
    }
    return FoxgloveMessage(
        key + TOPIC_SUFFIX, SCHEMAS["magstep.foxglove.calibration"], ns, _dumps(record)
    )


def json_safe(value: Any) -> Any:
    """A nested value (maps, lists, numbers, strings) with non-finite floats as None, so that
    strict JSON (``allow_nan=False``, a browser's JSON.parse) accepts it."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value

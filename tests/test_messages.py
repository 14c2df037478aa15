import math

import msgpack
import numpy as np
import pytest

from common import messages as m


def imu_block(n=3, **extra):
    rng = np.random.default_rng(1)
    return m.ImuBlock(
        device="d1",
        t_device=np.arange(n) * 0.01,
        counter=np.arange(n) + 65530,
        t_host=1.7e9 + np.arange(n) * 0.01,
        acc=rng.normal(size=(n, 3)),
        gyr=rng.normal(size=(n, 3)),
        **extra,
    )


def every_message():
    n = 4
    rng = np.random.default_rng(2)
    q = rng.normal(size=(n, 4))
    yield imu_block(1)
    yield imu_block(
        n,
        delta_v=rng.normal(size=(n, 3)),
        delta_q=q / np.linalg.norm(q, axis=1, keepdims=True),
        status=np.arange(n),
    )
    yield m.MagBlock(
        "d1", np.arange(n) * 0.01, np.arange(n), np.zeros(n), rng.normal(size=(n, 3)), "normalised"
    )
    yield m.MagBlock(
        "d1",
        np.arange(n) * 0.01,
        np.arange(n),
        np.zeros(n),
        rng.normal(size=(n, 3)),
        "uT",
        calibration_version=7,
    )
    yield m.PoseBlock(
        device="d1",
        t_device=np.arange(n) * 0.01,
        t_host=np.zeros(n),
        position=rng.normal(size=(n, 3)),
        velocity=rng.normal(size=(n, 3)),
        quaternion=q,
        heading=rng.normal(size=n),
        position_std=np.ones((n, 3)),
        velocity_std=np.ones((n, 3)),
        attitude_std=np.ones((n, 3)),
        heading_std=np.ones(n),
        stance=np.array([True, False, True, False]),
        heading_update=np.zeros(n, bool),
        mag_aided=False,
    )
    yield m.CalibrationRecord(
        device="d1",
        version=3,
        created=1.7e9,
        hard_iron=[0.1, -0.2, 0.3],
        soft_iron=[[1.0, 0.01, 0.0], [0.01, 0.98, 0.0], [0.0, 0.0, 1.02]],
        field=49.8,
        unit="uT",
        method="paper",
        quality={"rms_ut": 0.3, "coverage": 0.9},
        source="session",
        active=True,
    )
    yield m.Status(
        service="calibration",
        instance="h-1",
        host="h",
        pid=12,
        started=1.7e9,
        uptime_s=3.5,
        counters={"received": 10, "rejected": 1},
        details={"file": "x"},
    )


def assert_same(a, b):
    assert type(a) is type(b)
    for spec in m.FIELDS[a.KIND]:
        va, vb = getattr(a, spec.name), getattr(b, spec.name)
        if va is None:
            assert vb is None, spec.name
        elif isinstance(va, np.ndarray) or isinstance(vb, np.ndarray):
            np.testing.assert_array_equal(np.asarray(va), np.asarray(vb), err_msg=spec.name)
        else:
            assert va == vb, spec.name


@pytest.mark.parametrize("message", list(every_message()), ids=lambda x: x.KIND)
def test_round_trip_every_type(message):
    raw = m.encode(message)
    back = m.decode(raw, message.KIND)
    assert_same(message, back)
    assert m.kind_of(raw) == message.KIND
    assert msgpack.unpackb(raw)["v"] == m.SCHEMA_VERSION


def test_block_length_and_concatenation():
    a, b = imu_block(2), imu_block(5)
    joined = m.concatenate([a, b])
    assert len(joined) == 7
    np.testing.assert_array_equal(joined.counter, np.concatenate([a.counter, b.counter]))


def corrupt(field, value, base=None):
    obj = msgpack.unpackb(m.encode(base or imu_block(3)))
    if value is KeyError:
        del obj[field]
    else:
        obj[field] = value
    return msgpack.packb(obj)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1\x00", "not a msgpack"),
        (b"", "not a msgpack"),
        (msgpack.packb([1, 2, 3]), "must be a msgpack map"),
        (corrupt("v", 99), "unknown schema version 99"),
        (corrupt("v", KeyError), "unknown schema version None"),
        (corrupt("type", "weather"), "unknown message type"),
        (corrupt("type", ["imu"]), "unknown message type"),
        (corrupt("type", {"imu": 1}), "unknown message type"),
        (corrupt("acc", KeyError), "missing field 'acc'"),
        (corrupt("acc", [[1.0, 2.0]] * 3), r"expected shape \(3, 3\)"),
        (corrupt("acc", [[1.0, 2.0, 3.0]] * 2), r"expected shape \(3, 3\)"),
        (corrupt("acc", [[1.0, 2.0, 3.0], [1.0, 2.0], [1.0]]), "ragged|shape"),
        (corrupt("acc", "fast"), "expected an array"),
        (corrupt("acc", [["a", "b", "c"]] * 3), "expected numbers"),
        (corrupt("acc", [[math.nan, 0.0, 0.0]] * 3), "non-finite"),
        (corrupt("gyr", [[math.inf, 0.0, 0.0]] * 3), "non-finite"),
        (corrupt("counter", [0.5, 1.5, 2.5]), "expected integers"),
        (corrupt("counter", [1, 2**63 + 5, 3]), "integer beyond 64 bits"),
        (corrupt("counter", [1, 2, 2**64 - 1]), "integer beyond 64 bits"),
        (corrupt("counter", [2**63 + k for k in range(20)], imu_block(20)), "integer beyond 64"),
        (corrupt("n", 0), "sample count"),
        (corrupt("n", "3"), "sample count"),
        (corrupt("device", 5), "expected str"),
    ],
)
def test_bad_payloads_raise_payload_error_saying_what(payload, reason):
    with pytest.raises(m.PayloadError, match=reason):
        m.decode(payload)


ONE_SAMPLE_BAD = [
    (corrupt("acc", KeyError, imu_block(1)), "missing field 'acc'"),
    (corrupt("acc", [[1.0, 2.0]], imu_block(1)), r"expected shape \(1, 3\)"),
    (corrupt("acc", [1.0, 2.0, 3.0], imu_block(1)), r"expected shape \(1, 3\)"),
    (corrupt("acc", [["a", "b", "c"]], imu_block(1)), "expected numbers"),
    (corrupt("gyr", [[math.nan, 0.0, 0.0]], imu_block(1)), "non-finite"),
    (corrupt("t_device", [math.inf], imu_block(1)), "non-finite"),
    (corrupt("counter", [0.5], imu_block(1)), "expected integers"),
    (corrupt("counter", [[1]], imu_block(1)), r"expected shape \(1,\)"),
    (corrupt("counter", [2**63], imu_block(1)), "integer beyond 64 bits"),
    (corrupt("device", 5, imu_block(1)), "expected str"),
    (corrupt("n", 2, imu_block(1)), r"expected shape \(2"),
]


@pytest.mark.parametrize(("payload", "reason"), ONE_SAMPLE_BAD)
def test_one_sample_blocks_are_checked_as_strictly(payload, reason):
    with pytest.raises(m.PayloadError, match=reason):
        m.decode(payload)


def test_one_sample_blocks_decode_as_the_general_path_does():
    for block in (imu_block(1), imu_block(1, status=np.array([7]))):
        one = m.decode(m.encode(block), "imu")
        two = m.decode(m.encode(m.concatenate([block, block])), "imu")
        for name in ("t_device", "counter", "t_host", "acc", "gyr", "status"):
            value = getattr(one, name)
            if value is None:
                assert getattr(block, name) is None
                continue
            assert value.dtype == getattr(two, name).dtype
            np.testing.assert_array_equal(value, getattr(two, name)[:1])
            np.testing.assert_array_equal(value, getattr(block, name))
        assert one.device == block.device


def test_wrong_type_for_expected_kind():
    raw = m.encode(imu_block())
    with pytest.raises(m.PayloadError, match="expected a 'pose' message"):
        m.decode(raw, "pose")


def test_record_field_types_are_checked():
    rec = list(every_message())[-2]
    obj = msgpack.unpackb(m.encode(rec))
    obj["soft_iron"] = [[1, 0], [0, 1]]
    with pytest.raises(m.PayloadError, match="soft_iron"):
        m.decode(msgpack.packb(obj))
    obj = msgpack.unpackb(m.encode(rec))
    obj["active"] = "yes"
    with pytest.raises(m.PayloadError, match="active"):
        m.decode(msgpack.packb(obj))
    obj = msgpack.unpackb(m.encode(rec))
    obj["quality"] = {1: 2}
    with pytest.raises(m.PayloadError, match="map key"):
        m.decode(msgpack.packb(obj))


def test_encode_refuses_an_invalid_message():
    bad = imu_block(3)
    bad.acc = np.full((3, 3), np.nan)
    with pytest.raises(m.PayloadError, match="non-finite"):
        m.encode(bad)
    bad = imu_block(3)
    bad.gyr = np.zeros((2, 3))
    with pytest.raises(m.PayloadError, match="gyr"):
        m.encode(bad)
    bad = imu_block(1)
    bad.acc = np.array([[1.0, np.inf, -np.inf]])
    with pytest.raises(m.PayloadError, match="acc.*non-finite"):
        m.encode(bad)


def test_json_schema_names_every_field():
    for kind, fields in m.FIELDS.items():
        schema = m.json_schema(kind)
        assert set(schema["properties"]) >= {f.name for f in fields}
        assert {f.name for f in fields if f.required} <= set(schema["required"])

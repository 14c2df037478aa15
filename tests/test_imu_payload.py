"""common.imu_payload: one inertial sample packed directly is the payload messages.encode gives
for its one-sample ImuBlock, byte for byte, with and without the status word; what encode
refuses is refused with the same message."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common import messages
from common.imu_payload import ImuEncoder

STATUS_WORDS = [None, 0, 1, 127, 128, 255, 256, 65_535, 65_536, 2**31, 2**32 - 1]


def one_sample_block(device, t, counter, t_host, acc, gyr, status) -> messages.ImuBlock:
    """The block of one sample, as acquisition makes it (services.acquisition.service.blocks)."""
    return messages.ImuBlock(
        device=device,
        t_device=np.array([t]),
        counter=np.array([counter], dtype=np.int64),
        t_host=np.array([t_host]),
        acc=np.array([acc]),
        gyr=np.array([gyr]),
        status=None if status is None else np.array([status], dtype=np.int64),
    )


def test_every_finite_sample_is_the_bytes_of_its_block_and_reads_back_exactly():
    rng = np.random.default_rng(11)
    for device in ("d", "0A000001", "a-much-longer-device-name-of-forty-chars"):
        encoder = ImuEncoder(device)
        for k in range(600):
            counter = int(rng.integers(0, 2**41)) if k % 3 else k
            t, t_host = float(rng.uniform(0, 1e5)), 1.7e9 + float(rng.uniform(0, 1e6))
            scale = 10.0 ** rng.integers(-5, 5)
            acc = (rng.normal(0, 20.0, 3) * scale).tolist()
            gyr = (rng.normal(0, 5.0, 3) * scale).tolist()
            status = STATUS_WORDS[k % len(STATUS_WORDS)]
            payload = encoder.encode(t, counter, t_host, acc, gyr, status)
            block = one_sample_block(device, t, counter, t_host, acc, gyr, status)
            assert payload == messages.encode(block)
            read = messages.decode(payload, "imu")
            assert read.device == device and read.counter.tolist() == [counter]
            assert read.t_device[0] == t and read.t_host[0] == t_host
            assert read.acc[0].tolist() == acc and read.gyr[0].tolist() == gyr
            assert (read.status is None) == (status is None)
            if status is not None:
                assert read.status.tolist() == [status]


def test_numbers_of_other_types_pack_as_the_blocks_int64_and_float64_columns_take_them():
    encoder = ImuEncoder("d")
    cases = [
        (np.float64(1.5), np.int64(9), 1.7e9, (0, 1, 2), (True, False, 0), np.uint32(7)),
        (2.0, 5.0, 1.7e9, np.float32([0.1, 0.2, 9.8]), np.array([0.0, -0.0, 1.0]), True),
        (3.0, 2**63 - 1, 1.7e9, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0), 2**40),
    ]
    for t, counter, t_host, acc, gyr, status in cases:
        payload = encoder.encode(t, counter, t_host, acc, gyr, status)
        block = one_sample_block("d", t, counter, t_host, acc, gyr, status)
        assert payload == messages.encode(block)
        assert messages.decode(payload, "imu").counter.tolist() == [int(counter)]


def test_a_counter_beyond_64_bits_is_refused_as_the_block_refuses_it():
    with pytest.raises(OverflowError):
        one_sample_block("d", 1.0, 2**63, 1.7e9, (0.0,) * 3, (0.0,) * 3, None)
    with pytest.raises(OverflowError):
        ImuEncoder("d").encode(1.0, 2**63, 1.7e9, (0.0,) * 3, (0.0,) * 3)


def test_float32_readings_as_an_mti_gives_them_pack_as_their_block_does():
    encoder = ImuEncoder("077005A1")
    acc = tuple(float(x) for x in np.float32([0.12345678, -9.80665, 3.3e-7]))
    gyr = tuple(float(x) for x in np.float32([1e-3, -2.5, 0.0]))
    payload = encoder.encode(12.3456, 99, 1.7e9, acc, gyr, 3)
    block = one_sample_block("077005A1", 12.3456, 99, 1.7e9, acc, gyr, 3)
    assert payload == messages.encode(block)


@pytest.mark.parametrize("bad", ["t", "t_host", "ax", "ay", "az", "gx", "gy", "gz"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_non_finite_value_is_refused_with_encodes_message(bad, value):
    values = dict.fromkeys(("t", "ax", "ay", "az", "gx", "gy", "gz"), 0.5)
    values["t_host"] = 1.7e9
    values[bad] = value
    acc = (values["ax"], values["ay"], values["az"])
    gyr = (values["gx"], values["gy"], values["gz"])
    encoder = ImuEncoder("d")
    with pytest.raises(messages.PayloadError) as general_error:
        messages.encode(one_sample_block("d", values["t"], 7, values["t_host"], acc, gyr, 1))
    with pytest.raises(messages.PayloadError) as packed_error:
        encoder.encode(values["t"], 7, values["t_host"], acc, gyr, 1)
    assert str(packed_error.value) == str(general_error.value)


def test_acquisition_refuses_a_non_finite_lone_sample_and_publishes_the_rest(
    router_endpoint, caplog
):
    """A lone sample with a NaN reading is counted as rejected and logged; its magnetometer
    field, the samples around it and their counters go out."""
    from conftest import wait_until

    from common import bus, keys
    from common.mt.samples import Sample
    from services.acquisition.service import Acquisition, AcquisitionSettings
    from services.runtime import Service

    received: dict[str, list[messages.Message]] = {"imu": [], "mag": []}

    def collect(kind):
        return lambda sample: received[kind].append(
            messages.decode(sample.payload.to_bytes(), kind)
        )

    settings = bus.BusSettings(connect=(router_endpoint,))
    with Service("acquisition", settings, instance="nan") as service:
        session = service.session
        session.declare_subscriber(keys.imu("magstep", "foot"), collect("imu"))
        session.declare_subscriber(keys.mag_raw("magstep", "foot"), collect("mag"))
        acquisition = Acquisition(service, AcquisitionSettings(device="emulate", name="foot"))
        assert acquisition.wait_for_subscribers(10.0)
        for counter in range(3):
            acc = (0.1, math.nan if counter == 1 else 0.2, 9.8)
            sample = Sample(counter, 100 * counter, 0.01 * counter, 1.7e9, acc, (0.0, 0.0, 0.0),
                            (1.0, 0.0, 0.0), status=3)  # fmt: skip
            acquisition._publish([sample])
        assert wait_until(lambda: len(received["imu"]) == 2 and len(received["mag"]) == 3, 10)
        counters = service.counters()
    assert [b.counter.tolist() for b in received["imu"]] == [[0], [2]]
    assert [b.counter.tolist() for b in received["mag"]] == [[0], [1], [2]]
    assert counters["rejected"] == 1 and counters["samples"] == 3
    refused = [r.getMessage() for r in caplog.records if "block_rejected" in r.getMessage()]
    assert len(refused) == 1 and "kind=imu" in refused[0] and "non-finite" in refused[0]

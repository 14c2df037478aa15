"""common.calibration.corrected_payload: a corrected sample packed directly is the payload
messages.encode gives for its one-sample MagBlock, byte for byte; what encode refuses is
refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common import messages
from common.calibration.corrected_payload import CorrectedEncoder


def general(device: str, unit: str, version: int, t: float, counter: int, t_host: float,
            field: np.ndarray) -> bytes:  # fmt: skip
    return messages.encode(
        messages.MagBlock(
            device=device,
            t_device=np.array([t]),
            counter=np.array([counter]),
            t_host=np.array([t_host]),
            magnetic_field=field.reshape(1, 3),
            unit=unit,
            calibration_version=version,
        )  # fmt: skip
    )


def test_any_finite_sample_packs_as_encode_packs_it_and_decodes_to_its_values():
    rng = np.random.default_rng(5)
    counters = [0, 1, 127, 128, 255, 256, 65_535, 65_536, 2**32 - 1, 2**32, 2**40 + 3]
    for device, unit, version in (("d", "uT", 0), ("0A000001", "normalised", 70_000)):
        encoder = CorrectedEncoder(device, unit, version)
        for k in range(400):
            counter = counters[k % len(counters)] + int(rng.integers(0, 3))
            t, t_host = float(rng.uniform(0, 1e5)), 1.7e9 + float(rng.uniform(0, 1e6))
            field = rng.normal(0, 60.0, 3) * 10.0 ** rng.integers(-6, 6)
            payload = encoder.encode(t, counter, t_host, field)
            assert payload == general(device, unit, version, t, counter, t_host, field)
            block = messages.decode(payload, "mag")
            assert block.counter.tolist() == [counter]
            assert block.t_device[0] == t and block.t_host[0] == t_host
            np.testing.assert_array_equal(block.magnetic_field[0], field)
            assert block.calibration_version == version and block.unit == unit


@pytest.mark.parametrize("bad", ["t", "t_host", "x", "y", "z"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_non_finite_value_is_refused_as_encode_refuses_it(bad, value):
    values = {"t": 1.0, "t_host": 1.7e9, "x": 10.0, "y": -20.0, "z": 30.0}
    values[bad] = value
    field = np.array([values["x"], values["y"], values["z"]])
    with pytest.raises(messages.PayloadError) as general_error:
        general("d", "uT", 1, values["t"], 7, values["t_host"], field)
    with pytest.raises(messages.PayloadError) as packed_error:
        CorrectedEncoder("d", "uT", 1).encode(values["t"], 7, values["t_host"], field)
    assert str(packed_error.value) == str(general_error.value)

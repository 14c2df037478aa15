"""common.ins.pose_row: a filter output row packed directly is the payload messages.encode
gives for its PoseBlock, byte for byte; what encode refuses is refused."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import shared_data_path

from common import messages
from common.ins import kernel as K
from common.ins.filter import Navigator, NavParams
from common.ins.pose_row import PoseEncoder, pose_block


def general(device: str, row: np.ndarray, t_host: float, mag_aided: bool) -> bytes:
    return messages.encode(pose_block(device, row[None, :], t_host, mag_aided))


@pytest.mark.data
def test_the_poses_of_a_real_walk_pack_as_encode_packs_them():
    walk = np.loadtxt(shared_data_path("foot/pyshoe-vicon-2017-11-22-11-22-03.csv"),
                      delimiter=",", skiprows=1)  # fmt: skip
    navigator = Navigator(NavParams(mag=True))
    encoder = PoseEncoder("pyshoe-left")
    packed = 0
    stances = set()
    for k in range(0, min(len(walk), 4000)):
        navigator.push_rows(walk[k, 0], walk[k, 1:4], walk[k, 4:7])
        if k % 2:
            continue
        row = navigator.predict_row()
        if not len(row):
            continue
        t_host = 1.7e9 + walk[k, 0]
        assert encoder.encode(row[0], t_host, k % 4 == 0) == general(
            "pyshoe-left", row[0], t_host, k % 4 == 0
        )
        stances.add(bool(row[0, K.OUT.stance] > 0.5))
        packed += 1
    assert packed > 1000 and stances == {True, False}


def test_any_finite_row_packs_as_encode_packs_it_and_decodes_to_its_values():
    rng = np.random.default_rng(3)
    for name in ("d", "a-rather-long-device-name-of-forty-chars!"):
        encoder = PoseEncoder(name)
        for _ in range(500):
            row = rng.normal(size=K.N_OUT) * 10.0 ** rng.integers(-6, 7)
            row[K.OUT.stance], row[K.OUT.heading_update] = rng.integers(2, size=2)
            aided = bool(rng.integers(2))
            t_host = 1.7e9 + rng.random()
            payload = encoder.encode(row, t_host, aided)
            assert payload == general(name, row, t_host, aided)
        pose = messages.decode(payload, "pose")
        assert pose.device == name and pose.mag_aided == aided
        np.testing.assert_array_equal(
            pose.quaternion[0], row[K.OUT.quaternion : K.OUT.quaternion + 4]
        )
        assert pose.heading_std[0] == row[K.OUT.attitude_std + 2]


@pytest.mark.parametrize("column", [K.OUT.t, K.OUT.position + 1, K.OUT.attitude_std + 2])
def test_a_non_finite_value_is_refused_as_encode_refuses_it(column):
    row = np.zeros(K.N_OUT)
    row[column] = math.nan
    with pytest.raises(messages.PayloadError, match="non-finite"):
        PoseEncoder("d").encode(row, 1.7e9, False)
    with pytest.raises(messages.PayloadError, match="non-finite"):
        PoseEncoder("d").encode(np.zeros(K.N_OUT), math.inf, False)

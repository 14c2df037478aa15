"""Accuracy of the default filter on the real foot-mounted walks (../shared/data/foot)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import shared_data_path

from common.ins.evaluation import track_errors
from common.ins.filter import NavParams, navigate
from common.io.recording import read_imu_file
from common.io.truth import truth_is_z_down

pytestmark = pytest.mark.data

CLOSED_LOOPS = {
    "openshoe-set1-loop": 0.004,
    "ngimu-short-walk-loop": 0.005,
    "ngimu-long-walk-loop": 0.005,
}
VICON_TRIALS = (
    "pyshoe-vicon-2017-11-22-11-22-03",
    "pyshoe-vicon-2017-11-27-11-13-10",
    "pyshoe-vicon-2018-02-09-11-29-43",
)


def _run(name: str):
    recording = read_imu_file(shared_data_path(f"foot/{name}.csv"))
    meta = json.loads(shared_data_path(f"foot/{name}.json").read_text())
    return navigate(recording.t, recording.acc, recording.gyr, None, NavParams()), meta


@pytest.mark.parametrize("name", sorted(CLOSED_LOOPS))
def test_closed_loop_ends_near_start(name):
    track, meta = _run(name)
    distance = track.path_length_m
    assert distance == pytest.approx(meta["path_length_m_approx"], rel=0.15)
    end = float(np.hypot(*track.position[-1, :2]))
    assert end <= CLOSED_LOOPS[name] * distance, f"{name}: end {end:.3f} m of {distance:.1f} m"


def test_vicon_trials_match_truth():
    ends, rmses = [], []
    for name in VICON_TRIALS:
        track, meta = _run(name)
        truth = np.loadtxt(shared_data_path(f"foot/{name}.truth.csv"), delimiter=",", skiprows=1)
        errors = track_errors(
            track.t, track.position[:, :2], truth[:, 0], truth[:, 1:3], truth_is_z_down(meta)
        )
        assert track.info["mounting"] == "z_down"
        ends.append(errors["end_error_m"])
        rmses.append(errors["rmse_m"])
    assert float(np.median(ends)) <= 0.15, ends
    assert max(rmses) <= 0.25, rmses


def test_repeated_time_stamps_and_gaps_are_counted():
    track, _ = _run("ngimu-short-walk-loop")
    counters = track.counters
    assert counters["duplicates"] > 100
    assert counters["gaps"] > 10
    assert counters["lost_samples"] >= counters["gaps"]
    assert np.all(np.diff(track.t) > 0)

"""Magnetometer heading updates on simulated 200 m walks: clean, absent, and disturbed fields."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from common.ins.filter import Navigator, NavParams, navigate
from common.sim.scenarios import walk_rectangle
from common.sim.sensors import Disturbance, ImuModel, MagnetometerModel, simulate

FIELD = {"field_ut": 50.0, "inclination_deg": 60.0}


def true_yaw(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q.T
    return np.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


def heading_error_deg(track, truth) -> np.ndarray:
    idx = np.searchsorted(truth.t, track.t).clip(0, len(truth.t) - 1)
    err = track.yaw - true_yaw(truth.quaternion[idx])
    return np.degrees((err + np.pi) % (2 * np.pi) - np.pi)


@pytest.fixture(scope="module")
def walk():
    trajectory = walk_rectangle(30.0, 20.0, laps=2, rate_hz=100.0)  # 200 m
    imu = dataclasses.replace(ImuModel.mti_g710(), gyro_bias_rad_s=(0.0, 0.0, math.radians(0.1)))
    return trajectory, imu


def test_heading_with_calibrated_magnetometer_stays_within_2_degrees(walk):
    trajectory, imu = walk
    data = simulate(trajectory, imu, MagnetometerModel(noise_ut=0.3, **FIELD), seed=1)
    aided = navigate(data.t, data.acc, data.gyr, data.mag, NavParams(mag=True, **FIELD))
    alone = navigate(data.t, data.acc, data.gyr, None, NavParams())
    err_aided = heading_error_deg(aided, trajectory)
    err_alone = heading_error_deg(alone, trajectory)
    assert aided.info["heading_from_mag"]
    assert aided.counters["mag_used"] > 100
    assert abs(err_aided[-1]) < 2.0
    first, last = slice(0, len(err_alone) // 5), slice(-len(err_alone) // 5, None)
    assert np.mean(np.abs(err_alone[last])) > 3.0 * np.mean(np.abs(err_alone[first]))
    assert abs(err_alone[-1]) > 5.0
    end_aided = np.linalg.norm(aided.position[-1, :2] - trajectory.position[-1, :2])
    end_alone = np.linalg.norm(alone.position[-1, :2] - trajectory.position[-1, :2])
    assert end_aided < end_alone


def test_disturbance_near_the_path_is_rejected_not_followed(walk):
    trajectory, imu = walk
    corner = Disturbance((30.0, 10.0, 0.0), strength_ut=40.0, radius_m=3.0, direction_enu=(1, 0, 0))
    model = MagnetometerModel(noise_ut=0.3, disturbances=(corner,), **FIELD)
    data = simulate(trajectory, imu, model, seed=2)
    gated = navigate(data.t, data.acc, data.gyr, data.mag, NavParams(mag=True, **FIELD))
    open_gate = navigate(
        data.t, data.acc, data.gyr, data.mag, NavParams(mag=True, mag_gate=False, **FIELD)
    )
    c = gated.counters
    rejected = c["mag_rejected_magnitude"] + c["mag_rejected_inclination"]
    rejected += c["mag_rejected_heading"]
    assert rejected >= 4
    near = np.linalg.norm(gated.position[:, :2] - [30.0, 10.0], axis=1) < 3.0
    assert near.any()
    # heading at the stances (foot flat): where the field is sampled
    err_gated = np.abs(heading_error_deg(gated, trajectory))[gated.stance]
    err_open = np.abs(heading_error_deg(open_gate, trajectory))[open_gate.stance]
    assert err_gated.max() < 2.0
    assert err_open.max() > 4.0 * err_gated.max()
    assert open_gate.counters["mag_used"] > gated.counters["mag_used"]
    assert abs(err_gated[-1]) < 2.0


def test_heading_set_by_a_later_stance_when_the_start_is_disturbed():
    trajectory = walk_rectangle(20.0, 10.0, laps=1, rate_hz=100.0, initial_heading_deg=40.0)
    at_start = Disturbance((0.0, 0.0, 0.0), strength_ut=30.0, radius_m=2.0, direction_enu=(1, 0, 0))
    model = MagnetometerModel(noise_ut=0.3, disturbances=(at_start,), **FIELD)
    data = simulate(trajectory, ImuModel.mti_g710(), model, seed=3)
    track = navigate(data.t, data.acc, data.gyr, data.mag, NavParams(mag=True, **FIELD))
    err = heading_error_deg(track, trajectory)
    assert abs(err[0]) > 20.0  # untrusted at the start: heading 0 instead of 40°
    assert track.info["heading_from_mag"]
    far = np.linalg.norm(track.position[:, :2], axis=1) > 5.0
    assert np.all(np.abs(err[far & track.stance]) < 2.0)


def test_magnetometer_arriving_late_sets_the_heading():
    trajectory = walk_rectangle(20.0, 10.0, laps=1, rate_hz=100.0, initial_heading_deg=-60.0)
    data = simulate(trajectory, ImuModel.mti_g710(), MagnetometerModel(noise_ut=0.3, **FIELD))
    mag = data.mag.copy()
    mag[data.t < 15.0] = np.nan
    nav = Navigator(NavParams(mag=True, **FIELD))
    rows = nav.push(data.t, data.acc, data.gyr, mag)
    err = heading_error_deg(rows, trajectory)
    assert abs(err[100]) > 50.0
    late = (rows.t > 20.0) & rows.stance
    assert np.all(np.abs(err[late]) < 2.0)


def test_a_stance_with_no_landing_transient_is_not_held(walk):
    """The simulated foot has no heel strike: its statistic falls far under the threshold within
    a sample of landing, so the quiet-onset hold keeps every stance sample the detector finds,
    where the trailing hold drops the first 30 ms of each stance; both refuse no stance."""
    trajectory, imu = walk
    data = simulate(trajectory, imu, MagnetometerModel(noise_ut=0.3, **FIELD), seed=2)
    found = {
        hold: navigate(data.t, data.acc, data.gyr, None, NavParams(**change)).stance
        for hold, change in {
            "none": {"min_stance_s": 0.0},
            "quiet_onset": {"stance_hold": "quiet_onset"},
            "trailing": {"stance_hold": "trailing"},
        }.items()
    }
    assert np.array_equal(found["quiet_onset"], found["none"])
    onsets = np.count_nonzero(found["none"][1:] & ~found["none"][:-1])
    assert onsets >= 150  # 200 m of steps
    dropped = np.count_nonzero(found["none"] & ~found["trailing"])
    assert dropped >= 2 * onsets  # 30 ms at 100 Hz: the first two or three samples of each
    assert not np.any(found["trailing"] & ~found["none"])
    assert np.count_nonzero(found["trailing"][1:] & ~found["trailing"][:-1]) == onsets

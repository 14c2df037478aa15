"""In-use calibration from a walk and the drift alarm, on simulated walks with truth (shortened:
the 20-seed, 10-minute figures are bench/bench_walk_calib.py's), and `magstep calib fit --method
walk` on a CSV, an MT byte log and an MCAP recording."""

from __future__ import annotations

import json
from dataclasses import replace

import msgpack
import numpy as np
import pytest
from conftest import run_magstep
from test_io_roundtrip import write_blocks

from common import messages
from common.calibration import Calibration, calibrate, given_field
from common.calibration.drift import (
    CLEAR_HOLD_S,
    STALE_FRACTION,
    WINDOW_S,
    DriftMonitor,
    StanceCheck,
    stance_check,
)
from common.calibration.errors import (
    NonFiniteSamples,
    PlanarSamples,
    TooFewSamples,
    WalkUnconverged,
)
from common.calibration.field import GeomagneticField
from common.calibration.in_use import InUseCalibration, InUseSettings
from common.calibration.walk import (
    attitude_at_samples,
    calibrate_walk,
    vertical_in_body,
    verticals_from_imu,
    walk_fit,
)
from common.sim import rotation, sensors
from common.sim.scenarios import walk_straight
from common.sim.walks import FIELD_UT, WalkCase, mixed_walk, walk_case
from services.acquisition.emulator import MotionSettings
from services.acquisition.emulator.device import EmulatedMTi

HARD_IRON_LIMIT_UT = 1.0
HEADING_LIMIT_DEG = 2.0
ALARM_LIMIT_S = 15.0


def case_field(case: WalkCase) -> GeomagneticField:
    """The field the walk was simulated in, as a service configured with IGRF would know it."""
    return GeomagneticField(
        FIELD_UT, "uT", "sim", case.model.inclination_deg, case.model.declination_deg
    )


def stream(case: WalkCase, estimator: InUseCalibration, block: int = 100) -> list:
    """Every event of the estimator over the case's samples, pushed in blocks."""
    d = case.data
    events = []
    for start in range(0, len(d.t), block):
        part = slice(start, start + block)
        events += estimator.push(d.t[part], d.acc[part], d.gyr[part], d.mag[part])
    return events + estimator.finish()


def test_mixed_walk_has_turns_both_ways_pitch_and_some_roll():
    truth = mixed_walk(120.0, seed=4)
    yaw_rate = truth.angular_rate @ np.array([0.0, 0.0, 1.0])
    assert (yaw_rate > 0.5).any() and (yaw_rate < -0.5).any()
    up = vertical_in_body(truth.quaternion)
    pitch = np.degrees(np.arcsin(up[:, 0]))
    roll = np.degrees(np.arctan2(up[:, 1], up[:, 2]))
    assert np.ptp(pitch) > 40.0
    assert 2.0 < np.ptp(roll) < 40.0
    assert truth.stance.mean() > 0.3
    assert abs(truth.duration_s - 120.0) < 10.0
    with pytest.raises(ValueError, match="duration_s"):
        mixed_walk(0.0)


def test_filter_rows_pair_with_the_next_sample():
    case = walk_case(seed=2, duration_s=40.0)
    d = case.data
    up, stance = verticals_from_imu(d.t, d.acc, d.gyr)
    truth_up = vertical_in_body(d.truth.quaternion)
    error = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", up, truth_up), -1, 1)))
    assert np.percentile(error, 99) < 1.0
    assert stance.mean() > 0.2
    rows = np.arange(12.0).reshape(3, 4)
    assert np.array_equal(attitude_at_samples(rows), rows[[0, 0, 1]])


@pytest.mark.parametrize("seed", [0, 1])
def test_walk_alone_calibrates_from_nothing(seed):
    case = walk_case(seed, duration_s=150.0)
    d = case.data
    cal = calibrate_walk(d.t, d.acc, d.gyr, d.mag, case_field(case))
    assert cal.method == "walk"
    error = np.linalg.norm(cal.hard_iron - np.asarray(case.model.hard_iron))
    assert error <= HARD_IRON_LIMIT_UT, error
    stance = np.flatnonzero(d.truth.stance)
    heading = case.heading_errors_deg(cal.apply(d.mag[stance]), stance)
    assert np.abs(heading).max() <= HEADING_LIMIT_DEG, np.abs(heading).max()
    q = cal.quality
    assert q["heading_sectors"] >= 11 and q["pitch_span_deg"] > 20.0
    assert abs(q["inclination_estimated_deg"] - case.model.inclination_deg) < 0.5
    assert q["hard_iron_std_max"] < 0.25


def test_disturbances_are_gated_out_of_the_fit():
    case = walk_case(3, duration_s=150.0, disturbances=8)
    d = case.data
    cal = calibrate_walk(d.t, d.acc, d.gyr, d.mag, case_field(case))
    assert cal.quality["gated_fraction"] > 0.01
    assert np.linalg.norm(cal.hard_iron - np.asarray(case.model.hard_iron)) <= HARD_IRON_LIMIT_UT


def test_hard_iron_change_raises_the_alarm_and_is_reestimated():
    case = walk_case(0, duration_s=260.0, hard_iron_change_ut=10.0)
    estimator = InUseCalibration(case_field(case), InUseSettings(replace_stale=True))
    events = stream(case, estimator)
    health = [e for kind, e in events if kind == "health"]
    candidates = [e for kind, e in events if kind == "candidate"]
    stale = [h for h in health if h["state"] == "stale"]
    assert stale, "no alarm after the change"
    assert all(h["t_s"] > case.change_s for h in stale)
    assert stale[0]["t_s"] - case.change_s <= ALARM_LIMIT_S
    promoted = [c for c in candidates if c.promote]
    first, later = promoted[0], [c for c in promoted if c.t_s > case.change_s]
    assert first.reason == "no active fit" and first.t_s < case.change_s
    assert later and later[0].reason == "active fit stale"
    for c in (first, later[0]):
        error = np.linalg.norm(c.calibration.hard_iron - case.hard_iron_at(c.t_s))
        assert error <= HARD_IRON_LIMIT_UT, (c.t_s, error)
    assert estimator.state == "ok" and estimator.active is later[0].calibration


def test_without_permission_a_stale_fit_stays_and_the_alarm_stays():
    case = walk_case(0, duration_s=220.0, hard_iron_change_ut=10.0)
    estimator = InUseCalibration(case_field(case), InUseSettings(replace_stale=False))
    events = stream(case, estimator)
    promoted = [e for kind, e in events if kind == "candidate" and e.promote]
    assert len(promoted) == 1 and promoted[0].t_s < case.change_s
    assert estimator.state == "stale"


def true_calibration(case: WalkCase) -> Calibration:
    """The fit a perfect session would have stored for the case's magnetometer."""
    soft_iron = np.linalg.inv(np.asarray(case.model.soft_iron, dtype=float))
    return Calibration(np.asarray(case.model.hard_iron), soft_iron, case_field(case), "ml")


@pytest.mark.parametrize("seed", [5, 6])
def test_no_alarm_on_an_undisturbed_walk_or_past_short_disturbances(seed):
    for disturbances in (0, 10):
        case = walk_case(seed, duration_s=200.0, disturbances=disturbances)
        estimator = InUseCalibration(case_field(case), active=true_calibration(case))
        health = [e for kind, e in stream(case, estimator) if kind == "health"]
        assert len(health) > 150 and estimator.monitor.checked == len(health)
        assert estimator.monitor.alarms == 0 and all(h["state"] == "ok" for h in health)
        if disturbances:
            assert estimator.monitor.failed > 0, "the disturbances were never seen"
        else:
            assert estimator.monitor.failed == 0


def check(t_s: float, passed: bool) -> StanceCheck:
    return StanceCheck(t_s, 50.0, 0.1, 157.0, 0.1, 50.0, 157.0, 40, passed)


def test_persistence_rule():
    monitor = DriftMonitor()
    t = 0.0
    for _ in range(20):
        t += 1.0
        monitor.update(check(t, True))
    for _ in range(3):
        t += 1.0
        assert monitor.update(check(t, False)) == "ok"
    for _ in range(20):
        t += 1.0
        assert monitor.update(check(t, True)) == "ok"
    states = []
    for _ in range(int(WINDOW_S) + 2):
        t += 1.0
        states.append(monitor.update(check(t, False)))
    assert states[-1] == "stale" and monitor.alarms == 1
    assert states.index("stale") + 1 >= STALE_FRACTION * WINDOW_S
    for _ in range(int(CLEAR_HOLD_S)):
        t += 1.0
        monitor.update(check(t, True))
    assert monitor.state == "stale", "cleared before the hold"
    for _ in range(int(WINDOW_S) + 1):
        t += 1.0
        monitor.update(check(t, True))
    assert monitor.state == "ok" and monitor.stale_since_s is None
    with pytest.raises(ValueError, match="window_s"):
        DriftMonitor(window_s=0.0)


def test_stance_check_bands():
    up = np.tile([0.0, 0.0, 1.0], (30, 1))
    inclination = 60.0
    good = np.tile([25.0, 0.0, -50.0 * np.sin(np.radians(inclination))], (30, 1))
    good[:, 0] = 50.0 * np.cos(np.radians(inclination))
    assert stance_check(1.0, good, up, 50.0, inclination).passed
    assert not stance_check(1.0, 1.1 * good, up, 50.0, inclination).passed
    tilted = good @ rotation.to_matrix(rotation.from_yaw_pitch_roll(0.0, 0.1, 0.0)).T
    result = stance_check(1.0, tilted, up, 50.0, inclination)
    assert not result.passed and abs(abs(result.angle_deg - 150.0) - np.degrees(0.1)) < 0.01
    assert stance_check(1.0, tilted, up, 50.0, None).passed


def test_bad_input_is_refused_with_a_reason():
    case = walk_case(1, duration_s=60.0)
    d = case.data
    up, _ = verticals_from_imu(d.t, d.acc, d.gyr)
    mag = d.mag.copy()
    mag[10] = np.nan
    with pytest.raises(NonFiniteSamples):
        walk_fit(mag, up, given_field(FIELD_UT))
    with pytest.raises(TooFewSamples):
        walk_fit(d.mag[:50], up[:50], given_field(FIELD_UT))
    with pytest.raises(ValueError, match="shape"):
        walk_fit(d.mag, up[:-1], given_field(FIELD_UT))
    with pytest.raises(ValueError, match="acc must be"):
        calibrate_walk(d.t, d.acc[:-1], d.gyr, d.mag)
    with pytest.raises(ValueError, match="increasing"):
        calibrate_walk(np.zeros(len(d.t)), d.acc, d.gyr, d.mag)
    with pytest.raises(ValueError, match="calibrate_walk"):
        calibrate(d.mag, d.acc, method="walk")
    with pytest.raises(ValueError, match="refit_interval_s"):
        InUseSettings(refit_interval_s=-1.0)
    with pytest.raises(ValueError, match="decimation"):
        InUseSettings(decimation=0)
    with pytest.raises(ValueError, match="rows"):
        InUseCalibration(None).push(d.t[:10], d.acc[:10], d.gyr[:10], d.mag[:9])


def test_walks_without_turns_are_refused():
    truth = walk_straight(60.0)
    model = sensors.MagnetometerModel(hard_iron=(10.0, -5.0, 3.0), noise_ut=0.05)
    d = sensors.simulate(truth, sensors.ImuModel.mti_g710(), model, seed=1)
    with pytest.raises(PlanarSamples):
        calibrate_walk(d.t, d.acc, d.gyr, d.mag, given_field(50.0))
    short = walk_case(1, duration_s=30.0).data
    with pytest.raises(WalkUnconverged) as refused:
        calibrate_walk(short.t, short.acc, short.gyr, short.mag, given_field(50.0))
    assert refused.value.code == 15 and "sectors" in refused.value.detail


def write_csv(path, case: WalkCase) -> None:
    d = case.data
    table = np.column_stack([d.t, d.acc, d.gyr, d.mag])
    header = "t,ax,ay,az,gx,gy,gz,mx,my,mz"
    np.savetxt(path, table, delimiter=",", header=header, comments="", fmt="%.10g")


def fitted(result) -> dict:
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def test_calib_fit_walk_on_a_csv_and_its_bad_inputs(tmp_path):
    case = walk_case(1, duration_s=150.0)
    path = tmp_path / "walk.csv"
    write_csv(path, case)
    walk = ("calib", "fit", str(path), "--method", "walk", "--field-ut", "50")
    out = fitted(run_magstep(*walk, "--json"))
    assert out["method"] == "walk" and out["quality"]["heading_sectors"] >= 11
    error = np.linalg.norm(np.asarray(out["hard_iron"]) - np.asarray(case.model.hard_iron))
    assert error <= HARD_IRON_LIMIT_UT
    text = run_magstep(*walk)
    assert "headings 12/12" in text.stdout or "headings 11/12" in text.stdout
    no_gyro = tmp_path / "mag_only.csv"
    d = case.data
    np.savetxt(no_gyro, d.mag, delimiter=",", header="mx,my,mz", comments="")
    result = run_magstep("calib", "fit", str(no_gyro), "--method", "walk")
    assert result.returncode == 2 and "inertial samples" in result.stderr
    short = tmp_path / "short.csv"
    write_csv(short, walk_case(1, duration_s=20.0))
    result = run_magstep("calib", "fit", str(short), "--method", "walk", "--field-ut", "50")
    assert result.returncode == 15 and "walk has not yet covered" in result.stderr


def test_calib_fit_walk_on_an_mt_byte_log_and_a_recording(tmp_path):
    motion = MotionSettings(scenario="mixed_walk", seed=0)
    device = EmulatedMTi(motion, now=0.0)
    device.tick(10.0)
    frames = device.tick(10.0 + 150.0, max_frames=10**6)
    log_path = tmp_path / "walk.mtb"
    log_path.write_bytes(b"".join(frames))
    truth = device.motion
    hard_iron = np.asarray(truth.hard_iron_ut) / motion.field_ut
    out = fitted(run_magstep("calib", "fit", str(log_path), "--method", "walk", "--json"))
    assert out["method"] == "walk"
    assert np.linalg.norm(np.asarray(out["hard_iron"]) - hard_iron) * motion.field_ut <= 1.0

    case = walk_case(0, duration_s=150.0)
    d = case.data
    counter = np.arange(len(d.t))
    imu = messages.ImuBlock("rt1", d.t, counter, d.t + 1e9, d.acc, d.gyr)
    mag = messages.MagBlock("rt1", d.t, counter, d.t + 1e9, d.mag, "uT")
    mcap = write_blocks(tmp_path / "rec", imu, mag)
    out = fitted(run_magstep("calib", "fit", str(mcap), "--method", "walk", "--json"))
    error = np.linalg.norm(np.asarray(out["hard_iron"]) - np.asarray(case.model.hard_iron))
    assert out["method"] == "walk" and error <= HARD_IRON_LIMIT_UT


def test_a_device_restart_or_bad_times_restart_the_filter_and_lose_nothing_after():
    """Samples with no time are passed over with their neighbours still checked (and passing),
    and device time going back (a restarted device) restarts the in-use filter: what comes after
    is checked as a fresh filter checks it, check for check."""
    case = walk_case(2, duration_s=60.0)
    d = case.data
    estimator = InUseCalibration(case_field(case), active=true_calibration(case))
    half = len(d.t) // 2
    first = stream(WalkCase(replace_data(d, slice(0, half)), case.model), estimator)
    checked = estimator.monitor.checked
    assert checked > 10 and [e for kind, e in first if kind == "health"]
    t = d.t[:half].copy()
    t[::7] = np.nan
    timeless = estimator.push(t, d.acc[:half], d.gyr[:half], d.mag[:half])
    again = estimator.push(d.t[:half], d.acc[:half], d.gyr[:half], d.mag[:half])
    assert estimator.monitor.checked > checked
    assert all(h["passed"] for kind, h in timeless + again if kind == "health")
    fresh = InUseCalibration(case_field(case), active=true_calibration(case))
    alone = fresh.push(d.t[:half], d.acc[:half], d.gyr[:half], d.mag[:half])
    compared = ("t_s", "norm", "angle_deg", "samples", "passed", "state")
    after = [{k: h[k] for k in compared} for kind, h in again if kind == "health"]
    assert after and after == [{k: h[k] for k in compared} for kind, h in alone if kind == "health"]


def replace_data(data, part: slice):
    return replace(data, t=data.t[part], acc=data.acc[part], gyr=data.gyr[part], mag=data.mag[part])


def health_message(**changes) -> messages.CalibrationHealth:
    fields = dict(
        device="d1", t_device=12.5, t_host=1.7e9, state="stale", active_version=3, unit="uT",
        norm=47.0, norm_std=0.1, expected_norm=50.0, angle_deg=166.9, angle_std_deg=0.2,
        expected_angle_deg=157.2, passed=False, failing_fraction=0.8, stale_since_s=3.0,
        stances_checked=40, alarms=1,
    )  # fmt: skip
    return messages.CalibrationHealth(**{**fields, **changes})


def test_health_message_round_trip_and_bad_payloads():
    decoded = messages.decode(messages.encode(health_message(angle_deg=float("nan"))))
    assert decoded.state == "stale" and np.isnan(decoded.angle_deg) and decoded.alarms == 1
    with pytest.raises(messages.PayloadError, match="norm"):
        messages.decode(messages.encode(health_message(norm=float("inf"))))
    body = msgpack.unpackb(messages.encode(health_message()))
    with pytest.raises(messages.PayloadError, match="alarms"):
        messages.decode(msgpack.packb({**body, "alarms": "one"}))
    with pytest.raises(messages.PayloadError, match="state"):
        messages.decode(msgpack.packb({k: v for k, v in body.items() if k != "state"}))
    with pytest.raises(messages.PayloadError):
        messages.decode(messages.encode(health_message()), "calibration")


def test_pairing_waits_for_the_magnetometer_then_goes_on_without_it():
    from services.calibration.in_use import PAIRING_HOLD, _Pairing

    def imu(first: int, n: int) -> messages.ImuBlock:
        c = np.arange(first, first + n)
        return messages.ImuBlock("d", c / 100.0, c, c / 100.0, np.ones((n, 3)), np.zeros((n, 3)))

    def mag(first: int, n: int) -> messages.MagBlock:
        c = np.arange(first, first + n)
        return messages.MagBlock("d", c / 100.0, c, c / 100.0, np.full((n, 3), 0.5), "normalised")

    pairing = _Pairing()
    pairing.add_imu(imu(0, 10))
    assert pairing.take() is None
    pairing.add_mag(mag(0, 10))
    t, acc, gyr, field = pairing.take()
    assert len(t) == 10 and np.all(field == 0.5)
    pairing.add_imu(imu(10, 10))
    pairing.add_imu(imu(20, PAIRING_HOLD))
    t, _, _, field = pairing.take()
    assert len(t) == 10 and np.isnan(field).all()

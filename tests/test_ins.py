"""Strapdown, filter, detectors and input handling of common.ins on synthetic data."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.ins import kernel as K
from common.ins.filter import Navigator, NavParams, navigate
from common.ins.layout import layout
from common.ins.strapdown import (
    euler_zyx_to_quat,
    normal_gravity_m_s2,
    quat_to_matrix,
    strapdown_step,
    yaw_of_quat,
)

G = normal_gravity_m_s2(45.0)


def static(n=2000, rate=200.0, roll=0.0, pitch=0.0, seed=0, gyro_bias=(0.0, 0.0, 0.0)):
    """Samples of a sensor at rest with the given tilt (rad), white noise."""
    rng = np.random.default_rng(seed)
    q = np.empty(4)
    euler_zyx_to_quat(roll, pitch, 0.3, q)
    R = np.empty((3, 3))
    quat_to_matrix(q, R)
    f_b = R.T @ np.array([0.0, 0.0, G])
    t = np.arange(n) / rate
    acc = f_b + 0.005 * rng.standard_normal((n, 3))
    gyr = np.asarray(gyro_bias) + 0.0005 * rng.standard_normal((n, 3))
    return t, acc, gyr, R


def walk_like(n_steps=6, rate=200.0, seed=1):
    """Rest, then alternate 0.5 s of rest with 0.5 s of swinging motion (roughly a foot)."""
    rng = np.random.default_rng(seed)
    t_rest, acc_rest, gyr_rest, _ = static(int(rate), rate, seed=seed)
    acc, gyr = [acc_rest], [gyr_rest]
    for _ in range(n_steps):
        m = int(0.5 * rate)
        s = np.linspace(0.0, 2.0 * np.pi, m)
        a = np.zeros((m, 3))
        a[:, 0] = 8.0 * np.sin(s)
        a[:, 2] = G + 4.0 * np.sin(2 * s)
        w = np.zeros((m, 3))
        w[:, 1] = 4.0 * np.sin(s)
        acc.append(a + 0.01 * rng.standard_normal((m, 3)))
        gyr.append(w + 0.001 * rng.standard_normal((m, 3)))
        _, a_r, g_r, _ = static(m, rate, seed=int(rng.integers(1 << 30)))
        acc.append(a_r)
        gyr.append(g_r)
    acc = np.vstack(acc)
    gyr = np.vstack(gyr)
    return np.arange(len(acc)) / rate, acc, gyr


def test_normal_gravity():
    assert normal_gravity_m_s2(0.0) == pytest.approx(9.7803, abs=1e-4)
    assert normal_gravity_m_s2(90.0) == pytest.approx(9.8322, abs=1e-4)


def test_strapdown_turn_and_constant_acceleration():
    pos = np.zeros(3)
    vel = np.zeros(3)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    R = np.empty((3, 3))
    a_n = np.empty(3)
    scratch = np.empty(8)
    dt = 0.001
    for _ in range(1000):
        strapdown_step(pos, vel, q, np.array([0.0, 0.0, G + 1.0]), np.array([0, 0, math.pi / 2]),
                       dt, G, R, a_n, scratch)  # fmt: skip
    assert yaw_of_quat(q) == pytest.approx(math.pi / 2, abs=1e-9)
    assert vel[2] == pytest.approx(1.0, abs=1e-9)
    assert pos[2] == pytest.approx(0.5, abs=1e-9)
    assert np.allclose(pos[:2], 0.0, atol=1e-12)


def test_sensor_at_rest_stays_put_and_levels():
    t, acc, gyr, R = static(roll=0.2, pitch=-0.1)
    track = navigate(t, acc, gyr)
    assert track.stance.mean() > 0.99
    assert np.linalg.norm(track.position[-1]) < 0.01
    q = track.quaternion[-1]
    R_est = np.empty((3, 3))
    quat_to_matrix(q, R_est)
    assert np.allclose(R_est[2], R[2], atol=2e-3)  # tilt: the z row of R
    assert track.info["mounting"] == "z_up"


def test_z_down_mounting_detected():
    t, acc, gyr, _ = static(roll=math.pi)
    track = navigate(t, acc, gyr)
    assert track.info["mounting"] == "z_down"
    assert np.linalg.norm(track.position[-1]) < 0.01


def test_streaming_equals_batch_and_blocks():
    t, acc, gyr = walk_like()
    batch = navigate(t, acc, gyr)
    nav = Navigator()
    rows = [nav.push_rows(t[k], acc[k], gyr[k]) for k in range(len(t))]
    rows.append(nav.finish_rows())
    stream = np.vstack(rows)
    nav2 = Navigator()
    blocks = [nav2.push_rows(t[i : i + 37], acc[i : i + 37], gyr[i : i + 37])
              for i in range(0, len(t), 37)]  # fmt: skip
    blocks.append(nav2.finish_rows())
    blocked = np.vstack(blocks)
    assert stream.shape == (len(t), K.N_OUT)
    expected = np.column_stack([batch.position, batch.velocity, batch.quaternion])
    assert np.array_equal(
        np.column_stack([K.OUT.get(stream, f) for f in ("position", "velocity", "quaternion")]),
        expected,
    )
    assert np.array_equal(K.OUT.get(stream, "stance") > 0.5, batch.stance)
    assert np.array_equal(stream, blocked)
    assert batch.counters["steps"] == 6
    assert 0.3 < batch.stance.mean() < 0.8


RATE_HZ = 200.0
HOLD_SAMPLES = 6  # min_stance_s = 0.03 s at 200 Hz
RUNS = ((3, 0), (30, 0), (6, 0), (5, 0), (12, 4), (20, 10), (7, 3))
"""Rests between swings of 40 samples, as (samples at rest, of which the first move slowly)."""


def rests_between_swings():
    """A sensor at rest for 1 s, then the RUNS: each a swing (fast rotation) and a rest whose
    first samples turn at 0.095 rad/s (statistic 0.3 × the threshold with a one-sample window)."""
    t0, acc, gyr, _ = static(n=int(RATE_HZ), rate=RATE_HZ)
    acc, gyr = [acc], [gyr]
    for n, slow in RUNS:
        _, a, g, _ = static(n=40 + n, rate=RATE_HZ, seed=n + slow)
        g[:40, 1] += 3.0
        g[40 : 40 + slow, 0] += 0.0956
        acc.append(a)
        gyr.append(g)
    acc, gyr = np.vstack(acc), np.vstack(gyr)
    return np.arange(len(acc)) / RATE_HZ, acc, gyr


def runs_of(flags):
    """(start, stop) of each run of True."""
    edges = np.diff(np.concatenate([[0], flags.astype(int), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


@pytest.mark.parametrize("hold", ["trailing", "look_ahead", "quiet_onset"])
def test_stance_holds_refuse_short_runs_and_trim_or_keep_the_rest(hold):
    t, acc, gyr = rests_between_swings()
    detector = NavParams(window=1, auto_threshold=False, threshold=1e4)
    raw = navigate(t, acc, gyr, params=detector.with_(min_stance_s=0.0)).stance
    held = navigate(t, acc, gyr, params=detector.with_(stance_hold=hold)).stance
    rest_runs = runs_of(raw)[1:]  # the first is the alignment
    assert [stop - start for start, stop in rest_runs] == [n for n, _ in RUNS]
    expected = raw.copy()
    for (start, stop), (n, slow) in zip(rest_runs, RUNS, strict=True):
        quiet_s, held_until = 0.0, stop
        for k in range(start, stop):  # the trailing hold: stance once the run has lasted 30 ms
            quiet_s += t[k] - t[k - 1]
            if quiet_s >= 0.03:
                held_until = k
                break
        if hold == "look_ahead":
            expected[start:stop] = n >= HOLD_SAMPLES  # whole or none
        elif hold == "trailing":
            expected[start:held_until] = False
        else:  # or from HOLD_SAMPLES - 1 before the first quiet sample
            expected[start : min(held_until, start + slow - HOLD_SAMPLES + 1)] = False
    assert np.array_equal(held, expected), [
        (start, stop, held[start:stop].astype(int).tolist()) for start, stop in rest_runs
    ]


@pytest.mark.parametrize("hold, delay", [("trailing", 0), ("look_ahead", 5), ("quiet_onset", 5)])
def test_the_look_ahead_delays_the_filter_output_but_not_the_causal_pose(hold, delay):
    t, acc, gyr = rests_between_swings()
    params = NavParams(window=7, stance_hold=hold)
    nav = Navigator(params)
    produced = 0
    for k in range(len(t)):
        produced += len(nav.push_rows(t[k], acc[k], gyr[k]))
        if k >= 20:
            assert produced == k + 1 - 3 - delay, k  # half window, then the look-ahead
            assert K.OUT.get(nav.predict_row(), "t")[0] == t[k]
    tail = nav.finish_rows()
    assert produced + len(tail) == len(t)
    assert np.array_equal(tail[:, K.OUT.t], t[len(t) - len(tail) :])
    snapshot = nav.snapshot()
    resumed = Navigator(params)
    resumed.restore(snapshot)
    later = t[-1] + (1 + np.arange(40)) / RATE_HZ
    out = resumed.push_rows(later, acc[:40], gyr[:40])
    assert len(out) == 40 - 3 - delay


def test_duplicates_repeats_gaps_backwards_and_non_finite_are_counted():
    t, acc, gyr, _ = static(n=1000)
    keep = np.ones(len(t), bool)
    keep[500:520] = False  # a 0.1 s gap
    t, acc, gyr = t[keep], acc[keep], gyr[keep]
    t = np.insert(t, 100, t[99])
    acc = np.insert(acc, 100, acc[99], axis=0)
    gyr = np.insert(gyr, 100, gyr[99], axis=0)
    t = np.insert(t, 200, t[199])
    acc = np.insert(acc, 200, acc[199] + 0.01, axis=0)
    gyr = np.insert(gyr, 200, gyr[199], axis=0)
    t = np.insert(t, 300, t[299] - 0.5)
    acc = np.insert(acc, 300, acc[299], axis=0)
    gyr = np.insert(gyr, 300, gyr[299], axis=0)
    acc[400] = np.nan
    track = navigate(t, acc, gyr)
    c = track.counters
    assert c["duplicates"] == 1
    assert c["repeated_time"] == 1
    assert c["backwards_time"] == 1
    assert c["non_finite"] == 1
    assert c["gaps"] == 2  # the 0.1 s gap and the dropped non-finite sample
    assert c["lost_samples"] == 21
    assert c["long_gaps"] == 1
    assert c["received"] == len(t)
    assert len(track.t) == len(t) - 3
    assert np.linalg.norm(track.position[-1]) < 0.01


@pytest.mark.parametrize("detector", ["shoe", "angular_rate", "moving_variance"])
def test_detectors_find_the_stances(detector):
    t, acc, gyr = walk_like()
    params = NavParams(detector=detector)
    if detector == "moving_variance":
        params = params.with_(window_s=0.15, threshold=3e3, auto_threshold=False, min_stance_s=0.0)
    track = navigate(t, acc, gyr, params=params)
    moving = np.zeros(len(t), bool)
    rate = 200
    for k in range(6):
        start = rate + k * rate
        moving[start + 10 : start + rate // 2 - 10] = True
    assert not track.stance[moving].any()
    assert track.stance[~moving].mean() > 0.7
    assert track.counters["steps"] == 6


def test_fixed_and_auto_threshold_differ_only_by_choice():
    """On a clean walk the adaptive threshold stays at its floor, the fixed threshold, and the
    two modes give the same track: the mode chooses the threshold, not the filter."""
    t, acc, gyr = walk_like()
    fixed = navigate(t, acc, gyr, params=NavParams(auto_threshold=False))
    auto = navigate(t, acc, gyr, params=NavParams(auto_threshold=True))
    assert fixed.info["stance_threshold"] == NavParams().threshold
    assert auto.info["stance_threshold"] == NavParams().threshold
    np.testing.assert_array_equal(auto.stance, fixed.stance)
    np.testing.assert_array_equal(auto.position, fixed.position)


def test_auto_threshold_rises_over_a_noisy_stance_that_the_fixed_one_misses():
    t, acc, gyr = walk_like()
    noisy = gyr + 0.1 * np.random.default_rng(0).standard_normal(gyr.shape)  # 5.7 °/s
    floor = NavParams().threshold
    fixed = navigate(t, acc, noisy, params=NavParams(auto_threshold=False))
    auto = navigate(t, acc, noisy, params=NavParams(auto_threshold=True))
    clean = navigate(t, acc, gyr)
    assert auto.info["stance_threshold"] > 1.5 * floor
    assert fixed.stance.mean() < 0.4 * clean.stance.mean()
    assert auto.stance.mean() > 0.75 * clean.stance.mean()


def test_zero_angular_rate_update_estimates_gyro_bias():
    bias = (0.01, -0.02, 0.005)
    t, acc, gyr, _ = static(n=4000, gyro_bias=bias)
    nav = Navigator(NavParams(zaru=True))
    nav.push(t, acc, gyr)
    assert np.allclose(nav.state["gyro_bias"], bias, atol=1e-3)
    off = Navigator(NavParams(zaru=False))
    off.push(t, acc, gyr)
    assert abs(off.state["gyro_bias"][2]) < 1e-4  # vertical rate bias: unobservable by ZUPT


def test_heading_from_trusted_magnetometer_at_alignment():
    t, acc, gyr, R = static()
    field = np.array([0.0, 20.0, -40.0])  # µT ENU: north and down, declination 0
    mag = np.tile(R.T @ field, (len(t), 1))
    params = NavParams(mag=True, field_ut=float(np.linalg.norm(field)),
                       inclination_deg=math.degrees(math.atan2(40, 20)))  # fmt: skip
    track = navigate(t, acc, gyr, mag, params)
    assert track.info["heading_from_mag"]
    assert track.yaw[-1] == pytest.approx(0.3, abs=1e-3)
    wrong = navigate(t, acc, gyr, mag * 1.5, params)
    assert not wrong.info["heading_from_mag"]
    assert wrong.yaw[-1] == pytest.approx(0.0, abs=1e-3)
    no_mag = navigate(t, acc, gyr)
    assert no_mag.yaw[-1] == pytest.approx(0.0, abs=1e-3)


def test_bad_parameters_rejected():
    with pytest.raises(ValueError, match="detector"):
        NavParams(detector="nope").to_array()
    with pytest.raises(ValueError, match="window"):
        NavParams(window=4).to_array()
    with pytest.raises(ValueError, match="same number"):
        Navigator().push(np.arange(3.0), np.zeros((2, 3)), np.zeros((3, 3)))


@pytest.mark.parametrize(
    "change, message",
    [
        ({"zupt_std_m_s": 0.0}, "zupt_std_m_s must be a positive number, not 0.0"),
        ({"threshold": -1.0}, "threshold must be a positive number, not -1.0"),
        ({"acc_noise": math.nan}, "acc_noise must be a positive number, not nan"),
        ({"auto_max": math.inf}, "auto_max must be a positive number, not inf"),
        ({"gyro_bias_rw": -1e-5}, "gyro_bias_rw must be zero or a positive number"),
        ({"inclination_deg": math.nan}, "inclination_deg must be a finite number, not nan"),
        ({"gravity_m_s2": 0.0}, "gravity_m_s2 must be None or a positive number, not 0.0"),
        ({"field_ut": -50.0}, "field_ut must be None (or 0: learnt at the alignment)"),
        ({"stance_hold": "ahead"}, "stance_hold must be one of ['look_ahead', 'quiet_onset', "),
        ({"stance_release_ratio": -0.1}, "stance_release_ratio must be zero or a positive"),
        ({"min_stance_s": math.inf}, "min_stance_s must be zero or a positive number, not inf"),
    ],
)
def test_out_of_range_parameters_are_refused_naming_the_field(change, message):
    with pytest.raises(ValueError) as refused:
        NavParams(**change).to_array()
    assert message in str(refused.value)


def test_the_defaults_and_zero_where_zero_is_allowed_are_accepted():
    NavParams().to_array()
    NavParams(acc_bias_rw=0.0, gyro_bias_rw=0.0, min_swing_s=0.0, field_ut=0.0).to_array()


def test_kernel_layouts_are_contiguous_and_named():
    for table in (K.PARAM, K.FSTATE, K.ISTATE, K.RING, K.OUT):
        starts = list(table)
        widths = [table.widths[name] for name in table._fields]
        assert starts == list(np.cumsum([0, *widths[:-1]]))
        assert type(table).size == sum(widths)
    rows = np.arange(2 * K.N_OUT, dtype=float).reshape(2, K.N_OUT)
    assert K.OUT.get(rows, "position").shape == (2, 3)
    assert K.OUT.get(rows[1], "t") == K.N_OUT + K.OUT.t
    with pytest.raises(ValueError, match="width"):
        layout("Bad", (("a", 1), ("b", 0)))


def test_param_vector_is_filled_by_name():
    params = NavParams(
        acc_noise=0.123, auto_factor=4.5, inclination_deg=30.0, detector="angular_rate"
    )
    vector = params.to_array()
    assert vector[K.PARAM.acc_noise] == 0.123
    assert vector[K.PARAM.auto_factor] == 4.5
    assert vector[K.PARAM.inclination_rad] == pytest.approx(math.radians(30.0))
    assert vector[K.PARAM.detector] == 1
    assert vector[K.PARAM.gravity] > 9.7

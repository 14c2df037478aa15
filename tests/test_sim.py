"""Motion scenarios and sensor models: ground truth consistency, gait, coverage, sensor errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.calibration.quality import coverage
from common.sim import (
    Disturbance,
    Gait,
    ImuModel,
    MagnetometerModel,
    calibrate_and_walk,
    calibration_rotation,
    concatenate,
    random_distortion,
    rotation,
    simulate,
    strapdown,
    tilted_rotation,
    tumble,
    turn_in_place,
    walk,
    walk_figure_eight,
    walk_rectangle,
    walk_straight,
)

G = 9.80665

SCENARIOS = {
    "walk_straight_100": lambda: walk_straight(rate_hz=100.0),
    "walk_straight_400": lambda: walk_straight(rate_hz=400.0),
    "walk_figure_eight_100": lambda: walk_figure_eight(rate_hz=100.0),
    "walk_rectangle_200": lambda: walk_rectangle(rate_hz=200.0, initial_heading_deg=30.0),
    "calibration_rotation": lambda: calibration_rotation(rate_hz=100.0),
    "tumble": lambda: tumble(duration_s=40.0, rate_hz=100.0, seed=3),
    "tilted_rotation": lambda: tilted_rotation(rate_hz=100.0),
    "turn_in_place": lambda: turn_in_place(2.5, -2.5, np.array([3.0, 4.0, 0.0]), rate_hz=100.0),
    "calibrate_and_walk": lambda: calibrate_and_walk(rate_hz=100.0),
}

WALKS = {
    "straight": lambda: walk_straight(rate_hz=100.0),
    "rectangle": lambda: walk_rectangle(rate_hz=100.0),
    "figure_eight": lambda: walk_figure_eight(rate_hz=100.0),
}


def integrate(signals_gyr, signals_acc, truth):
    position, velocity, quaternion = strapdown(
        signals_gyr,
        signals_acc,
        truth.rate_hz,
        truth.quaternion[0],
        truth.velocity[0],
        truth.position[0],
        truth.gravity_m_s2,
    )
    return position[:-1], velocity[:-1], quaternion[:-1]


def stance_positions(trajectory) -> np.ndarray:
    return np.array([trajectory.position[a] for a, _ in trajectory.stance_intervals()])


# --- ground truth consistency -------------------------------------------------------------------


@pytest.mark.parametrize("name", SCENARIOS)
def test_noise_free_sensors_integrated_exactly_return_the_truth(name):
    truth = SCENARIOS[name]()
    data = simulate(truth)
    position, velocity, quaternion = integrate(data.gyr, data.acc, truth)
    assert np.abs(position - truth.position).max() < 1e-3
    assert np.linalg.norm(position[-1] - truth.position[-1]) < 1e-4
    assert np.abs(velocity - truth.velocity).max() < 1e-9
    assert rotation.angle_between(quaternion, truth.quaternion).max() < 1e-6


def test_exact_integration_at_the_end_of_the_paper_walk_and_figure_eight():
    for truth in (walk_straight(rate_hz=100.0), walk_figure_eight(rate_hz=100.0)):
        position, _, quaternion = integrate(truth.angular_rate, truth.specific_force, truth)
        assert np.linalg.norm(position[-1] - truth.position[-1]) < 1e-3
        assert rotation.angle_between(quaternion[-1], truth.quaternion[-1]) < 1e-6


def test_the_consistency_check_detects_a_wrong_signal():
    truth = walk_straight(rate_hz=100.0)
    biased = truth.angular_rate + np.array([0.0, 0.0, 1e-3])
    position, _, quaternion = integrate(biased, truth.specific_force, truth)
    assert rotation.angle_between(quaternion[-1], truth.quaternion[-1]) > 1e-2
    assert np.linalg.norm(position[-1] - truth.position[-1]) > 1e-2


def test_velocity_is_the_derivative_of_position():
    truth = walk_figure_eight(rate_hz=400.0)
    mean_velocity = np.diff(truth.position, axis=0) * truth.rate_hz
    trapezoid = 0.5 * (truth.velocity[:-1] + truth.velocity[1:])
    assert np.abs(mean_velocity - trapezoid).max() < 0.01
    assert np.abs(truth.velocity).max() > 3.0


# --- gait ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", WALKS)
def test_stance_is_still_and_flat(name):
    truth = WALKS[name]()
    stance = truth.stance
    assert stance.sum() > 0.3 * len(truth)
    assert np.all(truth.velocity[stance] == 0.0)
    assert np.abs(truth.angular_rate[stance]).max() < 1e-12
    assert np.abs(truth.specific_force[stance] - [0.0, 0.0, G]).max() < 1e-9
    body_z = rotation.rotate(truth.quaternion[stance], np.array([0.0, 0.0, 1.0]))
    assert np.abs(body_z - [0.0, 0.0, 1.0]).max() < 1e-12
    assert np.abs(truth.position[stance, 2]).max() < 1e-12


@pytest.mark.parametrize("name", WALKS)
def test_swing_pitches_the_foot_and_lifts_it(name):
    truth = WALKS[name]()
    swing = ~truth.stance
    body_x = rotation.rotate(truth.quaternion, np.array([1.0, 0.0, 0.0]))
    pitch_deg = np.degrees(np.arcsin(np.clip(body_x[:, 2], -1.0, 1.0)))
    assert pitch_deg[swing].min() == pytest.approx(-35.0, abs=0.5)
    assert pitch_deg[swing].max() == pytest.approx(20.0, abs=0.5)
    assert truth.position[swing, 2].max() == pytest.approx(0.12, abs=1e-3)
    speed = np.linalg.norm(truth.velocity, axis=1)
    assert 3.0 < speed.max() < 7.0
    assert 2.0 < np.abs(truth.angular_rate).max() < 8.0


@pytest.mark.parametrize("name", WALKS)
def test_one_step_per_second_with_strides_of_one_to_one_point_four_metres(name):
    truth = WALKS[name]()
    intervals = truth.stance_intervals()
    starts = np.array([a for a, _ in intervals]) / truth.rate_hz
    durations = np.array([b - a for a, b in intervals]) / truth.rate_hz
    cadence = np.diff(starts[1:])
    assert np.abs(cadence - 1.0).max() < 0.02
    assert np.all((durations[1:-1] > 0.4) & (durations[1:-1] < 0.6))
    assert durations[0] >= 1.99 and durations[-1] >= 1.99
    strides = np.linalg.norm(np.diff(stance_positions(truth), axis=0), axis=1)
    assert np.all((strides > 1.0) & (strides <= 1.4))


def test_straight_walk_ends_twelve_metres_along_the_heading():
    east = walk_straight(rate_hz=100.0)
    assert east.position[0] == pytest.approx([0.0, 0.0, 0.0])
    assert east.position[-1] == pytest.approx([12.0, 0.0, 0.0], abs=1e-9)
    assert np.abs(east.position[:, 1]).max() < 1e-12
    assert np.abs(east.heading_rad).max() < 1e-12
    north = walk_straight(length_m=12.0, rate_hz=100.0, initial_heading_deg=90.0)
    assert north.position[-1] == pytest.approx([0.0, 12.0, 0.0], abs=1e-9)
    assert north.heading_rad[north.stance] == pytest.approx(math.pi / 2, abs=1e-12)


def test_rectangle_is_closed_and_has_its_corners():
    truth = walk_rectangle(width_m=20.0, height_m=10.0, laps=1, rate_hz=100.0)
    steps = stance_positions(truth)
    assert truth.position[-1] == pytest.approx(truth.position[0], abs=1e-9)
    for corner in ([20.0, 0.0, 0.0], [20.0, 10.0, 0.0], [0.0, 10.0, 0.0]):
        assert np.linalg.norm(steps - corner, axis=1).min() < 1e-9
    path = np.linalg.norm(np.diff(steps, axis=0), axis=1).sum()
    assert path == pytest.approx(60.0, abs=1e-9)
    turned = np.unwrap(truth.heading_rad)
    assert turned[-1] - turned[0] == pytest.approx(1.5 * math.pi, abs=1e-9)


def test_long_rectangle_walk_is_two_hundred_metres():
    truth = walk_rectangle(width_m=30.0, height_m=20.0, laps=2, rate_hz=400.0)
    path = np.linalg.norm(np.diff(stance_positions(truth), axis=0), axis=1).sum()
    assert path == pytest.approx(200.0, abs=1e-9)
    assert truth.position[-1] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert truth.duration_s > 150.0
    assert len(truth) == pytest.approx(truth.duration_s * 400.0)


def test_figure_eight_turns_left_then_right_and_returns():
    radius = 5.0
    truth = walk_figure_eight(radius_m=radius, rate_hz=100.0)
    assert truth.position[-1] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert truth.position[:, 1].max() == pytest.approx(2 * radius, abs=0.05)
    assert truth.position[:, 1].min() == pytest.approx(-2 * radius, abs=0.05)
    turned = np.unwrap(truth.heading_rad)
    assert turned.max() - turned[0] == pytest.approx(2 * math.pi, abs=0.3)
    assert turned[-1] - turned[0] == pytest.approx(0.0, abs=1e-9)
    path = np.linalg.norm(np.diff(stance_positions(truth), axis=0), axis=1).sum()
    assert path == pytest.approx(4 * math.pi * radius, rel=0.01)


def test_general_walk_follows_waypoints_and_keeps_their_frame():
    waypoints = [[3.0, 1.0], [9.0, 1.0], [9.0, -4.0], [5.0, -7.0]]
    truth = walk(waypoints, rate_hz=100.0, gait=Gait(stride_m=1.2, step_period_s=1.1))
    steps = stance_positions(truth)
    for point in waypoints:
        assert np.linalg.norm(steps[:, :2] - point, axis=1).min() < 1e-9
    assert truth.position[0, :2] == pytest.approx(waypoints[0])
    assert truth.position[-1, :2] == pytest.approx(waypoints[-1])
    starts = np.array([a for a, _ in truth.stance_intervals()]) / truth.rate_hz
    assert np.abs(np.diff(starts[1:]) - 1.1).max() < 0.02
    assert np.linalg.norm(np.diff(steps, axis=0), axis=1).max() <= 1.2 + 1e-9


# --- calibration motions ------------------------------------------------------------------------


def test_calibration_rotation_turns_fully_about_each_axis_in_turn():
    truth = calibration_rotation(rate_hz=100.0, turn_s=8.0, pause_s=2.0)
    dt = 1.0 / truth.rate_hz
    moving = np.linalg.norm(truth.angular_rate, axis=1) > 0.0
    edges = np.diff(np.concatenate([[0], moving.astype(int), [0]]))
    runs = list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))
    assert len(runs) == 3
    for axis, (first, last) in enumerate(runs):
        turned = truth.angular_rate[first:last].sum(axis=0) * dt
        expected = np.zeros(3)
        expected[axis] = 2 * math.pi
        assert turned == pytest.approx(expected, abs=1e-9)
    assert rotation.angle_between(truth.quaternion[0], truth.quaternion[-1]) < 1e-9
    assert truth.stance[0] and truth.stance[-1]
    assert np.all(truth.velocity == 0.0)


def test_tumble_covers_the_sphere():
    truth = tumble(duration_s=60.0, rate_hz=100.0, seed=0)
    gravity_in_body = truth.specific_force
    field_in_body = simulate(truth, mag=MagnetometerModel()).mag
    assert coverage(gravity_in_body) > 0.8
    assert coverage(field_in_body) > 0.8
    assert coverage(walk_straight().specific_force) < 0.2
    assert truth.stance[0] and truth.stance[-1]


def test_tumble_is_deterministic_with_a_seed():
    first = tumble(duration_s=10.0, seed=5)
    again = tumble(duration_s=10.0, seed=5)
    other = tumble(duration_s=10.0, seed=6)
    assert np.array_equal(first.quaternion, again.quaternion)
    assert not np.allclose(first.quaternion, other.quaternion)


def test_tilted_rotation_stays_within_the_tilt_and_turns_in_yaw():
    truth = tilted_rotation(max_tilt_deg=40.0, yaw_turns=3.0, rate_hz=100.0)
    body_z = rotation.rotate(truth.quaternion, np.array([0.0, 0.0, 1.0]))
    tilt_deg = np.degrees(np.arccos(np.clip(body_z[:, 2], -1.0, 1.0)))
    assert tilt_deg.max() <= 40.0 + 1e-9
    assert tilt_deg.max() > 39.0
    turned = np.unwrap(truth.heading_rad)
    assert turned[-1] - turned[0] == pytest.approx(6 * math.pi, abs=1e-9)
    assert np.all(truth.position == 0.0)
    assert tilt_deg[0] < 1e-6 and tilt_deg[-1] < 1e-6
    assert coverage(simulate(truth, mag=MagnetometerModel()).mag) < 0.8


def test_turn_in_place_takes_the_shorter_way_and_stands_still():
    truth = turn_in_place(2.5, -2.5, np.array([3.0, 4.0, 0.0]), rate_hz=100.0)
    turned = np.unwrap(truth.heading_rad)
    assert turned[-1] - turned[0] == pytest.approx(2 * math.pi - 5.0, abs=1e-9)
    assert np.all(truth.position == [3.0, 4.0, 0.0]) and np.all(truth.velocity == 0.0)
    assert truth.stance[0] and truth.stance[-1] and not truth.stance.all()
    assert truth.duration_s == pytest.approx(6.0)


def test_calibrate_and_walk_loops_back_to_its_start():
    truth = calibrate_and_walk(rate_hz=100.0)
    assert truth.name == "calibration_rotation+walk_rectangle+turn_in_place"
    assert truth.position[-1] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert rotation.angle_between(truth.quaternion[0], truth.quaternion[-1]) < 1e-9
    assert np.array_equal(truth.t, np.arange(len(truth)) / 100.0)


def test_only_trajectories_of_one_rate_join():
    with pytest.raises(ValueError, match="cannot join 'tumble' \\(200.0 Hz"):
        concatenate(calibration_rotation(rate_hz=100.0), tumble(duration_s=5.0, rate_hz=200.0))
    with pytest.raises(ValueError, match="at least one"):
        concatenate()


# --- magnetometer -------------------------------------------------------------------------------


def test_undistorted_noise_free_magnetometer_reads_the_field_magnitude():
    truth = tumble(duration_s=20.0, seed=1)
    model = MagnetometerModel(field_ut=48.5, inclination_deg=57.0, declination_deg=-6.0)
    data = simulate(truth, mag=model)
    assert np.linalg.norm(data.mag, axis=1) == pytest.approx(48.5, abs=1e-9)
    assert np.array_equal(data.mag, data.mag_true)


def test_magnetometer_dip_and_heading_when_flat():
    truth = walk_straight(rate_hz=100.0, initial_heading_deg=30.0)
    data = simulate(truth, mag=MagnetometerModel(inclination_deg=60.0, declination_deg=10.0))
    flat = data.mag[truth.stance]
    dip = np.degrees(np.arctan2(-flat[:, 2], np.linalg.norm(flat[:, :2], axis=1)))
    assert dip == pytest.approx(60.0, abs=1e-9)
    north_in_body = np.degrees(np.arctan2(flat[:, 1], flat[:, 0]))
    assert north_in_body == pytest.approx(90.0 - 10.0 - 30.0, abs=1e-9)


def test_distorted_magnetometer_follows_the_interference_model():
    rng = np.random.default_rng(11)
    hard_iron, soft_iron = random_distortion(rng)
    truth = tumble(duration_s=20.0, seed=2)
    model = MagnetometerModel(hard_iron=hard_iron, soft_iron=soft_iron, noise_ut=0.0)
    data = simulate(truth, mag=model)
    assert data.mag == pytest.approx(data.mag_true @ soft_iron.T + hard_iron, abs=1e-9)
    recovered = np.linalg.solve(soft_iron, (data.mag - hard_iron).T).T
    assert recovered == pytest.approx(data.mag_true, abs=1e-9)
    assert np.ptp(np.linalg.norm(data.mag, axis=1)) > 5.0


def test_magnetometer_noise_has_the_given_deviation():
    truth = tumble(duration_s=60.0, seed=4)
    data = simulate(truth, mag=MagnetometerModel(noise_ut=0.5), seed=9)
    error = data.mag - data.mag_true
    assert error.std(axis=0) == pytest.approx(0.5, rel=0.05)
    assert np.abs(error.mean(axis=0)).max() < 0.05


def test_disturbance_acts_only_near_its_place():
    place = (6.0, 0.5, 0.0)
    disturbance = Disturbance(position_enu=place, strength_ut=30.0, radius_m=1.5)
    truth = walk_straight(rate_hz=100.0)
    data = simulate(truth, mag=MagnetometerModel(disturbances=[disturbance]))
    extra = np.linalg.norm(data.mag_true - data.mag_earth, axis=1)
    distance = np.linalg.norm(truth.position - np.array(place), axis=1)
    assert np.all(extra[distance >= 1.5] == 0.0)
    assert extra[distance < 1.0].min() > 0.0
    assert 10.0 < extra.max() <= 2 * 30.0
    near = np.argmin(distance)
    assert np.linalg.norm(disturbance.field_enu(np.array([place]))) == pytest.approx(30.0)
    assert extra[near] == pytest.approx(extra.max(), rel=0.5)


def test_disturbance_field_is_smooth_across_its_edge():
    disturbance = Disturbance(position_enu=(0.0, 0.0, 0.0), strength_ut=20.0, radius_m=2.0)
    x = np.linspace(1.9, 2.1, 2001)
    field = disturbance.field_enu(np.stack([x, np.zeros_like(x), np.full_like(x, 0.3)], 1))
    assert np.abs(np.diff(field, axis=0)).max() < 1e-3
    assert np.all(field[x >= 2.0] == 0.0)


# --- IMU model ----------------------------------------------------------------------------------


def test_mti_g710_noise_and_bias_figures():
    model = ImuModel.mti_g710()
    assert model.gyro_noise_density_rad_s_rthz == pytest.approx(math.radians(0.01))
    assert model.acc_noise_density_m_s2_rthz == pytest.approx(60e-6 * G)
    truth = tilted_rotation(duration_s=120.0, rate_hz=400.0)
    data = simulate(truth, imu=model, seed=7)
    gyr_noise = data.gyr - truth.angular_rate - data.gyr_bias
    acc_noise = data.acc - truth.specific_force - data.acc_bias
    assert gyr_noise.std(axis=0) == pytest.approx(math.radians(0.01) * 20.0, rel=0.03)
    assert acc_noise.std(axis=0) == pytest.approx(60e-6 * G * 20.0, rel=0.03)
    assert np.abs(data.gyr_bias[0]).max() > 0.0
    wander = np.abs(data.gyr_bias[-1] - data.gyr_bias[0]).max()
    assert 0.0 < wander < math.radians(10.0 / 3600.0) * 5


def test_constant_bias_and_ideal_model():
    truth = walk_straight(rate_hz=100.0)
    ideal = simulate(truth, imu=ImuModel())
    assert np.array_equal(ideal.gyr, truth.angular_rate)
    assert np.array_equal(ideal.acc, truth.specific_force)
    assert ideal.mag is None and ideal.mag_true is None
    biased = simulate(truth, imu=ImuModel(gyro_bias_rad_s=(0.01, -0.02, 0.03)))
    assert biased.gyr - truth.angular_rate == pytest.approx(
        np.tile([0.01, -0.02, 0.03], (len(truth), 1))
    )


def test_simulation_is_deterministic_and_streams_are_independent():
    truth = walk_straight(rate_hz=100.0)
    imu = ImuModel.mti_g710()
    mag = MagnetometerModel(noise_ut=0.3)
    first = simulate(truth, imu, mag, seed=3)
    again = simulate(truth, imu, mag, seed=3)
    other = simulate(truth, imu, mag, seed=4)
    imu_only = simulate(truth, imu, None, seed=3)
    assert np.array_equal(first.gyr, again.gyr) and np.array_equal(first.mag, again.mag)
    assert not np.allclose(first.gyr, other.gyr)
    assert np.array_equal(first.acc, imu_only.acc)


def test_random_distortion_draws_within_bounds():
    rng = np.random.default_rng(0)
    draws = [random_distortion(rng) for _ in range(300)]
    hard = np.array([h for h, _ in draws])
    soft = np.array([f for _, f in draws])
    assert np.linalg.norm(hard, axis=1).max() <= 40.0
    assert np.linalg.norm(hard, axis=1).max() > 35.0
    assert np.abs(soft - np.eye(3)).max() <= 0.2
    assert np.abs(soft - np.eye(3)).max() > 0.19
    assert np.allclose(soft, np.transpose(soft, (0, 2, 1)))
    assert np.linalg.eigvalsh(soft).min() > 0.0
    general = random_distortion(rng, 10.0, 0.5, symmetric=False)[1]
    assert not np.allclose(general, general.T)
    assert np.linalg.eigvalsh(0.5 * (general + general.T)).min() > 0.0


# --- bad input ----------------------------------------------------------------------------------


@pytest.mark.parametrize("rate", [-100.0, 0.0, float("nan"), float("inf"), 1e6])
def test_bad_rate_is_rejected(rate):
    for scenario in (walk_straight, calibration_rotation, tumble, tilted_rotation):
        with pytest.raises(ValueError, match="rate_hz"):
            scenario(rate_hz=rate)


@pytest.mark.parametrize(
    ("waypoints", "message"),
    [
        ([], "non-empty"),
        ([[1.0, 2.0]], "two distinct"),
        ([[1.0, 2.0], [1.0, 2.0]], "two distinct"),
        ([[0.0, 0.0], [float("nan"), 1.0]], "finite"),
        ([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]], "horizontally"),
        ([1.0, 2.0, 3.0], "non-empty"),
    ],
)
def test_bad_waypoints_are_rejected(waypoints, message):
    with pytest.raises(ValueError, match=message):
        walk(waypoints)


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: walk_straight(length_m=-1.0), "length_m"),
        (lambda: walk_straight(length_m=float("inf")), "length_m"),
        (lambda: walk_straight(initial_heading_deg=float("nan")), "initial_heading_deg"),
        (lambda: walk_rectangle(width_m=0.0), "width_m"),
        (lambda: walk_rectangle(laps=0), "laps"),
        (lambda: walk_figure_eight(radius_m=-2.0), "radius_m"),
        (lambda: walk_straight(gait=Gait(stance_s=1.2)), "stance_s"),
        (lambda: walk_straight(gait=Gait(stride_m=0.0)), "stride_m"),
        (lambda: walk_straight(gait=Gait(step_height_m=float("nan"))), "step_height_m"),
        (lambda: calibration_rotation(axes="xw"), "axes"),
        (lambda: calibration_rotation(turn_s=-1.0), "turn_s"),
        (lambda: calibration_rotation(turns_per_axis=0), "turns_per_axis"),
        (lambda: tumble(duration_s=1.0), "duration_s"),
        (lambda: tumble(duration_s=float("nan")), "duration_s"),
        (lambda: tilted_rotation(max_tilt_deg=120.0), "max_tilt_deg"),
        (lambda: tilted_rotation(max_tilt_deg=-5.0), "max_tilt_deg"),
        (lambda: turn_in_place(0.0, 1.0, np.zeros(3), turn_s=0.0), "turn_s"),
        (lambda: turn_in_place(0.0, 1.0, np.zeros(3), still_s=-1.0), "still_s"),
        (lambda: MagnetometerModel(hard_iron=(1.0, 2.0)), "hard_iron"),
        (lambda: MagnetometerModel(hard_iron=(1.0, float("nan"), 0.0)), "hard_iron"),
        (lambda: MagnetometerModel(soft_iron=np.zeros((3, 3))), "soft_iron"),
        (lambda: MagnetometerModel(noise_ut=-1.0), "noise_ut"),
        (lambda: MagnetometerModel(inclination_deg=95.0), "inclination_deg"),
        (lambda: MagnetometerModel(disturbances=[(0.0, 0.0, 0.0)]), "Disturbance"),
        (lambda: Disturbance((0.0, 0.0, 0.0), 10.0, 0.0), "radius_m"),
        (lambda: Disturbance((0.0, 0.0), 10.0, 1.0), "position_enu"),
        (lambda: Disturbance((0.0, 0.0, 0.0), 10.0, 1.0, (0.0, 0.0, 0.0)), "direction_enu"),
        (lambda: ImuModel(gyro_noise_density_rad_s_rthz=-1.0), "gyro_noise_density"),
        (lambda: ImuModel(acc_bias_m_s2=(0.0, float("inf"), 0.0)), "acc_bias_m_s2"),
        (lambda: random_distortion(np.random.default_rng(0), soft_iron_max=1.5), "soft_iron_max"),
        (lambda: random_distortion(np.random.default_rng(0), -1.0), "hard_iron_max_ut"),
    ],
)
def test_bad_arguments_are_rejected_with_their_name(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_strapdown_rejects_mismatched_signals():
    with pytest.raises(ValueError, match="shape"):
        strapdown(np.zeros((10, 3)), np.zeros((9, 3)), 100.0, [1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="rate_hz"):
        strapdown(np.zeros((10, 3)), np.zeros((10, 3)), -1.0, [1.0, 0.0, 0.0, 0.0])

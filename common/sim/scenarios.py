"""Motion scenarios with exact ground truth: calibration motions and walks of a foot-mounted sensor.

Every scenario defines position and attitude as smooth (C2) functions of time with an analytic
velocity, samples them at t_k = k / rate_hz and derives the inertial signals with
`trajectory.from_poses` (interval convention documented in `common.sim.trajectory`).
Frames: ENU navigation frame with the origin at the start point (for `walk`, the waypoints' own
frame), body frame of the sensor (x toes-forward, y left, z up when the foot is flat).
Headings are ENU yaw: the body x axis from east, counter-clockwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.sim import rotation
from common.sim.trajectory import (
    STANDARD_GRAVITY_M_S2,
    Trajectory,
    concatenate,
    from_poses,
    validate_rate,
)

_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def _finite(name: str, value: float, low: float | None = None, high: float | None = None) -> float:
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if low is not None and number < low:
        raise ValueError(f"{name} must be >= {low}, got {value!r}")
    if high is not None and number > high:
        raise ValueError(f"{name} must be <= {high}, got {value!r}")
    return number


def _positive(name: str, value: float) -> float:
    number = _finite(name, value)
    if number <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return number


def _smoothstep(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-jerk step S(x) = 10x³ - 15x⁴ + 6x⁵ on [0, 1] (clamped) and dS/dx; S', S'' vanish
    at both ends, so a piecewise motion built from it is C2."""
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10.0 - 15.0 * x + 6.0 * x**2), 30.0 * x**2 * (1.0 - x) ** 2


def _bump(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """B(x) = 64 x³ (1 - x)³ on [0, 1], zero outside, peak 1 at x = 0.5, and dB/dx; C2."""
    x = np.clip(x, 0.0, 1.0)
    return 64.0 * x**3 * (1.0 - x) ** 3, 192.0 * x**2 * (1.0 - x) ** 2 * (1.0 - 2.0 * x)


def _smoothstep_integral(x: np.ndarray) -> np.ndarray:
    """∫₀ˣ S(u) du for x in [0, 1]; equals 1/2 at x = 1."""
    return x**4 * (2.5 - 3.0 * x + x**2)


def _time_warp(
    t: np.ndarray, start_s: float, end_s: float, ramp_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Motion time w(t) and dw/dt: still before start_s and after end_s, dw/dt rising from 0 to 1
    over ramp_s along the minimum-jerk step and falling back the same way (C2)."""
    up = np.clip((t - start_s) / ramp_s, 0.0, 1.0)
    down = np.clip((end_s - t) / ramp_s, 0.0, 1.0)
    middle = np.clip(t, start_s + ramp_s, end_s - ramp_s) - (start_s + ramp_s)
    warp = ramp_s * (_smoothstep_integral(up) + 0.5 - _smoothstep_integral(down)) + middle
    rate = np.minimum(_smoothstep(up)[0], _smoothstep(down)[0])
    return warp, rate


def _sample_times(duration_s: float, rate_hz: float) -> np.ndarray:
    """t_k for k = 0..N with N = round(duration_s * rate_hz) (N + 1 poses, N intervals)."""
    count = max(1, int(round(duration_s * rate_hz)))
    return np.arange(count + 1) / rate_hz


def _warped_times(
    duration: float, rate: float, still: float, ramp: float, duration_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample times over `duration` s and the motion time w(t), dw/dt of `_time_warp`: still
    for `still` s at both ends, ramps of `ramp` s. ValueError (naming the given `duration_s`)
    when the duration cannot hold both still spans and both ramps."""
    if duration < 2.0 * (still + ramp):
        raise ValueError(f"duration_s must be at least 2 * (still_s + ramp_s), got {duration_s!r}")
    t = _sample_times(duration, rate)
    warp, warp_rate = _time_warp(t, still, duration - still, ramp)
    return t, warp, warp_rate


def _still_position(count: int) -> tuple[np.ndarray, np.ndarray]:
    return np.zeros((count, 3)), np.zeros((count, 3))


def calibration_rotation(
    rate_hz: float = 100.0,
    turn_s: float = 8.0,
    pause_s: float = 2.0,
    turns_per_axis: int = 1,
    axes: str = "xyz",
    initial_heading_deg: float = 0.0,
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
) -> Trajectory:
    """The paper's calibration motion: from flat, full turns about each body axis in turn
    (`axes`, e.g. "xyz"), each turn a minimum-jerk profile over turn_s seconds, with still pauses
    of pause_s before, between and after. The sensor stays at the origin."""
    rate = validate_rate(rate_hz)
    turn = _positive("turn_s", turn_s)
    pause = _finite("pause_s", pause_s, low=0.0)
    if int(turns_per_axis) != turns_per_axis or turns_per_axis < 1:
        raise ValueError(f"turns_per_axis must be a positive integer, got {turns_per_axis!r}")
    if not axes or any(axis not in _AXES for axis in axes):
        raise ValueError(f"axes must be a non-empty string of 'x', 'y', 'z', got {axes!r}")
    heading = math.radians(_finite("initial_heading_deg", initial_heading_deg))
    t = _sample_times(pause + len(axes) * (turn + pause), rate)
    start = rotation.from_yaw_pitch_roll(heading, 0.0, 0.0)
    rotation_vector = np.zeros((len(t), 3))
    moving = np.zeros(len(t), dtype=bool)
    for index, axis in enumerate(axes):
        begin = pause + index * (turn + pause)
        progress = (t - begin) / turn
        inside = (progress > 0.0) & (progress < 1.0)
        angle = 2.0 * math.pi * turns_per_axis * _smoothstep(progress)[0]
        rotation_vector[inside] = np.outer(angle[inside], _AXES[axis])
        moving |= inside
    quaternion = rotation.multiply(start, rotation.exp(rotation_vector))
    position, velocity = _still_position(len(t))
    return from_poses(
        rate, position, velocity, quaternion, ~moving, "calibration_rotation", gravity_m_s2
    )


def turn_in_place(
    from_yaw_rad: float,
    to_yaw_rad: float,
    at_enu: np.ndarray,
    rate_hz: float = 100.0,
    still_s: float = 1.0,
    turn_s: float = 4.0,
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
) -> Trajectory:
    """Standing flat at `at_enu` (m), a minimum-jerk yaw turn from `from_yaw_rad` to
    `to_yaw_rad` the shorter way over turn_s seconds, still for still_s before and after:
    brings a looped walk back to the heading it started with."""
    rate = validate_rate(rate_hz)
    still = _finite("still_s", still_s, low=0.0)
    turn = _positive("turn_s", turn_s)
    t = _sample_times(2 * still + turn, rate)
    step = _smoothstep((t - still) / turn)[0]
    delta = (to_yaw_rad - from_yaw_rad + math.pi) % (2 * math.pi) - math.pi
    yaw = from_yaw_rad + delta * step
    quaternion = rotation.from_yaw_pitch_roll(yaw, np.zeros_like(yaw), np.zeros_like(yaw))
    position = np.broadcast_to(np.asarray(at_enu, dtype=float), (len(t), 3)).copy()
    stance = (t <= still) | (t >= still + turn)
    return from_poses(
        rate, position, np.zeros((len(t), 3)), quaternion, stance, "turn_in_place", gravity_m_s2
    )


def tumble(
    duration_s: float = 60.0,
    rate_hz: float = 100.0,
    seed: int = 0,
    initial_heading_deg: float = 0.0,
    still_s: float = 1.0,
    ramp_s: float = 1.0,
    angular_rate_rad_s: float = 1.5,
    translation_m: float = 0.05,
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
) -> Trajectory:
    """Free tumbling in the hand that covers the sphere of attitudes: yaw, pitch and roll each a
    steady spin plus three random sinusoids (0.03–0.25 Hz, drawn from `seed`), of typical rate
    angular_rate_rad_s, and a translation of a few centimetres. Still for still_s at both ends,
    motion fading in and out over ramp_s."""
    rate = validate_rate(rate_hz)
    duration = _positive("duration_s", duration_s)
    still = _finite("still_s", still_s, low=0.0)
    ramp = _positive("ramp_s", ramp_s)
    spin = _positive("angular_rate_rad_s", angular_rate_rad_s)
    amplitude = _finite("translation_m", translation_m, low=0.0)
    heading = math.radians(_finite("initial_heading_deg", initial_heading_deg))
    t, warp, warp_rate = _warped_times(duration, rate, still, ramp, duration_s)
    rng = np.random.default_rng(seed)

    frequency = rng.uniform(0.03, 0.25, size=(6, 3))
    phase = rng.uniform(0.0, 2.0 * math.pi, size=(6, 3))
    drift = spin * rng.uniform(0.3, 0.6, size=3) * rng.choice([-1.0, 1.0], size=3)
    omega = 2.0 * math.pi * frequency[:3]
    gain = spin / (omega * math.sqrt(3.0))
    angles = []
    for axis in range(3):
        wave = np.sin(np.outer(warp, omega[:, axis]) + phase[:3, axis]) - np.sin(phase[:3, axis])
        angles.append(drift[axis] * warp + wave @ gain[:, axis])
    yaw, pitch, roll = angles
    quaternion = rotation.from_yaw_pitch_roll(heading + yaw, pitch, roll)

    omega_p = 2.0 * math.pi * frequency[3:]
    argument = np.einsum("n,ij->nij", warp, omega_p) + phase[3:]
    position = amplitude / 3.0 * (np.sin(argument) - np.sin(phase[3:])).sum(axis=1)
    velocity = amplitude / 3.0 * (np.cos(argument) * omega_p).sum(axis=1) * warp_rate[:, None]
    stance = warp_rate == 0.0
    return from_poses(rate, position, velocity, quaternion, stance, "tumble", gravity_m_s2)


def tilted_rotation(
    max_tilt_deg: float = 40.0,
    duration_s: float = 60.0,
    rate_hz: float = 100.0,
    yaw_turns: float = 3.0,
    tilt_period_s: float = 7.0,
    initial_heading_deg: float = 0.0,
    still_s: float = 1.0,
    ramp_s: float = 1.0,
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
) -> Trajectory:
    """The partial rotations a foot allows: yaw_turns full turns about the vertical while the sole
    tilts by up to max_tilt_deg (tilt α = max · sin²(π w / T), T ≈ tilt_period_s, towards a
    direction that circles once per 11/7 tilt periods relative to the foot). The body z axis never
    leaves the cone of half-angle max_tilt_deg about the vertical; flat at both ends."""
    rate = validate_rate(rate_hz)
    max_tilt = math.radians(_finite("max_tilt_deg", max_tilt_deg, low=0.0, high=90.0))
    duration = _positive("duration_s", duration_s)
    turns = _finite("yaw_turns", yaw_turns)
    period = _positive("tilt_period_s", tilt_period_s)
    still = _finite("still_s", still_s, low=0.0)
    ramp = _positive("ramp_s", ramp_s)
    heading = math.radians(_finite("initial_heading_deg", initial_heading_deg))
    t, warp, warp_rate = _warped_times(duration, rate, still, ramp, duration_s)
    motion_span = warp[-1]
    cycles = max(1, round(motion_span / period))
    tilt = max_tilt * np.sin(math.pi * cycles * warp / motion_span) ** 2
    tilt_direction = 2.0 * math.pi * warp / (period * 11.0 / 7.0)
    yaw = heading + 2.0 * math.pi * turns * warp / motion_span
    tilt_axis = np.stack([np.cos(tilt_direction), np.sin(tilt_direction), np.zeros_like(warp)], 1)
    quaternion = rotation.multiply(
        rotation.from_axis_angle(np.array([0.0, 0.0, 1.0]), yaw),
        rotation.from_axis_angle(tilt_axis, tilt),
    )
    position, velocity = _still_position(len(t))
    stance = warp_rate == 0.0
    return from_poses(rate, position, velocity, quaternion, stance, "tilted_rotation", gravity_m_s2)


@dataclass(frozen=True)
class Gait:
    """Gait of the instrumented foot. One step of that foot (a stride) every step_period_s: a
    stance of stance_s (foot still and flat on the ground, z = waypoint height) then a swing:
    heel-off pitching the toes down to toe_off_pitch_deg, forward travel of up to stride_m with
    the foot lifted by step_height_m, toes up to heel_strike_pitch_deg before the foot lands flat.
    still_s of stance at the start and at the end. Turns sharper than corner_deg between
    waypoint segments get a footstep exactly on the corner."""

    stride_m: float = 1.3
    step_period_s: float = 1.0
    stance_s: float = 0.45
    step_height_m: float = 0.12
    toe_off_pitch_deg: float = 35.0
    heel_strike_pitch_deg: float = 20.0
    still_s: float = 2.0
    corner_deg: float = 30.0

    def validated(self) -> Gait:
        """This gait; ValueError naming the first field out of range."""
        _positive("stride_m", self.stride_m)
        _positive("step_period_s", self.step_period_s)
        _finite("stance_s", self.stance_s, low=0.0)
        if self.stance_s >= self.step_period_s:
            raise ValueError(
                f"stance_s ({self.stance_s}) must be shorter than step_period_s "
                f"({self.step_period_s})"
            )
        _finite("step_height_m", self.step_height_m, low=0.0)
        _finite("toe_off_pitch_deg", self.toe_off_pitch_deg, low=0.0, high=80.0)
        _finite("heel_strike_pitch_deg", self.heel_strike_pitch_deg, low=0.0, high=80.0)
        _finite("still_s", self.still_s, low=0.0)
        _finite("corner_deg", self.corner_deg, low=0.0, high=180.0)
        return self


_HORIZONTAL_TRAVEL = (0.05, 0.95)
_TOE_DOWN_SPAN = (0.0, 0.55)
_TOE_UP_SPAN = (0.45, 1.0)


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _footsteps(waypoints: np.ndarray, stride_m: float, corner_deg: float) -> np.ndarray:
    """Stance positions along the polyline: every corner sharper than corner_deg, and between
    corners equal arc-length steps of at most stride_m."""
    keep = np.concatenate([[True], np.linalg.norm(np.diff(waypoints, axis=0), axis=1) > 1e-9])
    points = waypoints[keep]
    if len(points) < 2:
        raise ValueError("waypoints_enu needs at least two distinct points")
    segment = np.diff(points, axis=0)
    if (np.linalg.norm(segment[:, :2], axis=1) <= 1e-9).any():
        raise ValueError("consecutive waypoints must differ horizontally")
    direction = np.arctan2(segment[:, 1], segment[:, 0])
    turn = np.abs(_wrap(np.diff(direction)))
    breaks = np.concatenate(
        [[0], np.flatnonzero(turn > math.radians(corner_deg)) + 1, [len(points) - 1]]
    )
    steps = [points[:1]]
    for first, last in zip(breaks[:-1], breaks[1:], strict=True):
        run = points[first : last + 1]
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(run, axis=0), axis=1))])
        count = max(1, math.ceil(arc[-1] / stride_m - 1e-9))
        target = np.linspace(0.0, arc[-1], count + 1)[1:]
        steps.append(np.stack([np.interp(target, arc, run[:, i]) for i in range(3)], axis=1))
    return np.concatenate(steps)


def walk(
    waypoints_enu: np.ndarray,
    rate_hz: float = 100.0,
    gait: Gait | None = None,
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
    name: str = "walk",
) -> Trajectory:
    """A walk of the instrumented foot along a polyline of waypoints (M ≥ 2, columns E, N and
    optionally U, metres), starting still at the first waypoint and ending still at the last.

    Footsteps lie on the polyline (`Gait.corner_deg`, `Gait.stride_m`); each swing travels the
    straight chord between footsteps; the stance heading is the direction of the next chord
    (the last: of the final chord), and the heading turns smoothly during the swing. Pitch is
    ENU pitch (body x above the horizon positive): negative at toe-off, positive before heel
    strike, zero in stance; roll is zero throughout."""
    gait = (gait or Gait()).validated()
    rate = validate_rate(rate_hz)
    waypoints = np.asarray(waypoints_enu, dtype=float)
    if waypoints.ndim != 2 or waypoints.shape[0] == 0 or waypoints.shape[1] not in (2, 3):
        raise ValueError(
            f"waypoints_enu must be a non-empty (M, 2) or (M, 3) array, got shape {waypoints.shape}"
        )
    if not np.isfinite(waypoints).all():
        raise ValueError("waypoints_enu must be finite")
    if waypoints.shape[1] == 2:
        waypoints = np.concatenate([waypoints, np.zeros((len(waypoints), 1))], axis=1)
    footsteps = _footsteps(waypoints, gait.stride_m, gait.corner_deg)
    chord = np.diff(footsteps, axis=0)
    chord_heading = np.arctan2(chord[:, 1], chord[:, 0])
    stance_heading = np.concatenate([chord_heading, chord_heading[-1:]])
    stance_heading = stance_heading[0] + np.concatenate(
        [[0.0], np.cumsum(_wrap(np.diff(stance_heading)))]
    )

    swings = len(chord)
    swing_s = gait.step_period_s - gait.stance_s
    swing_start = gait.still_s + gait.step_period_s * np.arange(swings)
    duration = swing_start[-1] + swing_s + gait.still_s
    t = _sample_times(duration, rate)
    index = np.clip(np.searchsorted(swing_start, t, side="right") - 1, 0, swings - 1)
    phase_raw = (t - swing_start[index]) / swing_s
    in_swing = (phase_raw > 0.0) & (phase_raw < 1.0)
    phase = np.clip(phase_raw, 0.0, 1.0)

    travel_from, travel_to = _HORIZONTAL_TRAVEL
    travel_span = travel_to - travel_from
    progress, progress_rate = _smoothstep((phase - travel_from) / travel_span)
    progress_rate = progress_rate / (travel_span * swing_s)
    lift, lift_rate = _bump(phase)

    position = footsteps[index] + chord[index] * progress[:, None]
    position[:, 2] += gait.step_height_m * lift
    velocity = chord[index] * progress_rate[:, None]
    velocity[:, 2] += gait.step_height_m * lift_rate / swing_s

    down_from, down_to = _TOE_DOWN_SPAN
    up_from, up_to = _TOE_UP_SPAN
    toe_down = _bump((phase - down_from) / (down_to - down_from))[0]
    toe_up = _bump((phase - up_from) / (up_to - up_from))[0]
    pitch = np.radians(gait.heel_strike_pitch_deg * toe_up - gait.toe_off_pitch_deg * toe_down)
    yaw = stance_heading[index] + (stance_heading[index + 1] - stance_heading[index]) * progress
    quaternion = rotation.from_yaw_pitch_roll(yaw, pitch, np.zeros_like(yaw))
    return from_poses(rate, position, velocity, quaternion, ~in_swing, name, gravity_m_s2)


def _rotated(points: np.ndarray, heading_deg: float) -> np.ndarray:
    angle = math.radians(_finite("initial_heading_deg", heading_deg))
    turn = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    return points @ turn.T


def walk_straight(
    length_m: float = 12.0,
    rate_hz: float = 100.0,
    initial_heading_deg: float = 0.0,
    gait: Gait | None = None,
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
) -> Trajectory:
    """The paper's test walk: length_m in a straight line from the origin along the ENU heading
    initial_heading_deg (0: east)."""
    length = _positive("length_m", length_m)
    end = _rotated(np.array([[0.0, 0.0], [length, 0.0]]), initial_heading_deg)
    return walk(end, rate_hz, gait, gravity_m_s2, name="walk_straight")


def walk_rectangle(
    width_m: float = 20.0,
    height_m: float = 10.0,
    laps: int = 1,
    rate_hz: float = 100.0,
    initial_heading_deg: float = 0.0,
    gait: Gait | None = None,
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
) -> Trajectory:
    """Closed rectangle walked counter-clockwise (left turns) `laps` times from the origin: width_m
    along the initial heading, then height_m to the left, and back. A long walk for heading-drift
    tests: walk_rectangle(30, 20, laps=2) is 200 m."""
    width = _positive("width_m", width_m)
    height = _positive("height_m", height_m)
    if int(laps) != laps or laps < 1:
        raise ValueError(f"laps must be a positive integer, got {laps!r}")
    corners = np.array([[width, 0.0], [width, height], [0.0, height], [0.0, 0.0]])
    points = np.concatenate([np.zeros((1, 2)), np.tile(corners, (int(laps), 1))])
    return walk(
        _rotated(points, initial_heading_deg), rate_hz, gait, gravity_m_s2, "walk_rectangle"
    )


def walk_figure_eight(
    radius_m: float = 5.0,
    laps: int = 1,
    rate_hz: float = 100.0,
    initial_heading_deg: float = 0.0,
    gait: Gait | None = None,
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
) -> Trajectory:
    """Figure eight of two circles of radius_m touching at the origin: from the origin along the
    initial heading, a left-hand circle, then a right-hand circle, back to the origin with the
    starting heading; 4π radius_m per lap."""
    radius = _positive("radius_m", radius_m)
    if int(laps) != laps or laps < 1:
        raise ValueError(f"laps must be a positive integer, got {laps!r}")
    count = max(16, math.ceil(2.0 * math.pi * radius / 0.05))
    angle = np.linspace(0.0, 2.0 * math.pi, count + 1)
    left = np.stack([radius * np.sin(angle), radius * (1.0 - np.cos(angle))], axis=1)
    right = left * np.array([1.0, -1.0])
    lap = np.concatenate([left, right[1:]])
    points = np.concatenate([lap] + [lap[1:]] * (int(laps) - 1))
    return walk(
        _rotated(points, initial_heading_deg), rate_hz, gait, gravity_m_s2, "walk_figure_eight"
    )


def calibrate_and_walk(rate_hz: float = 100.0) -> Trajectory:
    """The paper's calibration rotation at the origin, two laps of the default rectangle back
    to it, and a turn in place to the starting heading, so that the whole repeats seamlessly."""
    calibration = calibration_rotation(rate_hz=rate_hz)
    rectangle = walk_rectangle(laps=2, rate_hz=rate_hz)
    end_yaw = float(rotation.heading(rectangle.quaternion[-1]))
    back = turn_in_place(end_yaw, 0.0, rectangle.position[-1], rate_hz=rate_hz)
    return concatenate(calibration, rectangle, back)

"""Foot-mounted navigation: streaming and batch interfaces over the compiled kernel.

`Navigator.push(t, acc, gyr, mag)` takes one sample (or a block) and returns the navigation
output of the samples completed so far (each sample completes half a detector window and the
stance look-ahead later); `Navigator.finish()` completes the rest. `navigate(t, acc, gyr, mag)`
does the same over whole arrays. Both run the same kernel (common.ins.kernel), so they give
identical results.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from common.ins import causal
from common.ins import kernel as K
from common.ins.strapdown import STANDARD_GRAVITY_M_S2, normal_gravity_m_s2

DETECTORS = {"shoe": 0, "angular_rate": 1, "moving_variance": 2}
STANCE_HOLDS = {"trailing": 0, "look_ahead": 1, "quiet_onset": 2}
POSITIVE_PARAMS = (
    "acc_noise", "gyro_noise", "init_pos_std_m", "init_vel_std_m_s", "init_tilt_std_rad",
    "init_yaw_std_rad", "init_acc_bias_std", "init_gyro_bias_std", "zupt_std_m_s",
    "zaru_std_rad_s", "window_s", "threshold", "detector_acc_std", "detector_gyro_std",
    "auto_factor", "auto_memory_s", "auto_peak_memory_s", "auto_max", "max_dt_s", "gap_factor",
    "mag_heading_std_rad", "mag_norm_tolerance", "mag_inclination_tolerance_deg", "mag_gate_chi2",
)  # fmt: skip
NON_NEGATIVE_PARAMS = (
    "acc_bias_rw", "gyro_bias_rw", "align_max_s", "min_swing_s", "min_stance_s",
    "stance_release_ratio",
)  # fmt: skip
FINITE_PARAMS = ("latitude_deg", "height_m", "inclination_deg", "declination_deg")
PARAM_RULES = (
    (POSITIVE_PARAMS, lambda value: value > 0, "a positive number"),
    (NON_NEGATIVE_PARAMS, lambda value: value >= 0, "zero or a positive number"),
    (FINITE_PARAMS, lambda value: True, "a finite number"),
    (("auto_alpha",), lambda value: 0 <= value <= 1, "between 0 and 1"),
)
"""NavParams fields checked by to_array: which, the test beside finiteness, what they must be."""
G_M_S2 = STANDARD_GRAVITY_M_S2
FLAG_OUTPUTS = ("stance", "heading_update")
MAX_WINDOW = 65
RING_LENGTH = MAX_WINDOW + K.MAX_LOOK_AHEAD
"""Samples the kernel's ring holds: the widest detector window and the longest look-ahead."""


@dataclass
class NavParams:
    """Filter, detector and gate parameters; the defaults serve every recording.

    Noise densities are continuous-time (per √Hz), so they hold at any sample rate: acc_noise
    (m/s²/√Hz) and gyro_noise (rad/s/√Hz) are inflated over the sensors' own to cover the foot's
    unmodelled motion. Gravity: gravity_m_s2, else normal gravity at latitude_deg/height_m.
    Stance: detector "shoe" (GLRT, Skog et al. 2010, with detector_acc_std/detector_gyro_std
    setting the scale of its statistic), "angular_rate" (energy of the rate) or "moving_variance"
    (of the specific force), over window samples (odd) or, when window is 0, window_s seconds at
    the sample interval measured from the first samples. Threshold: fixed `threshold`, or with
    auto_threshold the gait-adaptive one, auto_factor × floor^(1−auto_alpha) × peak^auto_alpha
    between the quietest statistic of the last stance (floor, memory auto_memory_s) and the
    liveliest of the last swing (peak, memory auto_peak_memory_s), never below `threshold` nor
    above auto_max. The stance hold (common.ins.kernel) refuses stances shorter than
    min_stance_s: "trailing" starts stance once the raw run has lasted min_stance_s, so the first
    min_stance_s of every stance (a landing's transient) gets no update; "look_ahead" makes a run
    of at least round(min_stance_s × rate) raw-stance samples stance from its first sample to
    its last; "quiet_onset" (the default) holds as "trailing" does unless, within the
    min_stance_s after a sample, the statistic falls under stance_release_ratio × the threshold
    (no transient), and then the stance starts at once. The last two decide a sample once the
    min_stance_s of samples after it are classified, so the filter's output comes that much
    (less a sample) later; the live causal pose does not wait (common.ins.causal). The detector
    defaults and zupt_std_m_s were chosen by leave-one-day-out cross-validation over 25 VICON
    walks, guarded by three closed loops (common.ins.tuning, bench/bench_ins_accuracy.py); they
    serve files and the live service alike.
    Updates at stance: ZUPT (zupt_std_m_s), zero angular rate when `zaru` (off by default: a foot
    still turns a little in stance, which biases the gyro estimate), and with `mag` one heading
    update per stance from the field's mean, gated against field_ut (None: learnt at the
    alignment), inclination_deg and the filter's own heading (χ² mag_gate_chi2).
    """

    gravity_m_s2: float | None = None
    latitude_deg: float = 45.0
    height_m: float = 0.0
    acc_noise: float = 0.1
    gyro_noise: float = 0.002
    acc_bias_rw: float = 1e-4
    gyro_bias_rw: float = 1e-5
    init_pos_std_m: float = 1e-4
    init_vel_std_m_s: float = 1e-3
    init_tilt_std_rad: float = math.radians(1.0)
    init_yaw_std_rad: float = math.radians(10.0)
    init_acc_bias_std: float = 0.05
    init_gyro_bias_std: float = math.radians(0.5)
    zupt_std_m_s: float = 0.007
    zaru_std_rad_s: float = math.radians(1.0)
    zaru: bool = False
    detector: str = "shoe"
    window: int = 0
    window_s: float = 0.028
    threshold: float = 1e4
    detector_acc_std: float = 0.01
    detector_gyro_std: float = math.radians(0.1)
    auto_threshold: bool = True
    auto_factor: float = 0.15
    auto_memory_s: float = 0.15
    auto_max: float = 1e6
    auto_alpha: float = 0.5
    auto_peak_memory_s: float = 0.5
    align_max_s: float = 1.0
    max_dt_s: float = 0.05
    gap_factor: float = 1.6
    min_swing_s: float = 0.15
    min_stance_s: float = 0.03
    stance_hold: str = "quiet_onset"
    stance_release_ratio: float = 0.05
    mag: bool = False
    field_ut: float | None = None
    inclination_deg: float = 0.0
    declination_deg: float = 0.0
    mag_heading_std_rad: float = math.radians(3.0)
    mag_norm_tolerance: float = 0.05
    mag_inclination_tolerance_deg: float = 3.0
    mag_gate_chi2: float = 9.0
    mag_gate: bool = True
    mag_min_samples: int = 5

    def with_(self, **changes: object) -> NavParams:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def to_array(self) -> np.ndarray:
        """The kernel's parameter vector (layout in common.ins.kernel)."""
        if self.detector not in DETECTORS:
            raise ValueError(f"detector must be one of {sorted(DETECTORS)}, not {self.detector!r}")
        if self.stance_hold not in STANCE_HOLDS:
            raise ValueError(
                f"stance_hold must be one of {sorted(STANCE_HOLDS)}, not {self.stance_hold!r}"
            )
        if self.window < 0 or (self.window > 0 and self.window % 2 == 0):
            raise ValueError(f"window must be 0 (use window_s) or odd, not {self.window}")
        if self.window > MAX_WINDOW:
            raise ValueError(f"window must be at most {MAX_WINDOW} samples")
        for names, admits, what in PARAM_RULES:
            for name in names:
                value = getattr(self, name)
                if not (math.isfinite(value) and admits(value)):
                    raise ValueError(f"{name} must be {what}, not {value}")
        g = self.gravity_m_s2
        if g is not None and not (math.isfinite(g) and g > 0):
            raise ValueError(f"gravity_m_s2 must be None or a positive number, not {g}")
        f = self.field_ut
        if f is not None and not (math.isfinite(f) and f >= 0):
            raise ValueError(f"field_ut must be None (or 0: learnt at the alignment) or a positive "
                             f"number, not {f}")  # fmt: skip
        g = self.gravity_m_s2
        derived = {
            "gravity": normal_gravity_m_s2(self.latitude_deg, self.height_m) if g is None else g,
            "detector": DETECTORS[self.detector],
            "stance_hold": STANCE_HOLDS[self.stance_hold],
            "half_window": self.window // 2 if self.window else -1,
            "max_half_window": MAX_WINDOW // 2,
            "field_ut": self.field_ut or 0.0,
            "inclination_rad": math.radians(self.inclination_deg),
            "declination_rad": math.radians(self.declination_deg),
            "mag_inclination_tolerance_rad": math.radians(self.mag_inclination_tolerance_deg),
        }
        p = np.zeros(K.N_PARAMS)
        for name in K.PARAM._fields:
            p[getattr(K.PARAM, name)] = derived[name] if name in derived else getattr(self, name)
        return p


@dataclass
class NavTrack:
    """Navigation output, one row per accepted input sample (duplicates and bad rows dropped).

    t (s); position (m, ENU from the start), velocity (m/s); quaternion wxyz body→ENU; yaw (rad,
    ENU azimuth of body x); stance (bool); position/velocity/attitude standard deviations;
    heading_update (bool, a magnetometer heading update was applied at that sample); statistic
    (the stance detector's value).
    """

    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    quaternion: np.ndarray
    yaw: np.ndarray
    stance: np.ndarray
    position_std: np.ndarray
    velocity_std: np.ndarray
    attitude_std: np.ndarray
    heading_update: np.ndarray
    statistic: np.ndarray
    counters: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    @classmethod
    def from_rows(cls, rows: np.ndarray, counters: dict, info: dict) -> NavTrack:
        """The kernel's output rows (n, N_OUT) as a track, field by field (kernel.OUT)."""
        columns = {name: K.OUT.get(rows, name).copy() for name in K.OUT._fields}
        for flag in FLAG_OUTPUTS:
            columns[flag] = columns[flag] > 0.5
        return cls(**columns, counters=counters, info=info)

    @property
    def path_length_m(self) -> float:
        """Distance walked (m): horizontal path through the positions at each stance onset.

        Sampling the track once per step keeps the small corrections of the updates at stance
        from adding to the length.
        """
        if len(self.t) < 2:
            return 0.0
        onsets = np.flatnonzero(self.stance[1:] & ~self.stance[:-1]) + 1
        index = np.concatenate([[0], onsets, [len(self.t) - 1]])
        xy = self.position[index, :2]
        return float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))

    def summary(self) -> dict:
        """Distance walked, end point, steps and the input/update counters."""
        end = self.position[-1] if len(self.t) else np.zeros(3)
        return {
            "samples": int(len(self.t)),
            "duration_s": float(self.t[-1] - self.t[0]) if len(self.t) else 0.0,
            "distance_walked_m": self.path_length_m,
            "end_point_m": [float(v) for v in end],
            "end_distance_from_start_m": float(np.hypot(end[0], end[1])),
            "steps": int(self.counters.get("steps", 0)),
            **{k: v for k, v in self.counters.items() if k != "steps"},
            **self.info,
        }


_VECTOR_STATE = (
    ("position", K.FSTATE.pos, 3), ("velocity", K.FSTATE.vel, 3), ("quaternion", K.FSTATE.quat, 4),
    ("acc_bias", K.FSTATE.acc_bias, 3), ("gyro_bias", K.FSTATE.gyro_bias, 3),
)  # fmt: skip
_SCALAR_STATE = (
    ("t_device", K.FSTATE.prev_t), ("nominal_dt_s", K.FSTATE.nominal_dt),
    ("swing_s", K.FSTATE.swing_s),
    ("stance_threshold", K.FSTATE.threshold), ("statistic_floor", K.FSTATE.stat_floor),
    ("field_ut", K.FSTATE.field_ut), ("inclination", K.FSTATE.inclination),
    ("field_azimuth", K.FSTATE.field_azimuth), ("path_m", K.FSTATE.path_m),
)  # fmt: skip
_INTEGER_STATE = (("half_window", K.ISTATE.half_window), ("mounting", K.ISTATE.mounting))
"""Where each named part of a snapshot lives in the kernel's state arrays."""


def _stance_field_of(sf: np.ndarray, si: np.ndarray) -> dict:
    """The stance going on's field sum, its count and its first counter, for a snapshot (None
    where there is none: in a swing, or no field yet)."""
    stance = bool(si[K.ISTATE.prev_stance])
    count = int(sf[K.FSTATE.stance_mag_n]) if stance else 0
    counter0 = sf[K.FSTATE.stance_counter0]
    return {
        "stance_field": sf[K.FSTATE.stance_mag : K.FSTATE.stance_mag + 3].copy() if count else None,
        "stance_field_count": count or None,
        "stance_counter0": int(counter0) if stance and math.isfinite(counter0) else None,
    }


class Navigator:
    """Streaming navigation filter for one device.

    push() accepts one sample or a block and returns the rows completed (as a NavTrack, possibly
    empty); finish() completes the samples still waiting for their detector window.
    """

    def __init__(
        self,
        params: NavParams | None = None,
        state: tuple[np.ndarray, ...] | None = None,
    ) -> None:
        """A filter reset to start an alignment, or (``state``) the one whose kernel arrays
        (float and integer state, covariance, work matrices, ring) are given, as they are."""
        self.params = params or NavParams()
        self._prm = self.params.to_array()
        if state is None:
            state = (
                np.zeros(K.N_FSTATE),
                np.zeros(K.N_ISTATE, dtype=np.int64),
                np.zeros((15, 15)),
                np.zeros((K.N_WORK, 15, 15)),
                np.zeros((RING_LENGTH, K.N_RING)),
            )
            K.reset(self._prm, state[0], state[1], state[2])
        self._sf, self._si, self._P, self._M, self._ring = state
        self._out1 = np.zeros((1 + RING_LENGTH, K.N_OUT))
        self._nan3 = np.full((1, 3), np.nan)

    def reset(self) -> None:
        """Forget everything: the next sample starts a new alignment at a new origin."""
        K.reset(self._prm, self._sf, self._si, self._P)

    def push_rows(
        self, t: ArrayLike, acc: ArrayLike, gyr: ArrayLike, mag: ArrayLike | None = None
    ) -> np.ndarray:
        """Raw form of push: returns the completed output rows (n, N_OUT) as one array."""
        t = np.ascontiguousarray(np.atleast_1d(np.asarray(t, dtype=np.float64)))
        acc = np.ascontiguousarray(np.asarray(acc, dtype=np.float64).reshape(-1, 3))
        gyr = np.ascontiguousarray(np.asarray(gyr, dtype=np.float64).reshape(-1, 3))
        n = t.shape[0]
        if acc.shape[0] != n or gyr.shape[0] != n:
            raise ValueError("t, acc and gyr must have the same number of samples")
        if mag is None:
            mag = self._nan3 if n == 1 else np.full((n, 3), np.nan)
        else:
            mag = np.ascontiguousarray(np.asarray(mag, dtype=np.float64).reshape(-1, 3))
            if mag.shape[0] != n:
                raise ValueError("mag must have the same number of samples as t")
        return self.push_columns(t, acc, gyr, mag)

    def push_columns(
        self, t: np.ndarray, acc: np.ndarray, gyr: np.ndarray, mag: np.ndarray
    ) -> np.ndarray:
        """push_rows for columns that are already float64 and C-contiguous, t (n,), acc, gyr and
        mag (n, 3) (NaN rows for no magnetometer): the live path, without conversion."""
        n = t.shape[0]
        out = self._out1 if n == 1 else np.empty((n + RING_LENGTH, K.N_OUT))
        rows = K.process(
            self._prm, self._sf, self._si, self._P, self._M, self._ring,
            t, acc, gyr, mag, out,
        )  # fmt: skip
        return out[:rows].copy()

    def push(
        self, t: ArrayLike, acc: ArrayLike, gyr: ArrayLike, mag: ArrayLike | None = None
    ) -> NavTrack:
        """Feed one sample (t s, acc m/s², gyr rad/s, mag any unit or None) or a block."""
        return NavTrack.from_rows(self.push_rows(t, acc, gyr, mag), self.counters(), self.info())

    def finish_rows(self) -> np.ndarray:
        out = np.empty((RING_LENGTH, K.N_OUT))
        rows = K.flush(self._prm, self._sf, self._si, self._P, self._M, self._ring, out)
        return out[:rows].copy()

    def finish(self) -> NavTrack:
        """Complete the last samples (end of the recording)."""
        return NavTrack.from_rows(self.finish_rows(), self.counters(), self.info())

    def counters(self) -> dict:
        """Input and update counters (name → count)."""
        return {name: int(self._si[i]) for name, i in K.COUNTER_NAMES.items()}

    def info(self) -> dict:
        """Mounting detected at rest, heading source, the stance threshold in use, gravity."""
        mounting = {1: "z_up", -1: "z_down"}.get(int(self._si[K.ISTATE.mounting]), "unknown")
        return {
            "mounting": mounting,
            "heading_from_mag": bool(self._si[K.ISTATE.heading_from_mag]),
            "stance_threshold": float(self._sf[K.FSTATE.threshold]),
            "gravity_m_s2": float(self._prm[K.PARAM.gravity]),
            "mag_heading": bool(self.params.mag),
        }

    @property
    def state(self) -> dict:
        """Current nominal state: position, velocity, quaternion, biases."""
        sf = self._sf
        return {
            "position": K.FSTATE.get(sf, "pos").copy(),
            "velocity": K.FSTATE.get(sf, "vel").copy(),
            "quaternion": K.FSTATE.get(sf, "quat").copy(),
            "acc_bias": K.FSTATE.get(sf, "acc_bias").copy(),
            "gyro_bias": K.FSTATE.get(sf, "gyro_bias").copy(),
            "covariance": self._P.copy(),
        }

    def predict_row(self) -> np.ndarray:
        """The causal pose: the state at the newest pushed sample, carried by strapdown through
        the samples still waiting for their detector window (common.ins.causal); one output row
        (1, N_OUT), or none before the first sample."""
        if not hasattr(self, "_predicted"):
            self._predicted = np.zeros((1, K.N_OUT))
            self._predict_work = np.zeros(K.N_FSTATE + 32)
        rows = causal.predict(
            self._prm, self._sf, self._si, self._P, self._ring, self._predict_work,
            self._predicted,
        )  # fmt: skip
        return self._predicted[:rows].copy()

    def snapshot(self) -> dict | None:
        """The state at the last sample run, by name (the fields of messages.NavState but the
        device and instance); None before the filter is aligned."""
        if not self.aligned:
            return None
        sf, si = self._sf, self._si
        values = {name: sf[start : start + width].copy() for name, start, width in _VECTOR_STATE}
        values.update({name: float(sf[i]) for name, i in _SCALAR_STATE})
        values.update({name: int(si[i]) for name, i in _INTEGER_STATE})
        values["stance"] = bool(si[K.ISTATE.prev_stance])
        values["heading_from_mag"] = bool(si[K.ISTATE.heading_from_mag])
        values["covariance"] = self._P.copy()
        values.update(_stance_field_of(sf, si))
        values["counters"] = {name: int(si[K.COUNTER_NAMES[name]]) for name in CARRIED_COUNTERS}
        return values

    def restore(self, state: dict) -> None:
        """Carry on from a snapshot (of this filter or another one): aligned, at its position,
        velocity, attitude, biases and covariance, the next sample integrated from its time,
        its counters counted on from (``carried_counters``). The detector window starts empty."""
        self.reset()
        sf, si = self._sf, self._si
        for name, start, width in _VECTOR_STATE:
            sf[start : start + width] = np.asarray(state[name], dtype=np.float64)
        for name, i in _SCALAR_STATE:
            sf[i] = float(state[name])
        for name, i in _INTEGER_STATE:
            si[i] = int(state[name])
        si[K.ISTATE.prev_stance] = int(bool(state["stance"]))
        si[K.ISTATE.heading_from_mag] = int(bool(state["heading_from_mag"]))
        si[K.ISTATE.n_first_dt] = K.N_FIRST_DT
        si[K.ISTATE.phase] = 2
        count = state.get("stance_field_count")
        if state["stance"] and count and state.get("stance_field") is not None:
            sf[K.FSTATE.stance_mag : K.FSTATE.stance_mag + 3] = np.asarray(
                state["stance_field"], dtype=np.float64
            )
            sf[K.FSTATE.stance_mag_n] = float(count)
        if state["stance"] and state.get("stance_counter0") is not None:
            sf[K.FSTATE.stance_counter0] = float(state["stance_counter0"])
        for name, count in carried_counters(state.get("counters")).items():
            si[K.COUNTER_NAMES[name]] = count
        sf[K.FSTATE.detector_prev_t] = sf[K.FSTATE.prev_t]
        K.set_stance_hold(self._prm, si, sf[K.FSTATE.nominal_dt])
        self._P[:, :] = np.asarray(state["covariance"], dtype=np.float64)

    @property
    def aligned(self) -> bool:
        return int(self._si[K.ISTATE.phase]) == 2

    @property
    def last_time(self) -> float:
        return float(self._sf[K.FSTATE.last_t])


MAX_CARRIED_COUNT = 1 << 53
CARRIED_COUNTERS = tuple(name for name in K.COUNTERS if name != "processed")
"""The counters a snapshot carries: all but ``processed``, which is also the detector ring's
read position and starts again with the ring."""


def carried_counters(counters: object) -> dict[str, int]:
    """The filter counters a snapshot carries (its ``counters``: name -> count), those of
    CARRIED_COUNTERS; other names (a newer filter's) are left out. None carries none.
    ValueError for anything but a map of whole counts in [0, 2**53)."""
    if counters is None:
        return {}
    if not isinstance(counters, dict):
        raise ValueError(f"counters must be a map of name to count, not {type(counters).__name__}")
    carried = {}
    for name, count in counters.items():
        if type(count) is not int or not 0 <= count < MAX_CARRIED_COUNT:
            raise ValueError(f"counter {name!r} must be a whole count in [0, 2**53), not {count!r}")
        if name in CARRIED_COUNTERS:
            carried[name] = count
    return carried


def navigate(
    t: ArrayLike,
    acc: ArrayLike,
    gyr: ArrayLike,
    mag: ArrayLike | None = None,
    params: NavParams | None = None,
) -> NavTrack:
    """Batch navigation over whole arrays (same result as streaming the samples one by one)."""
    nav = Navigator(params)
    rows = nav.push_rows(t, acc, gyr, mag)
    tail = nav.finish_rows()
    return NavTrack.from_rows(np.vstack([rows, tail]), nav.counters(), nav.info())

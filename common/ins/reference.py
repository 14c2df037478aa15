"""The navigation filter written plainly with NumPy matrices, one sample at a time.

Same equations and defaults as the compiled kernel (common.ins.kernel) for clean input (strictly
increasing time, no magnetometer): SHOE detector on a centred window, gait-adaptive threshold,
the stance hold (trailing, look-ahead or quiet onset), alignment at rest, strapdown, F P Fᵀ + Q
with dense 15×15 matrices, ZUPT (and ZARU). It is the baseline the benchmark compares against and
a cross-check of the kernel in the tests.
"""

from __future__ import annotations

import math

import numpy as np

from common.ins.filter import NavParams
from common.ins.kernel import MAX_LOOK_AHEAD


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    pw, pv = p[0], p[1:]
    qw, qv = q[0], q[1:]
    return np.concatenate([[pw * qw - pv @ qv], pw * qv + qw * pv + np.cross(pv, qv)])


def _quat_exp(theta: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(theta)
    if angle < 1e-12:
        return np.concatenate([[1.0], 0.5 * theta])
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * theta / angle])


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _normalize(q: np.ndarray) -> np.ndarray:
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def _euler_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return _normalize(
        np.array(
            [
                cr * cp * cy + sr * sp * sy,
                sr * cp * cy - cr * sp * sy,
                cr * sp * cy + sr * cp * sy,
                cr * cp * sy - sr * sp * cy,
            ]
        )
    )


class ReferenceNavigator:
    """Per-sample NumPy navigator; step() returns (t, position, velocity, q, stance) or None.

    With `record`, every navigated sample also appends (F, P predicted, P updated, the correction
    injected) to `steps`, what a fixed-interval smoother (common.ins.smoother) needs.
    """

    def __init__(
        self, params: NavParams | None = None, rate_hz: float = 200.0, record: bool = False
    ) -> None:
        self.p = params or NavParams()
        prm = self.p.to_array()
        self.g = prm[0]
        h = self.p.window // 2 if self.p.window else int(round(0.5 * self.p.window_s * rate_hz))
        self.h = h
        self.run_needed, self.ahead = 0, 0
        if self.p.stance_hold != "trailing" and self.p.min_stance_s > 0:
            run = round(self.p.min_stance_s / (1.0 / rate_hz))
            self.run_needed = max(1, min(run, MAX_LOOK_AHEAD + 1))
            self.ahead = self.run_needed - 1
        self.buffer: list[np.ndarray] = []
        self.labels: dict[int, tuple[bool, bool, int, bool]] = {}  # quiet, raw, run, released
        self.classified = 0
        self.run_n = 0
        self.released = False
        self.detector_prev_t = -np.inf
        self.phase = 0
        self.align_acc = np.zeros(3)
        self.align_n = 0
        self.align_t0 = 0.0
        self.prev_t = -np.inf
        self.floor = 0.0
        self.peak = 0.0
        self.quiet_s = 0.0
        self.threshold = self.p.threshold
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.q = np.array([1.0, 0, 0, 0])
        self.ba = np.zeros(3)
        self.bg = np.zeros(3)
        self.P = np.zeros((15, 15))
        self.processed = 0
        self.steps: list | None = [] if record else None
        self._dx = np.zeros(15)

    def _statistic(self, window: np.ndarray) -> float:
        acc, gyr = window[:, 1:4], window[:, 4:7]
        mean = acc.mean(axis=0)
        direction = self.g * mean / np.linalg.norm(mean)
        ta = np.sum((acc - direction) ** 2, axis=1) / self.p.detector_acc_std**2
        tg = np.sum(gyr**2, axis=1) / self.p.detector_gyro_std**2
        return float(np.mean(ta + tg))

    def step(self, t: float, acc: np.ndarray, gyr: np.ndarray) -> np.ndarray | None:
        self.buffer.append(np.concatenate([[t], acc, gyr]))
        while self.classified + self.h <= self._pushed - 1:
            self._classify()
        if self.processed + self.ahead < self.classified:
            return self._advance()
        return None

    def finish(self) -> list:
        while self.classified < self._pushed:
            self._classify()
        out = []
        while self.processed < self._pushed:
            out.append(self._advance())
        return out

    @property
    def _pushed(self) -> int:
        return self._base + len(self.buffer)

    _base = 0

    def _classify(self) -> None:
        p = self.p
        j = self.classified
        first = max(j - self.h, 0)
        last = min(j + self.h, self._pushed - 1)
        window = np.array(self.buffer[first - self._base : last - self._base + 1])
        statistic = self._statistic(window)
        t = self.buffer[j - self._base][0]
        dt = min(t - self.detector_prev_t, p.max_dt_s) if j > 0 else 0.0
        self.detector_prev_t = t
        if p.auto_threshold:
            self.floor = (
                statistic if self.floor <= 0 else self.floor * math.exp(dt / p.auto_memory_s)
            )
            self.floor = min(self.floor, statistic)
            level = self.floor
            if p.auto_alpha > 0:
                self.peak = (
                    statistic
                    if self.peak <= 0
                    else self.peak * math.exp(-dt / p.auto_peak_memory_s)
                )
                self.peak = max(self.peak, statistic)
                peak = max(self.peak, self.floor)
                level = self.floor ** (1 - p.auto_alpha) * peak**p.auto_alpha
            self.threshold = min(max(p.auto_factor * level, p.threshold), p.auto_max)
        raw = statistic < self.threshold
        self.quiet_s = self.quiet_s + dt if raw else 0.0
        self.run_n = self.run_n + 1 if raw else 0
        quiet = statistic < p.stance_release_ratio * self.threshold
        release = self.quiet_s >= p.min_stance_s or (quiet and p.stance_hold == "quiet_onset")
        self.released = raw and (self.released or release)
        self.labels[j] = (quiet, raw, self.run_n, self.released)
        self.classified += 1

    def _stance(self, c: int) -> bool:
        _, raw, _, released = self.labels[c]
        hold = self.p.stance_hold
        if not raw:
            return False
        if hold != "look_ahead" and released:
            return True
        end = c
        while end < min(c + self.ahead, self.classified - 1) and self.labels[end + 1][1]:
            end += 1
            if hold == "quiet_onset" and self.labels[end][0]:
                return True
        return hold == "look_ahead" and self.labels[end][2] >= self.run_needed

    def _advance(self):
        c = self.processed
        sample = self.buffer[c - self._base]
        raw, stance = self.labels[c][1], self._stance(c)
        del self.labels[c]
        self.processed += 1
        drop = max(0, min(self.processed, self.classified - self.h) - self._base)
        if drop:
            del self.buffer[:drop]
            self._base += drop
        return self._navigate(sample, raw, stance)

    def _navigate(self, sample: np.ndarray, raw_stance: bool, stance: bool):
        p = self.p
        t, acc, gyr = sample[0], sample[1:4], sample[4:7]
        dt = min(t - self.prev_t, p.max_dt_s) if self.phase > 0 else 0.0
        self.prev_t = t
        if self.phase == 0:
            self.phase = 1
            self.align_t0 = t
        if self.phase == 1:
            stance = raw_stance
            if stance or self.align_n == 0:
                self.align_acc += acc
                self.align_n += 1
            f = self.align_acc / self.align_n
            roll = math.atan2(f[1], f[2])
            pitch = math.atan2(-f[0], math.hypot(f[1], f[2]))
            self.q = _euler_quat(roll, pitch, 0.0)
            if (not stance) or t - self.align_t0 >= p.align_max_s:
                self.P = np.diag(
                    [p.init_pos_std_m**2] * 3
                    + [p.init_vel_std_m_s**2] * 3
                    + [p.init_tilt_std_rad**2] * 2
                    + [1e-12]
                    + [p.init_acc_bias_std**2] * 3
                    + [p.init_gyro_bias_std**2] * 3
                )
                self.phase = 2
            return t, self.pos.copy(), self.vel.copy(), self.q.copy(), True
        f_b = acc - self.ba
        w_b = gyr - self.bg
        if dt > 0:
            half = _quat_exp(0.5 * w_b * dt)
            q_mid = _normalize(_quat_mul(self.q, half))
            R = _quat_matrix(q_mid)
            self.q = _normalize(_quat_mul(q_mid, half))
            f_n = R @ f_b
            a_n = f_n - np.array([0.0, 0.0, self.g])
            self.pos = self.pos + self.vel * dt + 0.5 * a_n * dt * dt
            self.vel = self.vel + a_n * dt
            F = np.eye(15)
            F[0:3, 3:6] = np.eye(3) * dt
            F[3:6, 6:9] = -_skew(f_n) * dt
            F[3:6, 9:12] = -R * dt
            F[6:9, 12:15] = -R * dt
            Q = np.diag(
                [0.0] * 3
                + [p.acc_noise**2 * dt] * 3
                + [p.gyro_noise**2 * dt] * 3
                + [p.acc_bias_rw**2 * dt] * 3
                + [p.gyro_bias_rw**2 * dt] * 3
            )
            self.P = F @ self.P @ F.T + Q
        predicted = self.P.copy()
        self._dx = np.zeros(15)
        if stance:
            H = np.zeros((3, 15))
            H[:, 3:6] = np.eye(3)
            self._update(H, -self.vel, p.zupt_std_m_s**2)
            if p.zaru:
                H = np.zeros((3, 15))
                H[:, 12:15] = np.eye(3)
                self._update(H, gyr - self.bg, p.zaru_std_rad_s**2)
        if self.steps is not None:
            self.steps.append((F if dt > 0 else np.eye(15), predicted, self.P.copy(), self._dx))
        return t, self.pos.copy(), self.vel.copy(), self.q.copy(), stance

    def _update(self, H: np.ndarray, residual: np.ndarray, variance: float) -> None:
        S = H @ self.P @ H.T + variance * np.eye(H.shape[0])
        K = self.P @ H.T @ np.linalg.inv(S)
        dx = K @ residual
        self.P = self.P - K @ H @ self.P
        self.P = 0.5 * (self.P + self.P.T)
        self.pos = self.pos + dx[0:3]
        self.vel = self.vel + dx[3:6]
        self.q = _normalize(_quat_mul(_quat_exp(dx[6:9]), self.q))
        self.ba = self.ba + dx[9:12]
        self._dx = self._dx + dx
        self.bg = self.bg + dx[12:15]


def run_reference(nav: ReferenceNavigator, t: np.ndarray, acc: np.ndarray, gyr: np.ndarray):
    """Rows (t, x, y, z, vx, vy, vz, qw, qx, qy, qz, stance) of nav over clean input."""
    rows = []
    for k in range(len(t)):
        r = nav.step(float(t[k]), acc[k], gyr[k])
        if r is not None:
            rows.append(r)
    rows.extend(nav.finish())
    return np.array([[r[0], *r[1], *r[2], *r[3], float(r[4])] for r in rows])


def navigate_reference(
    t: np.ndarray, acc: np.ndarray, gyr: np.ndarray, params: NavParams | None = None
) -> np.ndarray:
    """Rows (t, x, y, z, vx, vy, vz, qw, qx, qy, qz, stance) for clean input."""
    rate = 1.0 / float(np.median(np.diff(t[:9])))
    return run_reference(ReferenceNavigator(params, rate), t, acc, gyr)

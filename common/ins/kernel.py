"""The compiled navigation kernel: input checks, stance detection, strapdown, error-state filter.

One function, `process`, consumes a chunk of samples of any length (1 for streaming, all for batch)
and writes the navigation output of every sample it completes; `flush` completes the last ones.
State lives in flat arrays owned by the caller (common.ins.filter), so that a stream fed one
sample at a time and a batch fed all at once run exactly the same arithmetic.

Error state (15): δp (0:3), δv (3:6), δθ (6:9, attitude error in ENU: R_true = (I + [δθ]×) R),
δb_a (9:12), δb_g (12:15). Continuous model (Solà 2017, §5.3.3 with global angular error):
δṗ = δv, δv̇ = −[R f]× δθ − R δb_a + w_a, δθ̇ = −R δb_g + w_g, δḃ = w_b.
Two stages run on each sample in turn. The detector classifies a sample once the half window
after it has arrived, so that the stance detector (Skog et al. 2010) sees a window centred on it:
its statistic, the threshold, raw stance (statistic under the threshold) and the length of the
raw run so far. The filter runs on a sample once `look_ahead` more samples are classified. The
stance hold (stance_hold): trailing (0), stance once the raw run has lasted min_stance_s, so
every run loses its first min_stance_s (what keeps the updates off a landing's transient), no
look-ahead; look-ahead (1), stance when the raw run lasts at least `stance_run` samples
(min_stance_s at the measured interval) counting the look_ahead = stance_run − 1 samples after
it, so short runs are refused and the runs kept are kept whole; quiet onset (2), the trailing
hold, except that a run is stance from its first sample when within the look-ahead its
statistic falls under stance_release_ratio × the threshold (an onset with no transient).
Updates at stance: ZUPT (H selects δv),
zero angular rate (H selects δb_g, residual ω_measured − b_g), and at the end of each stance a
magnetometer heading update (H selects δθ_z, residual = expected field azimuth − azimuth of R m).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from common.ins.layout import layout
from common.ins.strapdown import (
    euler_zyx_to_quat,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    rotation_vector_to_quat,
    strapdown_step,
    yaw_of_quat,
)

Array = np.ndarray

# Every flat vector the kernel works on, declared once as (name, width); the kernel reads the
# offsets as constants (`prm[PARAM.gravity]`), NavParams.to_array fills PARAM by name, and readers
# of the output take its fields by name (`OUT.get(rows, "position")`).
PARAM = layout(
    "Param",
    (
        ("gravity", 1),  # m/s²
        ("acc_noise", 1),  # m/s²/√Hz, velocity random walk of the filter
        ("gyro_noise", 1),  # rad/s/√Hz, angle random walk
        ("acc_bias_rw", 1),  # m/s³/√Hz
        ("gyro_bias_rw", 1),  # rad/s²/√Hz
        ("init_pos_std_m", 1),
        ("init_vel_std_m_s", 1),
        ("init_tilt_std_rad", 1),
        ("init_yaw_std_rad", 1),  # when heading comes from the magnetometer
        ("init_acc_bias_std", 1),
        ("init_gyro_bias_std", 1),
        ("zupt_std_m_s", 1),
        ("zaru_std_rad_s", 1),
        ("zaru", 1),
        ("detector", 1),  # 0 SHOE, 1 angular-rate energy, 2 moving variance
        ("half_window", 1),  # samples each side of the centre; < 0: from window_s
        ("window_s", 1),  # detector window in seconds, used when half_window < 0
        ("max_half_window", 1),
        ("threshold", 1),
        ("detector_acc_std", 1),
        ("detector_gyro_std", 1),
        ("auto_threshold", 1),
        ("auto_max", 1),
        ("auto_memory_s", 1),
        ("auto_factor", 1),
        ("auto_alpha", 1),
        ("auto_peak_memory_s", 1),
        ("align_max_s", 1),
        ("max_dt_s", 1),
        ("gap_factor", 1),
        ("min_swing_s", 1),
        ("min_stance_s", 1),
        ("stance_hold", 1),  # 0 trailing, 1 look-ahead, 2 quiet onset
        ("stance_release_ratio", 1),  # a statistic under this × the threshold is quiet
        ("mag", 1),
        ("field_ut", 1),  # <= 0: learn from the alignment
        ("inclination_rad", 1),
        ("declination_rad", 1),
        ("mag_heading_std_rad", 1),  # heading measurement
        ("mag_norm_tolerance", 1),  # fraction of the expected magnitude
        ("mag_inclination_tolerance_rad", 1),
        ("mag_gate_chi2", 1),
        ("mag_gate", 1),
        ("mag_min_samples", 1),
    ),
)
FSTATE = layout(
    "FloatState",
    (
        ("pos", 3),
        ("vel", 3),
        ("quat", 4),
        ("acc_bias", 3),
        ("gyro_bias", 3),
        ("last_t", 1),
        ("nominal_dt", 1),
        ("align_acc", 3),
        ("align_mag", 3),
        ("align_n", 1),
        ("align_mag_n", 1),
        ("align_t0", 1),
        ("stance_mag", 3),
        ("stance_mag_n", 1),  # right after stance_mag: both are cleared as one slice
        ("stance_counter0", 1),  # counter of the current stance's first sample run here (inf: none)
        ("field_ut", 1),
        ("inclination", 1),
        ("field_azimuth", 1),
        ("threshold", 1),
        ("stat_floor", 1),
        ("stat_peak", 1),
        ("prev_t", 1),
        ("swing_s", 1),
        ("quiet_s", 1),
        ("detector_prev_t", 1),  # time of the last sample the detector classified
        ("path_m", 1),
        ("last_raw", 6),
        ("last_raw_t", 1),
        ("first_dt", 8),  # the first positive sample intervals
    ),
)
N_FIRST_DT = FSTATE.widths["first_dt"]
# Integer state; the counters among them are reported by name (COUNTER_NAMES).
ISTATE = layout(
    "IntState",
    (
        ("phase", 1),  # 0 nothing yet, 1 aligning, 2 navigating
        ("received", 1),
        ("duplicates", 1),
        ("repeated_time", 1),
        ("gaps", 1),
        ("lost_samples", 1),
        ("backwards_time", 1),
        ("long_gaps", 1),
        ("pushed", 1),
        ("processed", 1),
        ("prev_stance", 1),
        ("steps", 1),
        ("zupt_updates", 1),
        ("mag_used", 1),
        ("mag_rejected_magnitude", 1),
        ("mag_rejected_inclination", 1),
        ("mag_rejected_heading", 1),
        ("mag_invalid", 1),
        ("mag_late", 1),  # fields used though they came after their imu sample
        ("mag_dropped", 1),  # fields not used: too old for any sample, late for an ended stance
        ("mounting", 1),  # 1 z up, -1 z down, 0 unknown
        ("heading_from_mag", 1),
        ("non_finite", 1),
        ("half_window", 1),  # -1 until the sample interval is known
        ("n_first_dt", 1),
        ("classified", 1),  # samples whose detector statistic and raw stance are known
        ("stance_run", 1),  # raw-stance samples a run needs to be stance; -1 until known
        ("look_ahead", 1),  # samples a stance decision waits for beyond the window
        ("run_n", 1),  # raw-stance samples in the run ending at the last classified sample
        ("released", 1),  # the trailing hold has let the current run be stance
    ),
)
RING = layout(
    "Ring",
    (
        ("t", 1), ("counter", 1), ("acc", 3), ("gyr", 3), ("mag", 3), ("mag_ok", 1),
        ("statistic", 1), ("raw", 1), ("quiet", 1), ("run_n", 1), ("released", 1),  # detector
    ),
)  # fmt: skip
MAX_LOOK_AHEAD = 32
"""Most samples a stance decision waits for beyond the detector window (the ring holds the
window and them)."""
# One row per completed sample; the names are NavTrack's fields.
OUT = layout(
    "Output",
    (
        ("t", 1),
        ("position", 3),
        ("velocity", 3),
        ("quaternion", 4),
        ("yaw", 1),
        ("stance", 1),
        ("position_std", 3),
        ("velocity_std", 3),
        ("attitude_std", 3),
        ("heading_update", 1),
        ("statistic", 1),
    ),
)
N_PARAMS = PARAM.size
N_FSTATE = FSTATE.size
N_ISTATE = ISTATE.size
N_RING = RING.size
N_OUT = OUT.size

COUNTERS = (
    "received", "duplicates", "repeated_time", "gaps", "lost_samples", "backwards_time",
    "long_gaps", "non_finite", "processed", "steps", "zupt_updates", "mag_used",
    "mag_rejected_magnitude", "mag_rejected_inclination", "mag_rejected_heading", "mag_invalid",
    "mag_late", "mag_dropped",
)  # fmt: skip
COUNTER_NAMES = {name: getattr(ISTATE, name) for name in COUNTERS}

# Work matrices (the caller's M, shape (N_WORK, 15, 15)), so the per-sample path allocates nothing.
M_COV = 0  # F P intermediate
M_GAIN = 1  # Kalman gain in [:, 0:3]
M_SMALL = 2  # rotation [0:3, 0:3], skew [3:6, 0:3], S [6:9, 0:3], S⁻¹ [9:12, 0:3], P rows [12:15]
M_VECTORS = 3  # rows: vectors of the sample step
N_WORK = 4
V_FB, V_WB, V_POS, V_VEL, V_Q, V_AN, V_SCRATCH, V_FN, V_RES, V_DX, V_DQ, V_QOUT = range(12)


@njit(cache=True, error_model="numpy")
def reset(prm: Array, sf: Array, si: Array, P: Array) -> None:
    """Empty state: nothing received, no attitude yet."""
    sf[:] = 0.0
    si[:] = 0
    P[:, :] = 0.0
    sf[FSTATE.quat] = 1.0
    sf[FSTATE.last_t] = -np.inf
    sf[FSTATE.prev_t] = -np.inf
    sf[FSTATE.threshold] = prm[PARAM.threshold]
    sf[FSTATE.detector_prev_t] = -np.inf
    sf[FSTATE.stance_counter0] = np.inf
    si[ISTATE.half_window] = int(prm[PARAM.half_window])
    si[ISTATE.look_ahead] = -1
    if prm[PARAM.stance_hold] == 0.0 or prm[PARAM.min_stance_s] <= 0.0:
        set_stance_hold(prm, si, 0.0)


@njit(cache=True, error_model="numpy")
def set_stance_hold(prm: Array, si: Array, dt: float) -> None:
    """The look-ahead hold in samples at sample interval dt (s; <= 0: unknown, no hold):
    stance_run = round(min_stance_s / dt) within [1, MAX_LOOK_AHEAD + 1] raw-stance samples, and
    the look-ahead, stance_run − 1 samples. The trailing hold and min_stance_s = 0 need none."""
    if prm[PARAM.stance_hold] == 0.0 or prm[PARAM.min_stance_s] <= 0.0:
        si[ISTATE.stance_run] = 0
        si[ISTATE.look_ahead] = 0
        return
    n = 1
    if dt > 0.0:
        n = max(1, min(int(round(prm[PARAM.min_stance_s] / dt)), MAX_LOOK_AHEAD + 1))
    si[ISTATE.stance_run] = n
    si[ISTATE.look_ahead] = n - 1


@njit(cache=True, error_model="numpy")
def _window_statistic(prm, ring, first, last, W):
    """Detector statistic over ring samples first..last (absolute indices, inclusive)."""
    n = last - first + 1
    kind = int(prm[PARAM.detector])
    inv_a = 1.0 / (prm[PARAM.detector_acc_std] * prm[PARAM.detector_acc_std])
    inv_g = 1.0 / (prm[PARAM.detector_gyro_std] * prm[PARAM.detector_gyro_std])
    mx = 0.0
    my = 0.0
    mz = 0.0
    for k in range(first, last + 1):
        r = k % W
        mx += ring[r, RING.acc]
        my += ring[r, RING.acc + 1]
        mz += ring[r, RING.acc + 2]
    mx /= n
    my /= n
    mz /= n
    if kind == 0:
        norm = math.sqrt(mx * mx + my * my + mz * mz)
        if norm > 0.0:
            s = prm[PARAM.gravity] / norm
            mx *= s
            my *= s
            mz *= s
    total = 0.0
    for k in range(first, last + 1):
        r = k % W
        if kind != 1:
            dx = ring[r, RING.acc] - mx
            dy = ring[r, RING.acc + 1] - my
            dz = ring[r, RING.acc + 2] - mz
            total += inv_a * (dx * dx + dy * dy + dz * dz)
        if kind != 2:
            gx = ring[r, RING.gyr]
            gy = ring[r, RING.gyr + 1]
            gz = ring[r, RING.gyr + 2]
            total += inv_g * (gx * gx + gy * gy + gz * gz)
    return total / n


@njit(cache=True, error_model="numpy")
def _auto_threshold(prm, sf, statistic, dt):
    """Stance threshold from the gait cycle, between the quietest and the liveliest statistic.

    The floor follows the statistic down at once and rises by a factor e every auto_memory_s
    seconds (the level of the last stance); the peak follows it up at once and decays by e every
    auto_peak_memory_s (the level of the last swing). The threshold is
    auto_factor × floor^(1−α) × peak^α with α = auto_alpha: a geometric blend, so that it scales
    with the gait (running lifts both the stance and the swing levels by orders of magnitude),
    kept within [threshold, auto_max].
    """
    floor = sf[FSTATE.stat_floor]
    if floor <= 0.0:
        floor = statistic
    else:
        floor *= math.exp(dt / prm[PARAM.auto_memory_s])
        if statistic < floor:
            floor = statistic
    sf[FSTATE.stat_floor] = floor
    threshold = prm[PARAM.auto_factor] * floor
    alpha = prm[PARAM.auto_alpha]
    if alpha > 0.0:
        peak = sf[FSTATE.stat_peak]
        if peak <= 0.0:
            peak = statistic
        else:
            peak *= math.exp(-dt / prm[PARAM.auto_peak_memory_s])
            if statistic > peak:
                peak = statistic
        sf[FSTATE.stat_peak] = peak
        if peak < floor:
            peak = floor
        threshold = prm[PARAM.auto_factor] * math.exp(
            (1.0 - alpha) * math.log(floor) + alpha * math.log(peak)
        )
    if threshold < prm[PARAM.threshold]:
        threshold = prm[PARAM.threshold]
    if threshold > prm[PARAM.auto_max]:
        threshold = prm[PARAM.auto_max]
    return threshold


@njit(cache=True, error_model="numpy")
def _propagate_covariance(P, work, R, f_n, dt, prm):
    """P ← F P Fᵀ + Q with F = I + A dt, using the block structure of A."""
    M = work[M_COV]
    c = work[M_SMALL][3:6, 0:3]
    # Cv = -[f_n]x dt
    c[0, 0] = 0.0
    c[0, 1] = f_n[2] * dt
    c[0, 2] = -f_n[1] * dt
    c[1, 0] = -f_n[2] * dt
    c[1, 1] = 0.0
    c[1, 2] = f_n[0] * dt
    c[2, 0] = f_n[1] * dt
    c[2, 1] = -f_n[0] * dt
    c[2, 2] = 0.0
    for j in range(15):
        for i in range(3):
            M[i, j] = P[i, j] + dt * P[3 + i, j]
            sv = P[3 + i, j]
            st = P[6 + i, j]
            for k in range(3):
                sv += c[i, k] * P[6 + k, j] - R[i, k] * dt * P[9 + k, j]
                st -= R[i, k] * dt * P[12 + k, j]
            M[3 + i, j] = sv
            M[6 + i, j] = st
        for i in range(9, 15):
            M[i, j] = P[i, j]
    for i in range(15):
        for j in range(3):
            P[i, j] = M[i, j] + dt * M[i, 3 + j]
            sv = M[i, 3 + j]
            st = M[i, 6 + j]
            for k in range(3):
                sv += M[i, 6 + k] * c[j, k] - M[i, 9 + k] * R[j, k] * dt
                st -= M[i, 12 + k] * R[j, k] * dt
            P[i, 3 + j] = sv
            P[i, 6 + j] = st
        for j in range(9, 15):
            P[i, j] = M[i, j]
    qa = prm[PARAM.acc_noise] ** 2 * dt
    qg = prm[PARAM.gyro_noise] ** 2 * dt
    qba = prm[PARAM.acc_bias_rw] ** 2 * dt
    qbg = prm[PARAM.gyro_bias_rw] ** 2 * dt
    for i in range(3):
        P[3 + i, 3 + i] += qa
        P[6 + i, 6 + i] += qg
        P[9 + i, 9 + i] += qba
        P[12 + i, 12 + i] += qbg


@njit(cache=True, error_model="numpy")
def _inject(sf, dx, work):
    """Add the estimated error to the nominal state; attitude error is global (left)."""
    for i in range(3):
        sf[FSTATE.pos + i] += dx[i]
        sf[FSTATE.vel + i] += dx[3 + i]
        sf[FSTATE.acc_bias + i] += dx[9 + i]
        sf[FSTATE.gyro_bias + i] += dx[12 + i]
    vectors = work[M_VECTORS]
    dq = vectors[V_DQ]
    q = sf[FSTATE.quat : FSTATE.quat + 4]
    out = vectors[V_QOUT]
    rotation_vector_to_quat(dx[6], dx[7], dx[8], dq)
    quat_multiply(dq, q, out)
    quat_normalize(out)
    for i in range(4):
        sf[FSTATE.quat + i] = out[i]


@njit(cache=True, error_model="numpy")
def _update3(sf, P, base, residual, variance, work):
    """Kalman update with a measurement of error states base..base+2 (H a selection)."""
    small = work[M_SMALL]
    s = small[6:9, 0:3]
    for i in range(3):
        for j in range(3):
            s[i, j] = P[base + i, base + j]
        s[i, i] += variance
    a, b, c = s[0, 0], s[0, 1], s[0, 2]
    d, e, f = s[1, 0], s[1, 1], s[1, 2]
    g, h, k = s[2, 0], s[2, 1], s[2, 2]
    det = a * (e * k - f * h) - b * (d * k - f * g) + c * (d * h - e * g)
    inv = small[9:12, 0:3]
    inv[0, 0] = (e * k - f * h) / det
    inv[0, 1] = (c * h - b * k) / det
    inv[0, 2] = (b * f - c * e) / det
    inv[1, 0] = (f * g - d * k) / det
    inv[1, 1] = (a * k - c * g) / det
    inv[1, 2] = (c * d - a * f) / det
    inv[2, 0] = (d * h - e * g) / det
    inv[2, 1] = (b * g - a * h) / det
    inv[2, 2] = (a * e - b * d) / det
    K = work[M_GAIN]
    for i in range(15):
        for j in range(3):
            K[i, j] = (
                P[i, base] * inv[0, j] + P[i, base + 1] * inv[1, j] + P[i, base + 2] * inv[2, j]
            )
    dx = work[M_VECTORS][V_DX]
    for i in range(15):
        dx[i] = K[i, 0] * residual[0] + K[i, 1] * residual[1] + K[i, 2] * residual[2]
    rows = small[12:15, :]
    for i in range(3):
        for j in range(15):
            rows[i, j] = P[base + i, j]
    for i in range(15):
        for j in range(i, 15):
            v = P[i, j] - (K[i, 0] * rows[0, j] + K[i, 1] * rows[1, j] + K[i, 2] * rows[2, j])
            P[i, j] = v
            P[j, i] = v
    _inject(sf, dx, work)


@njit(cache=True, error_model="numpy")
def _update1(sf, P, index, residual, variance, work):
    """Scalar Kalman update on error state `index`."""
    s = P[index, index] + variance
    K = np.empty(15)
    for i in range(15):
        K[i] = P[i, index] / s
    row = P[index, :].copy()
    for i in range(15):
        for j in range(i, 15):
            v = P[i, j] - K[i] * row[j]
            P[i, j] = v
            P[j, i] = v
    dx = K * residual
    _inject(sf, dx, work)


@njit(cache=True, error_model="numpy")
def _wrap(angle):
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True, error_model="numpy")
def _mag_heading_update(prm, sf, si, P, work):
    """Heading update from the mean body-frame field over the stance just ended.

    Gates: |m| against the expected magnitude, inclination of R m against the expected one, and
    the innovation against the filter's heading (χ² test with its variance). While the heading
    has not come from the magnetometer yet (no trusted field at the alignment, or none at all),
    the first stance whose field passes the first two gates sets it instead: the attitude turns
    about the vertical onto the field's azimuth (or, with no expected field given, that stance's
    field becomes the reference). Returns 1 when the field was used.
    """
    n = sf[FSTATE.stance_mag_n]
    if n < prm[PARAM.mag_min_samples]:
        return 0
    m = sf[FSTATE.stance_mag : FSTATE.stance_mag + 3] / n
    R = np.empty((3, 3))
    quat_to_matrix(sf[FSTATE.quat : FSTATE.quat + 4], R)
    h = R @ m
    norm = math.sqrt(h[0] * h[0] + h[1] * h[1] + h[2] * h[2])
    horizontal = math.sqrt(h[0] * h[0] + h[1] * h[1])
    dip = math.atan2(-h[2], horizontal)
    azimuth = math.atan2(h[1], h[0])
    gate_on = prm[PARAM.mag_gate] > 0.0
    initialising = si[ISTATE.heading_from_mag] == 0
    if initialising:
        if prm[PARAM.field_ut] <= 0.0:
            sf[FSTATE.field_ut] = norm
            sf[FSTATE.inclination] = dip
            sf[FSTATE.field_azimuth] = azimuth
            si[ISTATE.heading_from_mag] = 1
            si[ISTATE.mag_used] += 1
            return 1
        sf[FSTATE.field_ut] = prm[PARAM.field_ut]
        sf[FSTATE.inclination] = prm[PARAM.inclination_rad]
        sf[FSTATE.field_azimuth] = 0.5 * math.pi - prm[PARAM.declination_rad]
    if (
        gate_on
        and abs(norm - sf[FSTATE.field_ut]) > prm[PARAM.mag_norm_tolerance] * sf[FSTATE.field_ut]
    ):
        si[ISTATE.mag_rejected_magnitude] += 1
        return 0
    if gate_on and abs(dip - sf[FSTATE.inclination]) > prm[PARAM.mag_inclination_tolerance_rad]:
        si[ISTATE.mag_rejected_inclination] += 1
        return 0
    residual = _wrap(sf[FSTATE.field_azimuth] - azimuth)
    variance = prm[PARAM.mag_heading_std_rad] ** 2
    if initialising:
        turn = np.empty(4)
        q = sf[FSTATE.quat : FSTATE.quat + 4].copy()
        out = np.empty(4)
        rotation_vector_to_quat(0.0, 0.0, residual, turn)
        quat_multiply(turn, q, out)
        quat_normalize(out)
        sf[FSTATE.quat : FSTATE.quat + 4] = out
        P[8, :] = 0.0
        P[:, 8] = 0.0
        P[8, 8] = prm[PARAM.init_yaw_std_rad] ** 2
        si[ISTATE.heading_from_mag] = 1
        si[ISTATE.mag_used] += 1
        return 1
    if gate_on and residual * residual > prm[PARAM.mag_gate_chi2] * (P[8, 8] + variance):
        si[ISTATE.mag_rejected_heading] += 1
        return 0
    _update1(sf, P, 8, residual, variance, work)
    si[ISTATE.mag_used] += 1
    return 1


@njit(cache=True, error_model="numpy")
def _finish_alignment(prm, sf, si, P):
    """Attitude from the mean specific force (roll, pitch) and the mean field (yaw); P₀."""
    n = sf[FSTATE.align_n]
    fx = sf[FSTATE.align_acc] / n
    fy = sf[FSTATE.align_acc + 1] / n
    fz = sf[FSTATE.align_acc + 2] / n
    roll = math.atan2(fy, fz)
    pitch = math.atan2(-fx, math.sqrt(fy * fy + fz * fz))
    si[ISTATE.mounting] = 1 if fz >= 0.0 else -1
    q = np.empty(4)
    euler_zyx_to_quat(roll, pitch, 0.0, q)
    yaw = 0.0
    si[ISTATE.heading_from_mag] = 0
    if prm[PARAM.mag] > 0.0 and sf[FSTATE.align_mag_n] >= 1.0:
        m = sf[FSTATE.align_mag : FSTATE.align_mag + 3] / sf[FSTATE.align_mag_n]
        R = np.empty((3, 3))
        quat_to_matrix(q, R)
        h = R @ m
        norm = math.sqrt(h[0] * h[0] + h[1] * h[1] + h[2] * h[2])
        dip = math.atan2(-h[2], math.sqrt(h[0] * h[0] + h[1] * h[1]))
        if prm[PARAM.field_ut] > 0.0:
            trusted = (
                abs(norm - prm[PARAM.field_ut])
                <= prm[PARAM.mag_norm_tolerance] * prm[PARAM.field_ut]
                and abs(dip - prm[PARAM.inclination_rad])
                <= prm[PARAM.mag_inclination_tolerance_rad]
            ) or prm[PARAM.mag_gate] <= 0.0
            sf[FSTATE.field_ut] = prm[PARAM.field_ut]
            sf[FSTATE.inclination] = prm[PARAM.inclination_rad]
            sf[FSTATE.field_azimuth] = 0.5 * math.pi - prm[PARAM.declination_rad]
            if trusted:
                yaw = sf[FSTATE.field_azimuth] - math.atan2(h[1], h[0])
                si[ISTATE.heading_from_mag] = 1
        else:
            sf[FSTATE.field_ut] = norm
            sf[FSTATE.inclination] = dip
            sf[FSTATE.field_azimuth] = math.atan2(h[1], h[0])
            si[ISTATE.heading_from_mag] = 1
    euler_zyx_to_quat(roll, pitch, yaw, q)
    sf[FSTATE.quat : FSTATE.quat + 4] = q
    P[:, :] = 0.0
    for i in range(3):
        P[i, i] = prm[PARAM.init_pos_std_m] ** 2
        P[3 + i, 3 + i] = prm[PARAM.init_vel_std_m_s] ** 2
        P[9 + i, 9 + i] = prm[PARAM.init_acc_bias_std] ** 2
        P[12 + i, 12 + i] = prm[PARAM.init_gyro_bias_std] ** 2
    P[6, 6] = prm[PARAM.init_tilt_std_rad] ** 2
    P[7, 7] = prm[PARAM.init_tilt_std_rad] ** 2
    P[8, 8] = prm[PARAM.init_yaw_std_rad] ** 2 if si[ISTATE.heading_from_mag] == 1 else 1e-12
    si[ISTATE.phase] = 2


@njit(cache=True, error_model="numpy")
def _write_output(sf, si, P, out, row, t, stance, heading_update, statistic):
    out[row, OUT.t] = t
    for i in range(3):
        out[row, OUT.position + i] = sf[FSTATE.pos + i]
        out[row, OUT.velocity + i] = sf[FSTATE.vel + i]
        out[row, OUT.position_std + i] = math.sqrt(max(P[i, i], 0.0))
        out[row, OUT.velocity_std + i] = math.sqrt(max(P[3 + i, 3 + i], 0.0))
        out[row, OUT.attitude_std + i] = math.sqrt(max(P[6 + i, 6 + i], 0.0))
    for i in range(4):
        out[row, OUT.quaternion + i] = sf[FSTATE.quat + i]
    out[row, OUT.yaw] = yaw_of_quat(sf[FSTATE.quat : FSTATE.quat + 4])
    out[row, OUT.stance] = 1.0 if stance else 0.0
    out[row, OUT.heading_update] = heading_update
    out[row, OUT.statistic] = statistic


@njit(cache=True, error_model="numpy")
def _navigate_sample(prm, sf, si, P, M, sample, statistic, raw_stance, stance, out, row):
    """Run the filter on one (delayed) sample whose raw stance and stance are decided."""
    t = sample[RING.t]
    dt = t - sf[FSTATE.prev_t] if si[ISTATE.phase] > 0 else 0.0
    if dt > prm[PARAM.max_dt_s]:
        dt = prm[PARAM.max_dt_s]
    sf[FSTATE.prev_t] = t
    mag_ok = sample[RING.mag_ok] > 0.0
    heading_update = 0.0
    prev_stance = si[ISTATE.prev_stance] == 1

    if si[ISTATE.phase] == 0:
        si[ISTATE.phase] = 1
        sf[FSTATE.align_t0] = t
    if si[ISTATE.phase] == 1:
        if raw_stance or sf[FSTATE.align_n] == 0.0:
            for i in range(3):
                sf[FSTATE.align_acc + i] += sample[RING.acc + i]
            sf[FSTATE.align_n] += 1.0
            if mag_ok:
                for i in range(3):
                    sf[FSTATE.align_mag + i] += sample[RING.mag + i]
                sf[FSTATE.align_mag_n] += 1.0
        done = (not raw_stance) or (t - sf[FSTATE.align_t0] >= prm[PARAM.align_max_s])
        if done:
            _finish_alignment(prm, sf, si, P)
        else:
            n = sf[FSTATE.align_n]
            fx = sf[FSTATE.align_acc] / n
            fy = sf[FSTATE.align_acc + 1] / n
            fz = sf[FSTATE.align_acc + 2] / n
            si[ISTATE.mounting] = 1 if fz >= 0.0 else -1
            q = np.empty(4)
            euler_zyx_to_quat(
                math.atan2(fy, fz), math.atan2(-fx, math.sqrt(fy * fy + fz * fz)), 0.0, q
            )
            sf[FSTATE.quat : FSTATE.quat + 4] = q
        si[ISTATE.prev_stance] = 1
        _write_output(sf, si, P, out, row, t, True, 0.0, statistic)
        return

    if prev_stance and not stance:
        if prm[PARAM.mag] > 0.0:
            heading_update = float(_mag_heading_update(prm, sf, si, P, M))
        sf[FSTATE.stance_mag : FSTATE.stance_mag + 4] = 0.0

    vectors = M[M_VECTORS]
    f_b = vectors[V_FB]
    w_b = vectors[V_WB]
    for i in range(3):
        f_b[i] = sample[RING.acc + i] - sf[FSTATE.acc_bias + i]
        w_b[i] = sample[RING.gyr + i] - sf[FSTATE.gyro_bias + i]
    pos = sf[FSTATE.pos : FSTATE.pos + 3]
    vel = sf[FSTATE.vel : FSTATE.vel + 3]
    q = sf[FSTATE.quat : FSTATE.quat + 4]
    R = M[M_SMALL][0:3, 0:3]
    a_n = vectors[V_AN]
    scratch = vectors[V_SCRATCH]
    x0, y0 = pos[0], pos[1]
    if dt > 0.0:
        strapdown_step(pos, vel, q, f_b, w_b, dt, prm[PARAM.gravity], R, a_n, scratch)
        f_n = vectors[V_FN]
        for i in range(3):
            f_n[i] = a_n[i]
        f_n[2] += prm[PARAM.gravity]
        _propagate_covariance(P, M, R, f_n, dt, prm)

    if stance:
        residual = vectors[V_RES]
        for i in range(3):
            residual[i] = -sf[FSTATE.vel + i]
        _update3(sf, P, 3, residual, prm[PARAM.zupt_std_m_s] ** 2, M)
        si[ISTATE.zupt_updates] += 1
        if prm[PARAM.zaru] > 0.0:
            for i in range(3):
                residual[i] = sample[RING.gyr + i] - sf[FSTATE.gyro_bias + i]
            _update3(sf, P, 12, residual, prm[PARAM.zaru_std_rad_s] ** 2, M)
        if mag_ok:
            for i in range(3):
                sf[FSTATE.stance_mag + i] += sample[RING.mag + i]
            sf[FSTATE.stance_mag_n] += 1.0
        if not prev_stance or sf[FSTATE.stance_counter0] == math.inf:
            sf[FSTATE.stance_counter0] = sample[RING.counter]
        if not prev_stance:
            if sf[FSTATE.swing_s] >= prm[PARAM.min_swing_s]:
                si[ISTATE.steps] += 1
            sf[FSTATE.swing_s] = 0.0
    else:
        sf[FSTATE.swing_s] += dt
    dx = sf[FSTATE.pos] - x0
    dy = sf[FSTATE.pos + 1] - y0
    sf[FSTATE.path_m] += math.sqrt(dx * dx + dy * dy)
    si[ISTATE.prev_stance] = 1 if stance else 0
    _write_output(sf, si, P, out, row, t, stance, heading_update, statistic)


@njit(cache=True, error_model="numpy")
def _classify(prm, sf, si, ring, W, last_available):
    """Detector stage on the next unclassified sample: statistic over its window (samples up to
    last_available), threshold, raw stance and its run, kept in its ring row."""
    h = si[ISTATE.half_window]
    j = si[ISTATE.classified]
    first = max(j - h, si[ISTATE.pushed] - W, 0)
    last = min(j + h, last_available)
    statistic = _window_statistic(prm, ring, first, last, W)
    r = j % W
    t = ring[r, RING.t]
    previous = sf[FSTATE.detector_prev_t]
    dt = t - previous if math.isfinite(previous) else 0.0
    if dt > prm[PARAM.max_dt_s]:
        dt = prm[PARAM.max_dt_s]
    sf[FSTATE.detector_prev_t] = t
    if prm[PARAM.auto_threshold] > 0.0:
        sf[FSTATE.threshold] = _auto_threshold(prm, sf, statistic, dt)
    raw = statistic < sf[FSTATE.threshold]
    sf[FSTATE.quiet_s] = sf[FSTATE.quiet_s] + dt if raw else 0.0
    si[ISTATE.run_n] = si[ISTATE.run_n] + 1 if raw else 0
    quiet = statistic < prm[PARAM.stance_release_ratio] * sf[FSTATE.threshold]
    release = sf[FSTATE.quiet_s] >= prm[PARAM.min_stance_s] or (
        quiet and prm[PARAM.stance_hold] == 2.0
    )
    si[ISTATE.released] = 1 if raw and (si[ISTATE.released] == 1 or release) else 0
    ring[r, RING.statistic] = statistic
    ring[r, RING.raw] = 1.0 if raw else 0.0
    ring[r, RING.quiet] = 1.0 if quiet else 0.0
    ring[r, RING.run_n] = si[ISTATE.run_n]
    ring[r, RING.released] = si[ISTATE.released]
    si[ISTATE.classified] += 1


@njit(cache=True, error_model="numpy")
def _decide_stance(prm, si, ring, W, c):
    """Stance of classified sample c under the hold, from the raw stance of the samples after it
    that are classified (up to look_ahead of them)."""
    r = c % W
    if ring[r, RING.raw] <= 0.0:
        return False
    hold = prm[PARAM.stance_hold]
    if hold != 1.0 and ring[r, RING.released] > 0.0:
        return True
    end = c
    stop = min(c + si[ISTATE.look_ahead], si[ISTATE.classified] - 1)
    while end < stop and ring[(end + 1) % W, RING.raw] > 0.0:
        end += 1
        if hold == 2.0 and ring[end % W, RING.quiet] > 0.0:
            return True
    return hold == 1.0 and ring[end % W, RING.run_n] >= si[ISTATE.stance_run]


@njit(cache=True, error_model="numpy")
def _advance(prm, sf, si, P, M, ring, W, out, row):
    """Filter stage on the next classified sample."""
    c = si[ISTATE.processed]
    sample = ring[c % W]
    stance = _decide_stance(prm, si, ring, W, c)
    raw = sample[RING.raw] > 0.0
    _navigate_sample(prm, sf, si, P, M, sample, sample[RING.statistic], raw, stance, out, row)
    si[ISTATE.processed] += 1


@njit(cache=True, error_model="numpy")
def _drain(prm, sf, si, P, M, ring, W, out, rows, final):
    """Classify the samples whose window is complete and run the filter on those whose look-ahead
    is (every one when final); returns the rows written so far."""
    h = si[ISTATE.half_window]
    ahead = si[ISTATE.look_ahead]
    if h < 0 or ahead < 0:
        return rows
    last_available = si[ISTATE.pushed] - 1
    while si[ISTATE.classified] < si[ISTATE.pushed] and (
        final or si[ISTATE.classified] + h <= last_available
    ):
        _classify(prm, sf, si, ring, W, last_available)
    while si[ISTATE.processed] < si[ISTATE.classified] and (
        final or si[ISTATE.processed] + ahead < si[ISTATE.classified]
    ):
        _advance(prm, sf, si, P, M, ring, W, out, rows)
        rows += 1
    return rows


@njit(cache=True, error_model="numpy")
def push_sample(
    prm: Array, sf: Array, si: Array, P: Array, M: Array, ring: Array,
    t: Array, acc: Array, gyr: Array, k: int, mag: Array, m: int, out: Array, rows: int,
    counter: float = -1.0,
) -> int:  # fmt: skip
    """Consume sample k of t (n,), acc (n,3) m/s², gyr (n,3) rad/s with magnetometer row m of
    mag (NaN: none), writing the rows it completes into ``out`` from row ``rows`` on; returns
    the rows written so far (``process`` for one sample). ``counter`` is its packet counter,
    for a field that comes later (``place_late_field``; -1: unknown)."""
    W = ring.shape[0]
    si[ISTATE.received] += 1
    tk = t[k]
    finite = math.isfinite(tk)
    for i in range(3):
        finite = finite and math.isfinite(acc[k, i]) and math.isfinite(gyr[k, i])
    if not finite:
        si[ISTATE.non_finite] += 1
        return rows
    last_t = sf[FSTATE.last_t]
    if si[ISTATE.pushed] > 0:
        if tk < last_t:
            si[ISTATE.backwards_time] += 1
            return rows
        if tk == last_t:
            same = True
            for i in range(3):
                same = same and acc[k, i] == sf[FSTATE.last_raw + i]
                same = same and gyr[k, i] == sf[FSTATE.last_raw + 3 + i]
            if same:
                si[ISTATE.duplicates] += 1
                return rows
            si[ISTATE.repeated_time] += 1
        else:
            dt = tk - last_t
            nominal = sf[FSTATE.nominal_dt]
            if nominal <= 0.0:
                sf[FSTATE.nominal_dt] = dt
            elif dt > prm[PARAM.gap_factor] * nominal:
                si[ISTATE.gaps] += 1
                si[ISTATE.lost_samples] += int(round(dt / nominal)) - 1
                if dt > prm[PARAM.max_dt_s]:
                    si[ISTATE.long_gaps] += 1
            else:
                sf[FSTATE.nominal_dt] = 0.99 * nominal + 0.01 * dt
            if si[ISTATE.n_first_dt] < N_FIRST_DT:
                sf[FSTATE.first_dt + si[ISTATE.n_first_dt]] = dt
                si[ISTATE.n_first_dt] += 1
                if si[ISTATE.n_first_dt] == N_FIRST_DT:
                    median = np.median(sf[FSTATE.first_dt : FSTATE.first_dt + N_FIRST_DT])
                    sf[FSTATE.nominal_dt] = median
                    if si[ISTATE.look_ahead] < 0:
                        set_stance_hold(prm, si, median)
                    if si[ISTATE.half_window] < 0:
                        h = int(round(0.5 * prm[PARAM.window_s] / median))
                        si[ISTATE.half_window] = max(0, min(h, int(prm[PARAM.max_half_window])))
    sf[FSTATE.last_t] = tk
    for i in range(3):
        sf[FSTATE.last_raw + i] = acc[k, i]
        sf[FSTATE.last_raw + 3 + i] = gyr[k, i]
    sf[FSTATE.last_raw_t] = tk
    r = si[ISTATE.pushed] % W
    ring[r, RING.t] = tk
    ring[r, RING.counter] = counter
    ok = True
    for i in range(3):
        ring[r, RING.acc + i] = acc[k, i]
        ring[r, RING.gyr + i] = gyr[k, i]
        ring[r, RING.mag + i] = mag[m, i]
        ok = ok and math.isfinite(mag[m, i])
    ring[r, RING.mag_ok] = 1.0 if ok else 0.0
    if not ok:
        si[ISTATE.mag_invalid] += 1
    si[ISTATE.pushed] += 1
    waiting = si[ISTATE.pushed] - si[ISTATE.processed] > int(prm[PARAM.max_half_window])
    if waiting and si[ISTATE.half_window] < 0:
        si[ISTATE.half_window] = int(prm[PARAM.max_half_window]) // 2
    if waiting and si[ISTATE.look_ahead] < 0:
        set_stance_hold(prm, si, sf[FSTATE.nominal_dt])
    return _drain(prm, sf, si, P, M, ring, W, out, rows, False)


@njit(cache=True, error_model="numpy")
def place_late_field(
    sf: Array, si: Array, ring: Array, counter: int, field: Array, pair_counts: int
) -> int:
    """A field of packet ``counter`` (field (3,)) that came when imu samples at or after its
    counter were pushed already: it goes to the first of them (within ``pair_counts``) while
    that one waits in the ring for its window and has no field, as if it had come in time; when
    that sample has run in the stance still going on, it joins the stance's mean field (the
    heading update's measurement: a mean, so the order of its terms does not matter). Returns
    1 when used, 0 when dropped, -1 when no pushed sample is at or after its counter (it is not
    late)."""
    W = ring.shape[0]
    pushed = si[ISTATE.pushed]
    if pushed == 0 or ring[(pushed - 1) % W, RING.counter] < counter:
        return -1
    for i in range(3):
        if not math.isfinite(field[i]):
            return 0
    processed = si[ISTATE.processed]
    ran = processed > 0 and ring[(processed - 1) % W, RING.counter] >= counter
    if not ran:
        for j in range(processed, pushed):
            r = j % W
            c = ring[r, RING.counter]
            if c >= counter:
                if c - counter > pair_counts or ring[r, RING.mag_ok] > 0.0:
                    return 0
                for i in range(3):
                    ring[r, RING.mag + i] = field[i]
                ring[r, RING.mag_ok] = 1.0
                si[ISTATE.mag_invalid] -= 1
                si[ISTATE.mag_late] += 1
                return 1
    if si[ISTATE.phase] == 2 and si[ISTATE.prev_stance] == 1:
        if counter >= sf[FSTATE.stance_counter0]:
            for i in range(3):
                sf[FSTATE.stance_mag + i] += field[i]
            sf[FSTATE.stance_mag_n] += 1.0
            si[ISTATE.mag_late] += 1
            return 1
    return 0


@njit(cache=True, error_model="numpy")
def process(
    prm: Array, sf: Array, si: Array, P: Array, M: Array, ring: Array,
    t: Array, acc: Array, gyr: Array, mag: Array, out: Array,
) -> int:  # fmt: skip
    """Consume samples t (n,), acc (n,3) m/s², gyr (n,3) rad/s, mag (n,3) (NaN rows: none).

    Writes one row of `out` per sample completed (each is delayed by the half window and the
    look-ahead) and returns the number of rows written; out must have at least n + W rows (W the
    ring's length, at least 2 max_half_window + MAX_LOOK_AHEAD + 1).
    """
    rows = 0
    for k in range(t.shape[0]):
        rows = push_sample(prm, sf, si, P, M, ring, t, acc, gyr, k, mag, k, out, rows)
    return rows


@njit(cache=True, error_model="numpy")
def flush(prm: Array, sf: Array, si: Array, P: Array, M: Array, ring: Array, out: Array) -> int:
    """Complete the samples still waiting for their window or look-ahead (end of data); returns
    rows written (at most W)."""
    if si[ISTATE.half_window] < 0:
        si[ISTATE.half_window] = min(
            int(prm[PARAM.max_half_window]), max(si[ISTATE.pushed] - 1, 0) // 2
        )
    if si[ISTATE.look_ahead] < 0:
        set_stance_hold(prm, si, sf[FSTATE.nominal_dt])
    return _drain(prm, sf, si, P, M, ring, ring.shape[0], out, 0, True)

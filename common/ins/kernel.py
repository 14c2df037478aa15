"""The compiled navigation kernel: input checks, stance detection, strapdown, error-state filter.

One function, `process`, consumes a chunk of samples of any length (1 for streaming, all for batch)
and writes the navigation output of every sample it completes; `flush` completes the last ones.
State lives in flat arrays owned by the caller (common.ins.filter), so that a stream fed one
sample at a time and a batch fed all at once run exactly the same arithmetic.

Error state (15): δp (0:3), δv (3:6), δθ (6:9, attitude error in ENU: R_true = (I + [δθ]×) R),
δb_a (9:12), δb_g (12:15). Continuous model (Solà 2017, §5.3.3 with global angular error):
δṗ = δv, δv̇ = −[R f]× δθ − R δb_a + w_a, δθ̇ = −R δb_g + w_g, δḃ = w_b.
The sample on which stance is decided is delayed by `half window` samples, so that the stance
detector (Skog et al. 2010) sees a window centred on it. Updates at stance: ZUPT (H selects δv),
zero angular rate (H selects δb_g, residual ω_measured − b_g), and at the end of each stance a
magnetometer heading update (H selects δθ_z, residual = expected field azimuth − azimuth of R m).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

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

# Parameter vector layout (float64), built by common.ins.filter.NavParams.to_array.
P_GRAVITY = 0
P_ACC_NOISE = 1  # m/s²/√Hz, velocity random walk of the filter
P_GYRO_NOISE = 2  # rad/s/√Hz, angle random walk
P_ACC_BIAS_RW = 3  # m/s³/√Hz
P_GYRO_BIAS_RW = 4  # rad/s²/√Hz
P_INIT_POS_STD = 5
P_INIT_VEL_STD = 6
P_INIT_TILT_STD = 7  # rad
P_INIT_YAW_STD = 8  # rad, when heading comes from the magnetometer
P_INIT_ACC_BIAS_STD = 9
P_INIT_GYRO_BIAS_STD = 10
P_ZUPT_STD = 11  # m/s
P_ZARU_STD = 12  # rad/s
P_ZARU_ON = 13
P_DETECTOR = 14  # 0 SHOE, 1 angular-rate energy, 2 moving variance
P_HALF_WINDOW = 15  # samples each side of the centre
P_THRESHOLD = 16
P_DET_ACC_STD = 17
P_DET_GYRO_STD = 18
P_AUTO_THRESHOLD = 19
P_ALIGN_MAX_S = 20
P_MAX_DT_S = 21
P_GAP_FACTOR = 22
P_MIN_SWING_S = 23
P_MAG_ON = 24
P_FIELD_UT = 25  # <= 0: learn from the alignment
P_INCLINATION = 26  # rad
P_DECLINATION = 27  # rad
P_MAG_STD = 28  # rad, heading measurement
P_MAG_NORM_TOL = 29  # fraction of the expected magnitude
P_MAG_DIP_TOL = 30  # rad
P_MAG_GATE_CHI2 = 31
P_MAG_GATE_ON = 32
P_MAG_MIN_SAMPLES = 33
P_AUTO_MAX = 34
P_AUTO_MEMORY_S = 35
P_AUTO_FACTOR = 36
P_WINDOW_S = 38  # detector window in seconds, used when P_HALF_WINDOW < 0
P_MAX_HALF_WINDOW = 39
N_PARAMS = 40

# Float state layout.
S_POS = 0
S_VEL = 3
S_QUAT = 6
S_ACC_BIAS = 10
S_GYRO_BIAS = 13
S_LAST_T = 16
S_NOMINAL_DT = 17
S_ALIGN_ACC = 19
S_ALIGN_MAG = 22
S_ALIGN_N = 25
S_ALIGN_MAG_N = 26
S_ALIGN_T0 = 27
S_STANCE_MAG = 28
S_STANCE_MAG_N = 31
S_FIELD_UT = 32
S_INCLINATION = 33
S_FIELD_AZIMUTH = 34
S_THRESHOLD = 35
S_STAT_FLOOR = 36
S_PREV_T = 37
S_SWING_S = 38
S_PATH_M = 39
S_LAST_RAW = 40  # 6 values
S_LAST_RAW_T = 46
S_FIRST_DT = 47  # 8 values: the first positive sample intervals
N_FSTATE = 55
N_FIRST_DT = 8

# Integer state layout (counters are reported by name, see COUNTER_NAMES).
I_PHASE = 0  # 0 nothing yet, 1 aligning, 2 navigating
I_RECEIVED = 1
I_DUPLICATES = 2
I_REPEATED_TIME = 3
I_GAPS = 4
I_LOST = 5
I_BACKWARDS = 6
I_LONG_GAPS = 7
I_PUSHED = 8
I_PROCESSED = 9
I_PREV_STANCE = 10
I_STEPS = 11
I_ZUPTS = 12
I_MAG_USED = 13
I_MAG_REJ_NORM = 14
I_MAG_REJ_DIP = 15
I_MAG_REJ_HEADING = 16
I_MAG_INVALID = 17
I_MOUNTING = 18  # 1 z up, -1 z down, 0 unknown
I_HEADING_FROM_MAG = 19
I_NONFINITE = 20
I_HALF_WINDOW = 21  # -1 until the sample interval is known
I_N_FIRST_DT = 22
N_ISTATE = 23

COUNTER_NAMES = {
    "received": I_RECEIVED,
    "duplicates": I_DUPLICATES,
    "repeated_time": I_REPEATED_TIME,
    "gaps": I_GAPS,
    "lost_samples": I_LOST,
    "backwards_time": I_BACKWARDS,
    "long_gaps": I_LONG_GAPS,
    "non_finite": I_NONFINITE,
    "processed": I_PROCESSED,
    "steps": I_STEPS,
    "zupt_updates": I_ZUPTS,
    "mag_used": I_MAG_USED,
    "mag_rejected_magnitude": I_MAG_REJ_NORM,
    "mag_rejected_inclination": I_MAG_REJ_DIP,
    "mag_rejected_heading": I_MAG_REJ_HEADING,
    "mag_invalid": I_MAG_INVALID,
}

# Work matrices (the caller's M, shape (N_WORK, 15, 15)), so the per-sample path allocates nothing.
M_COV = 0  # F P intermediate
M_GAIN = 1  # Kalman gain in [:, 0:3]
M_SMALL = 2  # rotation [0:3, 0:3], skew [3:6, 0:3], S [6:9, 0:3], S⁻¹ [9:12, 0:3], P rows [12:15]
M_VECTORS = 3  # rows: vectors of the sample step
N_WORK = 4
V_FB, V_WB, V_POS, V_VEL, V_Q, V_AN, V_SCRATCH, V_FN, V_RES, V_DX, V_DQ, V_QOUT, V_SAMPLE = range(
    13
)

# Ring buffer columns: t, acc(3), gyr(3), mag(3), mag valid.
R_T = 0
R_ACC = 1
R_GYR = 4
R_MAG = 7
R_MAG_OK = 10
N_RING = 11

# Output columns of each completed sample.
O_T = 0
O_POS = 1
O_VEL = 4
O_QUAT = 7
O_YAW = 11
O_STANCE = 12
O_POS_STD = 13
O_VEL_STD = 16
O_ATT_STD = 19
O_HEADING_UPDATE = 22
O_STATISTIC = 23
N_OUT = 24


@njit(cache=True, error_model="numpy")
def reset(prm: Array, sf: Array, si: Array, P: Array) -> None:
    """Empty state: nothing received, no attitude yet."""
    sf[:] = 0.0
    si[:] = 0
    P[:, :] = 0.0
    sf[S_QUAT] = 1.0
    sf[S_LAST_T] = -np.inf
    sf[S_PREV_T] = -np.inf
    sf[S_THRESHOLD] = prm[P_THRESHOLD]
    si[I_HALF_WINDOW] = int(prm[P_HALF_WINDOW])


@njit(cache=True, error_model="numpy")
def _window_statistic(prm, ring, first, last, W):
    """Detector statistic over ring samples first..last (absolute indices, inclusive)."""
    n = last - first + 1
    kind = int(prm[P_DETECTOR])
    inv_a = 1.0 / (prm[P_DET_ACC_STD] * prm[P_DET_ACC_STD])
    inv_g = 1.0 / (prm[P_DET_GYRO_STD] * prm[P_DET_GYRO_STD])
    mx = 0.0
    my = 0.0
    mz = 0.0
    for k in range(first, last + 1):
        r = k % W
        mx += ring[r, R_ACC]
        my += ring[r, R_ACC + 1]
        mz += ring[r, R_ACC + 2]
    mx /= n
    my /= n
    mz /= n
    if kind == 0:
        norm = math.sqrt(mx * mx + my * my + mz * mz)
        if norm > 0.0:
            s = prm[P_GRAVITY] / norm
            mx *= s
            my *= s
            mz *= s
    total = 0.0
    for k in range(first, last + 1):
        r = k % W
        if kind != 1:
            dx = ring[r, R_ACC] - mx
            dy = ring[r, R_ACC + 1] - my
            dz = ring[r, R_ACC + 2] - mz
            total += inv_a * (dx * dx + dy * dy + dz * dz)
        if kind != 2:
            gx = ring[r, R_GYR]
            gy = ring[r, R_GYR + 1]
            gz = ring[r, R_GYR + 2]
            total += inv_g * (gx * gx + gy * gy + gz * gz)
    return total / n


@njit(cache=True, error_model="numpy")
def _auto_threshold(prm, sf, statistic, dt):
    """Stance threshold from the gait cycle: a multiple of the quietest recent statistic.

    The floor follows the statistic down at once and rises by a factor e every P_AUTO_MEMORY_S
    seconds, so it stays at the level of the last stance over a gait cycle. The threshold is
    P_AUTO_FACTOR times the floor, kept within [P_THRESHOLD, P_AUTO_MAX].
    """
    floor = sf[S_STAT_FLOOR]
    if floor <= 0.0:
        floor = statistic
    else:
        floor *= math.exp(dt / prm[P_AUTO_MEMORY_S])
        if statistic < floor:
            floor = statistic
    sf[S_STAT_FLOOR] = floor
    threshold = prm[P_AUTO_FACTOR] * floor
    if threshold < prm[P_THRESHOLD]:
        threshold = prm[P_THRESHOLD]
    if threshold > prm[P_AUTO_MAX]:
        threshold = prm[P_AUTO_MAX]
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
    qa = prm[P_ACC_NOISE] ** 2 * dt
    qg = prm[P_GYRO_NOISE] ** 2 * dt
    qba = prm[P_ACC_BIAS_RW] ** 2 * dt
    qbg = prm[P_GYRO_BIAS_RW] ** 2 * dt
    for i in range(3):
        P[3 + i, 3 + i] += qa
        P[6 + i, 6 + i] += qg
        P[9 + i, 9 + i] += qba
        P[12 + i, 12 + i] += qbg


@njit(cache=True, error_model="numpy")
def _inject(sf, dx, work):
    """Add the estimated error to the nominal state; attitude error is global (left)."""
    for i in range(3):
        sf[S_POS + i] += dx[i]
        sf[S_VEL + i] += dx[3 + i]
        sf[S_ACC_BIAS + i] += dx[9 + i]
        sf[S_GYRO_BIAS + i] += dx[12 + i]
    vectors = work[M_VECTORS]
    dq = vectors[V_DQ]
    q = sf[S_QUAT : S_QUAT + 4]
    out = vectors[V_QOUT]
    rotation_vector_to_quat(dx[6], dx[7], dx[8], dq)
    quat_multiply(dq, q, out)
    quat_normalize(out)
    for i in range(4):
        sf[S_QUAT + i] = out[i]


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
    n = sf[S_STANCE_MAG_N]
    if n < prm[P_MAG_MIN_SAMPLES]:
        return 0
    m = sf[S_STANCE_MAG : S_STANCE_MAG + 3] / n
    R = np.empty((3, 3))
    quat_to_matrix(sf[S_QUAT : S_QUAT + 4], R)
    h = R @ m
    norm = math.sqrt(h[0] * h[0] + h[1] * h[1] + h[2] * h[2])
    horizontal = math.sqrt(h[0] * h[0] + h[1] * h[1])
    dip = math.atan2(-h[2], horizontal)
    azimuth = math.atan2(h[1], h[0])
    gate_on = prm[P_MAG_GATE_ON] > 0.0
    initialising = si[I_HEADING_FROM_MAG] == 0
    if initialising:
        if prm[P_FIELD_UT] <= 0.0:
            sf[S_FIELD_UT] = norm
            sf[S_INCLINATION] = dip
            sf[S_FIELD_AZIMUTH] = azimuth
            si[I_HEADING_FROM_MAG] = 1
            si[I_MAG_USED] += 1
            return 1
        sf[S_FIELD_UT] = prm[P_FIELD_UT]
        sf[S_INCLINATION] = prm[P_INCLINATION]
        sf[S_FIELD_AZIMUTH] = 0.5 * math.pi - prm[P_DECLINATION]
    if gate_on and abs(norm - sf[S_FIELD_UT]) > prm[P_MAG_NORM_TOL] * sf[S_FIELD_UT]:
        si[I_MAG_REJ_NORM] += 1
        return 0
    if gate_on and abs(dip - sf[S_INCLINATION]) > prm[P_MAG_DIP_TOL]:
        si[I_MAG_REJ_DIP] += 1
        return 0
    residual = _wrap(sf[S_FIELD_AZIMUTH] - azimuth)
    variance = prm[P_MAG_STD] ** 2
    if initialising:
        turn = np.empty(4)
        q = sf[S_QUAT : S_QUAT + 4].copy()
        out = np.empty(4)
        rotation_vector_to_quat(0.0, 0.0, residual, turn)
        quat_multiply(turn, q, out)
        quat_normalize(out)
        sf[S_QUAT : S_QUAT + 4] = out
        P[8, :] = 0.0
        P[:, 8] = 0.0
        P[8, 8] = prm[P_INIT_YAW_STD] ** 2
        si[I_HEADING_FROM_MAG] = 1
        si[I_MAG_USED] += 1
        return 1
    if gate_on and residual * residual > prm[P_MAG_GATE_CHI2] * (P[8, 8] + variance):
        si[I_MAG_REJ_HEADING] += 1
        return 0
    _update1(sf, P, 8, residual, variance, work)
    si[I_MAG_USED] += 1
    return 1


@njit(cache=True, error_model="numpy")
def _finish_alignment(prm, sf, si, P):
    """Attitude from the mean specific force (roll, pitch) and the mean field (yaw); P₀."""
    n = sf[S_ALIGN_N]
    fx = sf[S_ALIGN_ACC] / n
    fy = sf[S_ALIGN_ACC + 1] / n
    fz = sf[S_ALIGN_ACC + 2] / n
    roll = math.atan2(fy, fz)
    pitch = math.atan2(-fx, math.sqrt(fy * fy + fz * fz))
    si[I_MOUNTING] = 1 if fz >= 0.0 else -1
    q = np.empty(4)
    euler_zyx_to_quat(roll, pitch, 0.0, q)
    yaw = 0.0
    si[I_HEADING_FROM_MAG] = 0
    if prm[P_MAG_ON] > 0.0 and sf[S_ALIGN_MAG_N] >= 1.0:
        m = sf[S_ALIGN_MAG : S_ALIGN_MAG + 3] / sf[S_ALIGN_MAG_N]
        R = np.empty((3, 3))
        quat_to_matrix(q, R)
        h = R @ m
        norm = math.sqrt(h[0] * h[0] + h[1] * h[1] + h[2] * h[2])
        dip = math.atan2(-h[2], math.sqrt(h[0] * h[0] + h[1] * h[1]))
        if prm[P_FIELD_UT] > 0.0:
            trusted = (
                abs(norm - prm[P_FIELD_UT]) <= prm[P_MAG_NORM_TOL] * prm[P_FIELD_UT]
                and abs(dip - prm[P_INCLINATION]) <= prm[P_MAG_DIP_TOL]
            ) or prm[P_MAG_GATE_ON] <= 0.0
            sf[S_FIELD_UT] = prm[P_FIELD_UT]
            sf[S_INCLINATION] = prm[P_INCLINATION]
            sf[S_FIELD_AZIMUTH] = 0.5 * math.pi - prm[P_DECLINATION]
            if trusted:
                yaw = sf[S_FIELD_AZIMUTH] - math.atan2(h[1], h[0])
                si[I_HEADING_FROM_MAG] = 1
        else:
            sf[S_FIELD_UT] = norm
            sf[S_INCLINATION] = dip
            sf[S_FIELD_AZIMUTH] = math.atan2(h[1], h[0])
            si[I_HEADING_FROM_MAG] = 1
    euler_zyx_to_quat(roll, pitch, yaw, q)
    sf[S_QUAT : S_QUAT + 4] = q
    P[:, :] = 0.0
    for i in range(3):
        P[i, i] = prm[P_INIT_POS_STD] ** 2
        P[3 + i, 3 + i] = prm[P_INIT_VEL_STD] ** 2
        P[9 + i, 9 + i] = prm[P_INIT_ACC_BIAS_STD] ** 2
        P[12 + i, 12 + i] = prm[P_INIT_GYRO_BIAS_STD] ** 2
    P[6, 6] = prm[P_INIT_TILT_STD] ** 2
    P[7, 7] = prm[P_INIT_TILT_STD] ** 2
    P[8, 8] = prm[P_INIT_YAW_STD] ** 2 if si[I_HEADING_FROM_MAG] == 1 else 1e-12
    si[I_PHASE] = 2


@njit(cache=True, error_model="numpy")
def _write_output(sf, si, P, out, row, t, stance, heading_update, statistic):
    out[row, O_T] = t
    for i in range(3):
        out[row, O_POS + i] = sf[S_POS + i]
        out[row, O_VEL + i] = sf[S_VEL + i]
        out[row, O_POS_STD + i] = math.sqrt(max(P[i, i], 0.0))
        out[row, O_VEL_STD + i] = math.sqrt(max(P[3 + i, 3 + i], 0.0))
        out[row, O_ATT_STD + i] = math.sqrt(max(P[6 + i, 6 + i], 0.0))
    for i in range(4):
        out[row, O_QUAT + i] = sf[S_QUAT + i]
    out[row, O_YAW] = yaw_of_quat(sf[S_QUAT : S_QUAT + 4])
    out[row, O_STANCE] = 1.0 if stance else 0.0
    out[row, O_HEADING_UPDATE] = heading_update
    out[row, O_STATISTIC] = statistic


@njit(cache=True, error_model="numpy")
def _navigate_sample(prm, sf, si, P, M, sample, statistic, out, row):
    """Run the filter on one (delayed) sample whose detector statistic is known."""
    t = sample[R_T]
    dt = t - sf[S_PREV_T] if si[I_PHASE] > 0 else 0.0
    if dt > prm[P_MAX_DT_S]:
        dt = prm[P_MAX_DT_S]
    sf[S_PREV_T] = t
    if prm[P_AUTO_THRESHOLD] > 0.0:
        sf[S_THRESHOLD] = _auto_threshold(prm, sf, statistic, dt)
    raw_stance = statistic < sf[S_THRESHOLD]
    stance = raw_stance
    mag_ok = sample[R_MAG_OK] > 0.0
    heading_update = 0.0
    prev_stance = si[I_PREV_STANCE] == 1

    if si[I_PHASE] == 0:
        si[I_PHASE] = 1
        sf[S_ALIGN_T0] = t
    if si[I_PHASE] == 1:
        if raw_stance or sf[S_ALIGN_N] == 0.0:
            for i in range(3):
                sf[S_ALIGN_ACC + i] += sample[R_ACC + i]
            sf[S_ALIGN_N] += 1.0
            if mag_ok:
                for i in range(3):
                    sf[S_ALIGN_MAG + i] += sample[R_MAG + i]
                sf[S_ALIGN_MAG_N] += 1.0
        done = (not raw_stance) or (t - sf[S_ALIGN_T0] >= prm[P_ALIGN_MAX_S])
        if done:
            _finish_alignment(prm, sf, si, P)
        else:
            n = sf[S_ALIGN_N]
            fx = sf[S_ALIGN_ACC] / n
            fy = sf[S_ALIGN_ACC + 1] / n
            fz = sf[S_ALIGN_ACC + 2] / n
            si[I_MOUNTING] = 1 if fz >= 0.0 else -1
            q = np.empty(4)
            euler_zyx_to_quat(
                math.atan2(fy, fz), math.atan2(-fx, math.sqrt(fy * fy + fz * fz)), 0.0, q
            )
            sf[S_QUAT : S_QUAT + 4] = q
        si[I_PREV_STANCE] = 1
        _write_output(sf, si, P, out, row, t, True, 0.0, statistic)
        return

    if prev_stance and not stance:
        if prm[P_MAG_ON] > 0.0:
            heading_update = float(_mag_heading_update(prm, sf, si, P, M))
        sf[S_STANCE_MAG : S_STANCE_MAG + 4] = 0.0

    vectors = M[M_VECTORS]
    f_b = vectors[V_FB]
    w_b = vectors[V_WB]
    for i in range(3):
        f_b[i] = sample[R_ACC + i] - sf[S_ACC_BIAS + i]
        w_b[i] = sample[R_GYR + i] - sf[S_GYRO_BIAS + i]
    pos = sf[S_POS : S_POS + 3]
    vel = sf[S_VEL : S_VEL + 3]
    q = sf[S_QUAT : S_QUAT + 4]
    R = M[M_SMALL][0:3, 0:3]
    a_n = vectors[V_AN]
    scratch = vectors[V_SCRATCH]
    x0, y0 = pos[0], pos[1]
    if dt > 0.0:
        strapdown_step(pos, vel, q, f_b, w_b, dt, prm[P_GRAVITY], R, a_n, scratch)
        f_n = vectors[V_FN]
        for i in range(3):
            f_n[i] = a_n[i]
        f_n[2] += prm[P_GRAVITY]
        _propagate_covariance(P, M, R, f_n, dt, prm)

    if stance:
        residual = vectors[V_RES]
        for i in range(3):
            residual[i] = -sf[S_VEL + i]
        _update3(sf, P, 3, residual, prm[P_ZUPT_STD] ** 2, M)
        si[I_ZUPTS] += 1
        if prm[P_ZARU_ON] > 0.0:
            for i in range(3):
                residual[i] = sample[R_GYR + i] - sf[S_GYRO_BIAS + i]
            _update3(sf, P, 12, residual, prm[P_ZARU_STD] ** 2, M)
        if mag_ok:
            for i in range(3):
                sf[S_STANCE_MAG + i] += sample[R_MAG + i]
            sf[S_STANCE_MAG_N] += 1.0
        if not prev_stance:
            if sf[S_SWING_S] >= prm[P_MIN_SWING_S]:
                si[I_STEPS] += 1
            sf[S_SWING_S] = 0.0
    else:
        sf[S_SWING_S] += dt
    dx = sf[S_POS] - x0
    dy = sf[S_POS + 1] - y0
    sf[S_PATH_M] += math.sqrt(dx * dx + dy * dy)
    si[I_PREV_STANCE] = 1 if stance else 0
    _write_output(sf, si, P, out, row, t, stance, heading_update, statistic)


@njit(cache=True, error_model="numpy")
def _complete(prm, sf, si, P, M, ring, W, last_available, out, row):
    """Detector statistic for the next unprocessed sample and the filter step on it."""
    h = si[I_HALF_WINDOW]
    c = si[I_PROCESSED]
    first = max(c - h, si[I_PUSHED] - W, 0)
    last = min(c + h, last_available)
    statistic = _window_statistic(prm, ring, first, last, W)
    sample = M[M_VECTORS][V_SAMPLE]
    r = c % W
    for i in range(N_RING):
        sample[i] = ring[r, i]
    _navigate_sample(prm, sf, si, P, M, sample, statistic, out, row)
    si[I_PROCESSED] += 1


@njit(cache=True, error_model="numpy")
def process(
    prm: Array, sf: Array, si: Array, P: Array, M: Array, ring: Array,
    t: Array, acc: Array, gyr: Array, mag: Array, out: Array,
) -> int:  # fmt: skip
    """Consume samples t (n,), acc (n,3) m/s², gyr (n,3) rad/s, mag (n,3) (NaN rows: none).

    Writes one row of `out` per sample completed (each is delayed by the half window) and returns
    the number of rows written; out must have at least n rows.
    """
    W = ring.shape[0]
    rows = 0
    n = t.shape[0]
    for k in range(n):
        si[I_RECEIVED] += 1
        tk = t[k]
        finite = math.isfinite(tk)
        for i in range(3):
            finite = finite and math.isfinite(acc[k, i]) and math.isfinite(gyr[k, i])
        if not finite:
            si[I_NONFINITE] += 1
            continue
        last_t = sf[S_LAST_T]
        if si[I_PUSHED] > 0:
            if tk < last_t:
                si[I_BACKWARDS] += 1
                continue
            if tk == last_t:
                same = True
                for i in range(3):
                    same = same and acc[k, i] == sf[S_LAST_RAW + i]
                    same = same and gyr[k, i] == sf[S_LAST_RAW + 3 + i]
                if same:
                    si[I_DUPLICATES] += 1
                    continue
                si[I_REPEATED_TIME] += 1
            else:
                dt = tk - last_t
                nominal = sf[S_NOMINAL_DT]
                if nominal <= 0.0:
                    sf[S_NOMINAL_DT] = dt
                elif dt > prm[P_GAP_FACTOR] * nominal:
                    si[I_GAPS] += 1
                    si[I_LOST] += int(round(dt / nominal)) - 1
                    if dt > prm[P_MAX_DT_S]:
                        si[I_LONG_GAPS] += 1
                else:
                    sf[S_NOMINAL_DT] = 0.99 * nominal + 0.01 * dt
                if si[I_N_FIRST_DT] < N_FIRST_DT:
                    sf[S_FIRST_DT + si[I_N_FIRST_DT]] = dt
                    si[I_N_FIRST_DT] += 1
                    if si[I_N_FIRST_DT] == N_FIRST_DT:
                        median = np.median(sf[S_FIRST_DT : S_FIRST_DT + N_FIRST_DT])
                        sf[S_NOMINAL_DT] = median
                        if si[I_HALF_WINDOW] < 0:
                            h = int(round(0.5 * prm[P_WINDOW_S] / median))
                            si[I_HALF_WINDOW] = max(0, min(h, int(prm[P_MAX_HALF_WINDOW])))
        sf[S_LAST_T] = tk
        for i in range(3):
            sf[S_LAST_RAW + i] = acc[k, i]
            sf[S_LAST_RAW + 3 + i] = gyr[k, i]
        sf[S_LAST_RAW_T] = tk
        r = si[I_PUSHED] % W
        ring[r, R_T] = tk
        ok = True
        for i in range(3):
            ring[r, R_ACC + i] = acc[k, i]
            ring[r, R_GYR + i] = gyr[k, i]
            ring[r, R_MAG + i] = mag[k, i]
            ok = ok and math.isfinite(mag[k, i])
        ring[r, R_MAG_OK] = 1.0 if ok else 0.0
        if not ok:
            si[I_MAG_INVALID] += 1
        si[I_PUSHED] += 1
        if si[I_HALF_WINDOW] < 0 and si[I_PUSHED] - si[I_PROCESSED] > W // 2:
            si[I_HALF_WINDOW] = int(prm[P_MAX_HALF_WINDOW]) // 2
        h = si[I_HALF_WINDOW]
        if h >= 0 and si[I_PUSHED] - 1 >= si[I_PROCESSED] + h:
            _complete(prm, sf, si, P, M, ring, W, si[I_PUSHED] - 1, out, rows)
            rows += 1
    return rows


@njit(cache=True, error_model="numpy")
def flush(prm: Array, sf: Array, si: Array, P: Array, M: Array, ring: Array, out: Array) -> int:
    """Complete the samples still waiting for their window (end of data); returns rows written."""
    W = ring.shape[0]
    rows = 0
    if si[I_HALF_WINDOW] < 0:
        si[I_HALF_WINDOW] = min(int(prm[P_MAX_HALF_WINDOW]), max(si[I_PUSHED] - 1, 0) // 2)
    while si[I_PROCESSED] < si[I_PUSHED]:
        _complete(prm, sf, si, P, M, ring, W, si[I_PUSHED] - 1, out, rows)
        rows += 1
    return rows

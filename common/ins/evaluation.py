"""Accuracy figures of an estimated track against truth: end-point error, aligned RMSE."""

from __future__ import annotations

import numpy as np


def rigid_align_2d(estimate: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Best rotation R and translation b with R·estimate + b ≈ truth (least squares, Umeyama).

    Both (n, 2). Returns (R 2×2, angle rad, b).
    """
    mu_e = estimate.mean(axis=0)
    mu_t = truth.mean(axis=0)
    cov = (truth - mu_t).T @ (estimate - mu_e)
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    R = u @ np.diag([1.0, d]) @ vt
    b = mu_t - R @ mu_e
    return R, float(np.arctan2(R[1, 0], R[0, 0])), b


def track_errors(
    t_est: np.ndarray,
    xy_est: np.ndarray,
    t_truth: np.ndarray,
    xy_truth: np.ndarray,
    truth_z_down: bool = False,
) -> dict:
    """2-D errors of a track against a truth track, after the best rigid alignment.

    The estimate is interpolated at the truth times inside its span, then rotated and shifted onto
    the truth (rigid_align_2d: the heading and origin of the two frames are unrelated).
    truth_z_down: the truth's horizontal axes belong to a z-down navigation frame (x, y seen from
    below); its y is negated to bring it into the z-up frame of the estimate. Returns
    end_error_m (distance between the last points), rmse_m (root mean square of the 2-D distance),
    mean_error_m and armse_m over the track, and scale (track_scale's). armse_m is the figure
    PyShoe reports (Wagstaff et al. 2020, its compute_error '2d'): the mean over samples of
    √((e_x² + e_y²)/2), i.e. the mean 2-D distance over √2, so that it compares with
    `pyshoe_optimal_armse_m` of the VICON walks.
    """
    t_truth = np.asarray(t_truth, dtype=float)
    inside = (t_truth >= t_est[0]) & (t_truth <= t_est[-1])
    tt = t_truth[inside]
    truth = np.asarray(xy_truth, dtype=float)[inside]
    if truth_z_down:
        truth = truth * np.array([1.0, -1.0])
    est = np.column_stack([np.interp(tt, t_est, xy_est[:, i]) for i in range(2)])
    R, angle, b = rigid_align_2d(est, truth)
    aligned = est @ R.T + b
    err = np.linalg.norm(aligned - truth, axis=1)
    return {
        "scale": _scale_of_rotated(aligned, truth),
        "end_error_m": float(err[-1]),
        "rmse_m": float(np.sqrt(np.mean(err**2))),
        "mean_error_m": float(np.mean(err)),
        "armse_m": float(np.mean(err) / np.sqrt(2.0)),
        "rotation_rad": angle,
        "aligned": aligned,
        "t": tt,
    }


def track_scale(estimate: np.ndarray, truth: np.ndarray) -> float:
    """The scale s of the best similarity s·R·estimate + b ≈ truth (least squares, Umeyama
    1991, eq. 42), both (n, 2) at the same times: above 1 when the estimated track is shorter
    than the truth (steps underestimated), below 1 when it is longer; NaN for an estimate that
    does not move. R is rigid_align_2d's (the best rotation does not depend on the scale)."""
    R, _, _ = rigid_align_2d(estimate, truth)
    return _scale_of_rotated(estimate @ R.T, truth)


def _scale_of_rotated(rotated: np.ndarray, truth: np.ndarray) -> float:
    """track_scale of an estimate already rotated onto the truth (shifts do not matter)."""
    e = rotated - rotated.mean(axis=0)
    spread = float(np.sum(e**2))
    if spread == 0.0:
        return float("nan")
    return float(np.sum(e * (truth - truth.mean(axis=0))) / spread)


def motion_in_stance(
    t_est: np.ndarray,
    stance: np.ndarray,
    t_truth: np.ndarray,
    xy_truth: np.ndarray,
    path_step_s: float = 0.1,
) -> dict:
    """How far the truth moved while the filter held the foot still.

    For each stance of the estimate (a run of samples with the stance flag, from its first to
    its last sample's time) inside the truth's time span, the truth's 2-D displacement between
    those times, interpolated; a zero-velocity update over a foot that still moves shortens the
    step by about that much. Net displacement per stance rather than a path, so that a
    motion-capture track's jitter (millimetres a sample) is not summed over the stances; the path
    to compare with is the truth's sampled every path_step_s seconds (its jitter adds there, a
    few centimetres over a walk). Stances outside the truth's span are not counted; with less than
    two truth samples in the estimate's span everything is 0. Returns stances, stance_moved_m
    (the sum), stance_moved_median_m, path_m and fraction (stance_moved_m / path_m)."""
    t_est = np.asarray(t_est, dtype=float)
    flag = np.asarray(stance, dtype=bool).astype(np.int8)
    edges = np.diff(np.concatenate([[0], flag, [0]]))
    first = np.flatnonzero(edges == 1)
    last = np.flatnonzero(edges == -1) - 1
    t_truth = np.asarray(t_truth, dtype=float)
    xy = np.asarray(xy_truth, dtype=float)
    inside = (t_truth >= t_est[0]) & (t_truth <= t_est[-1])
    tt, xy = t_truth[inside], xy[inside]
    if len(tt) < 2:
        return {"stances": 0, "stance_moved_m": 0.0, "stance_moved_median_m": 0.0,
                "path_m": 0.0, "fraction": 0.0}  # fmt: skip
    covered = (t_est[first] >= tt[0]) & (t_est[last] <= tt[-1])
    first, last = first[covered], last[covered]

    def at(times: np.ndarray) -> np.ndarray:
        return np.column_stack([np.interp(times, tt, xy[:, i]) for i in range(2)])

    moved = np.linalg.norm(at(t_est[last]) - at(t_est[first]), axis=1)
    grid = np.append(np.arange(tt[0], tt[-1], path_step_s), tt[-1])
    path = float(np.linalg.norm(np.diff(at(grid), axis=0), axis=1).sum())
    total = float(moved.sum())
    return {
        "stances": int(len(first)),
        "stance_moved_m": total,
        "stance_moved_median_m": float(np.median(moved)) if len(moved) else 0.0,
        "path_m": path,
        "fraction": total / path if path else 0.0,
    }

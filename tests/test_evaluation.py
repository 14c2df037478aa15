"""Track figures against a truth: the similarity scale and the truth's motion inside stances."""

from __future__ import annotations

import math

import numpy as np

from common.ins.evaluation import motion_in_stance, track_errors, track_scale


def rotated(xy: np.ndarray, angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return xy @ np.array([[c, -s], [s, c]]).T


def test_the_scale_of_a_track_shorter_than_its_truth_whatever_its_frame():
    t = np.linspace(0.0, 20.0, 401)
    truth = np.column_stack([3.0 * np.sin(0.3 * t), 2.0 * np.cos(0.2 * t) + 0.1 * t])
    estimate = rotated(0.9 * truth, 1.2) + [5.0, -4.0]
    assert math.isclose(track_scale(estimate, truth), 1 / 0.9, rel_tol=1e-9)
    assert math.isclose(track_scale(truth, truth), 1.0, rel_tol=1e-12)
    longer = track_errors(t, rotated(1.1 * truth, -0.4), t, truth)
    assert longer["armse_m"] > 0.05
    assert math.isclose(track_scale(rotated(1.1 * truth, -0.4), truth), 1 / 1.1, rel_tol=1e-9)
    assert math.isnan(track_scale(np.ones((10, 2)), truth[:10]))


def test_motion_in_stance_is_the_truth_net_displacement_over_each_stance():
    """A foot walking 1 m/s along x for 10 s, the filter holding it still over 2-3 s and
    5-5.5 s: 1.5 m moved in two stances, of a 10 m path; millimetre jitter of the truth adds
    millimetres, not a path's worth."""
    t_est = np.arange(0.0, 10.0 + 1e-9, 0.01)
    stance = ((t_est >= 2.0) & (t_est <= 3.0)) | ((t_est >= 5.0) & (t_est <= 5.5))
    t_truth = np.arange(0.0, 10.0 + 1e-9, 0.005)
    truth = np.column_stack([t_truth, np.zeros_like(t_truth)])
    out = motion_in_stance(t_est, stance, t_truth, truth)
    assert out["stances"] == 2
    assert math.isclose(out["stance_moved_m"], 1.5, abs_tol=1e-9)
    assert math.isclose(out["stance_moved_median_m"], 0.75, abs_tol=1e-9)
    assert math.isclose(out["path_m"], 10.0, abs_tol=1e-9)
    assert math.isclose(out["fraction"], 0.15, abs_tol=1e-9)
    jitter = truth + 0.001 * np.random.default_rng(3).standard_normal(truth.shape)
    noisy = motion_in_stance(t_est, stance, t_truth, jitter)
    assert abs(noisy["stance_moved_m"] - 1.5) < 0.01 and abs(noisy["path_m"] - 10.0) < 0.1
    still = motion_in_stance(t_est, np.zeros_like(stance), t_truth, truth)
    assert still["stances"] == 0 and still["stance_moved_m"] == 0.0 and still["fraction"] == 0.0
    standing = motion_in_stance(t_est, np.ones_like(stance), t_truth, np.zeros_like(truth))
    assert standing["stances"] == 1 and standing["path_m"] == 0.0 and standing["fraction"] == 0.0


def test_the_scale_of_a_mirrored_track_is_that_of_the_best_rotation_not_a_reflection():
    """A track mirrored against its truth cannot be rotated onto it: the scale is the least
    squares one over rotations only (a brute-force search over the angle agrees)."""
    t = np.linspace(0.0, 20.0, 401)
    truth = np.column_stack([3.0 * np.sin(0.3 * t), 2.0 * np.cos(0.2 * t) + 0.1 * t])
    mirrored = 0.9 * truth * [1.0, -1.0]
    e = mirrored - mirrored.mean(axis=0)
    c = truth - truth.mean(axis=0)
    # for a rotation R the least-squares scale is Σ c·Re / Σ|e|², and the best R makes it largest
    angles = np.linspace(-math.pi, math.pi, 20001)
    best = max(np.sum(c * rotated(e, a)) / np.sum(e**2) for a in angles)
    assert math.isclose(track_scale(mirrored, truth), best, rel_tol=1e-6)
    assert track_scale(mirrored, truth) < track_scale(0.9 * truth, truth) - 0.05


def test_motion_in_stance_counts_only_the_stances_the_truth_covers():
    t_est = np.arange(0.0, 10.0 + 1e-9, 0.01)
    stance = ((t_est >= 1.0) & (t_est <= 2.0)) | ((t_est >= 8.0) & (t_est <= 9.0))
    t_truth = np.arange(0.0, 5.0 + 1e-9, 0.005)
    truth = np.column_stack([t_truth, np.zeros_like(t_truth)])
    short = motion_in_stance(t_est, stance, t_truth, truth)
    assert short["stances"] == 1 and math.isclose(short["stance_moved_m"], 1.0, abs_tol=1e-9)
    assert math.isclose(short["path_m"], 5.0, abs_tol=1e-9)
    apart = motion_in_stance(t_est, stance, t_truth + 100.0, truth)
    assert apart == {"stances": 0, "stance_moved_m": 0.0, "stance_moved_median_m": 0.0,
                     "path_m": 0.0, "fraction": 0.0}  # fmt: skip

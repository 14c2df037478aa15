"""The calibration library against hand-derived cases, simulated truth and real recordings."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest
from conftest import shared_data_path

from common.calibration import (
    Calibration,
    NonFiniteSamples,
    NotAnEllipsoid,
    OutlierDominated,
    PlanarSamples,
    TooFewSamples,
    calibrate,
    given_field,
    igrf_field,
    paper_fit,
)
from common.calibration import synthetic as syn
from common.calibration.conic import constraint_value, design_matrix, fit_quadric, search_k
from common.calibration.ellipsoid import ellipsoid_from_quadric, sphere_fit
from common.calibration.inertial import polar
from common.calibration.quality import coverage, sphere_bins
from common.calibration.refine import refine_maximum_likelihood
from common.calibration.subsets import fit_on_subsets
from common.sim.sensors import earth_field_enu

B = 50.0


def unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    u = rng.normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1)[:, None]


def hard_iron_error(cal: Calibration, truth: np.ndarray) -> float:
    return float(np.linalg.norm(cal.hard_iron - truth))


def check_tilted_set(mag: np.ndarray, acc: np.ndarray, hard_iron: np.ndarray, label: str) -> None:
    """Tilts ≤ 40°: auto picks the accelerometer method, within 0.5 µT of the true hard iron,
    while the magnetometer-only paper fit is off by more than 1 µT."""
    with_acc = calibrate(mag, acc, given_field(B), method="auto")
    paper = calibrate(mag, field=given_field(B), method="paper")
    print(
        f"{label}: accel {hard_iron_error(with_acc, hard_iron):.3f} uT, "
        f"paper {hard_iron_error(paper, hard_iron):.3f} uT, "
        f"coverage {with_acc.quality['coverage']}"
    )
    assert with_acc.method == "accel"
    assert hard_iron_error(with_acc, hard_iron) <= 0.5
    assert hard_iron_error(paper, hard_iron) > 1.0


# --- the constrained fit, step by step -------------------------------------------------------


def test_constraint_value_by_hand():
    # a=1, b=2, c=3, f=0.5: I = 6, J = 2 + 6 + 3 - 0.25 = 10.75, 4J - I² = 43 - 36 = 7
    n = np.array([1, 2, 3, 0.5, 0, 0, 0, 0, 0, 0], dtype=float)
    assert constraint_value(n, 4.0) == pytest.approx(7.0)
    # k = 6: 6 * 10.75 - 36 = 28.5
    assert constraint_value(n, 6.0) == pytest.approx(28.5)


def test_design_matrix_row_by_hand():
    row = design_matrix(np.array([[1.0, 2.0, 3.0]]))[0]
    assert row.tolist() == [1, 4, 9, 12, 6, 4, 2, 4, 6, 1]


def test_sphere_gives_the_hand_derived_coefficients():
    # x² + y² + z² − 2cᵀx + ‖c‖² − r² = 0; with a = b = c = α: 4J − I² = 12α² − 9α² = 3α² = 1
    rng = np.random.default_rng(1)
    centre, radius = np.array([3.0, -2.0, 5.0]), 7.0
    samples = centre + radius * unit_vectors(rng, 200)
    q = fit_quadric(samples)
    alpha = 1 / np.sqrt(3)
    expected = alpha * np.array([1, 1, 1, 0, 0, 0, *(-centre), centre @ centre - radius**2])
    sign = np.sign(q.coefficients[0])
    np.testing.assert_allclose(sign * q.coefficients, expected, atol=1e-9)
    assert q.algebraic_distance == pytest.approx(0.0, abs=1e-8)
    assert constraint_value(q.coefficients) == pytest.approx(1.0)


def test_hard_and_soft_iron_of_an_axis_aligned_ellipsoid():
    # semi-axes 3, 2, 1.6 (shortest > half the longest: k = 4 admits it)
    rng = np.random.default_rng(2)
    axes, centre = np.array([3.0, 2.0, 1.6]), np.array([0.5, -1.0, 2.0])
    samples = centre + unit_vectors(rng, 300) * axes
    e = ellipsoid_from_quadric(fit_quadric(samples))
    np.testing.assert_allclose(e.centre, centre, atol=1e-9)
    g = e.soft_iron(B)
    np.testing.assert_allclose(g, np.diag(B / axes), atol=1e-8)
    np.testing.assert_allclose(g, g.T)
    np.testing.assert_allclose(np.linalg.norm((samples - e.centre) @ g.T, axis=1), B, rtol=1e-9)
    assert e.axis_ratio == pytest.approx(3.0 / 1.6)


def test_soft_iron_is_symmetric_square_root_of_a():
    rng = np.random.default_rng(3)
    b, f = syn.random_distortion(rng)
    samples = (unit_vectors(rng, 500) * 45.0) @ f.T + b
    q = fit_quadric(samples)
    e = ellipsoid_from_quadric(q)
    g = e.soft_iron(B)
    np.testing.assert_allclose(g, g.T, atol=1e-12)
    ratio = (g.T @ g) / q.quadratic
    np.testing.assert_allclose(ratio, ratio[0, 0], rtol=1e-8)
    np.testing.assert_allclose(e.centre, b, atol=1e-8)


def test_k_search_fits_an_ellipsoid_that_k4_does_not_admit():
    rng = np.random.default_rng(4)
    axes, centre = np.array([10.0, 20.0, 30.0]), np.array([5.0, -3.0, 2.0])
    samples = centre + unit_vectors(rng, 500) * axes
    k4 = ellipsoid_from_quadric(fit_quadric(samples, k=4.0))
    assert np.max(np.abs(k4.semi_axes - axes)) > 1.0  # the k = 4 constraint cannot reach it
    q, trace = search_k(samples)
    assert q.k > 4.0 and trace
    e = ellipsoid_from_quadric(q)
    np.testing.assert_allclose(e.semi_axes, axes, rtol=1e-8)
    np.testing.assert_allclose(e.centre, centre, atol=1e-8)


def test_sphere_fit_by_hand():
    rng = np.random.default_rng(5)
    samples = np.array([1.0, 2.0, 3.0]) + 4.0 * unit_vectors(rng, 50)
    e = sphere_fit(samples)
    np.testing.assert_allclose(e.centre, [1, 2, 3], atol=1e-10)
    np.testing.assert_allclose(e.semi_axes, 4.0, atol=1e-10)


def test_ml_refinement_converges_from_a_poor_start():
    rng = np.random.default_rng(6)
    b, f = syn.random_distortion(rng)
    data = syn.synthetic_set(syn.full_rotations(rng, 3000), rng, b, f)
    e = ellipsoid_from_quadric(fit_quadric(data.mag))
    start_b = e.centre + np.array([3.0, -2.0, 2.0])
    start_g = e.soft_iron(B) * 1.05
    r = refine_maximum_likelihood(data.mag, B, start_b, start_g)
    assert r.converged
    assert np.linalg.norm(r.hard_iron - b) < 0.05
    np.testing.assert_allclose(r.soft_iron, r.soft_iron.T)


def test_polar_decomposition():
    rng = np.random.default_rng(7)
    r_true, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    r_true *= np.sign(np.linalg.det(r_true))
    g_true = np.array([[1.1, 0.05, 0.0], [0.05, 0.9, 0.02], [0.0, 0.02, 1.0]])
    r, g = polar(r_true @ g_true)
    np.testing.assert_allclose(r, r_true, atol=1e-12)
    np.testing.assert_allclose(g, g_true, atol=1e-12)


def test_coverage_bins():
    centres = sphere_bins(100)
    np.testing.assert_allclose(np.linalg.norm(centres, axis=1), 1.0)
    assert coverage(np.tile([0.0, 0.0, 1.0], (50, 1))) == pytest.approx(0.01)
    assert coverage(centres) == pytest.approx(1.0)
    assert coverage(np.empty((0, 3))) == 0.0


# --- the must-show figures on simulated truth --------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_full_rotation_meets_the_targets(seed):
    rng = np.random.default_rng(seed)
    b, f = syn.random_distortion(rng, 40.0, 0.2)
    data = syn.synthetic_set(syn.full_rotations(rng, 3000), rng, b, f, field_ut=B, noise_ut=0.3)
    cal = calibrate(data.mag, field=given_field(B), method="ml")
    error = hard_iron_error(cal, b)
    # expected radial residual: the raw noise seen through the true correction F⁻¹
    h_b = data.rotations_bn @ earth_field_enu(B, data.inclination_deg, 3.0)
    radial_gain = np.linalg.norm((h_b / B) @ np.linalg.inv(f), axis=1)
    expected_rms = 0.3 * float(np.sqrt(np.mean(radial_gain**2)))
    print(
        f"full rotation seed={seed}: hard-iron error {error:.4f} uT, residual RMS "
        f"{cal.quality['residual_rms']:.4f} uT, expected {expected_rms:.4f} uT"
    )
    assert error <= 0.05
    assert abs(cal.quality["residual_rms"] - expected_rms) <= 0.1 * expected_rms
    assert cal.quality["coverage"] > 0.95


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tilted_rotation_with_accelerometer_meets_the_target(seed):
    rng = np.random.default_rng(seed)
    b, f = syn.random_distortion(rng, 40.0, 0.2)
    data = syn.synthetic_set(syn.tilted_rotations(rng, 3000, 40.0), rng, b, f, noise_ut=0.3)
    check_tilted_set(data.mag, data.acc, b, f"tilts <= 40 deg seed={seed}")


def test_accelerometer_method_recovers_the_misalignment():
    rng = np.random.default_rng(11)
    b, _ = syn.random_distortion(rng)
    angle = np.radians(3.0)
    tilt = np.array(
        [[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]]
    )
    data = syn.synthetic_set(
        syn.tilted_rotations(rng, 3000, 40.0), rng, b, np.eye(3), misalignment=tilt
    )
    cal = calibrate(data.mag, data.acc, given_field(B), method="accel")
    residual = cal.misalignment @ tilt.T
    angle_error_deg = np.degrees(np.arccos(np.clip((np.trace(residual) - 1) / 2, -1, 1)))
    assert angle_error_deg < 0.3
    assert hard_iron_error(cal, b) <= 0.5


def test_robust_fit_resists_outliers():
    rng = np.random.default_rng(8)
    b, f = syn.random_distortion(rng)
    data = syn.synthetic_set(syn.full_rotations(rng, 3000), rng, b, f)
    mag = data.mag.copy()
    spoilt = rng.choice(len(mag), 150, replace=False)
    mag[spoilt] += rng.normal(0, 1, (150, 3)) * 60.0
    paper_centre = ellipsoid_from_quadric(paper_fit(mag)).centre
    robust = calibrate(mag, field=given_field(B), method="robust")
    assert hard_iron_error(robust, b) < 0.1
    assert np.linalg.norm(paper_centre - b) > 5 * hard_iron_error(robust, b)
    with pytest.raises(OutlierDominated):
        calibrate(mag, field=given_field(B), method="paper")
    subset = fit_on_subsets(mag)
    assert subset.inliers[spoilt].mean() < 0.2
    auto = calibrate(mag, field=given_field(B), method="auto")
    assert auto.method.startswith("robust") and hard_iron_error(auto, b) < 0.1


def test_without_field_normalises_to_the_mean_radius():
    rng = np.random.default_rng(9)
    samples = np.array([1.0, 0.0, -2.0]) + unit_vectors(rng, 500) * 2.0
    cal = calibrate(samples, method="paper")
    assert cal.field.magnitude == pytest.approx(2.0)
    assert "normalised" in cal.field.unit and cal.notes
    np.testing.assert_allclose(np.linalg.norm(cal.apply(samples), axis=1), 2.0, rtol=1e-9)


def test_calibration_dict_round_trip_and_bad_dicts():
    rng = np.random.default_rng(10)
    cal = calibrate(unit_vectors(rng, 300) * 40 + 5, field=given_field(40), method="ml")
    back = Calibration.from_dict(cal.as_dict())
    np.testing.assert_allclose(back.hard_iron, cal.hard_iron)
    np.testing.assert_allclose(back.soft_iron, cal.soft_iron)
    assert back.as_dict() == cal.as_dict()
    for bad in (
        {},
        {**cal.as_dict(), "hard_iron": [1, 2]},
        {**cal.as_dict(), "field": -1},
        {**cal.as_dict(), "soft_iron": [[float("nan")] * 3] * 3},
    ):
        with pytest.raises(ValueError):
            Calibration.from_dict(bad)


def test_malformed_sample_arrays_are_clear_errors():
    rng = np.random.default_rng(20)
    with pytest.raises(ValueError, match=r"must be \(n, 3\), got shape \(200, 2\)"):
        calibrate(rng.normal(size=(200, 2)))
    mag = unit_vectors(rng, 200) * 40
    with pytest.raises(ValueError, match=r"accelerometer shape \(199, 3\) differs"):
        calibrate(mag, np.ones((199, 3)))


def test_too_few_samples_at_rest_for_the_accelerometer_method():
    from common.calibration.inertial import MIN_STATIC, calibrate_with_gravity

    rng = np.random.default_rng(21)
    mag = unit_vectors(rng, 300) * 40
    moving = np.geomspace(0.2, 5.0, 300)[:, None] * unit_vectors(rng, 300) * 9.8  # never at rest
    with pytest.raises(ValueError, match=f"samples at rest, {MIN_STATIC} needed"):
        calibrate_with_gravity(mag, moving, 40.0, [(np.zeros(3), np.eye(3))])


def test_unknown_method_and_accel_without_accelerometer():
    rng = np.random.default_rng(12)
    samples = unit_vectors(rng, 300) * 40
    with pytest.raises(ValueError, match="unknown method"):
        calibrate(samples, method="magic")
    with pytest.raises(ValueError, match="accelerometer"):
        calibrate(samples, method="accel")


# --- field model -------------------------------------------------------------------------------


def test_igrf_field_plausible_values_and_signs():
    munich = igrf_field(48.14, 11.58, 520.0, dt.date(2026, 6, 1))
    assert munich.unit == "uT" and 45.0 < munich.magnitude < 52.0
    assert 60.0 < munich.inclination_deg < 68.0
    assert 0.0 < munich.declination_deg < 8.0
    sydney = igrf_field(-33.87, 151.21, 0.0, dt.date(2026, 6, 1))
    assert sydney.inclination_deg < -50.0  # field points up in the southern hemisphere
    for bad in ((91.0, 0.0, 0.0, dt.date(2026, 1, 1)), (0.0, 0.0, 0.0, dt.date(1800, 1, 1))):
        with pytest.raises(ValueError):
            igrf_field(*bad)
    with pytest.raises(ValueError):
        given_field(-3.0)


# --- every refusal reason ----------------------------------------------------------------------


def test_refuses_non_finite():
    rng = np.random.default_rng(13)
    samples = unit_vectors(rng, 500) * 40
    samples[17, 1] = np.nan
    with pytest.raises(NonFiniteSamples, match="index 17") as info:
        calibrate(samples)
    assert info.value.code == 10 and info.value.remedy


def test_refuses_too_few():
    rng = np.random.default_rng(14)
    with pytest.raises(TooFewSamples, match="20 samples") as info:
        calibrate(unit_vectors(rng, 20) * 40)
    assert "longer" in info.value.remedy


def test_refuses_planar_rotation_about_one_axis():
    rng = np.random.default_rng(15)
    b, f = syn.random_distortion(rng)
    data = syn.synthetic_set(syn.planar_rotations(rng, 2000), rng, b, f)
    with pytest.raises(PlanarSamples) as info:
        calibrate(data.mag, data.acc, given_field(B))
    assert "one axis" in str(info.value) and "tilt" in info.value.remedy


def test_refuses_outlier_dominated():
    rng = np.random.default_rng(16)
    with pytest.raises(OutlierDominated) as info:
        calibrate(rng.uniform(-40, 40, (2000, 3)), field=given_field(B))
    assert "iron" in info.value.remedy


def test_fit_gates_say_which_figure_failed():
    from common.calibration.gates import check_fit

    good = {"axis_ratio": 1.2, "coverage": 0.9, "outlier_fraction": 0.0}
    check_fit(good, True)
    with pytest.raises(NotAnEllipsoid, match="not a real ellipsoid"):
        check_fit(good, False)
    with pytest.raises(NotAnEllipsoid, match="axis ratio 12.0 > 10.0"):
        check_fit({**good, "axis_ratio": 12.0}, True)
    with pytest.raises(NotAnEllipsoid, match="axis ratio nan"):
        check_fit({**good, "axis_ratio": float("nan")}, True)
    with pytest.raises(NotAnEllipsoid, match="cover only 5 % of the fitted surface"):
        check_fit({**good, "coverage": 0.05}, True)
    with pytest.raises(OutlierDominated, match="30 % of samples off the field magnitude"):
        check_fit({**good, "outlier_fraction": 0.3}, True)


def test_refuses_non_ellipsoid():
    rng = np.random.default_rng(17)
    t, v = rng.uniform(0, 2 * np.pi, 2000), rng.uniform(-1.5, 1.5, 2000)
    hyperboloid = 30 * np.column_stack((np.cosh(v) * np.cos(t), np.cosh(v) * np.sin(t), np.sinh(v)))
    with pytest.raises(NotAnEllipsoid) as info:
        calibrate(hyperboloid)
    assert info.value.code == 14 and info.value.as_dict()["refused"] == "not_ellipsoid"


# --- real recordings ---------------------------------------------------------------------------


def _csv(path, skip):
    return np.loadtxt(path, delimiter=",", skiprows=skip)


@pytest.mark.data
def test_ckexplorer_spread_and_gravity_angle():
    data = _csv(shared_data_path("mag/ckexplorer_acc_mag_log.csv"), 1)
    acc, mag = data[:, :3], data[:, 3:]
    cal = calibrate(mag, acc, method="auto")
    q = cal.quality
    print(
        f"CK-Explorer: spread {q['magnitude_spread_percent']:.3f} %, gravity angle std "
        f"{q['gravity_angle_std_deg_raw']:.2f} -> {q['gravity_angle_std_deg']:.2f} deg"
    )
    assert q["magnitude_spread_percent"] <= 1.26
    assert q["gravity_angle_std_deg"] < 0.2 * q["gravity_angle_std_deg_raw"]


@pytest.mark.data
def test_qmc5883l_needs_the_k_search():
    mag = _csv(shared_data_path("mag/tomisuarez_qmc5883l_filtered_raw_data.csv"), 3)
    cal = calibrate(mag, method="paper")
    spread = cal.quality["magnitude_spread_percent"]
    e4 = ellipsoid_from_quadric(paper_fit(mag, k_search=False))
    r4 = np.linalg.norm((mag - e4.centre) @ e4.soft_iron(1.0).T, axis=1)
    spread4 = 100 * r4.std() / r4.mean()
    print(
        f"QMC5883L: spread k=4 {spread4:.3f} %, with k search {spread:.3f} % (k={cal.quality['k']})"
    )
    assert cal.quality["k"] > 4.0
    assert spread <= 2.81 < spread4
    assert calibrate(mag, method="ml").quality["magnitude_spread_percent"] <= 2.81


@pytest.mark.parametrize("seed", [0, 1])
def test_simulator_tilted_rotation_with_accelerometer(seed):
    """The same figure on the shared simulator's foot-like motion (accelerometer with motion)."""
    from common.sim import scenarios, sensors

    rng = np.random.default_rng(seed)
    b, f = sensors.random_distortion(rng, 40.0, 0.2)
    model = sensors.MagnetometerModel(
        hard_iron=b, soft_iron=f, field_ut=B, inclination_deg=64.0, noise_ut=0.3
    )
    data = sensors.simulate(
        scenarios.tilted_rotation(max_tilt_deg=40.0, rate_hz=50.0),
        sensors.ImuModel.mti_g710(),
        model,
        seed=seed,
    )
    assert len(data.mag) == 3000
    check_tilted_set(data.mag, data.acc, b, f"simulator tilts seed={seed}")


def test_auto_without_accelerometer_on_partial_rotations_keeps_the_constrained_fit():
    rng = np.random.default_rng(18)
    b, f = syn.random_distortion(rng)
    data = syn.synthetic_set(syn.tilted_rotations(rng, 3000, 40.0), rng, b, f)
    auto = calibrate(data.mag, field=given_field(B), method="auto")
    paper = calibrate(data.mag, field=given_field(B), method="paper")
    assert auto.method == "paper"
    np.testing.assert_allclose(auto.hard_iron, paper.hard_iron)
    assert any("accelerometer" in note for note in auto.notes)


def test_quality_is_strict_json():
    import json

    rng = np.random.default_rng(19)
    cal = calibrate(unit_vectors(rng, 300) * 40, field=given_field(40))
    cal.quality["condition_number"] = float("inf")
    text = json.dumps(cal.as_dict(), allow_nan=False)
    assert json.loads(text)["quality"]["condition_number"] is None


def test_quality_figures_by_hand():
    from common.calibration.quality import quality_report

    # four readings of magnitude 48, 52, 50, 60 against B = 50: errors -2, 2, 0, 10
    directions = np.eye(3)[[0, 1, 2, 0]]
    corrected = directions * np.array([48.0, 52.0, 50.0, 60.0])[:, None]
    raw = corrected + 1.0
    q = quality_report(raw, corrected, 50.0, "paper", 1.25)
    assert q["residual_rms"] == pytest.approx(np.sqrt((4 + 4 + 0 + 100) / 4))
    assert q["residual_rms_percent"] == pytest.approx(100 * np.sqrt(27) / 50)
    magnitudes = np.array([48.0, 52.0, 50.0, 60.0])
    assert q["magnitude_spread_percent"] == pytest.approx(100 * magnitudes.std() / 52.5)
    assert q["outlier_fraction"] == pytest.approx(0.25)  # only the 10 µT one is over 10 %
    assert q["coverage"] == pytest.approx(0.03)  # three directions, three bins
    assert q["sample_count"] == 4 and q["axis_ratio"] == 1.25 and q["method"] == "paper"

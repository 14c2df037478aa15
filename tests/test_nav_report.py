"""`magstep report nav`: the trajectory PNG with ZUPT-only, raw-mag, calibrated-mag tracks."""

from __future__ import annotations

import dataclasses
import json
import math
import re
import subprocess

import numpy as np
import pytest
from conftest import PROJECT_ROOT, magstep_command, shared_data_path

from common.calibration import calibrate, given_field
from common.ins.evaluation import motion_in_stance, track_scale
from common.ins.filter import NavParams
from common.ins.tuning import Walk, score_walk
from common.io.recording import read_imu_file
from common.io.truth import read_truth
from common.sim.scenarios import calibration_rotation, walk_rectangle
from common.sim.sensors import ImuModel, MagnetometerModel, simulate

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
INS = "INS/ZUPT alone (no magnetometer)"
RAW = "uncalibrated magnetometer (raw readings, no gate)"


def report(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        magstep_command("report", "nav", *args), cwd=PROJECT_ROOT, capture_output=True,
        text=True, timeout=240,
    )  # fmt: skip


def end_errors(stdout: str) -> dict[str, float]:
    found = re.findall(r"^(.+?)\s+distance .* end error ([0-9.]+) m", stdout, re.M)
    return {label.strip(): float(value) for label, value in found}


def test_report_with_distorted_magnetometer(tmp_path):
    model = MagnetometerModel(
        hard_iron=(25.0, -12.0, 8.0),
        soft_iron=((1.1, 0.05, 0.0), (0.05, 0.92, 0.03), (0.0, 0.03, 1.02)),
        field_ut=50.0, inclination_deg=60.0, noise_ut=0.3,
    )  # fmt: skip
    imu = dataclasses.replace(ImuModel.mti_g710(), gyro_bias_rad_s=(0, 0, math.radians(0.1)))
    rotation = simulate(calibration_rotation(rate_hz=100.0), imu, model, seed=3)
    fit = calibrate(rotation.mag, rotation.acc, field=given_field(50.0)).as_dict()
    fit.update(inclination_deg=60.0, declination_deg=0.0)
    (tmp_path / "cal.json").write_text(json.dumps(fit))
    truth = walk_rectangle(20.0, 10.0, laps=1, rate_hz=100.0)
    data = simulate(truth, imu, model, seed=4)
    np.savetxt(tmp_path / "walk.csv", np.column_stack([data.t, data.acc, data.gyr, data.mag]),
               delimiter=",", header="t,ax,ay,az,gx,gy,gz,mx,my,mz", comments="")  # fmt: skip
    np.savetxt(tmp_path / "walk.truth.csv", np.column_stack([truth.t, truth.position[:, :2]]),
               delimiter=",", header="t,x,y", comments="")  # fmt: skip
    out = tmp_path / "figures"
    result = report(str(tmp_path / "walk.csv"), "--calibration", str(tmp_path / "cal.json"),
                    "--out", str(out))  # fmt: skip
    assert result.returncode == 0, result.stderr
    png = out / "walk.nav.png"
    assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 20_000
    errors = end_errors(result.stdout)
    calibrated = "calibrated magnetometer (cal.json)"
    assert set(errors) == {INS, RAW, calibrated}
    assert errors[calibrated] < 0.3
    assert errors[RAW] > 5 * errors[calibrated]
    drawn = drawn_in(png)
    assert set(drawn["tracks"]) == set(errors) and drawn["truth"] == "track"
    assert drawn["tracks"][calibrated]["end_error_m"] == pytest.approx(errors[calibrated], abs=1e-3)


def drawn_in(png) -> dict:
    """What the report says it drew, from the PNG's Description text chunk."""
    from PIL import Image

    with Image.open(png) as image:
        return json.loads(image.text["Description"])


def test_report_on_real_walk_without_magnetometer(tmp_path):
    source = shared_data_path("foot/pyshoe-vicon-2017-11-22-11-22-03.csv")
    result = report(str(source), "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    png = tmp_path / f"{source.stem}.nav.png"
    assert png.read_bytes()[:8] == PNG_MAGIC
    assert "note: no magnetometer in the file: INS/ZUPT only" in result.stdout
    assert end_errors(result.stdout)[INS] < 0.15
    assert list(drawn_in(png)["tracks"]) == [INS]
    assert not list(source.parent.glob("*.nav.png")), "a report was written beside its input"


@pytest.mark.parametrize(
    "name", ["pyshoe-vicon-2017-11-22-11-22-03", "pyshoe-vicon-2018-02-22-10-10-29"]
)
def test_report_scores_a_vicon_walk_as_the_accuracy_bench_does(tmp_path, name):
    """ARMSE, end error, scale and motion inside stances in the report are the bench's figures
    for the walk (common.ins.tuning.score_walk), for an IMU z down and one z up at rest (the
    truth z-down in both)."""
    source = shared_data_path(f"foot/{name}.csv")
    result = report(str(source), "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    meta = json.loads(source.with_suffix(".json").read_text())
    truth = read_truth(source.with_suffix(".truth.csv"), required=True)
    walk = Walk.from_tables(name, read_imu_file(source), truth, meta)
    scored = score_walk(walk, NavParams())
    inside = (walk.truth_t >= scored["track"].t[0]) & (walk.truth_t <= scored["track"].t[-1])
    scale = track_scale(scored["aligned"], walk.truth_xy[inside])
    assert scale == pytest.approx(scored["scale"], abs=1e-9)
    moved = motion_in_stance(scored["track"].t, scored["track"].stance, walk.truth_t, walk.truth_xy)
    drawn = drawn_in(tmp_path / f"{name}.nav.png")["tracks"][INS]
    assert drawn["armse_m"] == pytest.approx(scored["armse_m"], abs=1e-9), "not the bench's ARMSE"
    assert drawn["end_error_m"] == pytest.approx(scored["end_error_m"], abs=1e-9)
    assert drawn["scale"] == pytest.approx(scale, abs=1e-9)
    assert drawn["moved_in_stances"] == pytest.approx(moved["fraction"], abs=1e-9)
    assert f"ARMSE {scored['armse_m']:.3f} m  scale {scale:.3f}" in result.stdout
    assert not list(source.parent.glob("*.nav.png")), "a report was written beside its input"


def static_walk_csv(tmp_path) -> str:
    """100 samples at rest with a magnetometer, as walk.csv in tmp_path."""
    walk = tmp_path / "walk.csv"
    rows = np.column_stack([np.arange(100) / 100.0, np.tile([0, 0, 9.81, 0, 0, 0, 1, 0, 0],
                                                            (100, 1))])  # fmt: skip
    np.savetxt(walk, rows, delimiter=",", header="t,ax,ay,az,gx,gy,gz,mx,my,mz", comments="")
    return str(walk)


def test_report_bad_inputs(tmp_path):
    missing = report(str(tmp_path / "none.csv"))
    assert missing.returncode != 0 and "no such file" in missing.stderr
    (tmp_path / "bad.json").write_text('{"hard_iron": [1, 2]}')
    bad = report(static_walk_csv(tmp_path), "--calibration", str(tmp_path / "bad.json"))
    assert bad.returncode != 0 and "not a usable calibration" in bad.stderr
    assert "Traceback" not in bad.stderr


@pytest.mark.parametrize(
    "truth, message",
    [
        (None, "no such file"),
        ("t,x,y\n0,0,0\n0.5,oops,0\n", "not a truth table t,x,y of numbers"),
        ("t,x\n0,0\n0.5,1\n", "a truth table needs at least 2 rows of t,x,y"),
        ("t,x,y\n0,0,0\n", "a truth table needs at least 2 rows of t,x,y"),
        ("t,x,y\n50,0,0\n60,1,1\n", "do not overlap the recording's"),
    ],
    ids=["missing", "not-numbers", "two-columns", "one-row", "no-overlap"],
)
def test_report_refuses_a_bad_truth_file_naming_it(tmp_path, truth, message):
    path = tmp_path / "given.truth.csv"
    if truth is not None:
        path.write_text(truth)
    out = tmp_path / "w"
    result = report(static_walk_csv(tmp_path), "--truth", str(path), "--out", str(out))
    assert result.returncode == 2, result.stdout
    assert "given.truth.csv" in result.stderr and message in result.stderr, result.stderr
    assert "Traceback" not in result.stderr
    assert not out.exists()


@pytest.mark.parametrize("text", ["{not json", "[1, 2]"], ids=["not-json", "not-an-object"])
def test_report_refuses_a_bad_recording_description_naming_it(tmp_path, text):
    walk = static_walk_csv(tmp_path)
    (tmp_path / "walk.json").write_text(text)
    result = report(walk, "--out", str(tmp_path / "w.png"))
    assert result.returncode == 2, result.stdout
    assert "walk.json" in result.stderr and "JSON description" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


def test_report_refuses_an_out_of_range_filter_flag(tmp_path):
    result = report(static_walk_csv(tmp_path), "--threshold", "0", "--out", str(tmp_path / "w.png"))
    assert result.returncode == 2, result.stdout
    assert "threshold must be a positive number, not 0.0" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr

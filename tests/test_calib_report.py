"""`magstep report calib`: the three PNGs are written, valid, and show something."""

from __future__ import annotations

import json
import subprocess

import numpy as np
from conftest import run_magstep

from common.calibration import synthetic as syn

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def run(*args: str) -> subprocess.CompletedProcess:
    return run_magstep(*args, timeout_s=180)


def sample_file(tmp_path, rotations="full") -> str:
    rng = np.random.default_rng(41)
    b, f = syn.random_distortion(rng)
    make = syn.full_rotations if rotations == "full" else syn.planar_rotations
    data = syn.synthetic_set(make(rng, 2000), rng, b, f)
    path = tmp_path / f"{rotations}.csv"
    rows = "\n".join(",".join(f"{v:.5f}" for v in row) for row in data.mag)
    path.write_text("mx,my,mz\n" + rows + "\n")
    return str(path)


def check_png(path) -> None:
    import matplotlib.image as mpimg

    assert path.read_bytes()[:8] == PNG_SIGNATURE
    image = mpimg.imread(path)
    assert image.shape[0] >= 300 and image.shape[1] >= 300
    gray = image[..., :3].mean(axis=2)
    assert gray.std() > 0.02  # not a blank canvas
    assert (gray < 0.5).mean() > 0.002  # some dark ink: points, lines, text


def test_report_writes_three_valid_pngs(tmp_path):
    out = tmp_path / "report"
    result = run("report", "calib", sample_file(tmp_path), "--out", str(out), "--field-ut", "50")
    assert result.returncode == 0, result.stderr
    names = sorted(p.name for p in out.iterdir())
    assert names == ["calib_ellipsoid.png", "calib_magnitude.png", "calib_sphere.png"]
    for path in out.iterdir():
        check_png(path)
    lines = result.stdout.splitlines()
    assert lines[0].startswith("drawing a fit on this file ("), lines[0]
    assert sorted(lines[1:]) == sorted(str(p) for p in out.iterdir())


def test_report_with_a_given_fit(tmp_path):
    """`--fit JSON` draws that fit, not one made on the file: a fit with its hard iron moved
    10 µT leaves |B| spread more than the file's own fit does."""
    samples = sample_file(tmp_path)
    fit = run("calib", "fit", samples, "--field-ut", "50", "--json")
    assert fit.returncode == 0, fit.stderr
    assert json.loads(fit.stdout)["unit"] == "uT"
    own = tmp_path / "own"
    mine = run("report", "calib", samples, "--field-ut", "50", "--out", str(own),
               "--store", str(tmp_path / "none"))  # fmt: skip
    assert mine.returncode == 0 and mine.stdout.startswith("drawing a fit on this file"), mine
    moved = json.loads(fit.stdout)
    moved["hard_iron"] = (np.asarray(moved["hard_iron"]) + [10.0, 0.0, 0.0]).tolist()
    fit_path = tmp_path / "fit.json"
    fit_path.write_text(json.dumps(moved))
    out = tmp_path / "given"
    result = run("report", "calib", samples, "--fit", str(fit_path), "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("drawing fit from fit.json"), result.stdout
    names = sorted(p.name for p in out.iterdir())
    assert names == ["calib_ellipsoid.png", "calib_magnitude.png", "calib_sphere.png"]
    for path in out.iterdir():
        check_png(path)
    drawn = drawn_in(out / "calib_magnitude.png")
    assert drawn["fit"] == "fit from fit.json"
    spreads = drawn["spread_percent"], drawn_in(own / "calib_magnitude.png")["spread_percent"]
    print("spread of |B| with the moved fit, with the file's own fit (%):", spreads)
    assert spreads[0] > 3 * spreads[1]


def test_report_of_a_refused_set_and_a_bad_fit_file(tmp_path):
    out = tmp_path / "none"
    refused = run("report", "calib", sample_file(tmp_path, "planar"), "--out", str(out))
    assert refused.returncode == 12 and "one axis" in refused.stderr
    assert not out.exists()
    bad = tmp_path / "bad.json"
    bad.write_text('{"hard_iron": "x"}')
    broken = run("report", "calib", sample_file(tmp_path), "--fit", str(bad), "--out", str(out))
    assert broken.returncode == 2 and "not a calibration" in broken.stderr


def test_report_of_missing_files(tmp_path):
    out = tmp_path / "none"
    absent = run("report", "calib", str(tmp_path / "absent.csv"), "--out", str(out))
    assert absent.returncode == 2 and "no such file" in absent.stderr
    no_fit = tmp_path / "absent.json"
    missing_fit = run(
        "report", "calib", sample_file(tmp_path), "--fit", str(no_fit), "--out", str(out)
    )
    assert missing_fit.returncode == 2 and "absent.json" in missing_fit.stderr
    assert not out.exists()


def drawn_in(png) -> dict:
    from PIL import Image

    with Image.open(png) as image:
        return json.loads(image.text["Description"])


def test_an_elongated_ellipsoid_is_drawn_elongated_on_equal_axes(tmp_path):
    from conftest import shared_data_path

    qmc = shared_data_path("mag/tomisuarez_qmc5883l_filtered_raw_data.csv")
    out = tmp_path / "qmc"
    result = run("report", "calib", str(qmc), "--out", str(out), "--store", str(tmp_path / "none"))
    assert result.returncode == 0, result.stderr
    raw, corrected = drawn_in(out / "calib_ellipsoid.png"), drawn_in(out / "calib_sphere.png")
    for drawn in (raw, corrected):
        spans = np.diff(np.array(drawn["axis_limits"]), axis=1).ravel()
        assert np.allclose(spans, spans[0])
    raw_ratio = max(raw["points_extent"]) / min(raw["points_extent"])
    corrected_ratio = max(corrected["points_extent"]) / min(corrected["points_extent"])
    print(f"QMC5883L extent ratio raw {raw_ratio:.2f}, corrected {corrected_ratio:.2f}")
    assert raw_ratio > 1.8 and corrected_ratio < 1.15


def test_the_stored_active_fit_is_drawn_by_default(tmp_path):
    from common.calibration import Calibration
    from services.calibration.store import CalibrationStore

    samples = sample_file(tmp_path)
    fitted = json.loads(run("calib", "fit", samples, "--field-ut", "50", "--json").stdout)
    store = tmp_path / "cal.sqlite"
    with CalibrationStore(store) as fits:
        fits.add("footL", Calibration.from_dict(fitted), "test")
        fits.add("footL", Calibration.from_dict(fitted), "test", activate=False)
    out = tmp_path / "stored"
    result = run("report", "calib", samples, "--dev", "footL", "--store", str(store),
                 "--out", str(out))  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("drawing stored active version 1 of footL")
    assert drawn_in(out / "calib_magnitude.png")["fit"] == "stored active version 1 of footL"
    second = run("report", "calib", samples, "--dev", "footL", "--store", str(store),
                 "--version", "2", "--out", str(out))  # fmt: skip
    assert second.stdout.startswith("drawing stored version 2 of footL"), second.stderr
    missing = run("report", "calib", samples, "--dev", "footL", "--store", str(store),
                  "--version", "9", "--out", str(out))  # fmt: skip
    assert missing.returncode == 2 and "no version 9 of device footL" in missing.stderr

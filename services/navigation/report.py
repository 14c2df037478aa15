"""`magstep report nav FILE`: the trajectory figure (after Cui et al., figure 9).

Tracks of the same walk, each labelled with exactly what it used:

- INS/ZUPT alone (no magnetometer);
- the uncalibrated magnetometer: the raw readings (mag/raw of a recording, mx,my,mz of a CSV),
  no gate, as the paper does;
- the calibrated magnetometer: the raw readings under a calibration JSON when one is given;
  else, in a recording, under the calibration that was active at each moment (mag/corrected,
  with its versions), and for samples recorded before any fit, a fit on the walk's own raw
  readings, said as such; else a fit on the walk, said as such; gated;
- the truth when known (NAME.truth.csv, rigidly aligned onto the INS track, or the start point of
  a closed loop).

Prints one line per track with its end point and error figures; anything that could not be drawn
is said on the terminal, not in the figure. The PNG goes into ``--out`` (a folder, default
``magstep-report``) as ``NAME.nav.png`` and carries what it drew as JSON in its Description.
"""

from __future__ import annotations

import json
import pathlib
import sys
from dataclasses import dataclass

import numpy as np

from common.calibration import Calibration, CalibrationRefused, calibrate
from common.ins.evaluation import motion_in_stance, rigid_align_2d, track_errors
from common.ins.filter import NavParams, NavTrack, navigate
from common.io.recording import InputError, read_streams
from common.io.streams import ImuRecording, SensorStreams, by_counter, imu_view
from common.io.truth import read_truth, truth_is_z_down

DEFAULT_OUT = "magstep-report"
INS_ALONE = "INS/ZUPT alone (no magnetometer)"
UNCALIBRATED = "uncalibrated magnetometer (raw readings, no gate)"


@dataclass
class MagTrackInput:
    """Magnetometer readings for one track, the filter parameters for it, and its label."""

    mag: np.ndarray
    params: NavParams
    label: str


def _field_params(cal: Calibration) -> dict:
    field = {"field_ut": float(cal.field.magnitude)}
    if cal.field.inclination_deg is not None:
        field["inclination_deg"] = float(cal.field.inclination_deg)
        field["declination_deg"] = float(cal.field.declination_deg or 0.0)
    return field


def _load_calibration(path: str) -> Calibration:
    try:
        data = json.loads(pathlib.Path(path).read_text())
        if isinstance(data, list):
            data = data[-1]
        return Calibration.from_dict(data)
    except (OSError, ValueError, TypeError, AttributeError) as exc:
        raise InputError(f"{path}: not a usable calibration ({exc})") from exc


def calibrated_input(
    streams: SensorStreams,
    recording: ImuRecording,
    base: NavParams,
    calibration: str | None,
    notes: list[str],
) -> MagTrackInput | None:
    """The calibrated track's readings and label (module docstring), or None with a note why."""
    raw = recording.mag
    if calibration:
        cal = _load_calibration(calibration)
        return MagTrackInput(
            cal.apply(raw),
            base.with_(mag=True, **_field_params(cal)),
            f"calibrated magnetometer ({pathlib.Path(calibration).name})",
        )
    corrected = streams.mag_corrected
    if corrected is not None and len(corrected):
        imu = streams.imu
        assert imu is not None
        mag = by_counter(corrected, "field", imu.counter)
        versions = by_counter(corrected, "version", imu.counter)
        used = sorted({int(v) for v in versions[np.isfinite(versions)] if v >= 0})
        label = (
            "magnetometer under the calibration active when recorded "
            f"(version{'s' if len(used) > 1 else ''} {', '.join(map(str, used))})"
        )
        missing = ~np.isfinite(mag).all(axis=1) & np.isfinite(raw).all(axis=1)
        if missing.any():
            try:
                walk_fit = calibrate(raw[np.isfinite(raw).all(axis=1)], None)
                mag[missing] = walk_fit.apply(raw[missing])
                label += f", before the first fit a fit on this walk ({walk_fit.method})"
            except CalibrationRefused as exc:
                notes.append(
                    f"{missing.sum()} samples recorded before the first fit have no "
                    f"magnetometer: a fit on the walk was refused ({exc.reason})"
                )
        field = {"field_ut": None} if streams.mag_corrected_unit != "uT" else {}
        return MagTrackInput(mag, base.with_(mag=True, **field), label)
    good = np.isfinite(raw).all(axis=1)
    try:
        walk_fit = calibrate(raw[good], None)
    except CalibrationRefused as exc:
        notes.append(f"no calibrated-magnetometer track: a fit on this walk was refused: {exc}")
        return None
    return MagTrackInput(
        walk_fit.apply(raw),
        base.with_(mag=True, **_field_params(walk_fit)),
        f"calibrated magnetometer (a fit on this walk, {walk_fit.method})",
    )


def tracks_of(
    streams: SensorStreams, base: NavParams, calibration: str | None, notes: list[str]
) -> list[tuple[str, NavTrack]]:
    """Every track the report draws, labelled."""
    recording = imu_view(streams, prefer_corrected=False)
    t, acc, gyr = recording.t, recording.acc, recording.gyr
    tracks = [(INS_ALONE, navigate(t, acc, gyr, None, base))]
    if recording.mag is None:
        notes.append("no magnetometer in the file: INS/ZUPT only")
        return tracks
    uncalibrated = base.with_(mag=True, mag_gate=False, field_ut=None)
    tracks.append((UNCALIBRATED, navigate(t, acc, gyr, recording.mag, uncalibrated)))
    calibrated = calibrated_input(streams, recording, base, calibration, notes)
    if calibrated is not None:
        tracks.append((calibrated.label, navigate(t, acc, gyr, calibrated.mag, calibrated.params)))
    return tracks


def _read_meta(path: pathlib.Path) -> dict:
    """The recording's JSON description next to it (axes, kind of truth), or {} when absent."""
    if not path.is_file():
        return {}
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a JSON description of the recording ({exc})") from exc
    if not isinstance(meta, dict):
        raise InputError(f"{path}: a JSON description must be an object, not {type(meta).__name__}")
    return meta


def write_report(
    file: str,
    base: NavParams,
    *,
    out: str | None = None,
    truth_file: str | None = None,
    calibration: str | None = None,
    acc_unit: str = "m/s2",
    gyro_unit: str = "rad/s",
    device: str | None = None,
) -> int:
    """Plot the tracks of ``file`` into the folder ``out``; the exit status."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    notes: list[str] = []
    source = pathlib.Path(file)
    try:
        streams = read_streams(file, device, acc_unit, gyro_unit)
        tracks = tracks_of(streams, base, calibration, notes)
        truth_path = pathlib.Path(truth_file) if truth_file else source.with_suffix(".truth.csv")
        truth = read_truth(truth_path, required=bool(truth_file))
        meta = _read_meta(source.with_suffix(".json"))
        reference = tracks[0][1]
        if truth is not None:
            inside = (truth[:, 0] >= reference.t[0]) & (truth[:, 0] <= reference.t[-1])
            if inside.sum() < 2:
                raise InputError(
                    f"{truth_path}: truth times {truth[0, 0]:.3f}..{truth[-1, 0]:.3f} s do not "
                    f"overlap the recording's {reference.t[0]:.3f}..{reference.t[-1]:.3f} s"
                )
        out_dir = pathlib.Path(out or DEFAULT_OUT)
        out_dir.mkdir(parents=True, exist_ok=True)
    except (InputError, ValueError, OSError) as exc:
        print(f"magstep report nav: {exc}", file=sys.stderr)
        return 2
    z_down = truth_is_z_down(meta)
    drawn: dict = {"file": str(source), "tracks": {}, "truth": None}
    fig, ax = plt.subplots(figsize=(8, 7))
    if truth is not None:
        xy = truth[:, 1:3] * (np.array([1.0, -1.0]) if z_down else 1.0)
        est = np.column_stack(
            [np.interp(truth[inside, 0], reference.t, reference.position[:, i]) for i in (0, 1)]
        )
        R, _, b = rigid_align_2d(xy[inside], est)
        aligned = xy @ R.T + b
        ax.plot(aligned[:, 0], aligned[:, 1], "k-", lw=2.5, alpha=0.5, label="truth")
        drawn["truth"] = "track"
    elif meta.get("truth") == "closed_loop":
        ax.plot([0], [0], "k*", ms=14, label="truth: ends at the start")
        drawn["truth"] = "closed_loop"
    for label, track in tracks:
        end = track.position[-1, :2]
        line = f"{label:64s} distance {track.path_length_m:7.2f} m  end ({end[0]:.2f}, "
        line += f"{end[1]:.2f}) m  mag used {track.counters['mag_used']}"
        entry = {"end_m": end.tolist(), "mag_used": int(track.counters["mag_used"])}
        if truth is not None:
            err = track_errors(track.t, track.position[:, :2], truth[:, 0], truth[:, 1:3], z_down)
            scale = err["scale"]
            moved = motion_in_stance(track.t, track.stance, truth[:, 0], xy)["fraction"]
            line += (f"  end error {err['end_error_m']:.3f} m  RMSE {err['rmse_m']:.3f} m  "
                     f"ARMSE {err['armse_m']:.3f} m  scale {scale:.3f}  "
                     f"moved in stances {100 * moved:.1f} % of the path")  # fmt: skip
            entry.update(end_error_m=float(err["end_error_m"]), armse_m=float(err["armse_m"]),
                         scale=scale if np.isfinite(scale) else None,
                         moved_in_stances=moved)  # fmt: skip
        print(line)
        drawn["tracks"][label] = entry
        ax.plot(track.position[:, 0], track.position[:, 1], lw=1.2, label=label)
    ax.plot([0], [0], "ko", ms=5)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(source.name, fontsize=9)
    out_path = out_dir / f"{source.stem}.nav.png"
    try:
        fig.savefig(
            out_path, dpi=120, bbox_inches="tight", metadata={"Description": json.dumps(drawn)}
        )
    except OSError as exc:
        print(f"magstep report nav: cannot write {out_path}: {exc}", file=sys.stderr)
        return 2
    finally:
        plt.close(fig)
    for note in notes:
        print(f"note: {note}")
    print(f"wrote {out_path}")
    return 0

"""`magstep navigate FILE|serve` and `magstep report nav FILE`."""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

from common.ins.filter import NavParams, navigate
from common.ins.params_file import params_from_toml, params_to_toml
from common.ins.smoother import smooth_track
from common.io.recording import InputError, read_imu_file
from services.arguments import (
    add_limit_arguments,
    add_service_arguments,
    bus_settings,
    limits_from_args,
    positive,
)
from services.navigation import service
from services.navigation.files import write_track_csv
from services.navigation.kernel_cache import warm_up
from services.navigation.report import DEFAULT_OUT, write_report

FILTER_EPILOG = """\
the filter and its defaults (one set for files and for `navigate serve`, never tuned per file):
  a 15-state error-state Kalman filter (position, velocity, attitude, accelerometer and gyroscope
  biases) with zero-velocity updates at stance (0.007 m/s); stance from the SHOE statistic over
  28 ms against a gait-adaptive threshold, 0.15 x floor^0.5 x peak^0.5 between the last stance's
  level (memory 0.15 s) and the last swing's (0.5 s); the first 30 ms of each stance are held
  off (the landing), unless within them the statistic falls under 0.05 x the threshold, which
  makes the stance start at once (stance_hold "quiet_onset"; the filter's stance-corrected
  output comes 30 ms less a sample after the detector's, the live pose at once; NavParams in
  common/ins/filter.py). The defaults were chosen by leave-one-day-out cross-validation over the
  25 PyShoe VICON walks, preferring among the candidates within 5 % of the best those that keep
  the OpenShoe and NGIMU closed loops no worse than before (common/ins/tuning.py); the held-out
  figures beside PyShoe's per-walk optimum and the loops are in README.md, "Accuracy on real
  recordings", and printed by bench/bench_ins_accuracy.py. The result of `navigate FILE` is
  causal, sample for sample what the live service publishes; with --smooth the positions are
  smoothed offline (Rauch-Tung-Striebel over the same filter and detector), and the output says
  so.
"""


def add_filter_arguments(parser: argparse.ArgumentParser) -> None:
    """Input units and filter options, shared by the offline and live navigator and the report
    (the defaults serve every recording)."""
    parser.add_argument("--acc-unit", choices=("m/s2", "g"), default="m/s2")
    parser.add_argument("--gyro-unit", choices=("rad/s", "deg/s"), default="rad/s")
    group = parser.add_argument_group("filter")
    group.add_argument(
        "--params",
        metavar="FILE.toml",
        help="filter, detector and gate parameters (write the defaults with --print-params); "
        "the flags below override it",
    )
    group.add_argument("--detector", choices=("shoe", "angular_rate", "moving_variance"))
    group.add_argument(
        "--threshold",
        type=float,
        help="stance threshold: the floor of the gait-adaptive one, or with --fixed-threshold "
        "the only one (default 1e4, on the SHOE scale)",
    )
    group.add_argument("--fixed-threshold", action="store_true", help="no gait-adaptive threshold")
    group.add_argument("--field-ut", type=float, help="expected field magnitude (mag units)")
    group.add_argument("--inclination-deg", type=float)
    group.add_argument("--declination-deg", type=float)
    group.add_argument("--no-mag-gate", action="store_true", help="use every stance's field")


def params_from_args(args: argparse.Namespace, mag: bool) -> NavParams:
    """The filter parameters: the --params file (or the defaults), then the flags given, with
    or without mag; ValueError naming a file entry or flag value the filter cannot take."""
    params = NavParams()
    if args.params:
        try:
            text = pathlib.Path(args.params).read_text(encoding="utf-8")
        except OSError as exc:
            raise ValueError(f"--params {args.params}: {exc.strerror or exc}") from None
        params = params_from_toml(text, args.params)
    flags = {
        "detector": args.detector,
        "field_ut": args.field_ut,
        "inclination_deg": args.inclination_deg,
        "declination_deg": args.declination_deg,
        "threshold": args.threshold,
    }
    params = params.with_(mag=mag, **{k: v for k, v in flags.items() if v is not None})
    if args.no_mag_gate:
        params = params.with_(mag_gate=False)
    if args.fixed_threshold:
        params = params.with_(auto_threshold=False)
    params.to_array()
    return params


def _print_params(args: argparse.Namespace, mag: bool, command: str) -> int:
    try:
        print(params_to_toml(params_from_args(args, mag=mag)), end="")
    except ValueError as exc:
        print(f"magstep {command}: {exc}", file=sys.stderr)
        return 2
    return 0


def _navigate_file(args: argparse.Namespace) -> int:
    try:
        recording = read_imu_file(args.file, acc_unit=args.acc_unit, gyro_unit=args.gyro_unit)
    except InputError as exc:
        print(f"magstep navigate: {exc}", file=sys.stderr)
        return 2
    if args.mag and recording.mag is None:
        print(f"magstep navigate: {args.file}: --mag needs columns mx,my,mz", file=sys.stderr)
        return 2
    if args.smooth and args.mag:
        print("magstep navigate: --smooth does not take --mag (no heading updates in the smoother)",
              file=sys.stderr)  # fmt: skip
        return 2
    try:
        params = params_from_args(args, mag=args.mag)
    except ValueError as exc:
        print(f"magstep navigate: {exc}", file=sys.stderr)
        return 2
    warm_up(lambda text: print(f"magstep navigate: {text}", file=sys.stderr, flush=True))
    track = navigate(
        recording.t, recording.acc, recording.gyr, recording.mag if args.mag else None, params
    )
    if len(track.t) == 0:
        print(f"magstep navigate: {args.file}: no usable samples", file=sys.stderr)
        return 2
    smoothing = "none (causal, as live)"
    if args.smooth:
        try:
            track = smooth_track(track, recording.t, recording.acc, recording.gyr, params)
        except ValueError as exc:
            print(f"magstep navigate: {args.file}: {exc}", file=sys.stderr)
            return 2
        smoothing = "RTS smoothed positions (offline; velocities and attitude causal)"
    summary = {"file": recording.source, **track.summary(), "smoothing": smoothing}
    if not all(np.isfinite(v) for v in (*summary["end_point_m"], summary["distance_walked_m"])):
        print(
            f"magstep navigate: {args.file}: the track diverged (non-finite position); "
            "the inputs are not a foot-mounted walk in the units given",
            file=sys.stderr,
        )
        return 2
    if args.out:
        try:
            write_track_csv(args.out, track)
        except OSError as exc:
            print(f"magstep navigate: cannot write {args.out}: {exc}", file=sys.stderr)
            return 2
        summary["track_csv"] = str(args.out)
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        end = summary["end_point_m"]
        print(f"file               {summary['file']}")
        print(f"samples            {summary['samples']} over {summary['duration_s']:.1f} s")
        print(f"distance walked    {summary['distance_walked_m']:.2f} m")
        print(f"end point          x={end[0]:.3f} y={end[1]:.3f} z={end[2]:.3f} m")
        print(f"end from start     {summary['end_distance_from_start_m']:.3f} m (horizontal)")
        print(f"steps              {summary['steps']}")
        print(f"mounting           {summary['mounting']}")
        print(f"filter             {summary['smoothing']}")
        skipped = ("file", "samples", "duration_s", "distance_walked_m", "end_point_m", "steps")
        skipped += ("end_distance_from_start_m", "mounting", "smoothing")
        others = {k: v for k, v in summary.items() if k not in skipped}
        print("counters           " + " ".join(f"{k}={v}" for k, v in others.items()))
    return 0


def _navigate(args: argparse.Namespace) -> int:
    if args.print_params:
        return _print_params(args, args.mag or args.file == "serve", "navigate")
    if args.file is None:
        print("magstep navigate: give FILE or serve (or --print-params)", file=sys.stderr)
        return 2
    if args.file == "serve":
        return _serve(args)
    return _navigate_file(args)


def _serve(args: argparse.Namespace) -> int:
    """`magstep navigate serve`: the live navigation service."""
    try:
        params = params_from_args(args, mag=True)
    except ValueError as exc:
        print(f"magstep navigate serve: {exc}", file=sys.stderr)
        return 2
    navigation = service.NavigationService(
        params,
        bus_settings(args),
        instance=args.instance,
        max_rate_hz=args.max_rate_hz,
        restart_gap_s=args.restart_gap_s,
        limits=limits_from_args(args),
    )
    return navigation.run()


def add_serve_arguments(parser: argparse.ArgumentParser) -> None:
    """Bus, instance and limit flags of the live navigator."""
    add_service_arguments(parser)
    add_limit_arguments(parser)
    parser.add_argument(
        "--max-rate-hz",
        type=positive(float),
        default=service.MAX_POSE_RATE_HZ,
        help="pose rate limit",
    )
    parser.add_argument(
        "--restart-gap-s",
        type=positive(float),
        default=service.RESTART_GAP_S,
        help="restart after this gap",
    )


def _report_nav(args: argparse.Namespace) -> int:
    try:
        base = params_from_args(args, mag=False)
    except ValueError as exc:
        print(f"magstep report nav: {exc}", file=sys.stderr)
        return 2
    return write_report(
        args.file,
        base,
        out=args.out,
        truth_file=args.truth,
        calibration=args.calibration,
        acc_unit=args.acc_unit,
        gyro_unit=args.gyro_unit,
        device=args.dev,
    )


def register(commands: argparse._SubParsersAction, reports: argparse._SubParsersAction) -> None:
    """Add `navigate` to `magstep` and `nav` to `magstep report`."""
    nav = commands.add_parser(
        "navigate",
        help="foot-mounted INS on a recording (FILE) or live on the bus (serve)",
        description="magstep navigate FILE [--mag] [--out TRACK.csv] [--json], "
        "or magstep navigate serve [bus options]",
        epilog=FILTER_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    nav.add_argument(
        "file",
        nargs="?",
        metavar="FILE|serve",
        help="foot CSV t,ax,ay,az,gx,gy,gz[,mx,my,mz], MT byte log or MCAP recording",
    )
    nav.add_argument("--mag", action="store_true", help="magnetometer heading updates")
    nav.add_argument(
        "--print-params",
        action="store_true",
        help="print the parameters in effect (defaults, --params file, flags) as TOML and exit",
    )
    nav.add_argument(
        "--smooth",
        action="store_true",
        help="offline: RTS smoothing of the positions over the same filter (NumPy, a few "
        "thousand samples/s; not with --mag)",
    )
    nav.add_argument("--out", metavar="TRACK.csv", help="write the track")
    nav.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_filter_arguments(nav)
    add_serve_arguments(nav)
    nav.set_defaults(func=_navigate)

    rep = reports.add_parser("nav", help="trajectory PNG: ZUPT only, raw and calibrated mag, truth")
    rep.add_argument(
        "file", metavar="FILE", help="foot CSV (mx,my,mz for the mag tracks), MT log or MCAP"
    )
    rep.add_argument(
        "--out",
        metavar="DIR",
        default=DEFAULT_OUT,
        help=f"folder for NAME.nav.png (default {DEFAULT_OUT}/; never beside the input)",
    )
    rep.add_argument("--dev", help="device in a recording with several")
    rep.add_argument("--truth", metavar="CSV", help="truth t,x,y (default NAME.truth.csv)")
    rep.add_argument("--calibration", metavar="JSON", help="a fit from `magstep calib fit --json`")
    add_filter_arguments(rep)
    rep.set_defaults(func=_report_nav)

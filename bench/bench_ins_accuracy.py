"""Accuracy of navigation on every walk in ../shared/data/foot, and how the defaults were chosen.

VICON walks and closed loops: every candidate of common.ins.tuning runs on every VICON walk and
every closed loop (OpenShoe, NGIMU; printed per candidate); the loops' limits are the lesser end
of the two earlier default sets in the same run. Leave one recording day out: the candidate with
the least mean ARMSE on the other days, among those within GUARD_TOLERANCE of it that keep every
loop within its limit, is scored on the held-out day, causal (what `magstep navigate` and the live
service compute) and, offline, with RTS smoothing over the same filter (common.ins.smoother);
beside it the same choice without the loop guard. Printed per walk: the held-out ARMSE and end
error beside `pyshoe_optimal_armse_m` (PyShoe's best detector and threshold, tuned on that very
walk), then the medians against the targets. Alternatives in the same run, each over all walks:
the shipped defaults (the same choice made on all days), the earlier defaults (the second of them,
with the trailing stance hold, is not among the loop limits), a fixed SHOE threshold; per walk
with the shipped defaults, the track's scale against the truth and how far the truth moved
inside the filter's stances (where the steps fall short). Closed loops
and a simulated 200 m walk (seed 1, and the mean over seeds 1-8) with the shipped and the earlier
defaults; where the shipped stance hold and the trailing one differ on the real recordings.
`--quick` scores the default and alternative sets only.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from common.ins.evaluation import motion_in_stance, track_errors  # noqa: E402
from common.ins.filter import NavParams, navigate  # noqa: E402
from common.ins.smoother import navigate_smoothed  # noqa: E402
from common.ins.tuning import (  # noqa: E402
    EARLIER_DEFAULTS,
    GUARD_TOLERANCE,
    candidates,
    choose,
    cross_validate,
    guard_excess,
    held_out,
    loop_limits_m,
    objective,
    score_candidates,
    score_loops,
    score_walk,
)
from common.io.foot_walks import closed_loops, tracked_walks  # noqa: E402
from common.sim.scenarios import walk_rectangle  # noqa: E402
from common.sim.sensors import ImuModel, MagnetometerModel, simulate  # noqa: E402

FOOT = ROOT.parent / "shared" / "data" / "foot"
SECOND = {
    "second cross-validated defaults (trailing hold)": {
        "auto_alpha": 0.5, "auto_factor": 0.15, "auto_memory_s": 0.15, "auto_peak_memory_s": 0.5,
        "window_s": 0.03, "zupt_std_m_s": 0.007, "min_stance_s": 0.03, "stance_hold": "trailing",
    },
}  # fmt: skip
EARLIER = {
    label: NavParams().with_(**change) for label, change in {**SECOND, **EARLIER_DEFAULTS}.items()
}
ALTERNATIVES = {
    "shipped defaults": NavParams(),
    **EARLIER,
    "fixed SHOE threshold 1e5": NavParams(auto_threshold=False, threshold=1e5),
}
LOOP_LIMITS = {"openshoe": 0.004, "ngimu": 0.005}
SIM_SEEDS = range(1, 9)
TARGET_RATIO = 1.3
TARGET_MAX_M = 0.20
TARGET_END_M = 0.06


def simulated(params: NavParams, seeds=(1,)) -> tuple[float, float]:
    """Mean end error (m) on a simulated 200 m rectangle over the seeds, without and with
    magnetometer updates."""
    trajectory = walk_rectangle(30.0, 20.0, laps=2, rate_hz=100.0)
    imu = ImuModel.mti_g710()
    field = {"field_ut": 50.0, "inclination_deg": 60.0}
    ends = []
    for seed in seeds:
        data = simulate(trajectory, imu, MagnetometerModel(noise_ut=0.3, **field), seed=seed)
        for mag in (None, data.mag):
            p = params.with_(mag=mag is not None, **field)
            track = navigate(data.t, data.acc, data.gyr, mag, p)
            ends.append(np.linalg.norm(track.position[-1, :2] - trajectory.position[-1, :2]))
    no_mag, with_mag = np.reshape(ends, (-1, 2)).mean(axis=0)
    return float(no_mag), float(with_mag)


def candidate_table(changes, scores, loop_scores, excess, loops) -> None:
    """Every candidate on all walks (not held out), on the loops (what the guard sees) and on
    the simulated 200 m walk (seed 1; not in the guard)."""
    print("\n== every candidate: all-walk ARMSE (not held out), loop ends (m), excess = the "
          "worst loop end over its limit, simulated 200 m end without / with magnetometer "
          "(m)")  # fmt: skip
    heads = " | ".join(loop.name for loop in loops)
    print(f"| # | change | mean ARMSE | median ARMSE | worst | {heads} | excess | simulated |")
    print("|---|---|---|---|---|" + "---|" * len(loops) + "---|---|")
    for i, change in enumerate(changes):
        armse = scores[i, :, 0]
        ends = " | ".join(f"{end:.3f}" for end in loop_scores[i, :, 1])
        text = ", ".join(f"{k}={v}" for k, v in change.items())
        sim = simulated(NavParams().with_(**change))
        print(f"| {i} | {text} | {objective(armse):.4f} | {np.median(armse):.4f} | "
              f"{armse.max():.3f} | {ends} | {excess[i]:.3f} | "
              f"{sim[0]:.3f} / {sim[1]:.3f} |")  # fmt: skip


def onsets(stance: np.ndarray) -> int:
    return int(np.count_nonzero(stance[1:] & ~stance[:-1]))


def hold_against_trailing(recordings) -> None:
    """Where the shipped hold and the trailing hold differ, with the shipped detector: stances
    started before the trailing hold's 30 ms (of all the stances) and stance samples that differ,
    per recording and in all."""
    shipped = NavParams()
    trailing = shipped.with_(stance_hold="trailing")
    print(f"\n== stance hold {shipped.stance_hold!r} against 'trailing', same detector: stances "
          "started early / stances, stance samples that differ / stance samples")  # fmt: skip
    early = total = differ = samples = 0
    for name, t, acc, gyr in recordings:
        held = navigate(t, acc, gyr, None, shipped).stance
        trailed = navigate(t, acc, gyr, None, trailing).stance
        counts = onsets(held & ~trailed), onsets(held), np.count_nonzero(held != trailed)
        early, total, differ = early + counts[0], total + counts[1], differ + counts[2]
        samples += np.count_nonzero(held)
        if counts[2]:
            print(f"{name}: {counts[0]} / {counts[1]}, {counts[2]} / {np.count_nonzero(held)}")
    print(f"all: {early} / {total} stances, {differ} / {samples} stance samples")


def medians(armse: np.ndarray, ends: np.ndarray, reference: np.ndarray) -> str:
    med, worst, end = float(np.median(armse)), float(np.max(armse)), float(np.median(ends))
    ref = float(np.median(reference))
    verdict = [
        f"median ARMSE {med:.4f} m = {med / ref:.2f} × the per-walk optimum's median {ref:.4f} m "
        f"({'met' if med <= TARGET_RATIO * ref else 'NOT met'}: ≤ {TARGET_RATIO})",
        f"worst ARMSE {worst:.3f} m ({'met' if worst <= TARGET_MAX_M else 'NOT met'}: every walk "
        f"≤ {TARGET_MAX_M} m; {int(np.sum(armse > TARGET_MAX_M))} over)",
        f"median end error {end:.4f} m ({'met' if end <= TARGET_END_M else 'NOT met'}: "
        f"≤ {TARGET_END_M} m)",
    ]
    return "\n".join(verdict)


def offline(walks, folds, causal, changes, reference) -> None:
    """Held-out figures of RTS smoothing over the same filter, beside the causal ones."""
    start = time.perf_counter()
    smoothed = np.empty_like(causal)
    for fold in folds:
        params = NavParams().with_(**changes[fold.chosen])
        for i in fold.held_out:
            walk = walks[i]
            rows, positions = navigate_smoothed(walk.t, walk.acc, walk.gyr, params)
            errors = track_errors(rows[:, 0], positions[:, :2], walk.truth_t, walk.truth_xy)
            smoothed[i] = errors["armse_m"], errors["end_error_m"]
    elapsed = time.perf_counter() - start
    print(f"\n== offline alternative: RTS smoothing of the same filter and the same held-out "
          f"choices (NumPy, {elapsed:.0f} s)")  # fmt: skip
    print("| walk | causal ARMSE (m) | smoothed ARMSE (m) | causal end (m) | smoothed end (m) |")
    print("|---|---|---|---|---|")
    for walk, c, m in zip(walks, causal, smoothed, strict=True):
        print(f"| {walk.name} | {c[0]:.3f} | {m[0]:.3f} | {c[1]:.3f} | {m[1]:.3f} |")
    print(medians(smoothed[:, 0], smoothed[:, 1], reference))


def where_it_falls_short(walks, rows: list[dict], spot_m: float = 1.0) -> None:
    """Per walk, with the shipped defaults (``rows``: score_walk's of each walk): the scale s
    of the track against the truth (the similarity fit's; the track is 1 − 1/s shorter than the
    truth) and the truth's net motion
    inside the filter's stances (common.ins.evaluation.motion_in_stance), the steps' share a
    zero-velocity update cut short. Walks whose truth spans less than ``spot_m`` in x and y are
    marked and left out of the medians: their scale means nothing."""
    print("\n== shipped defaults, all walks: the track's scale s against the truth (the track is "
          "1 - 1/s shorter) and how far the truth moved inside the filter's stances")  # fmt: skip
    print("| walk | ARMSE (m) | PyShoe optimum (m) | scale | track shorter by | stances "
          "| moved in stances (m) | of the path |\n|---|---|---|---|---|---|---|---|")  # fmt: skip
    scales, fractions = [], []
    for walk, r in zip(walks, rows, strict=True):
        inside = (walk.truth_t >= r["track"].t[0]) & (walk.truth_t <= r["track"].t[-1])
        scale = r["scale"]
        moved = motion_in_stance(r["track"].t, r["track"].stance, walk.truth_t, walk.truth_xy)
        spot = np.ptp(walk.truth_xy[inside], axis=0).max() < spot_m
        if not spot:
            scales.append(scale)
            fractions.append(moved["fraction"])
        print(f"| {walk.name}{' (a spot)' if spot else ''} | {r['armse_m']:.3f} "
              f"| {walk.reference_armse_m:.3f} | {scale:.3f} | {100 * (1 - 1 / scale):.1f} % "
              f"| {moved['stances']} | {moved['stance_moved_m']:.3f} "
              f"| {100 * moved['fraction']:.1f} % |")  # fmt: skip
    shorter = 100 * (1 - 1 / np.array(scales))
    print(f"over the {len(scales)} walks spanning {spot_m:g} m or more: the track shorter by "
          f"{np.median(shorter):.1f} % (median; {shorter.min():.1f} to {shorter.max():.1f} %, "
          f"{np.count_nonzero(shorter > 0)} shorter); the truth moved inside the stances "
          f"{100 * np.median(fractions):.1f} % of the path (median; worst "
          f"{100 * max(fractions):.1f} %)")  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="no cross-validation search")
    args = parser.parse_args()
    if not FOOT.is_dir():
        print(f"no recordings at {FOOT}")
        return 1
    navigate(np.arange(50) / 100.0, np.tile([0, 0, 9.8], (50, 1)), np.zeros((50, 3)))
    walks = tracked_walks(FOOT)
    reference = np.array([w.reference_armse_m for w in walks])
    days = [w.day for w in walks]
    print(f"{len(walks)} VICON walks over {len(set(days))} days; ARMSE as PyShoe computes it "
          "(mean 2-D error / √2) after the best rigid alignment")  # fmt: skip

    loops = closed_loops(FOOT)
    limits = loop_limits_m(loops)
    print(
        f"{len(loops)} closed loops, limits (the earlier defaults' lesser end): "
        + ", ".join(f"{loop.name} {lim:.3f} m" for loop, lim in zip(loops, limits, strict=True))
    )
    if not args.quick:
        changes = candidates()
        start = time.perf_counter()
        scores = score_candidates(walks, changes)
        loop_scores = score_loops(loops, changes)
        elapsed = time.perf_counter() - start
        excess = guard_excess(loop_scores[:, :, 1], limits)
        print(f"{len(changes)} candidates × ({len(walks)} walks + {len(loops)} loops) scored in "
              f"{elapsed:.1f} s")  # fmt: skip
        candidate_table(changes, scores, loop_scores, excess, loops)
        for title, guard in (
            (f"loops guarded (within {GUARD_TOLERANCE:.0%} of the best held-in mean ARMSE), "
             "as shipped", excess),
            ("no loop guard (the least held-in mean ARMSE)", None),
        ):  # fmt: skip
            folds = cross_validate(scores[:, :, 0], days, guard)
            figures = held_out(scores, folds)
            print(f"\n== held out, leave one day out, {len(changes)} candidates, {title}")
            for fold in folds:
                print(
                    f"fold {fold.group}: chosen on the other days {changes[fold.chosen]}, "
                    f"loop ends {np.round(loop_scores[fold.chosen, :, 1], 3).tolist()} m"
                )
            print("| walk | held-out ARMSE (m) | held-out end error (m) | PyShoe optimum (m) |")
            print("|---|---|---|---|")
            for walk, (armse, end) in zip(walks, figures, strict=True):
                print(f"| {walk.name} | {armse:.3f} | {end:.3f} | {walk.reference_armse_m:.3f} |")
            print(medians(figures[:, 0], figures[:, 1], reference))
            print(f"chosen on all days: {changes[choose(scores[:, :, 0], None, guard)]}")
            if guard is not None:
                offline(walks, folds, figures, changes, reference)

    scored: dict[str, list[dict]] = {}
    for label, params in ALTERNATIVES.items():
        rows = scored[label] = [score_walk(w, params) for w in walks]
        armse = np.array([r["armse_m"] for r in rows])
        ends = np.array([r["end_error_m"] for r in rows])
        rmse = np.array([r["rmse_m"] for r in rows])
        print(f"\n== {label}, all walks (not held out)")
        print(" ".join(f"{a:.3f}" for a in armse))
        print(medians(armse, ends, reference))
        print(f"2-D RMSE median {np.median(rmse):.4f} m, worst {rmse.max():.3f} m")

    where_it_falls_short(walks, scored["shipped defaults"])

    sets = {"shipped defaults": NavParams(), **EARLIER}
    print("\n== closed loops and simulation: end from start (m, % of distance walked)")
    print(f"| walk | {' | '.join(sets)} | limit (tests/test_nav_data.py) |")
    print("|---|" + "---|" * (len(sets) + 1))
    ends = {label: score_loops(loops, [{}], params)[0] for label, params in sets.items()}
    for j, loop in enumerate(loops):
        limit = next(v for k, v in LOOP_LIMITS.items() if loop.name.startswith(k))
        cells = [f"{e[j, 1]:.3f} ({100 * e[j, 1] / e[j, 0]:.2f} % of {e[j, 0]:.1f} m)"
                 for e in ends.values()]  # fmt: skip
        print(f"| {loop.name} | {' | '.join(cells)} | {100 * limit:g} % |")
    sims = {label: simulated(params) for label, params in sets.items()}
    print(
        "| simulated 200 m rectangle, seed 1, no mag / mag | "
        + " | ".join(f"{a:.3f} / {b:.3f}" for a, b in sims.values())
        + " | |"
    )
    seeds = {label: simulated(params, SIM_SEEDS) for label, params in sets.items()}
    print(
        f"| the same, mean over seeds {SIM_SEEDS.start}-{SIM_SEEDS.stop - 1} | "
        + " | ".join(f"{a:.3f} / {b:.3f}" for a, b in seeds.values())
        + " | |"
    )
    hold_against_trailing([(r.name, r.t, r.acc, r.gyr) for r in (*loops, *walks)])
    return 0 if all(math.isfinite(v) for v in sims["shipped defaults"]) else 1


if __name__ == "__main__":
    from services.navigation.kernel_cache import drop_stale_cache

    drop_stale_cache()
    sys.exit(main())

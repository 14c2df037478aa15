"""Choosing the navigation defaults by cross-validation over walks with a truth track.

Every candidate (a set of NavParams changes, the product of CANDIDATE_AXES) is run on every walk
and scored by its ARMSE against the truth (common.ins.evaluation.track_errors). `cross_validate`
holds out one group of walks at a time (a recording day: walks of one day share a sensor mounting,
a subject and a room), chooses a candidate on the other groups, and reports what that choice does
on the held-out walks; `choose` makes the same choice over all the walks, which is how the shipped
NavParams defaults were set. The choice: the least mean ARMSE, or, given each candidate's guard
excess (`guard_excess`: how far its closed-loop recordings, which have no truth track but their
start point, end beyond their limits), the least mean ARMSE among the candidates within
GUARD_TOLERANCE of the best that keep every loop within its limit (else the least excess among
them). The held-out figures are the honest ones: no walk's own truth took part in choosing the
parameters it is scored with; the loops took part in every choice.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass

import numpy as np

from common.ins.evaluation import track_errors
from common.ins.filter import NavParams, navigate
from common.io.truth import truth_is_z_down

STANCE_HOLD_CANDIDATES = (
    {"stance_hold": "quiet_onset"},
    {"stance_hold": "trailing"},
    {"stance_hold": "look_ahead"},
    {"min_stance_s": 0.0},
)
"""The stance holds searched (min_stance_s = 0.03 s but for the last, none)."""
CANDIDATE_AXES = {
    "auto_alpha": (0.5, 0.6),
    "auto_factor": (0.125, 0.15),
    "auto_memory_s": (0.15, 0.2),
    "auto_peak_memory_s": (0.35, 0.5),
    "window_s": (0.025, 0.028),
    "zupt_std_m_s": (0.007, 0.01),
    "stance hold": STANCE_HOLD_CANDIDATES,
}
"""The NavParams fields searched and their values (an axis of dicts: NavParams changes of their
own); every other field keeps its default (the filter's noise densities are the sensor's)."""
GUARD_TOLERANCE = 0.05
"""How much worse than the best held-in mean ARMSE (fraction) a candidate may be and still be
preferred for keeping the closed loops within their limits."""
EARLIER_DEFAULTS = {
    "previous defaults (chosen on 3 walks)": {
        "threshold": 3e4, "auto_factor": 3.0, "auto_memory_s": 0.5, "auto_alpha": 0.0,
        "min_stance_s": 0.0, "window_s": 0.025, "zupt_std_m_s": 0.007,
    },
    "first cross-validated defaults (no loop guard)": {
        "threshold": 1e4, "auto_factor": 0.125, "auto_memory_s": 0.2, "auto_alpha": 0.6,
        "auto_peak_memory_s": 0.35, "min_stance_s": 0.03, "stance_hold": "trailing",
        "window_s": 0.025, "zupt_std_m_s": 0.007,
    },
}  # fmt: skip
"""The default sets shipped before, as NavParams changes (the loop limits: their lesser ends)."""
DAY = re.compile(r"(\d{4}-\d{2}-\d{2})")


@dataclass
class Walk:
    """One recording with truth: IMU samples (s, m/s², rad/s) and the truth track in ENU (s, m)."""

    name: str
    t: np.ndarray
    acc: np.ndarray
    gyr: np.ndarray
    truth_t: np.ndarray
    truth_xy: np.ndarray
    reference_armse_m: float = float("nan")  # the best of PyShoe's detectors, tuned on this walk

    @classmethod
    def from_tables(cls, name: str, recording, truth: np.ndarray, meta: dict) -> Walk:
        """A walk from a recording (t, acc, gyr), its truth table t,x,y[,z] and its json.

        The truth's y is negated when the json puts the truth in a z-down navigation frame (the
        PyShoe VICON walks, whatever the IMU's own mounting) so that it compares with an ENU track.
        """
        xy = truth[:, 1:3] * np.array([1.0, -1.0 if truth_is_z_down(meta) else 1.0])
        reference = meta.get("pyshoe_optimal_armse_m", {})
        return cls(
            name=name, t=recording.t, acc=recording.acc, gyr=recording.gyr, truth_t=truth[:, 0],
            truth_xy=xy, reference_armse_m=min(reference.values()) if reference else float("nan"),
        )  # fmt: skip

    @property
    def day(self) -> str:
        """The recording day in the name (YYYY-MM-DD), else the whole name."""
        found = DAY.search(self.name)
        return found.group(1) if found else self.name


@dataclass
class Loop:
    """A closed-loop recording, walked back to its start (no truth track): IMU samples (s, m/s²,
    rad/s)."""

    name: str
    t: np.ndarray
    acc: np.ndarray
    gyr: np.ndarray


@dataclass
class Fold:
    """One held-out group: which candidate the other groups chose, and the walks held out."""

    group: str
    chosen: int
    held_out: np.ndarray  # walk indices


def candidates(axes: dict[str, tuple] = CANDIDATE_AXES) -> list[dict]:
    """Every combination of the axes' values, as NavParams changes (a dict value adds its own)."""
    out = []
    for values in itertools.product(*axes.values()):
        change: dict = {}
        for name, value in zip(axes, values, strict=True):
            change.update(value if isinstance(value, dict) else {name: value})
        out.append(change)
    return out


def score_walk(walk: Walk, params: NavParams) -> dict:
    """Navigate one walk and compare with its truth: armse_m, rmse_m, end_error_m, track."""
    track = navigate(walk.t, walk.acc, walk.gyr, None, params)
    errors = track_errors(track.t, track.position[:, :2], walk.truth_t, walk.truth_xy)
    return {**errors, "track": track}


def score_candidates(
    walks: list[Walk], changes: list[dict], base: NavParams | None = None
) -> np.ndarray:
    """ARMSE and end error (m) of every candidate on every walk, shape (candidates, walks, 2)."""
    base = base or NavParams()
    scores = np.empty((len(changes), len(walks), 2))
    for i, change in enumerate(changes):
        params = base.with_(**change)
        for j, walk in enumerate(walks):
            errors = score_walk(walk, params)
            scores[i, j] = errors["armse_m"], errors["end_error_m"]
    return scores


def score_loops(
    loops: list[Loop], changes: list[dict], base: NavParams | None = None
) -> np.ndarray:
    """Distance walked and end from the start (m) of every candidate on every closed loop, shape
    (candidates, loops, 2)."""
    base = base or NavParams()
    scores = np.empty((len(changes), len(loops), 2))
    for i, change in enumerate(changes):
        params = base.with_(**change)
        for j, loop in enumerate(loops):
            track = navigate(loop.t, loop.acc, loop.gyr, None, params)
            scores[i, j] = track.path_length_m, float(np.hypot(*track.position[-1, :2]))
    return scores


def loop_limits_m(loops: list[Loop]) -> np.ndarray:
    """Per loop, the lesser end from the start (m) of the EARLIER_DEFAULTS: the guard's limits,
    so that a chosen candidate ends no loop further from its start than before."""
    ends = score_loops(loops, list(EARLIER_DEFAULTS.values()))[:, :, 1]
    return ends.min(axis=0)


def objective(armse: np.ndarray) -> np.ndarray:
    """What the choice minimises over walks (last axis): the mean ARMSE, so that one lost walk
    weighs as much as many slightly worse ones."""
    return armse.mean(axis=-1)


def guard_excess(loop_ends_m: np.ndarray, limits_m: np.ndarray) -> np.ndarray:
    """Per candidate (rows of loop_ends_m, candidates × loops, end from start in m), its worst
    end over that loop's limit (m): at most 1 when every loop ends within its limit."""
    loop_ends_m, limits_m = np.asarray(loop_ends_m, float), np.asarray(limits_m, float)
    if loop_ends_m.ndim != 2 or loop_ends_m.shape[1] != limits_m.shape[0]:
        raise ValueError(f"{loop_ends_m.shape} loop ends do not match {limits_m.shape[0]} limits")
    if not (np.all(np.isfinite(limits_m)) and np.all(limits_m > 0)):
        raise ValueError(f"loop limits must be positive, not {limits_m}")
    excess = loop_ends_m / limits_m
    return np.where(np.isfinite(excess), excess, np.inf).max(axis=1)


def choose(
    armse: np.ndarray,
    walks: np.ndarray | None = None,
    excess: np.ndarray | None = None,
    tolerance: float = GUARD_TOLERANCE,
) -> int:
    """Index of the candidate (rows of armse, candidates × walks) best over the given walks;
    with excess (guard_excess, one per candidate), the best of those within tolerance of the
    least objective that keep the loops within their limits, else the least excess of those."""
    subset = armse if walks is None else armse[:, walks]
    if subset.shape[1] == 0:
        raise ValueError("no walks to choose on")
    score = objective(subset)
    if excess is None:
        return int(np.argmin(score))
    excess = np.asarray(excess, float)
    if excess.shape != score.shape:
        raise ValueError(f"{excess.shape[0]} guard excesses for {score.shape[0]} candidates")
    near = np.flatnonzero(score <= (1.0 + tolerance) * score.min())
    kept = near[excess[near] <= 1.0]
    if kept.size:
        return int(kept[np.argmin(score[kept])])
    return int(near[np.argmin(excess[near])])


def cross_validate(
    armse: np.ndarray, groups: list[str], excess: np.ndarray | None = None
) -> list[Fold]:
    """Leave one group out: for each group, the candidate chosen on all the other groups (and
    the loops' guard excess, when given)."""
    groups = np.asarray(groups)
    if armse.shape[1] != len(groups):
        raise ValueError(f"{armse.shape[1]} walks scored but {len(groups)} groups given")
    folds = []
    for group in sorted(set(groups)):
        held = np.flatnonzero(groups == group)
        chosen = choose(armse, np.flatnonzero(groups != group), excess)
        folds.append(Fold(str(group), chosen, held))
    return folds


def held_out(scores: np.ndarray, folds: list[Fold]) -> np.ndarray:
    """Per walk, the scores (last axis of scores) of the candidate its fold chose, (walks, k)."""
    out = np.full(scores.shape[1:], np.nan)
    for fold in folds:
        out[fold.held_out] = scores[fold.chosen, fold.held_out]
    return out

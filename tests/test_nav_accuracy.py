"""The navigation defaults, chosen by cross-validation, on real VICON walks they were not chosen on.

The leave-one-day-out choice that bench/bench_ins_accuracy.py prints: the candidates of
common.ins.tuning are chosen on the walks of the other days only, guarded by the closed loops
(no candidate that ends a loop further from its start than the earlier defaults, unless none is
within tolerance; the candidates include four stance holds), and scored on the held-out day; one
fold in full (2018-02-22, the IMU mounted z up at rest, unlike every other day), then the targets
over every fold.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import missing_here, shared_data_path

from common.ins.filter import NavParams
from common.ins.tuning import (
    Walk,
    candidates,
    choose,
    cross_validate,
    guard_excess,
    held_out,
    loop_limits_m,
    score_candidates,
    score_loops,
    score_walk,
)
from common.io.foot_walks import closed_loops, tracked_walks

# scoring every candidate on the 25 walks took 300 s of setup on a slow two-core machine
pytestmark = [pytest.mark.data, pytest.mark.timeout(900)]

HELD_OUT_DAY = "2018-02-22"
MAX_ARMSE_M = 0.20


@pytest.fixture(scope="module")
def walks() -> list[Walk]:
    folder = shared_data_path("foot")
    found = tracked_walks(folder)
    if len(found) < 20:
        missing_here(f"{len(found)} VICON walks in {folder}; the fold needs the shared 25")
    return found


@pytest.fixture(scope="module")
def scores(walks) -> np.ndarray:
    return score_candidates(walks, candidates())


@pytest.fixture(scope="module")
def excess() -> np.ndarray:
    loops = closed_loops(shared_data_path("foot"))
    assert [loop.name for loop in loops] == [
        "ngimu-long-walk-loop", "ngimu-short-walk-loop", "openshoe-set1-loop",
    ]  # fmt: skip
    limits = loop_limits_m(loops)
    ends = score_loops(loops, candidates())[:, :, 1]
    return guard_excess(ends, limits)


def test_held_out_z_up_day_stays_within_the_limit(walks, scores, excess):
    days = np.array([w.day for w in walks])
    train = np.flatnonzero(days != HELD_OUT_DAY)
    test = np.flatnonzero(days == HELD_OUT_DAY)
    assert len(test) == 2 and len(train) == 23
    changes = candidates()
    index = choose(scores[:, :, 0], train, excess)
    assert excess[index] <= 1.0  # no loop ends further from its start than before
    assert changes[index]["stance_hold"] in ("quiet_onset", "trailing")  # the landing held off
    chosen = NavParams().with_(**changes[index])
    for i in test:
        figures = score_walk(walks[i], chosen)
        assert figures["track"].info["mounting"] == "z_up", walks[i].name
        assert figures["armse_m"] <= MAX_ARMSE_M, (walks[i].name, figures["armse_m"])
        assert figures["armse_m"] == pytest.approx(scores[index, i, 0], rel=1e-12)


def test_every_day_held_out_meets_the_targets(walks, scores, excess):
    folds = cross_validate(scores[:, :, 0], [w.day for w in walks], excess)
    figures = held_out(scores, folds)
    reference = np.median([w.reference_armse_m for w in walks])
    armse, end = figures[:, 0], figures[:, 1]
    assert np.median(armse) <= 1.3 * reference, np.median(armse)
    assert armse.max() <= MAX_ARMSE_M, dict(zip([w.name for w in walks], armse, strict=True))
    assert np.median(end) <= 0.06, np.median(end)


def test_cross_validation_never_scores_a_walk_with_a_choice_it_took_part_in():
    rng = np.random.default_rng(3)
    armse = rng.uniform(0.02, 0.2, size=(6, 9))
    groups = ["a"] * 3 + ["b"] * 2 + ["c"] * 4
    armse[4, :3] = 10.0  # candidate 4 is best everywhere except on group a
    armse[4, 3:] = 0.001
    folds = cross_validate(armse, groups)
    assert [f.group for f in folds] == ["a", "b", "c"]
    by_group = {f.group: f for f in folds}
    assert by_group["a"].chosen == 4  # chosen on b and c, where it is best
    assert by_group["b"].chosen != 4 and by_group["c"].chosen != 4  # group a counts against it
    scores = np.stack([armse, armse], axis=-1)
    figures = held_out(scores, folds)
    assert np.allclose(figures[:3, 0], 10.0)  # group a pays for a choice made without it
    assert sorted(np.concatenate([f.held_out for f in folds])) == list(range(9))


def test_the_loop_guard_prefers_a_near_candidate_that_keeps_the_loops():
    armse = np.array([[0.040, 0.040], [0.041, 0.041], [0.060, 0.060], [0.0405, 0.0405]])
    loop_ends = np.array([[0.30, 0.05], [0.20, 0.06], [0.10, 0.01], [0.25, 0.05]])
    excess = guard_excess(loop_ends, np.array([0.214, 0.063]))
    assert np.allclose(excess, [0.30 / 0.214, 0.06 / 0.063, 0.10 / 0.214, 0.25 / 0.214])
    assert choose(armse) == 0
    assert choose(armse, excess=excess) == 1  # within 5 % of the best, every loop within limit
    assert choose(armse, excess=excess, tolerance=0.015) == 3  # none kept: least excess
    assert choose(armse, excess=excess, tolerance=1.0) == 1  # 2 keeps the loops but is not best
    folds = cross_validate(armse, ["a", "b"], excess)
    assert [f.chosen for f in folds] == [1, 1]


def test_a_loop_that_diverged_counts_as_over_its_limit():
    excess = guard_excess(np.array([[0.1, np.nan], [0.1, 0.01]]), np.array([0.2, 0.05]))
    assert excess[0] == np.inf and excess[1] == pytest.approx(0.5)


def test_cross_validation_refuses_mismatched_input():
    with pytest.raises(ValueError, match="groups"):
        cross_validate(np.zeros((2, 3)), ["a", "b"])
    with pytest.raises(ValueError, match="no walks"):
        choose(np.zeros((2, 3)), np.array([], dtype=int))
    with pytest.raises(ValueError, match="guard excesses for 2 candidates"):
        choose(np.zeros((2, 3)), excess=np.ones(3))
    with pytest.raises(ValueError, match="do not match 3 limits"):
        guard_excess(np.ones((2, 2)), np.ones(3))
    with pytest.raises(ValueError, match="limits must be positive"):
        guard_excess(np.ones((2, 2)), np.array([0.1, 0.0]))


@pytest.mark.parametrize(
    "change", [{"auto_alpha": 1.5}, {"auto_alpha": -0.1}, {"min_stance_s": -0.01},
               {"auto_peak_memory_s": 0.0}],
)  # fmt: skip
def test_detector_parameters_out_of_range_are_refused(change):
    with pytest.raises(ValueError, match=next(iter(change))):
        NavParams(**change).to_array()

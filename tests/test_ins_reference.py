"""The compiled kernel against the plain NumPy filter (common.ins.reference): same numbers."""

from __future__ import annotations

import numpy as np
import pytest
from test_ins import walk_like

from common.ins.filter import NavParams, navigate
from common.ins.reference import navigate_reference


@pytest.mark.parametrize(
    "params",
    [
        NavParams(),
        NavParams(auto_alpha=0.5, auto_factor=0.5, min_stance_s=0.04),
        NavParams(stance_hold="trailing"),
        NavParams(stance_hold="look_ahead", min_stance_s=0.05),
        NavParams(stance_hold="quiet_onset", stance_release_ratio=0.3),
        NavParams(auto_alpha=0.0, min_stance_s=0.0),
        NavParams(zaru=True, auto_threshold=False),
    ],
)
def test_kernel_matches_numpy_reference(params):
    t, acc, gyr = walk_like(n_steps=3)
    reference = navigate_reference(t, acc, gyr, params)
    track = navigate(t, acc, gyr, params=params)
    assert reference.shape[0] == len(track.t)
    assert np.allclose(reference[:, 1:4], track.position, atol=1e-9)
    assert np.allclose(reference[:, 4:7], track.velocity, atol=1e-9)
    assert np.allclose(reference[:, 7:11], track.quaternion, atol=1e-9)
    assert np.array_equal(reference[:, 11] > 0.5, track.stance)
    assert track.stance.any() and not track.stance.all()

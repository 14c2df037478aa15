"""Truth tracks: `t,x,y[,z]` from a motion-capture system (s, m), one row per sample."""

from __future__ import annotations

import pathlib

import numpy as np

from common.io.streams import InputError


def truth_is_z_down(meta: dict) -> bool:
    """Whether a recording's description (its json) puts the truth's x, y in a z-down
    navigation frame (seen from below; negate y for ENU): said by ``truth_system``, or implied by
    an IMU at rest z down (``axes``). The PyShoe VICON walks' truth is z-down whatever the IMU's
    own mounting (the 2018-02-22 walks have the IMU z up)."""
    return "z-down" in str(meta.get("truth_system", "")) or "z down" in str(meta.get("axes", ""))


def read_truth(path: str | pathlib.Path, required: bool = False) -> np.ndarray | None:
    """The truth track `t,x,y` (header line, then rows of numbers: s, m, m) as an (n, 3+) array;
    None when the file is absent and not ``required``.

    Raises InputError for a required file that is missing, or a table that is not at least two
    rows of at least three numbers.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        if required:
            raise InputError(f"{path}: no such file")
        return None
    try:
        table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as exc:
        raise InputError(f"{path}: not a truth table t,x,y of numbers ({exc})") from exc
    if table.shape[0] < 2 or table.shape[1] < 3:
        raise InputError(
            f"{path}: {table.shape[0]} row(s) of {table.shape[1]} column(s); a truth table needs "
            "at least 2 rows of t,x,y"
        )
    return table

"""Motion scenarios with exact ground truth, and sensor models with MTi-like errors."""

from common.sim.scenarios import (
    Gait,
    calibration_rotation,
    tilted_rotation,
    tumble,
    walk,
    walk_figure_eight,
    walk_rectangle,
    walk_straight,
)
from common.sim.sensors import (
    Disturbance,
    ImuModel,
    MagnetometerModel,
    SensorData,
    earth_field_enu,
    random_distortion,
    simulate,
)
from common.sim.trajectory import Trajectory, from_poses, gravity_enu, strapdown

__all__ = [
    "Disturbance",
    "Gait",
    "ImuModel",
    "MagnetometerModel",
    "SensorData",
    "Trajectory",
    "calibration_rotation",
    "earth_field_enu",
    "from_poses",
    "gravity_enu",
    "random_distortion",
    "simulate",
    "strapdown",
    "tilted_rotation",
    "tumble",
    "walk",
    "walk_figure_eight",
    "walk_rectangle",
    "walk_straight",
]

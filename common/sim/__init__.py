"""Motion scenarios with exact ground truth, and sensor models with MTi-like errors."""

from common.sim.scenarios import (
    Gait,
    calibrate_and_walk,
    calibration_rotation,
    tilted_rotation,
    tumble,
    turn_in_place,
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
from common.sim.trajectory import Trajectory, concatenate, from_poses, gravity_enu, strapdown

__all__ = [
    "Disturbance",
    "Gait",
    "ImuModel",
    "MagnetometerModel",
    "SensorData",
    "Trajectory",
    "calibrate_and_walk",
    "calibration_rotation",
    "concatenate",
    "earth_field_enu",
    "from_poses",
    "gravity_enu",
    "random_distortion",
    "simulate",
    "strapdown",
    "tilted_rotation",
    "tumble",
    "turn_in_place",
    "walk",
    "walk_figure_eight",
    "walk_rectangle",
    "walk_straight",
]

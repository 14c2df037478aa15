"""Magnetometer calibration: constrained ellipsoid fit (Cui et al., Li & Griffiths), robust subset
fitting, maximum-likelihood refinement, accelerometer-aided partial-rotation fit, field model,
quality figures and gates."""

from common.calibration.calibrate import METHODS, Calibration, calibrate, paper_fit
from common.calibration.errors import (
    REFUSALS,
    CalibrationRefused,
    NonFiniteSamples,
    NotAnEllipsoid,
    OutlierDominated,
    PlanarSamples,
    TooFewSamples,
)
from common.calibration.field import GeomagneticField, given_field, igrf_field, normalised_field

__all__ = [
    "METHODS",
    "REFUSALS",
    "Calibration",
    "CalibrationRefused",
    "GeomagneticField",
    "NonFiniteSamples",
    "NotAnEllipsoid",
    "OutlierDominated",
    "PlanarSamples",
    "TooFewSamples",
    "calibrate",
    "given_field",
    "igrf_field",
    "normalised_field",
    "paper_fit",
]

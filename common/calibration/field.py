"""Local geomagnetic field: magnitude, inclination and declination from IGRF (via `ppigrf`).

IGRF-14 (International Geomagnetic Reference Field, IAGA 2024) main field at a geodetic latitude,
longitude, altitude above the ellipsoid and date. Magnitudes in µT; inclination positive when the
field points down; declination positive east of north.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

import numpy as np

UNIT_MICROTESLA = "uT"
UNIT_NORMALISED = "device (normalised to mean radius)"


@dataclass(frozen=True)
class GeomagneticField:
    """Field magnitude (in `unit`), inclination and declination (deg), and where it came from."""

    magnitude: float
    unit: str
    source: str
    inclination_deg: float | None = None
    declination_deg: float | None = None

    def as_dict(self) -> dict:
        """JSON-ready mapping."""
        return {
            "magnitude": self.magnitude,
            "unit": self.unit,
            "source": self.source,
            "inclination_deg": self.inclination_deg,
            "declination_deg": self.declination_deg,
        }


def igrf_field(
    latitude_deg: float, longitude_deg: float, altitude_m: float, date: dt.date
) -> GeomagneticField:
    """IGRF field at a place and date; ValueError outside the model's range."""
    import ppigrf

    if not -90.0 <= latitude_deg <= 90.0:
        raise ValueError(f"latitude {latitude_deg} deg outside [-90, 90]")
    if not -180.0 <= longitude_deg <= 360.0:
        raise ValueError(f"longitude {longitude_deg} deg outside [-180, 360]")
    if not -1.0e4 <= altitude_m <= 1.0e6:
        raise ValueError(f"altitude {altitude_m} m outside [-10 km, 1000 km]")
    when = dt.datetime(date.year, date.month, date.day)
    if not dt.datetime(1900, 1, 1) <= when <= dt.datetime(2030, 12, 31):
        raise ValueError(f"date {date} outside IGRF-14 (1900–2030)")
    east, north, up = (
        float(np.ravel(c)[0])
        for c in ppigrf.igrf(longitude_deg, latitude_deg, altitude_m / 1000.0, when)
    )
    horizontal = np.hypot(east, north)
    return GeomagneticField(
        magnitude=float(np.sqrt(east**2 + north**2 + up**2)) / 1000.0,
        unit=UNIT_MICROTESLA,
        source=f"IGRF-14 at lat={latitude_deg} lon={longitude_deg} alt_m={altitude_m} "
        f"date={date.isoformat()}",
        inclination_deg=float(np.degrees(np.arctan2(-up, horizontal))),
        declination_deg=float(np.degrees(np.arctan2(east, north))),
    )


def given_field(magnitude_ut: float) -> GeomagneticField:
    """A field magnitude stated directly, in µT; ValueError unless finite and positive."""
    if not np.isfinite(magnitude_ut) or magnitude_ut <= 0:
        raise ValueError(f"field magnitude must be a positive number of µT, got {magnitude_ut}")
    return GeomagneticField(float(magnitude_ut), UNIT_MICROTESLA, "given")


def normalised_field(mean_radius: float) -> GeomagneticField:
    """No field known: corrected readings are scaled to the raw readings' mean radius."""
    return GeomagneticField(
        float(mean_radius),
        UNIT_NORMALISED,
        "unknown: corrected readings normalised to the mean radius of the raw readings",
    )

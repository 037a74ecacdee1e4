"""Local metric frame of a mission.

Frame convention used across Valun: ENU, metres. ``x_m`` points east, ``y_m`` north,
origin at the scenario's origin (lat0, lon0). Angles: ``heading_rad`` / course are
clockwise from true north (nautical), unless a name says ``_enu_rad`` (counter-clockwise
from east). MAVLink quantities stay in their own units (degE7, mm, cm/s, NED) and are
converted at the adapter.

The projection is a transverse Mercator centred on the origin (pyproj), which keeps scale
error below 1e-6 within 10 km, i.e. well under the GPS noise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pyproj import Transformer

EARTH_RADIUS_M = 6_371_008.8


@dataclass(frozen=True)
class LocalFrame:
    """ENU metres around (lat0_deg, lon0_deg) via a local transverse Mercator."""

    lat0_deg: float
    lon0_deg: float
    _fwd: Transformer = field(init=False, repr=False, compare=False)
    _inv: Transformer = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (-90.0 <= self.lat0_deg <= 90.0 and -180.0 <= self.lon0_deg <= 180.0):
            raise ValueError(f"impossible frame origin {self.lat0_deg}, {self.lon0_deg}")
        proj = (
            f"+proj=tmerc +lat_0={self.lat0_deg} +lon_0={self.lon0_deg} +k=1 "
            "+x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
        )
        object.__setattr__(self, "_fwd", Transformer.from_crs("EPSG:4326", proj, always_xy=True))
        object.__setattr__(self, "_inv", Transformer.from_crs(proj, "EPSG:4326", always_xy=True))

    @property
    def proj4(self) -> str:
        return (
            f"+proj=tmerc +lat_0={self.lat0_deg} +lon_0={self.lon0_deg} +k=1 "
            "+x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
        )

    def to_enu(self, lat_deg, lon_deg):
        """(lat, lon) degrees -> (x_m east, y_m north). Scalars or arrays."""
        x, y = self._fwd.transform(np.asarray(lon_deg, dtype=float), np.asarray(lat_deg, dtype=float))
        if np.ndim(x) == 0:
            return float(x), float(y)
        return np.asarray(x), np.asarray(y)

    def to_latlon(self, x_m, y_m):
        """(x_m east, y_m north) -> (lat, lon) degrees. Scalars or arrays."""
        lon, lat = self._inv.transform(np.asarray(x_m, dtype=float), np.asarray(y_m, dtype=float))
        if np.ndim(lat) == 0:
            return float(lat), float(lon)
        return np.asarray(lat), np.asarray(lon)


def valid_latlon(lat_deg: float, lon_deg: float) -> bool:
    """True when the pair is a finite, possible WGS84 position."""
    return (
        math.isfinite(lat_deg) and math.isfinite(lon_deg)
        and -90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0
    )


def haversine_m(lat1, lon1, lat2, lon2):
    """Great-circle distance in metres (spherical Earth). Arrays broadcast."""
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dp = p2 - p1
    dl = np.radians(np.asarray(lon2) - np.asarray(lon1))
    a = np.sin(dp / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


def course_speed_to_enu(course_deg: float, speed_mps: float) -> tuple[float, float]:
    """Course over ground (deg clockwise from north) and speed (m/s) -> (ve, vn) m/s."""
    c = math.radians(course_deg)
    return speed_mps * math.sin(c), speed_mps * math.cos(c)


def enu_to_course_speed(ve_mps: float, vn_mps: float) -> tuple[float, float]:
    """(ve, vn) m/s -> (course deg clockwise from north in [0, 360), speed m/s)."""
    return math.degrees(math.atan2(ve_mps, vn_mps)) % 360.0, math.hypot(ve_mps, vn_mps)


KNOT_MPS = 1852.0 / 3600.0

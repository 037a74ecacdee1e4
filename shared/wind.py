"""Wind for the GCS's leeway: conventions, averaging of estimates, CF NetCDF forecasts.

Conventions: a wind is reported as speed and the direction it blows FROM (degrees
clockwise from true north, meteorological, as NMEA 0183 MWV/MWD and forecasts' wind
direction give it); vectors are ENU components of where the air moves TOWARDS (m/s), as
CF's ``eastward_wind`` / ``northward_wind`` (and ``x_wind`` / ``y_wind`` on a grid aligned
with east/north).

- ``wind_enu`` / ``wind_from``: the two conventions.
- ``WindAverager``: the estimates of one source over a window of mission time -> one
  mean wind and its error per component (the source's sigma, or the configured one, and
  the scatter of the reports, added in quadrature).
- ``WindForecast``: a CF-NetCDF wind forecast (variables with standard names
  eastward_wind/northward_wind or x_wind/y_wind; a CF time coordinate; optional lat/lon
  axes) read with netCDF4, interpolated in time (linear) and space (nearest point).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.messages import WindEstimate


def wind_enu(speed_mps: float, from_deg: float) -> tuple[float, float]:
    """Speed and FROM-direction -> (east, north) of the air's motion, m/s."""
    a = math.radians(from_deg)
    return (-speed_mps * math.sin(a), -speed_mps * math.cos(a))


def wind_from(east_mps: float, north_mps: float) -> tuple[float, float]:
    """(east, north) of the air's motion -> (speed m/s, FROM-direction deg in [0, 360))."""
    return (math.hypot(east_mps, north_mps), math.degrees(math.atan2(-east_mps, -north_mps)) % 360.0)


@dataclass
class WindAverager:
    """Wind estimates of the last ``window_s`` mission seconds -> one estimate.

    ``mean(t_s)``: the vector mean of the estimates in (t - window, t], with
    sigma^2 = (mean of the sources' sigma^2, NaN -> ``default_sigma_mps``) + the
    reports' variance per component (their scatter: gusts, a changing wind)."""

    window_s: float
    default_sigma_mps: float

    def __post_init__(self) -> None:
        self._buf: deque[tuple[float, float, float, float]] = deque()   # (t, e, n, sigma)

    def add(self, w: WindEstimate) -> None:
        e, n = wind_enu(w.speed_mps, w.from_deg)
        s = w.sigma_mps if math.isfinite(w.sigma_mps) else self.default_sigma_mps
        self._buf.append((w.t_s, e, n, s))

    def __len__(self) -> int:
        return len(self._buf)

    def mean(self, t_s: float, source: str = "average") -> WindEstimate | None:
        while self._buf and len(self._buf) > 1 and self._buf[0][0] <= t_s - self.window_s:
            self._buf.popleft()
        rows = [r for r in self._buf if r[0] <= t_s]
        if not rows:
            return None
        a = np.asarray(rows)
        e, n = float(a[:, 1].mean()), float(a[:, 2].mean())
        scatter = 0.5 * (a[:, 1].var() + a[:, 2].var()) if len(a) > 1 else 0.0
        sigma = math.sqrt(float(np.mean(a[:, 3] ** 2)) + float(scatter))
        speed, frm = wind_from(e, n)
        return WindEstimate(float(a[-1, 0]), source, speed, frm, sigma, f"mean of {len(a)} estimates")


_E_NAMES = ("eastward_wind", "x_wind")
_N_NAMES = ("northward_wind", "y_wind")


@dataclass
class WindForecast:
    """A CF wind forecast: ``t_s`` [k] (UTC Unix s), ``lat`` [ny], ``lon`` [nx] (or empty for a
    single point), ``east_mps`` / ``north_mps`` [k, ny, nx]."""

    t_s: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    east_mps: np.ndarray
    north_mps: np.ndarray
    path: str = ""

    @classmethod
    def from_netcdf(cls, path: str | Path) -> "WindForecast":
        """Read a CF-NetCDF file; ValueError (naming the file) when it has no wind pair by
        standard name or no CF time axis."""
        import netCDF4

        with netCDF4.Dataset(str(path)) as ds:
            by_std = {getattr(v, "standard_name", ""): v for v in ds.variables.values()}
            ve = next((by_std[n] for n in _E_NAMES if n in by_std), None)
            vn = next((by_std[n] for n in _N_NAMES if n in by_std), None)
            if ve is None or vn is None:
                raise ValueError(f"{path}: no eastward_wind/northward_wind (or x_wind/y_wind) standard names")
            tv = by_std.get("time") or ds.variables.get("time")
            if tv is None or not hasattr(tv, "units"):
                raise ValueError(f"{path}: no CF time coordinate with units")
            times = netCDF4.num2date(tv[:], tv.units, getattr(tv, "calendar", "standard"),
                                     only_use_cftime_datetimes=False, only_use_python_datetimes=True)
            import datetime as dt
            t_s = np.array([(x.replace(tzinfo=dt.timezone.utc) if x.tzinfo is None else x).timestamp()
                            for x in np.atleast_1d(times)], float)
            lat = by_std.get("latitude")
            lon = by_std.get("longitude")
            e = np.asarray(ve[:], float)
            n = np.asarray(vn[:], float)
            u_e = getattr(ve, "units", "m s-1")
            if u_e not in ("m s-1", "m/s", "m s**-1"):
                raise ValueError(f"{path}: wind units {u_e!r}, expected m s-1")
            k = len(t_s)
            e, n = e.reshape(k, *(e.shape[1:] or (1,))), n.reshape(k, *(n.shape[1:] or (1,)))
            if e.ndim == 2:
                e, n = e[:, None, :], n[:, None, :]
            return cls(t_s, np.asarray(lat[:], float) if lat is not None else np.zeros(0),
                       np.asarray(lon[:], float) if lon is not None else np.zeros(0), e, n, str(path))

    def at(self, t_s: float, lat: float, lon: float) -> tuple[float, float]:
        """(east, north) m/s at a time (linear in time, held beyond the ends) and place
        (nearest grid point)."""
        j = int(np.argmin(np.abs(self.lat - lat))) if self.lat.size else 0
        i = int(np.argmin(np.abs(self.lon - lon))) if self.lon.size else 0
        e = float(np.interp(t_s, self.t_s, self.east_mps[:, j, i]))
        n = float(np.interp(t_s, self.t_s, self.north_mps[:, j, i]))
        return e, n

    def estimate(self, t_s: float, lat: float, lon: float, sigma_mps: float = math.nan) -> WindEstimate:
        e, n = self.at(t_s, lat, lon)
        speed, frm = wind_from(e, n)
        return WindEstimate(t_s, "forecast", speed, frm, sigma_mps, f"{Path(self.path).name} at {lat:.4f},{lon:.4f}")


def write_cf_wind(path: str | Path, t_s: np.ndarray, lat: np.ndarray, lon: np.ndarray, east_mps: np.ndarray,
                  north_mps: np.ndarray) -> None:
    """Write a CF-1.8 wind forecast file (the format ``WindForecast`` reads; for tests and
    for turning a forecast from elsewhere into one)."""
    import netCDF4

    with netCDF4.Dataset(str(path), "w") as ds:
        ds.Conventions = "CF-1.8"
        ds.createDimension("time", len(t_s))
        ds.createDimension("lat", len(lat))
        ds.createDimension("lon", len(lon))
        tv = ds.createVariable("time", "f8", ("time",))
        tv.units, tv.standard_name, tv.calendar = "seconds since 1970-01-01 00:00:00", "time", "standard"
        tv[:] = t_s
        la = ds.createVariable("lat", "f8", ("lat",))
        la.units, la.standard_name = "degrees_north", "latitude"
        la[:] = lat
        lo = ds.createVariable("lon", "f8", ("lon",))
        lo.units, lo.standard_name = "degrees_east", "longitude"
        lo[:] = lon
        for name, std, data in (("u10", "eastward_wind", east_mps), ("v10", "northward_wind", north_mps)):
            v = ds.createVariable(name, "f4", ("time", "lat", "lon"))
            v.units, v.standard_name = "m s-1", std
            v[:] = data

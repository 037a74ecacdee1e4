"""CF-1.8 NetCDF export of fitted flows (netCDF4), readable by xarray and by OpenDrift's
generic CF reader.

Layout: dimensions (time, y, x) on the scenario's 20 m grid; ``x``/``y`` projected
coordinates (metres, the mission's transverse Mercator, grid mapping ``crs`` with its
proj4 string), 2D ``lat``/``lon`` auxiliary coordinates, ``u``/``v`` with standard names
eastward_sea_water_velocity / northward_sea_water_velocity (m s-1, NaN on land), and the
fit's per-window figures (E_d, validation error, S, D, status) as time series.
"""
from __future__ import annotations

import datetime as dt
import math
from pathlib import Path

import numpy as np

from shared.messages import FlowField


def write_flows_netcdf(path: Path | str, scenario, flows: list[FlowField], attrs: dict | None = None) -> None:
    """Write ``flows`` (FlowField on scenario.grid, any order: sorted by t_valid_s)."""
    import netCDF4

    if not flows:
        raise ValueError("no flows to write")
    g = scenario.grid
    flows = sorted(flows, key=lambda f: f.t_valid_s)
    for f in flows:
        if tuple(f.u_mps.shape) != g.shape or f.grid.nx != g.nx or f.grid.ny != g.ny:
            raise ValueError(f"flow at {f.t_valid_s} is not on the scenario grid ({f.u_mps.shape} vs {g.shape})")
    X, Y = g.meshgrid()
    lat, lon = scenario.frame.to_latlon(X, Y)
    with netCDF4.Dataset(str(path), "w", format="NETCDF4") as nc:
        nc.Conventions = "CF-1.8"
        nc.title = f"Valun fused surrogate surface current, scenario {scenario.name}"
        nc.institution = "Valun"
        nc.source = "steady Navier-Stokes surrogate (bounded + open base models) fitted to drifters"
        nc.history = f"{dt.datetime.now(dt.timezone.utc).isoformat()} valun flow fit"
        for k, val in (attrs or {}).items():
            setattr(nc, k, val)
        nc.createDimension("time", len(flows))
        nc.createDimension("y", g.ny)
        nc.createDimension("x", g.nx)
        tv = nc.createVariable("time", "f8", ("time",))
        tv.standard_name = "time"
        tv.long_name = "start of validity of the fitted field"
        tv.units = "seconds since 1970-01-01 00:00:00"
        tv.calendar = "standard"
        tv[:] = [f.t_valid_s for f in flows]
        xv = nc.createVariable("x", "f8", ("x",))
        xv.standard_name = "projection_x_coordinate"
        xv.units = "m"
        xv[:] = g.x_centers_m
        yv = nc.createVariable("y", "f8", ("y",))
        yv.standard_name = "projection_y_coordinate"
        yv.units = "m"
        yv[:] = g.y_centers_m
        crs = nc.createVariable("crs", "i4")
        crs.grid_mapping_name = "transverse_mercator"
        crs.scale_factor_at_central_meridian = 1.0
        crs.longitude_of_central_meridian = scenario.frame.lon0_deg
        crs.latitude_of_projection_origin = scenario.frame.lat0_deg
        crs.false_easting = 0.0
        crs.false_northing = 0.0
        crs.reference_ellipsoid_name = "WGS 84"
        crs.semi_major_axis = 6378137.0
        crs.inverse_flattening = 298.257223563
        crs.proj4 = scenario.frame.proj4
        la = nc.createVariable("lat", "f8", ("y", "x"))
        la.standard_name = "latitude"
        la.units = "degrees_north"
        la[:] = lat
        lo = nc.createVariable("lon", "f8", ("y", "x"))
        lo.standard_name = "longitude"
        lo.units = "degrees_east"
        lo[:] = lon
        for name, std, attr in (("u", "eastward_sea_water_velocity", "u_mps"),
                                ("v", "northward_sea_water_velocity", "v_mps")):
            var = nc.createVariable(name, "f4", ("time", "y", "x"), zlib=True, fill_value=np.float32(np.nan))
            var.standard_name = std
            var.units = "m s-1"
            var.coordinates = "lon lat"
            var.grid_mapping = "crs"
            for k, f in enumerate(flows):
                var[k] = np.where(g.sea, getattr(f, attr), np.nan).astype(np.float32)
        for name, attr, units, long in (("E_d", "E_d_mps", "m s-1", "RMS velocity error at the fitting drifters"),
                                        ("validation_error", "validation_error_mps", "m s-1",
                                         "RMS velocity error at the validation drifters"),
                                        ("S", "S_m", "m", "mean drift position error over T_u"),
                                        ("D", "D_m2s", "m2 s-1", "diffusion coefficient from the drift error")):
            var = nc.createVariable(name, "f8", ("time",), fill_value=np.nan)
            var.units = units
            var.long_name = long
            var[:] = [float(getattr(f, attr)) if math.isfinite(float(getattr(f, attr))) else np.nan for f in flows]
        st = nc.createVariable("status", str, ("time",))
        st.long_name = "fit status of the window"
        for k, f in enumerate(flows):
            st[k] = f.status

"""CF-1.8 NetCDF export of fitted flows (netCDF4), readable by xarray and by OpenDrift's
generic CF reader.

Layout: dimensions (time, y, x) on the scenario's 20 m grid; ``x``/``y`` projected
coordinates (metres, the mission's transverse Mercator, grid mapping ``crs`` with its
proj4 string), 2D ``lat``/``lon`` auxiliary coordinates, ``u``/``v`` with standard names
eastward_sea_water_velocity / northward_sea_water_velocity (m s-1, NaN on land), and the
fit's per-window figures (E_d, validation error, S, D, status) as time series.

Time: Valun's semantics is that a fitted field holds, piecewise constant, from its
t_valid for T_u (``flow.T_u_s``), and until the next window's field takes over (the GCS
keeps the last field past T_u). Each window is therefore written as THREE records of the
``time`` axis with the same field: at the start of its validity (t_valid), at its middle,
and at its end (the next window's t_valid less ``END_EPSILON_S``, 1 s, or t_valid + T_u
for the last window). A reader that interpolates linearly in time between records
(OpenDrift's generic CF reader, ``xarray.Dataset.interp``) thus gets the window's own
field at every instant of its validity, and a one-window file covers its whole validity
instead of one instant. The middle record keeps neighbouring record spacings within a
factor 2: OpenDrift's generic CF reader drops a first or last record whose spacing is
more than twice the next one's (taken for a corrupt time axis; reader_netCDF_CF_generic,
"First time steps is larger than second timestep"). ``time_bnds`` (CF cell bounds of
``time``) holds each record's window validity [start, end]; ``window`` (per record) the
window index, ``record_kind`` 0 start / 1 middle / 2 end. The per-window view is the
records with ``record_kind == 0`` (``read_flows_netcdf``).
"""
from __future__ import annotations

import datetime as dt
import math
from pathlib import Path

import numpy as np

from shared.messages import FlowField

END_EPSILON_S = 1.0   # a window's end record lies this far before the next window's start


def validity_records(t_valid_s: list[float], T_u_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(record times [3n], window index per record [3n], validity bounds per record [3n, 2])
    for windows starting at the sorted ``t_valid_s`` (module doc)."""
    t = [float(x) for x in t_valid_s]
    times, win, bnds = [], [], []
    for k, t0 in enumerate(t):
        end = t[k + 1] if k + 1 < len(t) else t0 + T_u_s
        t_end = max(end - END_EPSILON_S, t0 + 1e-3) if k + 1 < len(t) else end
        times += [t0, 0.5 * (t0 + t_end), t_end]
        win += [k, k, k]
        bnds += [[t0, end]] * 3
    return np.array(times), np.array(win, dtype=np.int32), np.array(bnds)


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
    for a, b in zip(flows, flows[1:]):
        if not b.t_valid_s > a.t_valid_s:
            raise ValueError(f"two flows valid from the same time {a.t_valid_s}")
    T_u = float(scenario.flow.T_u_s)
    rec_t, rec_win, rec_bnds = validity_records([f.t_valid_s for f in flows], T_u)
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
        nc.valun_time_convention = ("each window's field is written at the start, middle and end of its "
                                    "validity (piecewise constant in time; see time_bnds, window, record_kind)")
        nc.valun_T_u_s = T_u
        nc.createDimension("time", len(rec_t))
        nc.createDimension("nv", 2)
        nc.createDimension("y", g.ny)
        nc.createDimension("x", g.nx)
        tv = nc.createVariable("time", "f8", ("time",))
        tv.standard_name = "time"
        tv.long_name = "start, middle and end of validity of each fitted field (three records per window)"
        tv.units = "seconds since 1970-01-01 00:00:00"
        tv.calendar = "standard"
        tv.bounds = "time_bnds"
        tv[:] = rec_t
        tb = nc.createVariable("time_bnds", "f8", ("time", "nv"))
        tb.long_name = "validity of the record's fitted field [start, end)"
        tb.units = tv.units
        tb[:] = rec_bnds
        wv = nc.createVariable("window", "i4", ("time",))
        wv.long_name = "index of the fit window the record belongs to"
        wv[:] = rec_win
        kv = nc.createVariable("record_kind", "i1", ("time",))
        kv.long_name = "0: start of the window's validity, 1: its middle, 2: its end"
        kv.flag_values = np.array([0, 1, 2], dtype=np.int8)
        kv.flag_meanings = "validity_start validity_middle validity_end"
        kv[:] = np.tile(np.array([0, 1, 2], dtype=np.int8), len(flows))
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
                field = np.where(g.sea, getattr(f, attr), np.nan).astype(np.float32)
                var[3 * k:3 * k + 3] = np.broadcast_to(field, (3,) + field.shape)
        for name, attr, units, long in (("E_d", "E_d_mps", "m s-1", "RMS velocity error at the fitting drifters"),
                                        ("validation_error", "validation_error_mps", "m s-1",
                                         "RMS velocity error at the validation drifters"),
                                        ("S", "S_m", "m", "mean drift position error over T_u"),
                                        ("D", "D_m2s", "m2 s-1", "diffusion coefficient from the drift error")):
            var = nc.createVariable(name, "f8", ("time",), fill_value=np.nan)
            var.units = units
            var.long_name = long
            var[:] = [float(getattr(flows[k], attr)) if math.isfinite(float(getattr(flows[k], attr))) else np.nan
                      for k in rec_win]
        st = nc.createVariable("status", str, ("time",))
        st.long_name = "fit status of the window"
        for r, k in enumerate(rec_win):
            st[r] = flows[k].status


def read_flows_netcdf(path: Path | str, scenario) -> list[FlowField]:
    """The windows of a flows.nc written by ``write_flows_netcdf`` as FlowField messages on
    the scenario grid (land 0), one per window (its start record), sorted by t_valid."""
    import netCDF4

    from services.flow_fit.fit import grid_spec

    g = scenario.grid
    out = []
    with netCDF4.Dataset(str(path)) as nc:
        t = np.asarray(nc["time"][:], dtype=float)
        kind = np.asarray(nc["record_kind"][:]) if "record_kind" in nc.variables else np.zeros(len(t), int)
        u_all, v_all = nc["u"], nc["v"]
        figures = {n: np.asarray(nc[n][:], dtype=float) for n in ("E_d", "validation_error", "S", "D")
                   if n in nc.variables}
        status = nc["status"][:] if "status" in nc.variables else ["ok"] * len(t)
        for r in np.flatnonzero(kind == 0):
            u = np.ma.filled(u_all[r], np.nan).astype(np.float32)
            v = np.ma.filled(v_all[r], np.nan).astype(np.float32)
            if u.shape != g.shape:
                raise ValueError(f"{path}: field {u.shape} is not on the scenario grid {g.shape}")
            fig = {n: float(a[r]) for n, a in figures.items()}
            out.append(FlowField(float(t[r]), grid_spec(scenario), np.nan_to_num(u), np.nan_to_num(v),
                                 status=str(status[r]), E_d_mps=fig.get("E_d", math.nan),
                                 validation_error_mps=fig.get("validation_error", math.nan),
                                 S_m=fig.get("S", math.nan), D_m2s=fig.get("D", math.nan), window=len(out)))
    return sorted(out, key=lambda f: f.t_valid_s)

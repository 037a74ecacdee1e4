"""``valun flowfit``: fit a flow offline from a CSV of drifter fixes.

    valun flowfit --drifters FIXES.csv --scenario S --out DIR [--budget-s S] [--t-end T]

CSV header ``time,id,lat,lon,ve,vn,role``: time ISO 8601 UTC (``2025-06-04T09:20:00Z``)
or Unix seconds; id the drifter id; ve/vn east/north velocity (m/s); role ``fit`` or
``validation`` (optional, default fit). The fit uses each drifter's fixes of the
averaging window (flow.averaging_window_s) before ``--t-end`` (default: the last fix).
When the file spans at least T_u before that, the drift error S is the hindcast error
of the fitted field over [t_end - T_u, t_end] (drifters integrated from their positions
at t_end - T_u) and D follows from it; otherwise S and D are null.

Writes in DIR:
- flow.nc: CF-1.8 (services.flow_fit.cf), the fused current on scenario.grid:
  ``eastward_sea_water_velocity`` and ``northward_sea_water_velocity`` (m/s) on
  (time, y, x), projected x/y coordinates (the mission's transverse Mercator, grid
  mapping ``crs``) and 2D lat/lon auxiliary coordinates, readable by xarray and by
  OpenDrift's generic CF reader;
- fit.json: E_d, validation error, S, D, evaluations, wall time, the fitted b, drifters;
- flow.png: the fused field as a quiver plot on the coastline with the measured and
  fitted vectors at the drifters.
"""
from __future__ import annotations

import argparse
import csv
import datetime as dt
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np

from shared.geo import valid_latlon
from shared.messages import DrifterFix
from shared.scenario import load_scenario

from services.flow_fit.drift import diffusion_from_scenario, drift_error, endpoints
from services.flow_fit.fit import FitResult, FlowFitError, fit_flow, flow_model, grid_spec

log = logging.getLogger("valun.flowfit")


def parse_time(s: str) -> float:
    s = s.strip()
    try:
        return float(s)
    except ValueError:
        pass
    t = dt.datetime.fromisoformat(s.replace("Z", "+00:00"))
    if t.tzinfo is None:
        t = t.replace(tzinfo=dt.timezone.utc)
    return t.timestamp()


def read_fixes_csv(path: Path, scenario) -> tuple[list[DrifterFix], list[str]]:
    """DrifterFix list from the CSV; bad rows are skipped and described in the second list."""
    fixes, errors = [], []
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        need = {"time", "id", "lat", "lon", "ve", "vn"}
        if reader.fieldnames is None or not need <= set(h.strip() for h in reader.fieldnames):
            raise ValueError(f"{path}: header must contain {sorted(need)} (got {reader.fieldnames})")
        for n, row in enumerate(reader, start=2):
            row = {k.strip(): (v or "").strip() for k, v in row.items() if k}
            try:
                t = parse_time(row["time"])
                did = int(row["id"])
                lat, lon = float(row["lat"]), float(row["lon"])
                ve, vn = float(row["ve"]), float(row["vn"])
                role = row.get("role") or "fit"
                if role not in ("fit", "validation"):
                    raise ValueError(f"role {role!r}")
                if not valid_latlon(lat, lon):
                    raise ValueError(f"position {lat}, {lon}")
            except (ValueError, KeyError) as exc:
                errors.append(f"line {n}: {exc}")
                continue
            x, y = scenario.frame.to_enu(lat, lon)
            sog = math.hypot(ve, vn) if math.isfinite(ve) and math.isfinite(vn) else math.nan
            cog = math.degrees(math.atan2(ve, vn)) % 360.0 if math.isfinite(sog) else math.nan
            fixes.append(DrifterFix(did, 0, t, lat, lon, x, y, sog, cog, ve, vn, role=role))
    fixes.sort(key=lambda f: f.t_s)
    return fixes, errors


def write_netcdf(path: Path, scenario, res: FitResult, t_valid_s: float, S_m: float = math.nan,
                 D_m2s: float = math.nan) -> None:
    """flow.nc: the fitted field as CF-1.8 (services.flow_fit.cf)."""
    from services.flow_fit.cf import write_flows_netcdf

    msg = res.to_message(t_valid_s, grid_spec(scenario), S_m=S_m, D_m2s=D_m2s)
    write_flows_netcdf(path, scenario, [msg], {"E_d_mps": float(res.E_d_mps),
                                               "validation_error_mps": float(res.validation_error_mps)})


def write_plot(path: Path, scenario, res: FitResult, title: str = "") -> None:
    """Quiver of the fused field on the coastline with measured (black) and fitted (red)
    vectors at the drifters, like the paper's fused-flow figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from shapely.geometry import MultiPolygon, Polygon

    g = scenario.grid
    fig, ax = plt.subplots(figsize=(7.5, 8))
    X, Y = g.meshgrid()
    speed = np.where(g.sea, np.hypot(res.u_mps, res.v_mps), np.nan)
    im = ax.pcolormesh(X, Y, speed, shading="auto", cmap="Blues", vmin=0)
    fig.colorbar(im, ax=ax, label="speed (m/s)", shrink=0.7)
    k = max(1, int(round(250.0 / g.cell_m)))   # one arrow per ~250 m
    sl = (slice(k // 2, None, k), slice(k // 2, None, k))
    ax.quiver(X[sl], Y[sl], res.u_mps[sl], res.v_mps[sl], color="0.3", scale=2.0, width=0.002)
    land = scenario.domain.land_m
    polys = land.geoms if isinstance(land, MultiPolygon) else [land] if isinstance(land, Polygon) else []
    for p in polys:
        xs, ys = p.exterior.xy
        ax.fill(xs, ys, color="#d8cfb8", ec="0.3", lw=0.6)
    s = res.samples
    if s is not None and len(s):
        ax.quiver(s.x_m, s.y_m, s.ve_mps, s.vn_mps, color="k", scale=1.0, width=0.005, label="measured")
        ax.quiver(s.x_m, s.y_m, res.fitted_ve_mps, res.fitted_vn_mps, color="r", scale=1.0, width=0.005,
                  label="fitted")
        val = s.roles == "validation"
        ax.scatter(s.x_m[val], s.y_m[val], marker="o", facecolors="none", edgecolors="m", s=60, label="validation")
    x0, x1, y0, y1 = g.extent_m
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title or f"fused flow, E_d {res.E_d_mps:.3f} m/s")
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _nan_to_none(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def run(scenario, fixes: list[DrifterFix], out: Path, budget_s: float | None, t_end_s: float | None) -> dict:
    fl = scenario.flow
    T_u = fl.T_u_s
    window_s = fl.averaging_window_s
    t_end = max(f.t_s for f in fixes) if t_end_s is None else t_end_s
    win = [f for f in fixes if t_end - window_s <= f.t_s <= t_end]
    res = fit_flow(scenario, win, budget_s=budget_s)
    # hindcast drift error of the fitted field over the last T_u of the file
    hist: dict[int, list] = {}
    roles: dict[int, str] = {}
    for f in fixes:
        if f.t_s <= t_end:
            hist.setdefault(f.drifter_id, []).append((f.t_s, f.x_m, f.y_m))
            roles[f.drifter_id] = f.role
    ids, a, b, d = endpoints(hist, t_end, T_u, tol_s=max(60.0, window_s))
    S = S_val = D = math.nan
    if ids:
        de = drift_error(scenario.grid, res.u_mps, res.v_mps, ids, np.array([roles[i] for i in ids]), a, b, d)
        S, S_val = de.S(), de.S("validation")
        D = diffusion_from_scenario(scenario, S, T_u)
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "scenario": scenario.name, "t_valid_s": t_end, "E_d_mps": res.E_d_mps,
        "validation_error_mps": res.validation_error_mps, "S_m": S, "S_validation_m": S_val, "D_m2s": D,
        "D_estimator": fl.D_estimator, "evaluations": res.evaluations,
        "surrogate_evaluations": res.surrogate_evaluations, "wall_s": res.wall_s, "n_fit": res.n_fit,
        "n_validation": res.n_validation, "b": res.b.tolist(),
        "b_layout": "bounded (w_t1, p1, ..., w_tn, pn) then open (same); w_t m/s counter-clockwise, p m^2/s^2",
        "drifters": [
            {"id": int(i), "role": str(r), "x_m": float(x), "y_m": float(y), "ve_mps": float(ve), "vn_mps": float(vn),
             "fitted_ve_mps": float(fe), "fitted_vn_mps": float(fn)}
            for i, r, x, y, ve, vn, fe, fn in zip(res.samples.ids, res.samples.roles, res.samples.x_m, res.samples.y_m,
                                                   res.samples.ve_mps, res.samples.vn_mps, res.fitted_ve_mps,
                                                   res.fitted_vn_mps)],
        "rejected": {str(k): v for k, v in res.samples.rejected.items()},
    }
    summary = {k: _nan_to_none(v) for k, v in summary.items()}
    write_netcdf(out / "flow.nc", scenario, res, t_end, S, D)
    (out / "fit.json").write_text(json.dumps(summary, indent=2))
    write_plot(out / "flow.png", scenario, res,
               f"{scenario.name} {scenario.unix_to_clock(t_end)}: E_d {res.E_d_mps:.3f} m/s, "
               f"validation {res.validation_error_mps:.3f} m/s")
    return summary


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="valun flowfit", description=__doc__.split("\n\n")[0])
    ap.add_argument("--drifters", required=True, type=Path, help="CSV: time,id,lat,lon,ve,vn,role")
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--budget-s", type=float, default=None)
    ap.add_argument("--t-end", default=None, help="end of the fitting window (ISO or Unix s; default last fix)")
    args = ap.parse_args(argv)
    scenario = load_scenario(args.scenario)
    try:
        fixes, errors = read_fixes_csv(args.drifters, scenario)
    except (OSError, ValueError) as exc:
        print(f"valun flowfit: {exc}", file=sys.stderr)
        return 2
    for e in errors[:20]:
        log.warning("skipped %s", e)
    if errors:
        log.warning("%d bad rows skipped", len(errors))
    if not fixes:
        print("valun flowfit: no valid fixes", file=sys.stderr)
        return 2
    flow_model(scenario)
    try:
        summary = run(scenario, fixes, args.out, args.budget_s, parse_time(args.t_end) if args.t_end else None)
    except FlowFitError as exc:
        print(f"valun flowfit: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({k: summary[k] for k in ("E_d_mps", "validation_error_mps", "S_m", "D_m2s", "evaluations",
                                               "wall_s")}))
    return 0

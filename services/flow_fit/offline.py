"""``valun flowfit``: fit a flow offline from a CSV of drifter fixes.

    valun flowfit --drifters FIXES.csv --scenario S --out DIR [--budget-s S] [--t-end T]
                  [--method tr-lsq|paper]

CSV header ``time,id,lat,lon,ve,vn,role`` (services.mission.fixes, the one reader):
time ISO 8601 UTC (``2025-06-04T09:20:00Z``) or Unix seconds; id any text (a name, an
MMSI); ve/vn east/north velocity (m/s); role ``fit``, ``validation`` or empty (= fit).
The fit uses each drifter's fixes of the sample window (services.flow_fit.fit
.sample_window_s) before ``--t-end`` (default: the last fix). When the file spans at
least T_u before that, the drift error S is the hindcast error of the fitted field over
[t_end - T_u, t_end] (drifters integrated from their positions at t_end - T_u) and D
(the paper's scalar, and the per-cell field of services.flow_fit.uncertainty) follows
from it; otherwise S and D are null (the D field then has no drift-error part).

Writes in DIR:
- flow.nc: CF-1.8 (services.flow_fit.cf), the fused current on scenario.grid:
  ``eastward_sea_water_velocity`` and ``northward_sea_water_velocity`` (m/s) on
  (time, y, x), projected x/y coordinates (the mission's transverse Mercator, grid
  mapping ``crs``) and 2D lat/lon auxiliary coordinates, readable by xarray and by
  OpenDrift's generic CF reader;
- fit.json: E_d, validation error, S, D, the IDW blend's weight and power, evaluations, wall
  time, the fitted b, drifters;
- flow.png: the fused field as a quiver plot on the coastline with the measured and
  fitted vectors at the drifters.
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np

from shared.drift import diffusion_from_scenario
from shared.messages import DrifterFix
from shared.scenario import load_scenario

from services.flow_fit.drift import lagged_drift_error
from services.flow_fit.fit import (METHODS, FitResult, FlowFitError, estimate_flow, flow_model, grid_spec,
                                   sample_window_s)
from services.flow_fit.uncertainty import diffusion_for_scenario_fit
from services.mission.fixes import parse_time, read_fixes

log = logging.getLogger("valun.flowfit")


def read_fixes_csv(path: Path, scenario) -> tuple[list[DrifterFix], list[str]]:
    """DrifterFix list from the CSV (services.mission.fixes.read_fixes, the one reader);
    bad rows are skipped and described in the second list."""
    got = read_fixes(path, scenario.frame)
    return got.fixes, got.errors


def write_netcdf(path: Path, scenario, res: FitResult, t_valid_s: float, S_m: float = math.nan,
                 D_m2s: float = math.nan, D_field_m2s: np.ndarray | None = None) -> None:
    """flow.nc: the fitted field as CF-1.8 (services.flow_fit.cf)."""
    from services.flow_fit.cf import write_flows_netcdf

    msg = res.to_message(t_valid_s, grid_spec(scenario), S_m=S_m, D_m2s=D_m2s, D_field_m2s=D_field_m2s)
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


def run(scenario, fixes: list[DrifterFix], out: Path, budget_s: float | None, t_end_s: float | None,
        method: str = "tr-lsq", labels: dict[int, str] | None = None) -> dict:
    fl = scenario.flow
    T_u = float(fl.T_u_s)
    window_s = sample_window_s(scenario, None if method != "paper" else False)
    t_end = max(f.t_s for f in fixes) if t_end_s is None else t_end_s
    win = [f for f in fixes if t_end - window_s <= f.t_s <= t_end]
    res = estimate_flow(scenario, win, method, budget_s=budget_s)
    labels = labels or {}
    # hindcast drift error of the fitted field over the last T_u of the file
    hist: dict[int, list] = {}
    roles: dict[int, str] = {}
    for f in fixes:
        if f.t_s <= t_end:
            hist.setdefault(f.drifter_id, []).append((f.t_s, f.x_m, f.y_m))
            roles[f.drifter_id] = f.role
    de = lagged_drift_error(scenario.grid, res.u_mps, res.v_mps, hist, roles, t_end, T_u, tol_s=max(60.0, window_s))
    S = S_val = D = math.nan
    errs = starts = None
    if de is not None:
        S, S_val = de.S(), de.S("validation")
        D = diffusion_from_scenario(scenario, S, T_u)
        fit_k = de.roles != "validation"
        errs, starts = de.error_m[fit_k], de.start_xy_m[fit_k]
    D_field, D_res = diffusion_for_scenario_fit(scenario, res, T_u, errs, starts)
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "scenario": scenario.name, "t_valid_s": t_end, "E_d_mps": res.E_d_mps,
        "validation_error_mps": res.validation_error_mps, "S_m": S, "S_validation_m": S_val, "D_m2s": D,
        "D_estimator": fl.D_estimator, "D_inflation": fl.D_inflation, "method": res.method,
        "E_d_surrogate_mps": res.E_d_surrogate_mps,
        "cv": None if res.cv is None else {"lambda_mps": res.cv.lam_mps, "kind": res.cv.kind,
                                           "length_m": res.cv.length_m, "sigma_mps": res.cv.sigma_mps,
                                           "score_mps": res.cv.score_mps,
                                           "surrogate_weight": res.cv.weight},
        "idw_weight": res.idw_weight, "idw_power": res.idw_power,
        "D_res_m2s": D_res,
        "D_field_m2s": None if D_field is None else {
            "min": float(D_field[scenario.grid.sea].min()), "mean": float(D_field[scenario.grid.sea].mean()),
            "max": float(D_field[scenario.grid.sea].max())},
        "evaluations": res.evaluations,
        "surrogate_evaluations": res.surrogate_evaluations, "wall_s": res.wall_s, "n_fit": res.n_fit,
        "n_validation": res.n_validation, "b": res.b.tolist(),
        "b_layout": "bounded (w_t1, p1, ..., w_tn, pn) then open (same); w_t m/s counter-clockwise, p m^2/s^2",
        "drifters": [
            {"id": labels.get(int(i), str(int(i))), "role": str(r), "x_m": float(x), "y_m": float(y), "ve_mps": float(ve), "vn_mps": float(vn),
             "fitted_ve_mps": float(fe), "fitted_vn_mps": float(fn)}
            for i, r, x, y, ve, vn, fe, fn in zip(res.samples.ids, res.samples.roles, res.samples.x_m, res.samples.y_m,
                                                   res.samples.ve_mps, res.samples.vn_mps, res.fitted_ve_mps,
                                                   res.fitted_vn_mps)],
        "rejected": {labels.get(int(k), str(k)): v for k, v in res.samples.rejected.items()},
    }
    summary = {k: _nan_to_none(v) for k, v in summary.items()}
    write_netcdf(out / "flow.nc", scenario, res, t_end, S, D, D_field)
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
    ap.add_argument("--method", choices=METHODS, default="tr-lsq",
                    help="tr-lsq: trust-region least squares + correction + spread (default); paper: PSO on full solves")
    args = ap.parse_args(argv)
    scenario = load_scenario(args.scenario)
    try:
        got = read_fixes(args.drifters, scenario.frame)
        fixes, errors = got.fixes, got.errors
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
        summary = run(scenario, fixes, args.out, args.budget_s, parse_time(args.t_end) if args.t_end else None,
                      args.method, got.labels)
    except FlowFitError as exc:
        print(f"valun flowfit: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({k: summary[k] for k in ("E_d_mps", "validation_error_mps", "S_m", "D_m2s", "evaluations",
                                               "wall_s")}))
    return 0

"""Benchmarks of the flow-fit core, printing one JSON document.

``valun bench solver [--n 128]``: lid-driven cavity at Re 100 and 1000 against Ghia,
Ghia & Shin (1982) (max |deviation| on their centre-line tables), solve times, and the
cold/warm solve time of each base model of the scenario.

``valun bench flowfit [--deployment A] [--t HH:MM] [--plain-budget-s 60] [--full]``:
synthetic fixes from the sea simulator's truth (simulators.sea.truth: the deployment's
drifters advected by the truth current, velocity noise 1 cm/s, GPS noise from the
scenario), one fit window ending at --t (default: mission 1 start), then for the
surrogate-accelerated fit, the plain PSO on full solves (paper's procedure, given
--plain-budget-s; --full gives it the paper's 600 s) and two interpolation baselines
on the same fixes (inverse-distance weighting, thin-plate RBF): fit wall time, E_d,
validation velocity error, the 10-minute position error of the validation drifters
(integrated from their true position at t through each field, against the truth), and
the field's RMS error against the truth over the sea within the open model's circle.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

import numpy as np

from shared.scenario import load_scenario


def _jsonable(o):
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.floating, float)):
        return None if not math.isfinite(float(o)) else float(f"{float(o):.6g}")
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    return o


def _load() -> float | None:
    """1-minute load average: wall times on a shared machine need it beside them."""
    try:
        import os
        return os.getloadavg()[0]
    except OSError:
        return None


# --------------------------------------------------------------------------------------
def solver_main(argv: list[str]) -> int:
    from services.flow_fit.cavity import run_cavity
    from services.flow_fit.fit import flow_model

    ap = argparse.ArgumentParser(prog="valun bench solver")
    ap.add_argument("--n", type=int, default=128, help="cavity cells per side")
    ap.add_argument("--scenario", default="valun_bay")
    args = ap.parse_args(argv)
    out: dict = {"bench": "solver", "load_average_1min_at_start": _load(), "reference": "Ghia, Ghia & Shin 1982, Tables I-II", "cavity": []}
    for re, cont in ((100, ()), (1000, (400,))):
        r = run_cavity(args.n, re, cont)
        out["cavity"].append({"re": re, "n": r.n, "max_dev_u": r.max_dev_u, "max_dev_v": r.max_dev_v,
                              "max_dev": r.max_dev, "solve_s": r.solve_s, "newton_iterations": r.newton_iterations,
                              "continuation_re": list(cont)})
    scenario = load_scenario(args.scenario)
    t0 = time.perf_counter()
    fm = flow_model(scenario)
    out["model_build_s"] = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    b = 0.5 * rng.uniform(fm.lo, fm.hi)
    models = {}
    for m, bm in zip(fm.models, fm.split(b)):
        t0 = time.perf_counter()
        sol = m.ns.solve(m.q_of(bm), tol=fm.tol, u_ref_mps=fm.u_ref)
        cold = time.perf_counter() - t0
        db = 0.05 * rng.uniform(-1, 1, bm.size) * np.abs(fm.split(fm.hi)[0])
        t0 = time.perf_counter()
        pred = sol.x + m.sensitivity(sol) @ db
        warm_sol = m.ns.solve(m.q_of(bm + db), x0=pred, tol=fm.tol, u_ref_mps=fm.u_ref, tau0_s=np.inf)
        warm = time.perf_counter() - t0
        models[m.name] = {"unknowns": m.dom.n, "open_cells": m.dom.n_open, "cold_solve_s": cold,
                          "cold_iterations": sol.iterations, "warm_solve_s": warm,
                          "warm_iterations": warm_sol.iterations,
                          "max_divergence_per_s": float(np.abs(m.ns.divergence(sol.x)).max())}
    out["base_models"] = models
    out["load_average_1min_at_end"] = _load()
    print(json.dumps(_jsonable(out), indent=2))
    return 0


# --------------------------------------------------------------------------------------
def idw_field(grid, xs, ys, us, vs, power: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Inverse-distance-weighted drifter velocities at every cell of ``grid`` (0 on land)."""
    X, Y = grid.meshgrid()
    d2 = (X[..., None] - xs) ** 2 + (Y[..., None] - ys) ** 2
    w = 1.0 / np.maximum(d2, 1.0) ** (power / 2)
    u = (w * us).sum(-1) / w.sum(-1)
    v = (w * vs).sum(-1) / w.sum(-1)
    return np.where(grid.sea, u, 0.0), np.where(grid.sea, v, 0.0)


def rbf_field(grid, xs, ys, us, vs, smoothing: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Thin-plate-spline RBF interpolation (scipy RBFInterpolator, linear trend)."""
    from scipy.interpolate import RBFInterpolator

    X, Y = grid.meshgrid()
    pts = np.column_stack([xs, ys]) / 1000.0
    f = RBFInterpolator(pts, np.column_stack([us, vs]), kernel="thin_plate_spline", smoothing=smoothing)
    vals = f(np.column_stack([X.ravel(), Y.ravel()]) / 1000.0)
    u, v = vals[:, 0].reshape(grid.shape), vals[:, 1].reshape(grid.shape)
    return np.where(grid.sea, u, 0.0), np.where(grid.sea, v, 0.0)


def _velocity_rms(grid, u, v, xs, ys, us, vs) -> float:
    if len(xs) == 0:
        return math.nan
    du = grid.bilinear(u, xs, ys) - us
    dv = grid.bilinear(v, xs, ys) - vs
    return float(np.sqrt(np.mean(du * du + dv * dv)))


def main(argv: list[str]) -> int:
    from simulators.sea.truth import SeaTruthModel

    from services.flow_fit.drift import advect_rk4
    from services.flow_fit.fit import fit_flow, fit_plain_pso, flow_model, sample_drifters
    from services.flow_fit.synthetic import truth_fixes

    ap = argparse.ArgumentParser(prog="valun bench flowfit")
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--deployment", default="A", help="drifter deployment")
    ap.add_argument("--t", default=None, help="end of the fit window, local HH:MM (default: mission 1 start)")
    ap.add_argument("--budget-s", type=float, default=None, help="surrogate fit budget (default flow.fit_budget_s)")
    ap.add_argument("--plain-budget-s", type=float, default=60.0, help="plain PSO budget")
    ap.add_argument("--full", action="store_true", help="give the plain PSO the paper's 600 s")
    ap.add_argument("--skip-plain", action="store_true")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--open-centre", choices=("box", "search"), default="box",
                    help="centre of the open model: box centre (default) or the deployment's search area")
    ap.add_argument("--open-radius-m", type=float, default=None)
    ap.add_argument("--regularization-mps", type=float, default=None, help="flow.fit_regularization_mps")
    args = ap.parse_args(argv)
    scenario = load_scenario(args.scenario)
    fl = scenario.flow
    if args.open_centre == "search":
        dep = next((d for d in scenario.deployments if d.name == args.deployment), scenario.deployments[0])
        fl = dataclasses.replace(fl, open_centre_m=tuple(scenario.frame.to_enu(dep.center.lat, dep.center.lon)))
    if args.open_radius_m is not None:
        fl = dataclasses.replace(fl, open_radius_m=float(args.open_radius_m))
    if args.regularization_mps is not None:
        fl = dataclasses.replace(fl, fit_regularization_mps=float(args.regularization_mps))
    scenario = dataclasses.replace(scenario, flow=fl)
    T_u = fl.T_u_s
    window_s = fl.averaging_window_s
    t = scenario.clock_to_unix(args.t) if args.t else scenario.missions[0].start_s
    truth = SeaTruthModel(scenario)
    t_gen = time.perf_counter()
    fixes, tracks = truth_fixes(scenario, truth, args.deployment, t - window_s, t + T_u, seed=args.seed)
    gen_s = time.perf_counter() - t_gen
    fit_fixes = [f for f in fixes if f.t_s <= t]
    s = sample_drifters(scenario, fit_fixes)
    fit_sel, val_sel = s.roles == "fit", s.roles == "validation"
    grid = scenario.grid
    # truth positions at t and t + T_u of the validation drifters
    val_ids = [int(i) for i in s.ids[val_sel]]
    def at(did, tt):
        tr = tracks[did]
        k = int(np.argmin(np.abs(tr[:, 0] - tt)))
        return tr[k, 1:3]
    z0 = np.array([at(i, t) for i in val_ids]).reshape(-1, 2)
    z1 = np.array([at(i, t + T_u) for i in val_ids]).reshape(-1, 2)
    fm = flow_model(scenario)
    circle = np.hypot(*(np.stack(grid.meshgrid()) - np.array(fm.open.cp_xy_m.mean(0))[:, None, None])) \
        <= fl.open_radius_m
    region = grid.sea & circle
    tu, tv = truth.velocity_on_grid(t)

    def score(u, v) -> dict:
        pos = advect_rk4(grid, u, v, z0, T_u) if len(z0) else np.zeros((0, 2))
        return {
            "E_d_mps": _velocity_rms(grid, u, v, s.x_m[fit_sel], s.y_m[fit_sel], s.ve_mps[fit_sel], s.vn_mps[fit_sel]),
            "validation_error_mps": _velocity_rms(grid, u, v, s.x_m[val_sel], s.y_m[val_sel], s.ve_mps[val_sel],
                                                  s.vn_mps[val_sel]),
            "validation_position_error_10min_m": float(np.hypot(*(pos - z1).T).mean()) if len(z0) else None,
            "field_rms_error_vs_truth_mps": float(np.sqrt(np.mean((u - tu)[region] ** 2 + (v - tv)[region] ** 2))),
        }

    out: dict = {"bench": "flowfit", "load_average_1min_at_start": _load(), "scenario": scenario.name,
                 "open_centre": args.open_centre, "open_radius_m": fl.open_radius_m,
                 "regularization_mps": fl.fit_regularization_mps, "deployment": args.deployment,
                 "t_valid": scenario.unix_to_clock(t), "n_fit": int(fit_sel.sum()), "n_validation": int(val_sel.sum()),
                 "fixes": len(fit_fixes), "fix_generation_s": gen_s}
    # zero-current reference: what "no model" scores
    out["zero_flow"] = score(np.zeros(grid.shape), np.zeros(grid.shape))
    # surrogate-accelerated fit (cold: no previous window)
    c0 = time.process_time()
    res = fit_flow(scenario, fit_fixes, budget_s=args.budget_s, seed=args.seed)
    cpu = time.process_time() - c0
    sur = score(res.u_mps, res.v_mps)
    sur.update(wall_s=res.wall_s, cpu_s=cpu, evaluations=res.evaluations, surrogate_evaluations=res.surrogate_evaluations,
               E_d_model_mps=res.E_d_mps, history=[[round(a, 2), n, e] for a, n, e in res.history])
    out["surrogate"] = sur
    # warm start from the same window (as the service does window after window)
    c0 = time.process_time()
    res2 = fit_flow(scenario, fit_fixes, previous=res, budget_s=args.budget_s, seed=args.seed + 1)
    out["surrogate_warm"] = {"wall_s": res2.wall_s, "cpu_s": time.process_time() - c0,
                             "evaluations": res2.evaluations, "E_d_model_mps": res2.E_d_mps}
    # base model solve times at the fitted b
    solve = {}
    for m, bm in zip(fm.models, fm.split(res.b)):
        t0 = time.perf_counter()
        sol = m.ns.solve(m.q_of(bm), tol=fm.tol, u_ref_mps=fm.u_ref)
        solve[m.name] = {"cold_solve_s": time.perf_counter() - t0, "iterations": sol.iterations}
    out["base_model_solve"] = solve
    if not args.skip_plain:
        budget = 600.0 if args.full else args.plain_budget_s
        c0 = time.process_time()
        pl = fit_plain_pso(scenario, fit_fixes, budget_s=budget, seed=args.seed)
        ps = score(pl.u_mps, pl.v_mps)
        ps["cpu_s"] = time.process_time() - c0
        # E_d vs time, thinned
        hist = pl.history
        marks = sorted({0, len(hist) - 1, *[int(k) for k in np.linspace(0, len(hist) - 1, 12)]})
        ps.update(budget_s=budget, wall_s=pl.wall_s, evaluations=pl.evaluations, E_d_model_mps=pl.E_d_mps,
                  E_d_vs_time=[[round(hist[k][0], 1), hist[k][1], hist[k][2]] for k in marks])
        # when did the plain PSO first reach the surrogate's E_d?
        reach = next((h[0] for h in hist if h[2] <= res.E_d_mps), None)
        ps["time_to_reach_surrogate_E_d_s"] = reach
        out["plain_pso"] = ps
    xs, ys = s.x_m[fit_sel], s.y_m[fit_sel]
    us, vs = s.ve_mps[fit_sel], s.vn_mps[fit_sel]
    t0 = time.perf_counter()
    iu, iv = idw_field(grid, xs, ys, us, vs)
    out["idw"] = {**score(iu, iv), "wall_s": time.perf_counter() - t0}
    t0 = time.perf_counter()
    ru, rv = rbf_field(grid, xs, ys, us, vs)
    out["rbf"] = {**score(ru, rv), "wall_s": time.perf_counter() - t0}
    best_base = min(out["idw"]["validation_error_mps"], out["rbf"]["validation_error_mps"])
    out["surrogate_beats_baselines_on_validation_velocity"] = bool(sur["validation_error_mps"] < best_base)
    best_pos = min(out["idw"]["validation_position_error_10min_m"], out["rbf"]["validation_position_error_10min_m"])
    out["surrogate_beats_baselines_on_validation_position"] = bool(sur["validation_position_error_10min_m"] < best_pos)
    if "plain_pso" in out:
        out["surrogate_E_d_not_worse_than_plain_pso"] = bool(res.E_d_mps <= out["plain_pso"]["E_d_model_mps"])
    out["load_average_1min_at_end"] = _load()
    print(json.dumps(_jsonable(out), indent=2))
    return 0

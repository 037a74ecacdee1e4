"""Benchmarks of the flow-fit core, printing one JSON document.

``valun bench solver [--n 128]``: lid-driven cavity at Re 100 and 1000 against Ghia,
Ghia & Shin (1982) (max |deviation| on their centre-line tables), solve times, and the
cold/warm solve time of each base model of the scenario.

``valun bench flowfit [--truths 8] [--deployment A] [--t HH:MM] [--paper-budget-s 30]
[--out FILE]``: N truth flows of the sea simulator (simulators.sea.truth with the
scenario's [truth] table varied: seed, weak/strong coast-following current, eddy on/off
and its sense, tide phase; ``TRUTHS``), each observed by the deployment's drifters as
in the paper (9 fitting, 3 validation; fixes every 10 s, velocity noise 1 cm/s, GPS
noise from the scenario) up to the window end t (default: mission 1 start). Methods,
all on the same fixes: ``default`` (services.flow_fit.fit.fit_flow: the surrogate +
correction blended with IDW, flow.fit_idw_weight), ``model_unblended`` (the same before the
blend), ``paper`` (PSO on full solves, --paper-budget-s), ``ensemble_mean`` (the default's
bootstrap mean), ``idw`` and ``rbf`` (their power / smoothing chosen by the same
leave-one-drifter-out cross-validation on the fitting drifters, on the default's samples),
``idw_coast`` (that IDW with its coast-normal part removed, the blend's) and ``zero``;
``idw_trend`` and ``default_trend`` (tried, not kept: those fields changing in time with
the fitting drifters' velocity trend, interpolated by the same IDW); and four bounds
that read the truth (not estimators): ``bound_truth_steady`` (the truth at t held
steady), ``bound_truth_trend`` (the truth at t changing with its own local trend, a
perfectly known linear change), ``bound_truth_tide_trend`` (the same with the tide's
change only: a perfect tidal forecast) and ``bound_truth_without_random`` (the steady truth
without its random small-scale current, ``noise_speed_mps`` at ``noise_length_m``):
references, not strict lower bounds (docs/flowfit.md). With a new field every T_u, as the
GCS's m sees them (off with ``--no-sequence``): ``default_sequence`` (the service's own
windows, services.flow_fit.windows.FlowWindows, run over the fixes from an hour before t
to 50 min after, each window on the fixes up to its end), ``idw_sequence`` (IDW refitted
every T_u) and ``bound_truth_sequence`` (the truth at each window's end held for its T_u):
the validation drifters carried from t through each field for its T_u; a sequence row's
ratios are to ``idw_sequence``; and the calibration of that sequence with the GCS's law
(``default_sequence_D_field``: each field's D grown with the particles' age since t by the
window's sequence exponent, shared.drift.diffusion_factor) and with each field's D alone
(``default_sequence_D_field_per_window``, the law before).
Per truth and method: validation velocity RMSE, the validation drifters' position
error after 10 and 60 min (integrated from their true position at t through the steady
field, against the truth), the far-field error (RMS against the truth over the sea
cells beyond 1 km from every fitting drifter), fit wall time; the calibration of the
drifted point distributions (services.flow_fit.uncertainty) with the per-cell D of the
default (also with the scenario's D_min floor always applied, and with the cross-validated
held-out error as a floor of the velocity variance) and with the paper's D = S^2/(4 T_u):
the fraction of validation-drifter positions inside the 50 % and 90 % regions after
10 and 60 min, with its Wilson 95 % interval (each case its own particle draw). Then
mean and spread over the truths, the per-truth ratios to IDW, the ratio of the means to
IDW's with a paired bootstrap 95 % interval over the truths, and the issue's goals, on the
default (``goals``) and on each bound (``goals_on_bounds``: a goal that the truth's own
field misses is out of reach of an estimate of that kind). Per truth also the distance of
each validation drifter from the nearest fitting drifter at t (``validation_nearest_fit_m``).
``valun bench flowfit --summarize A.json [B.json ...] [--out F]``: no runs; the per-truth
results of those files pooled and summarised the same way (e.g. the reported truths with
a confirmation run on fresh ones). ``--markdown MD`` (a run or --summarize) also writes
the summary as docs/flowfit.md's tables (``markdown``: methods, calibration, the goals on
the default and the bounds, one row per truth), so the docs are the JSON's figures. Per truth also the RMS of the truth and of each of its
parts beyond 1 km from the fitting drifters (``far_field_truth_rms_mps``: circulation,
eddy, random, tide). ``valun bench flowfit --truth-parts-only [--truths N] [--first-truth
K]``: no fits, seconds: those parts and the random current's spatial correlation at 100-700
m (``velocity_correlation``), per truth and averaged: what an estimate could know where.
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".

A bench entry point, one of the declared exceptions to the layering (tests/test_layers.py):
it imports the sea simulator's truth; the flow-fit service itself never does.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
import zlib

import numpy as np

from shared.scenario import load_scenario, wilson_interval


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
def _velocity_rms(grid, u, v, xs, ys, us, vs) -> float:
    if len(xs) == 0:
        return math.nan
    du = grid.bilinear(u, xs, ys) - us
    dv = grid.bilinear(v, xs, ys) - vs
    return float(np.sqrt(np.mean(du * du + dv * dv)))


# The truths of ``valun bench flowfit``: overrides of the scenario's [truth] table
# (simulators.sea.truth.TruthParams); the i-th truth for i >= len uses entry i mod len
# with the seed + 100 * (i // len).
TRUTHS = (
    {"seed": 7},                                                                   # the scenario's own
    {"seed": 8, "mean_speed_mps": 0.04, "tidal_phase_deg": 90.0},                  # weak current
    {"seed": 9, "mean_speed_mps": 0.14, "tidal_phase_deg": 180.0},                 # strong current
    {"seed": 10, "eddy_speed_mps": 0.0, "tidal_phase_deg": 270.0},                 # no eddy
    {"seed": 11, "mean_speed_mps": 0.04, "eddy_speed_mps": 0.0},                   # weak, no eddy
    {"seed": 12, "mean_speed_mps": 0.14, "eddy_speed_mps": 0.15, "tidal_phase_deg": 90.0},
    {"seed": 13, "eddy_sign": 1.0, "tidal_phase_deg": 180.0},                      # cyclonic eddy
    {"seed": 14, "mean_speed_mps": 0.14, "eddy_speed_mps": 0.0, "tidal_phase_deg": 270.0},
)


def truth_overrides(i: int) -> dict:
    d = dict(TRUTHS[i % len(TRUTHS)])
    d["seed"] = int(d["seed"]) + 100 * (i // len(TRUTHS))
    return d


def _rbf_points(xs, ys, us, vs, smoothing, X, Y):
    from scipy.interpolate import RBFInterpolator

    f = RBFInterpolator(np.column_stack([xs, ys]) / 1000.0, np.column_stack([us, vs]), kernel="thin_plate_spline",
                        smoothing=smoothing)
    vals = f(np.column_stack([np.ravel(X), np.ravel(Y)]) / 1000.0)
    return vals[:, 0].reshape(np.shape(X)), vals[:, 1].reshape(np.shape(X))


def _stats(vals) -> dict:
    a = np.array([v for v in vals if v is not None and math.isfinite(v)], float)
    if not a.size:
        return {"mean": None, "std": None, "min": None, "max": None, "n": 0}
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if a.size > 1 else 0.0,
            "min": float(a.min()), "max": float(a.max()), "n": int(a.size)}


def _paired_ratio_ci(a, b, n_boot: int = 2000, seed: int = 0) -> list[float] | None:
    """95 % percentile-bootstrap interval of mean(a) / mean(b) over truths resampled in
    pairs (the same truths for both methods)."""
    a, b = np.asarray([np.nan if x is None else x for x in a], float), np.asarray(b, float)
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    if len(a) < 2:
        return None
    idx = np.random.default_rng(seed).integers(0, len(a), (n_boot, len(a)))
    r = a[idx].mean(1) / np.maximum(b[idx].mean(1), 1e-12)
    return [float(np.percentile(r, 2.5)), float(np.percentile(r, 97.5))]


def far_field_parts(truth, far: np.ndarray, t: float) -> dict[str, float]:
    """RMS speed (m/s) over the cells ``far`` of the truth at t and of each of its parts
    (simulators.sea.truth.SeaTruthModel.components_on_grid): what an estimate there would
    have to know. IDW's far-field error is about the total (it knows none of it)."""
    u, v = truth.velocity_on_grid(t)
    rms = lambda a, b: float(np.sqrt(np.mean(a[far] ** 2 + b[far] ** 2))) if far.any() else math.nan  # noqa: E731
    return {"total": rms(u, v), **{k: rms(*uv) for k, uv in truth.components_on_grid(t).items()}}


def _fit_drifters_far_mask(scenario, truth, deployment: str, t: float) -> np.ndarray:
    """Sea cells beyond 1 km from every fitting drifter of ``deployment`` at t (true positions)."""
    dep = next(d for d in scenario.drifter_deployments if d.name == deployment)
    fit_ids = {d.id for d in dep.drifters if d.role == "fit"}
    ids, xy = truth.drifter_positions(deployment, t)
    k = np.array([int(i) in fit_ids for i in ids], bool)
    X, Y = scenario.grid.meshgrid()
    dmin = np.min(np.hypot(X[..., None] - xy[k, 0], Y[..., None] - xy[k, 1]), axis=-1)
    return scenario.grid.sea & (dmin > 1000.0)


CORRELATION_LAGS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 700.0)


def velocity_correlation(grid, u: np.ndarray, v: np.ndarray, lags_m=CORRELATION_LAGS_M) -> dict[str, float]:
    """Spatial correlation of a velocity field over the sea cells at each lag (m): the mean
    over u and v and over east and north shifts of sum(a(x) a(x + lag)) / sqrt(sum a^2 sum
    a(x + lag)^2), pairs with both cells at sea. For the random current: how much one
    drifter's velocity says about that part at a point ``lag`` away (its square is the
    share of the variance an optimal linear estimate from that one drifter removes)."""
    sea = grid.sea
    out = {}
    for lag in lags_m:
        k = int(round(lag / grid.cell_m))
        vals = []
        for a in (u, v):
            for ax in (0, 1):
                lo = [slice(None), slice(None)]
                hi = [slice(None), slice(None)]
                lo[ax], hi[ax] = slice(0, -k if k else None), slice(k, None)
                m = sea[tuple(lo)] & sea[tuple(hi)]
                x, y = a[tuple(lo)][m], a[tuple(hi)][m]
                vals.append(float(np.sum(x * y) / math.sqrt(float(np.sum(x * x) * np.sum(y * y)))))
        out[f"{lag:g}"] = float(np.mean(vals))
    return out


def truth_parts_main(scenario, first: int, n: int, deployment: str, t: float) -> dict:
    """``--truth-parts-only``: per truth, the far field's parts (no fits; seconds)."""
    from simulators.sea.truth import SeaTruthModel

    rows = []
    for i in range(first, first + n):
        ov = truth_overrides(i)
        sc = dataclasses.replace(scenario, truth=dataclasses.replace(scenario.truth, **ov))
        truth = SeaTruthModel(sc)
        rows.append({"truth": ov, "far_field_truth_rms_mps": far_field_parts(
            truth, _fit_drifters_far_mask(sc, truth, deployment, t), t),
            "random_velocity_correlation": velocity_correlation(sc.grid, *truth.noise_velocity_on_grid(t))})
    mean = lambda key: {k: float(np.mean([r[key][k] for r in rows])) for k in rows[0][key]} if rows else {}  # noqa: E731
    return {"bench": "flowfit_truth_parts", "first_truth": first, "truths": n, "t_valid": scenario.unix_to_clock(t),
            "deployment": deployment, "per_truth": rows, "far_field_mean_rms_mps": mean("far_field_truth_rms_mps"),
            "random_velocity_correlation_mean": mean("random_velocity_correlation")}


def kriged_random_bound(truth, grid, t_s: float, x_m, y_m, ve_mps, vn_mps, se_mps) -> tuple[np.ndarray, np.ndarray]:
    """A bound, not an estimator (it reads the truth): the truth at ``t_s`` without its random
    current, plus that random current estimated from drifter samples (positions ENU m,
    velocities m/s, their standard errors) by the posterior mean of a Gaussian process with the
    random current's own law: the simulator draws it as the velocity of psi = c(d) g, g white
    noise smoothed by a Gaussian of standard deviation ``noise_length_m`` (so a
    squared-exponential covariance of length sqrt(2) noise_length_m), c = 1 - exp(-d /
    ``coast_taper_m``) (simulators.sea.truth), which is residual.StreamGP's prior exactly; its
    velocity scale is the truth's random current's RMS per component where c ~ 1. For a
    Gaussian field that posterior mean is the least-squares best estimate of the random part
    from these samples (Rasmussen & Williams 2006, sec. 2.2): what an estimate that knew every
    other part of the flow exactly could reach. (u, v) on ``grid`` [ny, nx], 0 on land."""
    from services.flow_fit.residual import StreamGP

    p = truth.params
    tu, tv = truth.velocity_on_grid(t_s)
    nu, nv = truth.noise_velocity_on_grid(t_s)
    su, sv = np.where(grid.sea, tu - nu, 0.0), np.where(grid.sea, tv - nv, 0.0)
    interior = grid.sea & (grid.distance_to_coast_m > 5.0 * p.coast_taper_m)
    sigma_v = float(np.sqrt(np.mean(nu[interior] ** 2 + nv[interior] ** 2) / 2.0))
    x, y = np.asarray(x_m, float), np.asarray(y_m, float)
    if len(x) == 0 or sigma_v <= 0.0:
        return su, sv
    gp = StreamGP(grid, math.sqrt(2.0) * p.noise_length_m, sigma_v, coast_length_m=p.coast_taper_m)
    post = gp.condition(x, y, np.asarray(ve_mps, float) - grid.bilinear(su, x, y),
                        np.asarray(vn_mps, float) - grid.bilinear(sv, x, y),
                        np.asarray(se_mps, float) ** 2 + 1e-6)
    gu, gv = post.grid_mean(grid)
    return su + gu, sv + gv


def run_truth(scenario, overrides: dict, deployment: str, t: float, paper_budget_s: float, budget_s, seed: int,
              n_particles: int = 300, skip_paper: bool = False, blend_weights: tuple[float, ...] = (),
              sequence: bool = True, bounds_only: bool = False) -> dict:
    """Every method on one truth flow (module docstring); a dict of figures. ``bounds_only``:
    no fits (seconds): the baselines (zero, IDW, RBF, IDW refitted every T_u) and the bounds."""
    import copy

    from simulators.sea.truth import SeaTruthModel

    from shared.drift import BALLISTIC_EXPONENT, advect_rk4, diffusion_from_scenario, growth_exponent
    from services.flow_fit.drift import lagged_drift_error
    from services.flow_fit.fit import fit_flow, fit_plain_pso, sample_drifters
    from services.flow_fit.interpolate import idw_field, idw_points, idw_power_cv, loo_choice
    from services.flow_fit.synthetic import truth_fixes
    from services.flow_fit.uncertainty import (diffusion_for_fit, diffusion_for_scenario_fit, drift_particles,
                                               region_rank)

    sc = dataclasses.replace(scenario, truth=dataclasses.replace(scenario.truth, **overrides))
    fl = sc.flow
    T_u = float(fl.T_u_s)
    D_min, D_max = float(fl.D_min_m2s), float(fl.D_max_m2s)
    horizons = (600.0, 3600.0)
    truth = SeaTruthModel(sc)
    lag = float(fl.growth_lag_s)
    fixes, tracks = truth_fixes(sc, truth, deployment, t - max(T_u, lag) - T_u - 60.0, t + max(horizons), seed=seed)
    fit_fixes = [f for f in fixes if f.t_s <= t]
    grid = sc.grid
    s = sample_drifters(sc, fit_fixes)
    fit_sel, val_sel = s.roles == "fit", s.roles == "validation"
    xs, ys, us, vs = s.x_m[fit_sel], s.y_m[fit_sel], s.ve_mps[fit_sel], s.vn_mps[fit_sel]
    val_ids = [int(i) for i in s.ids[val_sel]]

    def at(did, tt):
        tr = tracks[did]
        return tr[int(np.argmin(np.abs(tr[:, 0] - tt))), 1:3]

    z0 = np.array([at(i, t) for i in val_ids]).reshape(-1, 2)
    z_h = {h: np.array([at(i, t + h) for i in val_ids]).reshape(-1, 2) for h in horizons}
    X, Y = grid.meshgrid()
    dmin = np.min(np.hypot(X[..., None] - xs, Y[..., None] - ys), axis=-1)
    far = grid.sea & (dmin > 1000.0)
    tu, tv = truth.velocity_on_grid(t)

    def score(u, v, trend=None) -> dict:
        out = {"validation_velocity_rmse_mps": _velocity_rms(grid, u, v, s.x_m[val_sel], s.y_m[val_sel],
                                                            s.ve_mps[val_sel], s.vn_mps[val_sel]),
               "far_field_rmse_mps": float(np.sqrt(np.mean((u - tu)[far] ** 2 + (v - tv)[far] ** 2)))}
        for h in horizons:
            pos = advect_rk4(grid, u, v, z0, h, trend_mps2=trend)
            out[f"position_error_{int(h // 60)}min_m"] = float(np.hypot(*(pos - z_h[h]).T).mean())
        return out

    # hindcast drift error of a field over [t - T_u, t] at the fitting drifters (measured fixes)
    hist: dict[int, list] = {}
    roles: dict[int, str] = {}
    for f in fit_fixes:
        hist.setdefault(f.drifter_id, []).append((f.t_s, f.x_m, f.y_m))
        roles[f.drifter_id] = f.role

    def hindcast(u, v):
        de = lagged_drift_error(grid, u, v, hist, roles, t, T_u)
        if de is None:
            return np.zeros(0), np.zeros((0, 2))
        k = de.roles == "fit"
        return de.error_m[k], de.start_xy_m[k]

    def case_rng(case: str) -> np.random.Generator:
        # each case its own particle draw: adding or reordering a case changes no other's
        return np.random.default_rng([seed, 17, zlib.crc32(case.encode())])

    def coverage(clouds: dict) -> dict:
        """Ranks of the validation drifters' true positions in their clouds {h: [n, P, 2]}."""
        out = {}
        for h, cl in clouds.items():
            ranks = [region_rank(cl[k], z_h[h][k]) for k in range(len(z0))]
            out[f"ranks_{int(h // 60)}min"] = ranks
            out[f"inside_50_{int(h // 60)}min"] = float(np.mean([r <= 0.5 for r in ranks]))
            out[f"inside_90_{int(h // 60)}min"] = float(np.mean([r <= 0.9 for r in ranks]))
        return out

    def calibration(case: str, u, v, D, p: float = BALLISTIC_EXPONENT) -> dict:
        return coverage(drift_particles(grid, u, v, D, z0, horizons, T_u, n_particles, case_rng(case),
                                        growth_exponent=p))

    # how far each validation drifter starts from the nearest fitting drifter (m): against the
    # truth's random current's scale (noise_length_m), what interpolation can know there
    d_val = np.hypot(s.x_m[val_sel][:, None] - xs[None, :], s.y_m[val_sel][:, None] - ys[None, :])
    res: dict = {"truth": overrides, "n_fit": int(fit_sel.sum()), "n_validation": int(val_sel.sum()),
                 "far_field_cells": int(far.sum()), "far_field_truth_rms_mps": far_field_parts(truth, far, t),
                 "validation_nearest_fit_m": [float(x) for x in d_val.min(axis=1)] if d_val.size else []}
    methods: dict = {}
    methods["zero"] = score(np.zeros(grid.shape), np.zeros(grid.shape))
    if not bounds_only:   # --bounds-only: no fits, the baselines and the bounds alone
        r = fit_flow(sc, fit_fixes, budget_s=budget_s, seed=seed)
        d = score(r.u_mps, r.v_mps)
        d.update(wall_s=r.wall_s, evaluations=r.evaluations, E_d_mps=r.E_d_mps, E_d_surrogate_mps=r.E_d_surrogate_mps,
                 cv_lambda_mps=r.cv.lam_mps, cv_length_m=r.cv.length_m, cv_sigma_mps=r.cv.sigma_mps, cv_kind=r.cv.kind,
                 cv_weight=r.cv.weight, cv_score_mps=r.cv.score_mps)
        d.update(idw_weight=r.idw_weight, idw_power=r.idw_power)
        methods["default"] = d
        if r.u_model_mps is not None:
            # the surrogate + correction alone, before the blend with IDW (the previous default)
            methods["model_unblended"] = {**score(r.u_model_mps, r.v_model_mps), "wall_s": r.wall_s}
        eu, ev = r.u_mps + r.ens_mean_du_mps, r.v_mps + r.ens_mean_dv_mps
        methods["ensemble_mean"] = {**score(np.where(grid.sea, eu, 0.0), np.where(grid.sea, ev, 0.0)),
                                    "wall_s": r.wall_s}
        # uncertainty: the default's per-cell D, and the paper's scalar D, from the same hindcast
        err, starts = hindcast(r.u_mps, r.v_mps)
        Dfield, D_res = diffusion_for_scenario_fit(sc, r, T_u, err, starts)
        S = float(np.mean(err)) if len(err) else math.nan
        D_paper = diffusion_from_scenario(sc, S, T_u)
        # D's growth past T_u, as the service measures it (services.flow_fit.service._growth):
        # the fields of the windows ending T_u and growth_lag_s before t, each advected from
        # then to t at the fitting drifters, RMS errors -> shared.drift.growth_exponent
        p_grow, S_short, S_lag = BALLISTIC_EXPONENT, math.nan, math.nan
        if lag > T_u:
            S_of = {}
            for L in (T_u, lag):
                old = fit_flow(sc, [f for f in fit_fixes if f.t_s <= t - L], budget_s=budget_s, seed=seed)
                de = lagged_drift_error(grid, old.u_mps, old.v_mps, hist, roles, t, L)
                S_of[L] = de.rms("fit") if de is not None else math.nan
            S_short, S_lag = S_of[T_u], S_of[lag]
            p_grow = growth_exponent(S_short, S_lag, T_u, lag)
        far_std = float(np.sqrt(np.mean(r.u_std_mps[far] ** 2 + r.v_std_mps[far] ** 2)))
        near = grid.sea & (dmin < 200.0)
        near_std = float(np.sqrt(np.mean(r.u_std_mps[near] ** 2 + r.v_std_mps[near] ** 2))) if near.any() else None
        res["uncertainty"] = {
            "S_m": S, "D_paper_m2s": D_paper, "D_res_m2s": D_res, "growth_exponent": p_grow,
            "S_T_u_rms_m": S_short, "S_lag_rms_m": S_lag, "growth_lag_s": lag,
            "D_field_m2s": _stats(Dfield[grid.sea]), "spread_far_mps": far_std, "spread_near_drifters_mps": near_std,
            "default_field_D_field": calibration("default_field_D_field", r.u_mps, r.v_mps, Dfield, p_grow),
            "default_field_D_field_ballistic": calibration("default_field_D_field_ballistic", r.u_mps, r.v_mps, Dfield),
            "default_field_D_field_floored": calibration(
                "default_field_D_field_floored", r.u_mps, r.v_mps,
                diffusion_for_fit(grid, r, T_u, err, starts, D_min, D_max, floor_always=True)[0], p_grow),
            "default_field_D_field_held_out_floor": calibration(
                "default_field_D_field_held_out_floor", r.u_mps, r.v_mps,
                diffusion_for_fit(grid, r, T_u, err, starts, D_min, D_max, held_out=True)[0], p_grow),
            "default_field_D_paper": calibration("default_field_D_paper", r.u_mps, r.v_mps, D_paper)}
        # tried: the spread inflated by the drift errors instead of a uniform remainder added
        D_mult, k_mult = diffusion_for_fit(grid, r, T_u, err, starts, D_min, D_max, inflation="multiplicative")
        res["uncertainty"]["inflation_multiplicative"] = k_mult
        res["uncertainty"]["default_field_D_field_multiplicative"] = calibration(
            "default_field_D_field_multiplicative", r.u_mps, r.v_mps, D_mult, p_grow)
        # tried: each drifter's own remainder, interpolated, instead of one uniform D_res
        D_loc, _ = diffusion_for_fit(grid, r, T_u, err, starts, D_min, D_max, inflation="local")
        res["uncertainty"]["default_field_D_field_local"] = calibration(
            "default_field_D_field_local", r.u_mps, r.v_mps, D_loc, p_grow)
        if not skip_paper:
            p = fit_plain_pso(sc, fit_fixes, budget_s=paper_budget_s, seed=seed)
            methods["paper"] = {**score(p.u_mps, p.v_mps), "wall_s": p.wall_s, "evaluations": p.evaluations,
                                "E_d_mps": p.E_d_mps}
            perr, _ = hindcast(p.u_mps, p.v_mps)
            pD = diffusion_from_scenario(sc, float(np.mean(perr)) if len(perr) else math.nan, T_u)
            res["uncertainty"]["paper_field_D_paper"] = calibration("paper_field_D_paper", p.u_mps, p.v_mps, pD)
    t0 = time.perf_counter()
    def idw_grid(xs_, ys_, us_, vs_):
        """IDW of drifter samples on the grid (0 on land), its power by leave-one-drifter-out CV."""
        power_, score_ = idw_power_cv(xs_, ys_, us_, vs_)
        gu, gv = idw_points(xs_, ys_, us_, vs_, power_, X, Y)
        return np.where(grid.sea, gu, 0.0), np.where(grid.sea, gv, 0.0), power_, score_

    iu, iv, power, sc_idw = idw_grid(xs, ys, us, vs)
    methods["idw"] = {**score(iu, iv),
                      "wall_s": time.perf_counter() - t0, "cv_power": power, "cv_score_mps": sc_idw}
    # the same with its coast-normal part removed near the coast (the IDW the blend uses)
    cu, cv = idw_field(grid, xs, ys, us, vs, power)
    methods["idw_coast"] = {**score(cu, cv), "cv_power": power}
    # the blend at other weights (how flow.fit_idw_weight was chosen, on tuning truths)
    if not bounds_only:
        mu, mv = (r.u_model_mps, r.v_model_mps) if r.u_model_mps is not None else (r.u_mps, r.v_mps)
        for w in blend_weights:
            methods[f"blend_w{w:g}"] = score((1 - w) * mu + w * cu, (1 - w) * mv + w * cv)
        if blend_weights and math.isfinite(r.idw_weight_cv):
            # the weight chosen per window by leave-one-drifter-out CV (interpolate.blend_weight_cv; tried)
            w = r.idw_weight_cv
            methods["blend_cv"] = {**score((1 - w) * mu + w * cu, (1 - w) * mv + w * cv), "idw_weight": w}
    # Tried, not kept: a field that changes in time with the drifters' velocity trend
    # (the slope of the samples' straight lines, interpolated by the same IDW) added to
    # IDW and to the default. The slope is Lagrangian (Du/Dt along each drifter's path),
    # not the field's local change dU/dt, and the eddy's motion changes the flow on a
    # scale the drifters do not resolve: see the bound with the truth's own trend.
    su, sv = idw_points(xs, ys, s.dve_dt_mps2[fit_sel], s.dvn_dt_mps2[fit_sel], power, X, Y)
    trend_drifters = (np.where(grid.sea, su, 0.0), np.where(grid.sea, sv, 0.0))
    methods["idw_trend"] = {**score(iu, iv, trend_drifters),
                            "cv_power": power}
    if not bounds_only:
        methods["default_trend"] = {**score(r.u_mps, r.v_mps, trend_drifters), "wall_s": r.wall_s}
    t0 = time.perf_counter()
    smooth, sc_rbf = loo_choice(xs, ys, us, vs, _rbf_points, (0.0, 1e-3, 1e-2, 1e-1, 1.0))
    ru, rv = _rbf_points(xs, ys, us, vs, smooth, X, Y)
    methods["rbf"] = {**score(np.where(grid.sea, ru, 0.0), np.where(grid.sea, rv, 0.0)),
                      "wall_s": time.perf_counter() - t0, "cv_smoothing": smooth, "cv_score_mps": sc_rbf}
    # bounds, not estimators (they read the truth): the truth at t held steady (what a
    # perfect steady field loses to the flow's change over the horizon), and that without
    # its random 250 m current (the best any estimator could do that resolves everything
    # but the part drifters ~500 m apart cannot see)
    nu, nv = truth.noise_velocity_on_grid(t)
    methods["bound_truth_steady"] = score(tu, tv)
    # the truth at t changing with its own local trend dU/dt (centred over +-300 s): what a
    # perfectly known linear change of the field would reach
    (ua, va), (ub, vb) = truth.velocity_on_grid(t - 300.0), truth.velocity_on_grid(t + 300.0)
    methods["bound_truth_trend"] = score(tu, tv, ((ub - ua) / 600.0, (vb - va) / 600.0))
    # the truth at t changing with its tide's exact change alone (the one change a field team
    # could predict, from tidal tables): how much a tidal forecast could be worth
    (ta, tva), (tb, tvb) = truth.tide_velocity_on_grid(t - 300.0), truth.tide_velocity_on_grid(t + 300.0)
    methods["bound_truth_tide_trend"] = score(tu, tv, ((tb - ta) / 600.0, (tvb - tva) / 600.0))
    methods["bound_truth_without_random"] = score(np.where(grid.sea, tu - nu, 0.0), np.where(grid.sea, tv - nv, 0.0))
    # ... and that plus its random current estimated from the fitting drifters under the random
    # current's own law (kriged_random_bound): the best any estimate from these samples can do
    # that knows everything else exactly
    methods["bound_truth_without_random_kriged"] = score(*kriged_random_bound(
        truth, grid, t, xs, ys, us, vs, s.se_mps[fit_sel]))
    if sequence:
        # what the GCS's m sees in operation: a new field every T_u. The service's own windows
        # (services.flow_fit.windows.FlowWindows: fit, S, per-cell D, growth exponent) run over
        # the fixes from an hour and a T_u before t to 50 min after, each window on the fixes up
        # to its end; the validation drifters advected from t through the fields published at
        # t, t + T_u, ..., each for one T_u (the GCS's FieldTimeline: a field is in force until
        # the next, with its own D, not grown within T_u). IDW the same, refitted every T_u;
        # the bound: the truth at each window's end held steady for its T_u (reads the truth).
        # Calibration of the sequence: particles drifted through the published fields with
        # each field's D_field for its T_u, grown by the GCS's law or not (below).
        from services.flow_fit.windows import FlowWindows

        n_win = int(math.ceil(max(horizons) / T_u))
        pub = {}
        if not bounds_only:
            fw = FlowWindows(sc, budget_s=budget_s)
            k0 = int(math.floor(max(lag, T_u) / T_u))       # the windows of the hour before t: S and p at t
            j = 0
            for k in range(-k0, n_win):
                tk = t + k * T_u
                while j < len(fixes) and fixes[j].t_s <= tk:       # the fixes as they arrive (time-sorted)
                    fw.add_fix(fixes[j])
                    j += 1
                outc = fw.run(tk)
                if k >= 0 and outc.message is not None and outc.new_fit:
                    pub[k] = outc.message
        seq = {"idw_sequence": [], "bound_truth_sequence": [], "bound_truth_kriged_sequence": []}
        if not bounds_only:
            seq = {"default_sequence": [], **seq}
        D_seq, p_seqs = [], []
        m = None
        for k in range(n_win):
            tk = t + k * T_u
            if not bounds_only:
                m = pub.get(k, m)                          # a failed window: the last good field stays
                if m is None:
                    break
                seq["default_sequence"].append((np.asarray(m.u_mps, float), np.asarray(m.v_mps, float)))
                D_seq.append(np.asarray(m.D_field_m2s, float) if np.size(m.D_field_m2s) else float(m.D_m2s))
                p_seqs.append(float(m.D_sequence_exponent))
            sk = sample_drifters(sc, [f for f in fixes if f.t_s <= tk and f.role == "fit"])
            kf = sk.roles == "fit"
            seq["idw_sequence"].append(idw_grid(sk.x_m[kf], sk.y_m[kf], sk.ve_mps[kf], sk.vn_mps[kf])[:2])
            seq["bound_truth_sequence"].append(truth.velocity_on_grid(tk))
            seq["bound_truth_kriged_sequence"].append(kriged_random_bound(
                truth, grid, tk, sk.x_m[kf], sk.y_m[kf], sk.ve_mps[kf], sk.vn_mps[kf], sk.se_mps[kf]))
        for name, fields_ in seq.items():
            out = {}
            for h in horizons:
                pos, left = z0.copy(), h
                for (fu, fv) in fields_:
                    if left <= 0:
                        break
                    pos = advect_rk4(grid, fu, fv, pos, min(T_u, left))
                    left -= T_u
                out[f"position_error_{int(h // 60)}min_m"] = (float(np.hypot(*(pos - z_h[h]).T).mean())
                                                            if left <= 0 else None)
            methods[name] = {**out, "windows": len(fields_)}
        if not bounds_only:
            methods["default_sequence"]["growth_exponents"] = [float(pub[k].D_growth_exponent) for k in sorted(pub)]
            methods["default_sequence"]["sequence_exponents"] = p_seqs
        if len(D_seq) == n_win:
            # the GCS's law (shared.drift.diffusion_factor: D grows with the particles' age since
            # their release at t by each window's measured p_seq), and the per-window D alone
            # (each field's D, not grown within its T_u: the law before, tried and replaced)
            for case, use_age in (("default_sequence_D_field", True), ("default_sequence_D_field_per_window", False)):
                rng = case_rng(case)
                cloud = np.repeat(z0[:, None, :], n_particles, axis=1).reshape(-1, 2)
                clouds = {}
                for k, ((fu, fv), Dk) in enumerate(zip(seq["default_sequence"], D_seq)):
                    cloud = drift_particles(grid, fu, fv, Dk, cloud, (T_u,), T_u, 1, rng,
                                            release_age_s=k * T_u if use_age else None,
                                            sequence_exponent=p_seqs[k])[T_u].reshape(-1, 2)
                    clouds.update({h: cloud.reshape(len(z0), n_particles, 2) for h in horizons
                                   if abs((k + 1) * T_u - h) < 1e-6})
                res["uncertainty"][case] = coverage(clouds)
    res["methods"] = methods
    return res


# the calibration cases summarised by validation drifter, with their names in the docs
BY_DRIFTER_CASES = {"default_field_D_field": "one field held", "default_sequence_D_field": "the GCS's law"}
# the calibration goal: every cell within this of its nominal coverage, scored on the
# calibration case of each estimate (one field held; a field every T_u, the GCS's law)
CALIBRATION_GOAL = 0.1
GOAL_CALIBRATION_CASES = {"default": "default_field_D_field", "default_sequence": "default_sequence_D_field"}


def calibration_deviation(cells: dict) -> float:
    """The largest |inside - nominal| of a calibration case's four cells (50 % and 90 % at 10
    and 60 minutes; ``summarize``'s ``calibration`` entries); NaN when a cell is missing."""
    return max(abs(cells.get(f"inside_{q}_{h}", math.nan) - int(q) / 100)
               for q in ("50", "90") for h in ("10min", "60min"))


def summarize(per: list[dict]) -> dict:
    """Mean and spread over the truths ``per`` (run_truth's dicts) of every method they all
    have, the ratios to IDW (per truth, and of the means with the paired bootstrap
    interval), the pooled calibration with Wilson intervals, and the issue's goals on the
    default and on the bounds."""
    names = [m for m in per[0]["methods"] if all(m in p["methods"] for p in per)]
    metrics = ("validation_velocity_rmse_mps", "position_error_10min_m", "position_error_60min_m",
               "far_field_rmse_mps", "wall_s")
    summary = {m: {k: _stats([p["methods"][m].get(k) for p in per]) for k in metrics} for m in names}
    ratios = {}
    for m in names:
        ratios[m] = {}
        # a field sequence (a new field every T_u) against IDW's sequence, the rest against IDW
        base = "idw_sequence" if m.endswith("_sequence") and "idw_sequence" in names else "idw"
        for k in ("position_error_10min_m", "position_error_60min_m", "far_field_rmse_mps",
                  "validation_velocity_rmse_mps"):
            if any(k not in p["methods"][m] for p in per):
                continue
            rr = [p["methods"][m][k] / p["methods"][base][k] for p in per if p["methods"][base][k]]
            ratios[m][k] = {"ratio_of_means": (summary[m][k]["mean"] / summary[base][k]["mean"])
                            if summary[base][k]["mean"] else None, **_stats(rr),
                            "ratio_of_means_boot95": _paired_ratio_ci([p["methods"][m].get(k) for p in per],
                                                                      [p["methods"][base][k] for p in per]),
                            "against": base}
    calib = {}
    for case in ("default_field_D_field", "default_sequence_D_field", "default_sequence_D_field_per_window",
                 "default_field_D_field_ballistic",
                 "default_field_D_field_floored",
                 "default_field_D_field_held_out_floor", "default_field_D_field_multiplicative",
                 "default_field_D_field_local",
                 "default_field_D_paper", "paper_field_D_paper"):
        rows = [p["uncertainty"][case] for p in per if case in p.get("uncertainty", {})]
        if not rows:
            continue
        calib[case] = {}
        for h in ("10min", "60min"):
            for q in ("50", "90"):
                ranks = [x for row in rows for x in row[f"ranks_{h}"]]
                k = sum(x <= int(q) / 100 for x in ranks)
                calib[case][f"inside_{q}_{h}"] = k / len(ranks)
                calib[case][f"inside_{q}_{h}_wilson95"] = list(wilson_interval(k, len(ranks)))
                calib[case]["samples"] = len(ranks)
    out: dict = {"summary": summary, "ratio_to_idw": ratios, "calibration": calib}
    # the same by validation drifter (their order in each truth: by id), with how far each
    # starts from the nearest fitting drifter: whether m is too wide near the drifters and
    # too narrow away from them, or the reverse
    n_val = {len(p.get("validation_nearest_fit_m", [])) for p in per}
    if len(n_val) == 1 and (nv := n_val.pop()):
        by = {}
        for case in BY_DRIFTER_CASES:
            rows = [p["uncertainty"][case] for p in per if case in p.get("uncertainty", {})]
            if len(rows) != len(per):
                continue
            by[case] = [{"nearest_fit_m_mean": float(np.mean([p["validation_nearest_fit_m"][k] for p in per])),
                         **{f"inside_{q}_{h}": float(np.mean([row[f"ranks_{h}"][k] <= int(q) / 100 for row in rows]))
                            for h in ("10min", "60min") for q in ("50", "90")}} for k in range(nv)]
        out["calibration_by_validation_drifter"] = by
    def calibrated(case: str) -> bool:
        return calibration_deviation(calib.get(case, {})) <= CALIBRATION_GOAL

    if "default" in ratios:      # not in a --bounds-only run
        out["goals"] = {
            **accuracy_goals(ratios["default"]),
            "calibration_within_0.1": calibrated(GOAL_CALIBRATION_CASES["default"]),
            "wall_le_60s_per_window": summary["default"]["wall_s"]["max"] <= 60.0,
        }
    # the same accuracy goals scored on the bounds (they read the truth): a goal that even
    # the truth's own field held steady misses is out of reach of any steady-field estimate
    # from these drifters
    out["goals_on_bounds"] = {m: accuracy_goals(ratios[m]) for m in names if m.startswith("bound_")}
    if "default_sequence" in ratios:
        # the position goals for what the GCS's m sees (a new field every T_u, against IDW's sequence)
        out["goals_sequence"] = {**accuracy_goals(ratios["default_sequence"]),
                                 "calibration_within_0.1": calibrated(GOAL_CALIBRATION_CASES["default_sequence"])}
    return out


def accuracy_goals(ratio: dict) -> dict[str, bool]:
    """The issue's accuracy goals on one method's ratios to IDW (``ratio_to_idw[method]``):
    10- and 60-minute validation position error at most 0.8x IDW's (ratio of the means
    over the truths) and at most 1.2x on every truth; far-field error at most 0.5x."""
    out = {}
    for goal, key, stat, limit in (("position_10min_mean_ratio_le_0.8", "position_error_10min_m", "ratio_of_means", 0.8),
                                   ("position_60min_mean_ratio_le_0.8", "position_error_60min_m", "ratio_of_means", 0.8),
                                   ("position_10min_worst_ratio_le_1.2", "position_error_10min_m", "max", 1.2),
                                   ("position_60min_worst_ratio_le_1.2", "position_error_60min_m", "max", 1.2),
                                   ("far_field_ratio_le_0.5", "far_field_rmse_mps", "ratio_of_means", 0.5)):
        if key in ratio and ratio[key].get(stat) is not None:     # a sequence row has no far field
            out[goal] = ratio[key][stat] <= limit
    return out


# the rows of docs/flowfit.md's tables, in order; a method or case not named here is
# listed after them under its JSON name
METHOD_LABELS = {
    "default": "**default (surrogate + correction, blended with IDW by `fit_idw_weight`)**",
    "model_unblended": "surrogate + correction alone (`fit_idw_weight` 0)",
    "ensemble_mean": "ensemble mean (bootstrap, blended)",
    "paper": "surrogate paper (PSO on full solves, {paper_budget})",
    "idw": "IDW (power by the same CV)",
    "idw_coast": "IDW, coast-normal part removed (the blend's IDW)",
    "rbf": "thin-plate RBF (smoothing by the same CV)",
    "zero": "zero current",
    "idw_trend": "IDW + the drifters' velocity trend (tried, not kept)",
    "default_trend": "default + the drifters' velocity trend (tried, not kept)",
    "default_sequence": "**default, a new field every T_u** (the service's windows; what the GCS's m sees; "
                        "ratios to IDW refitted every T_u)",
    "idw_sequence": "IDW refitted every T_u",
    "bound_truth_steady": "bound: the truth at t held steady (reads the truth)",
    "bound_truth_trend": "bound: the truth at t with its own local trend (reads the truth)",
    "bound_truth_tide_trend": "bound: the truth at t with its tide's change only, a perfect tidal forecast "
                              "(reads the truth)",
    "bound_truth_without_random": "bound: the steady truth without its random 250 m current (reads the truth)",
    "bound_truth_without_random_kriged": "bound: the same + that current kriged from the fitting drifters under "
                                         "its own covariance (reads the truth)",
    "bound_truth_sequence": "bound: the truth at each window's end, held for its T_u (reads the truth)",
    "bound_truth_kriged_sequence": "bound: the kriged bound at each window's end, held for its T_u (reads the truth)",
}
CALIBRATION_LABELS = {
    "default_sequence_D_field": "**a new field every T_u (the service's windows), each field's D grown with m's "
                                "age by the measured p_seq (the GCS's law)**",
    "default_sequence_D_field_per_window": "a new field every T_u, each field's D alone (the GCS's law before 22 Dec)",
    "default_field_D_field": "one field held for the hour (a lost link), per-cell D from the spread and drift "
                             "errors, growth exponent measured per window",
    "default_field_D_field_ballistic": "the same, ballistic growth (p = 2 always)",
    "default_field_D_field_floored": "one field, per-cell D with the D_min floor always, measured growth",
    "default_field_D_field_held_out_floor": "one field, per-cell D with the CV held-out error as the variance "
                                            "floor (not kept)",
    "default_field_D_field_multiplicative": "one field, per-cell D by multiplicative inflation of the spread "
                                            "(tried, not kept)",
    "default_field_D_field_local": "one field, per-cell D with each drifter's own remainder, interpolated "
                                   "(tried, not kept)",
    "default_field_D_paper": "default field, paper D = S^2/(4 T_u), ballistic growth",
    "paper_field_D_paper": "paper field, paper D, ballistic growth",
}
GOAL_ROWS = (("10 min, mean <= 0.8", "position_error_10min_m", "ratio_of_means", 0.8),
             ("10 min, every truth <= 1.2", "position_error_10min_m", "max", 1.2),
             ("60 min, mean <= 0.8", "position_error_60min_m", "ratio_of_means", 0.8),
             ("60 min, every truth <= 1.2", "position_error_60min_m", "max", 1.2),
             ("far field (> 1 km), mean <= 0.5", "far_field_rmse_mps", "ratio_of_means", 0.5))


def _ordered(names, labels: dict) -> list:
    return [n for n in labels if n in names] + [n for n in names if n not in labels]


def markdown(doc: dict, paper_budget_s: float | None = None) -> str:
    """A bench document's summary (``summarize``'s keys, with ``per_truth``) as the markdown
    tables of docs/flowfit.md: the methods (mean +- standard deviation over the truths, the
    ratios to IDW), the calibration (Wilson 95 %), the issue's goals on the default and the
    bounds (bold: missed), and one row per truth. Pure: the text, no I/O."""
    def f(x, nd):
        return "-" if x is None else f"{x:.{nd}f}"

    summ, ratios, calib = doc["summary"], doc["ratio_to_idw"], doc.get("calibration", {})
    n = len(doc.get("per_truth", [])) or doc.get("truths")
    cols = (("validation_velocity_rmse_mps", 4), ("position_error_10min_m", 1), ("position_error_60min_m", 0),
            ("far_field_rmse_mps", 4))
    runs = doc.get("summarized_from") or [doc]
    lines = [f"{n} truths; mean +- standard deviation over the truths. Runs: " + "; ".join(
        f"{r.get('file', 'this run')}: truths {r.get('first_truth', 0)}..{r.get('first_truth', 0) + r.get('truths', 0) - 1}"
        f", {f(r.get('wall_s_total') and r['wall_s_total'] / 60, 0)} min, load "
        f"{f(r.get('load_average_1min_at_start'), 1)}-{f(r.get('load_average_1min_at_end'), 1)}"
        + (f", --flow-set {' '.join(r['flow_set'])}" if r.get("flow_set") else "") for r in runs) + ".",
             "[flow] as run: " + ("; ".join(sorted({", ".join(f"{k} {v}" for k, v in sorted(r["flow"].items())
                                                            if k.startswith("fit_"))
                                                  for r in runs if r.get("flow")})) or "not recorded") + ".", "",
             "| method | validation velocity RMSE m/s | 10-min position error m | 60-min position error m | "
             "far-field RMSE m/s (> 1 km) | vs IDW, ratio of the means (paired bootstrap 95 %): 10 min / 60 min / "
             "far field | per-truth ratio 10 / 60 min: mean (worst) | fit wall s (max) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    budget = f"{paper_budget_s:g} s" if paper_budget_s is not None else "its budget"
    for m in _ordered(summ, METHOD_LABELS):
        s, r = summ[m], ratios.get(m, {})
        cells = []
        for k, nd in cols:
            st = s[k]
            cells.append("-" if st["mean"] is None else f"{st['mean']:.{nd}f} ± {st['std']:.{nd}f}")

        def rom(k):
            if k not in r or r[k]["ratio_of_means"] is None:
                return "-"
            ci = r[k].get("ratio_of_means_boot95")
            return f"{r[k]['ratio_of_means']:.2f}" + (f" ({ci[0]:.2f}..{ci[1]:.2f})" if ci else "")

        def per(k):
            return "-" if k not in r or r[k]["mean"] is None else f"{r[k]['mean']:.2f} ({r[k]['max']:.2f})"

        wall = s["wall_s"]
        lines.append(f"| {METHOD_LABELS.get(m, m).format(paper_budget=budget)} | " + " | ".join(cells)
                     + f" | {rom('position_error_10min_m')} / {rom('position_error_60min_m')} / "
                     f"{rom('far_field_rmse_mps')} | {per('position_error_10min_m')} / "
                     f"{per('position_error_60min_m')} | "
                     + ("-" if wall["mean"] is None else f"{wall['mean']:.1f} ({wall['max']:.1f})") + " |")
    if calib:
        k = max(c["samples"] for c in calib.values())
        lines += ["", f"| uncertainty ({k} validation-drifter positions per horizon; Wilson 95 %) | inside 50 % at "
                  "10 min | inside 90 % at 10 min | inside 50 % at 60 min | inside 90 % at 60 min |",
                  "| --- | --- | --- | --- | --- |"]
        for case in _ordered(calib, CALIBRATION_LABELS):
            c = calib[case]
            cells = [f"{c[f'inside_{q}_{h}']:.2f} ({c[f'inside_{q}_{h}_wilson95'][0]:.2f}.."
                     f"{c[f'inside_{q}_{h}_wilson95'][1]:.2f})" for h in ("10min", "60min") for q in ("50", "90")]
            fewer = f" ({c['samples']} positions: the truths that ran it)" if c["samples"] != k else ""
            lines.append(f"| {CALIBRATION_LABELS.get(case, case)}{fewer} | " + " | ".join(cells) + " |")
    by = doc.get("calibration_by_validation_drifter") or {}
    if by:
        lines += ["", f"| by validation drifter ({n} positions per row; mean distance to the nearest fitting drifter at t) "
                  "| inside 50 % at "
                  "10 min | inside 90 % at 10 min | inside 50 % at 60 min | inside 90 % at 60 min |",
                  "| --- | --- | --- | --- | --- |"]
        for case, rows in by.items():
            name = BY_DRIFTER_CASES[case]
            for k, row in enumerate(rows):
                lines.append(f"| {name}, drifter {k + 1} ({row['nearest_fit_m_mean']:.0f} m) | " + " | ".join(
                    f"{row[f'inside_{q}_{h}']:.2f}" for h in ("10min", "60min") for q in ("50", "90")) + " |")
    goal_cols = [m for m in _ordered(ratios, METHOD_LABELS)
                 if m in ("default", "default_sequence") or m.startswith("bound_")]
    if goal_cols:
        lines += ["", "| goal (ratio to IDW; bold: missed) | " + " | ".join(goal_cols) + " |",
                  "| --- |" + " --- |" * len(goal_cols)]
        for label, key, stat, limit in GOAL_ROWS:
            cells = []
            for m in goal_cols:
                v = ratios[m].get(key, {}).get(stat)
                cells.append("-" if v is None else (f"**{v:.2f}**" if v > limit else f"{v:.2f}"))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        # the calibration goal: the largest |inside - nominal| of the four cells, for one field
        # held and for the GCS's law (a field every T_u)
        cells = []
        for m in goal_cols:
            c = calib.get(GOAL_CALIBRATION_CASES.get(m, ""))
            dev = calibration_deviation(c) if c else None
            cells.append("-" if dev is None else (f"**{dev:.3f}**" if dev > CALIBRATION_GOAL else f"{dev:.3f}"))
        lines.append("| calibration, largest deviation from nominal <= 0.1 | " + " | ".join(cells) + " |")
    per_truth = doc.get("per_truth", [])
    if per_truth and all("default" in p["methods"] for p in per_truth):
        lines += ["", "| truth | 10 min default / unblended / IDW m | 60 min default / unblended / IDW m | far field "
                  "default / IDW m/s | lambda m/s, correction, L m; CV score m/s; IDW power | spread far / near "
                  "drifters m/s | D_res m^2/s | growth: S at 10 / 60 min m RMS, p |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for p in per_truth:
            ms, u = p["methods"], p.get("uncertainty", {})
            d, mu, idw = ms["default"], ms.get("model_unblended", {}), ms["idw"]
            name = ", ".join(f"{k} {v}" for k, v in p.get("truth", {}).items()) or "-"
            lines.append(
                f"| {name} | {f(d['position_error_10min_m'], 1)} / {f(mu.get('position_error_10min_m'), 1)} / "
                f"{f(idw['position_error_10min_m'], 1)} | {f(d['position_error_60min_m'], 0)} / "
                f"{f(mu.get('position_error_60min_m'), 0)} / {f(idw['position_error_60min_m'], 0)} | "
                f"{f(d['far_field_rmse_mps'], 3)} / {f(idw['far_field_rmse_mps'], 3)} | "
                f"{f(d.get('cv_lambda_mps'), 2)}, {d.get('cv_kind', '-')}, {f(d.get('cv_length_m'), 0)}; "
                f"{f(d.get('cv_score_mps'), 3)}; {d.get('idw_power', '-')} | "
                f"{f(u.get('spread_far_mps'), 3)} / {f(u.get('spread_near_drifters_mps'), 3)} | "
                f"{f(u.get('D_res_m2s'), 3)} | {f(u.get('S_T_u_rms_m'), 1)} / {f(u.get('S_lag_rms_m'), 0)}, "
                f"{f(u.get('growth_exponent'), 2)} |")
    return "\n".join(lines) + "\n"


def with_flow_settings(scenario, settings: list[str]):
    """``scenario`` with [flow] fields replaced from "KEY=VALUE" strings, each VALUE a TOML value
    typed and range-checked by the scenario file's own parser (shared.config.parse_section)."""
    import tomllib

    from shared.config import ConfigError, FlowConfig, parse_section

    if not settings:
        return scenario
    table = {}
    for item in settings:
        key, sep, val = item.partition("=")
        if not sep:
            raise SystemExit(f"--flow-set {item!r}: expected KEY=VALUE with KEY one of the [flow] settings")
        try:
            table[key] = tomllib.loads(f"v = {val}")["v"]
        except tomllib.TOMLDecodeError:
            table[key] = val                     # a bare word: a string setting
    try:
        parsed = parse_section(FlowConfig, table, "--flow-set [flow]")
    except ConfigError as e:
        raise SystemExit(f"{e} (expected KEY=VALUE with KEY one of the [flow] settings)") from None
    return dataclasses.replace(scenario, flow=dataclasses.replace(
        scenario.flow, **{k: getattr(parsed, k) for k in table}))


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="valun bench flowfit")
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--truths", type=int, default=8, help="number of truth flows (TRUTHS, cycled with new seeds)")
    ap.add_argument("--deployment", default="A", help="drifter deployment")
    ap.add_argument("--t", default=None, help="end of the fit window, local HH:MM (default: mission 1 start)")
    ap.add_argument("--budget-s", type=float, default=None, help="default fit's trust-region budget")
    ap.add_argument("--paper-budget-s", type=float, default=30.0, help="plain PSO budget (the paper: 600)")
    ap.add_argument("--skip-paper", action="store_true")
    ap.add_argument("--first-truth", type=int, default=0,
                    help="index of the first truth (truth_overrides); 16 starts the tuning truths on which "
                         "flow.fit_idw_weight was chosen, disjoint from the reported 0..15")
    ap.add_argument("--blend-weights", default="",
                    help="also score the blend (1 - w) model + w IDW at these weights, e.g. 0,0.25,0.5,0.75,1")
    ap.add_argument("--particles", type=int, default=300, help="particles per validation drifter (calibration)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    ap.add_argument("--markdown", default=None, metavar="MD",
                    help="also write the summary as docs/flowfit.md's tables (methods, calibration, goals, per truth)")
    ap.add_argument("--no-sequence", action="store_true",
                    help="skip the field sequences (the service's windows over the hour before and after t: "
                         "11 more fits per truth)")
    ap.add_argument("--flow-set", action="append", default=[], metavar="KEY=VALUE",
                    help="run with a [flow] setting changed (repeatable), e.g. fit_small_scale_sigma_mps=0.015: "
                         "how a default was chosen on the tuning truths")
    ap.add_argument("--bounds-only", action="store_true",
                    help="run no fits (seconds per truth): the baselines (zero, IDW, RBF, IDW refitted every T_u) "
                         "and the bounds that read the truth")
    ap.add_argument("--truth-parts-only", action="store_true",
                    help="run no fits: per truth, the RMS of the truth and of each of its parts (circulation, "
                         "eddy, random, tide) beyond 1 km from the fitting drifters")
    ap.add_argument("--summarize", nargs="+", default=None, metavar="JSON",
                    help="run nothing: summarise the per-truth results of these bench JSON files together "
                         "(e.g. the reported and a confirmation run: the truths pooled; each run's paper budget and load "
                         "are kept, and runs that gave the paper's PSO different budgets are refused)")
    args = ap.parse_args(argv)
    if args.summarize:
        return _summarize_files(args.summarize, args.out, args.markdown)
    scenario = with_flow_settings(load_scenario(args.scenario), args.flow_set)
    t = scenario.clock_to_unix(args.t) if args.t else scenario.missions[0].start_s
    if args.truth_parts_only:
        return _write(truth_parts_main(scenario, args.first_truth, args.truths, args.deployment, t), args.out)
    out: dict = {"bench": "flowfit", "load_average_1min_at_start": _load(), "scenario": scenario.name,
                 "deployment": args.deployment, "t_valid": scenario.unix_to_clock(t), "truths": args.truths,
                 "first_truth": args.first_truth, "flow_set": list(args.flow_set),
                 "flow": dataclasses.asdict(scenario.flow),
                 "paper_budget_s": args.paper_budget_s, "cpu_count": __import__("os").cpu_count(), "per_truth": []}
    t_all = time.perf_counter()
    weights = tuple(float(w) for w in args.blend_weights.split(",") if w.strip())
    for i in range(args.first_truth, args.first_truth + args.truths):
        r = run_truth(scenario, truth_overrides(i), args.deployment, t, args.paper_budget_s, args.budget_s,
                      args.seed + i, args.particles, args.skip_paper, weights, not args.no_sequence,
                      args.bounds_only)
        r["load_average_1min"] = _load()
        out["per_truth"].append(r)
        print(json.dumps(_jsonable({"truth": i, **{m: {k: v for k, v in d.items() if "error" in k or "rmse" in k}
                                                   for m, d in r["methods"].items()}})), file=__import__("sys").stderr)
    out.update(summarize(out["per_truth"]))
    out["wall_s_total"] = time.perf_counter() - t_all
    out["load_average_1min_at_end"] = _load()
    return _write(out, args.out, args.markdown, None if args.skip_paper else args.paper_budget_s)


def _write(out: dict, path: str | None, markdown_path: str | None = None,
           paper_budget_s: float | None = None) -> int:
    from pathlib import Path

    text = json.dumps(_jsonable(out), indent=2)
    if path:
        Path(path).write_text(text)
    if markdown_path:
        Path(markdown_path).write_text(markdown(json.loads(text), paper_budget_s))
    print(text)
    return 0


SOURCE_KEYS = ("t_valid", "deployment", "paper_budget_s", "flow_set", "flow", "cpu_count", "wall_s_total",
               "load_average_1min_at_start", "load_average_1min_at_end")   # kept per source by --summarize


def _summarize_files(paths: list[str], out_path: str | None, markdown_path: str | None = None) -> int:
    """``--summarize``: the per-truth results of bench JSON files, pooled and summarised."""
    from pathlib import Path

    sources, per_file = [], []   # per source run: its conditions, its truths
    for p in paths:
        doc = json.loads(Path(p).read_text())
        if doc.get("bench") != "flowfit" or not doc.get("per_truth"):
            raise SystemExit(f"{p}: not a flowfit bench JSON with per-truth results")
        if doc.get("summarized_from"):   # a pooled file: its own sources, in order
            k = 0
            for src in doc["summarized_from"]:
                n = int(src.get("truths", 0))
                per_file.append(doc["per_truth"][k:k + n])
                sources.append({**src, "file": f"{p}: {src.get('file')}"})
                k += n
            continue
        per_file.append(doc["per_truth"])
        # each run's conditions travel with its truths: the paper's budget and the load set
        # what the wall-clock-bounded fits reached
        sources.append({"file": p, "first_truth": doc.get("first_truth", 0), "truths": len(doc["per_truth"]),
                        **{k: doc.get(k) for k in SOURCE_KEYS}})
    per = [t for run in per_file for t in run]
    budgets = {s.get("paper_budget_s") for s, doc_per in zip(sources, per_file)
               if any("paper" in t.get("methods", {}) for t in doc_per)}
    if len(budgets) > 1:   # one "paper" row must be one procedure
        raise SystemExit(f"the runs gave the paper's PSO different budgets {sorted(map(str, budgets))} s: "
                         "summarise them separately")
    settings = {tuple(s.get("flow_set") or ()) for s in sources}
    configs = {json.dumps(s["flow"], sort_keys=True) for s in sources if s.get("flow") is not None}
    if len(settings) > 1 or len(configs) > 1:   # one "default" row must be one configuration
        raise SystemExit(f"the runs used different [flow] settings ({sorted(map(list, settings))}; "
                         f"{len(configs)} resolved configurations): summarise them separately")
    return _write({"bench": "flowfit", "summarized_from": sources, "truths": len(per), "per_truth": per,
                   **summarize(per)}, out_path, markdown_path, next(iter(budgets), None))

"""Fit the fused surrogate flow w_s = w_b(b_b) + w_o(b_o) to drifter velocities, correct
what it cannot explain, and say how uncertain the result is. Pure numerics, no I/O.

Samples: one per drifter, the linear trend in time of its fixes over the last T_u
evaluated at its latest fix (``sample_drifters``; the paper averages the fixes of
flow.averaging_window_s). Validation drifters never enter the fit or any choice.

Default method, ``tr-lsq`` (``fit_flow``): a trust-region bounded least squares around
true Navier-Stokes solutions, minimising
    E_d(b)^2 + lambda^2 mean(z^2),   z = b / bound  (the smallest boundary forcing that
explains the data), E_d(b) = sqrt(mean_i |w_measured,i - w_s(b; z_i)|^2):
  1. solve both models at the centre b_c (warm-started) and from the Newton LU factors
     get the tangent response G = d w_s(z_i) / d b (16 back-substitutions per model);
  2. the exact minimiser of the linearised objective inside the trust region (scipy
     lsq_linear, bounded-variable least squares) is the candidate;
  3. a true solve at the candidate decides: accepted if the true objective fell; the
     region grows or shrinks with the ratio of actual to predicted improvement.
lambda, the correction's kind and length scale are chosen per window by
leave-one-drifter-out cross-validation of the whole estimate (surrogate + correction)
over the fitting drifters on the linearised surrogate (``cv_choose``; it can also choose
a weight alpha < 1 of the surrogate, ``SHRINK_WEIGHTS``, not the default: measured worse
on the bench), before the trust region and again at its end. The residual of alpha x
the surrogate (alpha = 1 by default) at the drifters is then interpolated by the
divergence-free, coast-consistent Gaussian process of services.flow_fit.residual (or
its coast-projected component variant, whichever the cross-validation prefers), with a
fixed short-scale prior added for the current below the surrogate's scale
(``small_scale_prior``), and added to alpha x the surrogate: close to an interpolant near
the drifters, the (weighted) Navier-Stokes field far from them. The spread of a bootstrap over the fitting drifters (on the
linearised surrogate) plus the long-scale correction's posterior variance is the published
uncertainty (services.flow_fit.uncertainty).

``fit_plain_pso`` (``--method paper``) is the paper's procedure: PSO on full solves of
the averaged samples, no correction, no spread.
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.optimize import lsq_linear

from shared.drift import BALLISTIC_EXPONENT, DIFFUSIVE_EXPONENT
from shared.messages import DrifterFix, DrifterRole, FlowField, GridSpec
from services.flow_fit.models import BaseModel, bounded_model, open_model
from services.flow_fit.ns import NotConverged, Solution
from services.flow_fit.pso import pso
from services.flow_fit.residual import ProjectedGP, StreamGP, SumGP

log = logging.getLogger("valun.flow-fit.fit")
MAX_SPEED_MPS = 3.0
DELTA0_COLD, DELTA0_WARM = 0.1, 0.1   # faster than any surface current here: a bad fix


class FlowFitError(RuntimeError):
    """A window that cannot be fitted; ``status`` is the FlowField status to report."""

    def __init__(self, status: str, detail: str) -> None:
        super().__init__(f"{status}: {detail}")
        self.status, self.detail = status, detail


@dataclass
class DrifterSamples:
    """One velocity sample per drifter (ENU metres, m/s): its fixes' linear trend in time
    evaluated at the drifter's last fix time (default), or their average (the paper)."""

    ids: np.ndarray
    roles: np.ndarray          # "fit" | "validation"
    x_m: np.ndarray
    y_m: np.ndarray
    ve_mps: np.ndarray
    vn_mps: np.ndarray
    t_s: np.ndarray            # time of the sample (the latest fix of each drifter)
    rejected: dict[int, str] = field(default_factory=dict)   # drifter id -> reason
    se_mps: np.ndarray | None = None   # standard error of each sample's velocity (per component)
    # the trend's slope (m/s^2, east / north): the Lagrangian change of the velocity along
    # the drifter's path (Du/Dt, not the field's local dU/dt); 0 for averaged samples
    dve_dt_mps2: np.ndarray | None = None
    dvn_dt_mps2: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.se_mps is None:
            self.se_mps = np.zeros(len(self.ids))
        if self.dve_dt_mps2 is None:
            self.dve_dt_mps2 = np.zeros(len(self.ids))
        if self.dvn_dt_mps2 is None:
            self.dvn_dt_mps2 = np.zeros(len(self.ids))

    def select(self, mask: np.ndarray) -> "DrifterSamples":
        return DrifterSamples(self.ids[mask], self.roles[mask], self.x_m[mask], self.y_m[mask],
                              self.ve_mps[mask], self.vn_mps[mask], self.t_s[mask], dict(self.rejected),
                              self.se_mps[mask], self.dve_dt_mps2[mask], self.dvn_dt_mps2[mask])

    def __len__(self) -> int:
        return len(self.ids)


def sample_window_s(scenario, trend: bool | None = None) -> float:
    """The span of fixes one sample uses: flow.trend_window_s (default T_u: the fixes of
    the last update period carry the tide's and the eddy's change) with the time trend,
    flow.averaging_window_s (the paper's average) without."""
    fl = scenario.flow
    trend = bool(fl.fit_time_trend) if trend is None else trend
    if trend:
        return float(fl.T_u_s if fl.trend_window_s is None else fl.trend_window_s)
    return float(fl.averaging_window_s)


def _trend(t: np.ndarray, vals: list[np.ndarray], t_eval: float) -> tuple[list[float], float, list[float]]:
    """Least-squares line through each of ``vals`` against t: its value at t_eval, the
    standard error of the first one's value there (from its scatter about the line), and
    each line's slope (per second)."""
    A = np.column_stack([np.ones_like(t), t - t_eval])
    coef, *_ = np.linalg.lstsq(A, np.column_stack(vals), rcond=None)
    res = np.column_stack(vals) - A @ coef
    dof = max(len(t) - 2, 1)
    s2 = (float(np.mean(np.sum(res[:, :2] ** 2, axis=0) / dof)) if len(vals) >= 2
          else float(np.sum(res[:, 0] ** 2) / dof))
    cov00 = float(np.linalg.inv(A.T @ A)[0, 0])
    return [float(c) for c in coef[0]], math.sqrt(max(s2 * cov00, 0.0)), [float(c) for c in coef[1]]


def sample_drifters(scenario, fixes: list[DrifterFix], t_end_s: float | None = None,
                    window_s: float | None = None, max_speed_mps: float = MAX_SPEED_MPS,
                    trend: bool | None = None) -> DrifterSamples:
    """One sample per drifter from its fixes in [t_end - window, t_end] (default: the
    latest fix time, ``sample_window_s``). With ``trend`` (default flow.fit_time_trend,
    True) velocity and position are straight lines in time fitted to the fixes and
    evaluated at the drifter's last fix (a drifter with fewer than 3 fixes or under 30 s
    of them is averaged); without, the fixes are averaged (the paper). Fixes with
    non-finite or absurd velocities are dropped; a drifter whose sample position is on
    land or outside the domain is rejected (reason in ``rejected``)."""
    trend = bool(scenario.flow.fit_time_trend) if trend is None else trend
    window_s = sample_window_s(scenario, trend) if window_s is None else float(window_s)
    good = [f for f in fixes if math.isfinite(f.t_s)]
    if t_end_s is None:
        t_end_s = max((f.t_s for f in good), default=0.0)
    by_id: dict[int, list[DrifterFix]] = {}
    rejected: dict[int, str] = {}
    for f in good:
        if t_end_s - window_s <= f.t_s <= t_end_s:
            by_id.setdefault(int(f.drifter_id), []).append(f)
    rows = []
    grid = scenario.grid
    for did, fl in sorted(by_id.items()):
        ve = np.array([f.ve_mps for f in fl], float)
        vn = np.array([f.vn_mps for f in fl], float)
        ok = np.isfinite(ve) & np.isfinite(vn)
        if not ok.any():  # fall back to the track velocity when SOG/COG is missing
            ve = np.array([f.ve_track_mps for f in fl], float)
            vn = np.array([f.vn_track_mps for f in fl], float)
            ok = np.isfinite(ve) & np.isfinite(vn)
        ok &= np.hypot(np.nan_to_num(ve), np.nan_to_num(vn)) <= max_speed_mps
        x = np.array([f.x_m for f in fl], float)
        y = np.array([f.y_m for f in fl], float)
        t = np.array([f.t_s for f in fl], float)
        ok &= np.isfinite(x) & np.isfinite(y)
        if not ok.any():
            rejected[did] = "no valid velocity (NaN or absurd)"
            continue
        t_last = float(t[ok].max())
        if trend and ok.sum() >= 3 and np.ptp(t[ok]) >= 30.0:
            (ve_s, vn_s, xm, ym), se, (dve, dvn, _, _) = _trend(t[ok], [ve[ok], vn[ok], x[ok], y[ok]], t_last)
        else:
            xm, ym, ve_s, vn_s = float(x[ok].mean()), float(y[ok].mean()), float(ve[ok].mean()), float(vn[ok].mean())
            dve = dvn = 0.0
            n = int(ok.sum())
            se = float(np.sqrt(0.5 * (np.var(ve[ok]) + np.var(vn[ok])) / max(n - 1, 1))) if n > 1 else 0.0
        if not bool(grid.inside(xm, ym)):
            rejected[did] = "outside the domain"
            continue
        if not bool(grid.is_sea(xm, ym)):
            rejected[did] = "on land"
            continue
        role = fl[-1].role if fl[-1].role in (DrifterRole.FIT, DrifterRole.VALIDATION) else DrifterRole.FIT
        rows.append((did, role, xm, ym, ve_s, vn_s, t_last, se, dve, dvn))
    if not rows:
        return DrifterSamples(np.zeros(0, int), np.zeros(0, "<U10"), *[np.zeros(0)] * 5, rejected=rejected)
    ids, roles, xs, ys, ves, vns, ts, ses, dves, dvns = zip(*rows)
    return DrifterSamples(np.array(ids), np.array(roles), np.array(xs), np.array(ys), np.array(ves),
                          np.array(vns), np.array(ts), rejected, np.array(ses), np.array(dves), np.array(dvns))


class FlowModel:
    """Both base models of a scenario, the bounds of b and the 20 m output operators."""

    def __init__(self, scenario) -> None:
        fl = scenario.flow
        self.scenario = scenario
        nu = fl.eddy_viscosity_m2s
        g = scenario.flow_grid
        self.bounded = bounded_model(g, fl.n_cp_bounded, nu)
        x_min, x_max, y_min, y_max = g.extent_m
        centre = fl.open_centre_m or (0.5 * (x_min + x_max), 0.5 * (y_min + y_max))
        self.open = open_model(g, (float(centre[0]), float(centre[1])), fl.open_radius_m,
                               fl.n_cp_open, nu)
        self.models = (self.bounded, self.open)
        nb = self.bounded.n_b + self.open.n_b
        bound = np.empty(nb)
        bound[0::2] = fl.wt_bound_mps
        bound[1::2] = fl.p_bound_m2s2
        self.lo, self.hi = -bound, bound
        # velocity scale for the solver's pseudo time step
        self.u_ref = max(fl.wt_bound_mps, math.sqrt(2 * 2 * fl.p_bound_m2s2))
        self._grid_ops: tuple | None = None
        self.tol = 1e-6   # Newton: relative velocity update (1e-7 m/s at 0.1 m/s)

    @property
    def n_b(self) -> int:
        return self.lo.size

    def split(self, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return b[: self.bounded.n_b], b[self.bounded.n_b:]

    def solve(self, b: np.ndarray, start: tuple[Solution | None, Solution | None] | None = None,
              b_start: np.ndarray | None = None) -> tuple[Solution, Solution]:
        """True Navier-Stokes solutions of both models at b (raises NotConverged).

        With ``start`` (solutions at ``b_start``) the Newton iterations begin at the
        first-order prediction x_start + dx/db (b - b_start) and fall back to
        pseudo-transient continuation from x_start; without, from rest."""
        b = np.asarray(b, float)
        out = []
        starts = start or (None, None)
        bs = self.split(np.asarray(b_start, float)) if b_start is not None else (None, None)
        for m, bm, st, b0 in zip(self.models, self.split(b), starts, bs):
            q = m.q_of(bm)
            if st is None:
                out.append(m.ns.solve(q, tol=self.tol, u_ref_mps=self.u_ref))
                continue
            x_pred = st.x + m.sensitivity(st) @ (bm - b0) if b0 is not None else st.x
            try:   # chord steps with the start's LU: no factorisation unless accepted
                out.append(m.ns.solve_chord(q, x_pred, m.ns.finalize(st).lu, tol=self.tol, max_iter=8,
                                                 u_ref_mps=self.u_ref))
                continue
            except NotConverged:
                pass
            try:
                out.append(m.ns.solve(q, x0=x_pred, tol=self.tol, u_ref_mps=self.u_ref, tau0_s=np.inf, max_iter=8))
                continue
            except NotConverged:
                pass
            # a long step: pseudo-transient from the start solution, boldly then carefully
            h = m.dom.h_m
            try:
                out.append(m.ns.solve(q, x0=st.x, tol=self.tol, u_ref_mps=self.u_ref, tau0_s=10 * h / self.u_ref))
            except NotConverged:
                out.append(m.ns.solve(q, x0=st.x, tol=self.tol, u_ref_mps=self.u_ref))
        return out[0], out[1]

    def point_operators(self, x_m: np.ndarray, y_m: np.ndarray) -> list[tuple[sp.csr_matrix, sp.csr_matrix]]:
        return [m.point_operator(x_m, y_m) for m in self.models]

    def coarse_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell centres of scenario.flow_grid (100 m), where the ensemble is evaluated."""
        X, Y = self.scenario.flow_grid.meshgrid()
        return X.ravel(), Y.ravel()

    def coarse_tangent(self, sols: tuple[Solution, Solution], scale: np.ndarray) -> np.ndarray:
        """[2 Nc, n_b] d(u..., v...)/dz at the flow grid's cell centres, z = b / scale."""
        if getattr(self, "_coarse_ops", None) is None:
            self._coarse_ops = [sp.vstack([Pu, Pv]).tocsr() for Pu, Pv in self.point_operators(*self.coarse_points())]
        return np.hstack([m.tangent_response(s, P) for m, s, P in zip(self.models, sols, self._coarse_ops)]) * scale

    def grid_field(self, sols: tuple[Solution, Solution]) -> tuple[np.ndarray, np.ndarray]:
        """Fused (u, v) [ny, nx] on scenario.grid (20 m), 0 on land."""
        grid = self.scenario.grid
        if self._grid_ops is None:
            X, Y = grid.meshgrid()
            self._grid_ops = self.point_operators(X.ravel(), Y.ravel())
        u = np.zeros(grid.nx * grid.ny)
        v = np.zeros_like(u)
        for (Pu, Pv), s in zip(self._grid_ops, sols):
            u += Pu @ s.x
            v += Pv @ s.x
        u, v = u.reshape(grid.shape), v.reshape(grid.shape)
        return np.where(grid.sea, u, 0.0), np.where(grid.sea, v, 0.0)


_MODELS: dict[tuple[str, str], FlowModel] = {}


def flow_model(scenario) -> FlowModel:
    """The scenario's FlowModel, built once per scenario file and [flow] settings (a few
    hundred ms)."""
    key = (str(scenario.path), json.dumps(dataclasses.asdict(scenario.flow), sort_keys=True, default=str))
    fm = _MODELS.get(key)
    if fm is None:
        if len(_MODELS) >= 4:
            _MODELS.pop(next(iter(_MODELS)))
        fm = _MODELS[key] = FlowModel(scenario)
    return fm


@dataclass
class FitResult:
    u_mps: np.ndarray                 # [ny, nx] on scenario.grid, 0 on land
    v_mps: np.ndarray
    E_d_mps: float                    # RMS velocity error at the fitting drifters
    validation_error_mps: float       # RMS velocity error at the validation drifters (NaN if none)
    b: np.ndarray                     # fitted control values (bounded then open)
    evaluations: int                  # full evaluations (both base models solved)
    wall_s: float
    n_fit: int = 0
    n_validation: int = 0
    surrogate_evaluations: int = 0    # cheap evaluations on the linearised model (0: neither method uses any now)
    status: str = "ok"
    detail: str = ""
    samples: DrifterSamples | None = None
    fitted_ve_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))   # model at each sample
    fitted_vn_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    x_bounded: np.ndarray | None = None     # Navier-Stokes unknowns, for warm starts
    x_open: np.ndarray | None = None
    history: list[tuple[float, int, float]] = field(default_factory=list)   # (wall s, evaluations, E_d)
    solve_s: dict[str, float] = field(default_factory=dict)
    method: str = "tr-lsq"
    E_d_surrogate_mps: float = math.nan     # E_d of the Navier-Stokes surrogate alone (before the correction)
    cv: "CvChoice | None" = None            # the cross-validated choice of lambda and the correction's length
    u_std_mps: np.ndarray | None = None     # [ny, nx] spread (1 sigma) of the estimate, per component; None: none
    v_std_mps: np.ndarray | None = None
    ens_mean_du_mps: np.ndarray | None = None   # ensemble mean minus the estimate, [ny, nx]
    ens_mean_dv_mps: np.ndarray | None = None
    var_at_samples: np.ndarray | None = None    # (var_u + var_v) of the estimate at each sample, (m/s)^2
    idw_weight: float = 0.0                     # w of the blend with IDW (services.flow_fit.interpolate)
    idw_power: float = math.nan                 # IDW's cross-validated power p
    idw_weight_cv: float = math.nan             # the weight leave-one-drifter-out CV would choose (interpolate.blend_weight_cv)
    u_model_mps: np.ndarray | None = None       # surrogate + correction before the blend (None: w = 0)
    v_model_mps: np.ndarray | None = None
    # leave-one-drifter-out error (measured - predicted, E and N m/s) of the published estimate
    # at each fitting drifter (the chosen model candidate's, blended with IDW's as the field is):
    # out-of-sample errors along the drifters' paths, window after window (the windows'
    # sequence exponent); ids of those drifters
    held_out_err_mps: np.ndarray | None = None
    held_out_ids: np.ndarray | None = None

    def to_message(self, t_valid_s: float, grid: GridSpec | None = None, S_m: float = math.nan,
                   S_validation_m: float = math.nan, D_m2s: float = math.nan, window: int = 0,
                   status: str | None = None, detail: str | None = None,
                   D_field_m2s: np.ndarray | None = None, D_growth_exponent: float = BALLISTIC_EXPONENT,
                   S_lag_s: float = math.nan, S_lag_rms_m: float = math.nan,
                   D_sequence_exponent: float = DIFFUSIVE_EXPONENT, S_sequence_rms_m: float = math.nan) -> FlowField:
        if grid is None:
            raise ValueError("grid (GridSpec of scenario.grid) is required")
        f32 = (lambda a: np.zeros((0, 0), np.float32) if a is None else np.asarray(a, np.float32))
        return FlowField(
            t_valid_s=float(t_valid_s), grid=grid, u_mps=self.u_mps.astype(np.float32),
            v_mps=self.v_mps.astype(np.float32), status=status or self.status,
            detail=self.detail if detail is None else detail, E_d_mps=float(self.E_d_mps),
            validation_error_mps=float(self.validation_error_mps), S_m=float(S_m),
            S_validation_m=float(S_validation_m), D_m2s=float(D_m2s), evaluations=int(self.evaluations),
            wall_s=float(self.wall_s), n_fit=int(self.n_fit), n_validation=int(self.n_validation),
            b=np.asarray(self.b, np.float64), window=int(window), u_std_mps=f32(self.u_std_mps),
            v_std_mps=f32(self.v_std_mps), D_field_m2s=f32(D_field_m2s),
            D_growth_exponent=float(D_growth_exponent), S_lag_s=float(S_lag_s), S_lag_rms_m=float(S_lag_rms_m),
            D_sequence_exponent=float(D_sequence_exponent), S_sequence_rms_m=float(S_sequence_rms_m))


def grid_spec(scenario) -> GridSpec:
    g = scenario.grid
    return GridSpec(g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny)


def _rms(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(err * err) * 2)) if err.size else math.nan   # |dw|^2 = du^2 + dv^2


class _Objective:
    """Drifter velocity sampling for one set of drifters."""

    def __init__(self, model: FlowModel, s: DrifterSamples) -> None:
        self.model = model
        ops = model.point_operators(s.x_m, s.y_m)
        # stacked [u at points; v at points] per model
        self.P = [sp.vstack([Pu, Pv]).tocsr() for Pu, Pv in ops]
        self.w_meas = np.concatenate([s.ve_mps, s.vn_mps])

    def w(self, sols) -> np.ndarray:
        return sum(P @ s.x for P, s in zip(self.P, sols))

    def E(self, sols) -> float:
        return _rms(self.w(sols) - self.w_meas)

    def tangent(self, sols) -> np.ndarray:
        return np.hstack([m.tangent_response(s, P) for m, s, P in zip(self.model.models, sols, self.P)])


def _prepare(scenario, fixes, min_fit: int | None, trend: bool | None = None):
    s = sample_drifters(scenario, fixes, trend=trend)
    min_fit = int(scenario.flow.min_fit_drifters if min_fit is None else min_fit)
    fit_s = s.select(s.roles == "fit")
    val_s = s.select(s.roles == "validation")
    if len(fit_s) < min_fit:
        why = "; ".join(f"drifter {k}: {v}" for k, v in sorted(s.rejected.items()))
        raise FlowFitError("insufficient_drifters",
                           f"{len(fit_s)} usable fitting drifters, need {min_fit}" + (f" ({why})" if why else ""))
    return s, fit_s, val_s


def _start(previous: "FitResult | None", model: FlowModel) -> tuple[np.ndarray, tuple[Solution, Solution]]:
    """Warm start: the previous window's b and Newton solutions (re-converged, since the
    checkpointed x carries no LU factors); else b = 0, whose solution is rest."""
    zero = np.zeros(model.n_b)
    if previous is not None and np.asarray(previous.b).size == model.n_b and np.all(np.isfinite(previous.b)):
        b0 = np.clip(np.asarray(previous.b, float), model.lo, model.hi)
        xs = (previous.x_bounded, previous.x_open)
        if all(x is not None and x.size == m.dom.n for x, m in zip(xs, model.models)):
            try:
                sols = tuple(m.ns.solve(m.q_of(bm), x0=x, tol=model.tol, u_ref_mps=model.u_ref, tau0_s=np.inf, max_iter=8)
                             for m, bm, x in zip(model.models, model.split(b0), xs))
                return b0, sols
            except NotConverged:
                pass
        try:
            return b0, model.solve(b0)
        except NotConverged:
            pass
    return zero, model.solve(zero)


def _finish(model: FlowModel, s: DrifterSamples, fit_obj: _Objective, val_obj: _Objective | None, b, sols,
            evaluations, surrogate_evals, t0, history, status="ok", detail="") -> FitResult:
    u, v = model.grid_field(sols)
    w_all = _Objective(model, s).w(sols) if len(s) else np.zeros(0)
    n = len(s)
    return FitResult(
        u_mps=u, v_mps=v, E_d_mps=fit_obj.E(sols),
        validation_error_mps=val_obj.E(sols) if val_obj is not None else math.nan,
        b=np.asarray(b, float).copy(), evaluations=evaluations, wall_s=time.perf_counter() - t0,
        n_fit=int(np.sum(s.roles == "fit")), n_validation=int(np.sum(s.roles == "validation")),
        surrogate_evaluations=surrogate_evals, status=status, detail=detail, samples=s,
        fitted_ve_mps=w_all[:n], fitted_vn_mps=w_all[n:], x_bounded=sols[0].x, x_open=sols[1].x,
        history=history)


LAMBDAS_MPS = (0.005, 0.01, 0.02, 0.04, 0.08, 0.16, 0.32, 0.64)   # candidate regularisation strengths
LENGTHS_M = (300.0, 600.0, 1200.0, 2400.0)                  # candidate correction lengths
# candidate surrogate weights alpha (0: the correction alone interpolates the drifters); the
# default keeps the surrogate whole: choosing alpha from {0, 0.5, 1} by the same
# cross-validation made the validation drifters' errors worse on the bench (docs/flowfit.md)
WEIGHTS = (1.0,)
SHRINK_WEIGHTS = (0.0, 0.5, 1.0)
NUGGET_MPS = 0.003      # sample noise beyond the fixes' scatter (sub-grid flow, the trend's model error)
SIGMA_FLOOR_MPS = 0.005  # smallest prior spread of the correction


@dataclass
class CvChoice:
    """Leave-one-drifter-out choice: lambda (m/s), the correction's length (m) and prior
    spread (m/s), the surrogate's weight, the RMS held-out vector error (m/s) of the
    chosen estimate and of every candidate [(lambda, length, score, kind, weight)]."""

    lam_mps: float
    length_m: float
    sigma_mps: float
    score_mps: float
    table: list[tuple[float, float, float, str, float]] = field(default_factory=list)
    kind: str = "stream"       # the correction: "stream" (StreamGP) or "projected" (ProjectedGP)
    weight: float = 1.0        # the surrogate's weight alpha in the estimate alpha w_s + correction
    held_out_err_mps: np.ndarray | None = None   # [n, 2] measured - predicted (E, N) at each drifter, left out

    def gp(self, grid):
        """The chosen correction's prior on ``grid``."""
        return make_gp(grid, self.kind, self.length_m, self.sigma_mps)


CORRECTIONS = ("stream", "projected")


def make_gp(grid, kind: str, length_m: float, sigma_mps: float):
    """The correction prior of ``kind`` (services.flow_fit.residual): the divergence-free
    stream-function GP, or the coast-projected component GP with a regional mean part of
    the same spread."""
    if kind == "stream":
        return StreamGP(grid, length_m, sigma_mps)
    if kind == "projected":
        return ProjectedGP(grid, length_m, sigma_mps, sigma_mps)
    raise ValueError(f"unknown correction {kind!r}")


def small_scale_prior(grid, flow) -> StreamGP | None:
    """The prior of the current below the surrogate's scale (None when
    ``flow.fit_small_scale_sigma_mps`` is 0): a divergence-free, coast-tapered stream-function
    GP (residual.StreamGP) of length ``flow.fit_small_scale_length_m`` and spread
    ``flow.fit_small_scale_sigma_mps`` per component. A declared assumption about the bay, not a
    measurement of this window: nine drifters ~500 m apart cannot estimate a few-hundred-metre
    covariance per window (its per-window maximum-likelihood choice scattered over the whole
    candidate grid on the bench and did worse than a fixed one, docs/flowfit.md). It is added
    to the correction's long-scale prior (residual.SumGP), so the correction interpolates the
    drifters' small-scale departures only as far as that scale carries them; the
    cross-validation's candidates do not include it (with it there, the CV chose weak
    regularisation, docs/flowfit.md)."""
    sigma = float(flow.fit_small_scale_sigma_mps)
    if sigma <= 0.0:
        return None
    return StreamGP(grid, float(flow.fit_small_scale_length_m), sigma)


def _bvls(G: np.ndarray, r0: np.ndarray, lam: float, rows: np.ndarray, lo, hi) -> np.ndarray:
    """argmin |G_r z + r0_r|^2 / n_r + lam^2 |z|^2 / n_b over lo <= z <= hi (r: rows)."""
    n_b = G.shape[1]
    n_r = max(len(rows) // 2, 1)
    A = np.vstack([G[rows] / math.sqrt(n_r), lam / math.sqrt(n_b) * np.eye(n_b)])
    rhs = np.concatenate([-r0[rows] / math.sqrt(n_r), np.zeros(n_b)])
    return lsq_linear(A, rhs, bounds=(lo, hi), method="bvls").x


def _rows(idx: np.ndarray, n: int) -> np.ndarray:
    return np.concatenate([idx, n + idx])


def noise_var(s: DrifterSamples) -> np.ndarray:
    """Per-sample velocity noise variance (m/s)^2 for the correction."""
    return np.asarray(s.se_mps, float) ** 2 + NUGGET_MPS ** 2


def cv_choose(grid, G: np.ndarray, r0: np.ndarray, s: DrifterSamples, lams=LAMBDAS_MPS,
              lengths=LENGTHS_M, kinds=CORRECTIONS, weights=WEIGHTS) -> CvChoice:
    """Leave-one-drifter-out cross-validation over (lambda, surrogate weight alpha,
    correction kind, length) of the estimate "alpha x the linearised surrogate fitted
    without drifter i + the correction of the measured velocities' residuals under it",
    scored at drifter i. The linear model: w(z) - w_meas = G z + r0 (rows u then v).
    alpha shrinks the surrogate toward the correction alone (alpha = 0: a Gaussian-process
    interpolant of the drifters, with a regional mean for the projected kind): where the
    surrogate's structure away from the drifters is wrong, the held-out drifters say so
    and a small alpha wins, so the estimate does not do much worse than an interpolant.
    ``weights`` defaults to (1,) (the surrogate whole); ``SHRINK_WEIGHTS`` adds 0 and 0.5.
    The correction's prior spread for each (lambda, alpha) is the held-out RMS error per
    component of alpha x surrogate. alpha: the largest whose best score is within one
    standard error of the best of all (the one-standard-error rule); then, for that alpha,
    among scores within 2 % of its best, the largest lambda, then the stream kind and the
    longest length win (the smallest forcing, the smoothest correction)."""
    n = len(s)
    nv = noise_var(s)
    w_meas = np.concatenate([np.asarray(s.ve_mps, float), np.asarray(s.vn_mps, float)])
    table = []
    vec_err: dict[int, np.ndarray] = {}    # per-candidate held-out error vectors [n, 2] (measured - predicted)
    sig_of = {}
    done_zero = False
    # unit-spread prior covariances at the drifters (each prior scales with sigma^2)
    K1 = {(kind, L): make_gp(grid, kind, L, 1.0).cov(s.x_m, s.y_m, s.x_m, s.y_m) for kind in kinds for L in lengths}
    N = np.diag(np.concatenate([nv, nv])) + 1e-12 * np.eye(2 * n)
    for lam in lams:
        held = np.empty((n, 2 * n))     # residual w_meas - w at every drifter, fitted without i
        for i in range(n):
            keep = np.flatnonzero(np.arange(n) != i)
            z = _bvls(G, r0, lam, _rows(keep, n), -1.0, 1.0)
            held[i] = -(G @ z + r0)
        for alpha in weights:
            if alpha == 0.0 and done_zero:
                continue        # no surrogate: the same for every lambda
            done_zero = done_zero or alpha == 0.0
            held_a = alpha * held + (1.0 - alpha) * w_meas[None, :]
            e_sur = np.array([[held_a[i, i], held_a[i, n + i]] for i in range(n)])
            sigma = max(float(np.sqrt(np.mean(e_sur ** 2))), SIGMA_FLOOR_MPS)
            lam_a = float(lam) if alpha > 0.0 else float(max(lams))
            sig_of[(lam_a, float(alpha))] = sigma
            for kind in kinds:
                for L in lengths:
                    # leave-one-out GP predictions from one factorisation: the prediction at i
                    # from the others is r_i - B_i^-1 [K^-1 r]_i, B_i the 2 x 2 block of K^-1
                    # at i (Rasmussen & Williams 2006, eq. 5.12), for r = held_a[i]
                    Kinv = sla.cho_solve(sla.cho_factor(sigma * sigma * K1[(kind, L)] + N, lower=True),
                                         np.eye(2 * n))
                    KR = Kinv @ held_a.T
                    vec = np.array([np.linalg.solve(Kinv[np.ix_([i, n + i], [i, n + i])], KR[[i, n + i], i])
                                    for i in range(n)])
                    table.append((lam_a, float(L), float(np.sqrt(np.mean(np.sum(vec ** 2, axis=1)))), kind,
                                  float(alpha)))
                    vec_err[len(table) - 1] = vec
    # the weight: the largest alpha whose best mean squared held-out error is within one
    # standard error of the overall best (the one-standard-error rule, Hastie, Tibshirani
    # & Friedman 2009, sec. 7.10): the surrogate is shrunk only when the held-out drifters
    # say so beyond their own scatter
    k_best = min(range(len(table)), key=lambda k: table[k][2])
    e_best = np.sum(vec_err[k_best] ** 2, axis=1)
    limit = float(e_best.mean() + e_best.std(ddof=1) / math.sqrt(n)) if n > 1 else float(e_best.mean())
    alpha = max(t[4] for t in table if t[2] ** 2 <= limit)
    rows = [t for t in table if t[4] == alpha]
    best = min(t[2] for t in rows)
    ok = [t for t in rows if t[2] <= 1.02 * best]
    chosen = max(ok, key=lambda t: (t[0], t[3] == "stream", t[1]))
    lam, L, score, kind, alpha = chosen
    return CvChoice(lam, L, sig_of[(lam, alpha)], score, table, kind, alpha,
                    held_out_err_mps=vec_err[next(k for k, t in enumerate(table) if t is chosen)])


def _trust_region(model: FlowModel, fit_obj: "_Objective", lam: float, b_c, sols, deadline: float, delta: float,
                  max_rounds: int, rel_tol: float, t0: float, history: list) -> tuple[np.ndarray, tuple, int]:
    """Trust-region bounded least squares on true solves (module docstring); returns
    (b, solutions, true evaluations)."""
    scale = model.hi
    n_b = model.n_b
    evaluations = 0

    def objective(sols_, z_) -> float:
        return math.sqrt(fit_obj.E(sols_) ** 2 + lam * lam * float(np.mean(z_ * z_)))

    E_c = objective(sols, b_c / scale)
    gains: list[float] = []
    for _ in range(max_rounds):
        if time.perf_counter() > deadline or delta < 1e-3:
            break
        G = fit_obj.tangent(sols) * scale            # d w / d z
        z_c = b_c / scale
        lo = np.maximum(-1.0, z_c - delta)
        hi = np.minimum(1.0, z_c + delta)
        r0 = fit_obj.w(sols) - G @ z_c - fit_obj.w_meas
        z_new = _bvls(G, r0, lam, np.arange(G.shape[0]), lo, hi)
        n_d = max(G.shape[0] // 2, 1)
        E_pred = math.sqrt(float(np.sum((G @ z_new + r0) ** 2)) / n_d + lam * lam * float(np.mean(z_new ** 2)))
        if E_c - E_pred < rel_tol * 0.2 * max(E_c, 1e-6):
            break   # the linear model sees no further gain: converged
        try:
            sols_new = model.solve(z_new * scale, sols, b_c)
            E_new = objective(sols_new, z_new)
        except NotConverged:
            sols_new, E_new = None, math.inf
        evaluations += 1
        rho = (E_c - E_new) / max(E_c - E_pred, 1e-12)
        step = float(np.abs(z_new - z_c).max())
        if E_new < E_c:
            gains.append(E_c - E_new)
            b_c, sols, E_c = z_new * scale, sols_new, E_new
            if len(gains) >= 3 and sum(gains[-3:]) < rel_tol * E_c:
                history.append((time.perf_counter() - t0, evaluations, fit_obj.E(sols)))
                break   # three accepted steps gained less than rel_tol together: converged
            if rho > 0.5 and step > 0.9 * delta:
                delta = min(2.0 * delta, 2.0)
            elif rho < 0.25:
                delta = 0.5 * step
        else:
            delta = 0.4 * max(step, 1e-3)
        history.append((time.perf_counter() - t0, evaluations, fit_obj.E(sols)))
        log.debug("trust region: objective %.5f predicted %.5f true %.5f rho %.2f step %.3f delta %.3f",
                  E_c, E_pred, E_new, rho, step, delta)
    return b_c, sols, evaluations


def fit_flow(scenario, fixes: list[DrifterFix], previous: FitResult | None = None, budget_s: float | None = None,
             min_fit: int | None = None, seed: int = 0, max_rounds: int = 40, rel_tol: float = 0.01,
             regularization_mps: float | None = None, residual: bool | None = None,
             ensemble_members: int | None = None, idw_weight: float | None = None) -> FitResult:
    """The default estimate of one window (module docstring): trust-region least squares
    with cross-validated lambda, residual correction, bootstrap spread.

    ``fixes``: the window's DrifterFix messages (sampled per drifter over
    ``sample_window_s`` before the latest fix); ``previous``: the last window's result
    (warm start of b and of the Newton solutions); ``budget_s``: wall-time limit of the
    trust region (default flow.fit_budget_s). ``regularization_mps``: a fixed lambda
    (default flow.fit_regularization_mps; unset = cross-validated). ``residual`` (default
    flow.fit_residual_correction, True) adds the correction; ``ensemble_members``
    (default flow.ensemble_members, 32; 0 = none) sizes the bootstrap; ``idw_weight``
    (default flow.fit_idw_weight) blends the result with IDW of the fitting drifters
    (``_blend_idw``). Raises
    FlowFitError("insufficient_drifters", ...) when too few usable fitting drifters
    remain. The result's E_d and validation error are those of the final estimate;
    E_d_surrogate_mps that of the Navier-Stokes part.
    """
    from services.flow_fit.uncertainty import bootstrap_spread

    t0 = time.perf_counter()
    fl = scenario.flow
    budget_s = float(fl.fit_budget_s if budget_s is None else budget_s)
    deadline = t0 + budget_s
    model = flow_model(scenario)
    s, fit_s, val_s = _prepare(scenario, fixes, min_fit)
    fit_obj = _Objective(model, fit_s)
    scale = model.hi
    fixed = fl.fit_regularization_mps if regularization_mps is None else regularization_mps
    residual = bool(fl.fit_residual_correction) if residual is None else residual
    n_members = int(fl.ensemble_members if ensemble_members is None else ensemble_members)
    w_idw = float(fl.fit_idw_weight if idw_weight is None else idw_weight)
    grid = scenario.grid
    small = small_scale_prior(grid, fl) if residual else None

    def choose(sols_, b_) -> CvChoice:
        G = fit_obj.tangent(sols_) * scale
        r0 = fit_obj.w(sols_) - G @ (b_ / scale) - fit_obj.w_meas
        if fixed is not None:
            lams = (float(fixed),)
        else:
            lams = LAMBDAS_MPS
        return cv_choose(grid, G, r0, fit_s, lams, LENGTHS_M if residual else (LENGTHS_M[0],),
                         CORRECTIONS if residual else ("stream",), WEIGHTS if residual else (1.0,))

    b_c, sols = _start(previous, model)
    evaluations = 1
    history = [(time.perf_counter() - t0, evaluations, fit_obj.E(sols))]
    cv = choose(sols, b_c)
    delta = DELTA0_WARM if previous is not None else DELTA0_COLD
    b_c, sols, ev = _trust_region(model, fit_obj, cv.lam_mps, b_c, sols, deadline, delta, max_rounds, rel_tol, t0,
                                  history)
    evaluations += ev
    cv2 = choose(sols, b_c)
    if cv2.lam_mps != cv.lam_mps and time.perf_counter() < deadline:
        b_c, sols, ev = _trust_region(model, fit_obj, cv2.lam_mps, b_c, sols, deadline, DELTA0_WARM, max_rounds,
                                      rel_tol, t0, history)
        evaluations += ev
        cv2 = choose(sols, b_c)
    cv = cv2
    res = _finish(model, s, fit_obj, _Objective(model, val_s) if len(val_s) else None, b_c, sols, evaluations, 0,
                  t0, history)
    res.cv = cv
    if cv.held_out_err_mps is not None:          # the blend (_blend_idw) replaces it with the blend's
        res.held_out_err_mps, res.held_out_ids = np.asarray(cv.held_out_err_mps, float), np.asarray(fit_s.ids)
    res.E_d_surrogate_mps = res.E_d_mps
    if not residual:
        _blend_idw(res, grid, fit_s, w_idw)
        res.wall_s = time.perf_counter() - t0
        return res
    # correction: the residual of alpha x the surrogate at the fitting drifters
    n = len(fit_s)
    alpha = float(cv.weight)
    w_fit = fit_obj.w(sols)
    r = fit_obj.w_meas - alpha * w_fit
    long_gp = cv.gp(grid)
    gp = long_gp if small is None else SumGP(long_gp, small)
    post = gp.condition(fit_s.x_m, fit_s.y_m, r[:n], r[n:], noise_var(fit_s))
    cu, cv_ = post.grid_mean(grid)
    res.u_mps = np.where(grid.sea, alpha * res.u_mps + cu, 0.0)
    res.v_mps = np.where(grid.sea, alpha * res.v_mps + cv_, 0.0)
    su, sv = post.mean(s.x_m, s.y_m)
    res.fitted_ve_mps = alpha * res.fitted_ve_mps + su
    res.fitted_vn_mps = alpha * res.fitted_vn_mps + sv
    _sample_errors(res)
    if n_members > 0:
        G = fit_obj.tangent(sols) * scale
        r0 = w_fit - G @ (b_c / scale) - fit_obj.w_meas
        # the spread from the long-scale correction's posterior: the short-scale prior shapes the
        # estimate between the drifters, and its variance on top made the drifted clouds too wide
        # on the tuning truths (docs/flowfit.md, "The current below the surrogate's scale")
        post_sp = post if small is None else long_gp.condition(fit_s.x_m, fit_s.y_m, r[:n], r[n:],
                                                               noise_var(fit_s))
        sp_ = bootstrap_spread(scenario, post_sp, G, r0, b_c / scale, cv.lam_mps, model.coarse_tangent(sols, scale),
                               model.coarse_points(), fit_s, noise_var(fit_s), n_members,
                               np.random.default_rng(seed), _bvls, weight=alpha, w_meas=fit_obj.w_meas)
        res.u_std_mps, res.v_std_mps = sp_.u_std_mps, sp_.v_std_mps
        res.ens_mean_du_mps, res.ens_mean_dv_mps = sp_.mean_du_mps, sp_.mean_dv_mps
        res.var_at_samples = grid.bilinear(sp_.u_std_mps ** 2 + sp_.v_std_mps ** 2, s.x_m, s.y_m)
    _blend_idw(res, grid, fit_s, w_idw)
    res.wall_s = time.perf_counter() - t0
    return res


def _sample_errors(res: FitResult) -> None:
    """In place: E_d and the validation error of the fitted values at the samples."""
    s = res.samples
    for role, attr in (("fit", "E_d_mps"), ("validation", "validation_error_mps")):
        k = s.roles == role
        setattr(res, attr, _rms(np.concatenate([res.fitted_ve_mps[k] - s.ve_mps[k], res.fitted_vn_mps[k] - s.vn_mps[k]]))
                if k.any() else math.nan)


def _blend_idw(res: FitResult, grid, fit_s: DrifterSamples, w: float) -> None:
    """In place: estimate = (1 - w) x estimate + w x IDW of the fitting samples (power
    by leave-one-drifter-out cross-validation, coast-consistent; services.flow_fit.interpolate),
    on the grid and at every sample; E_d and the validation error recomputed. The spread
    stays the surrogate ensemble's (IDW has no error model of its own: a declared
    approximation whose calibration the bench measures, with D's measured drift error on
    top); the ensemble's mean offset scales with 1 - w."""
    from services.flow_fit.interpolate import blend_weight_cv, idw_field, idw_held_out_errors, idw_power_cv

    if w <= 0.0:
        return
    if not 0.0 <= w <= 1.0:
        raise ValueError(f"flow.fit_idw_weight {w} outside [0, 1]")
    s = res.samples
    xs, ys, us, vs = fit_s.x_m, fit_s.y_m, fit_s.ve_mps, fit_s.vn_mps
    power, _ = idw_power_cv(xs, ys, us, vs)
    cv = getattr(res, "cv", None)
    if cv is not None and cv.held_out_err_mps is not None and len(cv.held_out_err_mps) == len(xs):
        e_idw = idw_held_out_errors(xs, ys, us, vs, power)
        res.idw_weight_cv = blend_weight_cv(cv.held_out_err_mps, e_idw, w)[0]
        res.held_out_err_mps = (1.0 - w) * np.asarray(cv.held_out_err_mps, float) + w * np.asarray(e_idw, float)
        res.held_out_ids = np.asarray(fit_s.ids)
    iu, iv = idw_field(grid, xs, ys, us, vs, power)
    res.u_model_mps, res.v_model_mps = res.u_mps, res.v_mps
    res.u_mps = np.where(grid.sea, (1.0 - w) * res.u_mps + w * iu, 0.0)
    res.v_mps = np.where(grid.sea, (1.0 - w) * res.v_mps + w * iv, 0.0)
    su, sv = idw_field(grid, xs, ys, us, vs, power, s.x_m, s.y_m)
    res.fitted_ve_mps = (1.0 - w) * res.fitted_ve_mps + w * su
    res.fitted_vn_mps = (1.0 - w) * res.fitted_vn_mps + w * sv
    if res.ens_mean_du_mps is not None:
        res.ens_mean_du_mps = (1.0 - w) * res.ens_mean_du_mps
        res.ens_mean_dv_mps = (1.0 - w) * res.ens_mean_dv_mps
    _sample_errors(res)
    res.idw_weight, res.idw_power = float(w), float(power)


def estimate_flow(scenario, fixes: list[DrifterFix], method: str = "tr-lsq", previous: FitResult | None = None,
                  budget_s: float | None = None, min_fit: int | None = None, seed: int = 0) -> FitResult:
    """One window by ``method``: ``tr-lsq`` (default, ``fit_flow``) or ``paper``
    (``fit_plain_pso``: PSO on full solves for ``budget_s``, default flow.fit_budget_s)."""
    if method == "paper":
        budget = float(scenario.flow.fit_budget_s if budget_s is None else budget_s)
        return fit_plain_pso(scenario, fixes, budget, previous=previous, min_fit=min_fit, seed=seed)
    if method != "tr-lsq":
        raise ValueError(f"unknown flow-fit method {method!r} (tr-lsq or paper)")
    return fit_flow(scenario, fixes, previous=previous, budget_s=budget_s, min_fit=min_fit, seed=seed)


METHODS = ("tr-lsq", "paper")


def fit_plain_pso(scenario, fixes: list[DrifterFix], budget_s: float, previous: FitResult | None = None,
                  min_fit: int | None = None, seed: int = 0, n_particles: int = 20) -> FitResult:
    """The paper's procedure (``--method paper``): the fixes of flow.averaging_window_s
    averaged per drifter, plain E_d, PSO whose every evaluation is a full solve of both
    base models (warm-started from the best solution so far), until ``budget_s`` runs
    out; no correction, no spread."""
    t0 = time.perf_counter()
    deadline = t0 + budget_s
    model = flow_model(scenario)
    s, fit_s, val_s = _prepare(scenario, fixes, min_fit, trend=False)
    fit_obj = _Objective(model, fit_s)
    val_obj = _Objective(model, val_s) if len(val_s) else None
    b0, start = _start(previous, model)
    best = {"E": fit_obj.E(start), "b": b0, "sols": start}
    counters = {"evals": 1}
    history = [(time.perf_counter() - t0, 1, best["E"])]

    def f(Z: np.ndarray) -> np.ndarray:
        out = np.full(len(Z), np.inf)
        for k, z in enumerate(Z):
            if time.perf_counter() >= deadline:
                break
            b = z * model.hi
            try:
                sols = model.solve(b, best["sols"], best["b"])
            except NotConverged:
                continue
            counters["evals"] += 1
            out[k] = fit_obj.E(sols)
            if out[k] < best["E"]:
                best.update(E=out[k], b=b, sols=sols)
            history.append((time.perf_counter() - t0, counters["evals"], best["E"]))
        return out

    pso(f, -np.ones(model.n_b), np.ones(model.n_b), n_particles=n_particles, max_iter=10 ** 6,
        seeds=[b0 / model.hi], rng=np.random.default_rng(seed), deadline=deadline, stall_iter=10 ** 6)
    res = _finish(model, s, fit_obj, val_obj, best["b"], best["sols"], counters["evals"], 0, t0, history)
    res.method, res.E_d_surrogate_mps = "paper", res.E_d_mps
    return res

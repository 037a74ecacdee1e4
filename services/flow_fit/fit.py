"""Fit the fused surrogate flow w_s = w_b(b_b) + w_o(b_o) to drifter velocities. Pure
numerics, no I/O.

Objective (paper): E_d(b) = sqrt(mean_i |w_measured,i - w_s(b; z_i)|^2) over the fitting
drifters, b_l <= b <= b_u (|w_t| <= flow.wt_bound_mps, |p0| <= flow.p_bound_m2s2).
Validation drifters never enter the fit; their RMS velocity error is reported.

Speed: one full evaluation (both base models solved by Newton) costs about 0.3 s warm
and 2 s cold. Instead of spending every PSO evaluation on full solves, the fit runs a
trust-region loop around true Navier-Stokes solutions:
  1. solve both models at the centre b_c (warm-started), and from the Newton LU factors
     get the tangent response G = d w_s(z_i) / d b (16 back-substitutions per model);
  2. PSO (the paper's optimiser) minimises the linearised E_d within the trust region
     intersected with the bounds, evaluating a whole swarm in microseconds; its swarm
     is seeded with b_c and with the exact bounded least-squares minimiser of the
     linear model (scipy lsq_linear), so PSO starts from the best local answer;
  3. a true solve at the candidate decides: accepted if the true E_d fell, and the
     region grows or shrinks with the ratio of actual to predicted improvement.
The reported field is always the true Navier-Stokes solution at the returned b.
``fit_plain_pso`` is the paper's procedure (PSO on full solves) for the benchmark.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.optimize import lsq_linear

from shared.messages import DrifterFix, FlowField, GridSpec
from services.flow_fit.models import BaseModel, bounded_model, open_model
from services.flow_fit.ns import NotConverged, Solution
from services.flow_fit.pso import pso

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
    """Per-drifter averages over the averaging window (ENU metres, m/s)."""

    ids: np.ndarray
    roles: np.ndarray          # "fit" | "validation"
    x_m: np.ndarray
    y_m: np.ndarray
    ve_mps: np.ndarray
    vn_mps: np.ndarray
    t_s: np.ndarray            # time of the latest fix of each drifter
    rejected: dict[int, str] = field(default_factory=dict)   # drifter id -> reason

    def select(self, mask: np.ndarray) -> "DrifterSamples":
        return DrifterSamples(self.ids[mask], self.roles[mask], self.x_m[mask], self.y_m[mask],
                              self.ve_mps[mask], self.vn_mps[mask], self.t_s[mask], dict(self.rejected))

    def __len__(self) -> int:
        return len(self.ids)


def sample_drifters(scenario, fixes: list[DrifterFix], t_end_s: float | None = None,
                    window_s: float | None = None, max_speed_mps: float = MAX_SPEED_MPS) -> DrifterSamples:
    """Average each drifter's fixes over [t_end - window, t_end] (default: the latest fix
    time, flow.averaging_window_s). Fixes with non-finite or absurd velocities are
    dropped; a drifter whose mean position is on land or outside the domain is
    rejected (reason in ``rejected``)."""
    window_s = float(scenario.flow.averaging_window_s if window_s is None else window_s)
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
        ok &= np.isfinite(x) & np.isfinite(y)
        if not ok.any():
            rejected[did] = "no valid velocity (NaN or absurd)"
            continue
        xm, ym = float(x[ok].mean()), float(y[ok].mean())
        if not bool(grid.inside(xm, ym)):
            rejected[did] = "outside the domain"
            continue
        if not bool(grid.is_sea(xm, ym)):
            rejected[did] = "on land"
            continue
        role = fl[-1].role if fl[-1].role in ("fit", "validation") else "fit"
        rows.append((did, role, xm, ym, float(ve[ok].mean()), float(vn[ok].mean()), max(f.t_s for f in fl)))
    if not rows:
        return DrifterSamples(np.zeros(0, int), np.zeros(0, "<U10"), *[np.zeros(0)] * 5, rejected=rejected)
    ids, roles, xs, ys, ves, vns, ts = zip(*rows)
    return DrifterSamples(np.array(ids), np.array(roles), np.array(xs), np.array(ys), np.array(ves),
                          np.array(vns), np.array(ts), rejected)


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
    surrogate_evaluations: int = 0    # PSO evaluations on the linearised model
    status: str = "ok"
    detail: str = ""
    samples: DrifterSamples | None = None
    fitted_ve_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))   # model at each sample
    fitted_vn_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    x_bounded: np.ndarray | None = None     # Navier-Stokes unknowns, for warm starts
    x_open: np.ndarray | None = None
    history: list[tuple[float, int, float]] = field(default_factory=list)   # (wall s, evaluations, E_d)
    solve_s: dict[str, float] = field(default_factory=dict)

    def to_message(self, t_valid_s: float, grid: GridSpec | None = None, S_m: float = math.nan,
                   S_validation_m: float = math.nan, D_m2s: float = math.nan, window: int = 0,
                   status: str | None = None, detail: str | None = None) -> FlowField:
        if grid is None:
            raise ValueError("grid (GridSpec of scenario.grid) is required")
        return FlowField(
            t_valid_s=float(t_valid_s), grid=grid, u_mps=self.u_mps.astype(np.float32),
            v_mps=self.v_mps.astype(np.float32), status=status or self.status,
            detail=self.detail if detail is None else detail, E_d_mps=float(self.E_d_mps),
            validation_error_mps=float(self.validation_error_mps), S_m=float(S_m),
            S_validation_m=float(S_validation_m), D_m2s=float(D_m2s), evaluations=int(self.evaluations),
            wall_s=float(self.wall_s), n_fit=int(self.n_fit), n_validation=int(self.n_validation),
            b=np.asarray(self.b, np.float64), window=int(window))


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


def _prepare(scenario, fixes, min_fit: int | None):
    s = sample_drifters(scenario, fixes)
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


def fit_flow(scenario, fixes: list[DrifterFix], previous: FitResult | None = None, budget_s: float | None = None,
             min_fit: int | None = None, seed: int = 0, max_rounds: int = 40, rel_tol: float = 0.01,
             regularization_mps: float | None = None) -> FitResult:
    """Fit the fused surrogate to the drifter fixes of one window (see module docstring).

    ``fixes``: the window's DrifterFix messages (averaged per drifter over
    flow.averaging_window_s before the latest fix); ``previous``: the last window's
    result (warm start of b and of the Newton solutions); ``budget_s``: wall-time limit
    (default flow.fit_budget_s). Raises FlowFitError("insufficient_drifters", ...) when
    too few usable fitting drifters remain. Candidate solves that fail to converge are
    rejected (the region shrinks); the result is always the best true solution found.
    Stops at the budget, or when three accepted steps together gained less than
    ``rel_tol`` of E_d (the remaining valley is flat: further gains overfit the noise).

    ``regularization_mps`` (default flow.fit_regularization_mps, 0 = the paper's plain
    E_d) adds lambda^2 mean(z^2), z = b / bound, to E_d^2: with 32 control values and
    18 velocity components from 9 drifters the plain fit is under-determined, and a
    small lambda keeps unobserved boundary forcing weak. The reported E_d is always the
    plain one.
    """
    t0 = time.perf_counter()
    budget_s = float(scenario.flow.fit_budget_s if budget_s is None else budget_s)
    deadline = t0 + budget_s
    model = flow_model(scenario)
    s, fit_s, val_s = _prepare(scenario, fixes, min_fit)
    fit_obj = _Objective(model, fit_s)
    val_obj = _Objective(model, val_s) if len(val_s) else None
    rng = np.random.default_rng(seed)
    scale = model.hi.copy()                  # work in z = b / bound, z in [-1, 1]
    lam = float(scenario.flow.fit_regularization_mps if regularization_mps is None else regularization_mps)
    n_d, n_b = len(fit_s), model.n_b

    def objective(sols_, z_) -> float:
        return math.sqrt(fit_obj.E(sols_) ** 2 + lam * lam * float(np.mean(z_ * z_)))

    b_c, sols = _start(previous, model)
    evaluations, surrogate_evals = 1, 0
    E_c = objective(sols, b_c / scale)
    history = [(time.perf_counter() - t0, evaluations, fit_obj.E(sols))]
    # trust region in z = b / bound; from rest the first steps stay short so Newton
    # from the tangent prediction converges (a long first step falls back to
    # pseudo-transient solves costing 5-10x more)
    delta = DELTA0_WARM if previous is not None else DELTA0_COLD
    gains: list[float] = []
    for _ in range(max_rounds):
        if time.perf_counter() > deadline or delta < 1e-3:
            break
        G = fit_obj.tangent(sols) * scale            # d w / d z
        w_c = fit_obj.w(sols)
        z_c = b_c / scale
        lo = np.maximum(-1.0, z_c - delta)
        hi = np.minimum(1.0, z_c + delta)
        r_c = w_c - G @ z_c - fit_obj.w_meas          # linear model: w = r_c + G z + w_meas
        # objective^2 = |G z + r_c|^2 / n_d + lam^2 |z|^2 / n_b: a bounded least-squares
        A = np.vstack([G / math.sqrt(n_d), lam / math.sqrt(n_b) * np.eye(n_b)])
        rhs = np.concatenate([-r_c / math.sqrt(n_d), np.zeros(n_b)])
        lsq = lsq_linear(A, rhs, bounds=(lo, hi), method="bvls")
        res = pso(lambda Z: np.sqrt(np.sum((Z @ G.T + r_c) ** 2, axis=1) / n_d + lam * lam * np.mean(Z * Z, axis=1)),
                  lo, hi, n_particles=40, max_iter=150, seeds=[z_c, lsq.x], rng=rng, deadline=deadline,
                  stall_iter=20)
        surrogate_evals += res.evaluations
        E_pred = res.f
        if E_c - E_pred < rel_tol * 0.2 * max(E_c, 1e-6):
            break   # the linear model sees no further gain: converged
        z_new = res.x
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
    return _finish(model, s, fit_obj, val_obj, b_c, sols, evaluations, surrogate_evals, t0, history)


def fit_plain_pso(scenario, fixes: list[DrifterFix], budget_s: float, previous: FitResult | None = None,
                  min_fit: int | None = None, seed: int = 0, n_particles: int = 20) -> FitResult:
    """The paper's procedure: PSO whose every evaluation is a full solve of both base
    models (warm-started from the best solution so far), until ``budget_s`` runs out."""
    t0 = time.perf_counter()
    deadline = t0 + budget_s
    model = flow_model(scenario)
    s, fit_s, val_s = _prepare(scenario, fixes, min_fit)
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
    return _finish(model, s, fit_obj, val_obj, best["b"], best["sols"], counters["evals"], 0, t0, history)

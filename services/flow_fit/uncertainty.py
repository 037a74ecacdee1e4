"""How uncertain the fitted flow is, the per-cell diffusion coefficient that follows, and
the calibration of a drifted point distribution. Pure numerics, ENU metres, m/s, s.

Spread (``bootstrap_spread``): members from a bootstrap over the fitting drifters
(Efron & Tibshirani 1993): each resample refits the linearised surrogate (the tangent G
at the fitted b, same lambda, bounded least squares), and the residual correction
conditioned on every drifter's residual under that member's surrogate is added (the
measured velocities stay measured: near a drifter every member agrees with it);
member - estimate is evaluated on the flow grid (100 m) and bilinearly interpolated to
the output grid. The published variance per component is the bootstrap variance plus
the correction's posterior variance given all drifters (law of total variance: the
bootstrap carries the surrogate's dependence on which drifters were seen, the
posterior variance what no drifter constrains). It is small at the drifters and grows
away from them, and where the boundary forcing is poorly constrained (near the open
boundary).

Diffusion (``diffusion_field``): a velocity error dv persisting over the update period
T_u moves a particle by |dv| T_u; a 2D diffusion gives a mean squared displacement
4 D T_u (the paper's S^2 = 4 D T_u). So the flow's own uncertainty gives
D_flow(x) = (var_u + var_v)(x) T_u / 4, and what the drift error S_i of the drifters
over T_u shows beyond what the spread at their start points predicts is a uniform
remainder D_res = max(0, mean_i S_i^2 - T_u^2 mean_i var(x_i)) / (4 T_u) (unresolved
time dependence, sub-grid motion). D(x) = clip(D_res + D_flow(x), D_lo, D_max), D_lo the
scenario's floor D_min only without drift errors (the first window): D_res measures the
dispersion the floor stands in for. Beyond T_u the GCS grows D with the field's age
(shared.drift.diffusion_growth) with the exponent the flow fit measures per window from
its drifters' drift errors at T_u and at flow.growth_lag_s (shared.drift.growth_exponent;
ballistic, 2, until a field that old exists).

Multiplicative inflation (an option, ``inflation="multiplicative"``; not the default): the
ensemble forecaster's alternative to an additive remainder (Anderson & Anderson 1999,
Anderson 2001): the spread scaled by what the drift errors show, D(x) = clip(k D_flow(x),
D_lo, D_max), k = clip(mean_i S_i^2 / (T_u^2 mean_i var(x_i)), 1, 100), which keeps the
spread's structure (narrow where the flow is known, wide where it is not) instead of
adding the same D_res everywhere. Tried on the bench (docs/flowfit.md).

Local remainder (an option, ``inflation="local"``; not the default): each fitting
drifter's own remainder r_i = max(0, S_i^2 - T_u^2 var(x_i)) / (4 T_u), interpolated by
inverse distance (power 2) from the drifters' start points, in place of the one D_res: a
drifter whose drift error outgrew its spread marks less predictable water there.
Tried on the bench (docs/flowfit.md).

Held-out floor (an option, ``held_out_mps``; not the default): the leave-one-drifter-out
cross-validation's RMS held-out vector error s_cv (m/s, ``fit.CvChoice.score_mps``, from
the fitting drifters only) as a floor of the velocity variance, max(var_u + var_v,
s_cv^2), on the argument that a point between drifters is not a drifter. Measured on the
bench (docs/flowfit.md, 21 Dec) it over-disperses: s_cv was 0.023-0.063 m/s against
validation errors of 0.008-0.033 m/s (leaving one drifter out of a nine-drifter cluster
makes the edge drifters extrapolations), it exceeded the spread on every sea cell (a
uniform D, no longer larger where the flow is unknown), and 0.92 / 0.88 of the
validation positions fell inside the 50 % regions at 10 / 60 min (0.96 / 0.88 in a
second run). The default is the spread alone.

Calibration (``drift_particles``, ``region_rank``): particles from a start point drift
through the steady field with the random walk of the m field's diffusion
(dX = w dt + grad D dt + sqrt(2 D) dW: the Ito form of dm/dt = div(D grad m) - div(w m)
that services.gcs.field solves), D growing after T_u as the GCS grows it
(shared.drift.diffusion_growth: D(t) = D for t <= T_u, p D (t / T_u)^(p - 1) beyond, p
the measured growth exponent). A true position is inside the cloud's q-region when the
fraction of particles nearer to the cloud's mean (Mahalanobis distance in the cloud's
covariance) is at most q.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.linalg as sla

from shared.config import D_INFLATIONS as INFLATIONS
from shared.domain import SeaGrid
from shared.drift import BALLISTIC_EXPONENT, DIFFUSIVE_EXPONENT, diffusion_factor, gridded_velocity, rk4_step

from services.flow_fit.interpolate import idw_points


@dataclass
class Spread:
    u_std_mps: np.ndarray      # [ny, nx] on scenario.grid, 0 on land
    v_std_mps: np.ndarray
    mean_du_mps: np.ndarray    # ensemble mean minus the estimate
    mean_dv_mps: np.ndarray
    members: int


def _to_grid(src: SeaGrid, vals: np.ndarray, grid: SeaGrid) -> np.ndarray:
    X, Y = grid.meshgrid()
    return np.where(grid.sea, src.bilinear(vals.reshape(src.shape), X, Y), 0.0)


def bootstrap_spread(scenario, post, G: np.ndarray, r0: np.ndarray, z_hat: np.ndarray, lam: float,
                     T_coarse: np.ndarray, coarse_xy: tuple[np.ndarray, np.ndarray], fit_s, noise_var: np.ndarray,
                     n_members: int, rng: np.random.Generator, bvls: Callable, weight: float = 1.0,
                     w_meas: np.ndarray | None = None) -> Spread:
    """See module docstring. ``post``: the correction's posterior given all fitting
    drifters; G, r0: the linearised surrogate at the drifters (w - w_meas = G z + r0);
    T_coarse: [2 Nc, n_b] its tangent at the flow grid's cell centres ``coarse_xy``;
    ``weight`` the surrogate's weight alpha in the estimate (alpha w_s + correction of
    w_meas - alpha w_s; ``w_meas`` [2 n] needed when alpha != 1)."""
    if weight != 1.0 and w_meas is None:
        raise ValueError("w_meas is required when the surrogate's weight is not 1")
    n = len(fit_s)
    xc, yc = coarse_xy
    nc = len(xc)
    Kco = post.gp.cov(xc, yc, post.x, post.y)          # the correction's mean is linear in the residuals
    devs = np.empty((n_members, 2 * nc))
    for k in range(n_members):
        while True:
            idx = rng.integers(0, n, n)
            if len(np.unique(idx)) >= min(3, n):
                break
        z_k = bvls(G, r0, lam, np.concatenate([idx, n + idx]), -1.0, 1.0)
        r_k = -(G @ z_k + r0)                          # every drifter's residual under member k's surrogate
        if weight != 1.0:
            r_k = weight * r_k + (1.0 - weight) * w_meas
        devs[k] = weight * (T_coarse @ (z_k - z_hat)) + Kco @ sla.cho_solve(post.cho, r_k - post.r)
    grid = scenario.grid
    src = scenario.flow_grid
    mean = devs.mean(axis=0)
    var = devs.var(axis=0)
    X, Y = grid.meshgrid()
    pu, pv = post.var(X, Y)
    vu = _to_grid(src, var[:nc], grid) + np.where(grid.sea, pu, 0.0)
    vv = _to_grid(src, var[nc:], grid) + np.where(grid.sea, pv, 0.0)
    return Spread(np.sqrt(vu), np.sqrt(vv), _to_grid(src, mean[:nc], grid), _to_grid(src, mean[nc:], grid),
                  n_members)


LOCAL_IDW_POWER = 2.0        # the "local" remainder's inverse-distance power
INFLATION_MAX = 100.0        # the largest multiplicative inflation of the spread


def diffusion_field(grid: SeaGrid, u_std_mps: np.ndarray, v_std_mps: np.ndarray, T_u_s: float,
                    drift_errors_m=None, var_at_starts=None, D_min_m2s: float = 0.0,
                    D_max_m2s: float = math.inf, floor_always: bool = False,
                    held_out_mps: float | None = None, inflation: str = "additive",
                    starts_xy_m=None) -> tuple[np.ndarray, float]:
    """(D [ny, nx] m^2/s, D_res m^2/s) from the spread and the drifters' drift errors
    (module docstring); without drift errors D_res = 0. 0 on land. The floor D_min
    applies only without drift errors (or with ``floor_always``): D_res is the measured
    dispersion the floor stands in for, and a floor on top of it widens the cloud where
    the flow is known (the bench's calibration, docs/flowfit.md). ``held_out_mps``: the
    cross-validated held-out velocity error (m/s), the floor of the velocity variance
    (module docstring); None or NaN: the spread alone. ``inflation``: "additive" (D_res
    added, the default), "multiplicative" (the spread scaled; the second value returned
    is then the factor k) or "local" (each drifter's own remainder, interpolated from its
    start point, ``starts_xy_m`` [n, 2] m; the second value is their mean)."""
    if inflation not in INFLATIONS:
        raise ValueError(f"inflation must be one of {INFLATIONS}, got {inflation!r}")
    var = np.asarray(u_std_mps, float) ** 2 + np.asarray(v_std_mps, float) ** 2
    floor2 = 0.0
    if held_out_mps is not None and math.isfinite(held_out_mps) and held_out_mps > 0:
        floor2 = float(held_out_mps) ** 2
        var = np.maximum(var, floor2)
    D_res, k = 0.0, 1.0
    evidence = drift_errors_m is not None and len(drift_errors_m) > 0
    if evidence:
        e2 = float(np.mean(np.asarray(drift_errors_m, float) ** 2))
        # the variance the field already carries at the start points (floored like var:
        # D_res is only what the drift errors show beyond it, not counted twice)
        v0 = (float(np.mean(np.maximum(np.asarray(var_at_starts, float), floor2)))
              if var_at_starts is not None and len(var_at_starts) else floor2)
        D_res = max(0.0, e2 - T_u_s * T_u_s * v0) / (4.0 * T_u_s)
        if inflation == "multiplicative":
            k = float(np.clip(e2 / (T_u_s * T_u_s * v0), 1.0, INFLATION_MAX)) if v0 > 0 else INFLATION_MAX
    D_lo = D_min_m2s if (floor_always or not evidence) else 0.0
    if inflation == "local" and evidence:
        e_i2 = np.asarray(drift_errors_m, float) ** 2
        v_i = (np.maximum(np.asarray(var_at_starts, float), floor2) if var_at_starts is not None
               and len(var_at_starts) == len(e_i2) else np.full(len(e_i2), floor2))
        r_i = np.maximum(0.0, e_i2 - T_u_s * T_u_s * v_i) / (4.0 * T_u_s)
        st = np.asarray(starts_xy_m, float).reshape(-1, 2)
        if len(st) != len(r_i):
            raise ValueError(f"local remainder: {len(r_i)} drift errors but {len(st)} start points")
        X, Y = grid.meshgrid()
        D_loc, _ = idw_points(st[:, 0], st[:, 1], r_i, np.zeros_like(r_i), LOCAL_IDW_POWER, X, Y)
        D = np.clip(D_loc + var * T_u_s / 4.0, D_lo, D_max_m2s)
        return np.where(grid.sea, D, 0.0), float(np.mean(r_i))
    if inflation == "multiplicative":
        D = np.clip(k * var * T_u_s / 4.0, D_lo, D_max_m2s)
        return np.where(grid.sea, D, 0.0), k
    D = np.clip(D_res + var * T_u_s / 4.0, D_lo, D_max_m2s)
    return np.where(grid.sea, D, 0.0), D_res


def diffusion_for_fit(grid: SeaGrid, res, T_u_s: float, drift_errors_m=None, starts_xy_m=None,
                      D_min_m2s: float = 0.0, D_max_m2s: float = math.inf, floor_always: bool = False,
                      held_out: bool = False, inflation: str = "additive") -> tuple[np.ndarray | None, float | None]:
    """``diffusion_field`` for a fit result (``fit.FitResult``: its u_std_mps / v_std_mps
    spread; with ``held_out`` also its cross-validated held-out error ``cv.score_mps`` as
    the variance floor, module docstring), the spread at the
    drifters' start points ``starts_xy_m`` [n, 2] taken from it. (None, None) when the fit
    has no spread (``--method paper``); ``diffusion_for_scenario_fit`` gives it the scenario's
    floor, cap and inflation."""
    if res.u_std_mps is None:
        return None, None
    errs = None if drift_errors_m is None or len(drift_errors_m) == 0 else np.asarray(drift_errors_m, float)
    var0 = None
    if errs is not None and starts_xy_m is not None and len(starts_xy_m):
        st = np.asarray(starts_xy_m, float).reshape(-1, 2)
        var0 = grid.bilinear(res.u_std_mps ** 2 + res.v_std_mps ** 2, st[:, 0], st[:, 1])
    cv = getattr(res, "cv", None)
    s_cv = float(cv.score_mps) if (held_out and cv is not None) else None
    return diffusion_field(grid, res.u_std_mps, res.v_std_mps, T_u_s, errs, var0, D_min_m2s, D_max_m2s,
                           floor_always=floor_always, held_out_mps=s_cv, inflation=inflation,
                           starts_xy_m=None if starts_xy_m is None else np.asarray(starts_xy_m, float).reshape(-1, 2))


def diffusion_for_scenario_fit(scenario, res, T_u_s: float, drift_errors_m=None,
                               starts_xy_m=None) -> tuple[np.ndarray | None, float | None]:
    """``diffusion_for_fit`` with the scenario's [flow] floor, cap and inflation
    (D_min_m2s, D_max_m2s, D_inflation): the per-cell D the service, ``valun flowfit``
    and the bench's default publish."""
    fl = scenario.flow
    return diffusion_for_fit(scenario.grid, res, T_u_s, drift_errors_m, starts_xy_m, float(fl.D_min_m2s),
                             float(fl.D_max_m2s), inflation=fl.D_inflation)


def drift_particles(grid: SeaGrid, u_mps: np.ndarray, v_mps: np.ndarray, D_m2s, xy0_m: np.ndarray,
                    horizons_s, T_u_s: float, n_particles: int, rng: np.random.Generator,
                    dt_s: float = 30.0, growth_exponent: float = BALLISTIC_EXPONENT,
                    release_age_s: float | None = None,
                    sequence_exponent: float = DIFFUSIVE_EXPONENT) -> dict[float, np.ndarray]:
    """Clouds {horizon s: [n_starts, n_particles, 2]} of particles released at each start
    point (module docstring). ``D_m2s``: scalar or [ny, nx] on ``grid``, grown past T_u
    with ``growth_exponent`` and, with ``release_age_s`` (the particles' age at the start,
    s), with their age and ``sequence_exponent`` (shared.drift.diffusion_factor, the GCS's
    law). Particles whose step ends on land stay (stranded), as drifters do in
    services.flow_fit.drift."""
    xy0 = np.asarray(xy0_m, float).reshape(-1, 2)
    horizons = sorted(float(h) for h in horizons_s)
    D = np.broadcast_to(np.asarray(D_m2s, float), grid.shape).astype(float)
    Dy, Dx = np.gradient(D, grid.cell_m)
    f = gridded_velocity(grid, u_mps, v_mps)
    p = np.repeat(xy0, n_particles, axis=0)
    out: dict[float, np.ndarray] = {}
    t = 0.0
    for h in horizons:
        while t < h - 1e-9:
            step = min(dt_s, h - t)
            tm = t + 0.5 * step
            grow = diffusion_factor(tm, None if release_age_s is None else release_age_s + tm, T_u_s,
                                    growth_exponent, sequence_exponent)
            x, y = p[:, 0], p[:, 1]
            Dp = np.maximum(grid.bilinear(D, x, y), 0.0) * grow
            drift = np.stack([grid.bilinear(Dx, x, y), grid.bilinear(Dy, x, y)], axis=1) * grow
            nxt = rk4_step(f, p, step) + drift * step + np.sqrt(2.0 * Dp * step)[:, None] * rng.standard_normal(p.shape)
            ok = (np.asarray(grid.is_sea(nxt[:, 0], nxt[:, 1]), bool)
                  | ~np.asarray(grid.inside(nxt[:, 0], nxt[:, 1]), bool))
            p = np.where(ok[:, None], nxt, p)
            t += step
        out[h] = p.reshape(len(xy0), n_particles, 2).copy()
    return out


def region_rank(cloud: np.ndarray, xy: np.ndarray) -> float:
    """Fraction of the cloud's particles [P, 2] nearer to its mean than ``xy`` in the
    cloud's Mahalanobis distance: ``xy`` is inside the cloud's q-region iff rank <= q."""
    mu = cloud.mean(axis=0)
    C = np.cov(cloud.T) + 1e-6 * np.eye(2)
    Ci = np.linalg.inv(C)
    d = cloud - mu
    dp = np.einsum("pi,ij,pj->p", d, Ci, d)
    e = np.asarray(xy, float) - mu
    return float(np.mean(dp < e @ Ci @ e))

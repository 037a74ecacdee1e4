"""Drift error assessment and the adaptive diffusion coefficient (paper, "Drifting error
assessment", eq. S(t) and D = S^2 / (4 T_u)). Pure numerics, ENU metres, seconds.

Each drifter is integrated (RK4) from its measured position at t - T_u through the
previous window's (steady) field, and compared with its measured position at t:
S = mean distance. D follows the configured estimator (method notes):
  paper:          S^2 = 4 D T   -> D = S^2 / (4 T)   (2D Brownian MSD, the paper's choice)
  rao:            e^2 = 2 D T   -> D = S^2 / (2 T)   (RA-L paper)
  mean_distance:  E|r| = sqrt(pi D T) for an isotropic Gaussian -> D = S^2 / (pi T)
then clipped to [D_min, D_max].
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from shared.domain import SeaGrid

ESTIMATORS = {"paper": 4.0, "rao": 2.0, "mean_distance": math.pi}


VelocityFn = Callable[[np.ndarray], np.ndarray]


def gridded_velocity(grid: SeaGrid, u_mps: np.ndarray, v_mps: np.ndarray) -> VelocityFn:
    """Points [n, 2] (ENU m) -> velocities [n, 2] (m/s), bilinear in a steady cell-centred
    field on ``grid`` (clamped at the box edge)."""
    def f(p: np.ndarray) -> np.ndarray:
        return np.stack([grid.bilinear(u_mps, p[:, 0], p[:, 1]), grid.bilinear(v_mps, p[:, 0], p[:, 1])], axis=1)
    return f


def rk4_step(f: VelocityFn, xy_m: np.ndarray, h_s) -> np.ndarray:
    """One classical Runge-Kutta step of points [n, 2] through the velocity ``f``;
    ``h_s`` is a scalar or per point [n, 1] (seconds). The one RK4 of every point
    advection in Valun (drift error, the simulator's presearch, the report's paths)."""
    k1 = f(xy_m)
    k2 = f(xy_m + 0.5 * h_s * k1)
    k3 = f(xy_m + 0.5 * h_s * k2)
    k4 = f(xy_m + h_s * k3)
    return xy_m + h_s / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def advect_rk4(grid: SeaGrid, u_mps: np.ndarray, v_mps: np.ndarray, xy_m: np.ndarray, duration_s,
               max_step_s: float = 30.0, strand: bool = True) -> np.ndarray:
    """Positions [n, 2] after drifting for ``duration_s`` (scalar or [n], >= 0) in the
    steady cell-centred field (u, v) on ``grid`` (bilinear, clamped at the box edge).
    RK4 with equal steps of at most ``max_step_s``; with ``strand`` a drifter whose step
    ends on land stays where it was (stranded)."""
    xy = np.array(xy_m, float).reshape(-1, 2)
    dur = np.broadcast_to(np.asarray(duration_s, float), (len(xy),)).copy()
    if np.any(dur < 0):
        raise ValueError("duration must be >= 0")
    if len(xy) == 0:
        return xy
    n_steps = max(1, int(math.ceil(dur.max() / max_step_s))) if dur.max() > 0 else 0
    hh = (dur / max(n_steps, 1))[:, None]
    f = gridded_velocity(grid, u_mps, v_mps)
    for _ in range(n_steps):
        nxt = rk4_step(f, xy, hh)
        if strand:
            ok = (np.asarray(grid.is_sea(nxt[:, 0], nxt[:, 1]), bool)
                  | ~np.asarray(grid.inside(nxt[:, 0], nxt[:, 1]), bool))
            nxt = np.where(ok[:, None], nxt, xy)
        xy = nxt
    return xy


@dataclass
class DriftError:
    ids: np.ndarray
    roles: np.ndarray
    error_m: np.ndarray          # per drifter |z_measured(t) - z_simulated(t)|
    predicted_xy_m: np.ndarray   # [n, 2]

    def S(self, role: str | None = None) -> float:
        """Mean distance (m) over all drifters or those of ``role``; NaN if none."""
        sel = np.ones(len(self.ids), bool) if role is None else self.roles == role
        return float(self.error_m[sel].mean()) if sel.any() else math.nan


def drift_error(grid: SeaGrid, u_mps: np.ndarray, v_mps: np.ndarray, ids, roles, xy_start_m, xy_end_m,
                duration_s) -> DriftError:
    """Advect each drifter from xy_start through the field for duration_s (scalar or per
    drifter) and measure the distance to xy_end."""
    xy_start = np.asarray(xy_start_m, float).reshape(-1, 2)
    xy_end = np.asarray(xy_end_m, float).reshape(-1, 2)
    pred = advect_rk4(grid, u_mps, v_mps, xy_start, duration_s)
    err = np.hypot(*(pred - xy_end).T) if len(pred) else np.zeros(0)
    return DriftError(np.asarray(ids), np.asarray(roles), err, pred)


def diffusion_coefficient(S_m: float, T_u_s: float, estimator: str = "paper", D_min_m2s: float = 0.0,
                          D_max_m2s: float = math.inf) -> float:
    """D (m^2/s) from the mean drift error S over T_u (see module docstring); NaN S gives
    D_min (no evidence of error yet)."""
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown D estimator {estimator!r} (one of {sorted(ESTIMATORS)})")
    if not math.isfinite(S_m):
        return float(D_min_m2s)
    D = S_m * S_m / (ESTIMATORS[estimator] * T_u_s)
    return float(min(max(D, D_min_m2s), D_max_m2s))


def diffusion_from_scenario(scenario, S_m: float, T_u_s: float | None = None) -> float:
    fl = scenario.flow
    return diffusion_coefficient(S_m, float(fl.T_u_s if T_u_s is None else T_u_s),
                                 fl.D_estimator, fl.D_min_m2s, fl.D_max_m2s)


def endpoints(history: dict[int, list[tuple[float, float, float]]], t_s: float, T_u_s: float,
              tol_s: float = 60.0) -> tuple[list[int], np.ndarray, np.ndarray, np.ndarray]:
    """From per-drifter fix histories {id: [(t, x, y), ...]} (time-sorted), the drifters
    with a fix within ``tol_s`` of t - T_u and a fix at or before t (within tol_s):
    (ids, start xy [n,2], end xy [n,2], durations [n])."""
    ids, a, b, d = [], [], [], []
    for did, h in sorted(history.items()):
        if not h:
            continue
        arr = np.asarray(h, float)
        before = arr[arr[:, 0] <= t_s + 1e-9]
        if not len(before) or t_s - before[-1, 0] > tol_s:
            continue
        k = int(np.argmin(np.abs(arr[:, 0] - (t_s - T_u_s))))
        if abs(arr[k, 0] - (t_s - T_u_s)) > tol_s or arr[k, 0] >= before[-1, 0]:
            continue
        ids.append(did)
        a.append(arr[k, 1:3])
        b.append(before[-1, 1:3])
        d.append(before[-1, 0] - arr[k, 0])
    return ids, np.array(a).reshape(-1, 2), np.array(b).reshape(-1, 2), np.array(d)

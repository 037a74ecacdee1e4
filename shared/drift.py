"""The drift physics every part of Valun shares: point advection and the diffusion
coefficient D of the drifting probability field. Pure numerics, no I/O; ENU metres,
m/s, seconds (shared.geo). Course/speed <-> ENU velocity is shared.geo
(course_speed_to_enu, enu_to_course_speed); the leeway of search objects is
shared.leeway.

Sources (cited once here):
- [Ivic] Ivic, Lanca, Jakac, Sikirica, Dumencic, Malisa, Mrle, Crnkovic, "UAV-Supported
  Maritime Search System: Experience from Valun Bay Field Trials": section "Drifting
  error assessment" (each drifter is advected, dz/dtau = w_f(z, t - T_u), from its
  position measured at t - T_u through the fitted steady flow and compared with its
  position measured at t; S is the mean distance) and section "Brownian motion and
  adaptive diffusion" (S^2 = 4 D t for 2D Brownian motion, so D = S^2 / (4 T_u)).
- [Lanca] Lanca, Jakac, Calinon, Ivic, "Ergodic exploration of dynamic distribution",
  IEEE RA-L 10(12) 2025, arXiv 2503.11235: e^2 = 2 D t, i.e. D = S^2 / (2 T_u).
- For an isotropic 2D Gaussian of variance 2 D t per axis the mean distance is
  E|r| = sqrt(pi D t), i.e. D = S^2 / (pi T_u) (the Rayleigh mean; method notes).
- [Taylor] G. I. Taylor, "Diffusion by continuous movements", Proc. London Math. Soc.
  s2-20 (1921) 196-212: for times short against the Lagrangian correlation time of the
  velocity error the mean squared displacement grows ballistically, <r^2> = <dv^2> t^2
  (``diffusion_growth``).
- Advection: the classical fourth-order Runge-Kutta step (Kutta 1901), the one RK4 of
  every point advection here (sea truth, drift error, simulator presearch, report paths).

Estimators by name (``flow.D_estimator``): paper [Ivic], rao [Lanca], mean_distance.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from shared.domain import SeaGrid

# D = S^2 / (k T_u): k per estimator (see the module docstring)
D_ESTIMATORS: dict[str, float] = {"paper": 4.0, "rao": 2.0, "mean_distance": math.pi}

# points [n, 2] (ENU m), mission time t_s (s; ignored by a steady field) -> velocities [n, 2] (m/s)
VelocityFn = Callable[[np.ndarray, float], np.ndarray]


# --------------------------------------------------------------------------------------
# Diffusion from the drift error
# --------------------------------------------------------------------------------------

def diffusion_coefficient(S_m: float, T_u_s: float, estimator: str, D_min_m2s: float,
                          D_max_m2s: float) -> float:
    """D (m^2/s) from the mean drift error ``S_m`` (m) after ``T_u_s`` (s):
    S^2 / (k T_u) with k from ``D_ESTIMATORS``, clamped to [D_min, D_max] (the caller
    passes the scenario's bounds). A non-finite S (no drifter evidence yet) gives D_min."""
    if estimator not in D_ESTIMATORS:
        raise ValueError(f"unknown D estimator {estimator!r} (one of {sorted(D_ESTIMATORS)})")
    if not math.isfinite(S_m):
        return float(D_min_m2s)
    D = S_m * S_m / (D_ESTIMATORS[estimator] * T_u_s)
    return float(min(max(D, D_min_m2s), D_max_m2s))


# The growth exponent p of a steady estimate's squared position error, <r^2> ~ age^p past
# T_u: 2 is ballistic [Taylor] (a persisting velocity error); a flow that changes after
# the fit adds an error growing in time (p up to 4: a linearly growing velocity error);
# below 1 would shrink D. The default when no lagged drift error has been measured yet.
BALLISTIC_EXPONENT = 2.0
GROWTH_EXPONENT_RANGE = (1.0, 4.0)


def diffusion_growth(age_s: float, T_u_s: float, exponent: float = BALLISTIC_EXPONENT) -> float:
    """D(t) / D of a flow estimate of age t - t_valid (s), the one growth law of the m
    field's diffusion (GCS timeline, flow-fit calibration): 1 within the estimate's own
    update period (D is that period's diffusion, the paper's S^2 = 4 D T_u), then
    p ((t - t_valid) / T_u)^(p - 1), so that the cloud's spread is <r^2>(t) =
    4 D T_u ((t - t_valid) / T_u)^p (its rate d<r^2>/dt = 4 D(t) gives the factor). The
    default p = 2 is ballistic [Taylor]: a steady field's velocity error persists; the flow
    fit measures p per window from its drifters' lagged drift errors
    (``growth_exponent``). The GCS holds a field past its period only when no newer one
    arrives."""
    a = float(age_s) / float(T_u_s)
    p = float(exponent)
    return 1.0 if a <= 1.0 else p * a ** (p - 1.0)


DIFFUSIVE_EXPONENT = 1.0   # <r^2> ~ t: the errors of successive fields independent (D constant)


def diffusion_factor(age_s: float, since_release_s: float | None, T_u_s: float,
                     exponent: float = BALLISTIC_EXPONENT, sequence_exponent: float = DIFFUSIVE_EXPONENT) -> float:
    """D(t) / D of the flow estimate in force, for probability released ``since_release_s``
    ago (the m field's start, the last known position's time; None: not known): the larger
    of the field's own age law ``diffusion_growth(age, T_u, p)`` (a field held past its
    period) and the same law in the time since release with the sequence exponent p_seq
    (``diffusion_growth(since_release, T_u, p_seq)``). A new field every T_u does not make
    the position error restart: where the successive estimates share their error (the same
    drifters, the same model), a parcel carried through them drifts off faster than a
    random walk, <r^2>(tau) = 4 D T_u (tau / T_u)^p_seq over the time tau since its position
    was known; the flow fit measures p_seq from the leave-one-drifter-out errors of the fields
    it published over the growth lag, summed along the drifters' paths (``growth_exponent`` of
    each drifter's errors, averaged over the drifters as flow.sequence_pooling says,
    services.flow_fit.drift.held_out_sequence_exponent). p_seq = 1 (the
    default, independent errors) gives the field's own law alone."""
    f = diffusion_growth(age_s, T_u_s, exponent)
    if since_release_s is None or not math.isfinite(float(since_release_s)):
        return f
    return max(f, diffusion_growth(since_release_s, T_u_s, sequence_exponent))


def growth_exponent(S_short_m: float, S_long_m: float, lag_short_s: float, lag_long_s: float) -> float:
    """The exponent p of <r^2> ~ lag^p through two measured RMS drift errors: S_short of
    the field fitted lag_short before now (normally T_u), S_long of the one fitted
    lag_long before, each advected from its own time to now, p = 2 ln(S_long / S_short) /
    ln(lag_long / lag_short), clipped to GROWTH_EXPONENT_RANGE; BALLISTIC_EXPONENT when
    either is missing or not positive (the power law through both points: exact at both
    lags, interpolating between)."""
    vals = (S_short_m, S_long_m, lag_short_s, lag_long_s)
    if not all(math.isfinite(float(x)) and float(x) > 0 for x in vals) or lag_long_s <= lag_short_s:
        return BALLISTIC_EXPONENT
    p = 2.0 * math.log(float(S_long_m) / float(S_short_m)) / math.log(float(lag_long_s) / float(lag_short_s))
    lo, hi = GROWTH_EXPONENT_RANGE
    return float(min(max(p, lo), hi))


def diffusion_from_scenario(scenario, S_m: float, T_u_s: float | None = None) -> float:
    """``diffusion_coefficient`` with the scenario's ``[flow]`` estimator and bounds
    (D_min_m2s, D_max_m2s: required, the scenario is their one source); ``T_u_s``
    defaults to the scenario's window."""
    fl = scenario.flow
    T_u = float(fl.T_u_s if T_u_s is None else T_u_s)
    return diffusion_coefficient(S_m, T_u, fl.D_estimator, float(fl.D_min_m2s), float(fl.D_max_m2s))


# --------------------------------------------------------------------------------------
# Point advection
# --------------------------------------------------------------------------------------

def rk4_step(f: VelocityFn, xy_m: np.ndarray, h_s, t_s=0.0) -> np.ndarray:
    """One classical Runge-Kutta step of points [n, 2] (ENU m) from mission time ``t_s``
    through the velocity ``f(xy, t)``; ``h_s`` is a scalar or per point [n, 1] (s)."""
    k1 = f(xy_m, t_s)
    k2 = f(xy_m + 0.5 * h_s * k1, t_s + 0.5 * h_s)
    k3 = f(xy_m + 0.5 * h_s * k2, t_s + 0.5 * h_s)
    k4 = f(xy_m + h_s * k3, t_s + h_s)
    return xy_m + h_s / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def gridded_velocity(grid: SeaGrid, u_mps: np.ndarray, v_mps: np.ndarray,
                     trend_mps2: tuple[np.ndarray, np.ndarray] | None = None) -> VelocityFn:
    """The cell-centred field (u, v) [ny, nx] on ``grid`` as a VelocityFn: bilinear,
    clamped at the box edge. Steady (the time argument ignored) unless ``trend_mps2``
    (du/dt, dv/dt [ny, nx], m/s^2) is given: then (u, v) + t (du/dt, dv/dt), t the time
    argument in seconds from the field's validity."""
    def sample(a: np.ndarray, b: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        return lambda p: np.stack([grid.bilinear(a, p[:, 0], p[:, 1]), grid.bilinear(b, p[:, 0], p[:, 1])], axis=1)

    steady = sample(u_mps, v_mps)
    if trend_mps2 is None:
        return lambda p, _t_s=None: steady(p)
    slope = sample(*trend_mps2)
    # the time is a scalar or per point ([n, 1], as advect_rk4 passes it)
    return lambda p, t_s=0.0: steady(p) + (np.reshape(t_s, (-1, 1)) if np.ndim(t_s) else t_s) * slope(p)


def advect_rk4(grid: SeaGrid, u_mps: np.ndarray, v_mps: np.ndarray, xy_m: np.ndarray, duration_s,
               max_step_s: float = 30.0, strand: bool = True,
               trend_mps2: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Positions [n, 2] after drifting for ``duration_s`` (scalar or [n], >= 0) in the
    steady cell-centred field (u, v) on ``grid`` (bilinear, clamped at the box edge), or
    with ``trend_mps2`` in the field changing linearly from t = 0 (``gridded_velocity``).
    RK4 with equal steps of at most ``max_step_s``; with ``strand`` a point whose step
    ends on land stays where it was (stranded)."""
    xy = np.array(xy_m, float).reshape(-1, 2)
    dur = np.broadcast_to(np.asarray(duration_s, float), (len(xy),)).copy()
    if np.any(dur < 0):
        raise ValueError("duration must be >= 0")
    if len(xy) == 0:
        return xy
    n_steps = max(1, int(math.ceil(dur.max() / max_step_s))) if dur.max() > 0 else 0
    hh = (dur / max(n_steps, 1))[:, None]
    f = gridded_velocity(grid, u_mps, v_mps, trend_mps2)
    for k in range(n_steps):
        nxt = rk4_step(f, xy, hh, hh * k)
        if strand:
            ok = (np.asarray(grid.is_sea(nxt[:, 0], nxt[:, 1]), bool)
                  | ~np.asarray(grid.inside(nxt[:, 0], nxt[:, 1]), bool))
            nxt = np.where(ok[:, None], nxt, xy)
        xy = nxt
    return xy

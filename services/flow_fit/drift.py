"""The flow fit's drift error E_d measurement: each drifter is advected from its measured
position at t - T_u through the previous window's (steady) field and compared with its
measured position at t; S = mean distance. Pure numerics, ENU metres, seconds.

The advection (RK4) and the diffusion coefficient D(S) are the shared drift physics
(shared.drift, which cites their sources); this module only picks the drifters' end
points and measures the errors.
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.domain import SeaGrid
from shared.config import SEQUENCE_POOLINGS
from shared.drift import GROWTH_EXPONENT_RANGE, advect_rk4, growth_exponent


@dataclass
class DriftError:
    ids: np.ndarray
    roles: np.ndarray
    error_m: np.ndarray          # per drifter |z_measured(t) - z_simulated(t)|
    predicted_xy_m: np.ndarray   # [n, 2]
    start_xy_m: np.ndarray       # [n, 2] where each was advected from

    def _errors(self, role: str | None) -> np.ndarray:
        return self.error_m if role is None else self.error_m[self.roles == role]

    def S(self, role: str | None = None) -> float:
        """Mean distance (m) over all drifters or those of ``role``; NaN if none."""
        e = self._errors(role)
        return float(e.mean()) if e.size else math.nan

    def rms(self, role: str | None = None) -> float:
        """RMS distance (m) over all drifters or those of ``role``; NaN if none."""
        e = self._errors(role)
        return float(np.sqrt(np.mean(e ** 2))) if e.size else math.nan


def drift_error(grid: SeaGrid, u_mps: np.ndarray, v_mps: np.ndarray, ids, roles, xy_start_m, xy_end_m,
                duration_s) -> DriftError:
    """Advect each drifter from xy_start through the field for duration_s (scalar or per
    drifter) and measure the distance to xy_end."""
    xy_start = np.asarray(xy_start_m, float).reshape(-1, 2)
    xy_end = np.asarray(xy_end_m, float).reshape(-1, 2)
    pred = advect_rk4(grid, u_mps, v_mps, xy_start, duration_s)
    err = np.hypot(*(pred - xy_end).T) if len(pred) else np.zeros(0)
    return DriftError(np.asarray(ids), np.asarray(roles), err, pred, xy_start)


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


def lagged_drift_error(grid: SeaGrid, u_mps: np.ndarray, v_mps: np.ndarray,
                       history: dict[int, list[tuple[float, float, float]]], roles: dict[int, str], t_s: float,
                       lag_s: float, tol_s: float = 60.0) -> DriftError | None:
    """The drift error at t of a field valid from t - lag_s: every drifter with fixes at
    both ends (``endpoints``) advected from its position at t - lag through the steady
    field (``drift_error``); ``roles`` {id: fit | validation}. None when no drifter has
    both ends. With lag T_u and the previous window's field this is the paper's S; with a
    longer lag and an older field it measures how the error grows with a field's age
    (shared.drift.growth_exponent)."""
    ids, a, b, d = endpoints(history, t_s, lag_s, tol_s=tol_s)
    if not ids:
        return None
    return drift_error(grid, u_mps, v_mps, ids, np.array([roles.get(i, "fit") for i in ids]), a, b, d)



def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def _held_out_paths(windows: list[dict[int, np.ndarray]], T_u_s: float, durations_s: list[float] | None):
    """(one-window errors of every drifter in every window m, {drifter id in every window:
    (its one-window errors m, its K-window error m)}, durations s); ``held_out_sequence_error``."""
    d = [T_u_s] * len(windows) if durations_s is None else [float(x) for x in durations_s]
    if len(d) != len(windows):
        raise ValueError(f"{len(d)} durations for {len(windows)} windows")
    if not windows:
        return [], {}, d
    common = set(windows[0])
    for w in windows[1:]:
        common &= set(w)
    one = [np.hypot(*np.asarray(e, float)) * T_u_s for w in windows for e in w.values()]
    paths = {i: ([float(np.hypot(*np.asarray(w[i], float))) * T_u_s for w in windows],
                 float(np.hypot(*np.sum([dk * np.asarray(w[i], float) for dk, w in zip(d, windows)], axis=0))))
             for i in sorted(common)}
    return one, paths, d


def held_out_sequence_error(windows: list[dict[int, np.ndarray]], T_u_s: float,
                            durations_s: list[float] | None = None) -> tuple[float, float, int]:
    """How the error of a parcel carried through one field after another grows, measured
    out of sample: ``windows`` are the leave-one-drifter-out velocity errors {drifter id:
    (E, N) m/s} of K successive published fields (each in force for T_u unless
    ``durations_s`` says otherwise), at the drifters' own positions, so along their paths. To first order a parcel following drifter i
    through them is off by T_u |sum_k e_ik| after K T_u and by T_u |e_ik| after one T_u
    (``durations_s``: how long each field was in force, when not T_u each: a window a slow
    fit skipped leaves the one before in force longer; the sum is then sum_k d_k e_ik).
    Returns (S_1, S_K, n): the RMS over drifters and windows of the one-window error and the
    RMS over the drifters present in every window of the K-window error (m), and n, how
    many such drifters (0: NaNs). shared.drift.growth_exponent(S_1, S_K, T_u, sum of the
    durations) is then
    2 when the errors persist from field to field and 1 when they are independent. The fit's
    own drifters carried through the fields (in-sample: each field was fitted to them) would
    show errors that do not persist; the held-out ones are what a target between them sees."""
    one, paths, _ = _held_out_paths(windows, T_u_s, durations_s)
    if not paths or not one:
        return math.nan, math.nan, 0
    return _rms(one), _rms([k for _, k in paths.values()]), len(paths)


def held_out_sequence_exponent(windows: list[dict[int, np.ndarray]], T_u_s: float,
                               durations_s: list[float] | None = None,
                               pooling: str = "rms") -> tuple[float, float, int]:
    """(p_seq, S_K m, n): the sequence exponent from ``held_out_sequence_error``'s errors,
    pooled over the drifters present in every window as ``pooling`` says (flow.sequence_pooling):
    "rms": shared.drift.growth_exponent of the RMS one-window and K-window errors, which
    weights each drifter's persistence by its error squared (the edge drifters, whose
    held-out errors are extrapolations, decide it); "per_drifter": the mean of each drifter's
    own exponent (its one-window RMS and its K-window error), one vote each: the magnitude
    of the error is the per-cell D's, p_seq only how it persists. S_K is the RMS K-window
    error either way; (NaN, NaN, 0) without a drifter in every window."""
    if pooling not in SEQUENCE_POOLINGS:
        raise ValueError(f"pooling must be one of {SEQUENCE_POOLINGS}, got {pooling!r}")
    one, paths, d = _held_out_paths(windows, T_u_s, durations_s)
    if not paths or not one:
        return math.nan, math.nan, 0
    lag, S_K = float(sum(d)), _rms([k for _, k in paths.values()])
    if pooling == "rms":
        return growth_exponent(_rms(one), S_K, T_u_s, lag), S_K, len(paths)
    lo = GROWTH_EXPONENT_RANGE[0]       # a drifter whose errors cancelled along its path exactly
    p = float(np.mean([growth_exponent(_rms(o), k, T_u_s, lag) if k > 0 else lo for o, k in paths.values()]))
    return p, S_K, len(paths)

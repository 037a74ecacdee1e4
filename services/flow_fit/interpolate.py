"""Inverse-distance weighting of the drifters' velocities, and its blend with the fitted
surrogate. Pure numerics, ENU metres, m/s.

IDW (Shepard 1968): w(x) = sum_i k_i w_i / sum_i k_i, k_i = 1 / max(|x - x_i|, 1 m)^p,
with the power p chosen by leave-one-drifter-out cross-validation on the fitting
drifters (the RMS vector error of drifter i predicted from the others). On the grid its
component normal to the coast is removed near the coast (the same operator as the
``projected`` correction, services.flow_fit.residual.ProjectedGP.ops: no flow through
the coast, free along it) and it is 0 on land.

The blend (``flow.fit_idw_weight`` = w): estimate = (1 - w) x (surrogate + correction)
+ w x IDW, a forecast combination of two estimators whose errors are only partly
correlated (the surrogate's structure away from the drifters, IDW's nearest-drifter
locality); Bates & Granger 1969, and Clemen 1989 on why a fixed weight chosen once tends
to beat one estimated per case from few data. The weight was chosen on a tuning set of
truth flows disjoint from the ones the bench reports (docs/flowfit.md).
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from shared.domain import SeaGrid

IDW_POWERS = (1.0, 1.5, 2.0, 3.0, 4.0)   # candidate powers p
BLEND_WEIGHTS = (0.0, 0.25, 0.5, 0.75, 1.0)   # candidate IDW weights of ``blend_weight_cv``
COAST_NORMAL_M = 100.0                   # e-folding distance of the coast-normal removal (as ProjectedGP)


def idw_points(xs, ys, us, vs, power: float, X, Y) -> tuple[np.ndarray, np.ndarray]:
    """IDW of the velocities (us, vs) m/s at (xs, ys) m, evaluated at points (X, Y) m
    (any shape): (u, v) of X's shape."""
    xs, ys, us, vs = (np.asarray(a, float) for a in (xs, ys, us, vs))
    d2 = (np.asarray(X, float)[..., None] - xs) ** 2 + (np.asarray(Y, float)[..., None] - ys) ** 2
    w = 1.0 / np.maximum(d2, 1.0) ** (float(power) / 2)
    ws = w.sum(-1)
    return (w * us).sum(-1) / ws, (w * vs).sum(-1) / ws


def held_out_errors(xs, ys, us, vs, field_fn: Callable, option) -> np.ndarray:
    """[n, 2] measured - predicted velocity (E, N) m/s at each drifter i from ``field_fn``
    built without it: ``field_fn(xs, ys, us, vs, option, X, Y) -> (u, v)``."""
    xs, ys, us, vs = (np.asarray(a, float) for a in (xs, ys, us, vs))
    n = len(xs)
    out = np.zeros((n, 2))
    for i in range(n):
        k = np.arange(n) != i
        pu, pv = field_fn(xs[k], ys[k], us[k], vs[k], option, xs[i:i + 1], ys[i:i + 1])
        out[i] = (us[i] - pu[0], vs[i] - pv[0])
    return out


def loo_choice(xs, ys, us, vs, field_fn: Callable, options) -> tuple[object, float]:
    """The option whose field, built without drifter i, best predicts drifter i (RMS
    vector error over the drifters, m/s, ``held_out_errors``): (option, score)."""
    if len(xs) < 2:
        return (options[0], math.nan)
    best: tuple[object, float] = (None, math.inf)
    for opt in options:
        score = float(np.sqrt(np.mean(np.sum(held_out_errors(xs, ys, us, vs, field_fn, opt) ** 2, axis=1))))
        if score < best[1]:
            best = (opt, score)
    return best


def idw_power_cv(xs, ys, us, vs, powers=IDW_POWERS) -> tuple[float, float]:
    """(power, leave-one-drifter-out RMS error m/s) of the best power in ``powers``."""
    p, score = loo_choice(xs, ys, us, vs, idw_points, tuple(powers))
    return float(p), score


def coast_consistent(grid: SeaGrid, u: np.ndarray, v: np.ndarray, X=None, Y=None) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) [ny, nx] on ``grid`` (or at points X, Y) with the component normal to the
    coast removed near it and 0 on land."""
    from services.flow_fit.residual import ProjectedGP

    if X is None:
        X, Y = grid.meshgrid()
    shape = np.shape(X)
    M = ProjectedGP(grid, 1.0, 0.0, coast_length_m=COAST_NORMAL_M).ops(X, Y)
    w = np.stack([np.ravel(u), np.ravel(v)], -1)
    out = np.einsum("nij,nj->ni", M, w)
    return out[:, 0].reshape(shape), out[:, 1].reshape(shape)


def idw_field(grid: SeaGrid, xs, ys, us, vs, power: float, X=None, Y=None) -> tuple[np.ndarray, np.ndarray]:
    """IDW, coast-consistent (``coast_consistent``), 0 on land: on every cell of ``grid``
    [ny, nx], or at points (X, Y) m (the samples: the fitted values match the grid field)."""
    if X is None:
        X, Y = grid.meshgrid()
    X, Y = np.asarray(X, float), np.asarray(Y, float)
    u, v = idw_points(xs, ys, us, vs, power, X, Y)
    return coast_consistent(grid, u, v, X, Y)


def idw_held_out_errors(xs, ys, us, vs, power: float) -> np.ndarray:
    """[n, 2] measured - predicted velocity (E, N) m/s at each drifter from IDW of the others."""
    return held_out_errors(xs, ys, us, vs, idw_points, power)


def blend_weight_cv(model_err: np.ndarray, idw_err: np.ndarray, prior: float,
                    weights=BLEND_WEIGHTS) -> tuple[float, dict[float, float]]:
    """The IDW weight of the blend from leave-one-drifter-out errors [n, 2] of the model and
    of IDW at the same drifters: the blend's held-out error is (1 - w) e_model + w e_idw;
    among the weights whose mean squared error is within one standard error of the best
    (Hastie, Tibshirani & Friedman 2009, sec. 7.10) the one nearest ``prior``. Returns
    (w, {w: RMS held-out vector error m/s})."""
    em, ei = np.asarray(model_err, float), np.asarray(idw_err, float)
    n = len(em)
    sq = {float(w): np.sum(((1.0 - w) * em + w * ei) ** 2, axis=1) for w in weights}
    scores = {w: float(np.sqrt(e.mean())) for w, e in sq.items()}
    if n < 3:
        return float(prior), scores
    best = min(sq, key=lambda w: sq[w].mean())
    limit = float(sq[best].mean() + sq[best].std(ddof=1) / math.sqrt(n))
    ok = [w for w in sq if sq[w].mean() <= limit]
    return float(min(ok, key=lambda w: (abs(w - prior), w))), scores

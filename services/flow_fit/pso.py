"""A small bounded Particle Swarm Optimiser (numpy), the optimiser of ``--method paper``
(services.flow_fit.fit.fit_plain_pso; the default method is a trust-region least
squares and uses no PSO).

Why our own: the paper's optimiser is a plain global-best PSO; the well-kept Python PSO
packages (pyswarms) are not installed here and add nothing for a 32-dimensional box-
bounded problem, while the fit needs what they make awkward: a wall-clock deadline
checked between single evaluations (a full Navier-Stokes evaluation takes about a
second) and seeding particles with known-good points (the previous window's solution). Coefficients are Clerc & Kennedy's constriction values (inertia 0.7298,
cognitive = social = 1.49618), velocities clamped to 20 % of the box.
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np


@dataclass
class PsoResult:
    x: np.ndarray
    f: float
    evaluations: int
    iterations: int
    history: list[tuple[float, int, float]] = field(default_factory=list)   # (elapsed s, evals, best f)


def pso(f: Callable[[np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray, n_particles: int = 32,
        max_iter: int = 200, seeds: list[np.ndarray] | tuple = (), rng: np.random.Generator | None = None,
        deadline: float | None = None, inertia: float = 0.7298, cognitive: float = 1.49618,
        social: float = 1.49618, stall_iter: int = 30, ftol: float = 1e-9) -> PsoResult:
    """Minimise ``f`` over the box [lo, hi]. ``f`` takes [k, dim] positions and returns [k]
    values (np.inf for points it could not evaluate, e.g. past the deadline).
    ``deadline`` is a time.perf_counter() value; the search stops when it passes, when
    ``max_iter`` is reached, or when the best value improved by less than ``ftol`` for
    ``stall_iter`` iterations."""
    rng = rng or np.random.default_rng()
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    dim = lo.size
    span = hi - lo
    X = lo + rng.random((n_particles, dim)) * span
    for k, s in enumerate(list(seeds)[:n_particles]):
        X[k] = np.clip(s, lo, hi)
    vmax = 0.2 * span
    V = (rng.random((n_particles, dim)) - 0.5) * vmax
    t0 = time.perf_counter()
    fx = np.asarray(f(X), float)
    evals = n_particles
    P, fp = X.copy(), fx.copy()
    g = int(np.argmin(fp))
    history = [(time.perf_counter() - t0, evals, float(fp[g]))]
    best_prev, stall, it = fp[g], 0, 0
    for it in range(1, max_iter + 1):
        if deadline is not None and time.perf_counter() >= deadline:
            break
        r1, r2 = rng.random((2, n_particles, dim))
        V = inertia * V + cognitive * r1 * (P - X) + social * r2 * (P[g] - X)
        V = np.clip(V, -vmax, vmax)
        X = X + V
        out = (X < lo) | (X > hi)
        X = np.clip(X, lo, hi)
        V[out] = 0.0
        fx = np.asarray(f(X), float)
        evals += n_particles
        better = fx < fp
        P[better], fp[better] = X[better], fx[better]
        g = int(np.argmin(fp))
        history.append((time.perf_counter() - t0, evals, float(fp[g])))
        if best_prev - fp[g] < ftol:
            stall += 1
            if stall >= stall_iter:
                break
        else:
            stall = 0
        best_prev = fp[g]
    return PsoResult(P[g].copy(), float(fp[g]), evals, it, history)

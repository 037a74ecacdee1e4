"""Lid-driven cavity verification of the Navier-Stokes solver against Ghia, Ghia & Shin
(1982), "High-Re solutions for incompressible flow using the Navier-Stokes equations and
a multigrid method", J. Comput. Phys. 48, 387-411, Tables I and II (129 x 129 grid).

Unit square, lid velocity 1 to the east along y = 1, nu = 1/Re. Dimensionless.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from services.flow_fit.ns import LAND, SEA, MacDomain, NavierStokes, NotConverged, Solution

# Table I: u along the vertical line through the cavity centre (x = 0.5)
GHIA_Y = np.array([1.0000, 0.9766, 0.9688, 0.9609, 0.9531, 0.8516, 0.7344, 0.6172, 0.5000,
                   0.4531, 0.2813, 0.1719, 0.1016, 0.0703, 0.0625, 0.0547, 0.0000])
GHIA_U = {
    100: np.array([1.00000, 0.84123, 0.78871, 0.73722, 0.68717, 0.23151, 0.00332, -0.13641, -0.20581,
                   -0.21090, -0.15662, -0.10150, -0.06434, -0.04775, -0.04192, -0.03717, 0.00000]),
    1000: np.array([1.00000, 0.65928, 0.57492, 0.51117, 0.46604, 0.33304, 0.18719, 0.05702, -0.06080,
                    -0.10648, -0.27805, -0.38289, -0.29730, -0.22220, -0.20196, -0.18109, 0.00000]),
}
# Table II: v along the horizontal line through the cavity centre (y = 0.5)
GHIA_X = np.array([1.0000, 0.9688, 0.9609, 0.9531, 0.9453, 0.9063, 0.8594, 0.8047, 0.5000,
                   0.2344, 0.2266, 0.1563, 0.0938, 0.0781, 0.0703, 0.0625, 0.0000])
GHIA_V = {
    100: np.array([0.00000, -0.05906, -0.07391, -0.08864, -0.10313, -0.16914, -0.22445, -0.24533, 0.05454,
                   0.17527, 0.17507, 0.16077, 0.12317, 0.10890, 0.10091, 0.09233, 0.00000]),
    1000: np.array([0.00000, -0.21388, -0.27669, -0.33714, -0.39188, -0.51550, -0.42665, -0.31966, 0.02526,
                    0.32235, 0.33075, 0.37095, 0.32627, 0.30353, 0.29012, 0.27485, 0.00000]),
}


def cavity_domain(n: int) -> MacDomain:
    """n x n cells on the unit square, walls all round, the lid (top ring) moving east."""
    types = np.full((n + 2, n + 2), LAND, np.int8)
    types[1:-1, 1:-1] = SEA
    wall_u = np.zeros(types.shape)
    wall_u[-1, :] = 1.0
    h = 1.0 / n
    return MacDomain(types, h, -h, -h, wall_u=wall_u)


@dataclass
class CavityResult:
    n: int
    re: float
    max_dev_u: float       # max |u - u_Ghia| on Table I points
    max_dev_v: float       # max |v - v_Ghia| on Table II points
    solve_s: float
    newton_iterations: int

    @property
    def max_dev(self) -> float:
        return max(self.max_dev_u, self.max_dev_v)


def centreline_profiles(ns: NavierStokes, sol: Solution, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(u at x=0.5 on GHIA_Y, v at y=0.5 on GHIA_X), with wall values at the ends."""
    uf, vf = ns.face_fluxes(sol.x)
    h = 1.0 / n
    centres = (np.arange(n) + 0.5) * h
    if n % 2 == 0:
        ucol = uf[1:-1, n // 2]            # u faces on x = 0.5
        vrow = vf[n // 2, 1:-1]            # v faces on y = 0.5
    else:
        ucol = 0.5 * (uf[1:-1, n // 2] + uf[1:-1, n // 2 + 1])
        vrow = 0.5 * (vf[n // 2, 1:-1] + vf[n // 2 + 1, 1:-1])
    ys = np.concatenate([[0.0], centres, [1.0]])
    u = np.interp(GHIA_Y, ys, np.concatenate([[0.0], ucol, [1.0]]))
    v = np.interp(GHIA_X, ys, np.concatenate([[0.0], vrow, [0.0]]))
    return u, v


def run_cavity(n: int, re: float, continuation: tuple[float, ...] = ()) -> CavityResult:
    """Solve at Reynolds number ``re`` on n x n cells; ``continuation`` lists lower Re solved
    first as initial guesses (Newton from rest does not converge at Re 1000 on fine grids)."""
    dom = cavity_domain(n)
    t0 = time.perf_counter()
    x0 = None
    iters = 0
    for r in (*continuation, re):
        ns = NavierStokes(dom, 1.0 / r)
        try:   # plain Newton converges from the previous Re; else pseudo-transient steps
            sol = ns.solve(x0=x0, tol=1e-8, tau0_s=np.inf, max_iter=25)
        except NotConverged:
            sol = ns.solve(x0=x0, tol=1e-8, max_iter=200)
        x0, iters = sol.x, iters + sol.iterations
    solve_s = time.perf_counter() - t0
    u, v = centreline_profiles(ns, sol, n)
    ref = int(round(re))
    return CavityResult(n, re, float(np.abs(u - GHIA_U[ref]).max()), float(np.abs(v - GHIA_V[ref]).max()),
                        solve_s, iters)

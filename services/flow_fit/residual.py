"""Residual correction of the fitted surrogate: a divergence-free, coast-consistent
Gaussian process on the velocity the Navier-Stokes surrogate leaves unexplained at the
drifters. Pure numerics, ENU metres, m/s.

Model: the correction is the velocity of a stream function psi = c(d) g(x), u = dpsi/dy,
v = -dpsi/dx (the sign convention the sea simulator uses), with
- g a zero-mean Gaussian process with the squared-exponential kernel
  k(x, y) = s^2 exp(-|x - y|^2 / (2 L^2)), s = sigma_v L, so each velocity component of
  the uncorrected (c = 1) process has prior standard deviation sigma_v (m/s) and
  correlation length L (m) (Rasmussen & Williams 2006, sec. 9.4, derivatives of a GP);
- c(d) = 1 - exp(-d / L_c) a taper of the distance d to the coast (0 on the coast and
  on land), so psi = 0 on the coast: the correction is exactly divergence-free and has
  no flow through the coast (free slip along it), and it is 0 on land. L_c = L keeps the
  tangential speed at the coast (s |grad c| = sigma_v there) within the prior's scale.

With A(x) = [[c_y, 0, c], [-c_x, -c, 0]] acting on (g, g_x, g_y):
(u, v)(x) = A(x) (g, g_x, g_y)(x), so the covariance of the correction between two
points is A(x) C3(x, y) A(y)^T, C3 the covariance of (g, dg) between them (closed form
below). Conditioning on the residuals at the drifters (noise variance per drifter) gives
the posterior mean (added to the surrogate) and the posterior variance (part of the
flow's uncertainty, services.flow_fit.uncertainty); leave-one-drifter-out predictions
come from the same factorisation (``Posterior.loo``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from shared.domain import SeaGrid

CHUNK = 20000   # grid points per block when evaluating on a grid (memory ~ CHUNK x n x 9 floats)


@dataclass(frozen=True)
class CoastTaper:
    """c(d) = 1 - exp(-d / length_m) and its gradient on ``grid`` (cell-centred, 0 on land)."""

    grid: SeaGrid
    length_m: float
    c: np.ndarray
    cx: np.ndarray
    cy: np.ndarray

    def at(self, x_m, y_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(c, dc/dx, dc/dy) at points (bilinear; 0 on land cells)."""
        g = self.grid
        x, y = np.asarray(x_m, float), np.asarray(y_m, float)
        sea = np.asarray(g.is_sea(x, y), bool) | ~np.asarray(g.inside(x, y), bool)
        return tuple(np.where(sea, g.bilinear(f, x, y), 0.0) for f in (self.c, self.cx, self.cy))


_TAPERS: dict[tuple[int, float], CoastTaper] = {}


def coast_taper(grid: SeaGrid, length_m: float) -> CoastTaper:
    """The taper of ``grid`` for ``length_m`` (built once per grid and length)."""
    key = (id(grid), float(length_m))
    t = _TAPERS.get(key)
    if t is None:
        d = grid.distance_to_coast_m
        c = np.where(grid.sea, 1.0 - np.exp(-d / float(length_m)), 0.0)
        cy, cx = np.gradient(c, grid.cell_m)
        t = CoastTaper(grid, float(length_m), c, np.where(grid.sea, cx, 0.0), np.where(grid.sea, cy, 0.0))
        if len(_TAPERS) > 16:
            _TAPERS.pop(next(iter(_TAPERS)))
        _TAPERS[key] = t
    return t


def _A(taper: CoastTaper, x, y) -> np.ndarray:
    """[n, 2, 3] operator from (g, g_x, g_y) to (u, v) at points."""
    c, cx, cy = taper.at(x, y)
    A = np.zeros((len(c), 2, 3))
    A[:, 0, 0], A[:, 0, 2] = cy, c
    A[:, 1, 0], A[:, 1, 1] = -cx, -c
    return A


def _C3(xa, ya, xb, yb, L: float, s2: float) -> np.ndarray:
    """[na, nb, 3, 3] covariance of (g, g_x, g_y) at a with (g, g_x, g_y) at b for the
    squared-exponential kernel: with d = a - b, cov(g, g) = k, cov(g_a, dg_b/db_j) =
    d_j k / L^2, cov(dg_a/da_i, g_b) = -d_i k / L^2, cov(dg_a/da_i, dg_b/db_j) =
    (delta_ij / L^2 - d_i d_j / L^4) k."""
    dx = xa[:, None] - xb[None, :]
    dy = ya[:, None] - yb[None, :]
    L2 = L * L
    k = s2 * np.exp(-(dx * dx + dy * dy) / (2 * L2))
    C = np.empty(dx.shape + (3, 3))
    C[..., 0, 0] = k
    C[..., 0, 1], C[..., 0, 2] = dx / L2 * k, dy / L2 * k
    C[..., 1, 0], C[..., 2, 0] = -dx / L2 * k, -dy / L2 * k
    C[..., 1, 1] = (1.0 / L2 - dx * dx / (L2 * L2)) * k
    C[..., 2, 2] = (1.0 / L2 - dy * dy / (L2 * L2)) * k
    C[..., 1, 2] = C[..., 2, 1] = -dx * dy / (L2 * L2) * k
    return C


class StreamGP:
    """The prior of the correction (see module docstring)."""

    def __init__(self, grid: SeaGrid, length_m: float, sigma_mps: float, coast_length_m: float | None = None) -> None:
        self.grid, self.L, self.sigma = grid, float(length_m), float(sigma_mps)
        self.s2 = (self.sigma * self.L) ** 2
        self.taper = coast_taper(grid, self.L if coast_length_m is None else coast_length_m)

    kind = "stream"

    def ops(self, x, y) -> np.ndarray:
        return _A(self.taper, np.asarray(x, float).ravel(), np.asarray(y, float).ravel())

    def cov(self, xa, ya, xb, yb, Aa: np.ndarray | None = None, Ab: np.ndarray | None = None) -> np.ndarray:
        """[2 na, 2 nb] covariance of (u_a..., v_a...) with (u_b..., v_b...)."""
        xa, ya, xb, yb = (np.asarray(v, float).ravel() for v in (xa, ya, xb, yb))
        Aa = _A(self.taper, xa, ya) if Aa is None else Aa
        Ab = _A(self.taper, xb, yb) if Ab is None else Ab
        K = np.einsum("aip,abpq,bjq->iajb", Aa, _C3(xa, ya, xb, yb, self.L, self.s2), Ab, optimize=True)
        return K.reshape(2 * len(xa), 2 * len(xb))

    def prior_var(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Prior variance of (u, v) at points: c_y^2 s^2 + c^2 s^2/L^2, c_x^2 s^2 + c^2 s^2/L^2."""
        c, cx, cy = self.taper.at(x, y)
        g2 = self.s2 / (self.L * self.L)
        return cy * cy * self.s2 + c * c * g2, cx * cx * self.s2 + c * c * g2

    def condition(self, x, y, ru, rv, noise_var) -> "Posterior":
        """Posterior given residuals (ru, rv) at points (x, y), noise variance per point
        (scalar or [n], (m/s)^2, the same for both components)."""
        x, y = np.asarray(x, float).ravel(), np.asarray(y, float).ravel()
        n = len(x)
        nv = np.broadcast_to(np.asarray(noise_var, float), (n,))
        K = self.cov(x, y, x, y) + np.diag(np.concatenate([nv, nv]))
        K += 1e-12 * np.eye(2 * n)
        cho = sla.cho_factor(K, lower=True)
        r = np.concatenate([np.asarray(ru, float).ravel(), np.asarray(rv, float).ravel()])
        return Posterior(self, x, y, cho, sla.cho_solve(cho, r), r)


class ProjectedGP:
    """The alternative correction: u and v independent Gaussian processes with the
    squared-exponential kernel sigma^2 exp(-r^2 / (2 L^2)) plus a constant part sigma0^2
    (a regional mean current, estimated with the rest), whose component normal to the
    coast is removed near it: w -> M(x) w, M = I - (1 - c) n n^T, n the coast normal
    (grad of the distance to coast), c = 1 - exp(-d / coast_length_m); 0 on land. No flow
    through the coast and a free tangential flow along it; not exactly divergence-free
    (the Navier-Stokes surrogate carries mass conservation, the correction the measured
    detail)."""

    kind = "projected"

    def __init__(self, grid: SeaGrid, length_m: float, sigma_mps: float, sigma0_mps: float = 0.0,
                 coast_length_m: float = 100.0) -> None:
        self.grid, self.L, self.sigma, self.sigma0 = grid, float(length_m), float(sigma_mps), float(sigma0_mps)
        key = (id(grid), "normal", float(coast_length_m))
        if key not in _TAPERS:
            d = grid.distance_to_coast_m
            dy, dx = np.gradient(d, grid.cell_m)
            nrm = np.hypot(dx, dy)
            nrm = np.where(nrm > 0, nrm, 1.0)
            c = np.where(grid.sea, 1.0 - np.exp(-d / float(coast_length_m)), 0.0)
            _TAPERS[key] = CoastTaper(grid, float(coast_length_m), c, dx / nrm, dy / nrm)
        self.taper = _TAPERS[key]

    def ops(self, x, y) -> np.ndarray:
        """[n, 2, 2] M(x) (0 on land)."""
        x, y = np.asarray(x, float).ravel(), np.asarray(y, float).ravel()
        g = self.grid
        sea = (np.asarray(g.is_sea(x, y), bool) | ~np.asarray(g.inside(x, y), bool)).astype(float)
        c, nx, ny = (g.bilinear(f, x, y) for f in (self.taper.c, self.taper.cx, self.taper.cy))
        c = np.where(sea > 0, c, 0.0)
        nn = np.hypot(nx, ny)
        nn = np.where(nn > 0, nn, 1.0)
        nx, ny = nx / nn, ny / nn
        M = np.empty((len(x), 2, 2))
        M[:, 0, 0] = 1 - (1 - c) * nx * nx
        M[:, 1, 1] = 1 - (1 - c) * ny * ny
        M[:, 0, 1] = M[:, 1, 0] = -(1 - c) * nx * ny
        return M * sea[:, None, None]

    def cov(self, xa, ya, xb, yb, Aa: np.ndarray | None = None, Ab: np.ndarray | None = None) -> np.ndarray:
        xa, ya, xb, yb = (np.asarray(v, float).ravel() for v in (xa, ya, xb, yb))
        Aa = self.ops(xa, ya) if Aa is None else Aa
        Ab = self.ops(xb, yb) if Ab is None else Ab
        dx = xa[:, None] - xb[None, :]
        dy = ya[:, None] - yb[None, :]
        k = self.sigma ** 2 * np.exp(-(dx * dx + dy * dy) / (2 * self.L * self.L)) + self.sigma0 ** 2
        K = np.einsum("aip,ab,bjp->iajb", Aa, k, Ab, optimize=True)
        return K.reshape(2 * len(xa), 2 * len(xb))

    def prior_var(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        M = self.ops(x, y)
        s2 = self.sigma ** 2 + self.sigma0 ** 2
        return s2 * np.sum(M[:, 0, :] ** 2, axis=1), s2 * np.sum(M[:, 1, :] ** 2, axis=1)

    condition = StreamGP.condition


class SumGP:
    """The sum of independent correction priors (e.g. a long-scale StreamGP for the
    surrogate's structural error and a short-scale one for the sub-kilometre current): its
    covariance is the sum of theirs (Rasmussen & Williams 2006, sec. 4.2.4)."""

    def __init__(self, *parts) -> None:
        self.parts = tuple(parts)
        self.grid = parts[0].grid
        self.kind = "+".join(p.kind for p in parts)

    def ops(self, x, y) -> list:
        return [p.ops(x, y) for p in self.parts]

    def cov(self, xa, ya, xb, yb, Aa: list | None = None, Ab: list | None = None) -> np.ndarray:
        return sum(p.cov(xa, ya, xb, yb, None if Aa is None else Aa[k], None if Ab is None else Ab[k])
                   for k, p in enumerate(self.parts))

    def prior_var(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        vs = [p.prior_var(x, y) for p in self.parts]
        return sum(v[0] for v in vs), sum(v[1] for v in vs)

    condition = StreamGP.condition


@dataclass
class Posterior:
    gp: StreamGP
    x: np.ndarray
    y: np.ndarray
    cho: tuple
    alpha: np.ndarray
    r: np.ndarray

    @property
    def n(self) -> int:
        return len(self.x)

    def _blocks(self, x, y):
        x, y = np.asarray(x, float).ravel(), np.asarray(y, float).ravel()
        Ao = self.gp.ops(self.x, self.y)
        for k in range(0, len(x), CHUNK):
            xs, ys = x[k:k + CHUNK], y[k:k + CHUNK]
            yield k, xs, ys, self.gp.cov(xs, ys, self.x, self.y, Ab=Ao)

    def mean(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean correction (u, v) at points (shape of x)."""
        shape = np.shape(x)
        x = np.asarray(x, float).ravel()
        u, v = np.empty(len(x)), np.empty(len(x))
        for k, xs, _, Kxo in self._blocks(x, y):
            w = Kxo @ self.alpha
            m = len(xs)
            u[k:k + m], v[k:k + m] = w[:m], w[m:]
        return u.reshape(shape), v.reshape(shape)

    def var(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Posterior variance of (u, v) at points (shape of x), clipped at 0."""
        shape = np.shape(x)
        x, y = np.asarray(x, float).ravel(), np.asarray(y, float).ravel()
        pu, pv = self.gp.prior_var(x, y)
        u, v = np.empty(len(x)), np.empty(len(x))
        for k, xs, _, Kxo in self._blocks(x, y):
            m = len(xs)
            red = np.sum(Kxo * sla.cho_solve(self.cho, Kxo.T).T, axis=1)
            u[k:k + m], v[k:k + m] = pu[k:k + m] - red[:m], pv[k:k + m] - red[m:]
        return np.maximum(u, 0.0).reshape(shape), np.maximum(v, 0.0).reshape(shape)

    def grid_mean(self, grid: SeaGrid) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean on ``grid``'s cell centres [ny, nx], 0 on land."""
        X, Y = grid.meshgrid()
        u, v = self.mean(X, Y)
        return np.where(grid.sea, u, 0.0), np.where(grid.sea, v, 0.0)

    def loo(self) -> np.ndarray:
        """Leave-one-point-out predictive means of the residual at each conditioning
        point, [n, 2] (u, v): for a GP, r_i - [K^-1]_ii^-1 [K^-1 r]_i with the 2 x 2
        block of point i (Rasmussen & Williams 2006, eq. 5.12, blockwise)."""
        n = self.n
        Kinv = sla.cho_solve(self.cho, np.eye(2 * n))
        out = np.empty((n, 2))
        for i in range(n):
            idx = [i, n + i]
            B = Kinv[np.ix_(idx, idx)]
            out[i] = self.r[idx] - np.linalg.solve(B, self.alpha[idx])
        return out

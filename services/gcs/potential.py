"""The HEDAC potential: alpha lap(u) - beta u + rho = 0 on the sea cells (core, no I/O).

Equation and boundary condition: Ivic, Crnkovic, Mezic, "Ergodicity-based cooperative
multiagent area coverage via a potential field", IEEE T-Cybernetics 47(8) 2017 (HEDAC),
as used with alpha = 5000 m^2, beta = 0.1 by Ivic et al., "UAV-Supported Maritime Search
System: Experience from Valun Bay Field Trials". rho = m / cell area (1/m^2); zero normal
derivative on every boundary (coast and open box edges), discretised with the 5-point
finite-volume Laplacian whose coast/edge faces carry no flux. The matrix (beta I - alpha L)
is symmetric positive definite and fixed for a mission.

Three ways to solve it, chosen by ``solver`` (the scenario's ``hedac.potential_solver``):

- ``direct`` (the reference): the operator on the m grid factorised once
  (scipy.sparse.linalg.splu, minimum-degree ordering of A^T + A); each control step is
  one back-substitution. Exact, but the factor's fill grows faster than the cell count
  (n^1.5 for a 2-D lattice with nested dissection, worse with minimum degree), so the
  step is ~16 ms at Valun Bay (88 k sea cells, load ~1) and ~0.25 s at 600 k.
- ``coarse``: the same operator on a lattice ``coarsen`` times coarser than m (its length
  scale sqrt(alpha/beta) = 224 m is eleven 20 m cells: a 4x coarser lattice still
  resolves it with about three cells), factorised once; m's mass is summed into the
  coarse cells (mass of a coarse land cell goes to its nearest coarse sea cell, so no
  mass is lost), and u is interpolated bilinearly back to the m grid (separable sparse
  interpolation, a few ms at 1 M cells). A coarse cell is sea when at least half of its
  m cells are; islets narrower than half a coarse cell lose their Neumann wall (u then
  leaks across them, which steering by grad u hardly notices: `valun bench scale`
  reports the heading difference against ``direct``).
- ``amg``: conjugate gradients on the m grid preconditioned by smoothed-aggregation
  algebraic multigrid (pyamg), warm-started from the previous step's u (successive
  right-hand sides differ by one control step of drift and sensing); stops at a relative
  residual of ``rtol``.
- ``auto`` (the default): ``direct`` up to AUTO_DIRECT_MAX_CELLS sea cells; above,
  ``coarse`` on the lattice ``auto_coarsen`` picks: the coarsest whose cell is at most a
  fifth of sqrt(alpha/beta) (AUTO_CELLS_PER_LENGTH), made coarser still until it has at
  most AUTO_DIRECT_MAX_CELLS sea cells (a 1 M-cell 20 m box gets a 60 m lattice).
  Why not coarse everywhere: at Valun Bay (20 m, 88 k sea cells) a 40 m lattice solves in
  5.8 ms instead of 16 ms and its headings agree with ``direct`` to 0.02 deg median (p99
  1 deg) on the search-start m, but once images have cut footprint-wide swaths out of m
  the coarse potential smooths their edges, and HEDAC then left one of mission 1's four
  targets unfound in 4 of 4 seeds (found at ~710 s with ``direct``;
  reproduce: ``valun bench strategies --cases mission1`` with ``hedac.potential_solver =
  "coarse"``).

``coarsen`` (the scenario's ``hedac.potential_coarsen``) 0 means ``auto_coarsen``; a
positive value fixes the lattice for ``coarse`` (and for ``auto``).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse.linalg import splu

from shared.domain import SeaGrid

SOLVERS = ("auto", "direct", "coarse", "amg")
AUTO_DIRECT_MAX_CELLS = 150_000   # ``auto``: at most this many sea cells factorised (~10-15 ms a solve)
AUTO_CELLS_PER_LENGTH = 5.0       # ``auto``: lattice cells per sqrt(alpha/beta), at least


def auto_coarsen(n_sea_cells: int, cell_m: float, alpha: float, beta: float) -> int:
    """The lattice factor ``auto`` uses (1 = the m grid): the largest k whose cell k*cell_m
    is at most sqrt(alpha/beta) / AUTO_CELLS_PER_LENGTH, raised until the lattice has at most
    AUTO_DIRECT_MAX_CELLS sea cells (about n_sea_cells / k^2)."""
    length_m = (alpha / beta) ** 0.5
    k = max(1, int(length_m / (AUTO_CELLS_PER_LENGTH * cell_m)))
    while n_sea_cells / (k * k) > AUTO_DIRECT_MAX_CELLS:
        k += 1
    return k


def hedac_operator(sea: np.ndarray, cell_m: float, alpha: float, beta: float) -> tuple[sp.csc_matrix, np.ndarray]:
    """(beta I - alpha L) on the True cells of ``sea`` [ny, nx], and the flat indices of those cells.

    L is the 5-point finite-volume Laplacian with no flux through faces to land or off the box."""
    ny, nx = sea.shape
    n = int(sea.sum())
    idx = -np.ones(sea.shape, dtype=np.int64)
    idx[sea] = np.arange(n)
    w = alpha / cell_m ** 2
    diag = np.full(n, float(beta))
    rows, cols = [], []
    for dj, di in ((0, 1), (1, 0)):
        both = sea[:ny - dj, :nx - di] & sea[dj:, di:]
        a, b = idx[:ny - dj, :nx - di][both], idx[dj:, di:][both]
        rows += [a, b]
        cols += [b, a]
        np.add.at(diag, a, w)
        np.add.at(diag, b, w)
    r = np.concatenate(rows + [np.arange(n)])
    c = np.concatenate(cols + [np.arange(n)])
    vals = np.concatenate([np.full(sum(len(x) for x in rows), -w), diag])
    return sp.csc_matrix((vals, (r, c)), shape=(n, n)), np.flatnonzero(sea.ravel())


def _linear_weights(n_fine: int, n_coarse: int, k: int) -> sp.csr_matrix:
    """[n_fine, n_coarse] linear interpolation of cell-centred values, coarse cell = k fine cells (clamped)."""
    f = (np.arange(n_fine) + 0.5) / k - 0.5          # fine centres in coarse index space
    f = np.clip(f, 0.0, max(n_coarse - 1.0, 0.0))
    i0 = np.minimum(np.floor(f).astype(np.int64), max(n_coarse - 2, 0))
    t = f - i0
    if n_coarse == 1:
        return sp.csr_matrix((np.ones(n_fine), (np.arange(n_fine), np.zeros(n_fine, np.int64))), shape=(n_fine, 1))
    rows = np.concatenate([np.arange(n_fine), np.arange(n_fine)])
    cols = np.concatenate([i0, i0 + 1])
    return sp.csr_matrix((np.concatenate([1 - t, t]), (rows, cols)), shape=(n_fine, n_coarse))


class HedacPotential:
    """The HEDAC operator on a sea grid, ready to solve once per control step.

    ``solve(density)`` returns u [ny, nx] on ``grid`` (the m grid) whatever the solver;
    land cells carry the value of the nearest sea cell (direct, amg) or the interpolant of
    the coarse lattice extended the same way (coarse), so the gradient is defined wherever
    a UAV can fly and is ~0 across the coast (Neumann)."""

    def __init__(self, grid: SeaGrid, alpha: float = 5000.0, beta: float = 0.1, dtype=np.float32,
                 solver: str = "auto", coarsen: int = 0, rtol: float = 1e-4) -> None:
        if alpha <= 0 or beta <= 0:
            raise ValueError("alpha and beta must be positive")
        if solver not in SOLVERS:
            raise ValueError(f"unknown potential solver {solver!r}: one of {', '.join(SOLVERS)}")
        if int(coarsen) < 0:
            raise ValueError("coarsen must be >= 1 (or 0: auto)")
        self.grid, self.alpha, self.beta = grid, float(alpha), float(beta)
        if int(coarsen) == 0:
            coarsen = auto_coarsen(int(grid.sea.sum()), grid.cell_m, self.alpha, self.beta)
        if solver == "auto":
            solver = "direct" if int(grid.sea.sum()) <= AUTO_DIRECT_MAX_CELLS else "coarse"
        self.solver, self.coarsen, self.rtol = solver, int(coarsen), float(rtol)
        # Single precision (default) halves the back-substitution's memory traffic and
        # time; its ~1e-5 relative error is far below what steering by grad u notices.
        self.dtype = np.dtype(dtype)
        self.iterations: list[int] = []                # amg: CG iterations of each solve
        sea = grid.sea
        if solver == "coarse" and self.coarsen > 1:
            self._setup_coarse(sea)
        else:
            if solver == "coarse":
                self.solver = "direct"                     # coarsen 1 is the direct solve
            self.matrix, self._flat = hedac_operator(sea, grid.cell_m, self.alpha, self.beta)
            self.n = self.matrix.shape[0]
            # nearest sea cell of every cell, to extend u over land
            _, (jn, in_) = ndimage.distance_transform_edt(~sea, return_indices=True)
            self._nearest = (jn, in_)
            if self.solver == "direct":
                self._lu = splu(self.matrix.astype(self.dtype), permc_spec="MMD_AT_PLUS_A",
                                options={"SymmetricMode": True})
            else:
                import pyamg
                self._amg = pyamg.smoothed_aggregation_solver(self.matrix.tocsr(), symmetry="symmetric")
                self._x_prev: np.ndarray | None = None

    # -- coarse lattice ---------------------------------------------------------------
    def _setup_coarse(self, sea: np.ndarray) -> None:
        k, g = self.coarsen, self.grid
        ny, nx = sea.shape
        NY, NX = -(-ny // k), -(-nx // k)
        pad = np.zeros((NY * k, NX * k), bool)
        pad[:ny, :nx] = sea
        frac = pad.reshape(NY, k, NX, k).mean(axis=(1, 3))
        csea = frac >= 0.5
        if not csea.any():
            csea = frac > 0
        self.lattice = SeaGrid(g.x0_m, g.y0_m, g.cell_m * k, NX, NY, csea)
        self.matrix, cflat = hedac_operator(csea, g.cell_m * k, self.alpha, self.beta)
        self.n = self.matrix.shape[0]
        self._lu = splu(self.matrix.astype(self.dtype), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
        # every fine sea cell sends its mass to its coarse cell, or to the nearest coarse sea cell
        _, (jn, in_) = ndimage.distance_transform_edt(~csea, return_indices=True)
        cidx = -np.ones((NY, NX), np.int64)
        cidx[csea] = np.arange(self.n)
        jj, ii = np.nonzero(sea)
        self._fine_flat = np.flatnonzero(sea.ravel())
        self._fine_to_coarse = cidx[jn[jj // k, ii // k], in_[jj // k, ii // k]]
        self._coarse_nearest = (jn, in_)
        self._coarse_flat = cflat
        self._coarse_area_m2 = (g.cell_m * k) ** 2
        self._wy = _linear_weights(ny, NY, k)
        self._wx = _linear_weights(nx, NX, k)

    def _solve_coarse(self, density: np.ndarray) -> np.ndarray:
        mass = np.asarray(density, float).ravel()[self._fine_flat] * self.grid.cell_area_m2
        rhs = np.bincount(self._fine_to_coarse, weights=mass, minlength=self.n) / self._coarse_area_m2
        scale = float(np.abs(rhs).max()) or 1.0
        x = self._lu.solve((rhs / scale).astype(self.dtype)).astype(float) * scale
        uc = np.zeros(self.lattice.shape)
        uc.ravel()[self._coarse_flat] = x
        jn, in_ = self._coarse_nearest
        uc = uc[jn, in_]
        return np.asarray(self._wy @ (self._wx @ uc.T).T)   # Wy uc Wx^T

    # -- the step ---------------------------------------------------------------------
    def solve(self, density: np.ndarray) -> np.ndarray:
        """u [ny, nx] on ``grid`` for a source density [ny, nx] (1/m^2)."""
        if self.solver == "coarse":
            return self._solve_coarse(density)
        rhs = np.asarray(density, float).ravel()[self._flat]
        if self.solver == "direct":
            # scale to O(1) so single precision keeps its relative accuracy whatever m's units
            scale = float(np.abs(rhs).max()) or 1.0
            x = self._lu.solve((rhs / scale).astype(self.dtype)).astype(float) * scale
        else:
            iters = [0]

            def count(_xk) -> None:
                iters[0] += 1

            x0 = self._x_prev if self._x_prev is not None and self._x_prev.shape == rhs.shape else None
            x = self._amg.solve(rhs, x0=x0, tol=self.rtol, accel="cg", maxiter=200, callback=count)
            self._x_prev = x
            self.iterations.append(iters[0])
        u = np.zeros(self.grid.shape)
        u.ravel()[self._flat] = x
        jn, in_ = self._nearest
        return u[jn, in_]

    def gradient(self, u: np.ndarray, x_m, y_m) -> tuple[np.ndarray, np.ndarray]:
        """grad u at points (central differences of the bilinear interpolant, one cell)."""
        h = self.grid.cell_m
        x, y = np.asarray(x_m, float), np.asarray(y_m, float)
        gx = (self.grid.bilinear(u, x + h, y) - self.grid.bilinear(u, x - h, y)) / (2 * h)
        gy = (self.grid.bilinear(u, x, y + h) - self.grid.bilinear(u, x, y - h)) / (2 * h)
        return gx, gy

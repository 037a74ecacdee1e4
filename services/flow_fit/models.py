"""The two base models of the fused surrogate (paper, "Surface Flow Reconstruction").

- ``bounded``: the coastal domain on ``scenario.flow_grid`` (100 m); coast = sea/land
  faces (no slip), open along the bounding box's sea edges.
- ``open``: a circular, wall-less domain of radius ``flow.open_radius_m`` around the box
  centre, on a grid aligned with the flow grid's lattice (so both models' faces coincide
  and the fused face fluxes stay divergence-free where the circle covers the sea).

Each model's boundary values come from ``n_cp`` control points, each holding the
tangential velocity w_t (m/s, positive counter-clockwise around the domain) and the
total kinematic pressure p0 (m^2/s^2), interpolated by a cubic spline along the open
boundary: along the concatenated open parts of the box perimeter (natural spline,
constant beyond the end control points) for the bounded model, periodic in the polar
angle for the circle. ``b`` of a model is (w_t1, p1, ..., w_tn, pn) as in the paper.
All coordinates are the mission's ENU metres.
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.interpolate import CubicSpline

from shared.domain import SeaGrid
from services.flow_fit.ns import LAND, OPEN, SEA, MacDomain, NavierStokes, Solution


def spline_basis(knots: np.ndarray, at: np.ndarray, periodic: bool, period: float = 2 * np.pi) -> np.ndarray:
    """[len(at), len(knots)] matrix B with B @ values = cubic spline through (knots, values)
    evaluated at ``at`` (the spline is linear in its values). Non-periodic splines are
    natural and clamped to the end values beyond the end knots."""
    n = len(knots)
    eye = np.eye(n)
    if periodic:
        k = np.append(knots, knots[0] + period)
        cs = CubicSpline(k, np.vstack([eye, eye[:1]]), axis=0, bc_type="periodic")
        return cs(np.mod(at - knots[0], period) + knots[0])
    if n == 1:
        return np.ones((len(at), 1))
    if n == 2:
        return np.stack([np.interp(at, knots, eye[0]), np.interp(at, knots, eye[1])], axis=1)
    cs = CubicSpline(knots, eye, axis=0, bc_type="natural")
    return cs(np.clip(at, knots[0], knots[-1]))


@dataclass
class BaseModel:
    """A Navier-Stokes base model with its control-point parametrisation."""

    name: str
    dom: MacDomain
    ns: NavierStokes
    n_cp: int
    cp_positions: np.ndarray     # control point coordinate (open arc length m, or angle rad)
    basis: np.ndarray            # [n_open, n_cp] spline basis at the OPEN cells
    tangent: np.ndarray          # [n_open, 2] unit tangent (counter-clockwise) at the OPEN cells
    cp_xy_m: np.ndarray          # [n_cp, 2] where the control points sit (for plots)

    @property
    def n_b(self) -> int:
        return 2 * self.n_cp

    @cached_property
    def dq_db(self) -> np.ndarray:
        """[3 n_open, 2 n_cp] boundary data (p0, wx, wy per OPEN cell) per unit of b."""
        no = self.dom.n_open
        M = np.zeros((3 * no, self.n_b))
        M[:no, 1::2] = self.basis
        M[no:2 * no, 0::2] = self.basis * self.tangent[:, :1]
        M[2 * no:, 0::2] = self.basis * self.tangent[:, 1:]
        return M

    def q_of(self, b: np.ndarray) -> np.ndarray:
        return self.dq_db @ np.asarray(b, float)

    def boundary_profile(self, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(w_t, p0) at each OPEN cell."""
        b = np.asarray(b, float)
        return self.basis @ b[0::2], self.basis @ b[1::2]

    def solve(self, b: np.ndarray, x0: np.ndarray | None = None, tol: float = 1e-7) -> Solution:
        return self.ns.solve(self.q_of(b), x0=x0, tol=tol)

    def sensitivity(self, sol: Solution) -> np.ndarray:
        """dx/db [n, n_b] at ``sol``: -(dF/dx)^-1 (dF/dq) (dq/db), by back-substitution
        with the Newton LU factors (no new factorisation)."""
        if getattr(sol, "_dxdb", None) is None:
            self.ns.finalize(sol)
            rhs = -(sol.dFdq @ self.dq_db)
            sol._dxdb = sol.lu.solve(np.asarray(rhs))
        return sol._dxdb

    def tangent_response(self, sol: Solution, rows: sp.spmatrix | np.ndarray) -> np.ndarray:
        """d(rows @ x)/db at ``sol``."""
        return np.asarray(rows @ self.sensitivity(sol))

    # --- sampling ---------------------------------------------------------------------
    @cached_property
    def _cell_ops(self) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        return self.ns.cell_velocity_operator()

    def point_operator(self, x_m: np.ndarray, y_m: np.ndarray) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        """Sparse (Pu, Pv): Pu @ x = bilinear interpolation of the cell-centred u at points;
        0 for points outside this model's grid; non-SEA cells count as 0."""
        d = self.dom
        NY, NX = d.types.shape
        x_m, y_m = np.asarray(x_m, float), np.asarray(y_m, float)
        fx = (x_m - d.x0_m) / d.h_m - 0.5
        fy = (y_m - d.y0_m) / d.h_m - 0.5
        inside = (fx >= 0) & (fx <= NX - 1) & (fy >= 0) & (fy <= NY - 1)
        fx, fy = np.clip(fx, 0, NX - 1.000001), np.clip(fy, 0, NY - 1.000001)
        i0, j0 = np.floor(fx).astype(int), np.floor(fy).astype(int)
        tx, ty = fx - i0, fy - j0
        rows, cols, vals = [], [], []
        for dj, di, w in ((0, 0, (1 - tx) * (1 - ty)), (0, 1, tx * (1 - ty)), (1, 0, (1 - tx) * ty), (1, 1, tx * ty)):
            rows.append(np.arange(len(x_m)))
            cols.append((j0 + dj) * NX + i0 + di)
            vals.append(np.where(inside, w, 0.0))
        W = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(len(x_m), NY * NX))
        Cu, Cv = self._cell_ops
        return (W @ Cu).tocsr(), (W @ Cv).tocsr()

    def cell_field(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.ns.cell_velocity(x)

    @property
    def cell_centres_m(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.dom
        NY, NX = d.types.shape
        return d.x0_m + (np.arange(NX) + 0.5) * d.h_m, d.y0_m + (np.arange(NY) + 0.5) * d.h_m


def _connected_to_open(sea: np.ndarray) -> np.ndarray:
    """Sea cells whose 4-connected component touches the box edge (others become land:
    an enclosed pocket has no open boundary and no defined pressure)."""
    lab, n = ndimage.label(sea)
    edge = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    keep = np.isin(lab, edge[edge > 0])
    return sea & keep


def bounded_model(grid: SeaGrid, n_cp: int, nu_m2s: float) -> BaseModel:
    """The coastal model on ``grid``: open along the sea cells of the box edges."""
    ny, nx = grid.shape
    sea = _connected_to_open(grid.sea)
    types = np.full((ny + 2, nx + 2), OPEN, np.int8)
    types[1:-1, 1:-1] = np.where(sea, SEA, LAND)
    h = grid.cell_m
    dom = MacDomain(types, h, grid.x0_m - h, grid.y0_m - h)
    J, I = dom.open_cells
    W, H = nx * h, ny * h
    # perimeter coordinate (counter-clockwise from the SW corner) and tangent of each OPEN cell
    xc = np.clip((I - 0.5) * h, 0.0, W)   # relative to the box's SW corner
    yc = np.clip((J - 0.5) * h, 0.0, H)
    south, north = J == 0, J == ny + 1
    west, east = I == 0, I == nx + 1
    s = np.where(south, xc, np.where(east, W + yc, np.where(north, W + H + (W - xc), 2 * W + H + (H - yc))))
    tx = np.where(south, 1.0, 0.0) + np.where(north, -1.0, 0.0)
    ty = np.where(east, 1.0, 0.0) + np.where(west, -1.0, 0.0)
    norm = np.hypot(tx, ty)
    tangent = np.stack([tx / norm, ty / norm], axis=1)
    # open arc length: each edge (non-corner) OPEN cell next to sea contributes one cell
    corner = (south | north) & (west | east)
    order = np.argsort(s)
    edge_cells = order[~corner[order]]
    sig_at = (np.arange(len(edge_cells)) + 0.5) * h
    sigma = np.interp(s, s[edge_cells], sig_at)
    length = len(edge_cells) * h
    knots = (np.arange(n_cp) + 0.5) * length / n_cp
    basis = spline_basis(knots, sigma, periodic=False)
    # control point positions in metres (for plots): the OPEN cell nearest each knot
    cx, cy = dom.open_cell_centres_m()
    near = np.array([edge_cells[np.argmin(np.abs(sig_at - k))] for k in knots])
    cp_xy = np.stack([cx[near], cy[near]], axis=1)
    return BaseModel("bounded", dom, NavierStokes(dom, nu_m2s), n_cp, knots, basis, tangent, cp_xy)


def open_model(grid: SeaGrid, centre_m: tuple[float, float], radius_m: float, n_cp: int, nu_m2s: float) -> BaseModel:
    """The circular wall-less model, on the lattice of ``grid`` (same cell size and phase)."""
    h = grid.cell_m
    cx, cy = centre_m
    i_min = int(np.floor((cx - radius_m - grid.x0_m) / h)) - 1
    i_max = int(np.ceil((cx + radius_m - grid.x0_m) / h)) + 1
    j_min = int(np.floor((cy - radius_m - grid.y0_m) / h)) - 1
    j_max = int(np.ceil((cy + radius_m - grid.y0_m) / h)) + 1
    x0, y0 = grid.x0_m + i_min * h, grid.y0_m + j_min * h
    NX, NY = i_max - i_min, j_max - j_min
    X, Y = np.meshgrid(x0 + (np.arange(NX) + 0.5) * h, y0 + (np.arange(NY) + 0.5) * h)
    inside = np.hypot(X - cx, Y - cy) <= radius_m
    inside[0], inside[-1], inside[:, 0], inside[:, -1] = False, False, False, False
    types = np.where(inside, SEA, OPEN).astype(np.int8)
    dom = MacDomain(types, h, x0, y0)
    ox, oy = dom.open_cell_centres_m()
    phi = np.mod(np.arctan2(oy - cy, ox - cx), 2 * np.pi)
    tangent = np.stack([-np.sin(phi), np.cos(phi)], axis=1)
    knots = np.arange(n_cp) * 2 * np.pi / n_cp
    basis = spline_basis(knots, phi, periodic=True)
    cp_xy = np.stack([cx + radius_m * np.cos(knots), cy + radius_m * np.sin(knots)], axis=1)
    return BaseModel("open", dom, NavierStokes(dom, nu_m2s), n_cp, knots, basis, tangent, cp_xy)

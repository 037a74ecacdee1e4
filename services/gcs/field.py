"""The undetected-target probability field m (core, no I/O).

m is stored as probability *mass per cell* on a ``shared.domain.SeaGrid`` (indexed
``[j, i]``, j northward, i eastward, cells ``cell_m`` metres square, ENU metres), so
``m.sum()`` is the probability still undetected inside the box; the density is
``m / cell_area_m2`` (1/m^2). Land cells hold 0.

Evolution: dm/dt = D lap(m) - div(w m), a finite-volume scheme on cell faces:
- advection: flux-limited (van Leer) upwind fluxes, or plain donor-cell upwind, with the
  face velocity the mean of the two cell-centre velocities; faces between sea and land
  (the coast) carry no flux at all; faces on the open box edges let mass leave with the
  upwind (inside) value and let nothing in (outside the box is unsearched water of
  unknown m, taken as 0). What leaves is added to ``mass_out``.
- diffusion: central two-point flux D (m_L - m_R) / h^2 per face; none across the coast
  and none across the open edges (zero-gradient open boundary). D is one value, or one
  per cell (``set_diffusion`` with an [ny, nx] array, e.g. the flow fit's D field, which
  is larger where the flow is uncertain); a face then takes the mean of its two cells'
  D (the flux form div(D grad m)).
- explicit sub-steps, each limited so that no cell can lose more than ``cfl`` of its
  mass in a sub-step (which with the limiter's bound of 2 keeps m >= 0), so the scheme
  is conservative to round-off: sum(m) + mass_out + mass_sensed is constant.

Sensing (``services.gcs.sensing``) multiplies m by (1 - r * coverage) cell by cell; what
it removes is added to ``mass_sensed``. ``eta = 1 - sum(m) - mass_out`` (the paper's
survey accomplishment with the mass that drifted out of the box reported apart).
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import shapely

from shared.domain import SeaGrid


def cell_coverage(grid: SeaGrid, polygon: shapely.Geometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact fractional coverage of grid cells by a polygon (ENU metres).

    Returns ``(j, i, frac)``: the cells whose box intersects the polygon (land included)
    and the fraction 0..1 of each cell's area inside it (shapely's exact clipping,
    vectorised over the candidate cells of the polygon's bounding box)."""
    if polygon.is_empty:
        z = np.zeros(0, int)
        return z, z, np.zeros(0)
    x_min, y_min, x_max, y_max = polygon.bounds
    h = grid.cell_m
    i0 = max(int(math.floor((x_min - grid.x0_m) / h)), 0)
    i1 = min(int(math.floor((x_max - grid.x0_m) / h)), grid.nx - 1)
    j0 = max(int(math.floor((y_min - grid.y0_m) / h)), 0)
    j1 = min(int(math.floor((y_max - grid.y0_m) / h)), grid.ny - 1)
    if i1 < i0 or j1 < j0:
        z = np.zeros(0, int)
        return z, z, np.zeros(0)
    jj, ii = np.meshgrid(np.arange(j0, j1 + 1), np.arange(i0, i1 + 1), indexing="ij")
    jj, ii = jj.ravel(), ii.ravel()
    xs = grid.x0_m + ii * h
    ys = grid.y0_m + jj * h
    cells = shapely.box(xs, ys, xs + h, ys + h)
    frac = shapely.area(shapely.intersection(cells, polygon)) / (h * h)
    keep = frac > 1e-12
    return jj[keep], ii[keep], np.minimum(frac[keep], 1.0)


def initial_uniform_disc(grid: SeaGrid, cx_m: float, cy_m: float, radius_m: float,
                         quad_segs: int = 64) -> np.ndarray:
    """m0: uniform density inside the deployment circle (sea part only), sum 1.

    Cells cut by the circle get their exact covered area; land cells get nothing, and the
    whole is renormalised to 1 (the targets are known to be in the water)."""
    disc = shapely.Point(cx_m, cy_m).buffer(radius_m, quad_segs=quad_segs)
    j, i, frac = cell_coverage(grid, disc)
    m = np.zeros(grid.shape)
    sea = grid.sea[j, i]
    m[j[sea], i[sea]] = frac[sea]
    total = m.sum()
    if total <= 0:
        raise ValueError(f"deployment circle at ({cx_m:.0f}, {cy_m:.0f}) r={radius_m:.0f} m has no sea cell")
    return m / total


def face_velocities(grid: SeaGrid, u_mps: np.ndarray, v_mps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cell-centred (u east, v north) m/s [ny, nx] -> face normal velocities.

    Returns ``(uf [ny, nx+1], vf [ny+1, nx])``: ``uf[:, i]`` is the face west of cell i,
    ``vf[j, :]`` the face south of row j. Coast faces (sea|land) and land|land faces are 0;
    faces on the open box edges take the adjacent sea cell's velocity."""
    sea = grid.sea
    u = np.where(sea, np.nan_to_num(np.asarray(u_mps, float)), 0.0)
    v = np.where(sea, np.nan_to_num(np.asarray(v_mps, float)), 0.0)
    ny, nx = grid.shape
    uf = np.zeros((ny, nx + 1))
    both = sea[:, :-1] & sea[:, 1:]
    uf[:, 1:-1] = np.where(both, 0.5 * (u[:, :-1] + u[:, 1:]), 0.0)
    uf[:, 0] = u[:, 0]
    uf[:, -1] = u[:, -1]
    vf = np.zeros((ny + 1, nx))
    both = sea[:-1, :] & sea[1:, :]
    vf[1:-1, :] = np.where(both, 0.5 * (v[:-1, :] + v[1:, :]), 0.0)
    vf[0, :] = v[0, :]
    vf[-1, :] = v[-1, :]
    return uf, vf


def _van_leer(r: np.ndarray) -> np.ndarray:
    return (r + np.abs(r)) / (1.0 + np.abs(r))

def _advective_flux(m: np.ndarray, c: np.ndarray, scheme: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advective mass crossing each face along axis 1 in one sub-step.

    ``m`` [ny, nx] probability per cell, ``c`` [ny, nx+1] Courant numbers (u dt / h) on
    the faces, positive towards +axis. Returns (F [ny, nx+1], m_left, m_right): the flux
    and the cells either side of each face (zero outside). ``tvd`` is van Leer-limited
    second order, otherwise first-order upwind."""
    ny, nx = m.shape
    mp = np.zeros((ny, nx + 2))  # m padded with one zero column each side
    mp[:, 1:-1] = m
    m_left, m_right = mp[:, :-1], mp[:, 1:]
    if scheme != "tvd":
        return np.where(c > 0, c * m_left, c * m_right), m_left, m_right
    mp2 = np.zeros((ny, nx + 4))
    mp2[:, 2:-2] = m
    # upwind-side slope ratios for positive and negative face velocity
    d = np.diff(mp2, axis=1)  # [ny, nx+3]; d[:, k] = mp2[k+1] - mp2[k]
    dc = d[:, 1:-1]  # across the face
    with np.errstate(divide="ignore", invalid="ignore"):
        r_pos = np.where(dc != 0, d[:, :-2] / dc, 0.0)
        r_neg = np.where(dc != 0, d[:, 2:] / dc, 0.0)
    a = np.abs(c)
    face_pos = m_left + 0.5 * _van_leer(r_pos) * (1 - a) * dc
    face_neg = m_right - 0.5 * _van_leer(r_neg) * (1 - a) * dc
    return np.where(c > 0, c * face_pos, c * face_neg), m_left, m_right



@dataclass
class ProbabilityField:
    """m on a sea grid with its flow, diffusion and mass accounts (see module docstring).

    ``scheme`` is ``"tvd"`` (van Leer flux limiter, default: little numerical diffusion)
    or ``"upwind"`` (donor cell). ``cfl`` bounds the fraction of a cell's mass that may
    leave it in one sub-step."""

    grid: SeaGrid
    m: np.ndarray
    t_s: float = 0.0
    D_m2s: float = 0.0
    scheme: str = "tvd"
    cfl: float = 0.8
    window_tol: float = 1e-12
    mass_out: float = 0.0
    mass_sensed: float = 0.0
    m0_total: float = 1.0
    substeps_done: int = 0
    D_cells_m2s: np.ndarray | None = field(default=None, repr=False)   # per-cell D, or None (set_diffusion)
    _uf: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    _vf: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    _cs: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.scheme not in ("tvd", "upwind"):
            raise ValueError(f"unknown scheme {self.scheme!r}")
        self.m = np.where(self.grid.sea, np.asarray(self.m, dtype=float), 0.0)
        if self._uf is None:
            self.set_flow(np.zeros(self.grid.shape), np.zeros(self.grid.shape))
        self._coast_masks()

    # --- configuration ----------------------------------------------------------------
    def _coast_masks(self) -> None:
        sea = self.grid.sea
        ny, nx = self.grid.shape
        # diffusive conductance per face: 1 between two sea cells, 0 at coast and box edges
        self._cx = np.zeros((ny, nx + 1))
        self._cx[:, 1:-1] = sea[:, :-1] & sea[:, 1:]
        self._cy = np.zeros((ny + 1, nx))
        self._cy[1:-1, :] = sea[:-1, :] & sea[1:, :]

    def set_flow(self, u_mps: np.ndarray, v_mps: np.ndarray) -> None:
        """Swap the flow estimate: cell-centred ENU velocities [ny, nx] on this grid."""
        if np.shape(u_mps) != self.grid.shape or np.shape(v_mps) != self.grid.shape:
            raise ValueError(f"flow shape {np.shape(u_mps)} != grid {self.grid.shape}")
        self._uf, self._vf = face_velocities(self.grid, u_mps, v_mps)

    def set_face_velocities(self, uf_mps: np.ndarray, vf_mps: np.ndarray) -> None:
        """Swap the flow given on the faces (``face_velocities``' layout), e.g. a kept one."""
        ny, nx = self.grid.shape
        if np.shape(uf_mps) != (ny, nx + 1) or np.shape(vf_mps) != (ny + 1, nx):
            raise ValueError(f"face flow shapes {np.shape(uf_mps)}/{np.shape(vf_mps)} do not fit grid {self.grid.shape}")
        self._uf, self._vf = uf_mps, vf_mps

    def faces(self) -> tuple[np.ndarray, np.ndarray]:
        """The face velocities in use (uf [ny, nx+1], vf [ny+1, nx], m/s)."""
        return self._uf, self._vf

    def set_diffusion(self, D_m2s) -> None:
        """D (m^2/s): a scalar, or an [ny, nx] array on this grid (per cell). With an array
        ``D_m2s`` is its largest value (what bounds the sub-step) and ``D_cells_m2s`` the
        array; with a scalar ``D_cells_m2s`` is None."""
        D = np.asarray(D_m2s, float)
        if D.ndim == 0:
            if not (math.isfinite(float(D)) and D >= 0):
                raise ValueError(f"bad diffusion coefficient {D_m2s!r}")
            self.D_m2s, self.D_cells_m2s = float(D), None
            return
        if D.shape != self.grid.shape or not np.all(np.isfinite(D)) or np.any(D < 0):
            raise ValueError(f"bad diffusion field: shape {D.shape} (grid {self.grid.shape}), "
                             f"finite {bool(np.all(np.isfinite(D)))}, min {float(np.min(D)) if D.size else None}")
        self.D_m2s, self.D_cells_m2s = float(D.max()), D

    # --- accounts -----------------------------------------------------------------------
    @property
    def total(self) -> float:
        return float(self.m.sum())

    @property
    def eta(self) -> float:
        """Survey accomplishment 1 - integral(m) - mass_out (relative to integral(m0))."""
        return (self.m0_total - self.total - self.mass_out) / self.m0_total

    def density(self) -> np.ndarray:
        """m as a density (1/m^2)."""
        return self.m / self.grid.cell_area_m2

    # --- evolution ----------------------------------------------------------------------
    def max_substep_s(self) -> float:
        """The longest stable sub-step for the current flow and D."""
        h = self.grid.cell_m
        out_rate = (np.abs(self._uf[:, :-1]) + np.abs(self._uf[:, 1:]) + np.abs(self._vf[:-1, :])
                    + np.abs(self._vf[1:, :])).max() / h
        # the limited flux can reach twice the upwind one
        rate = 2.0 * out_rate + 4.0 * self.D_m2s / (h * h)
        return math.inf if rate <= 0 else self.cfl / rate

    def step(self, dt_s: float) -> int:
        """Advance m by dt_s seconds in CFL-limited sub-steps; returns how many.

        Only the *active window* is computed: the bounding box of the cells holding more
        than ``window_tol`` of the peak cell, grown by one cell per sub-step (no mass moves
        further than a cell per sub-step) plus a margin. The window's inner edges are
        treated as closed, so the books still balance exactly; what lies outside
        (below 1e-12 of the peak) simply waits until the window reaches it."""
        if dt_s <= 0:
            return 0
        n = max(1, math.ceil(dt_s / self.max_substep_s() - 1e-9))
        sub = dt_s / n
        # long steps re-fit the window every few sub-steps so it stays tight
        done = 0
        while done < n:
            chunk = min(8, n - done)
            j0, j1, i0, i1 = self._window(chunk)
            for _ in range(chunk):
                self._substep(sub, j0, j1, i0, i1)
            done += chunk
        self.t_s += dt_s
        self.substeps_done += n
        return n

    def _window(self, n_sub: int) -> tuple[int, int, int, int]:
        ny, nx = self.m.shape
        peak = float(self.m.max()) if self.m.size else 0.0
        if peak <= 0 or self.window_tol <= 0:
            return 0, ny, 0, nx
        live = self.m > self.window_tol * peak
        rows = np.flatnonzero(live.any(axis=1))
        cols = np.flatnonzero(live.any(axis=0))
        pad = n_sub + 3
        return (max(int(rows[0]) - pad, 0), min(int(rows[-1]) + 1 + pad, ny),
                max(int(cols[0]) - pad, 0), min(int(cols[-1]) + 1 + pad, nx))

    def _substep(self, dt: float, j0: int = 0, j1: int | None = None, i0: int = 0, i1: int | None = None) -> None:
        ny_all, nx_all = self.m.shape
        j1 = ny_all if j1 is None else j1
        i1 = nx_all if i1 is None else i1
        m = self.m[j0:j1, i0:i1]
        uf = self._uf[j0:j1, i0:i1 + 1]
        vf = self._vf[j0:j1 + 1, i0:i1]
        h = self.grid.cell_m
        # x faces: Fx[:, i] = mass crossing the face west of cell i eastward in dt
        cx = uf * (dt / h)
        Fx, m_left, m_right = _advective_flux(m, cx, self.scheme)
        # open box edges: upwind-only, nothing flows in; inner window edges: closed
        Fx[:, 0] = np.minimum(cx[:, 0], 0.0) * m[:, 0] if i0 == 0 else 0.0
        Fx[:, -1] = np.maximum(cx[:, -1], 0.0) * m[:, -1] if i1 == nx_all else 0.0

        cy = vf * (dt / h)
        # y faces: the same scheme along axis 0 (transposed views, no copies)
        Fy_t, m_below_t, m_above_t = _advective_flux(m.T, cy.T, self.scheme)
        Fy, m_below, m_above = Fy_t.T, m_below_t.T, m_above_t.T
        Fy[0, :] = np.minimum(cy[0, :], 0.0) * m[0, :] if j0 == 0 else 0.0
        Fy[-1, :] = np.maximum(cy[-1, :], 0.0) * m[-1, :] if j1 == ny_all else 0.0

        if self.D_m2s > 0:
            k = self.D_m2s * dt / (h * h)
            cxm = self._cx[j0:j1, i0:i1 + 1].copy()
            cym = self._cy[j0:j1 + 1, i0:i1].copy()
            if self.D_cells_m2s is not None:   # per face: the mean of its two cells' D, relative to D_m2s
                Dc = self.D_cells_m2s[j0:j1, i0:i1] / self.D_m2s
                cxm[:, 1:-1] *= 0.5 * (Dc[:, :-1] + Dc[:, 1:])
                cym[1:-1, :] *= 0.5 * (Dc[:-1, :] + Dc[1:, :])
            cxm[:, 0] = cxm[:, -1] = 0.0   # box edges have none anyway; window edges closed
            cym[0, :] = cym[-1, :] = 0.0
            Fx = Fx + k * cxm * (m_left - m_right)
            Fy = Fy + k * cym * (m_below - m_above)

        out = (-Fx[:, 0].sum() + Fx[:, -1].sum() - Fy[0, :].sum() + Fy[-1, :].sum())
        new = m + (Fx[:, :-1] - Fx[:, 1:]) + (Fy[:-1, :] - Fy[1:, :])
        # round-off can leave -1e-20 where a cell emptied; count it so the books balance
        neg = new < 0
        if neg.any():
            self.mass_out += float(new[neg].sum())
            new[neg] = 0.0
        self.mass_out += float(out)
        self.m[j0:j1, i0:i1] = new

    # --- sensing ----------------------------------------------------------------------
    def multiply_cells(self, j: np.ndarray, i: np.ndarray, factor: np.ndarray) -> float:
        """m[j, i] *= factor (0..1); returns the mass removed (added to mass_sensed).
        Cells must be unique within one call."""
        before = self.m[j, i]
        after = before * factor
        self.m[j, i] = after
        removed = float((before - after).sum())
        self.mass_sensed += removed
        return removed

    # --- persistence ------------------------------------------------------------------
    def state(self) -> dict[str, np.ndarray | float | str | int]:
        """Everything needed to restore this field (arrays and scalars, for np.savez)."""
        return {"m": self.m, "t_s": self.t_s, "D_m2s": self.D_m2s, "scheme": self.scheme, "cfl": self.cfl,
                "mass_out": self.mass_out, "mass_sensed": self.mass_sensed, "m0_total": self.m0_total,
                "substeps_done": self.substeps_done, "uf": self._uf, "vf": self._vf,
                "D_cells": np.zeros((0, 0)) if self.D_cells_m2s is None else self.D_cells_m2s}

    @classmethod
    def from_state(cls, grid: SeaGrid, st: dict) -> "ProbabilityField":
        m = np.asarray(st["m"], float)
        if m.shape != grid.shape:
            raise ValueError(f"checkpoint m shape {m.shape} != grid {grid.shape}")
        f = cls(grid, m, t_s=float(st["t_s"]), D_m2s=float(st["D_m2s"]), scheme=str(st["scheme"]),
                cfl=float(st["cfl"]), mass_out=float(st["mass_out"]), mass_sensed=float(st["mass_sensed"]),
                m0_total=float(st["m0_total"]), substeps_done=int(st["substeps_done"]))
        f._uf, f._vf = np.asarray(st["uf"], float), np.asarray(st["vf"], float)
        if "D_cells" in st and np.size(st["D_cells"]):
            f.set_diffusion(np.asarray(st["D_cells"], float))
        return f

    def copy(self) -> "ProbabilityField":
        f = ProbabilityField.from_state(self.grid, self.state())
        f.m = self.m.copy()
        return f


def resample_flow(grid: SeaGrid, src_x0_m: float, src_y0_m: float, src_cell_m: float,
                  u_mps: np.ndarray, v_mps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate a cell-centred flow given on another regular ENU grid onto ``grid``
    (bilinear, clamped at the source edges); 0 on this grid's land."""
    u_mps, v_mps = np.asarray(u_mps, float), np.asarray(v_mps, float)
    sny, snx = u_mps.shape
    src = SeaGrid(src_x0_m, src_y0_m, src_cell_m, snx, sny, np.ones((sny, snx), bool))
    X, Y = grid.meshgrid()
    u = src.bilinear(np.nan_to_num(u_mps), X, Y)
    v = src.bilinear(np.nan_to_num(v_mps), X, Y)
    return np.where(grid.sea, u, 0.0), np.where(grid.sea, v, 0.0)


def resample_cells(grid: SeaGrid, src_x0_m: float, src_y0_m: float, src_cell_m: float,
                   values: np.ndarray) -> np.ndarray:
    """A cell-centred scalar field (e.g. the flow fit's D field) given on another regular
    ENU grid, bilinearly interpolated onto ``grid`` (clamped at the source edges; NaN
    read as 0); 0 on this grid's land. The same grid is returned unchanged."""
    values = np.nan_to_num(np.asarray(values, float))
    sny, snx = values.shape
    if (src_x0_m, src_y0_m, src_cell_m, snx, sny) == (grid.x0_m, grid.y0_m, grid.cell_m, grid.nx, grid.ny):
        return np.where(grid.sea, values, 0.0)
    src = SeaGrid(src_x0_m, src_y0_m, src_cell_m, snx, sny, np.ones((sny, snx), bool))
    X, Y = grid.meshgrid()
    return np.where(grid.sea, src.bilinear(values, X, Y), 0.0)

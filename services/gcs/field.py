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

import numba
import numpy as np
import shapely

from shared.domain import SeaGrid


def cell_coverage(grid: SeaGrid, polygon: shapely.Geometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact fractional coverage of grid cells by a polygon (ENU metres).

    Returns ``(j, i, frac)``: the cells whose box intersects the polygon (land included)
    and the fraction 0..1 of each cell's area inside it, row-major over the candidate
    cells of the polygon's bounding box (clipped to the grid; j outer), fractions above
    1e-12 only. A single convex polygon without holes (an image footprint: a rotated
    rectangle or the 4 corners of a tilted camera's footprint) goes through the compiled
    clipping kernel (``convex_cell_coverage``); anything else (a MultiPolygon, holes, a
    non-convex ring, e.g. the per_pass model's differences) through shapely's exact
    clipping, vectorised over the candidate cells (``_cell_coverage_shapely``). Both are
    exact; they agree to round-off (1e-12 of a cell)."""
    if polygon.is_empty:
        return _no_cells()
    if shapely.get_type_id(polygon) == 3 and shapely.get_num_interior_rings(polygon) == 0:
        xy_m = shapely.get_coordinates(polygon)
        convex, j, i, frac = _convex_coverage_kernel(xy_m, float(grid.x0_m), float(grid.y0_m), float(grid.cell_m),
                                                     int(grid.nx), int(grid.ny))
        if convex:
            return j, i, frac
    return _cell_coverage_shapely(grid, polygon)


def convex_cell_coverage(grid: SeaGrid, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``cell_coverage`` of a convex polygon given by its vertices ``xy_m`` [n, 2] (ENU
    metres; clockwise or counter-clockwise, the closing repeated vertex optional), by
    the compiled clipping kernel. A polygon of zero area gives no cells; a ring that is
    not convex (or has non-finite vertices) raises ValueError (use ``cell_coverage``)."""
    xy_m = np.ascontiguousarray(np.asarray(xy_m, float).reshape(-1, 2))
    convex, j, i, frac = _convex_coverage_kernel(xy_m, float(grid.x0_m), float(grid.y0_m), float(grid.cell_m),
                                                 int(grid.nx), int(grid.ny))
    if not convex:
        raise ValueError("polygon is not convex (or has non-finite vertices)")
    return j, i, frac


def _no_cells() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    z = np.zeros(0, np.int64)
    return z, z, np.zeros(0)


def _cell_coverage_shapely(grid: SeaGrid, polygon: shapely.Geometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``cell_coverage`` by shapely: a box per candidate cell of the bounding box,
    intersected with the polygon (any geometry)."""
    if polygon.is_empty:
        return _no_cells()
    x_min, y_min, x_max, y_max = polygon.bounds
    h = grid.cell_m
    i0 = max(int(math.floor((x_min - grid.x0_m) / h)), 0)
    i1 = min(int(math.floor((x_max - grid.x0_m) / h)), grid.nx - 1)
    j0 = max(int(math.floor((y_min - grid.y0_m) / h)), 0)
    j1 = min(int(math.floor((y_max - grid.y0_m) / h)), grid.ny - 1)
    if i1 < i0 or j1 < j0:
        return _no_cells()
    jj, ii = np.meshgrid(np.arange(j0, j1 + 1), np.arange(i0, i1 + 1), indexing="ij")
    jj, ii = jj.ravel(), ii.ravel()
    xs = grid.x0_m + ii * h
    ys = grid.y0_m + jj * h
    cells = shapely.box(xs, ys, xs + h, ys + h)
    frac = shapely.area(shapely.intersection(cells, polygon)) / (h * h)
    keep = frac > 1e-12
    return jj[keep], ii[keep], np.minimum(frac[keep], 1.0)


# --- the convex coverage kernel (compiled) ----------------------------------------------
# Each candidate cell's box clips the polygon by Sutherland-Hodgman (I. E. Sutherland and
# G. W. Hodgman, "Reentrant polygon clipping", Commun. ACM 17(1) (1974) 32-42): the
# polygon against the cell's four half-planes in turn, then the shoelace area of what is
# left. The clip window (the cell) must be convex, the clipped polygon need not be: each
# half-plane pass replaces the polygon's excursions outside by segments on the clip line,
# which keeps its winding number inside, so the signed area is exact for any simple ring.
# That is why a vertex taken as convex within the tolerance below (nearly collinear,
# slightly reflex) does no harm. Work is in cell units relative to the bounding box's
# lower-left cell (u = (x - x0) / h - i0), so a cell is [a, a+1] x [b, b+1] with small
# integers a, b and the area is the covered fraction directly; each row's strip is
# clipped once and then cut into the row's cells.

_CONVEX_SIN_TOL = 1e-12      # |sin| of a vertex's turn below which the vertex is straight
_TURN_TOL_RAD = 1e-6         # a convex ring turns by 2 pi in all, to this


@numba.njit(inline="always", cache=True)
def _clip_axis(sx: np.ndarray, sy: np.ndarray, n: int, dx: np.ndarray, dy: np.ndarray,
               axis_y: bool, bound: float, keep_above: bool) -> int:
    """One Sutherland-Hodgman pass: the ring ``(sx, sy)[:n]`` clipped to the half-plane
    ``u >= bound`` / ``u <= bound`` (``v`` when ``axis_y``) into ``(dx, dy)``; returns the
    new vertex count. Crossing points get the bound exactly as their clipped coordinate."""
    m = 0
    if n == 0:
        return 0
    px, py = sx[n - 1], sy[n - 1]
    dp = (py if axis_y else px) - bound
    if not keep_above:
        dp = -dp
    for k in range(n):
        qx, qy = sx[k], sy[k]
        dq = (qy if axis_y else qx) - bound
        if not keep_above:
            dq = -dq
        if (dq >= 0) != (dp >= 0):
            t = dp / (dp - dq)
            if axis_y:
                dx[m] = px + t * (qx - px)
                dy[m] = bound
            else:
                dx[m] = bound
                dy[m] = py + t * (qy - py)
            m += 1
        if dq >= 0:
            dx[m] = qx
            dy[m] = qy
            m += 1
        px, py, dp = qx, qy, dq
    return m


@numba.njit(cache=True)
def _convex_coverage_kernel(xy_m: np.ndarray, x0_m: float, y0_m: float, h_m: float,
                            nx: int, ny: int) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray]:
    """Exact cell coverage of a convex ring ``xy_m`` [n, 2] (ENU metres, either
    orientation, closing vertex optional) on the grid with lower-left corner
    ``(x0_m, y0_m)``, ``h_m`` cells, ``nx`` x ``ny``. Returns ``(convex, j, i, frac)``:
    ``convex`` False (and no cells) when the ring is not convex or not finite, for the
    caller to take the general path; a convex ring of zero area gives no cells."""
    n_in = xy_m.shape[0]
    x_m = xy_m[:, 0]
    y_m = xy_m[:, 1]
    ej = np.zeros(0, np.int64)
    ef = np.zeros(0)
    # the ring in cell units (relative to its first vertex for now), repeated vertices dropped
    u = np.empty(n_in)
    v = np.empty(n_in)
    n = 0
    for k in range(n_in):
        if not (math.isfinite(x_m[k]) and math.isfinite(y_m[k])):
            return False, ej, ej, ef
        a = (x_m[k] - x_m[0]) / h_m
        b = (y_m[k] - y_m[0]) / h_m
        if n > 0 and a == u[n - 1] and b == v[n - 1]:
            continue
        u[n] = a
        v[n] = b
        n += 1
    while n > 1 and u[n - 1] == u[0] and v[n - 1] == v[0]:
        n -= 1
    if n < 3:
        return True, ej, ej, ef
    # convexity: every turn one way (straight ones aside, reversals not allowed), 2 pi in all
    pos = False
    neg = False
    back = False
    turn = 0.0
    area2 = 0.0
    for k in range(n):
        kp = k - 1 if k > 0 else n - 1
        kn = k + 1 if k < n - 1 else 0
        e1x, e1y = u[k] - u[kp], v[k] - v[kp]
        e2x, e2y = u[kn] - u[k], v[kn] - v[k]
        cr = e1x * e2y - e1y * e2x
        dt = e1x * e2x + e1y * e2y
        tol = _CONVEX_SIN_TOL * math.sqrt((e1x * e1x + e1y * e1y) * (e2x * e2x + e2y * e2y))
        if cr > tol:
            pos = True
        elif cr < -tol:
            neg = True
        elif dt < 0:
            back = True                     # the ring doubles back on itself here
        turn += math.atan2(cr, dt)
        area2 += u[k] * v[kn] - u[kn] * v[k]
    if not (pos or neg):
        return True, ej, ej, ef             # all vertices on one line: zero area
    if back or (pos and neg):
        return False, ej, ej, ef
    if abs(area2) <= 2e-12:                 # zero area: every cell's fraction is below 1e-12
        return True, ej, ej, ef
    if not abs(abs(turn) - 2 * math.pi) <= _TURN_TOL_RAD:
        return False, ej, ej, ef            # turns one way, but winds more than once
    orient = 1.0 if area2 > 0 else -1.0
    # the candidate cells: the bounding box (as shapely's bounds), clipped to the grid
    x_min, x_max, y_min, y_max = x_m[0], x_m[0], y_m[0], y_m[0]
    for k in range(n_in):
        x_min = min(x_min, x_m[k])
        x_max = max(x_max, x_m[k])
        y_min = min(y_min, y_m[k])
        y_max = max(y_max, y_m[k])
    i0 = max(int(math.floor((x_min - x0_m) / h_m)), 0)
    i1 = min(int(math.floor((x_max - x0_m) / h_m)), nx - 1)
    j0 = max(int(math.floor((y_min - y0_m) / h_m)), 0)
    j1 = min(int(math.floor((y_max - y0_m) / h_m)), ny - 1)
    if i1 < i0 or j1 < j0:
        return True, ej, ej, ef
    # the ring relative to cell (j0, i0)'s lower-left corner
    su = (x_m[0] - x0_m) / h_m - i0
    sv = (y_m[0] - y0_m) / h_m - j0
    for k in range(n):
        u[k] += su
        v[k] += sv
    # a convex ring gains at most one vertex per pass; any ring at most doubles, so 16 n
    # bounds even a ring taken as convex within the tolerance
    cap = 16 * n + 16
    ax = np.empty(cap)
    ay = np.empty(cap)
    rx = np.empty(cap)                      # the row's strip
    ry = np.empty(cap)
    cx = np.empty(cap)
    cy = np.empty(cap)
    n_cells = (j1 - j0 + 1) * (i1 - i0 + 1)
    out_j = np.empty(n_cells, np.int64)
    out_i = np.empty(n_cells, np.int64)
    out_f = np.empty(n_cells)
    m = 0
    for jr in range(j1 - j0 + 1):
        na = _clip_axis(u, v, n, ax, ay, True, float(jr), True)
        nr = _clip_axis(ax, ay, na, rx, ry, True, float(jr + 1), False)
        if nr < 3:
            continue
        for ic in range(i1 - i0 + 1):
            na = _clip_axis(rx, ry, nr, ax, ay, False, float(ic), True)
            nc = _clip_axis(ax, ay, na, cx, cy, False, float(ic + 1), False)
            if nc < 3:
                continue
            # shoelace in the cell's own frame (coordinates 0..1: no cancellation)
            a2 = 0.0
            qx, qy = cx[nc - 1] - ic, cy[nc - 1] - jr
            for k in range(nc):
                px, py = qx, qy
                qx, qy = cx[k] - ic, cy[k] - jr
                a2 += px * qy - qx * py
            f = 0.5 * orient * a2
            if f > 1e-12:
                out_j[m] = j0 + jr
                out_i[m] = i0 + ic
                out_f[m] = min(f, 1.0)
                m += 1
    return True, out_j[:m], out_i[:m], out_f[:m]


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


# --- the sub-step kernel (compiled; one pass over the window, no temporaries) -----------
# Van Leer's limiter: B. van Leer, "Towards the ultimate conservative difference scheme
# II. Monotonicity and conservation combined in a second-order scheme", J. Comput. Phys.
# 14 (1974) 361-370; the limited upwind face value as in R. J. LeVeque, "Finite Volume
# Methods for Hyperbolic Problems" (2002), ch. 6.


@numba.njit(inline="always", cache=True)
def _face_flux(m_ll: float, m_l: float, m_r: float, m_rr: float, c: float, tvd: bool) -> float:
    """Advective mass crossing one face in one sub-step: ``c`` the face's Courant number
    (u dt / h, positive towards the right cell), ``m_ll, m_l | m_r, m_rr`` the two cells
    either side (0 outside the window). ``tvd``: van Leer-limited second order, else
    first-order upwind."""
    if not tvd:
        return c * m_l if c > 0 else c * m_r
    # limited face value m_up + 0.5 phi(r) (1 - |c|) dc with phi(r) = (r + |r|) / (1 + |r|),
    # r = num / dc the upwind slope ratio: for r > 0, 0.5 phi dc = num dc / (num + dc)
    # (one division), for r <= 0 (or dc == 0) phi = 0
    dc = m_r - m_l
    if c > 0:
        num = m_l - m_ll
        if num * dc > 0:
            return c * (m_l + (1 - c) * (num * dc / (num + dc)))
        return c * m_l
    num = m_rr - m_r
    if num * dc > 0:
        return c * (m_r - (1 + c) * (num * dc / (num + dc)))
    return c * m_r


@numba.njit(inline="always", cache=True)
def _at(m: np.ndarray, j: int, i: int, j0: int, j1: int, i0: int, i1: int) -> float:
    """m[j, i] inside the window [j0, j1) x [i0, i1), 0 outside it."""
    if j < j0 or j >= j1 or i < i0 or i >= i1:
        return 0.0
    return m[j, i]


@numba.njit(cache=True)
def _substep_kernel(m: np.ndarray, uf: np.ndarray, vf: np.ndarray, cx: np.ndarray, cy: np.ndarray,
                    D_cells: np.ndarray, per_cell_D: bool, D_m2s: float, dt_s: float, h_m: float, tvd: bool,
                    j0: int, j1: int, i0: int, i1: int) -> tuple[float, float]:
    """One explicit sub-step of m on the window [j0, j1) x [i0, i1), in place.

    ``uf`` [ny, nx+1], ``vf`` [ny+1, nx] face velocities (m/s); ``cx``, ``cy`` the faces'
    diffusive conductances (1 between two sea cells, else 0); ``D_cells`` [ny, nx] the
    per-cell D (m^2/s) when ``per_cell_D`` (a face takes the mean of its two cells' D),
    else ``D_m2s`` everywhere. Returns ``(out, neg)``: the mass that left through the open
    box edges and the (round-off) negative mass clipped to 0."""
    ny, nx = m.shape
    W = i1 - i0
    k = D_m2s * dt_s / (h_m * h_m)      # D dt / h^2, the diffusive number of a face
    kc = dt_s / (h_m * h_m)             # per-cell D: a face's mean D times this
    q = dt_s / h_m
    diff = D_m2s > 0
    fx = np.empty(W + 1)       # x-face fluxes of the current row
    fy_lo = np.empty(W)        # y-face fluxes below the current row
    fy_hi = np.empty(W)        # y-face fluxes above it
    out = 0.0
    neg = 0.0
    # a row's new values go back two rows later, once no stencil reads its old ones
    ring = np.empty((3, W))
    for jj in range(j0, j1 + 1):
        # y faces on the south side of row jj (global face index jj), between jj-1 and jj
        for t in range(W):
            i = i0 + t
            c = vf[jj, i] * q
            if jj == j0:
                f = min(c, 0.0) * m[jj, i] if (j0 == 0 and jj < j1) else 0.0
            elif jj == j1:
                f = max(c, 0.0) * m[jj - 1, i] if j1 == ny else 0.0
            else:
                f = _face_flux(_at(m, jj - 2, i, j0, j1, i0, i1), m[jj - 1, i], m[jj, i],
                               _at(m, jj + 1, i, j0, j1, i0, i1), c, tvd)
                if diff:
                    if per_cell_D:
                        g = cy[jj, i] * (0.5 * (D_cells[jj - 1, i] + D_cells[jj, i])) * kc
                    else:
                        g = cy[jj, i] * k
                    f += g * (m[jj - 1, i] - m[jj, i])
            fy_hi[t] = f
        if jj == j0:
            for t in range(W):
                out -= fy_hi[t]
        elif jj == j1:
            for t in range(W):
                out += fy_hi[t]
        if jj > j0:
            # row jj-1 is complete: x faces of that row, then its new values
            r = jj - 1
            for t in range(W + 1):
                i = i0 + t
                c = uf[r, i] * q
                if t == 0:
                    f = min(c, 0.0) * m[r, i] if i0 == 0 else 0.0
                elif t == W:
                    f = max(c, 0.0) * m[r, i - 1] if i1 == nx else 0.0
                else:
                    f = _face_flux(_at(m, r, i - 2, j0, j1, i0, i1), m[r, i - 1], m[r, i],
                                   _at(m, r, i + 1, j0, j1, i0, i1), c, tvd)
                    if diff:
                        if per_cell_D:
                            g = cx[r, i] * (0.5 * (D_cells[r, i - 1] + D_cells[r, i])) * kc
                        else:
                            g = cx[r, i] * k
                        f += g * (m[r, i - 1] - m[r, i])
                fx[t] = f
            out += fx[W] - fx[0]
            slot = (r - j0) % 3
            for t in range(W):
                v = m[r, i0 + t] + (fx[t] - fx[t + 1]) + (fy_lo[t] - fy_hi[t])
                if v < 0:
                    neg += v
                    v = 0.0
                ring[slot, t] = v
            # row r-2 is no longer read (the stencil reaches 2 rows): write it back
            if r - 2 >= j0:
                s2 = (r - 2 - j0) % 3
                for t in range(W):
                    m[r - 2, i0 + t] = ring[s2, t]
        fy_lo, fy_hi = fy_hi, fy_lo
    for r in range(max(j1 - 2, j0), j1):
        s2 = (r - j0) % 3
        for t in range(W):
            m[r, i0 + t] = ring[s2, t]
    return out, neg


@numba.njit(cache=True)
def _live_box(m: np.ndarray, rel_tol: float) -> tuple[int, int, int, int]:
    """The bounding box [j0, j1) x [i0, i1) of the cells above ``rel_tol`` of the peak
    cell; (0, 0, 0, 0) when m has no positive cell."""
    ny, nx = m.shape
    peak = 0.0
    for j in range(ny):
        for i in range(nx):
            if m[j, i] > peak:
                peak = m[j, i]
    if peak <= 0:
        return 0, 0, 0, 0
    thr = rel_tol * peak
    j0, j1, i0, i1 = ny, -1, nx, -1
    for j in range(ny):
        for i in range(nx):
            if m[j, i] > thr:
                if j < j0:
                    j0 = j
                j1 = j
                if i < i0:
                    i0 = i
                if i > i1:
                    i1 = i
    return j0, j1 + 1, i0, i1 + 1


_NO_D_CELLS = np.zeros((1, 1))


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
    _out_rate: float = field(default=0.0, repr=False)
    _out_rate_key: tuple | None = field(default=None, repr=False)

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
        key = self._out_rate_key   # the arrays it was computed for (held, so never a reused id)
        if key is None or key[0] is not self._uf or key[1] is not self._vf:   # once per flow
            self._out_rate = float((np.abs(self._uf[:, :-1]) + np.abs(self._uf[:, 1:]) + np.abs(self._vf[:-1, :])
                                    + np.abs(self._vf[1:, :])).max()) / h
            self._out_rate_key = (self._uf, self._vf)
        out_rate = self._out_rate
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
        if self.window_tol <= 0:
            return 0, ny, 0, nx
        j0, j1, i0, i1 = _live_box(self.m, self.window_tol)
        if j1 <= j0:
            return 0, ny, 0, nx
        pad = n_sub + 3
        return max(j0 - pad, 0), min(j1 + pad, ny), max(i0 - pad, 0), min(i1 + pad, nx)

    def _substep(self, dt: float, j0: int = 0, j1: int | None = None, i0: int = 0, i1: int | None = None) -> None:
        ny_all, nx_all = self.m.shape
        j1 = ny_all if j1 is None else j1
        i1 = nx_all if i1 is None else i1
        per_cell = self.D_cells_m2s is not None and self.D_m2s > 0
        out, neg = _substep_kernel(self.m, self._uf, self._vf, self._cx, self._cy,
                                   self.D_cells_m2s if per_cell else _NO_D_CELLS, per_cell, float(self.D_m2s),
                                   float(dt), float(self.grid.cell_m), self.scheme == "tvd", j0, j1, i0, i1)
        # round-off can leave -1e-20 where a cell emptied: it is clipped to 0 and counted
        # so the books balance
        self.mass_out += neg
        self.mass_out += out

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

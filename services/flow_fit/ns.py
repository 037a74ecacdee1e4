"""Steady 2D incompressible Navier-Stokes on a masked staggered (MAC) grid. Pure numerics.

Equations (kinematic pressure p = p/rho in m^2/s^2, velocity in m/s, eddy viscosity
nu in m^2/s, lengths in metres; any consistent units work, the cavity test is
dimensionless):  div(w w) + grad p - nu lap w = 0,  div w = 0.

Grid: a padded cell array ``types[NY, NX]`` (row 0 south, column 0 west; the outermost
ring is always non-fluid) of SEA (fluid), LAND (solid wall, no slip, optional wall
velocity for the lid-driven cavity) and OPEN (water continues outside the domain).
``u`` lives on faces between horizontally adjacent cells, ``v`` on faces between
vertically adjacent cells, ``p`` at SEA cell centres.

Open boundaries follow the pressure-driven inlet/outlet conditions of the paper
(OpenFOAM's totalPressure + pressureInletOutletVelocity): a SEA-OPEN face carries an
unknown normal velocity driven by the pressure of the OPEN ghost cell,
``p = p0`` where the face is an outlet and ``p = p0 - 0.5 |w|^2`` (normal + prescribed
tangential velocity) where it is an inlet; velocity is zero-gradient through an outlet,
and takes the prescribed tangential velocity at an inlet. Which faces are inlets is not
known in advance: the inlet weight ``theta`` of each open face is a smooth step of its
outward normal velocity (width ``eps_mps``, default 1 cm/s: sharper switches made
Newton cycle between inlet/outlet patterns in experiments with 0.3 m/s tangential
speeds), differentiated exactly in the Newton Jacobian, so the split is found as part
of the solution.

Solver: Newton's method on the coupled (u, v, p) system with a sparse direct solve
(SuperLU) of the exact Jacobian of the discrete equations, globalised by
pseudo-transient continuation (see ``NavierStokes.solve``). Convection is second-order central (conservative MAC form). The boundary
data (p0, tangential velocity vector at each OPEN cell) enter as extra variables ``q``,
so the Jacobian dF/dq is assembled for free; with the LU factors of dF/dx that gives
the tangent response dx/dq = -(dF/dx)^-1 dF/dq used by the fit's surrogate.
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

SEA, LAND, OPEN = 0, 1, 2

# face status codes in the face index maps (>= 0: index of the unknown)
WALL_NORMAL = -1     # SEA-LAND face: normal velocity 0
INACTIVE_WALL = -2   # no fluid on either side, a solid among them
INACTIVE_OPEN = -3   # no fluid on either side, both outside the domain


class NotConverged(RuntimeError):
    """Newton did not reach the tolerance within the iteration limit."""


class Lin:
    """A batch of K affine expressions of the variable vector z (x then q):
    value_k = sum_m coefs[k, m] * z[cols[k, m]] + const[k]; column -1 is the zero slot."""

    __slots__ = ("cols", "coefs", "const")
    __array_ufunc__ = None  # make ``ndarray * Lin`` defer to Lin.__rmul__

    def __init__(self, cols: np.ndarray, coefs: np.ndarray, const: np.ndarray) -> None:
        self.cols, self.coefs, self.const = cols, coefs, const

    @staticmethod
    def var(idx: np.ndarray) -> "Lin":
        idx = np.asarray(idx, dtype=np.int64)
        cols = np.where(idx >= 0, idx, -1)[:, None]
        return Lin(cols, (idx >= 0).astype(float)[:, None], np.zeros(len(idx)))

    @staticmethod
    def const_(vals: np.ndarray) -> "Lin":
        vals = np.asarray(vals, dtype=float)
        return Lin(np.full((len(vals), 1), -1, np.int64), np.zeros((len(vals), 1)), vals.copy())

    def __add__(self, o) -> "Lin":
        if isinstance(o, Lin):
            return Lin(np.hstack([self.cols, o.cols]), np.hstack([self.coefs, o.coefs]), self.const + o.const)
        return Lin(self.cols, self.coefs, self.const + o)

    __radd__ = __add__

    def __mul__(self, s) -> "Lin":
        s = np.asarray(s, dtype=float)
        return Lin(self.cols, self.coefs * (s[:, None] if s.ndim else s), self.const * s)

    __rmul__ = __mul__

    def __neg__(self) -> "Lin":
        return self * -1.0

    def __sub__(self, o) -> "Lin":
        return self + (-o if isinstance(o, Lin) else -np.asarray(o))

    def __rsub__(self, o) -> "Lin":
        return (-self) + o

    def take(self, rows: np.ndarray) -> "Lin":
        return Lin(self.cols[rows], self.coefs[rows], self.const[rows])

    def eval(self, zpad: np.ndarray) -> np.ndarray:
        return (self.coefs * zpad[self.cols]).sum(axis=1) + self.const

    @staticmethod
    def where(mask: np.ndarray, a: "Lin", b: "Lin") -> "Lin":
        m = max(a.cols.shape[1], b.cols.shape[1])
        a, b = a._pad(m), b._pad(m)
        mk = mask[:, None]
        return Lin(np.where(mk, a.cols, b.cols), np.where(mk, a.coefs, b.coefs), np.where(mask, a.const, b.const))

    def _pad(self, m: int) -> "Lin":
        k = self.cols.shape[1]
        if k == m:
            return self
        n = len(self.const)
        return Lin(np.hstack([self.cols, np.full((n, m - k), -1, np.int64)]),
                   np.hstack([self.coefs, np.zeros((n, m - k))]), self.const)


class _Assembler:
    """Accumulates residual = sum of linear terms + sum of products, and its Jacobian."""

    def __init__(self, n_eq: int, n_var: int, zpad: np.ndarray, with_jacobian: bool = True) -> None:
        self.n_eq, self.n_var, self.zpad = n_eq, n_var, zpad
        self.with_jacobian = with_jacobian
        self.F = np.zeros(n_eq)
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []

    def _jac(self, eq: np.ndarray, e: Lin, scale: np.ndarray) -> None:
        if not self.with_jacobian:
            return
        r = np.broadcast_to(eq[:, None], e.cols.shape)
        c = e.cols
        v = e.coefs * scale[:, None]
        keep = c >= 0
        self.rows.append(r[keep])
        self.cols.append(c[keep])
        self.vals.append(v[keep])

    def add(self, eq: np.ndarray, e: Lin, w: float | np.ndarray = 1.0) -> None:
        w = np.broadcast_to(np.asarray(w, float), eq.shape)
        self.F += np.bincount(eq, w * e.eval(self.zpad), self.n_eq)
        self._jac(eq, e, w)

    def add_product(self, eq: np.ndarray, *factors: Lin, w: float | np.ndarray = 1.0) -> None:
        """Add w * prod(factors) (any number of affine factors) and its exact derivative."""
        w = np.broadcast_to(np.asarray(w, float), eq.shape)
        vals = [f.eval(self.zpad) for f in factors]
        self.F += np.bincount(eq, w * np.prod(vals, axis=0), self.n_eq)
        for k, f in enumerate(factors):
            others = np.prod([v for i, v in enumerate(vals) if i != k], axis=0) if len(vals) > 1 else 1.0
            self._jac(eq, f, w * others)

    def jacobian(self) -> sp.csc_matrix:
        r = np.concatenate(self.rows) if self.rows else np.zeros(0, int)
        c = np.concatenate(self.cols) if self.cols else np.zeros(0, int)
        v = np.concatenate(self.vals) if self.vals else np.zeros(0)
        return sp.csc_matrix((v, (r, c)), shape=(self.n_eq, self.n_var))


def _inlet_weight(u_out: Lin, zpad: np.ndarray, eps: float) -> Lin:
    """theta = 0.5 (1 - tanh(u_out / eps)): ~1 where the outward normal velocity u_out is
    inflow (< -eps), ~0 for outflow; returned as its linearisation at the current iterate
    (exact value and derivative there), so Newton sees the switch's true Jacobian."""
    a0 = u_out.eval(zpad)
    t = np.tanh(np.clip(a0 / eps, -50, 50))
    th0 = 0.5 * (1.0 - t)
    dth = -0.5 * (1.0 - t * t) / eps
    return Lin(u_out.cols, u_out.coefs * dth[:, None], th0 - dth * (a0 - u_out.const))


@dataclass
class MacDomain:
    """The discrete domain and its unknown numbering (see module docstring).

    ``x0_m, y0_m`` is the south-west corner of padded cell (0, 0); ``h_m`` the cell size.
    ``wall_u, wall_v`` [NY, NX]: tangential velocity of solid cells (the cavity lid).
    """

    types: np.ndarray
    h_m: float
    x0_m: float = 0.0
    y0_m: float = 0.0
    wall_u: np.ndarray | None = None
    wall_v: np.ndarray | None = None
    # derived
    uidx: np.ndarray = field(init=False)   # [NY, NX-1] face between (J,k) and (J,k+1)
    vidx: np.ndarray = field(init=False)   # [NY-1, NX] face between (k,I) and (k+1,I)
    pidx: np.ndarray = field(init=False)   # [NY, NX]
    qidx: np.ndarray = field(init=False)   # [NY, NX] index of an OPEN cell's boundary data
    n_u: int = field(init=False)
    n_v: int = field(init=False)
    n_p: int = field(init=False)
    n_open: int = field(init=False)

    def __post_init__(self) -> None:
        T = np.asarray(self.types, dtype=np.int8)
        if (T[0] == SEA).any() or (T[-1] == SEA).any() or (T[:, 0] == SEA).any() or (T[:, -1] == SEA).any():
            raise ValueError("the outer ring of the padded cell array must not be SEA")
        self.types = T
        NY, NX = T.shape
        if self.wall_u is None:
            self.wall_u = np.zeros((NY, NX))
        if self.wall_v is None:
            self.wall_v = np.zeros((NY, NX))
        self.uidx, nu_ = _face_map(T[:, :-1], T[:, 1:], 0)
        self.vidx, nv_ = _face_map(T[:-1, :], T[1:, :], nu_)
        self.n_u, self.n_v = nu_, nv_ - nu_
        sea = T == SEA
        self.n_p = int(sea.sum())
        self.pidx = np.full(T.shape, -1, np.int64)
        self.pidx[sea] = nv_ + np.arange(self.n_p)
        # OPEN cells next to SEA carry boundary data
        nb = np.zeros_like(sea)
        nb[:, 1:] |= sea[:, :-1]
        nb[:, :-1] |= sea[:, 1:]
        nb[1:, :] |= sea[:-1, :]
        nb[:-1, :] |= sea[1:, :]
        nb[1:, 1:] |= sea[:-1, :-1]
        nb[1:, :-1] |= sea[:-1, 1:]
        nb[:-1, 1:] |= sea[1:, :-1]
        nb[:-1, :-1] |= sea[1:, 1:]
        bnd = (T == OPEN) & nb
        self.n_open = int(bnd.sum())
        self.qidx = np.full(T.shape, -1, np.int64)
        self.qidx[bnd] = np.arange(self.n_open)

    @property
    def n(self) -> int:
        return self.n_u + self.n_v + self.n_p

    @property
    def open_cells(self) -> tuple[np.ndarray, np.ndarray]:
        """(J, I) of the OPEN cells carrying boundary data, in q order."""
        J, I = np.nonzero(self.qidx >= 0)
        order = np.argsort(self.qidx[J, I])
        return J[order], I[order]

    def open_cell_centres_m(self) -> tuple[np.ndarray, np.ndarray]:
        J, I = self.open_cells
        return self.x0_m + (I + 0.5) * self.h_m, self.y0_m + (J + 0.5) * self.h_m

    def transposed(self) -> "MacDomain":
        t = MacDomain(self.types.T.copy(), self.h_m, self.y0_m, self.x0_m, self.wall_v.T.copy(), self.wall_u.T.copy())
        t.qidx = self.qidx.T.copy()  # boundary data keep our numbering
        return t


def _face_map(a: np.ndarray, b: np.ndarray, start: int) -> tuple[np.ndarray, int]:
    sa, sb = a == SEA, b == SEA
    unknown = (sa & (b != LAND)) | (sb & (a != LAND))
    wall = (sa & (b == LAND)) | (sb & (a == LAND))
    none = ~(sa | sb)
    idx = np.full(a.shape, INACTIVE_OPEN, np.int64)
    idx[none & ((a == LAND) | (b == LAND))] = INACTIVE_WALL
    idx[wall] = WALL_NORMAL
    n = int(unknown.sum())
    idx[unknown] = start + np.arange(n)
    return idx, start + n


@dataclass
class Solution:
    x: np.ndarray            # [u unknowns, v unknowns, p]
    q: np.ndarray            # boundary data used: [p0 (n_open), wx (n_open), wy (n_open)]
    iterations: int
    residual: float
    lu: object | None = None        # SuperLU of dF/dx near the solution
    dFdq: sp.csc_matrix | None = None
    _dxdb: np.ndarray | None = None         # cached sensitivity (models.BaseModel.sensitivity)


class NavierStokes:
    """Newton solver for one MacDomain with eddy viscosity ``nu_m2s``."""

    def __init__(self, dom: MacDomain, nu_m2s: float, eps_mps: float = 0.01) -> None:
        self.dom, self.nu, self.eps = dom, float(nu_m2s), float(eps_mps)
        self._domT = dom.transposed()
        # the v-momentum is the u-momentum of the transposed problem; the transposed
        # domain numbers unknowns differently, so map its (u, v, p) back to ours.
        self._mapT = self._transposed_map()
        NY, NX = dom.types.shape
        self._closed = dom.n_open == 0
        nq = 3 * dom.n_open
        self.n_var = dom.n + nq

    def _transposed_map(self) -> np.ndarray:
        d, t = self.dom, self._domT
        m = np.full(t.n, -1, np.int64)
        # transposed u faces = our v faces
        sel = t.uidx >= 0
        m[t.uidx[sel]] = d.vidx.T[sel]
        sel = t.vidx >= 0
        m[t.vidx[sel]] = d.uidx.T[sel]
        sel = t.pidx >= 0
        m[t.pidx[sel]] = d.pidx.T[sel]
        return m

    # ---------------------------------------------------------------------------------
    def _momentum_x(self, dom: MacDomain, zpad: np.ndarray, varmap: np.ndarray | None, qoff: tuple[int, int, int],
                    asm: _Assembler) -> None:
        """Assemble the x-momentum of every unknown u face of ``dom`` (ours or transposed).
        ``varmap`` maps dom's unknown numbering to ours; ``qoff`` = offsets of (p0, wx, wy)
        in z, where wx is the boundary velocity component along dom's x axis."""
        h, nu = dom.h_m, self.nu
        T, U, V, P, Q = dom.types, dom.uidx, dom.vidx, dom.pidx, dom.qidx
        NY, NX = T.shape

        def mp(idx: np.ndarray) -> np.ndarray:
            idx = np.asarray(idx)
            if varmap is None:
                return np.where(idx >= 0, idx, -1)
            return np.where(idx >= 0, varmap[np.maximum(idx, 0)], -1)

        J, K = np.nonzero(U >= 0)
        eq = mp(U[J, K])
        f = Lin.var(eq)
        zero = Lin.const_(np.zeros(len(J)))
        L, R = T[J, K], T[J, K + 1]

        def qvar(JJ, II, which: int) -> Lin:
            qi = Q[JJ, II]
            return Lin.var(np.where(qi >= 0, qoff[which] + qi, -1))

        # --- x fluxes at the cell centres east (R) and west (L) ------------------------
        Kp = np.minimum(K + 1, NX - 2)
        Km = np.maximum(K - 1, 0)
        fe = Lin.var(mp(U[J, Kp]))
        fw = Lin.var(mp(U[J, Km]))
        sR, sL = R == SEA, L == SEA
        ucE = Lin.where(sR, 0.5 * (f + fe), f)
        grE = Lin.where(sR, (fe - f) * (1.0 / h), zero)
        ucW = Lin.where(sL, 0.5 * (fw + f), f)
        grW = Lin.where(sL, (f - fw) * (1.0 / h), zero)
        asm.add_product(eq, ucE, ucE, w=1.0 / h)
        asm.add(eq, grE, -nu / h)
        asm.add_product(eq, ucW, ucW, w=-1.0 / h)
        asm.add(eq, grW, nu / h)

        # --- y fluxes at the vertices north and south ---------------------------------
        for side in (+1, -1):
            Jn = J + side                      # row of the cells across the CV's y face
            fa_idx = U[Jn, K]
            Jv = J if side > 0 else J - 1      # row of the v faces on that line
            va_idx, vb_idx = V[Jv, K], V[Jv, K + 1]
            va, vb = Lin.var(mp(va_idx)), Lin.var(mp(vb_idx))
            miss_a, miss_b = va_idx == INACTIVE_OPEN, vb_idx == INACTIVE_OPEN
            v_vtx = Lin.where(miss_a, vb, Lin.where(miss_b, va, 0.5 * (va + vb)))
            fa = Lin.var(mp(fa_idx))
            active = fa_idx >= WALL_NORMAL
            wall = fa_idx == INACTIVE_WALL
            openb = (fa_idx == INACTIVE_OPEN).astype(float)
            uw = 0.5 * (dom.wall_u[Jn, K] + dom.wall_u[Jn, K + 1])
            # closed cases: u at the vertex is affine
            u_vtx = Lin.where(active, 0.5 * (f + fa), Lin.where(wall, Lin.const_(uw), f))
            g_vtx = Lin.where(active, (fa - f) * (side / h),
                              Lin.where(wall, (Lin.const_(uw) - f) * (side * 2.0 / h), zero))
            asm.add_product(eq, u_vtx, v_vtx, w=side / h)
            asm.add(eq, g_vtx, -nu * side / h)
            # open edge: u_vtx = f + theta (wx - f), du/dy = theta (wx - f) / (h/2), with
            # theta the inlet weight from the outward normal velocity through this edge
            if openb.any():
                th = _inlet_weight(v_vtx * float(side), zpad, self.eps)
                dwx = 0.5 * (qvar(Jn, K, 1) + qvar(Jn, K + 1, 1)) - f
                asm.add_product(eq, th, dwx, v_vtx, w=openb * side / h)
                asm.add_product(eq, th, dwx, w=openb * (-nu * 2.0 / (h * h)))

        # --- pressure -----------------------------------------------------------------
        for cell_k, sign in ((K + 1, 1.0), (K, -1.0)):
            tc = T[J, cell_k]
            p_sea = Lin.var(mp(P[J, cell_k]))
            p0, wxq, wyq = qvar(J, cell_k, 0), qvar(J, cell_k, 1), qvar(J, cell_k, 2)
            is_open = tc == OPEN
            asm.add(eq, Lin.where(is_open, p0, p_sea), sign / h)
            if is_open.any():
                # inlet: p = p0 - theta 0.5 (f^2 + wx^2 + wy^2); outward velocity sign * f
                th = _inlet_weight(f * sign, zpad, self.eps)
                w = np.where(is_open, -0.5 * sign / h, 0.0)
                asm.add_product(eq, th, f, f, w=w)
                asm.add_product(eq, th, wxq, wxq, w=w)
                asm.add_product(eq, th, wyq, wyq, w=w)

    def _continuity(self, asm: _Assembler) -> None:
        d = self.dom
        J, I = np.nonzero(d.pidx >= 0)
        eq = d.pidx[J, I]
        h = d.h_m
        asm.add(eq, Lin.var(d.uidx[J, I]), 1.0 / h)
        asm.add(eq, Lin.var(d.uidx[J, I - 1]), -1.0 / h)
        asm.add(eq, Lin.var(d.vidx[J, I]), 1.0 / h)
        asm.add(eq, Lin.var(d.vidx[J - 1, I]), -1.0 / h)

    def residual(self, x: np.ndarray, q: np.ndarray) -> np.ndarray:
        return self.residual_and_jacobian(x, q, with_jacobian=False)[0]

    def residual_and_jacobian(self, x: np.ndarray, q: np.ndarray,
                              with_jacobian: bool = True) -> tuple[np.ndarray, sp.csc_matrix | None]:
        d = self.dom
        z = np.concatenate([x, q, [0.0]])
        asm = _Assembler(d.n, self.n_var, z, with_jacobian)
        no = d.n_open
        qo = (d.n, d.n + no, d.n + 2 * no)
        self._momentum_x(d, z, None, qo, asm)
        self._momentum_x(self._domT, z, self._mapT, (qo[0], qo[2], qo[1]), asm)
        self._continuity(asm)
        F = asm.F
        if not with_jacobian:
            if self._closed:
                F = F.copy()
                F[d.n_u + d.n_v] = x[d.n_u + d.n_v]
            return F, None
        Jfull = asm.jacobian()
        if self._closed:  # pressure defined up to a constant: pin the first cell
            r = d.n_u + d.n_v
            F = F.copy()
            F[r] = x[r]
            Jfull = Jfull.tolil()
            Jfull[r, :] = 0.0
            Jfull[r, r] = 1.0
            Jfull = Jfull.tocsc()
        return F, Jfull

    def solve(self, q: np.ndarray | None = None, x0: np.ndarray | None = None, tol: float = 1e-9,
              max_iter: int = 80, tau0_s: float | None = None, u_ref_mps: float = 1.0) -> Solution:
        """Steady solution for boundary data ``q`` from the initial guess ``x0`` (rest by
        default). Newton with pseudo-transient continuation: each step solves
        (dF/dx + I/tau) dx = -F on the velocity rows, tau growing as the residual falls
        (switched evolution relaxation), so far from the solution it behaves like implicit
        time stepping toward the steady state and near it like Newton (quadratic).
        ``tau0_s`` defaults to one advective cell time h / u_ref; ``tau0_s=inf`` is plain
        Newton. Stops when the velocity update is below ``tol`` times the velocity scale;
        raises NotConverged."""
        d = self.dom
        q = np.zeros(3 * d.n_open) if q is None else np.asarray(q, float)
        x = np.zeros(d.n) if x0 is None else np.array(x0, float)
        nvel = d.n_u + d.n_v
        f_tol = tol * self.residual_scale(u_ref_mps)
        tau = d.h_m / u_ref_mps if tau0_s is None else float(tau0_s)
        shift = np.zeros(d.n)
        F, Jz = self.residual_and_jacobian(x, q)
        rnorm = r_first = np.linalg.norm(F[:nvel])
        if rnorm == 0.0 and not self._closed:   # e.g. rest under zero boundary data
            lu = spla.splu(Jz[:, : d.n].tocsc(), permc_spec="COLAMD")
            return Solution(x, q, 0, 0.0, lu, Jz[:, d.n:].tocsc())
        for it in range(1, max_iter + 1):
            shift[:nvel] = 0.0 if not np.isfinite(tau) else 1.0 / tau
            Jx = Jz[:, : d.n] + sp.diags(shift)
            lu = spla.splu(Jx.tocsc(), permc_spec="COLAMD")
            dx = lu.solve(-F)
            if not np.all(np.isfinite(dx)):
                raise NotConverged("singular Newton step")
            x_new = x + dx
            F_new, Jz_new = self.residual_and_jacobian(x_new, q)
            r_new = np.linalg.norm(F_new[:nvel])
            if not np.isfinite(r_new) or (r_new > 10.0 * rnorm and r_new > 1e-14):
                # a wild step: stay, shorten the pseudo time step
                tau = (d.h_m / u_ref_mps if not np.isfinite(tau) else tau) * 0.25
                continue
            x, F, Jz = x_new, F_new, Jz_new
            scale = max(np.abs(x[:nvel]).max(initial=0.0), 1e-12)
            if np.isfinite(tau) and shift[0] >= 0:
                tau = tau * min(max(rnorm / max(r_new, 1e-300), 0.5), 10.0)
                if tau > 1e12:
                    tau = np.inf
            rnorm = r_new
            newton_like = not np.isfinite(tau) or tau * u_ref_mps / d.h_m > 1e6 or r_new <= 1e-10 * r_first
            small_step = np.abs(dx[:nvel]).max(initial=0.0) <= tol * scale + 1e-15
            # converged: a Newton-sized step that is small, or a residual at the noise
            # floor (near-null directions, e.g. at open corners, can keep steps from
            # shrinking while the equations are already satisfied)
            if (small_step and newton_like) or np.abs(F).max(initial=0.0) <= f_tol:
                return Solution(x, q, it, float(np.abs(F).max(initial=0.0)), lu, Jz[:, d.n:].tocsc())
        raise NotConverged(f"Newton: no convergence in {max_iter} iterations (residual {rnorm:.3g})")

    def residual_scale(self, u_ref_mps: float) -> float:
        """Size of the momentum terms (m/s^2) at velocity u_ref: viscous + convective."""
        h = self.dom.h_m
        return self.nu * u_ref_mps / (h * h) + u_ref_mps * u_ref_mps / h

    def solve_chord(self, q: np.ndarray, x0: np.ndarray, lu, tol: float = 1e-9, max_iter: int = 15,
                    u_ref_mps: float = 1.0) -> Solution:
        """Chord (simplified Newton) iterations reusing the LU factors ``lu`` of a nearby
        solution's Jacobian: each step is one residual and one back-substitution, no
        factorisation. For the small steps of the fit's trust region from a tangent
        prediction it converges in a few steps; raises NotConverged when the residual
        stops falling. The result carries no LU (see ``finalize``)."""
        d = self.dom
        nvel = d.n_u + d.n_v
        x = np.array(x0, float)
        F = self.residual(x, q)
        r = np.linalg.norm(F[:nvel])
        f_tol = tol * self.residual_scale(u_ref_mps)
        slow = 0
        for it in range(1, max_iter + 1):
            dx = lu.solve(-F)
            x = x + dx
            F = self.residual(x, q)
            r_new = np.linalg.norm(F[:nvel])
            slow = slow + 1 if r_new > 0.7 * r else 0
            if not np.isfinite(r_new) or r_new > 3.0 * r or slow >= 3:
                raise NotConverged(f"chord iterations stalled (residual {r_new:.3g})")
            r = r_new
            scale = max(np.abs(x[:nvel]).max(initial=0.0), 1e-12)
            if np.abs(dx[:nvel]).max(initial=0.0) <= tol * scale + 1e-15 or np.abs(F).max(initial=0.0) <= f_tol:
                return Solution(x, np.asarray(q, float), it, float(np.abs(F).max(initial=0.0)), None, None)
        raise NotConverged(f"chord: no convergence in {max_iter} iterations")

    def finalize(self, sol: Solution) -> Solution:
        """Attach the LU factors of dF/dx and dF/dq at the solution (one factorisation)."""
        if sol.lu is None:
            _, Jz = self.residual_and_jacobian(sol.x, sol.q)
            sol.lu = spla.splu(Jz[:, : self.dom.n].tocsc(), permc_spec="COLAMD")
            sol.dFdq = Jz[:, self.dom.n:].tocsc()
        return sol

    # ---------------------------------------------------------------------------------
    def cell_velocity(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cell-centred (u, v) [NY, NX] of the padded array; 0 outside SEA."""
        d = self.dom
        xp = np.append(x, 0.0)
        uf = xp[np.where(d.uidx >= 0, d.uidx, -1)]     # [NY, NX-1]
        vf = xp[np.where(d.vidx >= 0, d.vidx, -1)]     # [NY-1, NX]
        uc = np.zeros(d.types.shape)
        vc = np.zeros(d.types.shape)
        uc[:, 1:-1] = 0.5 * (uf[:, :-1] + uf[:, 1:])
        vc[1:-1, :] = 0.5 * (vf[:-1, :] + vf[1:, :])
        sea = d.types == SEA
        return np.where(sea, uc, 0.0), np.where(sea, vc, 0.0)

    def cell_velocity_operator(self) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        """Sparse (Cu, Cv) with Cu @ x = cell-centred u of the padded array, raveled."""
        d = self.dom
        NY, NX = d.types.shape
        sea = d.types == SEA
        rows, cols, vals = [], [], []
        J, I = np.nonzero(sea)
        cell = J * NX + I
        for idx in (d.uidx[J, I - 1], d.uidx[J, I]):
            k = idx >= 0
            rows.append(cell[k]); cols.append(idx[k]); vals.append(np.full(k.sum(), 0.5))
        Cu = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(NY * NX, d.n))
        rows, cols, vals = [], [], []
        for idx in (d.vidx[J - 1, I], d.vidx[J, I]):
            k = idx >= 0
            rows.append(cell[k]); cols.append(idx[k]); vals.append(np.full(k.sum(), 0.5))
        Cv = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(NY * NX, d.n))
        return Cu, Cv

    def face_fluxes(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u on u faces [NY, NX-1], v on v faces [NY-1, NX]) with walls and inactive 0."""
        d = self.dom
        xp = np.append(x, 0.0)
        return xp[np.where(d.uidx >= 0, d.uidx, -1)], xp[np.where(d.vidx >= 0, d.vidx, -1)]

    def divergence(self, x: np.ndarray) -> np.ndarray:
        """Discrete divergence (1/s) in every SEA cell, [NY, NX] (0 elsewhere)."""
        d = self.dom
        uf, vf = self.face_fluxes(x)
        div = np.zeros(d.types.shape)
        div[1:-1, 1:-1] = ((uf[1:-1, 1:] - uf[1:-1, :-1]) + (vf[1:, 1:-1] - vf[:-1, 1:-1])) / d.h_m
        return np.where(d.types == SEA, div, 0.0)

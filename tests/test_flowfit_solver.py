"""Navier-Stokes solver: Ghia cavity verification, inlet/outlet switching, mass balance."""
import numpy as np
import pytest

from services.flow_fit.cavity import GHIA_U, GHIA_V, run_cavity
from services.flow_fit.ns import LAND, OPEN, SEA, MacDomain, NavierStokes


def test_cavity_re100_matches_ghia():
    # 24 x 24 cells: second-order central MAC is within 0.007 of Ghia's 129 x 129
    # multigrid values at Re 100 (0.004 at 64 x 64, see `valun bench solver`); 0.02 is
    # ~2% of the lid speed, far below the O(0.1) errors a sign or stencil bug gives.
    r = run_cavity(24, 100)
    assert r.max_dev_u < 0.02 and r.max_dev_v < 0.02, r


def test_cavity_re1000_matches_ghia():
    # Re 1000 has thin wall layers: at 40 x 40 the deviation is ~0.055 (0.02 at 64 x 64,
    # converging with h^2); 0.08 leaves margin while still catching a wrong convection
    # term (upwinding or a missing term gives > 0.15 here).
    r = run_cavity(40, 1000, continuation=(400,))
    assert r.max_dev < 0.08, r


def test_ghia_tables_are_consistent():
    for re in (100, 1000):
        assert GHIA_U[re][0] == 1.0 and GHIA_U[re][-1] == 0.0
        assert GHIA_V[re][0] == 0.0 and GHIA_V[re][-1] == 0.0


def channel(nx=30, ny=8, h=10.0):
    """Walls north and south, open west and east."""
    T = np.full((ny + 2, nx + 2), LAND, np.int8)
    T[1:-1, 1:-1] = SEA
    T[1:-1, 0] = OPEN
    T[1:-1, -1] = OPEN
    return MacDomain(T, h)


def _q(dom, p_west, p_east, wt=0.0):
    """Boundary data: p0 by side; tangential velocity wt (northward) on both ends."""
    J, I = dom.open_cells
    p0 = np.where(I == 0, p_west, p_east)
    wx = np.zeros(dom.n_open)
    wy = np.full(dom.n_open, wt)
    return np.concatenate([p0, wx, wy])


@pytest.mark.parametrize("p_west,p_east", [(1e-3, 0.0), (0.0, 1e-3)])
def test_inlet_outlet_found_from_pressure(p_west, p_east):
    dom = channel()
    ns = NavierStokes(dom, nu_m2s=0.5, eps_mps=1e-3)
    sol = ns.solve(_q(dom, p_west, p_east, wt=0.002), u_ref_mps=0.05)
    uf, vf = ns.face_fluxes(sol.x)
    west, east = uf[1:-1, 0], uf[1:-1, -1]
    sign = 1.0 if p_west > p_east else -1.0
    # the high-pressure end is the inlet: flow goes from it to the other end
    assert np.all(sign * west > 0) and np.all(sign * east > 0)
    # mass: what enters leaves
    assert abs(west.sum() - east.sum()) < 1e-10 * abs(west.sum())
    assert np.abs(ns.divergence(sol.x)).max() < 1e-10
    # the tangential velocity is imposed at the inlet only (zero-gradient at the outlet):
    # the cross-channel velocity in the first column at the inlet carries it
    _, vc = ns.cell_velocity(sol.x)
    inlet_col, outlet_col = (1, -2) if sign > 0 else (-2, 1)
    v_in = vc[2:-2, inlet_col].mean()
    v_out = vc[2:-2, outlet_col].mean()
    assert v_in > 0.0005 and abs(v_out) < 0.5 * v_in


def test_inlet_pressure_loses_dynamic_head():
    """At an inlet p = p0 - 0.5 |w|^2: with equal total pressure at both ends a
    tangential velocity at the inlet side costs pressure there, so the flow runs toward
    the other end only if that end is the outlet (p = p0 there)."""
    dom = channel()
    ns = NavierStokes(dom, nu_m2s=0.5, eps_mps=1e-3)
    sol = ns.solve(_q(dom, 2e-4, 0.0), u_ref_mps=0.05)
    u_plain = ns.face_fluxes(sol.x)[0][1:-1, 0].sum()
    sol_t = ns.solve(_q(dom, 2e-4, 0.0, wt=0.015), u_ref_mps=0.05)
    u_t = ns.face_fluxes(sol_t.x)[0][1:-1, 0].sum()
    assert u_plain > 0 and 0 < u_t < u_plain   # dynamic head of w_t reduces the drive


def test_tangent_response_matches_finite_difference():
    dom = channel()
    ns = NavierStokes(dom, nu_m2s=0.5, eps_mps=5e-3)
    q = _q(dom, 1e-3, 0.0, wt=0.01)
    sol = ns.solve(q, u_ref_mps=0.05, tol=1e-12)
    dq = np.zeros_like(q)
    dq[: dom.n_open] = np.linspace(0, 1e-6, dom.n_open)
    dx = sol.lu.solve(-(sol.dFdq @ dq))
    sol2 = ns.solve(q + dq, x0=sol.x, tau0_s=np.inf, tol=1e-12)
    fd = sol2.x - sol.x
    assert np.abs(dx - fd).max() < 1e-3 * np.abs(fd).max()

"""Base models: spline control points, boundary geometry, mass conservation of the fused field.

The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
import numpy as np
import pytest

from shared.scenario import load_scenario
from services.flow_fit.fit import flow_model
from services.flow_fit.models import spline_basis
from services.flow_fit.ns import OPEN, SEA


@pytest.fixture(scope="module")
def fm():
    return flow_model(load_scenario("valun_bay"))


@pytest.fixture(scope="module")
def solved(fm):
    """Both base models solved at a moderate random b (shared: a cold solve is seconds)."""
    b = 0.25 * np.random.default_rng(3).uniform(fm.lo, fm.hi)
    return b, fm.solve(b)


def test_spline_passes_through_control_points():
    knots = np.array([100.0, 400.0, 900.0, 1500.0])
    vals = np.array([0.1, -0.2, 0.05, 0.3])
    B = spline_basis(knots, knots, periodic=False)
    assert np.allclose(B @ vals, vals)
    # constant beyond the end control points, smooth in between
    B_out = spline_basis(knots, np.array([0.0, 2000.0]), periodic=False)
    assert np.allclose(B_out @ vals, [0.1, 0.3])
    # periodic: values at the knots, and continuity across 2 pi
    ang = np.arange(8) * 2 * np.pi / 8
    v8 = np.sin(ang) + 0.3 * np.cos(2 * ang)
    P = spline_basis(ang, np.concatenate([ang, [2 * np.pi - 1e-9, 1e-9]]), periodic=True)
    out = P @ v8
    assert np.allclose(out[:8], v8) and abs(out[8] - out[9]) < 1e-6
    # a smooth function is reproduced between the knots
    mid = ang + np.pi / 8
    assert np.abs(spline_basis(ang, mid, periodic=True) @ v8 - (np.sin(mid) + 0.3 * np.cos(2 * mid))).max() < 0.05


def test_bounded_model_geometry(fm):
    s = fm.scenario
    m = fm.bounded
    T = m.dom.types
    assert (T[1:-1, 1:-1] == SEA).sum() == s.flow_grid.sea.sum()
    J, I = m.dom.open_cells
    assert np.all(T[J, I] == OPEN)
    # OPEN cells are in the outer ring, i.e. the box edge
    ny, nx = T.shape
    assert np.all((J == 0) | (J == ny - 1) | (I == 0) | (I == nx - 1))
    assert np.allclose(np.hypot(*m.tangent.T), 1.0)
    # the b vector: (w_t, p) per control point, profiles interpolate the control values
    b = np.zeros(m.n_b)
    b[0::2] = np.linspace(-0.2, 0.2, m.n_cp)
    b[1::2] = np.linspace(0.01, -0.01, m.n_cp)
    wt, p0 = m.boundary_profile(b)
    assert wt.shape == (m.dom.n_open,)
    assert wt.min() >= -0.2 - 1e-9 and wt.max() <= 0.2 + 1e-9   # monotone data: no overshoot
    assert np.allclose(m.q_of(b)[: m.dom.n_open], p0)


def test_open_model_is_a_wall_less_circle(fm):
    m = fm.open
    T = m.dom.types
    assert not np.any(T == 1)     # no LAND at all
    x, y = m.dom.open_cell_centres_m()
    c = m.cp_xy_m.mean(axis=0)
    r = np.hypot(x - c[0], y - c[1])
    R = fm.scenario.flow.open_radius_m
    assert r.min() > R - 1e-6 and r.max() < R + 2 * m.dom.h_m
    # the open model's lattice is the flow grid's: faces coincide
    g = fm.scenario.flow_grid
    assert abs(((m.dom.x0_m - g.x0_m) / g.cell_m) % 1) < 1e-9 and abs(((m.dom.y0_m - g.y0_m) / g.cell_m) % 1) < 1e-9


def fused_divergence(fm, sols):
    """Divergence (1/s) of the fused face fluxes on the flow grid's sea cells, and a mask
    of the cells where both models are defined as fluid or the open model is absent."""
    g = fm.scenario.flow_grid
    bm, om = fm.bounded, fm.open
    ub, vb = bm.ns.face_fluxes(sols[0].x)     # padded bounded: [ny+2, nx+1], [ny+1, nx+2]
    uo, vo = om.ns.face_fluxes(sols[1].x)
    U = ub[1:-1, :].copy()                    # [ny, nx+1] faces of the flow grid
    V = vb[:, 1:-1].copy()                    # [ny+1, nx]
    di = int(round((om.dom.x0_m - g.x0_m) / g.cell_m))
    dj = int(round((om.dom.y0_m - g.y0_m) / g.cell_m))
    NYo, NXo = om.dom.types.shape
    # open u face (J, k) sits between open cells (J, k), (J, k+1) = flow cells (J+dj, k+di), (.., k+di+1)
    for J in range(NYo):
        for k in range(NXo - 1):
            j, i = J + dj, k + di + 1
            if 0 <= j < g.ny and 0 <= i <= g.nx:
                U[j, i] += uo[J, k]
    for k in range(NYo - 1):
        for I in range(NXo):
            j, i = k + dj + 1, I + di
            if 0 <= j <= g.ny and 0 <= i < g.nx:
                V[j, i] += vo[k, I]
    div = ((U[:, 1:] - U[:, :-1]) + (V[1:, :] - V[:-1, :])) / g.cell_m
    # flow-grid cells that are OPEN ring cells of the open model carry its boundary inflow
    ring = np.zeros(g.shape, bool)
    Jr, Ir = om.dom.open_cells
    jj, ii = Jr + dj, Ir + di
    ok = (jj >= 0) & (jj < g.ny) & (ii >= 0) & (ii < g.nx)
    ring[jj[ok], ii[ok]] = True
    sea = g.sea & ~ring
    return div, sea


def test_fused_field_conserves_mass(fm, solved):
    """w_s = w_b + w_o: both models' face fluxes live on the same lattice, so the fused
    face flux is divergence-free in every sea cell of the flow grid (coast faces carry
    the open model's flux where its wall-less circle crosses land: the paper's
    'currents that appear to originate from land'), except on the open model's own
    boundary ring where its inflow enters."""
    b, sols = solved
    div, sea = fused_divergence(fm, sols)
    u, v = fm.grid_field(sols)
    speed = np.hypot(u, v).max()
    assert speed > 0.01
    assert np.abs(div[sea]).max() < 1e-9 * speed / fm.scenario.flow_grid.cell_m * 1e3
    # the bounded model alone: no flux through the coast, net flux through the open edges 0
    ub, vb = fm.bounded.ns.face_fluxes(sols[0].x)
    net = ub[1:-1, 0].sum() - ub[1:-1, -1].sum() + vb[0, 1:-1].sum() - vb[-1, 1:-1].sum()
    assert abs(net) < 1e-9 * np.abs(ub).sum()
    assert np.all(u[~fm.scenario.grid.sea] == 0) and np.all(v[~fm.scenario.grid.sea] == 0)


def test_tangent_response_predicts_drifter_velocity(fm, solved):
    """Taylor test: the LU-based tangent d w(z_i)/db is the true derivative, so the
    first-order prediction error falls ~10x per 10x smaller step (second order)."""
    rng = np.random.default_rng(5)
    b, sols = solved
    pts = np.array([[1600.0, -1400.0], [-1000.0, 2800.0], [0.0, 0.0]])
    for m, s, bm in zip(fm.models, sols, fm.split(b)):
        s = m.ns.solve(m.q_of(bm), x0=s.x, tau0_s=np.inf, tol=1e-12)
        Pu, _ = m.point_operator(pts[:, 0], pts[:, 1])
        G = m.tangent_response(s, Pu)
        d0 = fm.split(fm.hi)[0] * rng.uniform(-1, 1, bm.size)
        rel = []
        for step in (1e-2, 1e-3):
            s2 = m.ns.solve(m.q_of(bm + step * d0), x0=s.x, tau0_s=np.inf, tol=1e-12)
            fd = Pu @ s2.x - Pu @ s.x
            rel.append(np.abs(G @ (step * d0) - fd).max() / np.abs(fd).max())
        assert rel[1] < 0.02 and rel[1] < 0.2 * rel[0], (m.name, rel)

"""m field: conservation, positivity, coast, advection and diffusion against analytic solutions."""
from __future__ import annotations

import numpy as np
import pytest

from services.gcs.field import ProbabilityField, cell_coverage, face_velocities, initial_uniform_disc, resample_flow
from shared.domain import SeaGrid


def make_grid(nx=60, ny=50, cell=10.0, land=None) -> SeaGrid:
    sea = np.ones((ny, nx), bool)
    if land is not None:
        sea &= ~land
    return SeaGrid(0.0, 0.0, cell, nx, ny, sea)


def gaussian(grid: SeaGrid, cx, cy, sigma):
    X, Y = grid.meshgrid()
    g = np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * sigma ** 2))
    g = np.where(grid.sea, g, 0.0)
    return g / g.sum()


@pytest.mark.parametrize("scheme", ["tvd", "upwind"])
def test_mass_conserved_and_positive_with_land_and_outflow(scheme):
    rng = np.random.default_rng(0)
    land = np.zeros((50, 60), bool)
    land[20:30, 25:35] = True          # an island
    land[:, :3] = True                 # a coast along the west edge
    g = make_grid(land=land)
    m = np.where(g.sea, rng.random(g.shape) ** 4, 0.0)
    fld = ProbabilityField(g, m / m.sum(), D_m2s=0.8, scheme=scheme)
    # a rough, divergent flow leaving through the east and north edges
    u = 0.3 + 0.2 * rng.standard_normal(g.shape)
    v = 0.2 + 0.2 * rng.standard_normal(g.shape)
    fld.set_flow(u, v)
    for _ in range(40):
        fld.step(7.0)
        assert fld.m.min() >= 0.0
        assert abs(fld.total + fld.mass_out - 1.0) < 1e-12
    assert fld.mass_out > 0.01
    assert np.all(fld.m[~g.sea] == 0.0)
    assert fld.eta == pytest.approx(0.0, abs=1e-12)  # nothing sensed


def test_closed_basin_keeps_all_mass_and_no_flux_through_coast():
    # a land wall splits the box: mass in the west basin pushed east against the wall
    land = np.zeros((40, 40), bool)
    land[:, 20:22] = True
    land[0, :] = land[-1, :] = True
    land[:, 0] = True
    g = make_grid(40, 40, 10.0, land)
    X, Y = g.meshgrid()
    m = np.where(g.sea & (X < 200), 1.0, 0.0)
    fld = ProbabilityField(g, m / m.sum(), D_m2s=2.0)
    fld.set_flow(np.full(g.shape, 0.4), np.full(g.shape, 0.1))
    for _ in range(50):
        fld.step(10.0)
    east = X > 220
    assert fld.m[east].sum() == 0.0          # not one particle through the wall
    assert fld.mass_out == pytest.approx(0.0, abs=1e-15)
    assert fld.total == pytest.approx(1.0, abs=1e-12)
    # mass piled up against the wall
    assert fld.m[:, 17:20].sum() > 0.3


def test_coast_faces_have_zero_velocity():
    land = np.zeros((10, 10), bool)
    land[:, 5] = True
    g = make_grid(10, 10, 10.0, land)
    uf, vf = face_velocities(g, np.ones(g.shape), np.ones(g.shape))
    assert np.all(uf[:, 5] == 0) and np.all(uf[:, 6] == 0)
    assert np.all(vf[:, 5] == 0)
    assert np.all(uf[:, 0] == 1) and np.all(uf[:, -1] == 1)  # open box edges


def test_pure_advection_matches_shifted_gaussian():
    g = make_grid(120, 90, 10.0)
    m0 = gaussian(g, 300.0, 300.0, 60.0)
    fld = ProbabilityField(g, m0)
    fld.set_flow(np.full(g.shape, 0.5), np.full(g.shape, 0.2))
    T = 800.0
    n = fld.step(T)
    assert n >= 1
    exact = gaussian(g, 300.0 + 0.5 * T, 300.0 + 0.2 * T, 60.0)
    X, Y = g.meshgrid()
    cx = (fld.m * X).sum() / fld.total
    cy = (fld.m * Y).sum() / fld.total
    assert cx == pytest.approx(700.0, abs=1.0)
    assert cy == pytest.approx(460.0, abs=1.0)
    l1 = np.abs(fld.m - exact).sum()
    assert l1 < 0.15, l1
    assert fld.total == pytest.approx(1.0, abs=1e-9)
    # the limiter keeps the peak far better than donor cell
    up = ProbabilityField(g, m0, scheme="upwind")
    up.set_flow(np.full(g.shape, 0.5), np.full(g.shape, 0.2))
    up.step(T)
    assert np.abs(up.m - exact).sum() > l1


def test_gaussian_diffusion_spread_matches_analytic():
    g = make_grid(100, 100, 10.0)
    s0, D, T = 40.0, 2.0, 1500.0
    fld = ProbabilityField(g, gaussian(g, 500.0, 500.0, s0), D_m2s=D)
    fld.step(T)
    X, Y = g.meshgrid()
    var_x = (fld.m * (X - 500.0) ** 2).sum() / fld.total
    var_y = (fld.m * (Y - 500.0) ** 2).sum() / fld.total
    # discrete initial variance includes the cell's h^2/12
    want = s0 ** 2 + g.cell_m ** 2 / 12 + 2 * D * T
    assert var_x == pytest.approx(want, rel=0.02)
    assert var_y == pytest.approx(want, rel=0.02)
    exact = gaussian(g, 500.0, 500.0, np.sqrt(s0 ** 2 + 2 * D * T))
    assert np.abs(fld.m - exact).sum() < 0.02


def test_substeps_follow_cfl():
    g = make_grid(20, 20, 20.0)
    fld = ProbabilityField(g, np.full(g.shape, 1 / 400), D_m2s=10.0)
    assert fld.max_substep_s() == pytest.approx(0.8 / (4 * 10.0 / 400.0))
    # the limited flux is at most twice the upwind one: out-fraction bound 2c + 4k <= cfl
    assert fld.step(30.0) == 4


def test_initial_disc_uniform_and_normalised():
    land = np.zeros((50, 50), bool)
    land[:, :20] = True
    g = make_grid(50, 50, 10.0, land)
    m = initial_uniform_disc(g, 250.0, 250.0, 100.0)
    assert m.sum() == pytest.approx(1.0)
    assert np.all(m[~g.sea] == 0)
    inner = m[23:27, 23:27]
    assert np.allclose(inner, inner[0, 0])


def test_cell_coverage_and_resample():
    import shapely

    g = make_grid(20, 20, 10.0)
    j, i, f = cell_coverage(g, shapely.box(15.0, 15.0, 45.0, 35.0))
    assert f.sum() * 100 == pytest.approx(600.0)
    src_u = np.full((3, 4), 0.3)
    u, v = resample_flow(g, -50.0, -50.0, 100.0, src_u, -src_u)
    assert np.allclose(u, 0.3) and np.allclose(v, -0.3)


def test_state_roundtrip():
    g = make_grid(30, 30, 10.0)
    fld = ProbabilityField(g, gaussian(g, 150, 150, 30), D_m2s=1.0)
    fld.set_flow(np.full(g.shape, 0.1), np.zeros(g.shape))
    fld.step(30)
    back = ProbabilityField.from_state(g, fld.state())
    back.step(30)
    fld.step(30)
    assert np.array_equal(back.m, fld.m)


def test_active_window_matches_full_grid():
    land = np.zeros((80, 80), bool)
    land[30:40, 50:60] = True
    g = make_grid(80, 80, 10.0, land)
    m0 = gaussian(g, 300.0, 300.0, 30.0)
    a = ProbabilityField(g, m0, D_m2s=1.0)
    b = ProbabilityField(g, m0, D_m2s=1.0, window_tol=0.0)
    j0, j1, i0, i1 = a._window(1)
    assert (j1 - j0) * (i1 - i0) < 0.5 * 80 * 80   # a blob is computed on a part of the grid
    for f in (a, b):
        f.set_flow(np.full(g.shape, 0.3), np.full(g.shape, 0.25))
    for _ in range(30):
        a.step(10.0)
        b.step(10.0)
    assert np.abs(a.m - b.m).max() < 1e-12 * b.m.max()
    assert a.total + a.mass_out == pytest.approx(1.0, abs=1e-12)

"""The compiled m sub-step (services/gcs/field.py) against the numpy scheme it replaced.

The reference below is the vectorised numpy sub-step the GCS ran before the compiled
kernel (same van Leer TVD fluxes, same window semantics: zero outside the window, closed
inner window edges, open box edges upwind-out only); it lives here only as the oracle."""
from __future__ import annotations

import numpy as np
import pytest

from services.gcs.field import ProbabilityField
from shared.domain import SeaGrid


def _van_leer(r):
    return (r + np.abs(r)) / (1.0 + np.abs(r))


def _advective_flux(m, c, scheme):
    ny, nx = m.shape
    mp = np.zeros((ny, nx + 2))
    mp[:, 1:-1] = m
    m_left, m_right = mp[:, :-1], mp[:, 1:]
    if scheme != "tvd":
        return np.where(c > 0, c * m_left, c * m_right), m_left, m_right
    mp2 = np.zeros((ny, nx + 4))
    mp2[:, 2:-2] = m
    d = np.diff(mp2, axis=1)
    dc = d[:, 1:-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        r_pos = np.where(dc != 0, d[:, :-2] / dc, 0.0)
        r_neg = np.where(dc != 0, d[:, 2:] / dc, 0.0)
    a = np.abs(c)
    face_pos = m_left + 0.5 * _van_leer(r_pos) * (1 - a) * dc
    face_neg = m_right - 0.5 * _van_leer(r_neg) * (1 - a) * dc
    return np.where(c > 0, c * face_pos, c * face_neg), m_left, m_right


def reference_substep(f: ProbabilityField, dt, j0, j1, i0, i1):
    """The pre-kernel numpy sub-step; returns (new m on the window, out, neg)."""
    ny_all, nx_all = f.m.shape
    m = f.m[j0:j1, i0:i1]
    uf, vf = f._uf[j0:j1, i0:i1 + 1], f._vf[j0:j1 + 1, i0:i1]
    h = f.grid.cell_m
    cx = uf * (dt / h)
    Fx, m_left, m_right = _advective_flux(m, cx, f.scheme)
    Fx[:, 0] = np.minimum(cx[:, 0], 0.0) * m[:, 0] if i0 == 0 else 0.0
    Fx[:, -1] = np.maximum(cx[:, -1], 0.0) * m[:, -1] if i1 == nx_all else 0.0
    cy = vf * (dt / h)
    Fy_t, mb_t, ma_t = _advective_flux(m.T, cy.T, f.scheme)
    Fy, m_below, m_above = Fy_t.T, mb_t.T, ma_t.T
    Fy[0, :] = np.minimum(cy[0, :], 0.0) * m[0, :] if j0 == 0 else 0.0
    Fy[-1, :] = np.maximum(cy[-1, :], 0.0) * m[-1, :] if j1 == ny_all else 0.0
    if f.D_m2s > 0:
        k = f.D_m2s * dt / (h * h)
        cxm = f._cx[j0:j1, i0:i1 + 1].copy()
        cym = f._cy[j0:j1 + 1, i0:i1].copy()
        if f.D_cells_m2s is not None:
            Dc = f.D_cells_m2s[j0:j1, i0:i1] / f.D_m2s
            cxm[:, 1:-1] *= 0.5 * (Dc[:, :-1] + Dc[:, 1:])
            cym[1:-1, :] *= 0.5 * (Dc[:-1, :] + Dc[1:, :])
        cxm[:, 0] = cxm[:, -1] = 0.0
        cym[0, :] = cym[-1, :] = 0.0
        Fx = Fx + k * cxm * (m_left - m_right)
        Fy = Fy + k * cym * (m_below - m_above)
    out = -Fx[:, 0].sum() + Fx[:, -1].sum() - Fy[0, :].sum() + Fy[-1, :].sum()
    new = m + (Fx[:, :-1] - Fx[:, 1:]) + (Fy[:-1, :] - Fy[1:, :])
    neg = new < 0
    negsum = float(new[neg].sum())
    new[neg] = 0.0
    return new, float(out), negsum


def _random_field(seed, scheme, per_cell_D):
    rng = np.random.default_rng(seed)
    ny, nx = 37, 45
    land = np.zeros((ny, nx), bool)
    land[10:16, 20:27] = True
    land[:, :2] = True
    land[30:, 40:] = True
    g = SeaGrid(0.0, 0.0, 20.0, nx, ny, ~land)
    m = np.where(g.sea, rng.random((ny, nx)) ** 3, 0.0)
    m[rng.random((ny, nx)) < 0.2] = 0.0          # flat zero patches: dc == 0 faces
    f = ProbabilityField(g, m / m.sum(), D_m2s=3.0, scheme=scheme)
    f.set_flow(0.4 * rng.standard_normal((ny, nx)), 0.4 * rng.standard_normal((ny, nx)))
    if per_cell_D:
        f.set_diffusion(rng.uniform(0.5, 6.0, (ny, nx)))
    return f


@pytest.mark.parametrize("scheme,per_cell_D", [("tvd", False), ("tvd", True), ("upwind", True)])
@pytest.mark.parametrize("window", [None, (5, 31, 7, 40), (0, 37, 3, 45), (4, 37, 0, 20), (8, 9, 0, 45)])
def test_kernel_matches_numpy_scheme(scheme, per_cell_D, window):
    f = _random_field(1, scheme, per_cell_D)
    ny, nx = f.grid.shape
    j0, j1, i0, i1 = window or (0, ny, 0, nx)
    dt = 0.9 * f.max_substep_s()
    for _ in range(5):
        before = f.m.copy()
        out_before = f.mass_out
        ref = f.copy()
        new, out, neg = reference_substep(ref, dt, j0, j1, i0, i1)
        f._substep(dt, j0, j1, i0, i1)
        assert np.abs(f.m[j0:j1, i0:i1] - new).max() <= 1e-12 * np.abs(new).max()
        outside = np.ones(f.grid.shape, bool)
        outside[j0:j1, i0:i1] = False
        assert np.array_equal(f.m[outside], before[outside])       # the window's outside is untouched
        assert f.mass_out - out_before == pytest.approx(out + neg, rel=1e-12, abs=1e-17)


def test_zero_diffusion_and_window_from_step():
    f = _random_field(2, "tvd", False)
    f.set_diffusion(0.0)
    ref = f.copy()
    n = f.step(30.0)
    sub = 30.0 / n
    for _ in range(n):
        new, out, neg = reference_substep(ref, sub, 0, ref.grid.ny, 0, ref.grid.nx)
        ref.m[:] = new
        ref.mass_out += neg + out
    assert np.abs(f.m - ref.m).max() <= 1e-12 * ref.m.max()
    assert f.mass_out == pytest.approx(ref.mass_out, rel=1e-11)

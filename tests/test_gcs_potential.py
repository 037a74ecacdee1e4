"""The HEDAC potential's solvers against the factorised reference (services/gcs/potential.py)."""
from __future__ import annotations

import numpy as np
import pytest

from services.gcs.bench_scale import synthetic_grid
from services.gcs.potential import HedacPotential


@pytest.fixture(scope="module")
def case():
    g = synthetic_grid(40_000, 20.0, seed=3)
    X, Y = g.meshgrid()
    rho = np.exp(-((X - 300.0) ** 2 + (Y + 200.0) ** 2) / (2 * 500.0 ** 2)) * g.sea
    rho /= rho.sum() * g.cell_area_m2
    ref = HedacPotential(g, dtype=np.float64, solver="direct")
    return g, X, Y, rho, ref, ref.solve(rho)


def _headings_deg(pot, u, u_ref, X, Y, g):
    steer = g.sea & (u_ref > 0.02 * u_ref.max())
    x, y = X[steer], Y[steer]
    gx0, gy0 = pot.gradient(u_ref, x, y)
    gx, gy = pot.gradient(u, x, y)
    g0 = np.hypot(gx0, gy0)
    strong = g0 > 0.1 * np.percentile(g0, 99)
    return np.degrees(np.abs(np.angle((gx + 1j * gy)[strong] / (gx0 + 1j * gy0)[strong])))


def test_auto_is_direct_on_small_grids_and_coarse_picks_the_length_scale_lattice(case):
    g = case[0]
    assert HedacPotential(g).solver == "direct"
    pot = HedacPotential(g, solver="coarse")
    assert pot.coarsen == 2 and pot.lattice.cell_m == 40.0


def test_coarse_lattice_steers_like_the_exact_solve(case):
    g, X, Y, rho, ref, u_ref = case
    pot = HedacPotential(g, dtype=np.float64, solver="coarse", coarsen=4)
    assert pot.lattice.cell_m == 80.0 and pot.n < ref.n / 10
    u = pot.solve(rho)
    assert u.shape == g.shape
    # the same potential to a few per cent where HEDAC steers by it, and the same headings
    steer = g.sea & (u_ref > 0.02 * u_ref.max())
    rel = np.linalg.norm((u - u_ref)[steer]) / np.linalg.norm(u_ref[steer])
    assert rel < 0.05, rel
    # this box is a harsh case: 12 % land in islets of 40-200 m radius, which an 80 m
    # lattice only partly resolves (measured: median 1.9 deg, 75th percentile 5.5 deg;
    # on Valun Bay's real coast the median is 0.4 deg, `valun bench scale`)
    d = _headings_deg(pot, u, u_ref, X, Y, g)
    assert np.median(d) < 2.5 and np.percentile(d, 75) < 7.0, (np.median(d), np.percentile(d, 75))


def test_coarse_lattice_keeps_all_the_mass(case):
    g, X, Y, rho, ref, u_ref = case
    pot = HedacPotential(g, dtype=np.float64, solver="coarse", coarsen=5)
    mass = (rho.ravel()[pot._fine_flat] * g.cell_area_m2)
    rhs = np.bincount(pot._fine_to_coarse, weights=mass, minlength=pot.n)
    assert rhs.sum() == pytest.approx(1.0, rel=1e-12)
    # the integral of beta u equals the source's (Neumann walls everywhere: nothing leaves)
    u = pot.solve(rho)
    assert (pot.beta * u[g.sea].sum() * g.cell_area_m2) == pytest.approx(1.0, rel=0.03)


def test_amg_converges_to_the_exact_solve_warm_started(case):
    pytest.importorskip("pyamg")
    g, X, Y, rho, ref, u_ref = case
    pot = HedacPotential(g, dtype=np.float64, solver="amg", rtol=1e-8)
    u = pot.solve(rho)
    assert np.abs(u - u_ref).max() < 1e-5 * np.abs(u_ref).max()
    cold = pot.iterations[-1]
    pot.solve(rho * 1.001)                      # the next control step's m differs a little
    assert pot.iterations[-1] < cold


def test_bad_solver_settings_are_refused(case):
    g = case[0]
    with pytest.raises(ValueError, match="unknown potential solver"):
        HedacPotential(g, solver="magic")
    with pytest.raises(ValueError, match="coarsen"):
        HedacPotential(g, solver="coarse", coarsen=-1)


def test_auto_lattice_resolves_the_length_scale_and_bounds_the_factor():
    """auto: a lattice cell at most sqrt(alpha/beta)/5 (224 m / 5 = 44.7 m), coarser only to keep
    the factorised lattice at most AUTO_DIRECT_MAX_CELLS sea cells; 1 (direct) when the m grid
    is already that coarse."""
    from services.gcs.potential import AUTO_DIRECT_MAX_CELLS, auto_coarsen

    assert auto_coarsen(88_000, 20.0, 5000.0, 0.1) == 2          # Valun Bay: a 40 m lattice
    assert auto_coarsen(88_000, 50.0, 5000.0, 0.1) == 1          # already coarse: direct
    k = auto_coarsen(1_000_000, 20.0, 5000.0, 0.1)
    assert k == 3 and 1_000_000 / k**2 <= AUTO_DIRECT_MAX_CELLS


def test_sixteen_uavs_keep_their_clearance_over_a_search(case):
    """16 UAVs start in two columns flying head-on at each other and search the same m (HEDAC + the clearance guard, flown as
    Dubins vehicles): every pair stays min_clearance_m apart at every control step."""
    import math

    from services.gcs.field import ProbabilityField
    from services.gcs.hedac import GuidanceConfig, HedacController, UavState, advance_dubins, m_centroid
    from services.gcs.sensing import Sensor, nadir_footprint

    g, X, Y, rho, ref, u_ref = case
    fld = ProbabilityField(g, rho * g.cell_area_m2)
    cfg = GuidanceConfig()
    pot = HedacPotential(g)
    ctl = HedacController(pot, cfg)
    sensor = Sensor(g, 0.68)
    uavs = []
    for k in range(16):                                    # two facing columns, 60 m apart, 400 m between
        side = k % 2
        uavs.append(UavState(k + 1, 300 + (-200 if side == 0 else 200), -200 + 60.0 * (k // 2 - 3.5),
                             90.0 if side == 0 else 270.0, 8.0, 75.0, 0.0, 0.0, 1e6, 120.0))
    min_sep = math.inf
    for _ in range(200):                                   # 10 minutes
        for uv in uavs:
            sensor.apply(fld, uv.uav_id, nadir_footprint(uv.x_m, uv.y_m, uv.heading_deg, 95.0, 53.4))
        cmds = {c.uav_id: c for c in ctl.commands(uavs, pot.solve(fld.density()), m_centroid(fld.m, g))}
        for uv in uavs:
            uv.x_m, uv.y_m, uv.heading_deg = advance_dubins(uv.x_m, uv.y_m, uv.heading_deg, cmds[uv.uav_id].turn_deg,
                                                            uv.speed_mps, cfg.control_dt_s)
        xy = np.array([[uv.x_m, uv.y_m] for uv in uavs])
        d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
        min_sep = min(min_sep, float(d[np.triu_indices(16, 1)].min()))
    print(f"16 UAVs head-on: least separation {min_sep:.1f} m (clearance {cfg.min_clearance_m} m), eta {fld.eta:.3f}")
    assert min_sep >= cfg.min_clearance_m, min_sep
    assert fld.eta > 0.3                                   # and they searched

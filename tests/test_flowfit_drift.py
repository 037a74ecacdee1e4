"""The shared drift physics (shared.drift: RK4 advection, D from S) and the flow fit's
drift error S on hand-checked cases."""
import math

import numpy as np
import pytest

from services.flow_fit.drift import drift_error, endpoints
from shared.domain import SeaGrid
from shared.drift import D_ESTIMATORS, advect_rk4, diffusion_coefficient, diffusion_from_scenario, rk4_step
from shared.scenario import load_scenario


def open_grid(nx=50, ny=50, cell=20.0, land_cols=()):
    sea = np.ones((ny, nx), bool)
    for c in land_cols:
        sea[:, c] = False
    return SeaGrid(0.0, 0.0, cell, nx, ny, sea)


def test_uniform_current_moves_drifters_by_u_t():
    g = open_grid()
    u = np.full(g.shape, 0.1)
    v = np.full(g.shape, -0.05)
    xy = advect_rk4(g, u, v, np.array([[100.0, 500.0], [300.0, 700.0]]), 600.0)
    assert np.allclose(xy, [[160.0, 470.0], [360.0, 670.0]])


def test_a_field_with_a_trend_moves_drifters_by_u_t_plus_half_a_t_squared():
    g = open_grid()
    u, v = np.full(g.shape, 0.1), np.full(g.shape, -0.05)
    du, dv = np.full(g.shape, 1e-4), np.full(g.shape, 2e-5)
    dur = np.array([600.0, 300.0])                     # per point: the time argument is per point too
    xy = advect_rk4(g, u, v, np.array([[100.0, 200.0], [300.0, 700.0]]), dur, trend_mps2=(du, dv))
    expect = np.array([[100.0 + 0.1 * 600 + 0.5e-4 * 600 ** 2, 200.0 - 0.05 * 600 + 1e-5 * 600 ** 2],
                       [300.0 + 0.1 * 300 + 0.5e-4 * 300 ** 2, 700.0 - 0.05 * 300 + 1e-5 * 300 ** 2]])
    assert np.allclose(xy, expect, atol=1e-6)


def test_rk4_follows_a_rotation_exactly_enough():
    # solid-body rotation about the grid centre: bilinear is exact for a linear field
    g = open_grid(100, 100, 10.0)
    X, Y = g.meshgrid()
    om = 2 * math.pi / 3600.0
    u, v = -om * (Y - 500.0), om * (X - 500.0)
    xy = advect_rk4(g, u, v, np.array([[700.0, 500.0]]), 900.0)   # a quarter turn
    assert np.allclose(xy, [[500.0, 700.0]], atol=0.5)


def test_drift_error_and_D_hand_checked():
    g = open_grid()
    u = np.full(g.shape, 0.1)
    v = np.zeros(g.shape)
    start = np.array([[100.0, 100.0], [100.0, 300.0], [100.0, 500.0]])
    # measured 10 minutes later: the field predicts +60 m east; errors 30, 40 and 0 m
    end = start + np.array([[90.0, 0.0], [60.0, 40.0], [60.0, 0.0]])
    de = drift_error(g, u, v, [1, 2, 3], np.array(["fit", "validation", "fit"]), start, end, 600.0)
    assert np.allclose(de.error_m, [30.0, 40.0, 0.0])
    assert de.S() == pytest.approx(70.0 / 3)
    assert de.S("validation") == pytest.approx(40.0)
    assert de.S("fit") == pytest.approx(15.0)
    S = 30.0
    b = dict(D_min_m2s=0.0, D_max_m2s=math.inf)
    assert diffusion_coefficient(S, 600.0, "paper", **b) == pytest.approx(900.0 / 2400.0)      # S^2 / (4 T)
    assert diffusion_coefficient(S, 600.0, "rao", **b) == pytest.approx(900.0 / 1200.0)        # S^2 / (2 T)
    assert diffusion_coefficient(S, 600.0, "mean_distance", **b) == pytest.approx(900.0 / (math.pi * 600.0))
    assert diffusion_coefficient(1.0, 600.0, "paper", 0.05, 20.0) == 0.05           # floor
    assert diffusion_coefficient(500.0, 600.0, "paper", 0.05, 20.0) == 20.0         # ceiling
    assert diffusion_coefficient(math.nan, 600.0, "paper", 0.05, 20.0) == 0.05      # no evidence yet: the floor
    with pytest.raises(ValueError):
        diffusion_coefficient(S, 600.0, "bogus", **b)


def test_D_from_the_scenario_uses_its_bounds_and_estimator():
    sc = load_scenario()
    fl = sc.flow
    k = D_ESTIMATORS[fl.D_estimator]
    assert diffusion_from_scenario(sc, 40.0) == pytest.approx(
        min(max(1600.0 / (k * fl.T_u_s), fl.D_min_m2s), fl.D_max_m2s))
    assert diffusion_from_scenario(sc, 40.0, T_u_s=60.0) == pytest.approx(
        min(max(1600.0 / (k * 60.0), fl.D_min_m2s), fl.D_max_m2s))
    assert diffusion_from_scenario(sc, 0.0) == fl.D_min_m2s
    assert diffusion_from_scenario(sc, math.nan) == fl.D_min_m2s
    assert diffusion_from_scenario(sc, 1e6) == fl.D_max_m2s


def test_rk4_step_is_exact_for_a_time_dependent_polynomial_velocity():
    # dx/dt = 3 t^2, dy/dt = -1: RK4 integrates polynomials of degree <= 3 in t exactly
    def f(p, t):
        return np.stack([np.full(len(p), 3.0 * t * t), np.full(len(p), -1.0)], axis=1)
    xy = rk4_step(f, np.array([[0.0, 0.0], [1.0, 2.0]]), 2.0, 1.0)
    assert np.allclose(xy, [[26.0, -2.0], [27.0, 0.0]], rtol=0, atol=1e-12)   # 3^3 - 1^3 = 26


def test_drifter_strands_on_land_instead_of_crossing_it():
    g = open_grid(land_cols=(20, 21))
    u = np.where(g.sea, 0.5, 0.0)
    v = np.zeros(g.shape)
    xy = advect_rk4(g, u, v, np.array([[300.0, 500.0]]), 600.0)
    assert xy[0, 0] < 400.0   # never past the land columns at x = 400..440


def test_endpoints_pick_fixes_t_minus_Tu_and_t():
    hist = {1: [(0.0, 0.0, 0.0), (10.0, 1.0, 0.0), (600.0, 60.0, 0.0), (605.0, 61.0, 0.0)],
            2: [(400.0, 0.0, 0.0), (600.0, 5.0, 0.0)],           # no fix near t - T_u
            3: [(0.0, 0.0, 0.0)]}                                 # nothing near t
    ids, a, b, d = endpoints(hist, 600.0, 600.0, tol_s=30.0)
    assert ids == [1]
    assert np.allclose(a, [[0.0, 0.0]]) and np.allclose(b, [[60.0, 0.0]]) and np.allclose(d, [600.0])

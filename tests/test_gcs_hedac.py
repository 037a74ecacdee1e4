"""HEDAC potential against an analytic Neumann solution; guidance, clearance and battery."""
from __future__ import annotations

import math

import numpy as np
import pytest

from services.gcs.field import ProbabilityField
from services.gcs.hedac import (GuidanceConfig, HedacController, HedacPotential, UavState, advance_dubins,
                                limited_turn, needs_return, wrap_deg)
from services.gcs.sensing import Sensor, nadir_footprint
from shared.domain import SeaGrid


def box_grid(nx, ny, cell, land=None):
    sea = np.ones((ny, nx), bool) if land is None else ~land
    return SeaGrid(0.0, 0.0, cell, nx, ny, sea)


def test_potential_matches_analytic_neumann_cosine_mode():
    # rectangle Lx x Ly, source rho = a + b cos(pi x / Lx) cos(2 pi y / Ly): with zero normal
    # derivative the solution is u = a / beta + b cos cos / (beta + alpha k^2)
    g = box_grid(80, 60, 20.0)
    Lx, Ly = 80 * 20.0, 60 * 20.0
    alpha, beta = 5000.0, 0.1
    X, Y = g.meshgrid()
    kx, ky = math.pi / Lx, 2 * math.pi / Ly
    a, b = 2e-6, 1e-6
    rho = a + b * np.cos(kx * X) * np.cos(ky * Y)
    u = HedacPotential(g, alpha, beta, dtype=np.float64).solve(rho)
    exact = a / beta + b * np.cos(kx * X) * np.cos(ky * Y) / (beta + alpha * (kx ** 2 + ky ** 2))
    amp = b / (beta + alpha * (kx ** 2 + ky ** 2))
    assert np.max(np.abs(u - exact)) < 0.01 * amp
    # the boundary condition: no gradient across the box edge
    assert np.max(np.abs(u[:, 0] - u[:, 1])) < 0.03 * amp
    # single precision (the default) agrees to ~1e-5 of the solution
    u32 = HedacPotential(g, alpha, beta, dtype=np.float32).solve(rho)
    assert np.max(np.abs(u32 - u)) < 1e-4 * np.abs(u).max()


def test_potential_neumann_at_coast_and_land_filled():
    land = np.zeros((40, 40), bool)
    land[:, 20:] = True
    g = box_grid(40, 40, 20.0, land)
    rho = np.zeros(g.shape)
    rho[20, 5] = 1e-3
    P = HedacPotential(g, dtype=np.float64)
    u = P.solve(rho)
    # equation holds on sea cells: beta u - alpha lap u = rho with coast faces closed
    us = P.matrix @ u[g.sea]
    assert np.allclose(us, rho[g.sea], atol=1e-12)
    # land cells take the nearest sea value: flat across the coast
    assert np.allclose(u[:, 20], u[:, 19])
    # total balance: beta * sum(u) = sum(rho) (no flux through any boundary)
    assert 0.1 * u[g.sea].sum() == pytest.approx(rho.sum(), rel=1e-9)


def test_dubins_arc_and_turn_limit():
    x, y, h = advance_dubins(0.0, 0.0, 0.0, 90.0, 8.0, 3.0)
    r = 8.0 * 3.0 / (math.pi / 2)
    assert (x, y, h) == pytest.approx((r, r, 90.0))
    assert limited_turn(350.0, 20.0, 10.0) == pytest.approx(0.0)
    assert limited_turn(10.0, 200.0, 30.0) == pytest.approx(340.0)
    assert wrap_deg(190.0) == pytest.approx(-170.0)


def fly(grid, fld, uavs, steps, sensor=None, cfg=None):
    cfg = cfg or GuidanceConfig(min_turn_radius_m=40.0)
    pot = HedacPotential(grid)
    ctl = HedacController(pot, cfg)
    track = []
    for _ in range(steps):
        u = pot.solve(fld.density())
        cmds = {c.uav_id: c for c in ctl.commands(uavs, u, None)}
        for uav in uavs:
            c = cmds.get(uav.uav_id)
            if c is None:
                continue
            assert abs(c.turn_deg) <= ctl.max_turn_deg(uav.speed_mps) + 1e-9
            uav.x_m, uav.y_m, uav.heading_deg = advance_dubins(uav.x_m, uav.y_m, uav.heading_deg, c.turn_deg,
                                                              uav.speed_mps, cfg.control_dt_s)
            uav.endurance_left_s -= cfg.control_dt_s
            if sensor is not None and uav.mode == "search":
                sensor.apply(fld, uav.uav_id, nadir_footprint(uav.x_m, uav.y_m, uav.heading_deg, 95.0, 53.4))
        track.append([(u_.x_m, u_.y_m, u_.mode) for u_ in uavs])
    return track


def peak_field(g, cx, cy, sigma=80.0):
    X, Y = g.meshgrid()
    m = np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * sigma ** 2))
    return ProbabilityField(g, m / m.sum())


def test_uav_steers_into_a_single_peak_and_covers_it():
    g = box_grid(100, 100, 20.0)
    fld = peak_field(g, 1300.0, 1200.0)
    # starts 900 m away, flying away from the peak
    uav = UavState(1, 500.0, 800.0, 225.0, 8.0, 75.0, 500.0, 800.0, 10_000.0, 120.0)
    track = fly(g, fld, [uav], 200, Sensor(g, 0.68))
    d = [math.hypot(x - 1300.0, y - 1200.0) for ((x, y, _),) in track]
    first = next(k for k, v in enumerate(d) if v < 50.0)
    assert first * 3.0 < 200.0   # turned round and got there in time (about 900 m / 8 m/s + turn)
    assert fld.eta > 0.85          # and covered the peak
    # it stays near what is left instead of wandering off
    assert max(d[first:]) < 500.0


def test_two_uavs_keep_clearance_and_box():
    g = box_grid(100, 100, 20.0)
    fld = peak_field(g, 1000.0, 1000.0)
    a = UavState(1, 600.0, 1000.0, 90.0, 8.0, 75.0, 0.0, 0.0, 10_000.0, 120.0)
    b = UavState(2, 1400.0, 1000.0, 270.0, 8.0, 75.0, 0.0, 0.0, 10_000.0, 120.0)
    cfg = GuidanceConfig(min_turn_radius_m=40.0, min_clearance_m=50.0)
    track = fly(g, fld, [a, b], 150, Sensor(g, 0.68), cfg)
    seps = [math.hypot(p[0][0] - p[1][0], p[0][1] - p[1][1]) for p in track]
    assert min(seps) >= 50.0
    for p in track:
        for x, y, _ in p:
            assert 0.0 <= x <= 2000.0 and 0.0 <= y <= 2000.0
    assert fld.eta > 0.8


def test_battery_return_to_launch_with_reserve():
    g = box_grid(150, 100, 20.0)
    fld = peak_field(g, 2500.0, 1000.0)
    home = (200.0, 1000.0)
    # endurance for the flight out, a little search and the way back with 120 s reserve
    uav = UavState(1, 2300.0, 1000.0, 90.0, 8.0, 75.0, *home, 2300.0 / 8.0 + 200.0, 120.0)
    assert not needs_return(uav)
    track = fly(g, fld, [uav], 250)
    modes = [p[0][2] for p in track]
    k_ret = modes.index("return")
    assert "landed" in modes
    assert math.hypot(uav.x_m - home[0], uav.y_m - home[1]) <= 20.0
    assert k_ret > 10   # it searched first
    # it left when the flight home plus the reserve was all that was left: it lands with
    # about the reserve (less the turn back, at most ~pi R / v = 16 s)
    assert 120.0 - 25.0 <= uav.endurance_left_s <= 120.0 + 6.0
    assert modes[-1] == "landed"

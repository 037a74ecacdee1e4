"""OpenDrift (MET Norway's trajectory framework, its generic CF reader and OceanDrift) on
Valun's flows.nc: an independent check that the file means what Valun means (a field
holds, piecewise constant, from its t_valid for T_u: services/flow_fit/cf.py) and of the
GCS's advection of m.

- ``valun flowfit``'s one-window flow.nc: OceanDrift particles from the validation
  drifters' positions drift through it for its whole validity (T_u) and end within a
  few metres of Valun's own RK4 point advection through the same field.
- A multi-window file written as the demo writes it (services/mission/report.py calls
  ``write_flows_netcdf`` with the mission's fits; here a window every T_u from the
  target deployment to the search start, fitted by the same flow-fit core with warm
  starts): the same check over 60 minutes, through six windows; and an OpenDrift cloud
  seeded uniformly over the deployment circle drifts to where the GCS's m
  (services/gcs/field.ProbabilityField, the same flows and D) went by the search start:
  centroid within 50 m, spread comparable.
"""
from __future__ import annotations

import csv
import datetime as dt
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from shared.scenario import load_scenario

pytest.importorskip("opendrift", reason="OpenDrift is an optional test dependency (pyproject `test` extra)")

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

REPO = Path(__file__).resolve().parent.parent
N_WINDOWS = 7          # 10:15 .. 11:15, the drift period of mission 1 (search from 11:20)


def _utc(t_s: float) -> dt.datetime:
    return dt.datetime.fromtimestamp(t_s, dt.timezone.utc).replace(tzinfo=None)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    from services.flow_fit.cf import write_flows_netcdf
    from shared.drift import diffusion_from_scenario
    from services.flow_fit.fit import fit_flow, grid_spec
    from services.flow_fit.synthetic import truth_fixes
    from simulators.sea.truth import SeaTruthModel

    sc = load_scenario("valun_bay")
    mission = sc.mission(1)
    t0 = sc.deployment(mission.deployment).time_s
    T_u = float(sc.flow.T_u_s)
    win_s = float(sc.flow.averaging_window_s)
    starts = t0 + T_u * np.arange(N_WINDOWS)
    assert starts[-1] < mission.start_s <= starts[-1] + T_u
    fixes, _ = truth_fixes(sc, SeaTruthModel(sc), "A", t0 - 720.0, starts[-1], interval_s=30.0, seed=4)
    d = tmp_path_factory.mktemp("opendrift")
    # valun flowfit (the CLI) on the fixes up to the deployment: its one-window flow.nc
    path = d / "fixes.csv"
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["time", "id", "lat", "lon", "ve", "vn", "role"])
        for f in fixes:
            if f.t_s <= t0 + 1e-6:
                w.writerow([f"{f.t_s:.1f}", f.drifter_id, f"{f.lat:.7f}", f"{f.lon:.7f}", f"{f.ve_mps:.4f}",
                            f"{f.vn_mps:.4f}", f.role])
    p = subprocess.run([sys.executable, "-m", "valun", "flowfit", "--drifters", str(path), "--scenario",
                        "valun_bay", "--out", str(d / "flowfit"), "--budget-s", "6"], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    # the multi-window file: one fit per T_u (warm-started, as the flow-fit service does)
    flows, prev = [], None
    for k, t in enumerate(starts):
        win = [f for f in fixes if t - win_s <= f.t_s <= t]
        res = fit_flow(sc, win, previous=prev, budget_s=6.0 if prev is None else 2.0)
        prev = res
        D = diffusion_from_scenario(sc, math.nan, T_u)     # the scenario's D_min: declared, not fitted here
        flows.append(res.to_message(float(t), grid_spec(sc), math.nan, math.nan, D, k + 1))
    write_flows_netcdf(d / "flows.nc", sc, flows)
    val = {}
    for f in fixes:
        if f.role == "validation" and abs(f.t_s - t0) < 1e-6:
            val[f.drifter_id] = (f.x_m, f.y_m)
    return sc, d / "flowfit" / "flow.nc", d / "flows.nc", np.array(list(val.values())), t0, T_u


def _oceandrift(nc: Path, lon, lat, t0: float, duration_s: float, D_m2s: float = 0.0, seed: int = 0):
    """Final (lon, lat) of OceanDrift elements (RK4, 60 s steps) through ``nc`` alone."""
    from opendrift.models.oceandrift import OceanDrift
    from opendrift.readers import reader_netCDF_CF_generic

    np.random.seed(seed)        # OpenDrift's random walk draws from numpy's global generator
    o = OceanDrift(loglevel=50)
    o.add_reader(reader_netCDF_CF_generic.Reader(str(nc)))
    o.set_config("drift:advection_scheme", "runge-kutta4")
    o.set_config("environment:fallback:horizontal_diffusivity", float(D_m2s))
    for var in ("x_wind", "y_wind", "x_sea_water_velocity", "y_sea_water_velocity"):
        o.set_config(f"environment:fallback:{var}", 0.0)    # nothing but Valun's currents moves them
    o.seed_elements(lon=np.asarray(lon), lat=np.asarray(lat), time=_utc(t0), z=0.0)
    o.run(duration=dt.timedelta(seconds=duration_s), time_step=60, time_step_output=600)
    lon_r = o.result.lon.values
    lat_r = o.result.lat.values
    ok = np.isfinite(lon_r[:, -1])
    return lon_r[:, -1], lat_r[:, -1], ok, o


def _valun_drift(sc, flows, xy, t0: float, duration_s: float) -> np.ndarray:
    """Valun's RK4 point advection (services/flow_fit/drift.py advect_rk4) through the
    windows, each held from its t_valid until the next (piecewise constant)."""
    from shared.drift import advect_rk4

    t_end = t0 + duration_s
    t = t0
    for k, f in enumerate(flows):
        nxt = flows[k + 1].t_valid_s if k + 1 < len(flows) else math.inf
        if nxt <= t or f.t_valid_s > t:
            continue
        step = min(nxt, t_end) - t
        xy = advect_rk4(sc.grid, f.u_mps.astype(float), f.v_mps.astype(float), xy, step, max_step_s=60.0, strand=False)
        t += step
        if t >= t_end - 1e-9:
            break
    assert t >= t_end - 1e-6, "the flows do not cover the drift"
    return xy


# heavy since 21 Dec (CI time): test_opendrift_cloud_goes_where_the_gcs_m_went keeps OpenDrift on flows.nc in the default suite
@pytest.mark.heavy
def test_one_window_flowfit_file_drifts_for_its_whole_validity(fitted):
    from services.flow_fit.cf import read_flows_netcdf

    sc, one_nc, _, val_xy, t0, T_u = fitted
    flows = read_flows_netcdf(one_nc, sc)
    assert len(flows) == 1 and flows[0].t_valid_s == pytest.approx(t0)
    lat, lon = sc.frame.to_latlon(val_xy[:, 0], val_xy[:, 1])
    lon1, lat1, ok, o = _oceandrift(one_nc, lon, lat, t0, T_u)
    assert ok.all(), "an element left the field or stranded"
    x1, y1 = sc.frame.to_enu(lat1, lon1)
    mine = _valun_drift(sc, flows, val_xy, t0, T_u)
    moved = np.hypot(*(mine - val_xy).T)
    err = np.hypot(x1 - mine[:, 0], y1 - mine[:, 1])
    print(f"one window, {T_u:.0f} s: Valun moved {moved.round(1)} m; OpenDrift - Valun {err.round(2)} m")
    assert moved.max() > 10.0, "the field hardly moves the drifters: nothing compared"
    assert err.max() < 3.0, err


# heavy since 21 Dec (CI time): test_opendrift_cloud_goes_where_the_gcs_m_went keeps OpenDrift on flows.nc in the default suite
@pytest.mark.heavy
def test_multi_window_file_as_the_gcs_holds_it(fitted):
    from services.flow_fit.cf import read_flows_netcdf

    sc, _, multi_nc, val_xy, t0, T_u = fitted
    flows = read_flows_netcdf(multi_nc, sc)
    assert len(flows) == N_WINDOWS
    lat, lon = sc.frame.to_latlon(val_xy[:, 0], val_xy[:, 1])
    lon1, lat1, ok, _ = _oceandrift(multi_nc, lon, lat, t0, 3600.0)
    assert ok.all()
    x1, y1 = sc.frame.to_enu(lat1, lon1)
    mine = _valun_drift(sc, flows, val_xy, t0, 3600.0)
    moved = np.hypot(*(mine - val_xy).T)
    err = np.hypot(x1 - mine[:, 0], y1 - mine[:, 1])
    # against a reader that blended windows linearly between their t_valid instead
    print(f"six windows, 60 min: Valun moved {moved.round(1)} m; OpenDrift - Valun {err.round(2)} m")
    assert moved.max() > 50.0
    assert err.max() < 5.0, err


def test_opendrift_cloud_goes_where_the_gcs_m_went(fitted):
    from services.flow_fit.cf import read_flows_netcdf
    from services.gcs.field import ProbabilityField, initial_uniform_disc
    from services.gcs.hedac import m_centroid

    sc, _, multi_nc, _, t0, T_u = fitted
    g = sc.grid
    mission = sc.mission(1)
    dep = sc.deployment(mission.deployment)
    flows = read_flows_netcdf(multi_nc, sc)
    D = float(flows[0].D_m2s)
    # the GCS's m through the same windows (no leeway on either side: currents only)
    cx, cy = sc.frame.to_enu(dep.center.lat, dep.center.lon)
    fld = ProbabilityField(g, initial_uniform_disc(g, cx, cy, dep.radius_m), t_s=t0)
    for k, f in enumerate(flows):
        t_next = flows[k + 1].t_valid_s if k + 1 < len(flows) else mission.start_s
        fld.set_flow(f.u_mps.astype(float), f.v_mps.astype(float))
        fld.set_diffusion(float(f.D_m2s))
        fld.step(min(t_next, mission.start_s) - fld.t_s)
    assert fld.t_s == pytest.approx(mission.start_s)
    X, Y = g.meshgrid()
    w = fld.m / fld.m.sum()
    c_m = np.array([(w * X).sum(), (w * Y).sum()])
    spread_m = math.sqrt((w * ((X - c_m[0]) ** 2 + (Y - c_m[1]) ** 2)).sum())
    assert np.allclose(c_m, m_centroid(fld.m, g), atol=1.0)
    # OpenDrift: a cloud uniform over the deployment circle (on sea), the same D
    rng = np.random.default_rng(3)
    r = dep.radius_m * np.sqrt(rng.random(4000))
    a = rng.random(4000) * 2 * math.pi
    px, py = cx + r * np.cos(a), cy + r * np.sin(a)
    sea = np.asarray(g.is_sea(px, py), bool)
    px, py = px[sea][:2000], py[sea][:2000]
    lat, lon = sc.frame.to_latlon(px, py)
    lon1, lat1, ok, _ = _oceandrift(multi_nc, lon, lat, t0, mission.start_s - t0, D_m2s=D)
    assert ok.mean() > 0.98
    x1, y1 = sc.frame.to_enu(lat1[ok], lon1[ok])
    c_o = np.array([x1.mean(), y1.mean()])
    spread_o = math.sqrt(((x1 - c_o[0]) ** 2 + (y1 - c_o[1]) ** 2).mean())
    c0 = np.array([px.mean(), py.mean()])
    print(f"drift period {(mission.start_s - t0) / 60:.0f} min: centroid moved {np.hypot(*(c_m - c0)):.0f} m; "
          f"OpenDrift - m centroid {np.hypot(*(c_o - c_m)):.1f} m; spread m {spread_m:.0f} m, OpenDrift "
          f"{spread_o:.0f} m (at the deployment {dep.radius_m / math.sqrt(2):.0f} m)")
    assert np.hypot(*(c_m - c0)) > 100.0, "m hardly moved: nothing compared"
    assert np.hypot(*(c_o - c_m)) < 50.0
    assert 0.8 < spread_o / spread_m < 1.25

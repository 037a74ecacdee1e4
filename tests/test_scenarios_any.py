"""Nothing assumes Valun Bay: the sea simulator and the drifter gateway (real processes
under the supervisor), the flow fit on the fixes they delivered, the GCS station on that
fit, and `valun simulate`, on both shipped scenarios (valun_bay: a 7 x 8 km bay, 20 m
cells, 2 UAVs; kvarner: a 20 x 20 km channel, 40 m cells, the coarse-lattice potential,
6 and 16 UAVs). And the clearance of 16 UAVs searching one area over a simulated mission.

Kept short: 10 mission minutes of drifters, one flow window, a search starting 5 minutes
after the fit (a test variant of the scenario), one control step. In the default suite:
kvarner's sea simulator and gateway (19 s at load 3 on 2 cores). ``heavy`` (run with
``-m heavy``): Valun Bay's pipeline (covered by the default suite elsewhere: test_demo,
test_flowfit_*, test_gcs_*, test_simulate_run), the fit and GCS on kvarner (42 s at load
3), `valun simulate` of both (the preparation drifts m through the whole drift period,
2 h on kvarner) and the 16-UAV clearance. Measured at load 5: sea-sim + gateway 34-38 s,
fit + GCS 35-40 s, simulate 114 s (Valun Bay) and 200 s (kvarner), 16-UAV clearance 241 s.
"""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from services.flow_fit.fit import fit_flow, grid_spec
from services.flow_fit.offline import read_fixes_csv
from services.gcs.station import Station, StationConfig
from services.mission.mission import MissionOptions, run_mission
from shared.messages import FlowStatus, UavTelemetry
from shared.scenario import load_scenario
from simulators.mission import run as sim

pytestmark = [pytest.mark.integration]

SCENARIOS = ("valun_bay", "kvarner")
DRIFT_S = 600.0   # mission seconds of drifters before the fit


@pytest.fixture(scope="module", params=[
    # Valun Bay's pipeline is in the default suite already (tests/test_demo.py,
    # test_flowfit_*.py, test_gcs_*.py): here it is heavy, kvarner's is not
    pytest.param("valun_bay", marks=pytest.mark.heavy), "kvarner"])
def pipeline(request, tmp_path_factory):
    """The drifter pipeline's fixes of the first 10 minutes after the drifters went in."""
    name = request.param
    run = tmp_path_factory.mktemp(f"drifters-{name}")
    s = run_mission(MissionOptions(scenario=name, drifters_only=True, duration_s=DRIFT_S, drift_scale=60.0,
                                   run_dir=run, lead_s=5.0, progress_s=1e9))
    sc = load_scenario(name)
    fixes, errors = read_fixes_csv(run / "fixes.csv", sc)
    return sc, s, fixes, errors


def test_the_sea_simulator_reaches_the_gateway(pipeline):
    sc, s, fixes, errors = pipeline
    dep = sc.drifters_at(sc.mission(1).start_s)
    assert errors == [] and not s["interrupted"]
    assert s["drifters_heard"] == len(dep.drifters)
    # every drifter at sea, inside the scenario's box, near the truth
    g = sc.grid
    for f in fixes:
        x, y = sc.frame.to_enu(f.lat, f.lon)
        j, i = g.cell_index(x, y)
        assert 0 <= j < g.ny and 0 <= i < g.nx and g.sea[j, i], (f.drifter_id, f.lat, f.lon)
    assert s["fix_error_m"]["median"] < 3 * s["fix_error_m"]["gps_noise_m"]


def _short_mission(sc, after_s: float = DRIFT_S, minutes: float = 10.0):
    """``sc`` with mission 1's search starting ``after_s`` after its target deployment
    (the grid and frame shared, not rebuilt)."""
    m = sc.mission(1)
    t0 = sc.deployment(m.deployment).time_s + after_s
    miss = tuple(dataclasses.replace(x, start_s=t0, end_s=t0 + 60.0 * minutes) if x.id == 1 else x
                 for x in sc.missions)
    out = dataclasses.replace(sc, missions=miss)
    for name in ("frame", "domain", "grid", "flow_grid"):
        if name in sc.__dict__:
            out.__dict__[name] = sc.__dict__[name]
    return out


@pytest.mark.heavy   # kvarner: 42 s at load 3 (the fit on 212 k cells, the potential's factorisation, 300 lattice steps)
def test_flow_fit_and_gcs_on_the_delivered_fixes(pipeline):
    sc, s, fixes, _ = pipeline
    # the fit of the window that ends with the pipeline's last fix (the service's core)
    res = fit_flow(sc, fixes, budget_s=5.0, ensemble_members=0, regularization_mps=0.02)
    assert res.status == FlowStatus.OK
    g = sc.grid
    assert res.u_mps.shape == g.shape and np.all(np.isfinite(res.u_mps[g.sea]))
    speed = np.hypot(res.u_mps, res.v_mps)[g.sea]
    assert 0.0 < np.median(speed) < 0.5
    assert res.E_d_mps < 0.1
    t_valid = max(f.t_s for f in fixes)
    # the GCS: m from the deployment, drifted in the fit (in force from its t_valid) for 5
    # minutes until the search starts; one HEDAC step commands every UAV
    short = _short_mission(sc, after_s=t_valid - sc.deployment(sc.mission(1).deployment).time_s + 300.0)
    st = Station(short, StationConfig(1))
    assert st.on_flow(res.to_message(t_valid, grid_spec(short), window=1))
    mission = short.mission(1)
    for uid in mission.uavs:
        spec = short.uav(uid)
        st.on_telemetry(UavTelemetry(uid, mission.start_s, spec.launch.lat, spec.launch.lon, spec.altitude_m, 90.0,
                                     spec.speed_mps, 1.0, spec.endurance_s, "GUIDED", True, state="SEARCH", seq=1))
    cmds = st.control_step(mission.start_s)
    assert sorted(c.uav_id for c in cmds) == sorted(mission.uavs)
    assert all(c.action == "search" and math.isfinite(c.course_deg) for c in cmds), cmds
    assert st.field.total == pytest.approx(1.0, abs=1e-6)
    X, Y = g.meshgrid()
    dep = short.deployment(mission.deployment)
    cx, cy = short.frame.to_enu(dep.center.lat, dep.center.lon)
    moved = math.hypot((st.field.m * X).sum() / st.field.total - cx, (st.field.m * Y).sum() / st.field.total - cy)
    assert moved > 5.0   # the mass drifted with the fitted current


@pytest.mark.heavy   # the preparation drifts m through the drift period (Valun Bay's in the default suite:
@pytest.mark.parametrize("name", SCENARIOS)   # tests/test_simulate_run.py)
def test_simulate_runs_each_scenario(name, tmp_path, capsys):
    r = sim.main(["--scenario", name, "--mission", "1", "--flow", "truth", "--duration-s", "120", "--json",
                  "--no-tracks", "--cache-dir", str(tmp_path)])
    assert r == 0
    out = json.loads(capsys.readouterr().out)
    sc = load_scenario(name)
    assert out["scenario"] == name and len(out["per_seed"][0]["uavs"]) == len(sc.mission(1).uavs)
    assert all(u["images"] == 40 for u in out["per_seed"][0]["uavs"])   # one every 3 s for 120 s
    assert out["eta_final"] >= 0.0


@pytest.mark.heavy
def test_sixteen_uavs_keep_their_clearance_over_a_simulated_mission(tmp_path):
    """kvarner mission 2: 16 UAVs from one launch site search the same drifted m for 20
    minutes through the live GCS station (HEDAC + the clearance guard) flown as the
    simulator's Dubins vehicles: every pair of searching UAVs stays min_clearance_m apart
    at every control step, and every UAV searched."""
    sc = load_scenario("kvarner")
    assert len(sc.mission(2).uavs) == 16
    prep = sim.prepare(sc, 2, "truth", "estimate", None, tmp_path)
    r = sim.run_seed(prep, "hedac", 1, duration_s=1200.0)
    assert len(r["uavs"]) == 16
    assert r["min_uav_separation_m"] is not None
    print(f"kvarner, 16 UAVs, 20 min: least separation {r['min_uav_separation_m']:.1f} m, eta {r['eta_final']:.3f}, "
          f"step {r['compute_ms_per_step']['step']['median']:.0f} ms median")
    assert r["min_uav_separation_m"] >= sc.hedac.min_clearance_m, r["min_uav_separation_m"]
    assert all(u["search_s"] > 300.0 for u in r["uavs"]), [(u["id"], u["search_s"]) for u in r["uavs"]]
    assert r["eta_final"] > 0.3

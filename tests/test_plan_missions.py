"""``valun plan``: the GCS's IAMSAR patterns as missions a team flies without Valun's agent.

- the ``.plan`` is valid against QGroundControl's published Plan File Format (a JSON
  schema written here from the QGC developer guide, "Plan File Format"), and the QGC WPL
  110 waypoint file holds the same items, with the camera triggers;
- its waypoints are the GCS's pattern (services.gcs.baselines);
- MAVProxy ``wp load`` accepts the waypoint file and ``valun sim-uav`` flies it in AUTO;
- the agent uploads the plan itself and flies it in AUTO (no guided setpoints).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from services.uav_agent import mission_files as mf  # noqa: E402
from shared.scenario import load_scenario  # noqa: E402

REPO = Path(__file__).resolve().parent.parent

SIMPLE_ITEM = {
    "type": "object",
    "required": ["type", "command", "frame", "params", "autoContinue", "doJumpId"],
    "properties": {
        "type": {"const": "SimpleItem"},
        "command": {"type": "integer", "minimum": 0, "maximum": 65535},
        "frame": {"type": "integer", "minimum": 0},
        "params": {"type": "array", "minItems": 7, "maxItems": 7, "items": {"type": ["number", "null"]}},
        "autoContinue": {"type": "boolean"},
        "doJumpId": {"type": "integer", "minimum": 1},
        "AMSLAltAboveTerrain": {"type": ["number", "null"]},
        "Altitude": {"type": "number"},
        "AltitudeMode": {"type": "integer", "minimum": 0, "maximum": 4},
    },
}
PLAN_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "type": "object",
    "required": ["fileType", "version", "groundStation", "mission", "geoFence", "rallyPoints"],
    "properties": {
        "fileType": {"const": "Plan"},
        "version": {"const": 1},
        "groundStation": {"type": "string", "minLength": 1},
        "mission": {
            "type": "object",
            "required": ["version", "firmwareType", "vehicleType", "cruiseSpeed", "hoverSpeed",
                         "plannedHomePosition", "items"],
            "properties": {
                "version": {"const": 2},
                "firmwareType": {"type": "integer"},
                "vehicleType": {"type": "integer"},
                "cruiseSpeed": {"type": "number", "exclusiveMinimum": 0},
                "hoverSpeed": {"type": "number", "exclusiveMinimum": 0},
                "globalPlanAltitudeMode": {"type": "integer"},
                "plannedHomePosition": {"type": "array", "minItems": 3, "maxItems": 3,
                                        "items": {"type": "number"}},
                "items": {"type": "array", "minItems": 1, "items": SIMPLE_ITEM},
            },
        },
        "geoFence": {"type": "object", "required": ["version"],
                     "properties": {"version": {"const": 2}, "circles": {"type": "array"},
                                    "polygons": {"type": "array"}}},
        "rallyPoints": {"type": "object", "required": ["points", "version"],
                        "properties": {"version": {"const": 2}, "points": {"type": "array"}}},
    },
}


def _plan(out: Path, strategy: str, uav: int, *extra: str) -> dict:
    p = subprocess.run([sys.executable, "-m", "valun", "plan", "--scenario", "valun_bay", "--mission", "1",
                        "--strategy", strategy, "--uav", str(uav), "--out", str(out), "--flow", "truth",
                        "--cache-dir", str(out / "cache"), *extra], cwd=REPO, capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def plans(tmp_path_factory):
    out = tmp_path_factory.mktemp("plans")
    return out, _plan(out, "lawnmower", 1), _plan(out, "expanding_square", 2, "--camera", "distance")


def test_plan_files_follow_the_published_formats(plans):
    jsonschema = pytest.importorskip("jsonschema")
    sc = load_scenario()
    _, lawn, square = plans
    for summary, uav, cam_cmd in ((lawn, 1, mf.CMD_IMAGE_START_CAPTURE), (square, 2, mf.CMD_DO_SET_CAM_TRIGG_DIST)):
        doc = json.loads(Path(summary["plan"]).read_text())
        jsonschema.validate(doc, PLAN_SCHEMA)
        launch = sc.uav(uav).launch
        assert doc["mission"]["plannedHomePosition"][:2] == pytest.approx([launch.lat, launch.lon])
        assert doc["mission"]["cruiseSpeed"] == sc.uav(uav).speed_mps
        items = doc["mission"]["items"]
        assert [it["doJumpId"] for it in items] == list(range(1, len(items) + 1))
        cmds = [it["command"] for it in items]
        assert cmds[0] == mf.CMD_NAV_TAKEOFF and items[0]["params"][6] == sc.uav(uav).altitude_m
        assert cmds[1] == mf.CMD_DO_CHANGE_SPEED and items[1]["params"][1] == sc.uav(uav).speed_mps
        assert cmds[2] == cam_cmd and cmds[-1] == mf.CMD_NAV_RETURN_TO_LAUNCH
        if cam_cmd == mf.CMD_IMAGE_START_CAPTURE:
            assert items[2]["params"][1] == sc.camera.interval_s and cmds[-2] == mf.CMD_IMAGE_STOP_CAPTURE
        else:   # one image per speed x interval metres, stopped with distance 0
            assert items[2]["params"][0] == pytest.approx(sc.uav(uav).speed_mps * sc.camera.interval_s)
            assert cmds[-2] == mf.CMD_DO_SET_CAM_TRIGG_DIST and items[-2]["params"][0] == 0.0
        wps = [it for it in items if it["command"] == mf.CMD_NAV_WAYPOINT]
        assert len(wps) == summary["pattern_waypoints"] >= 4
        assert all(it["frame"] == mf.FRAME_GLOBAL_RELATIVE_ALT and it["Altitude"] == sc.uav(uav).altitude_m
                   and it["AltitudeMode"] == 1 for it in wps)
        # the waypoint file: the same items behind the home item
        text = Path(summary["waypoints"]).read_text()
        assert text.splitlines()[0] == "QGC WPL 110" and "\t" in text.splitlines()[1]
        home, wpl = mf.parse_qgc_wpl(text)
        assert home[:2] == pytest.approx((launch.lat, launch.lon))
        assert [(w.command, w.frame) for w in wpl] == [(it["command"], it["frame"]) for it in items]
        assert np.allclose([w.params for w in wpl], [it["params"] for it in items])
        # and the agent reads both the same way
        assert mf.parse_qgc_plan(doc)[1] == wpl
        assert summary["duration_s"] <= sc.uav(uav).endurance_s - sc.uav(uav).reserve_s + 1


def test_plan_waypoints_are_the_gcs_pattern(plans):
    """The lawnmower's waypoints are services.gcs.baselines' pattern for UAV 1, as the GCS
    lays it for both UAVs of mission 1 over the same m, drift-compensated as the GCS flies it."""
    from services.uav_agent.plan import lay_patterns, m_and_drift
    from simulators.mission.run import prepare, station_at_start

    out, lawn, _ = plans
    sc = load_scenario()
    st, _ = station_at_start(prepare(sc, 1, flow="truth", need_potential=False, cache_dir=out / "cache"), "lawnmower")
    m, drift = m_and_drift(st, sc.mission(1).start_s)
    assert lawn["drift_mps"] == pytest.approx(list(drift), abs=1e-4) and np.hypot(*drift) > 0.01   # compensated
    pat = {p.uav_id: p for p in lay_patterns("lawnmower", m, sc, [1, 2], sc.mission(1).start_s, drift)}[1]
    doc = json.loads(Path(lawn["plan"]).read_text())
    pts = [it["params"][4:6] for it in doc["mission"]["items"] if it["command"] == mf.CMD_NAV_WAYPOINT]
    xy = np.array([sc.frame.to_enu(lat, lon) for lat, lon in pts])
    # each planned point is the pattern's waypoint carried by the datum's drift to its
    # planned arrival time: offsets along the drift only, growing along the pass
    n = min(len(xy), len(pat.waypoints))
    r = xy[:n] - pat.waypoints[:n]
    dn = np.asarray(drift) / np.hypot(*drift)
    along, cross = r @ dn, r @ np.array([-dn[1], dn[0]])
    assert np.abs(cross).max() < 0.05 and along[0] >= 0 and np.all(np.diff(along) > 0)
    assert along[-1] <= np.hypot(*drift) * sc.mission(1).duration_s


@pytest.mark.integration
@pytest.mark.heavy
@pytest.mark.timeout(300)
def test_mavproxy_loads_the_plan_and_the_simulator_flies_it(plans, tmp_path):
    from conftest import Proc
    from test_mavproxy_sim import MAVPROXY, MavProxy, Watcher
    from uav_support import clock_env, dist_m, udp_port

    if not MAVPROXY.exists():
        pytest.skip("MAVProxy is not installed (pyproject `test` extra)")
    sc = load_scenario()
    _, lawn, _ = plans
    _, items = mf.parse_qgc_wpl(Path(lawn["waypoints"]).read_text())
    first_wp = next(k for k, it in enumerate(items, start=1) if it.command == mf.CMD_NAV_WAYPOINT)
    port, out_port = udp_port(), udp_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("VALUN_ZENOH")}
    env.update(PYTHONUNBUFFERED="1", MAVLINK20="1", VALUN_CLOCK=clock_env(25.0))
    sim = Proc(["sim-uav", "--id", "1", "--mavlink", f"udpout:127.0.0.1:{port}", "--image-dir", str(tmp_path / "img"),
                "--render-w-px", "64"], env, tmp_path / "sim.log")
    sim.wait_for("valun sim-uav ready", 30)
    watch = Watcher(out_port)
    mp = MavProxy(f"udpin:127.0.0.1:{port}", f"udpout:127.0.0.1:{out_port}", tmp_path)
    try:
        mp.wait_line("online system 1", 60)
        n0 = len(mp.lines)
        mp.send(f"wp load {lawn['waypoints']}")
        mp.wait_line(f"Sent all {len(items) + 1} waypoints", 30, n0)
        mp.wait_line("MISSION_ACK: TYPE_MISSION: ACCEPTED", 20, n0)
        mp.send("mode guided")
        watch.wait(lambda w: w.mode() == 4, 20, "GUIDED")
        mp.send("arm throttle")
        watch.wait(lambda w: w.armed(), 20, "armed")
        mp.send("mode auto")                 # the mission's take-off item lifts it off
        watch.wait(lambda w: w.mode() == 3, 20, "AUTO")
        watch.wait(lambda w: w.pos()[2] > 70.0, 60, "the take-off item")
        want = [first_wp, first_wp + 1, first_wp + 2]
        watch.wait(lambda w: set(want) <= set(w.reached), 150, f"pattern waypoints {want}")
        lat, lon = items[first_wp + 2 - 1].lat, items[first_wp + 2 - 1].lon
        assert dist_m(*watch.pos()[:2], lat, lon) < 100.0
        assert watch.images >= 3
    finally:
        mp.close()
        watch.close()
        sim.stop()
    log = sim.log_path.read_text()
    assert f"mission of {len(items) + 1} items received" in log and "mission: camera every 3 s" in log


@pytest.mark.integration
@pytest.mark.heavy
@pytest.mark.timeout(300)
def test_agent_uploads_the_plan_and_flies_it_in_auto(plans, services, router, tmp_path):
    from uav_support import CommandStream, Gcs, start_pair

    _, lawn, _ = plans
    _, items = mf.parse_qgc_wpl(Path(lawn["waypoints"]).read_text())
    first_wp = next(k for k, it in enumerate(items, start=1) if it.command == mf.CMD_NAV_WAYPOINT)
    gcs = Gcs(router)
    sim, agent, clock = start_pair(services, tmp_path, 25.0, agent_args=["--mission-file", lawn["plan"]])
    stream = CommandStream(gcs, clock)      # the GCS's go: the agent launches on its order only
    try:
        gcs.wait(lambda t: t.mode == "AUTO" and t.state == "MISSION", 90, "AUTO mission")
        sim.wait_for(f"mission item {first_wp + 1} reached", 120)
        t = gcs.last()
        assert t.mode == "AUTO" and t.armed
    finally:
        stream.stop()
        agent.stop()
        sim.stop()
        gcs.close()
    alog, slog = agent.log_path.read_text(), sim.log_path.read_text()
    assert f"mission of {len(items) + 1} items uploaded" in alog
    assert "vehicle parameter FS_GCS_ENABLE = 1" in alog and "param FS_GCS_ENABLE = 1" in slog
    assert "reposition" not in slog


def test_plan_from_a_flows_file_uses_the_gcs_station(plans, tmp_path):
    """``--flows``: m drifted by the GCS's station core through a flows.nc (written by the
    writer the demo uses) lands where ``valun simulate``'s preparation puts it from the
    same currents (both without leeway)."""
    from services.flow_fit.cf import write_flows_netcdf
    from services.gcs.hedac import m_centroid
    from shared.messages import FlowField
    from simulators.mission.run import prepare, station_at_start

    out, _, _ = plans
    sc = load_scenario()
    bare = prepare(sc, 1, flow="truth", leeway="none", need_potential=False, cache_dir=out / "cache")
    flows = [FlowField(w.t_valid_s, w.grid, w.u_mps, w.v_mps, D_m2s=w.D_m2s, window=k + 1)
             for k, w in enumerate(bare.windows)]
    write_flows_netcdf(tmp_path / "flows.nc", sc, flows)
    p = subprocess.run([sys.executable, "-m", "valun", "plan", "--mission", "1", "--strategy", "lawnmower",
                        "--uav", "1", "--out", str(tmp_path), "--flows", str(tmp_path / "flows.nc")], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["m_from"].startswith("GCS station on ") and summary["pattern_waypoints"] >= 4
    from services.uav_agent.plan import station_from_flows

    st_gcs, _ = station_from_flows(sc, 1, tmp_path / "flows.nc", (0.0, 0.0))
    m_gcs = st_gcs.field.m
    m_sim = station_at_start(bare, "lawnmower")[0].field.m
    c_gcs, c_sim = np.array(m_centroid(m_gcs, sc.grid)), np.array(m_centroid(m_sim, sc.grid))
    assert np.hypot(*(c_gcs - c_sim)) < 30.0, (c_gcs, c_sim)

"""GCS station core on the Valun Bay grid: flow swap, captures, lost UAVs, checkpoint/restore."""
from __future__ import annotations

import math

import numpy as np
import pytest

from services.gcs.checkpoint import CaptureJournal, load_checkpoint, resume, save_checkpoint
from services.gcs.station import Station, StationConfig
from shared.camera import nadir_quaternion
from shared.messages import FlowField, GridSpec, ImageCapture, OperatorAction, UavTelemetry


def make_station(scenario, potential):
    return Station(scenario, StationConfig(1, "hedac"), potential)


def flow_msg(scenario, t, u=0.05, v=-0.03, D=1.5):
    g = scenario.flow_grid
    return FlowField(t, GridSpec(g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny),
                     np.full(g.shape, u, np.float32), np.full(g.shape, v, np.float32), D_m2s=D)


def telemetry(scenario, uid, x, y, t, heading=0.0, remaining=1200.0):
    lat, lon = scenario.frame.to_latlon(x, y)
    return UavTelemetry(uid, t, lat, lon, 75.0, heading, 8.0, 0.8, remaining, "GUIDED", True)


def capture(scenario, uid, idx, x, y, t, heading=0.0, success=True, q=None):
    lat, lon = scenario.frame.to_latlon(x, y)
    q = nadir_quaternion(heading) if q is None else q
    return ImageCapture(uid, f"{uid}-{idx}", idx, t, lat, lon, 75.0, q, heading, success)


def test_station_flow_captures_and_commands(scenario, potential):
    st = make_station(scenario, potential)
    mis = scenario.mission(1)
    c = st.deployment.center
    cx, cy = scenario.frame.to_enu(c.lat, c.lon)
    assert st.on_flow(flow_msg(scenario, st.deployment.time_s))
    st.advance(mis.start_s)
    assert st.field.eta == pytest.approx(0.0, abs=1e-9)
    # the m centroid drifted with the (interpolated) flow
    X, Y = scenario.grid.meshgrid()
    mx = (st.field.m * X).sum() / st.field.total
    assert mx - cx == pytest.approx(0.05 * (mis.start_s - st.deployment.time_s), rel=0.2)
    st.on_telemetry(telemetry(scenario, 1, mx, cy - 200, mis.start_s))
    st.on_telemetry(telemetry(scenario, 2, mx + 300, cy - 200, mis.start_s))
    cmds = st.control_step(mis.start_s + 3)
    assert sorted(c.uav_id for c in cmds) == [1, 2]
    assert all(c.action == "search" and c.speed_mps == 8.0 and math.isfinite(c.waypoint_lat) for c in cmds)
    # a capture over the mass removes r of what it covers, once
    cap = capture(scenario, 1, 1, mx, (st.field.m * Y).sum() / st.field.total, mis.start_s + 3)
    assert st.on_capture(cap)
    eta1 = st.field.eta
    assert eta1 > 0
    assert not st.on_capture(cap)                  # duplicate
    assert st.field.eta == eta1
    assert not st.on_capture(capture(scenario, 1, 2, mx, cy, mis.start_s + 6, success=False))
    assert st.field.eta == eta1
    # a level (non-nadir) attitude falls back to the nadir footprint, counted
    assert st.on_capture(capture(scenario, 1, 3, mx, cy, mis.start_s + 9, q=np.array([1.0, 0, 0, 0])))
    assert st.counters["capture_attitude_fallback"] == 1
    eta1 = st.field.eta
    snap = st.snapshot(mis.start_s + 6)
    assert snap.m.sum() == pytest.approx(st.field.total, rel=1e-5)
    assert snap.eta == pytest.approx(eta1) and snap.captures_applied == 2


def test_lost_uav_and_operator_actions(scenario, potential):
    st = make_station(scenario, potential)
    t = scenario.mission(1).start_s
    st.advance(t)
    for uid in (1, 2):
        st.on_telemetry(telemetry(scenario, uid, -1500.0 + 300 * uid, -1400.0, t))
    st.on_alive(1, False)
    cmds = st.control_step(t + 3)
    assert [c.uav_id for c in cmds] == [2]
    ack = st.on_action(OperatorAction("a1", "send_home", "2"), t + 3)
    assert ack.ok and ack.by == "gcs"
    cmds = st.control_step(t + 6)
    assert cmds[0].action == "return"
    assert not st.on_action(OperatorAction("a2", "send_home", "9"), t).ok
    assert not st.on_action(OperatorAction("a3", "dance"), t).ok
    # bad telemetry is refused and counted
    bad = telemetry(scenario, 2, 0, 0, t)
    bad.lat = float("nan")
    assert not st.on_telemetry(bad)
    assert st.counters["bad_telemetry"] == 1


def test_stale_flow_grows_D(scenario, potential):
    st = make_station(scenario, potential)
    t0 = scenario.mission(1).start_s
    st.on_flow(flow_msg(scenario, t0, D=1.0))
    assert st.effective_D(t0 + 300) == pytest.approx(1.0)
    assert st.effective_D(t0 + 1800) == pytest.approx(6.0)   # 2 D (t - t_valid) / T_u past T_u
    assert st.effective_D(t0 + 1e6) == pytest.approx(scenario.flow.D_max_m2s)


def test_checkpoint_restore_and_journal_replay(tmp_path, scenario, potential):
    st = make_station(scenario, potential)
    t = scenario.mission(1).start_s
    st.on_flow(flow_msg(scenario, st.deployment.time_s))
    st.advance(t)
    c = st.deployment.center
    cx, cy = scenario.frame.to_enu(c.lat, c.lon)
    journal = CaptureJournal(tmp_path)
    caps = [capture(scenario, 1, k, cx + 200 + 24 * k, cy, t + 3 * k, heading=90.0) for k in range(6)]
    for cap in caps[:3]:
        journal.append(cap)
        st.on_capture(cap)
    st.on_telemetry(telemetry(scenario, 1, cx, cy, t))
    save_checkpoint(tmp_path, *st.checkpoint_parts())
    # after the checkpoint: more captures journalled and applied, then a "crash"
    for cap in caps[3:]:
        journal.append(cap)
        st.on_capture(cap)
    journal.close()
    with open(tmp_path / "captures.jsonl", "a") as f:
        f.write('{"torn": ')   # a half-written last line
    st2 = make_station(scenario, potential)
    out = resume(st2, tmp_path)
    assert out == {"restored": 1, "reapplied": 3, "flows_retaken": 0}
    assert st2.applied == st.applied
    assert np.allclose(st2.field.m, st.field.m, rtol=0, atol=1e-15)
    assert st2.field.eta == pytest.approx(st.field.eta, abs=1e-12)
    assert st2.uavs[1].x_m == pytest.approx(cx)
    # the restored station goes on like the original
    st.advance(t + 60)
    st2.advance(t + 60)
    assert np.allclose(st2.field.m, st.field.m, atol=1e-15)


def test_corrupt_checkpoint_is_ignored(tmp_path, scenario):
    (tmp_path / "gcs-checkpoint.npz").write_bytes(b"not a zip")
    assert load_checkpoint(tmp_path, scenario.grid) is None


@pytest.mark.parametrize("strategy", ["lawnmower", "expanding_square"])
def test_live_pattern_strategies_command_the_pattern(scenario, potential, strategy):
    """The IAMSAR baselines run in the live station too: no command before the search,
    then the pattern laid over the probability area, flown leg by leg."""
    st = Station(scenario, StationConfig(1, strategy), potential)
    mission = scenario.mission(1)
    hx, hy = scenario.frame.to_enu(scenario.land_unit.lat, scenario.land_unit.lon)
    st.on_telemetry(telemetry(scenario, 1, hx, hy, mission.start_s - 10))
    assert st.control_step(mission.start_s - 3) == []          # UAVs wait for the search start
    st.on_telemetry(telemetry(scenario, 1, hx, hy, mission.start_s))
    (cmd,) = st.control_step(mission.start_s)
    assert cmd.action == "search" and cmd.speed_mps == pytest.approx(8.0)
    wx, wy = scenario.frame.to_enu(cmd.waypoint_lat, cmd.waypoint_lon)
    cx, cy = scenario.frame.to_enu(st.deployment.center.lat, st.deployment.center.lon)
    assert math.hypot(wx - cx, wy - cy) < 1500.0                # the pattern lies over the area
    # the commanded course points at the waypoint
    want = math.degrees(math.atan2(wx - hx, wy - hy)) % 360
    assert abs((cmd.course_deg - want + 180) % 360 - 180) < 1.0

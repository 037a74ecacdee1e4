"""Pure cores of the UAV simulator and agent: vehicle kinematics, battery, modes and
failsafes, camera timing, guidance and geofence, mission state machine, journal."""
from __future__ import annotations

import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from services.uav_agent.guidance import Fence, GuidanceConfig, guide, position_fallback, velocity_setpoint  # noqa: E402
from services.uav_agent.journal import DeliveryQueue, Journal  # noqa: E402
from shared.mavlink import Rate, TlogWriter  # noqa: E402
from services.uav_agent.statemachine import AgentConfig, MissionStateMachine, Observation, State  # noqa: E402
from shared.geo import LocalFrame  # noqa: E402
from shared.messages import ImageCapture, UavCommand, UavTelemetry  # noqa: E402
from simulators.uav.vehicle import (PARAMS, CameraTimer, GpsNoise, MissionItem, OutageSchedule, Vehicle,  # noqa: E402
                                    VehicleParams)

T0 = 1_749_032_400.0


def flying(alt=75.0, **kw) -> Vehicle:
    v = Vehicle(VehicleParams(**kw), 0.0, 0.0, T0)
    assert v.set_mode("GUIDED")[0] and v.arm()[0] and v.takeoff(alt)[0]
    t = T0
    while v.s.alt_m < alt - 0.2:
        t += 1.0
        v.step_to(t)
        v.heard_command_link(t)
    return v


def fly(v: Vehicle, dt_total: float, every: float = 0.2, target=None) -> list:
    """Step ``dt_total`` s, re-sending ``target()`` every ``every`` s; returns states."""
    out, t = [], v.s.t_s
    for _ in range(int(round(dt_total / every))):
        if target is not None:
            target()
        v.heard_command_link(t)
        t += every
        v.step_to(t)
        out.append((v.s.t_s, v.s.x_m, v.s.y_m, v.s.alt_m, v.s.ve_mps, v.s.vn_mps, v.s.heading_deg))
    return out


# ------------------------------------------------------------------------ vehicle ------
def test_takeoff_climb_rate_and_arming_rules():
    v = Vehicle(VehicleParams(), 0.0, 0.0, T0)
    assert not v.takeoff(75)[0]                       # not GUIDED, not armed
    assert v.set_mode("GUIDED")[0]
    assert not v.takeoff(75)[0]                       # not armed
    assert not v.set_velocity_target(1, 0, 0)[0]      # not flying
    assert v.arm()[0] and v.takeoff(75)[0]
    v.step_to(T0 + 10)
    assert 0 < v.s.alt_m <= 3.0 * 10 and v.s.vu_mps <= 3.0 + 1e-9
    assert v.set_mode("GUIDED")[0] and v.target_kind == "takeoff"   # a re-sent mode keeps the take-off
    v.step_to(T0 + 40)
    assert abs(v.s.alt_m - 75) < 0.5 and not v.disarm()[0]   # no disarm in the air
    assert abs(v.s.x_m) < 1e-6 and abs(v.s.y_m) < 1e-6


def test_velocity_target_speed_accel_yaw_limits_and_expiry():
    v = flying()
    states = fly(v, 20.0, target=lambda: v.set_velocity_target(8.0, 0.0, 0.0, yaw_deg=90.0))
    speeds = np.hypot([s[4] for s in states], [s[5] for s in states])
    acc = np.diff(speeds) / 0.2
    assert acc.max() <= 2.5 + 1e-4 and abs(speeds[-1] - 8.0) < 1e-6
    assert abs(states[-1][6] - 90.0) < 1e-6
    # a faster command is capped; yaw turns at no more than 60 deg/s
    states = fly(v, 10.0, target=lambda: v.set_velocity_target(0.0, -25.0, 0.0, yaw_deg=180.0))
    assert max(np.hypot(s[4], s[5]) for s in states) <= 15.0 + 1e-6
    hd = np.array([s[6] for s in states])
    assert np.max(np.abs((np.diff(hd) + 180) % 360 - 180)) <= 60 * 0.2 + 1e-3
    assert abs(states[-1][6] - 180.0) < 1e-6
    # no new target: the velocity target expires after 3 s and the vehicle holds
    t_last = v.s.t_s
    states = fly(v, 20.0)
    moving = [s for s in states if math.hypot(s[4], s[5]) > 14.9]
    assert moving and max(s[0] for s in moving) <= t_last + 3.0 + 0.05
    assert "velocity_target_expired" in v.pop_events()
    assert math.hypot(v.s.ve_mps, v.s.vn_mps) < 0.05
    x, y = v.s.x_m, v.s.y_m
    fly(v, 10.0)
    assert math.hypot(v.s.x_m - x, v.s.y_m - y) < 0.1


def test_position_target_and_rtl_lands_at_home():
    v = flying()
    v.set_position_target(300.0, 400.0, 60.0)
    fly(v, 120.0)
    assert math.hypot(v.s.x_m - 300, v.s.y_m - 400) < 0.5 and abs(v.s.alt_m - 60) < 0.2
    assert v.set_mode("RTL")[0]
    fly(v, 150.0, every=1.0)
    assert not v.s.armed and v.s.on_ground and "landed" in v.pop_events()
    assert math.hypot(v.s.x_m, v.s.y_m) < 2.0


def test_battery_endurance_and_failsafes():
    v = flying(endurance_s=1500.0)
    f0 = v.s.battery_frac
    fly(v, 150.0, every=1.0, target=lambda: v.set_velocity_target(8.0, 0.0, 0.0))
    per_s = (f0 - v.s.battery_frac) / 150.0
    assert abs(1 / per_s - 1500.0) < 40.0            # ~25 min at cruise speed
    # hover costs less than cruise
    f1 = v.s.battery_frac
    fly(v, 100.0, every=1.0)
    assert (f1 - v.s.battery_frac) / 100.0 < per_s
    # low battery: RTL on its own
    v.s.battery_frac = 0.101
    fly(v, 20.0, every=1.0)
    assert v.s.mode == "RTL" and "failsafe_battery_rtl" in v.pop_events()
    # GCS failsafe, as ArduCopter: off by default (FS_GCS_ENABLE 0) ...
    off = flying(failsafe_link_s=5.0)
    off.set_velocity_target(0, 8, 0)
    off.step_to(off.s.t_s + 30.0)
    assert off.s.mode == "GUIDED" and not any(e.startswith("failsafe") for e in off.pop_events())
    # ... and with FS_GCS_ENABLE = 1: RTL after FS_GCS_TIMEOUT without the GCS's heartbeat
    w = flying(failsafe_link_s=5.0)
    assert w.set_param("FS_GCS_ENABLE", 1)[0] and w.get_param("FS_GCS_TIMEOUT") == 5.0
    w.set_velocity_target(0, 8, 0)
    w.step_to(w.s.t_s + 4.0)
    assert w.s.mode == "GUIDED"
    w.step_to(w.s.t_s + 2.0)
    assert w.s.mode == "RTL" and "failsafe_link_rtl" in w.pop_events()
    # no GCS ever heard: no GCS failsafe, whatever FS_GCS_ENABLE says
    n = Vehicle(VehicleParams(fs_gcs_enable=1), 0.0, 0.0, T0)
    assert n.set_mode("GUIDED")[0] and n.arm()[0] and n.takeoff(20.0)[0]
    n.step_to(T0 + 60.0)
    assert n.s.mode == "GUIDED" and n.s.alt_m > 19.0
    # FS_GCS_ENABLE 5: LAND instead
    la = flying(fs_gcs_enable=5, failsafe_link_s=3.0)
    la.step_to(la.s.t_s + 4.0)
    assert la.s.mode == "LAND" and "failsafe_link_land" in la.pop_events()
    # the low-battery failsafe by voltage (BATT_LOW_VOLT, resting pack voltage) and its action
    bv = flying()
    assert bv.set_param("BATT_LOW_MAH", 0)[0] and bv.set_param("BATT_CRT_MAH", 0)[0]
    assert bv.set_param("BATT_LOW_VOLT", 21.6)[0] and bv.set_param("BATT_FS_LOW_ACT", 1)[0]
    bv.s.battery_frac = 0.16          # 6 x (3.5 + 0.65 x 0.16) = 21.62 V
    fly(bv, 5.0, every=1.0)
    assert bv.s.mode == "GUIDED"
    bv.s.battery_frac = 0.14          # 21.55 V
    fly(bv, 2.0, every=1.0)
    assert bv.s.mode == "LAND" and "failsafe_battery_land" in bv.pop_events()


def test_parameters_units_and_ranges():
    """The ArduCopter subset in its documented units: RTL_ALT and WPNAV_* in cm and cm/s,
    FS_GCS_TIMEOUT in s, BATT_*_MAH in mAh; refused out of range or unknown."""
    v = Vehicle(VehicleParams(), 0.0, 0.0, T0)
    names = [d.name for d in PARAMS]
    for n in ("FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "RTL_ALT", "WPNAV_SPEED", "BATT_LOW_VOLT", "BATT_FS_LOW_ACT"):
        assert n in names
    assert v.get_param("FS_GCS_ENABLE") == 0
    assert v.get_param("RTL_ALT") == 3000.0 and v.get_param("WPNAV_SPEED") == 1000.0
    assert v.set_param("RTL_ALT", 4500)[0] and v.p.rtl_alt_m == 45.0
    assert v.set_param("WPNAV_SPEED", 650)[0] and v.p.guided_speed_mps == 6.5
    assert v.set_param("BATT_LOW_MAH", 3060)[0] and abs(v.p.low_battery_frac - 0.2) < 1e-9
    assert v.get_param("BATT_LOW_MAH") == 3060.0
    assert not v.set_param("FS_GCS_TIMEOUT", 1.0)[0] and v.get_param("FS_GCS_TIMEOUT") == 5.0
    assert not v.set_param("NO_SUCH_PARAM", 1)[0]
    assert not v.set_param("SYSID_THISMAV", 3)[0]
    # the vehicle obeys them: RTL climbs to RTL_ALT, guided targets at WPNAV_SPEED
    w = flying(alt=20.0)
    assert w.set_param("RTL_ALT", 4000)[0] and w.set_param("WPNAV_SPEED", 500)[0]
    w.set_position_target(400.0, 0.0, 20.0)
    fly(w, 40.0, every=1.0)
    assert 4.5 < w.s.ground_speed_mps <= 5.01
    w.set_mode("RTL")
    top = max(st[3] for st in fly(w, 60.0, every=1.0))
    assert 39.0 < top < 42.0


def test_auto_mission_items():
    """AUTO flies take-off, waypoints at WPNAV_SPEED / DO_CHANGE_SPEED, camera items and
    RTL, reporting each item reached."""
    v = Vehicle(VehicleParams(), 0.0, 0.0, T0)
    items = [MissionItem(0, 16, has_position=False), MissionItem(1, 22, alt_m=30.0),
             MissionItem(2, 2000, (0.0, 2.0, 0.0, 0.0), has_position=False),
             MissionItem(3, 16, x_m=300.0, y_m=0.0, alt_m=30.0), MissionItem(4, 178, (0.0, 5.0, 0.0, 0.0)),
             MissionItem(5, 16, x_m=300.0, y_m=300.0, alt_m=30.0), MissionItem(6, 2001, has_position=False),
             MissionItem(7, 20, has_position=False)]
    assert not v.set_mode("AUTO")[0]                   # no mission yet
    v.set_mission(items)
    assert v.set_mode("GUIDED")[0] and v.arm()[0] and v.set_mode("AUTO")[0]
    events, speeds = [], {}
    t = T0
    while v.s.armed and t < T0 + 600:
        t += 0.5
        v.step_to(t)
        events += v.pop_events()
        speeds.setdefault(v.mission_seq, []).append(v.s.ground_speed_mps)
    assert not v.s.armed and math.hypot(v.s.x_m, v.s.y_m) < 2.0 and v.s.mode == "AUTO"
    reached = [int(e.split(":")[1]) for e in events if e.startswith("mission_item_reached:")]
    assert reached[:3] == [1, 3, 5]
    assert "camera_start:2:0" in events and "camera_stop" in events
    assert 9.5 < max(speeds[3]) <= 10.01 and 4.5 < max(speeds[5]) <= 5.01   # WPNAV_SPEED, then 5 m/s
    # AUTO from the ground without a take-off first: refused
    w = Vehicle(VehicleParams(), 0.0, 0.0, T0)
    w.set_mission([items[0], items[3]])
    assert w.set_mode("GUIDED")[0] and w.arm()[0] and not w.set_mode("AUTO")[0]


def test_camera_timer_gps_noise_and_outages():
    cam = CameraTimer()
    assert cam.start(T0, 3.0)[0]
    times = []
    while cam.next_s <= T0 + 30:
        times.append(cam.take())
    assert [t for t, _ in times] == [T0 + 3 * k for k in range(11)] and [i for _, i in times] == list(range(11))
    cam.stop()
    assert not cam.capturing
    cam.start(T0 + 100, 2.0, total=2)
    assert [cam.take()[1], cam.take()[1]] == [11, 12] and not cam.capturing
    g = GpsNoise(3.0, tau_s=5.0, seed=1)
    e = np.array([g.step(1.0) for _ in range(4000)])
    assert np.allclose(e.std(axis=0), 3.0, rtol=0.15)
    assert OutageSchedule.parse("60:30") == (60.0, 30.0)
    with pytest.raises(ValueError):
        OutageSchedule.parse("60")
    sch = OutageSchedule(T0, [(60.0, 30.0)])
    assert not sch.active(T0 + 59.9) and sch.active(T0 + 60) and not sch.active(T0 + 90)


# ----------------------------------------------------------------------- guidance ------
FRAME = LocalFrame(44.936, 14.365)
FENCE = Fence(-1000.0, -1000.0, 1000.0, 1000.0, 50.0)


def cmd(action="search", course=90.0, speed=8.0, **kw) -> UavCommand:
    return UavCommand(1, T0, 1, action, course, speed, 75.0, **kw)


def test_velocity_setpoint_and_geofence_stop_the_uav_inside():
    sp = velocity_setpoint(cmd(course=30.0), 0.0, 0.0, 70.0, FENCE, GuidanceConfig())
    assert sp.kind == "velocity" and sp.yaw_deg == 30.0
    assert abs(sp.ve_mps - 8 * math.sin(math.radians(30))) < 1e-9 and abs(sp.vn_mps - 8 * math.cos(math.radians(30))) < 1e-9
    assert 0 < sp.vu_mps <= 2.5
    # fly a vehicle at the fence with the guidance in the loop
    v = flying()
    for _ in range(600):
        s = v.s
        sp = guide(cmd(course=90.0, speed=12.0), True, "hold", s.x_m, s.y_m, s.alt_m, s.heading_deg, None, FRAME,
                   FENCE, GuidanceConfig())
        v.set_velocity_target(sp.ve_mps, sp.vn_mps, sp.vu_mps, sp.yaw_deg)
        v.step_to(s.t_s + 0.2)
        v.heard_command_link(v.s.t_s)
        assert v.s.x_m <= FENCE.x_max
    assert FENCE.x_max - FENCE.margin_m - 5.0 <= v.s.x_m <= FENCE.x_max - FENCE.margin_m + 5.0
    # beyond the edge the guidance pushes back in
    ve, _ = FENCE.limit_velocity(1010.0, 0.0, 5.0, 0.0)
    assert ve < 0


def test_position_fallback_hold_and_continue():
    lat, lon = FRAME.to_latlon(200.0, 300.0)
    c = cmd(waypoint_lat=lat, waypoint_lon=lon)
    sp = position_fallback(c, 0.0, 0.0, FRAME, FENCE, GuidanceConfig())
    assert sp.kind == "position" and abs(sp.x_m - 200) < 1e-6 and abs(sp.y_m - 300) < 1e-6 and sp.alt_m == 75.0
    # outside the fence the waypoint is pulled inside
    lat2, lon2 = FRAME.to_latlon(5000.0, 0.0)
    sp = position_fallback(cmd(waypoint_lat=lat2, waypoint_lon=lon2), 0, 0, FRAME, FENCE, GuidanceConfig())
    assert sp.x_m == FENCE.x_max - FENCE.margin_m
    # GCS silent: hold where holding began, or continue to the last look-ahead waypoint
    sp = guide(c, False, "hold", 10.0, 20.0, 75.0, 45.0, (5.0, 6.0), FRAME, FENCE, GuidanceConfig())
    assert sp.kind == "position" and (sp.x_m, sp.y_m) == (5.0, 6.0)
    sp = guide(c, False, "continue", 10.0, 20.0, 75.0, 45.0, (5.0, 6.0), FRAME, FENCE, GuidanceConfig())
    assert sp.kind == "position" and abs(sp.x_m - 200) < 1e-6
    # without a waypoint, "continue" dead-reckons the last course from where it began
    sp = guide(cmd(course=0.0), False, "continue", 10.0, 20.0, 75.0, 0.0, (5.0, 6.0), FRAME, FENCE, GuidanceConfig())
    assert abs(sp.x_m - 5.0) < 1e-9 and abs(sp.y_m - (6.0 + 8.0 * 6.0)) < 1e-9
    # a fresh hold command holds; a fresh search command flies
    assert guide(cmd("hold"), True, "continue", 1, 2, 75, 0, (1, 2), FRAME, FENCE, GuidanceConfig()).kind == "position"
    assert guide(c, True, "hold", 1, 2, 75, 0, None, FRAME, FENCE, GuidanceConfig()).kind == "velocity"


# -------------------------------------------------------------------- state machine ----
def obs(t, **kw) -> Observation:
    base = dict(t_s=t, vehicle_seen=True, gps_ok=True, armed=False, mode="STABILIZE", alt_m=0.0,
                battery_remaining_s=1500.0, dist_home_m=0.0, camera_on=False, gcs_alive=True,
                command=UavCommand(1, t, 1, "search", 0.0, 8.0, 75.0), command_age_s=0.0)
    base.update(kw)
    return Observation(**base)


def test_state_machine_mission_sequence_and_safety():
    sm = MissionStateMachine(AgentConfig(retry_s=3.0))
    assert sm.update(obs(0, vehicle_seen=False)) == [] and sm.state == State.WAIT_VEHICLE
    # no launch before the GCS orders the search
    waiting = MissionStateMachine(AgentConfig(retry_s=3.0))
    assert waiting.update(obs(0, command=None)) == [] and waiting.state == State.PREFLIGHT
    assert waiting.update(obs(1, command=UavCommand(1, 1, 1, "hold"))) == [] and waiting.state == State.PREFLIGHT
    assert [a.mode for a in sm.update(obs(1))] == ["GUIDED"] and sm.state == State.PREFLIGHT
    assert sm.update(obs(2)) == []                                   # retry only after 3 s
    assert [a.mode for a in sm.update(obs(4.5))] == ["GUIDED"]
    assert [a.kind for a in sm.update(obs(5, mode="GUIDED"))] == ["arm"] and sm.state == State.ARMING
    acts = sm.update(obs(6, mode="GUIDED", armed=True))
    assert [(a.kind, a.value) for a in acts] == [("takeoff", 75.0)] and sm.state == State.TAKEOFF
    assert sm.update(obs(20, mode="GUIDED", armed=True, alt_m=40)) == []
    acts = sm.update(obs(30, mode="GUIDED", armed=True, alt_m=74))
    assert [(a.kind, a.value) for a in acts] == [("camera_start", 3.0)] and sm.state == State.CAMERA
    fly = dict(mode="GUIDED", armed=True, alt_m=75, camera_on=True)
    c = cmd()
    sm.update(obs(31, command=c, command_age_s=1, **fly))
    assert sm.state == State.MISSION and sm.controls_vehicle
    # GCS silent -> GCS_LOST; back -> MISSION
    sm.update(obs(32, command=c, command_age_s=11, **fly))
    assert sm.state == State.GCS_LOST
    sm.update(obs(33, command=c, command_age_s=1, gcs_alive=False, **fly))
    assert sm.state == State.GCS_LOST
    sm.update(obs(34, command=c, command_age_s=1, **fly))
    assert sm.state == State.MISSION
    # battery: the way home plus the reserve
    acts = sm.update(obs(35, command=c, command_age_s=1, dist_home_m=1000, battery_remaining_s=100 + 50 + 120 - 1, **fly))
    assert sm.state == State.RETURN and sm.reason == "battery"
    assert {(a.kind, a.mode) for a in acts} == {("set_mode", "RTL"), ("camera_stop", "")}
    sm.update(obs(36, mode="RTL", armed=True, alt_m=60))
    sm.update(obs(200, mode="RTL", armed=False, alt_m=0))
    assert sm.state == State.LANDED and sm.reason == "battery"


def test_state_machine_respects_vehicle_failsafe_and_gcs_orders():
    fly = dict(mode="GUIDED", armed=True, alt_m=75, camera_on=True)
    sm = MissionStateMachine(AgentConfig(), state=State.MISSION)
    assert [a.kind for a in sm.update(obs(1, **dict(fly, mode="RTL")))] == ["camera_stop"]
    assert sm.state == State.RETURN and "vehicle switched to RTL" in sm.reason
    assert sm.update(obs(2, **dict(fly, mode="RTL"), command=cmd("resume"), command_age_s=0)) == []
    assert sm.state == State.RETURN                      # a vehicle failsafe is not taken back
    sm = MissionStateMachine(AgentConfig(), state=State.MISSION)
    sm.update(obs(1, **fly, command=cmd("return"), command_age_s=0))
    assert sm.state == State.RETURN and sm.reason == "GCS return order"
    acts = sm.update(obs(2, **dict(fly, mode="RTL"), command=cmd("resume"), command_age_s=0))
    assert sm.state == State.CAMERA and [a.mode for a in acts] == ["GUIDED"]
    sm = MissionStateMachine(AgentConfig(), state=State.MISSION)
    sm.update(obs(1, **fly, command=cmd(), command_age_s=0, operator_home=True))
    assert sm.state == State.RETURN and sm.reason == "operator send_home"
    sm = MissionStateMachine(AgentConfig(), state=State.MISSION)
    sm.update(obs(1, **fly, command=cmd(), command_age_s=0, outside_fence=True))
    assert sm.state == State.RETURN and sm.reason == "geofence breach"
    sm = MissionStateMachine(AgentConfig(), state=State.MISSION)
    sm.update(obs(1, **dict(fly, mode="LOITER"), command=cmd(), command_age_s=0))
    assert sm.state == State.PAUSED and not sm.controls_vehicle


def test_state_machine_auto_mission_mode():
    """flight_mode AUTO: the launch waits for the vehicle set-up (parameters, mission
    upload); after take-off and camera the agent switches to AUTO and streams nothing;
    a silent GCS changes nothing; the safety rules still apply."""
    sm = MissionStateMachine(AgentConfig(flight_mode="AUTO"))
    sm.update(obs(1, vehicle_ready=False))
    assert sm.state == State.PREFLIGHT
    assert sm.update(obs(2, vehicle_ready=False)) == [] and sm.state == State.PREFLIGHT
    assert [a.mode for a in sm.update(obs(3))] == ["GUIDED"]
    sm.state = State.CAMERA
    acts = sm.update(obs(4, mode="GUIDED", armed=True, alt_m=75, camera_on=True))
    assert [(a.kind, a.mode) for a in acts] == [("set_mode", "AUTO")] and sm.controls_vehicle
    sm.update(obs(5, mode="AUTO", armed=True, alt_m=75, camera_on=True))
    assert sm.state == State.MISSION and not sm.controls_vehicle
    sm.update(obs(40, mode="AUTO", armed=True, alt_m=75, camera_on=True, gcs_alive=False, command_age_s=60))
    assert sm.state == State.MISSION
    sm.update(obs(41, mode="LOITER", armed=True, alt_m=75, camera_on=True))
    assert sm.state == State.PAUSED
    sm.update(obs(42, mode="AUTO", armed=True, alt_m=75, camera_on=True))
    assert sm.state == State.MISSION
    acts = sm.update(obs(43, mode="AUTO", armed=True, alt_m=75, camera_on=True, operator_home=True))
    assert sm.state == State.RETURN and ("set_mode", "RTL") in [(a.kind, a.mode) for a in acts]


def test_mission_upload_protocol_and_files():
    from services.uav_agent import mission_files as mf
    from services.uav_agent.mission_upload import MissionUploader, wire_items

    items = [mf.takeoff(30.0), mf.camera_interval(2.0), mf.waypoint(44.91, 14.40, 30.0), mf.return_to_launch()]
    wire = wire_items((44.92, 14.403, 0.0), items)
    assert [w.seq for w in wire] == [0, 1, 2, 3, 4] and wire[3].x == 449100000 and wire[0].frame == mf.FRAME_GLOBAL
    up = MissionUploader(wire, retry_s=1.0, max_tries=3)
    assert up.poll(0.0) and not up.poll(0.5) and up.poll(1.0)       # MISSION_COUNT re-sent until asked
    for seq in range(5):
        assert up.on_request(seq, 2.0 + seq).seq == seq
    assert up.on_request(9, 8.0) is None
    up.on_ack(0)
    assert up.state == "done"
    lost = MissionUploader(wire, retry_s=1.0, max_tries=2)
    assert lost.poll(0.0) and lost.poll(1.0) and not lost.poll(2.0) and lost.state == "failed"
    bad = MissionUploader(wire)
    bad.poll(0.0)
    bad.on_request(0, 0.1)
    bad.on_ack(15)                          # MAV_MISSION_INVALID_SEQUENCE
    assert bad.state == "failed"
    # the two file formats hold the same mission
    text = mf.to_qgc_wpl(44.92, 14.403, 0.0, items)
    assert mf.parse_qgc_wpl(text) == ((44.92, 14.403, 0.0), items)
    assert mf.parse_qgc_plan(mf.to_qgc_plan(44.92, 14.403, 0.0, items, 8.0, 8.0)) == ((44.92, 14.403, 0.0), items)
    with pytest.raises(ValueError):
        mf.parse_qgc_wpl("QGC WPL 110\n0\t1\t0\t16\t0\n")


# ------------------------------------------------------------------------ journal ------
def tel(seq, t) -> UavTelemetry:
    return UavTelemetry(1, t, 44.9, 14.4, 75, 0, 8, 0.9, 1000, "GUIDED", True, seq=seq)


def test_delivery_queue_order_acks_and_late_resend():
    q = DeliveryQueue(ack_grace_s=10.0, late_after_s=10.0)
    q.set_gcs(True, wall_s=0.0)
    for i in range(3):
        q.add("k", T0 + i, tel(i, T0 + i))
    assert [(e.seq, late) for e, late in q.to_send(T0 + 3, 1.0)] == [(1, False), (2, False), (3, False)]
    assert q.acknowledge(5.0) == [] and q.acknowledge(11.5) == [1, 2, 3]
    q.add("k", T0 + 4, tel(4, T0 + 4))
    assert [e.seq for e, _ in q.to_send(T0 + 4, 12.0)] == [4]
    q.set_gcs(False, 13.0)                               # lost before seq 4 was acknowledged
    for i in range(5, 9):
        q.add("k", T0 + 10 * i, tel(i, T0 + 10 * i))
    assert q.to_send(T0 + 90, 14.0) == [] and q.backlog == 5
    q.set_gcs(True, 20.0)
    sent = q.to_send(T0 + 81, 20.0)
    assert [e.seq for e, _ in sent] == [4, 5, 6, 7, 8]   # in order, the unacknowledged one again
    assert [late for _, late in sent] == [True, True, True, True, False]
    assert q.acknowledge(29.0) == [] and q.acknowledge(31.0) == [4, 5, 6, 7, 8]


def test_journal_file_survives_a_restart(tmp_path):
    path = tmp_path / "j.msgpack"
    j = Journal(path, ack_grace_s=1.0)
    j.set_gcs(True, 0.0)
    cap = ImageCapture(1, "1-0", 0, T0, 44.9, 14.4, 75.0, np.array([1.0, 0, 0, 0]), 0.0, True)
    j.append("cap", T0, cap)
    assert [k for k, _ in j.to_send(T0, 0.5)] == ["cap"] and j.acknowledge(2.0) == 1
    j.set_gcs(False, 3.0)
    j.append("tel", T0 + 1, tel(1, T0 + 1))
    j.append("cap", T0 + 2, ImageCapture(1, "1-1", 1, T0 + 2, 44.9, 14.4, 75.0, np.array([1.0, 0, 0, 0]), 0.0, False))
    j.close()
    with open(path, "ab") as f:
        f.write(b"\x85\xa3seq")                           # a torn write at a crash
    j2 = Journal(path)
    assert j2.restored == 2 and j2.corrupt == 1
    assert j2.last_by_key["tel"].seq == 1 and j2.last_by_key["cap"].capture_id == "1-1"
    j2.set_gcs(True, 10.0)
    out = j2.to_send(T0 + 3, 10.0)
    assert [(k, m.late) for k, m in out] == [("tel", True), ("cap", True)]
    assert out[1][1].capture_id == "1-1" and not out[1][1].success
    j2.append("tel", T0 + 4, tel(2, T0 + 4))             # numbering continues
    assert j2.q.pending[-1].seq == 4
    j2.close()


def test_rate_and_tlog(tmp_path):
    r = Rate(8.0, max_wall_hz=150.0)
    ticks = [t for t in np.arange(0, 10, 0.001) if r.due(float(t), 1.0)]
    assert len(ticks) == 80                              # 8 Hz at scale 1
    r = Rate(8.0, max_wall_hz=150.0)
    assert sum(r.due(float(t), 30.0) for t in np.arange(0, 10, 0.001)) == 50   # capped: 150 Hz wall
    from pymavlink import mavutil

    path = tmp_path / "x.tlog"
    w = TlogWriter(path)
    mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    for i in range(5):
        msg = mavutil.mavlink.MAVLink_heartbeat_message(2, 3, 129, 4, 4, 3)
        w.write(T0 + i, msg.pack(mav))
    w.close()
    log = mavutil.mavlink_connection(str(path))
    got = []
    while (m := log.recv_match(type="HEARTBEAT")) is not None:
        got.append((m._timestamp, m.custom_mode))
    assert got == [(T0 + i, 4) for i in range(5)]


def test_camera_trigger_distance():
    """DO_SET_CAM_TRIGG_DIST: one trigger per distance flown, stepping stops at each so
    that the image is taken at the pose where it fired; p3 = 1 takes one at once."""
    v = flying(alt=30.0)
    assert v.set_camera_trigger_distance(20.0, trigger_now=True)[0]
    assert v.pop_trigger() and not v.pop_trigger()
    d0, where = v.distance_flown_m, []
    v.set_position_target(500.0, 0.0, 30.0)
    t_end = v.s.t_s + 200.0
    while v.s.t_s < t_end and v.s.x_m < 490.0:
        v.step_to(v.s.t_s + 1.0)
        while v.pop_trigger():
            where.append(v.distance_flown_m - d0)
            v.step_to(v.s.t_s + 1.0)
    assert len(where) >= 20
    assert np.allclose(np.diff(where), 20.0, atol=0.6)       # one image per 20 m, to a sub-step
    assert v.set_camera_trigger_distance(0.0)[0] and v.cam_trigg_dist_m == 0.0

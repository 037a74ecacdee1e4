"""sim-uav + uav-agent over real UDP and a real Zenoh router, accelerated mission clock:
take-off to 75 m, guided flight along a command sequence at 8 m/s, camera every 3 s
with footprints matching the camera geometry, failed captures flagged, a 60 s GCS
outage with every capture delivered afterwards in order, and the .tlog read back."""
from __future__ import annotations

import math
import os
import time
from pathlib import Path
from urllib.parse import urlparse

import cv2
import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from shared.camera import footprint_enu, nadir_quaternion  # noqa: E402
from shared.keys import Keys  # noqa: E402
from shared.messages import ActionAck, OperatorAction, SeaTruth, ServiceStatus  # noqa: E402
from shared.scenario import load_scenario  # noqa: E402
from simulators.uav.vehicle import VehicleParams  # noqa: E402
from uav_support import CommandStream, Gcs, angle_diff, launch, mission_now, start_pair  # noqa: E402

pytestmark = pytest.mark.integration

SCALE = 20.0


def caps_all(*gcss):
    return {c.capture_id: c for g in gcss for c in g.captures}.values()


def test_guided_flight_camera_outage_and_tlog(services, router, tmp_path):
    scenario = load_scenario()
    frame = scenario.frame
    gcs = Gcs(router)
    gcs2 = None
    sim, agent, clock = start_pair(services, tmp_path, SCALE, sim_args=["--capture-fail-rate", "0.3", "--seed", "5"])
    try:
        # take-off to 75 m, camera on, waiting for commands
        t = launch(gcs, clock)
        assert t.armed and t.mode == "GUIDED" and abs(t.alt_m - 75.0) < 2.0
        # the sea simulator's truth: a target and a drifter under the hovering UAV
        x0, y0 = frame.to_enu(t.lat, t.lon)
        assert gcs.bus.wait_subscribers(Keys("valun_bay").sim_truth, 30)
        gcs.bus.publish(Keys("valun_bay").sim_truth, SeaTruth(
            mission_now(clock), np.array([3], np.int32), np.array([[x0 - 10.0, y0 + 5.0]]),
            np.array([1], np.int32), np.array([[x0 + 3.0, y0 - 4.0]]), "A"))
        # guided flight: a sequence of courses at 8 m/s, one command every 3 s; each leg
        # is judged from 2 mission s after the UAV first flew it (at 8 m/s, within 1
        # degree) for at least 16 mission s: the turn's length and a loaded machine's
        # delays do not move the window
        stream = CommandStream(gcs, clock)
        legs = []
        for course in (0.0, 90.0, 210.0):
            stream.course = course
            t_leg = mission_now(clock)
            on = gcs.wait(lambda m, c=course, t0=t_leg: m.t_s > t0 and not m.late and angle_diff(m.heading_deg, c) < 1.0
                          and abs(m.speed_mps - 8.0) < 0.3, 60, f"course {course}")
            time.sleep(18.0 / SCALE)
            legs.append((course, on.t_s + 2.0, mission_now(clock)))
        # 60 s GCS outage: the GCS disappears, the agent holds, journals and re-sends
        stream.stop()
        t_out = mission_now(clock)
        gcs.close()
        time.sleep(60.0 / SCALE)
        acks = []
        gcs2 = Gcs(router, name="test-again")
        gcs2.bus.subscribe(Keys("valun_bay").action_ack, lambda _k, m: acks.append(m), expect=ActionAck)
        t_back = mission_now(clock)
        gcs2.wait(lambda t: not t.late and t.t_s > t_back, 30, "live telemetry after the outage")
        # the operator sends the UAV home from the map: acknowledged, RTL, camera off. The
        # action is sent again (same id) until acknowledged: the first may go out before
        # the agent's session has heard of the acknowledgement's subscriber
        action = OperatorAction("a1", "send_home", "1", mission_now(clock), "tester")
        t_end = time.time() + 60.0
        while not acks and time.time() < t_end:
            gcs2.bus.publish(Keys("valun_bay").operator_action("uav-1"), action)
            t_try = time.time() + 3.0
            while not acks and time.time() < t_try:
                time.sleep(0.05)
        gcs2.wait(lambda t: t.state == "RETURN" and t.mode == "RTL" and not t.late, 60, "return")
        # the journal's re-delivery of what the outage held back (checked below) has come
        t_end = time.time() + 60.0
        while time.time() < t_end and not (
                sum(c.late and c.t_s < t_back - 12.0 for c in list(gcs2.captures)) >= 12
                and sum(m.late and m.t_s < t_back - 5.0 for m in list(gcs2.telemetry)) >= 10):
            time.sleep(0.1)
        (sim_status,) = gcs2.bus.get_latest(Keys("valun_bay").status("sim-uav-1"), ServiceStatus)
    finally:
        agent.stop()
        sim.stop()
        gcs.close()
        if gcs2 is not None:
            gcs2.close()

    assert acks and all((a.action_id, a.ok) == ("a1", True) for a in acks), acks
    # during the outage the agent held position (telemetry delivered late afterwards)
    held = [m for m in gcs2.telemetry if m.late and t_out + 15.0 < m.t_s < t_back - 5.0]
    assert len(held) >= 10 and all(m.state == "GCS_LOST" and m.speed_mps < 0.5 for m in held)
    assert [m.seq for m in gcs2.telemetry] == sorted(m.seq for m in gcs2.telemetry)

    # the images were rendered with the sea truth's objects in view
    assert sim_status.counters["sea_truth"] >= 1 and sim_status.counters["objects_rendered"] >= 2
    assert 0 < sim_status.counters["images_written"] <= sum(c.success for c in caps_all(gcs, gcs2))

    # --- flight along the command sequence ------------------------------------------
    tel = [m for m in gcs.telemetry if not m.late]
    for course, t0, t1 in legs:
        seg = [m for m in tel if t0 <= m.t_s <= t1]
        assert len(seg) >= 5, (course, len(seg))
        for m in seg:
            assert abs(m.speed_mps - 8.0) < 0.3, (course, m)
            assert angle_diff(m.heading_deg, course) < 3.0, (course, m)
            assert abs(m.alt_m - 75.0) < 1.0
    # position follows the courses: the 90-degree leg moved the UAV east by ~8 m/s
    c, t0, t1 = legs[1]
    a = min((m for m in tel if m.t_s >= t0), key=lambda m: m.t_s)
    b = max((m for m in tel if m.t_s <= t1), key=lambda m: m.t_s)
    xa, ya = frame.to_enu(a.lat, a.lon)
    xb, yb = frame.to_enu(b.lat, b.lon)
    assert abs((xb - xa) / (b.t_s - a.t_s) - 8.0) < 0.3 and abs(yb - ya) < 5.0

    # --- captures: every 3 s, all delivered, in order, late ones marked -----------------
    first = {c.capture_id: c for c in gcs.captures}
    later = gcs2.captures
    assert [c.image_index for c in later] == sorted(c.image_index for c in later), "out of order after the outage"
    union = dict(first)
    union.update({c.capture_id: c for c in later})
    caps = sorted(union.values(), key=lambda c: c.image_index)
    n = len(caps)
    assert n >= (legs[-1][2] - legs[0][1] + 60) / 3.0
    assert [c.image_index for c in caps] == list(range(n)), "a capture was lost"
    assert all(c.capture_id == f"1-{c.image_index}" for c in caps)
    dt = np.diff([c.t_s for c in caps])
    assert np.allclose(dt, scenario.camera.interval_s, atol=1e-3)
    during = [c for c in caps if t_out + 1.0 < c.t_s < t_back - 1.0]
    assert len(during) >= 15
    # nothing taken during the outage reached the GCS then; all came afterwards, and
    # those older than the agent's lateness threshold (10 s) are marked late
    assert not [c.image_index for c in during if c.capture_id in first]
    old = [c for c in during if c.t_s < t_back - 12.0]
    assert len(old) >= 12 and all(c.late for c in old), [(c.image_index, c.late) for c in old]
    # failed captures (fault injection 30 %): flagged and without an image
    failed = [c for c in caps if not c.success]
    good = [c for c in caps if c.success]
    assert 0.1 * n <= len(failed) <= 0.55 * n
    for c in failed:
        assert c.file_url == ""
    for c in good[:5]:
        path = Path(urlparse(c.file_url).path)
        img = cv2.imread(str(path))
        assert img is not None and img.shape[1] == 160
    # footprints match the camera geometry: 95 m x 53.4 m at 75 m, centred on the UAV,
    # image width across track (top edge left -> right = heading + 90 degrees)
    cam = scenario.camera
    for c in caps:
        assert c.footprint_latlon.shape == (4, 2)
        x, y = frame.to_enu(c.lat, c.lon)
        fx, fy = frame.to_enu(c.footprint_latlon[:, 0], c.footprint_latlon[:, 1])
        corners = np.stack([fx, fy], axis=1)
        assert np.allclose(corners, footprint_enu(cam, x, y, c.alt_m, nadir_quaternion(c.heading_deg)), atol=0.05)
        k = c.alt_m / cam.nominal_altitude_m
        assert abs(np.hypot(*(corners[1] - corners[0])) - cam.footprint_w_m * k) < 0.1
        assert abs(np.hypot(*(corners[2] - corners[1])) - cam.footprint_h_m * k) < 0.1
        assert np.hypot(corners[:, 0].mean() - x, corners[:, 1].mean() - y) < 0.1
        top = math.degrees(math.atan2(*(corners[1] - corners[0]))) % 360
        assert angle_diff(top, c.heading_deg + 90.0) < 0.5
    on_leg = [c for c in caps if legs[1][1] <= c.t_s <= legs[1][2]]
    assert on_leg and all(angle_diff(c.heading_deg, 90.0) < 1.0 for c in on_leg)

    # --- the tlog reads back with pymavlink --------------------------------------------
    from pymavlink import mavutil

    (tlog,) = (tmp_path / "state").glob("uav1-*.tlog")
    log = mavutil.mavlink_connection(str(tlog))
    counts: dict[str, int] = {}
    stamps, targets = [], []
    while (m := log.recv_match()) is not None:
        kind = m.get_type()
        counts[kind] = counts.get(kind, 0) + 1
        stamps.append(m._timestamp)
        if kind == "SET_POSITION_TARGET_GLOBAL_INT":
            targets.append(m._timestamp)
    for kind in ("HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "BATTERY_STATUS", "SYS_STATUS", "GPS_RAW_INT",
                 "CAMERA_IMAGE_CAPTURED", "COMMAND_LONG", "COMMAND_ACK", "SET_POSITION_TARGET_GLOBAL_INT"):
        assert counts.get(kind, 0) > 0, (kind, counts)
    assert counts["CAMERA_IMAGE_CAPTURED"] == n
    assert np.all(np.diff(stamps) >= -1e-3)                # mission-time stamps, in order
    assert legs[0][1] - 200 < stamps[0] < legs[0][1]
    # guided targets streamed all along the legs: 8 Hz of mission time (at 20x capped by
    # the wall rate and the shared CPUs), and never a gap the vehicle's velocity-target
    # expiry would act on (a stall of the loaded machine stretches a gap by 20x in
    # mission time: the median carries the rate, the maximum the promise)
    tt = np.array(targets)
    gaps = np.diff(tt[(tt > legs[0][1]) & (tt < legs[-1][2])])
    expiry_s = VehicleParams().velocity_timeout_s
    assert gaps.size > 50 and np.median(gaps) <= 0.3 and gaps.max() < expiry_s, (np.median(gaps), gaps.max())


def test_router_outage_nothing_lost(tmp_path):
    """The radio link to the land unit drops (here: the Zenoh router dies for 60 mission
    seconds and comes back on the same port). Puts during the outage go nowhere; the
    journal re-sends everything the GCS may have missed, in order, once the GCS is seen
    again."""
    import os

    from conftest import Proc, Services, free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def start_router(n: int) -> Proc:
        r = Proc(["router", "--listen", endpoint], dict(os.environ, PYTHONUNBUFFERED="1"), tmp_path / f"router{n}.log")
        r.wait_for("valun router ready", 30)
        return r

    router = start_router(0)
    services = Services(tmp_path, endpoint)
    gcs = None
    try:
        gcs = Gcs(endpoint)
        sim, agent, clock = start_pair(services, tmp_path, SCALE)
        launch(gcs, clock)
        stream = CommandStream(gcs, clock)
        time.sleep(1.0)
        router.kill()
        t_down = mission_now(clock)
        time.sleep(60.0 / SCALE)
        router = start_router(1)
        t_up = mission_now(clock)
        # clients reconnect by themselves; wait for live telemetry after the outage
        gcs.wait(lambda t: not t.late and t.t_s > t_up + 5.0 and t.state == "MISSION", 30, "reconnection")
        time.sleep(0.5)
        stream.stop()
    finally:
        services.stop_all()
        router.stop()
        if gcs is not None:
            gcs.close()
    caps = sorted({c.image_index: c for c in gcs.captures}.values(), key=lambda c: c.image_index)
    assert [c.image_index for c in caps] == list(range(len(caps)))
    during = [c for c in caps if t_down + 1.0 < c.t_s < t_up - 12.0]
    assert len(during) >= 12 and all(c.late for c in during)
    # telemetry taken during the outage arrived too, in order
    late_tel = [m.seq for m in gcs.telemetry if m.late and t_down + 1.0 < m.t_s < t_up - 12.0]
    assert len(late_tel) >= 15 and late_tel == sorted(late_tel)

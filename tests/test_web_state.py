"""services.web.state: the operator picture built from messages (pure, no bus)."""
import math

import numpy as np
import pytest

from services.web.server import crop_window, image_path
from services.web.state import OperatorPicture, PictureConfig, block_sum, field_rgba, scenario_view
from shared.messages import (ActionAck, Detection, DrifterFix, FieldSnapshot, FlowField, GridSpec, ImageCapture,
                             OperatorAction, ServiceStatus, UavCommand, UavTelemetry)
from shared.scenario import load_scenario


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("valun_bay")


@pytest.fixture
def pic(scenario):
    return OperatorPicture(scenario, 1)


def telem(scenario, uav_id, t_s, x, y, **kw):
    lat, lon = scenario.frame.to_latlon(x, y)
    base = dict(uav_id=uav_id, t_s=t_s, lat=lat, lon=lon, alt_m=75.0, heading_deg=90.0, speed_mps=8.0,
                battery_frac=0.8, battery_remaining_s=900.0, mode="GUIDED", armed=True)
    base.update(kw)
    return UavTelemetry(**base)


def test_uav_track_footprint_and_search_time(scenario, pic):
    t0 = scenario.mission(1).start_s
    pic.on_command(UavCommand(1, t0, 1, "search"), 100.0)
    for k in range(11):
        pic.on_telemetry(telem(scenario, 1, t0 + k, 10.0 * k, 0.0), 100.0 + k)
    (u,) = pic.section("uavs", 110.5)
    assert u["x"] == pytest.approx(100.0, abs=0.01) and u["y"] == pytest.approx(0.0, abs=0.01)
    assert u["link_ok"] and u["telemetry_age_s"] == 0.5
    assert u["search_s"] == pytest.approx(10.0) and u["transit_s"] == 0.0
    # 10 m steps > the 8 m decimation: every point kept
    assert len(u["track"]) == 11
    fp = np.array(u["footprint"])
    assert fp.shape == (4, 2)
    # heading east: the 53.4 m along-track side lies east-west, the 95 m side north-south
    assert np.ptp(fp[:, 0]) == pytest.approx(scenario.camera.footprint_h_m, rel=0.02)
    assert np.ptp(fp[:, 1]) == pytest.approx(scenario.camera.footprint_w_m, rel=0.02)
    # an RTL command: transit time
    pic.on_command(UavCommand(1, t0 + 11, 2, "return"), 111.0)
    pic.on_telemetry(telem(scenario, 1, t0 + 13, 110.0, 0.0, mode="RTL"), 112.0)
    (u,) = pic.section("uavs", 112.0)
    assert u["transit_s"] == pytest.approx(3.0)


def test_out_of_order_and_bad_telemetry_counted(scenario, pic):
    t0 = scenario.mission(1).start_s
    pic.on_telemetry(telem(scenario, 2, t0 + 5, 10, 10), 1.0)
    pic.on_telemetry(telem(scenario, 2, t0 + 4, 99, 99), 1.1)
    pic.on_telemetry(UavTelemetry(2, t0 + 6, math.nan, 14.0, 75, 0, 0, 1, 1, "GUIDED", True), 1.2)
    (u,) = pic.section("uavs", 1.2)
    assert u["x"] == pytest.approx(10.0, abs=0.01)
    assert pic.counters == {"telemetry_out_of_order": 1, "bad_telemetry": 1}


def test_alerts_link_battery_flow_service(scenario, pic):
    t0 = scenario.mission(1).start_s
    T_u = scenario.flow.T_u_s
    pic.set_bus(True, 0.0)
    pic.on_telemetry(telem(scenario, 1, t0, 0, 0), 100.0)
    assert [a["kind"] for a in pic.alerts(t0 + 1, 101.0)] == ["flow_stale"]   # mission running, no flow yet
    # link lost: stale telemetry (wall time)
    kinds = [a["kind"] for a in pic.alerts(t0, 100.0 + PictureConfig().link_timeout_s + 1)]
    assert "uav_link_lost" in kinds
    # ... or the agent's liveliness token gone
    pic.on_alive("valun/valun_bay/alive/uav-agent/1", True, 101.0)
    assert "uav_link_lost" not in [a["kind"] for a in pic.alerts(t0, 101.0)]
    pic.on_alive("valun/valun_bay/alive/uav-agent/1", False, 101.5)
    al = pic.alerts(t0, 102.0)
    assert {"uav_link_lost", "service_down"} <= {a["kind"] for a in al}
    assert al[0]["level"] == "critical"
    pic.on_alive("valun/valun_bay/alive/uav-agent/1", True, 102.5)
    # battery return
    pic.on_telemetry(telem(scenario, 1, t0 + 1, 0, 0, mode="RTL", battery_frac=0.12), 103.0)
    (rtl,) = [a for a in pic.alerts(t0 + 1, 103.0) if a["kind"] == "uav_return"]
    assert rtl["level"] == "critical" and "battery" in rtl["text"] and "12%" in rtl["text"]
    # flow ok, then stale, then failed
    g = GridSpec(0.0, 0.0, 100.0, 4, 3)
    pic.on_flow(FlowField(t0, g, np.full((3, 4), 0.1, np.float32), np.zeros((3, 4), np.float32), E_d_mps=0.02), 103.0)
    assert not [a for a in pic.alerts(t0 + T_u, 103.0) if a["kind"].startswith("flow")]
    assert [a["kind"] for a in pic.alerts(t0 + 1.6 * T_u, 103.0) if a["kind"].startswith("flow")] == ["flow_stale"]
    pic.on_flow(FlowField(t0 + 10, g, np.zeros((3, 4), np.float32), np.zeros((3, 4), np.float32), status="failed",
                          detail="PSO diverged"), 104.0)
    (f,) = [a for a in pic.alerts(t0 + 20, 104.0) if a["kind"].startswith("flow")]
    assert f["kind"] == "flow_failed" and "PSO diverged" in f["text"]
    # bus down: one alert, service-down alerts wait for the new liveliness picture
    pic.on_alive("valun/valun_bay/alive/gcs/1", False, 105.0)
    pic.set_bus(False, 105.0)
    kinds = [a["kind"] for a in pic.alerts(t0 + 20, 105.0)]
    assert "bus_down" in kinds and "service_down" not in kinds


def test_alive_set_after_reconnect(pic):
    pic.set_bus(True, 0.0)
    for s in ("gcs/1", "flow-fit/1", "uav-agent/2"):
        pic.on_alive(f"valun/valun_bay/alive/{s}", True, 1.0)
    pic.set_alive_set(["valun/valun_bay/alive/gcs/1", "valun/valun_bay/alive/uav-agent/2"], 2.0)
    down = [a["service"] for a in pic.alerts(0.0, 2.0) if a["kind"] == "service_down"]
    assert down == ["flow-fit/1"]


def test_drifters_tracks_and_velocity(scenario, pic):
    for k in range(5):
        pic.on_fix(DrifterFix(3, 972000003, 1000.0 + 10 * k, 44.9, 14.3, 100.0 + k, 50.0, 0.1, 90.0, 0.1, 0.0,
                              ve_track_mps=0.11 if k else math.nan, vn_track_mps=0.01 if k else math.nan), 5.0)
    (d,) = pic.section("drifters")
    assert d["x"] == 104.0 and d["ve_mps"] == pytest.approx(0.11) and d["vn_mps"] == pytest.approx(0.01)
    assert d["track"] == [[100.0, 50.0], [102.0, 50.0], [104.0, 50.0]]   # 2 m decimation
    # the track keeps the last track_window_s of mission time
    pic.on_fix(DrifterFix(3, 972000003, 1040.0 + 3600, 44.9, 14.3, 300.0, 50.0, 0.1, 90.0, 0.1, 0.0), 6.0)
    (d,) = pic.section("drifters")
    assert d["track"] == [[300.0, 50.0]]


def test_flow_arrows_skip_land(pic):
    g = GridSpec(0.0, 0.0, 20.0, 60, 40)
    u = np.full((40, 60), 0.2, np.float32)
    v = np.full((40, 60), -0.1, np.float32)
    u[:, :30] = v[:, :30] = 0.0   # western half is land
    pic.on_flow(FlowField(50.0, g, u, v, E_d_mps=0.031, S_m=55.0, D_m2s=1.26, n_fit=9, n_validation=3), 1.0)
    f = pic.section("flow")
    arrows = np.array(f["arrows"])
    assert len(arrows) == 4   # 400 m lattice: rows 10 and 30, columns 30 and 50 (land at column 10 skipped)
    assert np.all(arrows[:, 0] > 600) and np.allclose(arrows[:, 2:], [0.2, -0.1], atol=1e-6)
    assert (f["E_d_mps"], f["S_m"], f["D_m2s"], f["n_fit"]) == (0.031, 55.0, 1.26, 9)


def test_field_overlay_north_up_and_scaled(pic):
    g = GridSpec(-100.0, -200.0, 20.0, 10, 8)
    m = np.zeros((8, 10), np.float32)
    m[0, 0] = 0.5      # south-west corner
    m[7, 9] = 0.25     # north-east corner
    pic.on_snapshot(FieldSnapshot(10.0, g, m, eta=0.25, mass_out=0.0, expected_found=1.0, D_m2s=1.0), 1.0)
    f = pic.section("field")
    assert f["eta"] == 0.25 and f["expected_found"] == 1.0
    assert f["extent"] == [-100.0, 100.0, -200.0, -40.0]
    assert f["max_density_per_km2"] == pytest.approx(0.5 / 400 * 1e6)
    rgba = pic.field_rgba
    assert rgba.shape == (8, 10, 4)
    assert rgba[7, 0, 3] > rgba[0, 9, 3] > 0   # row 0 of the image is the north edge
    assert rgba[3, 3, 3] == 0                 # no probability: transparent
    # big grids are block-summed: mass is kept
    big = np.random.default_rng(1).random((1000, 900)).astype(np.float32)
    img, k, vmax = field_rgba(big, 20.0, max_px=400)
    assert k == 3 and img.shape[:2] == (334, 300)
    assert block_sum(big, 3).sum() == pytest.approx(big.sum(), rel=1e-6)
    # a malformed snapshot is counted, the last good one stays
    pic.on_snapshot(FieldSnapshot(11.0, g, np.zeros((3, 3), np.float32), 0.3, 0.0, 1.2, 1.0), 2.0)
    assert pic.counters["bad_snapshot"] == 1 and pic.section("field")["t_s"] == 10.0


def test_captures_dedup_failed_and_incremental(scenario, pic):
    lat, lon = scenario.frame.to_latlon(0.0, 0.0)
    q = np.array([0.70710678, 0.0, -0.70710678, 0.0])   # nadir, heading north
    for i, ok in enumerate([True, False, True]):
        pic.on_capture(ImageCapture(1, f"1-{i}", i, 100.0 + 3 * i, lat, lon, 75.0, q, 0.0, ok,
                                    file_url=f"/tmp/1-{i}.jpg"), 1.0)
    pic.on_capture(ImageCapture(1, "1-1", 1, 103.0, lat, lon, 75.0, q, 0.0, False), 1.0)   # re-delivered
    caps = pic.section("captures")
    assert [c["ok"] for c in caps] == [True, False, True]
    fp = np.array(caps[0]["fp"])
    assert np.ptp(fp[:, 0]) == pytest.approx(95.0, rel=0.02) and np.ptp(fp[:, 1]) == pytest.approx(53.4, rel=0.02)
    assert [c["id"] for c in pic.captures_since(1)] == ["1-1", "1-2"] and pic.captures_since(3) == []
    # footprint_latlon wins over the pose
    corners = np.array([scenario.frame.to_latlon(x, y) for x, y in [(0, 10), (10, 10), (10, 0), (0, 0)]])
    pic.on_capture(ImageCapture(2, "2-0", 0, 110.0, lat, lon, 75.0, q, 0.0, True, footprint_latlon=corners), 1.0)
    assert np.allclose(pic.captures[-1]["fp"], [[0, 10], [10, 10], [10, 0], [0, 0]], atol=0.05)


def test_detections_decisions_and_image(scenario, pic):
    lat, lon = scenario.frame.to_latlon(200.0, -300.0)
    pic.on_capture(ImageCapture(1, "1-7", 7, 100.0, lat, lon, 75.0, np.array([1.0, 0, 0, 0]), 0.0, True,
                                file_url="file:///data/img/1-7.jpg"), 1.0)
    det = Detection("1-7", 1, 100.0, "target", 0.87, np.array([10, 20, 30, 44], np.float32), lat, lon)
    did = pic.on_detection(det, 2.0)
    assert did == pic.on_detection(det, 2.5)   # same detection again: same id, one entry
    (d,) = pic.section("detections")
    assert (d["cls"], d["score"], d["x"], d["y"]) == ("target", 0.87, 200.0, -300.0)
    assert d["decision"] == ""
    assert pic.image_of(did) == ("file:///data/img/1-7.jpg", [10.0, 20.0, 30.0, 44.0])
    assert pic.set_decision(did, "confirmed", {"action_id": "a"})
    assert pic.section("detections")[0]["decision"] == "confirmed"
    assert pic.on_detection(Detection("1-7", 1, 100.0, "boat", 0.5, np.zeros(2, np.float32)), 3.0) is None
    assert pic.counters["bad_detection"] == 1


def test_actions_ack_and_timeout(scenario, pic):
    t0 = scenario.mission(1).start_s
    pic.on_telemetry(telem(scenario, 1, t0, 0, 0), 0.0)
    pic.on_action_sent(OperatorAction("a1", "send_home", "1", t0), "gcs", 10.0)
    pic.on_action_sent(OperatorAction("a2", "pause", "", t0), "gcs", 10.0)
    pic.on_ack(ActionAck("a1", True, "gcs/1", "UAV 1 returning"), 10.5)
    pic.on_ack(ActionAck("zz", True, "gcs/1"), 10.5)   # someone else's: ignored
    pic.expire_actions(10.0 + PictureConfig().ack_timeout_s + 0.1)
    states = {a["action_id"]: a["state"] for a in pic.section("actions")}
    assert states == {"a1": "ok", "a2": "no_ack"}
    assert pic.uavs[1]["operator_home"]
    # an operator-ordered return is a warning, not a critical battery alert
    pic.on_telemetry(telem(scenario, 1, t0 + 1, 0, 0, mode="RTL"), 11.0)
    (rtl,) = [a for a in pic.alerts(t0 + 1, 11.0) if a["kind"] == "uav_return"]
    assert rtl["level"] == "warning" and "operator" in rtl["text"]
    pic.on_action_sent(OperatorAction("a3", "pause", "", t0), "gcs", 12.0)
    pic.on_ack(ActionAck("a3", True, "gcs/1"), 12.1)
    assert pic.section("mission") == {"paused": True}
    assert "paused" in [a["kind"] for a in pic.alerts(t0, 12.1)]


def test_status_and_versions(pic):
    v = dict(pic.versions)
    pic.on_status(ServiceStatus("gcs", "1", 5.0, "degraded", {"steps": 3}), 1.0)
    assert pic.versions["services"] == v["services"] + 1
    pic.set_bus(True, 1.0)
    (s,) = pic.section("services")["list"]
    assert s["counters"] == {"steps": 3} and s["key"] == "gcs/1"
    assert [a["kind"] for a in pic.alerts(0.0, 1.0)] == ["service_degraded"]


def test_scenario_view(scenario):
    v = scenario_view(scenario, 1)
    x0, x1, y0, y1 = v["box"]
    assert x1 - x0 == pytest.approx(7108, abs=20) and y1 - y0 == pytest.approx(8001, abs=20)
    assert v["land"] and all(len(ring) >= 4 for poly in v["land"] for ring in poly)
    (a,) = [d for d in v["deployments"] if d["name"] == "A"]
    assert a["active"] and a["radius_m"] == 300.0
    cx, cy = scenario.frame.to_enu(44.9230, 14.3860)
    assert a["center"] == [pytest.approx(cx, abs=0.1), pytest.approx(cy, abs=0.1)]
    assert v["mission"]["start_clock"] == "11:20:00" and v["T_u_s"] == 600.0
    assert len(v["colormap"]) == 9 and v["actions"]["send_home"] == "gcs"


def test_crop_window_and_image_path():
    # box in the full 5280 px image, file rendered at 1320 px: scaled by 1/4
    assert crop_window(1320, 743, [4000, 400, 4080, 480], 5280) == (986, 86, 1034, 134)   # 20 px box, 48 px minimum window
    # box already in file pixels: used as is (min 48 px window), clipped to the image
    assert crop_window(1320, 743, [0, 0, 10, 10], 5280) == (0, 0, 29, 29)
    with pytest.raises(ValueError):
        crop_window(100, 100, [500, 500, 600, 600], 100)
    assert str(image_path("file:///tmp/a%20b.jpg")) == "/tmp/a b.jpg"
    assert str(image_path("/x/y.png")) == "/x/y.png"
    assert image_path("http://host/y.png") is None and image_path("") is None


def test_detections_fuse_into_objects_decided_once(scenario, pic):
    """Two overlapping images of a pass see the same board: one object, one decision for both."""
    from web_support import capture, detection
    caps = [capture(scenario, 1, k, 100.0 + 3 * k, -60.0 + 24.0 * k, -300.0, True, None) for k in range(6)]
    for c in caps:
        pic.on_capture(c, 1.0)
    d1 = pic.on_detection(detection(scenario, caps[2], 1.0, -300.5, [10, 20, 30, 44]), 2.0)
    d2 = pic.on_detection(detection(scenario, caps[3], -1.0, -299.0, [12, 22, 32, 46]), 2.0)
    glint = pic.on_detection(detection(scenario, caps[5], 95.0, -290.0, [50, 20, 60, 30], score=0.4), 2.0)
    objs = {o["id"]: o for o in pic.section("objects")}
    assert len(objs) == 2
    board = next(o for o in objs.values() if o["n_views"] == 2)
    assert set(board["views"]) == {d1, d2} and board["seen"] == board["covering"] == 2
    # r = 0.68: the second view's LR r / q = 2.27 on the prior 0.5
    assert board["state"] != "suspicious" and board["p_real"] == pytest.approx(0.694, abs=0.01) and abs(board["x"]) < 2
    other = next(o for o in objs.values() if o["n_views"] == 1)
    assert other["views"] == [glint] and other["covering"] >= 1
    # the operator confirms the object: every view carries the decision
    assert pic.set_decision(board["id"], "confirmed", {"action_id": "a", "views": board["views"]})
    dets = {d["id"]: d for d in pic.section("detections")}
    assert dets[d1]["decision"] == dets[d2]["decision"] == "confirmed" and dets[glint]["decision"] == ""
    assert next(o for o in pic.section("objects") if o["id"] == board["id"])["decision"] == "confirmed"


def test_the_gcs_leeway_carries_the_board_objects(pic):
    """The leeway in the GCS's status (from the wind estimate) moves the boards' objects."""
    pic.on_status(ServiceStatus("gcs", "1", 100.0, "running", {}, {"leeway_east_mps": 0.0, "leeway_north_mps": 0.04}),
                  1.0)
    lw = pic.fuser.leeway
    assert lw is not None and lw.at(0.0) == (0.0, 0.04)
    pic.on_status(ServiceStatus("gcs", "1", 200.0, "running", {}, {"leeway_east_mps": 0.0, "leeway_north_mps": 0.04}),
                  2.0)
    assert pic.fuser.leeway is lw                        # unchanged: no new entry
    assert lw.displacement(0.0, 100.0) == (0.0, 4.0)

"""``valun web`` as a process against a real Zenoh router, fed by real publishers: the
WebSocket stream, the HTTP endpoints, operator actions over the bus, clients that vanish
and a router that restarts."""
from __future__ import annotations

import json
import socket
import struct
import time
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest

from conftest import Proc, Services, free_port
from shared.bus import Bus
from shared.keys import Keys
from shared.messages import ActionAck, ClockState, OperatorAction, ServiceStatus
from shared.scenario import load_scenario
from web_support import (WsProbe, capture, detection, fix, flow, snapshot, start_web, telemetry, write_sea_image)

pytestmark = pytest.mark.integration

SC = load_scenario("valun_bay")
KEYS = Keys(SC.name)
T0 = SC.mission(1).start_s


def clock_env(scale: float = 1.0) -> dict[str, str]:
    st = ClockState(time.time(), T0 + 60.0, scale)
    return {"VALUN_CLOCK": json.dumps(st.__dict__)}


def get(url: str, timeout: float = 5.0) -> tuple[int, bytes, str]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, r.read(), r.headers.get("Content-Type", "")
    except urllib.error.HTTPError as e:
        return e.code, e.read(), e.headers.get("Content-Type", "")


def post(url: str, body: dict) -> tuple[int, dict]:
    req = urllib.request.Request(url, json.dumps(body).encode(), {"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def test_stream_endpoints_and_freshness(services, bus, tmp_path):
    web, url = start_web(services, tmp_path, clock_env(10.0))
    probe = WsProbe(url)
    try:
        probe.wait(lambda p: p.sections["services"]["bus_connected"], 15, "bus connection")
        status, body, ctype = get(url)
        assert status == 200 and b'id="map"' in body and "text/html" in ctype
        status, body, _ = get(url + "static/app.js")
        assert status == 200 and b"WebSocket" in body
        sc = json.loads(get(url + "api/scenario")[1])
        assert sc["name"] == "valun_bay" and sc["land"] and len(sc["deployments"]) == 2
        assert get(url + "api/field.png")[0] == 404   # no snapshot yet

        img = write_sea_image(tmp_path / "img" / "1-5.jpg")
        t_pub = {}
        for k in range(6):
            bus.publish(KEYS.uav_telemetry(1), telemetry(SC, 1, T0 + 60 + k, -1000.0 + 30 * k, -1200.0))
            t_pub[k] = time.time()
            time.sleep(0.1)
        bus.publish_state(KEYS.field_snapshot, snapshot(SC, T0 + 63, eta=0.31, found=1.24))
        bus.publish_state(KEYS.flow_field, flow(SC, T0 + 30))
        bus.publish(KEYS.drifter_fix(5), fix(SC, 5, T0 + 50, -900.0, -1100.0))
        cap_ok = capture(SC, 1, 5, T0 + 64, -850.0, -1200.0, True, img)
        bus.publish(KEYS.uav_capture(1), cap_ok)
        bus.publish(KEYS.uav_capture(1), capture(SC, 1, 6, T0 + 67, -826.0, -1200.0, False, None))
        bus.publish(KEYS.detection(1), detection(SC, cap_ok, -852.0, -1195.0, [2400, 1200, 2560, 1320], score=0.88))
        bus.publish_state(KEYS.status("gcs"), ServiceStatus("gcs", "1", T0 + 64, "running", {"steps": 21}))

        u = probe.wait(lambda p: p.sections["uavs"][0]["x"] > -851 and p.sections["uavs"][0], 10, "UAV at x=-850")
        assert u["id"] == 1 and u["mode"] == "GUIDED" and u["link_ok"] and len(u["track"]) == 6
        # at most about one push interval behind the bus: the last fix reached the stream within 1 s
        t_seen = next(t for t, m in probe.received
                      if any(x.get("seq") is not None and abs(x.get("x", 0) + 850.0) < 1
                             for x in m.get("sections", {}).get("uavs", [])))
        assert t_seen - t_pub[5] < 1.0
        f = probe.wait(lambda p: p.sections["field"], 10, "field")
        assert f["eta"] == 0.31 and f["expected_found"] == 1.24
        fl = probe.wait(lambda p: p.sections["flow"], 10, "flow")
        assert fl["E_d_mps"] == 0.021 and fl["S_m"] == 48.0 and fl["D_m2s"] == 1.1 and len(fl["arrows"]) > 50
        d = probe.wait(lambda p: p.sections["drifters"][0], 10, "drifter")
        assert d["id"] == 5 and d["ve_mps"] == 0.08
        caps = probe.wait(lambda p: len(p.captures) == 2 and p.captures, 10, "2 captures")
        assert [c["ok"] for c in caps] == [True, False] and len(caps[0]["fp"]) == 4
        (det,) = probe.wait(lambda p: p.sections["detections"], 10, "detection")
        assert det["cls"] == "target" and det["score"] == 0.88
        probe.wait(lambda p: any(s["key"] == "gcs/1" for s in p.sections["services"]["list"]), 10, "gcs status")

        status, png, ctype = get(url + "api/field.png")
        assert status == 200 and ctype == "image/png"
        field = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
        assert field.shape[2] == 4 and tuple(f["px"]) == (field.shape[1], field.shape[0])
        status, jpg, ctype = get(url + f"api/thumb/{det['id']}.jpg")
        assert status == 200 and ctype == "image/jpeg"
        crop = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
        assert max(crop.shape[:2]) == 192
        centre = crop[crop.shape[0] // 2, crop.shape[1] // 2]
        assert centre[2] > 200 and centre[0] < 60   # the orange board is in the middle of the crop
        assert get(url + "api/thumb/nope.jpg")[0] == 404
        state = json.loads(get(url + "api/state")[1])
        assert state["sections"]["field"]["eta"] == 0.31
        assert state["mission_now_s"] > T0 + 60   # the mission clock from VALUN_CLOCK

        # a late joiner gets the whole picture in its first message
        late = WsProbe(url)
        late.wait(lambda p: p.fulls and p.sections["field"]["eta"] == 0.31 and len(p.captures) == 2, 10, "full")
        late.close()
        # corrupt payloads on the mission's keys are counted, the service keeps going
        bus.put_raw(KEYS.uav_telemetry(9), b"\x93not a message")
        bus.publish(KEYS.uav_telemetry(2), telemetry(SC, 2, T0 + 70, 0.0, 0.0))
        probe.wait(lambda p: len(p.sections["uavs"]) == 2, 10, "second UAV")
        # the service's own liveliness and status on the bus
        assert bus.alive_now(KEYS.alive("web", "*"))
        t_end = time.time() + 6   # the status goes out every 2 s
        while time.time() < t_end:
            (st,) = bus.get_latest(KEYS.status("web"), ServiceStatus)
            if st.counters["ws_connects"] >= 2:
                break
            time.sleep(0.3)
        assert st.state == "running" and st.counters["ws_connects"] >= 2
        assert json.loads(get(url + "api/health")[1])["counters"]["bus_decode_errors"] >= 1
    finally:
        probe.close()


def test_actions_over_the_bus(services, bus, tmp_path):
    web, url = start_web(services, tmp_path, clock_env(), "--ack-timeout-s", "2")
    probe = WsProbe(url)
    got: list[OperatorAction] = []
    bus.subscribe(KEYS.operator_action("gcs"), lambda k, m: got.append(m), expect=OperatorAction)
    acks: list[ActionAck] = []
    bus.subscribe(KEYS.action_ack, lambda k, m: acks.append(m), expect=ActionAck)
    try:
        probe.wait(lambda p: p.sections["services"]["bus_connected"], 15, "bus connection")
        bus.publish(KEYS.uav_telemetry(1), telemetry(SC, 1, T0 + 61, 0.0, 0.0))
        probe.wait(lambda p: p.sections["uavs"], 10, "UAV")
        time.sleep(0.3)
        # send_home goes to the GCS; the owner's ack shows on the page
        status, r = post(url + "api/action", {"action": "send_home", "target": "1"})
        assert status == 200 and r["owner"] == "gcs"
        t_end = time.time() + 5
        while not got and time.time() < t_end:
            time.sleep(0.05)
        (a,) = got
        assert (a.action, a.target, a.action_id) == ("send_home", "1", r["action_id"])
        probe.wait(lambda p: p.sections["actions"][0]["state"] == "pending", 5, "pending action")
        bus.publish(KEYS.action_ack, ActionAck(a.action_id, True, "gcs/1", "UAV 1 returning", T0 + 62))
        act = probe.wait(lambda p: p.sections["actions"][0]["state"] == "ok" and p.sections["actions"][0], 5, "ack")
        assert act["by"] == "gcs/1" and act["detail"] == "UAV 1 returning"
        # pause without an owner answering: marked as not acknowledged
        status, r = post(url + "api/action", {"action": "pause"})
        assert status == 200
        probe.wait(lambda p: p.sections["actions"][0]["state"] == "no_ack", 6, "no_ack")
        # bad requests are refused with a reason
        assert post(url + "api/action", {"action": "self_destruct"})[0] == 400
        assert post(url + "api/action", {"action": "send_home", "target": "7"})[0] == 400
        assert post(url + "api/action", {"action": "confirm_detection", "target": "nope"})[0] == 400
        # confirm a detection: the web service owns it, records it and acks on the bus
        cap = capture(SC, 1, 3, T0 + 64, 0.0, 0.0, True, None)
        bus.publish(KEYS.uav_capture(1), cap)
        bus.publish(KEYS.detection(1), detection(SC, cap, 5.0, 5.0, [100, 100, 140, 130]))
        (det,) = probe.wait(lambda p: p.sections["detections"], 10, "detection")
        status, r = post(url + "api/action", {"action": "confirm_detection", "target": det["id"]})
        assert status == 200 and r["owner"] == "web"
        probe.wait(lambda p: p.sections["detections"][0]["decision"] == "confirmed", 5, "confirmed")
        probe.wait(lambda p: any(x["action_id"] == r["action_id"] and x["state"] == "ok"
                                 for x in p.sections["actions"]), 5, "web ack")
        assert any(k.action_id == r["action_id"] and k.ok and k.by.startswith("web/") for k in acks)
        record = [json.loads(line) for line in (tmp_path / "web-state" / "operator_record.jsonl").read_text().splitlines()]
        (dec,) = [e for e in record if e["kind"] == "decision"]
        assert dec["detection_id"] == det["id"] and dec["decision"] == "confirmed" and dec["cls"] == "target"
        assert [e["action"] for e in record if e["kind"] == "action"] == ["send_home", "pause"]
    finally:
        probe.close()
    # the decision survives a restart of the web service
    web.stop()
    web2, url2 = start_web(services, tmp_path, clock_env())
    probe2 = WsProbe(url2)
    try:
        probe2.wait(lambda p: p.sections["services"]["bus_connected"], 15, "bus connection")
        bus.publish(KEYS.detection(1), detection(SC, cap, 5.0, 5.0, [100, 100, 140, 130]))
        probe2.wait(lambda p: p.sections["detections"][0]["decision"] == "confirmed", 10, "decision after restart")
    finally:
        probe2.close()


def _abrupt_ws_client(url: str) -> None:
    """Open a WebSocket by hand and vanish without a close frame (RST)."""
    host, port = url.split("//")[1].rstrip("/").split(":")
    s = socket.create_connection((host, int(port)), timeout=5)
    s.sendall((f"GET /ws HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    assert b"101" in s.recv(200)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    s.close()


def test_survives_vanishing_clients_and_router_restart(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    import os

    env = dict(os.environ, PYTHONUNBUFFERED="1")
    services = Services(tmp_path, endpoint)
    router = None
    pub = None
    try:
        # the web server starts before the router: it serves the page and keeps trying
        web, url = start_web(services, tmp_path, clock_env())
        probe = WsProbe(url)
        probe.wait(lambda p: p.fulls and any(a["kind"] == "bus_down" for a in p.alerts), 10, "bus_down alert")
        assert json.loads(get(url + "api/health")[1])["bus_connected"] is False
        router = Proc(["router", "--listen", endpoint], env, tmp_path / "router-1.log")
        router.wait_for("valun router ready", 30)
        probe.wait(lambda p: p.sections["services"]["bus_connected"], 15, "bus connection")
        # browsers that connect and vanish: abruptly, mid-stream, and politely
        for _ in range(5):
            _abrupt_ws_client(url)
        slow = socket.create_connection(("127.0.0.1", int(url.rsplit(":", 1)[1].strip("/"))), timeout=5)
        slow.sendall(b"GET /api/state HTTP/1.1\r\nHost: x\r\n\r\n")   # never reads the answer
        others = [WsProbe(url) for _ in range(3)]
        for o in others:
            o.wait(lambda p: p.fulls, 10, "full")
            o.close()
        pub = Bus(mode="client", connect=[endpoint])
        pub.alive(KEYS.alive("gcs", "1"))
        pub.publish(KEYS.uav_telemetry(1), telemetry(SC, 1, T0 + 61, 0.0, 0.0))
        probe.wait(lambda p: p.sections["uavs"][0]["x"] == 0.0, 10, "UAV before restart")
        probe.wait(lambda p: any(s["key"] == "gcs/1" and s["alive"] for s in p.sections["services"]["list"]), 10,
                   "gcs alive")
        # the router goes away: the page says so and does not claim every service is down
        router.kill()
        probe.wait(lambda p: not p.sections["services"]["bus_connected"], 15, "bus down")
        kinds = {a["kind"] for a in probe.alerts}
        assert "bus_down" in kinds and "service_down" not in kinds
        status, r = post(url + "api/action", {"action": "send_home", "target": "1"})
        assert status == 503 and "unreachable" in r["error"]
        # ... and comes back on the same port: the stream resumes
        router = Proc(["router", "--listen", endpoint], env, tmp_path / "router-2.log")
        router.wait_for("valun router ready", 30)
        probe.wait(lambda p: p.sections["services"]["bus_connected"], 30, "bus back")
        t_end = time.time() + 20
        while time.time() < t_end and probe.sections["uavs"][0]["x"] != 500.0:
            pub.publish(KEYS.uav_telemetry(1), telemetry(SC, 1, T0 + 70, 500.0, 0.0))
            time.sleep(0.3)
        assert probe.sections["uavs"][0]["x"] == 500.0
        # liveliness resynchronised: the gcs token came back with its session
        probe.wait(lambda p: any(s["key"] == "gcs/1" and s["alive"] for s in p.sections["services"]["list"]), 10,
                   "gcs alive after restart")
        pub.close()
        pub = None
        probe.wait(lambda p: any(a["kind"] == "service_down" for a in p.alerts), 10, "gcs down alert")
        status, body, _ = get(url + "api/health")
        assert status == 200 and json.loads(body)["bus_connected"]
        assert web.p.poll() is None
        slow.close()
        probe.close()
    finally:
        if pub is not None:
            pub.close()
        services.stop_all()
        if router is not None:
            router.stop()

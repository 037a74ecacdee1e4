"""The GCS map page end to end in a real headless Chromium (Debian's chromium +
chromium-driver, driven by selenium; tests/e2e/install_browser.sh installs them).

- ``test_page_live_from_bus``: the page against ``valun web`` and a real router, fed by
  real publishers from the test (telemetry of a flying UAV, m snapshots with a rising
  eta, a capture and a detection): markers move, eta rises, the detection shows with its
  crop, "send home" sends an OperatorAction to the GCS key and the page shows the
  owner's ActionAck, confirm records the decision.
- ``test_real_mission_*``: the page with the real services of a shortened, accelerated
  mission (GCS, sim-uav + uav-agent, and sea-sim / flow-fit / detector where they
  exist); a part whose services are not in the repository yet is skipped with the reason.

Screenshots go to the pytest tmp dir and, when VALUN_SCREENSHOT_DIR is set, there too;
the test prints their paths.
"""
from __future__ import annotations

import importlib.util
import json
import math
import os
import shutil
import threading
import time
from pathlib import Path

import pytest

from conftest import Proc, Services, free_port
from shared.keys import Keys
from shared.messages import ActionAck, ClockState, OperatorAction
from shared.scenario import load_scenario
from web_support import capture, detection, fix, flow, snapshot, start_web, telemetry, write_sea_image

pytestmark = pytest.mark.integration

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
SC = load_scenario("valun_bay")
KEYS = Keys(SC.name)
T0 = SC.mission(1).start_s


def _browser_missing() -> str:
    if importlib.util.find_spec("selenium") is None:
        return "selenium is not installed (pip install -e '.[test]')"
    if not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)):
        return "chromium / chromedriver not installed: run tests/e2e/install_browser.sh"
    return ""


needs_browser = pytest.mark.skipif(bool(_browser_missing()), reason=_browser_missing() or "ok")


def make_driver(profile_dir: Path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
              "--disable-background-networking", "--disable-component-update", "--disable-sync",
              "--disable-dev-shm-usage", "--window-size=1600,1000", f"--user-data-dir={profile_dir}"):
        opts.add_argument(a)
    drv = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)
    drv.set_page_load_timeout(30)
    return drv


def save_screenshot(drv, tmp_path: Path, name: str) -> list[Path]:
    out = [tmp_path / name]
    drv.save_screenshot(str(out[0]))
    extra = os.environ.get("VALUN_SCREENSHOT_DIR")
    if extra:
        Path(extra).mkdir(parents=True, exist_ok=True)
        out.append(Path(extra) / name)
        shutil.copyfile(out[0], out[1])
    for p in out:
        print(f"screenshot: {p}")
    return out


def wait_js(drv, script: str, timeout_s: float, what: str):
    t_end = time.time() + timeout_s
    v = None
    while time.time() < t_end:
        v = drv.execute_script(script)
        if v:
            return v
        time.sleep(0.2)
    logs = ""
    try:
        logs = json.dumps(drv.get_log("browser"))[:2000]
    except Exception:
        pass
    raise TimeoutError(f"page: no {what} within {timeout_s}s (last {v!r}); browser log {logs}")


MARKER_X = "const e = document.getElementById('uav-marker-%d'); return e ? parseFloat(e.dataset.x) : null;"
ETA = "const t = document.getElementById('eta').textContent; return isFinite(parseFloat(t)) ? parseFloat(t) : null;"


@needs_browser
def test_page_live_from_bus(services, bus, tmp_path):
    st = ClockState(time.time(), T0 + 60.0, 5.0)
    web, url = start_web(services, tmp_path, {"VALUN_CLOCK": json.dumps(st.__dict__)})
    got: list[OperatorAction] = []

    def gcs_owner(key, msg):   # stands in for the GCS's action handling: acknowledge
        got.append(msg)
        bus.publish(KEYS.action_ack, ActionAck(msg.action_id, True, "gcs/test", f"UAV {msg.target} returning"))

    bus.subscribe(KEYS.operator_action("gcs"), gcs_owner, expect=OperatorAction)
    stop = threading.Event()
    img = write_sea_image(tmp_path / "img" / "1-12.jpg")

    def feed() -> None:   # a UAV flying west over deployment A while the search goes on
        k = 0
        bus.publish_state(KEYS.flow_field, flow(SC, T0 + 30))
        while not stop.is_set():
            t = T0 + 60 + k
            bus.publish(KEYS.uav_telemetry(1), telemetry(SC, 1, t, -1000.0 - 16 * k, -1150.0, heading_deg=270.0,
                                                         battery_frac=0.9 - 0.002 * k))
            bus.publish(KEYS.uav_telemetry(2), telemetry(SC, 2, t, -1700.0, -1500.0 + 16 * k, heading_deg=0.0))
            bus.publish(KEYS.drifter_fix(5), fix(SC, 5, t, -1300.0 + 2 * k, -1250.0 - k))
            if k % 3 == 0:
                bus.publish(KEYS.uav_capture(1), capture(SC, 1, k, t, -1000.0 - 16 * k, -1150.0, k % 9 != 6,
                                                         img, heading_deg=270.0))
                bus.publish_state(KEYS.field_snapshot, snapshot(SC, t, eta=min(0.9, 0.05 + 0.01 * k),
                                                                found=min(3.6, 0.04 * k)))
            if k == 12:
                cap = capture(SC, 1, 12, t, -1192.0, -1150.0, True, img, heading_deg=270.0)
                bus.publish(KEYS.detection(1), detection(SC, cap, -1195.0, -1160.0, [2400, 1200, 2560, 1320]))
            k += 1
            stop.wait(0.25)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    drv = make_driver(tmp_path / "chromium-profile")
    try:
        drv.get(url)
        wait_js(drv, "return document.querySelectorAll('#layer-land path').length > 0", 15, "coastline")
        x1 = wait_js(drv, MARKER_X % 1, 15, "UAV 1 marker")
        eta1 = wait_js(drv, ETA, 15, "eta")
        time.sleep(2.0)
        x2 = drv.execute_script(MARKER_X % 1)
        eta2 = drv.execute_script(ETA)
        assert x2 < x1 - 20, f"UAV 1 marker did not move west: {x1} -> {x2}"
        assert eta2 > eta1, f"eta did not rise: {eta1} -> {eta2}"
        wait_js(drv, "return document.querySelectorAll('li.detection').length", 15, "detection in the list")
        wait_js(drv, "const i = document.querySelector('li.detection img'); return i && i.complete && i.naturalWidth > 0",
                10, "detection thumbnail")
        assert "target" in drv.execute_script("return document.querySelector('li.detection .what').textContent")
        wait_js(drv, "return document.querySelectorAll('#layer-captures polygon.failed').length", 10, "failed capture")
        wait_js(drv, "return document.querySelectorAll('#layer-flow line').length > 20", 10, "flow arrows")
        wait_js(drv, "return document.querySelector('#flow-info').textContent.includes('0.021')", 10, "E_d")
        clock = drv.execute_script("return document.getElementById('clock').textContent")
        assert clock.startswith("11:2"), clock   # mission 1 starts 11:20 local
        assert drv.execute_script("return document.getElementById('clock-scale').textContent") == "×5.0"
        # send UAV 1 home: the GCS key gets the action, the page shows the owner's ack
        drv.find_element("id", "send-home-1").click()
        wait_js(drv, "const a = document.querySelector('#actions li.action'); return a && a.dataset.state === 'ok'",
                10, "send_home acknowledged")
        assert [(a.action, a.target) for a in got] == [("send_home", "1")]
        # confirm the detection: recorded by the web service, shown on the page
        drv.find_element("css selector", "li.detection button.confirm").click()
        wait_js(drv, "return document.querySelector('li.detection .decision').textContent === 'CONFIRMED'", 10,
                "confirmed decision")
        # a whole mission's captures (2 UAVs, 25 min: about 1000) and the page still answers
        for i in range(1000):
            bus.publish(KEYS.uav_capture(2), capture(SC, 2, 1000 + i, T0 + 100 + i, -2500.0 + 3 * (i % 400),
                                                     -2000.0 + 60 * (i // 400), True, None, heading_deg=90.0))
        wait_js(drv, "return document.querySelectorAll('#layer-captures polygon').length >= 1000", 20,
                "1000 capture footprints")
        t = time.time()
        drv.execute_script("return 1")
        assert time.time() - t < 0.5, "page busy"
        x3 = drv.execute_script(MARKER_X % 1)
        time.sleep(1.5)
        assert drv.execute_script(MARKER_X % 1) < x3 - 10, "UAV 1 marker stopped moving under the capture load"
        # the UAV goes RTL (as its simulator would report): a return alert
        stop.set()
        feeder.join(5)
        bus.publish(KEYS.uav_telemetry(1), telemetry(SC, 1, T0 + 200, -1400.0, -1150.0, mode="RTL", state="return"))
        wait_js(drv, "return [...document.querySelectorAll('#alerts li')].some(l => l.dataset.kind === 'uav_return')",
                10, "return alert")
        shots = save_screenshot(drv, tmp_path, "web_map_bus_feed.png")
        assert shots[0].stat().st_size > 20_000
        errors = [e for e in drv.get_log("browser") if e.get("level") == "SEVERE" and "favicon" not in e["message"]]
        assert not errors, errors
    finally:
        stop.set()
        drv.quit()


# --- the real mission -------------------------------------------------------------------

REAL = {
    "gcs": "services.gcs.service",
    "sim-uav": "simulators.uav.service",
    "uav-agent": "services.uav_agent.service",
    "sea-sim": "simulators.sea.service",
    "gateway": "services.drifter_gateway.service",
    "flow-fit": "services.flow_fit.service",
    "detector": "services.detector.cli",
}


def _have(*names: str) -> list[str]:
    """The names whose service module is not in the repository yet."""
    missing = []
    for n in names:
        try:
            if importlib.util.find_spec(REAL[n]) is None:
                missing.append(n)
        except ModuleNotFoundError:
            missing.append(n)
    return missing


SCALE = 6.0   # mission seconds per wall second in the real-mission tests


def e2e_scenario(tmp: Path) -> Path:
    """valun_bay with UAV 1 launched from the water 400 m west of the land unit (a boat)
    and target deployment A 350 m further west (radius 150 m, deployed at 11:19), so a
    short run is over the probability mass and the targets from the start (the HEDAC
    potential lives on sea cells only)."""
    text = (SC.path).read_text()
    text = text.replace("launch = { lat = 44.9200, lon = 14.4030 }", "launch = { lat = 44.9200, lon = 14.3980 }", 1)
    text = text.replace('name = "valun_bay"', 'name = "valun_e2e"', 1)
    text = text.replace('coastline = "data/', f'coastline = "{SC.path.parent}/data/', 1)
    a = text.index('name = "A"\ntime = "10:15"')
    head, tail = text[:a], text[a:]
    tail = tail.replace("center = { lat = 44.9230, lon = 14.3860 }", "center = { lat = 44.9200, lon = 14.3935 }", 1)
    tail = tail.replace("radius_m = 300.0", "radius_m = 150.0", 1)
    # deployed just before the mission: the targets have not drifted out of the circle
    tail = tail.replace('name = "A"\ntime = "10:15"', 'name = "A"\ntime = "11:19"', 1)
    p = tmp / "valun_e2e.toml"
    p.write_text(head + tail)
    return p


@pytest.fixture(scope="module")
def real_mission(tmp_path_factory):
    """Router, GCS, sim-uav 1 + uav-agent 1 (and sea-sim + detector when present) and the
    web server on an accelerated mission clock; yields a dict with the page URL."""
    missing = _have("gcs", "sim-uav", "uav-agent")
    if missing:
        pytest.skip(f"real-mission e2e needs services not in the repository yet: {missing}")
    if _browser_missing():
        pytest.skip(_browser_missing())
    tmp = tmp_path_factory.mktemp("web_real")
    scen = e2e_scenario(tmp)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = Proc(["router", "--listen", endpoint], dict(os.environ, PYTHONUNBUFFERED="1"), tmp / "router.log")
    router.wait_for("valun router ready", 30)
    svc = Services(tmp, endpoint)
    t0 = SC.mission(1).start_s
    svc.env["VALUN_CLOCK"] = json.dumps(ClockState(time.time(), t0 - 5.0, SCALE).__dict__)
    info = {"tmp": tmp, "services": svc, "extra": [], "scenario": str(scen)}
    try:
        started = []
        if not _have("sea-sim"):
            started.append((svc.start("sea-sim", "--scenario", str(scen), "--ais-udp",
                                      f"127.0.0.1:{free_port(2)}"), "valun sea-sim ready"))
            info["extra"].append("sea-sim")
        started.append((svc.start("gcs", "--scenario", str(scen), "--mission-id", "1", "--strategy", "hedac",
                                  "--state-dir", str(tmp / "gcs")), "valun gcs ready"))
        mav = free_port(2)
        started.append((svc.start("sim-uav", "--scenario", str(scen), "--id", "1", "--mavlink",
                                  f"udpout:127.0.0.1:{mav}", "--image-dir", str(tmp / "images")),
                        "valun sim-uav ready"))
        started.append((svc.start("uav-agent", "--scenario", str(scen), "--id", "1", "--mavlink",
                                  f"udpin:127.0.0.1:{mav}", "--state-dir", str(tmp / "agent")), "valun uav-agent ready"))
        weights = Path(__file__).resolve().parent.parent / "services" / "detector" / "weights" / "detector.pt"
        if not _have("detector") and importlib.util.find_spec("services.detector.service") is not None \
                and weights.exists():
            started.append((svc.start("detector", "serve", "--scenario", str(scen), "--threads", "1"),
                            "valun detector ready"))
            info["extra"].append("detector")
        web = svc.start("web", "--scenario", str(scen), "--port", "0", "--state-dir", str(tmp / "web"))
        web.wait_for("valun web ready", 60)
        import re
        info["url"] = re.search(r"valun web ready (http://\S+)", web.output()).group(1)
        for p, ready in started:
            p.wait_for(ready, 90)
        info["procs"] = {p.args[0]: p for p, _ in started}
        drv = make_driver(tmp / "chromium-profile")
        info["driver"] = drv
        drv.get(info["url"])
        yield info
    finally:
        if "driver" in info:
            try:
                save_screenshot(info["driver"], tmp, "web_map_real_mission_end.png")
            finally:
                info["driver"].quit()
        svc.stop_all()
        router.stop()


UAV_XY = ("const e = document.getElementById('uav-marker-1');"
          "return e ? [parseFloat(e.dataset.x), parseFloat(e.dataset.y)] : null;")
ETA_VALUE = "const v = document.getElementById('eta').dataset.value; return v === undefined || v === '' ? null : parseFloat(v);"


def test_real_mission_uav_moves_and_eta_rises(real_mission):
    drv = real_mission["driver"]
    wait_js(drv, "return document.querySelectorAll('#layer-land path').length > 0", 20, "coastline")
    x0, y0 = wait_js(drv, UAV_XY, 60, "UAV 1 marker from the agent's telemetry")
    eta0 = wait_js(drv, "const v = document.getElementById('eta').dataset.value; return v !== undefined && v !== ''",
                   30, "eta from the GCS") and drv.execute_script(ETA_VALUE)
    t_end = time.time() + 60
    moved = rose = False
    while time.time() < t_end and not (moved and rose):
        x, y = drv.execute_script(UAV_XY)
        moved = moved or math.hypot(x - x0, y - y0) > 150
        rose = rose or drv.execute_script(ETA_VALUE) > eta0 + 1e-4
        time.sleep(0.5)
    assert moved, f"UAV 1 marker stayed near ({x0:.0f}, {y0:.0f})"
    assert rose, f"eta did not rise from {eta0}"
    assert drv.execute_script("return document.querySelectorAll('#layer-captures polygon').length") > 0
    save_screenshot(drv, real_mission["tmp"], "web_map_real_mission_search.png")


def test_real_mission_detection_appears(real_mission):
    if "detector" not in real_mission["extra"] or "sea-sim" not in real_mission["extra"]:
        pytest.skip("a detection needs sea-sim (targets in the images) and `valun detector serve` with its "
                    f"shipped weights (services/detector/weights/detector.pt): only {real_mission['extra']} are there")
    drv = real_mission["driver"]
    wait_js(drv, "return document.querySelectorAll('li.detection').length", 90, "a detection from the detector")
    wait_js(drv, "const i = document.querySelector('li.detection img'); return i && i.complete && i.naturalWidth > 0",
            15, "detection thumbnail")


ACTION_STATE = ("const a = [...document.querySelectorAll('#actions li.action')].find(l => l.textContent.startsWith(%r));"
                "return a ? a.dataset.state : null;")
UAV_CMD = "const c = document.querySelector('#uav-card-1 .info'); return c ? c.textContent : '';"


def test_real_mission_pause_resume(real_mission):
    drv = real_mission["driver"]
    drv.find_element("id", "btn-pause").click()
    wait_js(drv, "return " + repr("ok") + " === (function(){" + ACTION_STATE % "pause" + "})()", 15,
            "pause acknowledged by the GCS")
    wait_js(drv, "return document.getElementById('search-state').textContent === 'PAUSED'", 5, "PAUSED badge")
    wait_js(drv, "return (function(){" + UAV_CMD + "})().includes('cmd hold')", 20, "UAV 1 commanded to hold")
    drv.find_element("id", "btn-resume").click()
    wait_js(drv, "return " + repr("ok") + " === (function(){" + ACTION_STATE % "resume" + "})()", 15,
            "resume acknowledged by the GCS")
    wait_js(drv, "return (function(){" + UAV_CMD + "})().includes('cmd search')", 20, "UAV 1 searching again")


def test_real_mission_send_home_makes_the_simulator_rtl(real_mission):
    drv = real_mission["driver"]
    wait_js(drv, "return document.getElementById('send-home-1')", 30, "UAV 1 card")
    drv.find_element("id", "send-home-1").click()
    wait_js(drv, "return " + repr("ok") + " === (function(){" + ACTION_STATE % "send home" + "})()", 15,
            "send_home acknowledged by the GCS")
    wait_js(drv, "const m = document.getElementById('uav-mode-1'); return m && m.textContent === 'RTL'", 40,
            "UAV 1 in RTL (the simulator's mode through the agent)")
    sim = real_mission["procs"]["sim-uav"]
    t_end = time.time() + 10
    while "mode RTL" not in sim.output() and time.time() < t_end:
        time.sleep(0.2)
    assert "mode RTL" in sim.output(), sim.output()[-2000:]
    wait_js(drv, "return [...document.querySelectorAll('#alerts li')].some(l => l.dataset.kind === 'uav_return')",
            10, "return alert")
    save_screenshot(drv, real_mission["tmp"], "web_map_real_mission_rtl.png")

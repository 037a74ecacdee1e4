"""``valun detector serve`` against a real router: captures in, georeferenced
detections out; failed captures and bad images are counted and skipped."""
from __future__ import annotations

import threading
import time

import cv2
import pytest

from services.detector.tiling import WEIGHTS_PATH
from shared.camera import nadir_quaternion
from shared.geo import haversine_m
from shared.keys import Keys
from shared.messages import Detection, ImageCapture, ServiceStatus
from shared.scenario import load_scenario
from shared.render import SceneObject, render_capture

pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(not WEIGHTS_PATH.exists(), reason="no shipped weights")]


def test_serve_publishes_georeferenced_detections(services, bus, tmp_path):
    sc = load_scenario("valun_bay")
    keys = Keys(sc.name)
    proc = services.start("detector", "serve", "--scenario", "valun_bay", "--threads", "1",
                          "--status-interval", "0.5")
    got: list[Detection] = []
    lock = threading.Lock()

    def on_det(key, msg):
        with lock:
            got.append(msg)

    bus.subscribe(keys.detection("*"), on_det, expect=Detection)
    proc.wait_for("valun detector ready", 90)

    uav_x, uav_y, heading = 800.0, -1500.0, 60.0
    q = nadir_quaternion(heading)
    truth = [(uav_x + 10.0, uav_y + 5.0), (uav_x - 20.0, uav_y - 8.0), (uav_x + 30.0, uav_y - 12.0)]
    objs = [SceneObject("target", x, y, 15.0 * i, i) for i, (x, y) in enumerate(truth)]
    img, labels = render_capture(sc.camera, uav_x, uav_y, 75.0, q, objs, seed=77, width_px=sc.camera.render_w_px)
    assert len(labels) == 3
    good = tmp_path / "cap-1.jpg"
    cv2.imwrite(str(good), img)
    bad = tmp_path / "cap-2.jpg"
    bad.write_bytes(good.read_bytes()[:5000])  # truncated
    lat, lon = sc.frame.to_latlon(uav_x, uav_y)

    def cap(idx: int, url: str, success: bool = True) -> ImageCapture:
        return ImageCapture(uav_id=1, capture_id=f"1-{idx}", image_index=idx, t_s=time.time(), lat=lat, lon=lon,
                            alt_m=75.0, q_wxyz=q, heading_deg=heading, success=success, file_url=url)

    time.sleep(0.5)
    bus.publish(keys.uav_capture(1), cap(0, "", success=False))
    bus.publish(keys.uav_capture(1), cap(2, str(bad)))
    bus.publish(keys.uav_capture(1), cap(3, str(tmp_path / "missing.jpg")))
    bus.publish(keys.uav_capture(1), cap(1, good.as_uri()))
    t_end = time.time() + 60
    while time.time() < t_end:
        with lock:
            if len([d for d in got if d.cls == "target"]) >= 3:
                break
        time.sleep(0.1)
    time.sleep(0.5)
    with lock:
        targets = [d for d in got if d.cls == "target"]
    assert len(targets) >= 2, proc.output()[-2000:]
    for d in targets:
        assert d.capture_id == "1-1" and d.uav_id == 1 and d.box_px.shape == (4,)
        errs = [haversine_m(d.lat, d.lon, *sc.frame.to_latlon(x, y)) for x, y in truth]
        assert min(errs) <= 3.0, errs
    # the counters: one failed capture, two bad images, one processed
    status = None
    t_end = time.time() + 10
    while time.time() < t_end:
        sts = bus.get_latest(keys.status("detector"), expect=ServiceStatus)
        if sts and sts[0].counters.get("processed", 0) >= 1 and sts[0].counters.get("bad_images", 0) >= 2:
            status = sts[0]
            break
        time.sleep(0.3)
    assert status is not None, proc.output()[-2000:]
    assert status.counters["failed_captures"] == 1
    assert bus.alive_now(keys.alive("detector", "*"))
    assert proc.stop() == 0

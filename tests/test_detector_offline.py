"""``valun detect``: a folder of images (+ a capture journal) -> GeoJSON, CSV, contact
sheet; bad images are reported and skipped."""
from __future__ import annotations

import csv
import json

import cv2
import pytest

from services.detector.tiling import WEIGHTS_PATH
from shared.camera import nadir_quaternion
from shared.geo import haversine_m
from shared.messages import ImageCapture, to_jsonable
from shared.scenario import load_scenario
from simulators.uav.render import SceneObject, render_capture

pytestmark = pytest.mark.skipif(not WEIGHTS_PATH.exists(), reason="no shipped weights")


def test_offline_run(tmp_path):
    from services.detector.offline import CSV_HEADER, run

    sc = load_scenario("valun_bay")
    imgs = tmp_path / "images"
    imgs.mkdir()
    journal = []
    truth = {}
    w = sc.camera.render_w_px
    for i in range(2):
        x, y, hd = 300.0 * i, 200.0, 90.0 * i
        q = nadir_quaternion(hd)
        board = (x + 8.0, y - 6.0)
        img, _ = render_capture(sc.camera, x, y, 75.0, q, [SceneObject("target", *board, 10.0)], seed=900 + i,
                                width_px=w)
        name = f"IMG_{i:04d}.jpg"
        cv2.imwrite(str(imgs / name), img)
        lat, lon = sc.frame.to_latlon(x, y)
        truth[name] = sc.frame.to_latlon(*board)
        journal.append(to_jsonable(ImageCapture(1, f"1-{i}", i, 0.0, lat, lon, 75.0, q, hd, True,
                                                file_url=str(imgs / name))))
    (imgs / "IMG_0002.jpg").write_bytes((imgs / "IMG_0000.jpg").read_bytes()[:3000])   # truncated
    cv2.imwrite(str(imgs / "IMG_0003.jpg"), img)                                       # no telemetry
    log = tmp_path / "captures.jsonl"
    log.write_text("\n".join(json.dumps(r) for r in journal) + "\n")
    out = tmp_path / "out" / "detections.geojson"
    summary = run(imgs, out, log, show_progress=False)
    assert summary["images"] == 4
    assert "IMG_0002.jpg" in summary["problems"] and "IMG_0003.jpg" in summary["problems"]
    with open(out.with_name("detections.csv")) as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == CSV_HEADER == ["image", "class", "score", "x_min", "y_min", "x_max", "y_max", "lat", "lon"]
    boards = [r for r in rows[1:] if r[1] == "target"]
    for name, (la, lo) in truth.items():
        mine = [r for r in boards if r[0] == name]
        assert mine, f"no board found in {name}"
        assert min(haversine_m(float(r[7]), float(r[8]), la, lo) for r in mine) <= 3.0
    assert all(r[7] == "" for r in rows[1:] if r[0] == "IMG_0003.jpg")
    gj = json.loads(out.read_text())
    assert gj["type"] == "FeatureCollection" and len(gj["features"]) == len(rows) - 1
    assert cv2.imread(summary["contact_sheet"]) is not None

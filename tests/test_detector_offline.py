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
from shared.render import SceneObject, render_capture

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
    summary = run(imgs, out, log, threads=1, show_progress=False)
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


def test_tlog_telemetry(tmp_path, monkeypatch):
    """CAMERA_IMAGE_CAPTURED messages of a MAVLink 2 .tlog (8-byte timestamp + frame)."""
    import struct

    monkeypatch.setenv("MAVLINK20", "1")
    from pymavlink.dialects.v20 import common as mavlink2

    from services.detector.offline import match_pose, read_tlog

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=100)
    q = nadir_quaternion(45.0)
    frames = [mav.heartbeat_encode(2, 3, 0, 0, 4).pack(mav)]
    for i in range(3):
        frames.append(mav.camera_image_captured_encode(1000 * i, 0, 0, 449300000 + i, 143700000, 80000, 75000,
                                                       list(q), i, 1, f"file:///img/IMG_{i:04d}.jpg".encode()).pack(mav))
    frames.append(mav.camera_image_captured_encode(5000, 0, 0, 0, 0, 0, 0, [1, 0, 0, 0], 9, 0, b"").pack(mav))  # failed
    path = tmp_path / "flight.tlog"
    path.write_bytes(b"".join(struct.pack(">Q", 1_700_000_000_000_000 + k) + f for k, f in enumerate(frames)))
    poses = read_tlog(path)
    assert [p.image_index for p in poses] == [0, 1, 2]
    p = poses[1]
    assert p.lat == pytest.approx(44.9300001) and p.alt_m == pytest.approx(75.0)
    assert p.heading_deg == pytest.approx(45.0) and p.name == "IMG_0001.jpg"
    by_name = {x.name: x for x in poses}
    by_index = {x.image_index: x for x in poses}
    assert match_pose("IMG_0002.jpg", by_name, by_index) is poses[2]
    assert match_pose("DJI_0001.JPG", by_name, by_index) is poses[1]   # by the number in the name
    assert match_pose("IMG_0042.jpg", by_name, by_index) is None


def test_agent_journal_telemetry(tmp_path):
    """The UAV agent's msgpack journal: ImageCapture entries (telemetry and failed
    captures skipped, re-sent duplicates merged)."""
    import msgpack

    from services.detector.offline import read_telemetry
    from shared.messages import UavTelemetry, encode

    q = nadir_quaternion(10.0)
    recs = [UavTelemetry(1, 0.0, 44.9, 14.3, 75.0, 10.0, 8.0, 1.0, 900.0, "GUIDED", True)]
    for i in range(2):
        recs.append(ImageCapture(1, f"1-{i}", i, float(i), 44.93, 14.37 + i * 1e-4, 75.0, q, 10.0, True,
                                 file_url=f"file:///imgs/IMG_{i:04d}.jpg"))
    recs.append(recs[-1])   # re-sent after an outage
    recs.append(ImageCapture(1, "1-2", 2, 2.0, 44.93, 14.37, 75.0, q, 10.0, False))
    path = tmp_path / "uav1-journal.msgpack"
    with open(path, "wb") as fh:
        for k, m in enumerate(recs):
            fh.write(msgpack.packb({"seq": k + 1, "key": "valun/x/uav/1/capture", "t": 0.0, "msg": encode(m)},
                                   use_bin_type=True))
        fh.write(msgpack.packb({"ack": 2}))
        fh.write(b"\x85\xa3seq")  # torn last record
    poses = read_telemetry(path)
    assert [(p.image_index, p.name) for p in poses] == [(0, "IMG_0000.jpg"), (1, "IMG_0001.jpg")]
    assert poses[1].lon == pytest.approx(14.3701) and poses[1].q_wxyz.shape == (4,)

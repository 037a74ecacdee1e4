"""``valun detect``: offline detection over a folder of images, as in the paper after the
missions.

    valun detect --images DIR [--telemetry LOG] --out detections.geojson

Writes the GeoJSON (one Point feature per georeferenced detection, properties: image,
class, score, box), ``detections.csv`` beside it (header
``image,class,score,x_min,y_min,x_max,y_max,lat,lon``; pixels in the original image,
lat/lon empty without telemetry) and a contact sheet ``<out stem>_contact_sheet.jpg``
with a crop of every detection. A progress bar goes to stderr.

Telemetry, matched to images by file name (then by image index):
- a MAVLink ``.tlog``: its CAMERA_IMAGE_CAPTURED messages (position, relative altitude,
  attitude quaternion, image index, file URL);
- the agent's journal (``uav<N>-journal.msgpack`` in its state dir: msgpack entries
  whose ``msg`` is a shared.messages-encoded ImageCapture);
- JSON lines of ImageCapture records (the fields of shared.messages.ImageCapture, e.g.
  as written by shared.messages.to_jsonable).
Bad input (an unreadable or truncated image, an image without telemetry) is reported
per image and skipped; the run finishes.
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from services.detector.service import path_from_url, read_image

log = logging.getLogger("valun.detect")

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")
CSV_HEADER = ["image", "class", "score", "x_min", "y_min", "x_max", "y_max", "lat", "lon"]


@dataclass
class Pose:
    """Telemetry at one capture."""

    lat: float
    lon: float
    alt_m: float
    q_wxyz: np.ndarray
    heading_deg: float = math.nan
    image_index: int = -1
    name: str = ""


def _heading_from_q(q: np.ndarray) -> float:
    """Direction (deg from north) of the image's top on the ground: Euler yaw is
    degenerate for a camera looking straight down."""
    from shared.camera import quat_to_matrix
    if not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-6:
        return math.nan
    top = quat_to_matrix(q) @ np.array([0.0, 0.0, -1.0])  # image top = gimbal -z, in NED
    if math.hypot(top[0], top[1]) < 1e-6:
        return math.nan
    return math.degrees(math.atan2(top[1], top[0])) % 360.0


def read_tlog(path: Path) -> list[Pose]:
    """CAMERA_IMAGE_CAPTURED messages of a MAVLink telemetry log."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    while True:
        m = conn.recv_match(type="CAMERA_IMAGE_CAPTURED", blocking=False)
        if m is None:
            break
        if getattr(m, "capture_result", 1) != 1:
            continue
        q = np.array(m.q, float)
        url = m.file_url if isinstance(m.file_url, str) else bytes(m.file_url).decode(errors="replace")
        out.append(Pose(m.lat / 1e7, m.lon / 1e7, m.relative_alt / 1000.0, q, _heading_from_q(q), int(m.image_index),
                        Path(url.rstrip("\x00")).name if url else ""))
    return out


def read_journal(path: Path) -> list[Pose]:
    """ImageCapture records, one JSON object per line (nested under "msg" or "data" too)."""
    out = []
    for i, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        try:
            r = json.loads(line)
            for k in ("msg", "data", "capture"):
                if isinstance(r.get(k), dict) and "lat" in r[k]:
                    r = r[k]
            if r.get("success") is False:
                continue
            q = np.array(r.get("q_wxyz") or [], float)
            hd = float(r.get("heading_deg", math.nan) if r.get("heading_deg") is not None else math.nan)
            out.append(Pose(float(r["lat"]), float(r["lon"]), float(r["alt_m"]), q, hd,
                            int(r.get("image_index", -1)), path_from_url(r.get("file_url", "")).name))
        except (ValueError, KeyError, TypeError) as exc:
            log.warning("%s line %d: not a capture record (%s)", path, i, exc)
    return out


def _pose_of_capture(cap) -> Pose:
    q = np.asarray(cap.q_wxyz, float).reshape(-1)
    return Pose(cap.lat, cap.lon, cap.alt_m, q, cap.heading_deg, cap.image_index, path_from_url(cap.file_url).name)


def read_agent_journal(path: Path) -> list[Pose]:
    """ImageCapture records of the UAV agent's journal (services/uav_agent/journal.py: a
    msgpack stream of {"seq", "key", "t", "msg"} entries, msg in the shared codec)."""
    import msgpack

    from shared.messages import DecodeError, ImageCapture, decode

    out, bad = [], 0
    with open(path, "rb") as fh:
        try:
            for rec in msgpack.Unpacker(fh, raw=False):
                if not isinstance(rec, dict) or "msg" not in rec:
                    continue
                try:
                    msg = decode(rec["msg"])
                except DecodeError:
                    bad += 1
                    continue
                if isinstance(msg, ImageCapture) and msg.success:
                    out.append(_pose_of_capture(msg))
        except Exception as exc:  # a torn last record: keep what was read
            log.warning("%s: unreadable after %d captures (%s)", path, len(out), exc)
    if bad:
        log.warning("%s: %d undecodable records skipped", path, bad)
    # a capture re-sent after an outage appears twice: keep one per image
    return list({(p.image_index, p.name): p for p in out}.values())


def read_telemetry(path: Path) -> list[Pose]:
    """Capture poses from a MAVLink .tlog, the agent's msgpack journal or JSON lines."""
    if path.suffix.lower() in (".tlog", ".bin", ".mavlink"):
        return read_tlog(path)
    if path.suffix.lower() in (".msgpack", ".journal"):
        return read_agent_journal(path)
    return read_journal(path)


def _index_from_name(name: str) -> int | None:
    m = re.findall(r"(\d+)", Path(name).stem)
    return int(m[-1]) if m else None


def match_pose(name: str, poses_by_name: dict[str, Pose], poses_by_index: dict[int, Pose]) -> Pose | None:
    if name in poses_by_name:
        return poses_by_name[name]
    idx = _index_from_name(name)
    return poses_by_index.get(idx) if idx is not None else None


class Progress:
    """A plain text progress bar on stderr."""

    def __init__(self, total: int, width: int = 30) -> None:
        self.total, self.width, self.t0 = max(total, 1), width, time.perf_counter()

    def update(self, done: int, note: str = "") -> None:
        frac = done / self.total
        bar = "#" * int(frac * self.width)
        el = time.perf_counter() - self.t0
        eta = el / done * (self.total - done) if done else 0.0
        sys.stderr.write(f"\r[{bar:<{self.width}}] {done}/{self.total} {el:.0f}s eta {eta:.0f}s {note[:40]:<40}")
        sys.stderr.flush()
        if done >= self.total:
            sys.stderr.write("\n")


def contact_sheet(items: list[tuple[np.ndarray, str]], path: Path, cell: int = 160, cols: int = 8) -> None:
    """A grid of detection crops with their captions."""
    if not items:
        sheet = np.full((cell, cell * 2, 3), 40, np.uint8)
        cv2.putText(sheet, "no detections", (10, cell // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (230, 230, 230), 1)
        cv2.imwrite(str(path), sheet)
        return
    rows = math.ceil(len(items) / cols)
    sheet = np.full((rows * (cell + 18), min(cols, len(items)) * cell, 3), 30, np.uint8)
    for k, (crop, cap) in enumerate(items):
        r, c = divmod(k, cols)
        th = cv2.resize(crop, (cell, cell), interpolation=cv2.INTER_AREA if crop.shape[0] > cell else cv2.INTER_NEAREST)
        y, x = r * (cell + 18), c * cell
        sheet[y:y + cell, x:x + cell] = th
        cv2.putText(sheet, cap, (x + 3, y + cell + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (235, 235, 235), 1)
    cv2.imwrite(str(path), sheet)


def _crop(img: np.ndarray, box: np.ndarray, min_px: int = 48) -> np.ndarray:
    h, w = img.shape[:2]
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    half = max(box[2] - box[0], box[3] - box[1], min_px / 2) * 1.2
    x0, y0 = int(max(cx - half, 0)), int(max(cy - half, 0))
    x1, y1 = int(min(cx + half, w)), int(min(cy + half, h))
    crop = img[y0:y1, x0:x1].copy()
    b = (box - np.array([x0, y0, x0, y0])).round().astype(int)
    cv2.rectangle(crop, (b[0], b[1]), (b[2], b[3]), (0, 0, 255), max(1, crop.shape[0] // 80))
    return crop


def run(images_dir: Path, out: Path, telemetry: Path | None, scenario: str = "valun_bay", weights: str = "",
        threads: int = 2, max_sheet: int = 200, show_progress: bool = True) -> dict:
    from services.detector.georef import pixel_to_latlon
    from services.detector.tiling import Detector
    from shared.camera import ground_sampling_distance_m
    from shared.scenario import load_scenario

    camera = load_scenario(scenario).camera
    detector = Detector(weights or None, threads=threads)
    poses: list[Pose] = []
    if telemetry is not None:
        try:
            poses = read_telemetry(telemetry)
        except Exception as exc:  # a broken log must not stop a detection-only run
            log.error("cannot read telemetry %s: %s; detections will have no lat/lon", telemetry, exc)
    by_name = {p.name: p for p in poses if p.name}
    by_index = {p.image_index: p for p in poses if p.image_index >= 0}
    files = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) if images_dir.is_dir() else []
    if not images_dir.is_dir():
        log.error("%s is not a folder", images_dir)
    problems: dict[str, str] = {}
    rows: list[list] = []
    features = []
    sheet: list[tuple[np.ndarray, str]] = []
    bar = Progress(len(files)) if show_progress else None
    for k, f in enumerate(files):
        img = read_image(f)
        if img is None:
            problems[f.name] = "unreadable or truncated image"
            log.error("%s: unreadable or truncated image: skipped", f.name)
        else:
            pose = match_pose(f.name, by_name, by_index) if poses else None
            if telemetry is not None and pose is None:
                problems[f.name] = "no telemetry for this image (detected without lat/lon)"
                log.warning("%s: no telemetry: detections without lat/lon", f.name)
            w = img.shape[1]
            alt = pose.alt_m if pose and pose.alt_m > 1 else camera.nominal_altitude_m
            dets = detector.detect(img, gsd_m=ground_sampling_distance_m(camera, alt, w))
            lats = lons = [math.nan] * len(dets)
            if pose is not None and dets:
                cu = np.array([(d.x_min + d.x_max) / 2 for d in dets])
                cv = np.array([(d.y_min + d.y_max) / 2 for d in dets])
                try:
                    la, lo = pixel_to_latlon(camera, cu, cv, pose.lat, pose.lon, alt, pose.q_wxyz, pose.heading_deg,
                                             image_w_px=w)
                    lats, lons = np.atleast_1d(la).tolist(), np.atleast_1d(lo).tolist()
                except ValueError as exc:
                    problems[f.name] = f"bad telemetry: {exc}"
            for d, la, lo in zip(dets, lats, lons):
                has = math.isfinite(la) and math.isfinite(lo)
                rows.append([f.name, d.cls, f"{d.score:.4f}", f"{d.x_min:.1f}", f"{d.y_min:.1f}", f"{d.x_max:.1f}",
                             f"{d.y_max:.1f}", f"{la:.7f}" if has else "", f"{lo:.7f}" if has else ""])
                features.append({"type": "Feature",
                                 "geometry": {"type": "Point", "coordinates": [round(lo, 7), round(la, 7)]} if has else None,
                                 "properties": {"image": f.name, "class": d.cls, "score": round(d.score, 4),
                                                "box_px": [round(float(v), 1) for v in d.box]}})
                if len(sheet) < max_sheet:
                    sheet.append((_crop(img, d.box), f"{d.cls} {d.score:.2f} {f.stem[:10]}"))
        if bar:
            bar.update(k + 1, f.name)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"type": "FeatureCollection", "features": features}, indent=1))
    csv_path = out.with_name("detections.csv")
    with open(csv_path, "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(CSV_HEADER)
        wr.writerows(rows)
    sheet_path = out.with_name(f"{out.stem}_contact_sheet.jpg")
    contact_sheet(sheet, sheet_path)
    summary = {"images": len(files), "processed": len(files) - sum(1 for v in problems.values() if "unreadable" in v),
               "detections": len(rows), "georeferenced": sum(1 for r in rows if r[7]), "problems": problems,
               "geojson": str(out), "csv": str(csv_path), "contact_sheet": str(sheet_path)}
    return summary


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="valun detect", description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", required=True, help="folder of images")
    ap.add_argument("--telemetry", help="MAVLink .tlog or the agent's capture journal (JSON lines)")
    ap.add_argument("--out", default="detections.geojson")
    ap.add_argument("--scenario", default="valun_bay", help="camera model (intrinsics)")
    ap.add_argument("--weights", default="")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    summary = run(Path(a.images), Path(a.out), Path(a.telemetry) if a.telemetry else None, a.scenario, a.weights,
                  a.threads, show_progress=not a.no_progress)
    for name, why in summary["problems"].items():
        print(f"{name}: {why}", file=sys.stderr)
    print(json.dumps({k: v for k, v in summary.items() if k != "problems"} | {"problems": len(summary["problems"])}))
    return 0

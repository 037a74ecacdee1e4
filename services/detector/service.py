"""``valun detector serve``: the live detector service (on the land unit, deploy/manifest.py).

    valun detector serve --scenario S [--weights PATH] [--threads 2] [--device cpu|cuda]

Subscribes to every UAV's ImageCapture (``keys.uav_capture('*')``), reads the image
(``file_url``: a ``file://`` URL or a plain path written by the UAV simulator or the
agent), runs tiled two-scale inference (services.detector.tiling), georeferences each
detection from the capture's position, altitude and attitude (services.detector.georef)
and publishes one Detection per object on ``keys.detection(uav_id)``.

Failed captures (``success`` False) are skipped and counted; unreadable or truncated
images are logged, counted (``bad_images``) and skipped; the service keeps running. A
capture already processed (same ``capture_id``, e.g. re-sent from the agent's journal
after an outage) is not processed twice. ServiceStatus with the counters goes on
``keys.status('detector')`` every ``--status-interval`` wall seconds.
"""
from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections import Counter, deque
from pathlib import Path
from urllib.parse import unquote, urlparse

import cv2
import numpy as np

from shared.bus import Bus
from shared.camera import ground_sampling_distance_m
from shared.clock import MissionClock
from shared.keys import Keys
from shared.lifecycle import stop_on_signals
from shared.messages import Detection, ImageCapture, ServiceStatus
from shared.scenario import load_scenario

log = logging.getLogger("valun.detector.service")
SERVICE = "detector"


def path_from_url(file_url: str) -> Path:
    """``file:///a/b.jpg`` or a plain path -> Path."""
    if file_url.startswith("file:"):
        p = urlparse(file_url)
        return Path(unquote(p.path))
    return Path(file_url)


def read_image(path: Path) -> np.ndarray | None:
    """The image, or None when it is missing, unreadable or truncated."""
    try:
        data = np.fromfile(str(path), np.uint8)
    except OSError:
        return None
    if data.size == 0:
        return None
    # a JPEG cut short still decodes (grey bottom) in OpenCV: require the end-of-image
    # marker near the end (some cameras append a little data after it)
    if data[:2].tobytes() == b"\xff\xd8" and b"\xff\xd9" not in data[-16384:].tobytes():
        return None
    img = cv2.imdecode(data, cv2.IMREAD_COLOR)
    return img


def detections_for_capture(detector, camera, cap: ImageCapture, img: np.ndarray) -> list[Detection]:
    """Detect and georeference the objects in one capture's image."""
    from services.detector.georef import pixel_to_latlon

    w = img.shape[1]
    alt = cap.alt_m if math.isfinite(cap.alt_m) and cap.alt_m > 1.0 else camera.nominal_altitude_m
    dets = detector.detect(img, gsd_m=ground_sampling_distance_m(camera, alt, w))
    out = []
    if not dets:
        return out
    cu = np.array([(d.x_min + d.x_max) / 2 for d in dets])
    cv = np.array([(d.y_min + d.y_max) / 2 for d in dets])
    try:
        lat, lon = pixel_to_latlon(camera, cu, cv, cap.lat, cap.lon, alt, cap.q_wxyz, cap.heading_deg, image_w_px=w)
    except ValueError:
        lat = lon = np.full(len(dets), math.nan)
    for d, la, lo in zip(dets, np.atleast_1d(lat), np.atleast_1d(lon)):
        out.append(Detection(capture_id=cap.capture_id, uav_id=cap.uav_id, t_s=cap.t_s, cls=d.cls,
                             score=round(float(d.score), 4), box_px=d.box.astype(np.float32),
                             lat=float(la), lon=float(lo), image=cap.file_url))
    return out


class DetectorService:
    def __init__(self, args: argparse.Namespace) -> None:
        from services.detector.tiling import Detector

        self.args = args
        self.scenario = load_scenario(args.scenario)
        self.keys = Keys(self.scenario.name)
        self.clock = MissionClock.from_env()
        self.detector = Detector(args.weights or None, device=args.device or None, threads=args.threads,
                                 bf16=args.bf16)
        self.counters: Counter[str] = Counter()
        self.lock = threading.Lock()
        self.seen: deque[str] = deque(maxlen=10_000)
        self.seen_set: set[str] = set()
        self.latency: deque[float] = deque(maxlen=50)
        self.stop = threading.Event()
        self.bus: Bus | None = None
        self.sub = None

    def count(self, name: str, n: int = 1) -> None:
        with self.lock:
            self.counters[name] += n

    def on_capture(self, key: str, cap: ImageCapture) -> None:
        self.count("captures")
        if not cap.success:
            self.count("failed_captures")
            return
        if cap.capture_id in self.seen_set:
            self.count("duplicates")
            return
        if len(self.seen) == self.seen.maxlen:
            self.seen_set.discard(self.seen[0])
        self.seen.append(cap.capture_id)
        self.seen_set.add(cap.capture_id)
        if not cap.file_url:
            self.count("bad_images")
            log.error("capture %s has no image file: skipped", cap.capture_id)
            return
        path = path_from_url(cap.file_url)
        t0 = time.perf_counter()
        img = read_image(path)
        if img is None:
            self.count("bad_images")
            log.error("capture %s: image %s missing, unreadable or truncated: skipped", cap.capture_id, path)
            return
        dets = detections_for_capture(self.detector, self.scenario.camera, cap, img)
        for d in dets:
            self.bus.publish(self.keys.detection(cap.uav_id), d)
        dt = time.perf_counter() - t0
        self.latency.append(dt)
        self.count("processed")
        self.count("detections", len(dets))
        log.info("capture %s: %d detections in %.2f s", cap.capture_id, len(dets), dt)

    def status(self, state: str) -> ServiceStatus:
        with self.lock:
            counters = dict(self.counters)
        for k, v in self.bus.counters.items():
            counters[f"bus_{k}"] = int(v)
        lat = list(self.latency)
        return ServiceStatus(SERVICE, self.args.instance, self.clock.now(), state, counters,
                             {"mean_latency_s": round(float(np.mean(lat)), 3) if lat else None,
                              # captures waiting for inference (an accelerated mission outruns the CPU)
                              "queue": self.sub.queue.qsize() if self.sub is not None else 0,
                              "weights": str(self.detector.weights_path), "thresholds": self.detector.thresholds,
                              "device": str(self.detector.device)})

    def run(self) -> int:
        self.bus = Bus()
        self.bus.alive(self.keys.alive(SERVICE, self.args.instance))
        # one worker thread: captures are processed in arrival order; the queue absorbs bursts
        self.sub = self.bus.subscribe(self.keys.uav_capture("*"), self.on_capture, expect=ImageCapture, maxsize=1000)
        status_key = self.keys.status(SERVICE)
        self.bus.publish_state(status_key, self.status("running"))
        print(f"valun {SERVICE} ready", flush=True)
        try:
            while not self.stop.wait(self.args.status_interval):
                self.bus.publish_state(status_key, self.status("running"))
        finally:
            try:
                self.bus.publish_state(status_key, self.status("stopping"))
            except Exception:
                pass
            log.info("stopping: %s", dict(self.counters))
            self.bus.close()
        return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="valun detector serve", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--weights", default="", help="model weights (default: the shipped ones)")
    ap.add_argument("--device", default="", help="cpu | cuda (default: cuda when present)")
    ap.add_argument("--threads", type=int, default=2, help="CPU threads for inference")
    ap.add_argument("--bf16", action="store_true", help="bfloat16 inference (faster on AMX CPUs and GPUs)")
    ap.add_argument("--instance", default="1")
    ap.add_argument("--status-interval", type=float, default=2.0)
    return ap


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    svc = DetectorService(args)
    stop_on_signals(svc.stop)
    return svc.run()

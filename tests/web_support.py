"""Helpers of the web map tests (tests/test_web_*.py): start ``valun web``, follow its
WebSocket stream like the page does, and build the messages the other services publish."""
from __future__ import annotations

import asyncio
import json
import re
import threading
import time
from pathlib import Path
from typing import Any, Callable

import aiohttp
import numpy as np

from shared.messages import (Detection, DrifterFix, FieldSnapshot, FlowField, GridSpec, ImageCapture, UavTelemetry)


def start_web(services, tmp_path: Path, env: dict[str, str] | None = None, *extra: str):
    """Start ``valun web --port 0`` wired to the services' router; returns (proc, base_url)."""
    p = services.start("web", "--scenario", "valun_bay", "--port", "0", "--state-dir", str(tmp_path / "web-state"),
                       *extra, env=env)
    p.wait_for("valun web ready", 60)
    url = re.search(r"valun web ready (http://\S+)", p.output()).group(1)
    return p, url


class WsProbe:
    """A WebSocket client of the web server on its own thread, merging updates as the page does."""

    def __init__(self, base_url: str) -> None:
        self.url = base_url.replace("http://", "ws://") + "ws"
        self.sections: dict[str, Any] = {}
        self.captures: list[dict[str, Any]] = []
        self.alerts: list[dict[str, Any]] = []
        self.messages = 0
        self.fulls = 0
        self.received: list[tuple[float, dict[str, Any]]] = []
        self.cond = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self._thread.start()

    async def _run(self) -> None:
        async with aiohttp.ClientSession() as s:
            while not self._stop:
                try:
                    async with s.ws_connect(self.url, heartbeat=5) as ws:
                        async for m in ws:
                            if self._stop:
                                return
                            if m.type == aiohttp.WSMsgType.TEXT:
                                self._apply(json.loads(m.data))
                except aiohttp.ClientError:
                    await asyncio.sleep(0.3)

    def _apply(self, msg: dict[str, Any]) -> None:
        with self.cond:
            self.messages += 1
            if msg["type"] == "full":
                self.fulls += 1
                self.sections, self.captures = {}, []
            self.sections.update(msg.get("sections", {}))
            self.captures.extend(msg.get("captures", []))
            if "alerts" in msg:
                self.alerts = msg["alerts"]
            self.received.append((time.time(), msg))
            self.cond.notify_all()

    def wait(self, pred: Callable[["WsProbe"], Any], timeout_s: float = 10.0, what: str = "") -> Any:
        t_end = time.time() + timeout_s
        with self.cond:
            while True:
                try:
                    v = pred(self)
                except (KeyError, TypeError, IndexError, StopIteration):
                    v = None
                if v:
                    return v
                left = t_end - time.time()
                if left <= 0:
                    raise TimeoutError(f"web stream: no {what or pred} within {timeout_s}s; sections: "
                                       f"{json.dumps(self.sections)[:1500]} alerts: {self.alerts}")
                self.cond.wait(min(left, 0.2))

    def close(self) -> None:
        self._stop = True


# --- messages as the other services publish them ---------------------------------------

def telemetry(scenario, uav_id: int, t_s: float, x: float, y: float, **kw) -> UavTelemetry:
    lat, lon = scenario.frame.to_latlon(x, y)
    base = dict(uav_id=uav_id, t_s=t_s, lat=lat, lon=lon, alt_m=75.0, heading_deg=90.0, speed_mps=8.0,
                battery_frac=0.8, battery_remaining_s=900.0, mode="GUIDED", armed=True, link_quality=1.0,
                state="search")
    base.update(kw)
    return UavTelemetry(**base)


def snapshot(scenario, t_s: float, eta: float, found: float, peak_xy=(-1500.0, -1400.0)) -> FieldSnapshot:
    """A Gaussian blob of undetected-target probability on a 100 m grid of the box."""
    x0, y0, x1, y1 = scenario.domain.box_m.bounds
    g = GridSpec(x0, y0, 100.0, int((x1 - x0) // 100), int((y1 - y0) // 100))
    X, Y = np.meshgrid(x0 + (np.arange(g.nx) + 0.5) * 100, y0 + (np.arange(g.ny) + 0.5) * 100)
    m = np.exp(-((X - peak_xy[0]) ** 2 + (Y - peak_xy[1]) ** 2) / (2 * 300.0 ** 2))
    m = (m / m.sum() * (1 - eta)).astype(np.float32)
    return FieldSnapshot(t_s, g, m, eta, 0.0, found, 1.2, captures_applied=int(eta * 100))


def flow(scenario, t_s: float, status: str = "ok") -> FlowField:
    sg = scenario.flow_grid
    u = np.where(sg.sea, 0.08, 0.0).astype(np.float32)
    v = np.where(sg.sea, -0.05, 0.0).astype(np.float32)
    return FlowField(t_s, GridSpec(sg.x0_m, sg.y0_m, sg.cell_m, sg.nx, sg.ny), u, v, status=status, E_d_mps=0.021,
                     validation_error_mps=0.034, S_m=48.0, D_m2s=1.1, n_fit=9, n_validation=3)


def fix(scenario, drifter_id: int, t_s: float, x: float, y: float) -> DrifterFix:
    lat, lon = scenario.frame.to_latlon(x, y)
    return DrifterFix(drifter_id, 972000000 + drifter_id, t_s, lat, lon, x, y, 0.09, 120.0, 0.078, -0.045,
                      0.08, -0.04, role="fit")


def capture(scenario, uav_id: int, index: int, t_s: float, x: float, y: float, ok: bool, image: Path | None,
            heading_deg: float = 90.0) -> ImageCapture:
    from shared.camera import footprint_enu, nadir_quaternion

    lat, lon = scenario.frame.to_latlon(x, y)
    q = nadir_quaternion(heading_deg)
    fp = footprint_enu(scenario.camera, x, y, 75.0, q)
    fp_lat, fp_lon = scenario.frame.to_latlon(fp[:, 0], fp[:, 1])
    return ImageCapture(uav_id, f"{uav_id}-{index}", index, t_s, lat, lon, 75.0, q, heading_deg, ok,
                        file_url=f"file://{image}" if image else "",
                        footprint_latlon=np.stack([fp_lat, fp_lon], axis=1) if ok else np.zeros((0, 2)))


def write_sea_image(path: Path, w: int = 1320, h: int = 743, box=(600, 300, 640, 330)) -> Path:
    """A sea-coloured image with an orange board at ``box`` (pixels of this file)."""
    import cv2

    img = np.full((h, w, 3), (120, 80, 30), np.uint8)
    rng = np.random.default_rng(3)
    img = np.clip(img + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)
    x0, y0, x1, y1 = box
    img[y0:y1, x0:x1] = (0, 140, 255)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)
    return path


def detection(scenario, cap: ImageCapture, x: float, y: float, box_full_px, cls: str = "target",
              score: float = 0.91) -> Detection:
    lat, lon = scenario.frame.to_latlon(x, y)
    return Detection(cap.capture_id, cap.uav_id, cap.t_s, cls, score, np.asarray(box_full_px, np.float32), lat, lon)

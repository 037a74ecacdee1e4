"""``valun web``: the live GCS map in the browser.

An aiohttp server (asyncio, main thread) serves the page (static/), the scenario's map
data and a WebSocket stream of the operator picture; a bus bridge thread subscribes to
the mission's keys through shared.bus and feeds services.web.state.OperatorPicture.
Every ``PUSH_INTERVAL_S`` the server sends each browser the parts of the picture that
changed since its last update, so what the page shows is at most that old (plus the
bus's own delay). The m field travels as a PNG (``/api/field.png``), detection crops
as JPEG (``/api/thumb/<id>.jpg``).

Operator actions (``POST /api/action``) are published as OperatorAction on
``keys.operator_action(owner)``: ``gcs`` owns send_home / pause / resume, this service
owns confirm / reject of a detection (kept in ``<state-dir>/operator_record.jsonl``, the
mission record). Owners answer with ActionAck on ``keys.action_ack``; the page shows the
acknowledgement (or its absence).

The bridge keeps trying to open its session while no router answers, and Zenoh's client
session reconnects by itself when the router restarts (subscriptions are declared
again); the page shows "bus unreachable" meanwhile and service-down alerts wait for the
liveliness picture of the new connection.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import os
import signal
import socket
import threading
import time
import uuid
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlparse

import numpy as np
from aiohttp import WSMsgType, web

from services.detector.objects import fusion_config
from services.detector.recall import load_metrics, sensing_recall
from shared.clock import MissionClock
from shared.keys import Keys
from shared.messages import (ActionAck, ClockState, Detection, DrifterFix, FieldSnapshot, FlowField, ImageCapture,
                             OperatorAction, ServiceStatus, UavCommand, UavTelemetry)
from shared.scenario import Scenario, load_scenario
from shared.messages import OperatorVerb
from services.web.state import ACTION_OWNERS, OperatorPicture, PictureConfig, field_rgba, scenario_view

log = logging.getLogger("valun.web")

SERVICE = "web"
STATIC_DIR = Path(__file__).resolve().parent / "static"
PUSH_INTERVAL_S = 0.25       # browsers get changes at most this late
UAV_REFRESH_S = 1.0          # UAV cards carry ages: refresh them at least this often
UAV_MIN_INTERVAL_S = 0.45    # ... and at most this often (the UAV section with tracks is the largest)
STATUS_INTERVAL_S = 2.0
THUMB_PX = 192               # longest side of a detection thumbnail


def _json(obj: Any) -> str:
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False)
    except ValueError:   # a NaN slipped through: JSON has none
        return json.dumps(_finite(obj), separators=(",", ":"), allow_nan=False)


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def image_path(src: str) -> Path | None:
    """A local image path from a capture's ``file_url`` (``file://...`` or a path)."""
    if not src:
        return None
    u = urlparse(src)
    if u.scheme == "file":
        return Path(unquote(u.path))
    if u.scheme in ("", ) or (len(u.scheme) == 1 and os.name == "nt"):
        return Path(src)
    return None   # http(s) etc.: not ours to fetch


def crop_window(img_w: int, img_h: int, box_px: list[float], full_w_px: int, margin: float = 1.5,
                min_px: int = 48) -> tuple[int, int, int, int]:
    """Pixel window (x0, y0, x1, y1) of the image file around a detection box. The box
    is in the full-size image (``full_w_px`` wide); a smaller file (the simulator renders
    at render_w_px) gets the box scaled to it."""
    x0, y0, x1, y1 = box_px
    if full_w_px > img_w and max(x1, x0) > img_w * 1.01:
        s = img_w / full_w_px
        x0, y0, x1, y1 = x0 * s, y0 * s, x1 * s, y1 * s
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half = max(min_px / 2, margin * max(x1 - x0, y1 - y0) / 2)
    a = int(max(0, math.floor(cx - half)))
    b = int(max(0, math.floor(cy - half)))
    c = int(min(img_w, math.ceil(cx + half)))
    d = int(min(img_h, math.ceil(cy + half)))
    if c <= a or d <= b:
        raise ValueError(f"box {box_px} is outside the {img_w}x{img_h} image")
    return a, b, c, d


class OperatorRecord:
    """The operator's decisions, one JSON object per line (append-only)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()

    def append(self, entry: dict[str, Any]) -> None:
        with self._lock, open(self.path, "a") as f:
            f.write(_json(entry) + "\n")
            f.flush()

    def decisions(self) -> dict[str, dict[str, Any]]:
        """Latest confirm/reject per detection id from the file (bad lines skipped)."""
        out: dict[str, dict[str, Any]] = {}
        if not self.path.exists():
            return out
        for n, line in enumerate(self.path.read_text().splitlines(), 1):
            try:
                e = json.loads(line)
            except ValueError:
                log.error("mission record %s line %d is not JSON; skipped", self.path, n)
                continue
            if isinstance(e, dict) and e.get("kind") == "decision" and e.get("detection_id"):
                out[e["detection_id"]] = e
        return out


class WebService:
    """State shared between the bus bridge thread and the aiohttp handlers."""

    def __init__(self, scenario: Scenario, mission_id: int, state_dir: Path, instance: str,
                 bus_kwargs: dict[str, Any] | None = None, config: PictureConfig | None = None) -> None:
        self.scenario = scenario
        self.keys = Keys(scenario.name)
        self.instance = instance
        self.bus_kwargs = bus_kwargs or {}
        mission = None
        try:
            mission = scenario.mission(mission_id)
        except KeyError:
            log.error("scenario %s has no mission %d; showing the scenario without mission times",
                      scenario.name, mission_id)
        self.clock = MissionClock.from_env(default_mission_s=mission.start_s if mission else None)
        metrics = load_metrics(scenario)          # read once: the recall and the fusion's score evidence
        r = sensing_recall(scenario, metrics=metrics).r
        self.picture = OperatorPicture(scenario, mission_id, config, recall=r,
                                       fusion=fusion_config(metrics, r))
        self.picture.on_clock(self.clock.state, time.time())
        self.lock = threading.Lock()
        self.record = OperatorRecord(state_dir / "operator_record.jsonl")
        for det_id, e in self.record.decisions().items():
            self.picture.set_decision(det_id, e["decision"], e)
        self.scenario_json = _json(scenario_view(scenario, mission_id))
        self.field_png: bytes = b""
        self.field_png_version = -1
        self.thumbs: dict[str, bytes] = {}
        self.counters: dict[str, int] = {"ws_clients": 0, "ws_connects": 0, "ws_disconnects": 0, "updates_sent": 0,
                                         "actions_sent": 0, "actions_refused": 0, "thumbs_served": 0,
                                         "thumb_errors": 0, "decisions_recorded": 0, "bus_reconnects": 0}
        self.bus = None
        self.stop = threading.Event()
        self.bridge = threading.Thread(target=self._bridge, name="web-bus-bridge", daemon=True)

    def count(self, name: str, n: int = 1) -> None:
        with self.lock:
            self.counters[name] = self.counters.get(name, 0) + n

    # --- bus bridge (its own thread; handlers on shared.bus worker threads) -----------
    def _handler(self, method: str):
        def on(key: str, msg: Any) -> None:
            with self.lock:
                getattr(self.picture, method)(msg, time.time())
        return on

    def _on_snapshot(self, key: str, msg: FieldSnapshot) -> None:
        import cv2

        # colour map and PNG outside the lock (tens of ms on a full grid); the picture and
        # the image change together under it, so a page never learns of a field whose
        # image is not there yet
        png = b""
        overlay = None
        if OperatorPicture.snapshot_ok(msg):
            overlay = field_rgba(np.asarray(msg.m), msg.grid.cell_m, self.picture.config.max_field_px)
            ok, buf = cv2.imencode(".png", cv2.cvtColor(overlay[0], cv2.COLOR_RGBA2BGRA),
                                   [cv2.IMWRITE_PNG_COMPRESSION, 1])
            png = buf.tobytes() if ok else b""
        with self.lock:
            self.picture.on_snapshot(msg, time.time(), overlay)
            if png:
                self.field_png, self.field_png_version = png, self.picture.versions["field"]

    def _on_alive(self, key: str, alive: bool) -> None:
        with self.lock:
            self.picture.on_alive(key, alive, time.time())

    def _on_web_action(self, key: str, msg: OperatorAction) -> None:
        """This service owns confirm/reject: record it and acknowledge on the bus."""
        if msg.action not in (OperatorVerb.CONFIRM_DETECTION, OperatorVerb.REJECT_DETECTION):
            ack = ActionAck(msg.action_id, False, f"{SERVICE}/{self.instance}", f"web does not own {msg.action!r}",
                            self.clock.now())
        else:
            decision = "confirmed" if msg.action == OperatorVerb.CONFIRM_DETECTION else "rejected"
            with self.lock:
                obj = self.picture.fuser.objects.get(msg.target)
                views = [v.det_id for v in obj.views] if obj is not None else []
                det = self.picture.detections.get(obj.best.det_id if obj is not None else msg.target)
                det = dict(det) if det else None
            if det is None:
                ack = ActionAck(msg.action_id, False, f"{SERVICE}/{self.instance}",
                                f"unknown object or detection {msg.target!r}", self.clock.now())
            else:
                # an object's decision covers all its views (one decision per object)
                entry = {"kind": "decision", "detection_id": msg.target, "views": views, "decision": decision,
                         "action_id": msg.action_id, "operator": msg.operator, "t_s": msg.t_s,
                         "wall_s": time.time(), "capture_id": det["capture_id"], "uav": det["uav"], "cls": det["cls"],
                         "score": det["score"], "lat": det["lat"], "lon": det["lon"], "box_px": det["box_px"]}
                try:
                    self.record.append(entry)
                except OSError as exc:
                    log.error("cannot write the mission record %s: %s", self.record.path, exc)
                    ack = ActionAck(msg.action_id, False, f"{SERVICE}/{self.instance}",
                                    f"mission record not written: {exc}", self.clock.now())
                else:
                    with self.lock:
                        self.picture.set_decision(msg.target, decision, entry)
                    self.count("decisions_recorded")
                    ack = ActionAck(msg.action_id, True, f"{SERVICE}/{self.instance}",
                                    f"{'object' if views else 'detection'} {decision}, kept in the mission record",
                                    self.clock.now())
        bus = self.bus
        if bus is not None:
            bus.publish(self.keys.action_ack, ack)

    def _subscribe(self, bus) -> None:
        k = self.keys
        bus.subscribe(k.uav_telemetry("*"), self._handler("on_telemetry"), expect=UavTelemetry)
        bus.subscribe(k.uav_command("*"), self._handler("on_command"), expect=UavCommand)
        bus.subscribe(k.uav_capture("*"), self._handler("on_capture"), expect=ImageCapture)
        bus.subscribe(k.detection("*"), self._handler("on_detection"), expect=Detection)
        bus.subscribe(k.drifter_fix("*"), self._handler("on_fix"), expect=DrifterFix)
        bus.subscribe(k.flow_field, self._handler("on_flow"), expect=FlowField, maxsize=4)
        bus.subscribe(k.field_snapshot, self._on_snapshot, expect=FieldSnapshot, maxsize=4)
        bus.subscribe(k.status("*"), self._handler("on_status"), expect=ServiceStatus)
        bus.subscribe(k.action_ack, self._handler("on_ack"), expect=ActionAck)
        bus.subscribe(k.clock, self._handler("on_clock"), expect=ClockState)
        bus.subscribe(k.operator_action(SERVICE), self._on_web_action, expect=OperatorAction)
        bus.watch_alive(k.alive("*", "*"), self._on_alive)

    def _late_join(self, bus) -> None:
        """Current state from the latest-value queryables (state streams)."""
        k = self.keys
        for key, expect, handler in ((k.field_snapshot, FieldSnapshot, self._on_snapshot),
                                     (k.flow_field, FlowField, self._handler("on_flow")),
                                     (k.clock, ClockState, self._handler("on_clock")),
                                     (k.status("*"), ServiceStatus, self._handler("on_status")),
                                     (k.uav_telemetry("*"), UavTelemetry, self._handler("on_telemetry")),
                                     (k.drifter_fix("*"), DrifterFix, self._handler("on_fix"))):
            try:
                for msg in bus.get_latest(key, expect, timeout_s=1.0):
                    handler(key, msg)
            except Exception as exc:  # a late join is a nicety: the live stream follows
                log.warning("latest value of %s not read: %s", key, exc)

    def _bridge(self) -> None:
        from shared.bus import Bus

        last_err = 0.0
        bus = None
        while not self.stop.is_set() and bus is None:
            try:
                bus = Bus(**self.bus_kwargs)
            except Exception as exc:
                if time.monotonic() - last_err > 10:
                    log.error("bus not reachable (%s); retrying every second", exc)
                    last_err = time.monotonic()
                with self.lock:
                    self.picture.set_bus(False, time.time())
                self.stop.wait(1.0)
        if bus is None:
            return
        self._subscribe(bus)
        bus.alive(self.keys.alive(SERVICE, self.instance))
        self.bus = bus
        self._late_join(bus)
        connected, resync_at, next_status = False, 0.0, 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            try:
                routers = list(bus.session.info.routers_zid())
            except Exception:
                routers = []
            up = bool(routers)
            if up != connected:
                connected = up
                with self.lock:
                    self.picture.set_bus(up, time.time())
                if up:
                    log.info("bus connected (router %s)", routers[0])
                    resync_at = now + 1.0   # let liveliness tokens of the others come back first
                else:
                    self.count("bus_reconnects")
                    log.warning("bus disconnected; Zenoh is reconnecting")
            if resync_at and now >= resync_at:
                resync_at = 0.0
                try:
                    alive = bus.alive_now(self.keys.alive("*", "*"), timeout_s=1.0)
                    with self.lock:
                        self.picture.set_alive_set(alive, time.time())
                    self._late_join(bus)
                except Exception as exc:
                    log.warning("liveliness resync failed: %s", exc)
            if connected and now >= next_status:
                next_status = now + STATUS_INTERVAL_S
                try:
                    bus.publish_state(self.keys.status(SERVICE), self.status_message(), block=False)
                except Exception as exc:
                    log.warning("status not published: %s", exc)
            self.stop.wait(0.25)
        try:
            bus.publish(self.keys.status(SERVICE), self.status_message("stopping"), block=False)
        except Exception:
            pass
        bus.close()

    def status_message(self, state: str | None = None) -> ServiceStatus:
        with self.lock:
            counters = dict(self.counters)
            counters.update({f"picture_{k}": v for k, v in self.picture.counters.items()})
            connected = self.picture.bus_connected
        bus = self.bus
        if bus is not None:
            counters.update({f"bus_{k}": v for k, v in bus.counters.items()})
        return ServiceStatus(SERVICE, self.instance, self.clock.now(), state or ("running" if connected else "degraded"),
                             counters, {})

    # --- actions ------------------------------------------------------------------------
    def send_action(self, action: str, target: str, operator: str) -> OperatorAction:
        owner = ACTION_OWNERS.get(action)
        if owner is None:
            raise ValueError(f"unknown action {action!r}; one of {sorted(ACTION_OWNERS)}")
        if action == OperatorVerb.SEND_HOME:
            try:
                uid = int(target)
                self.scenario.uav(uid)
            except (ValueError, KeyError):
                raise ValueError(f"send_home needs a UAV id of this scenario, got {target!r}") from None
        if action in (OperatorVerb.CONFIRM_DETECTION, OperatorVerb.REJECT_DETECTION):
            with self.lock:
                if target not in self.picture.detections and target not in self.picture.fuser.objects:
                    raise ValueError(f"unknown object or detection {target!r}")
        bus = self.bus
        if bus is None or not self.picture.bus_connected:
            raise ConnectionError("the message bus is unreachable; action not sent")
        msg = OperatorAction(uuid.uuid4().hex[:12], action, target, self.clock.now(), operator)
        with self.lock:
            self.picture.on_action_sent(msg, owner, time.time())
        bus.publish(self.keys.operator_action(owner), msg)
        self.count("actions_sent")
        if owner != SERVICE:
            try:
                self.record.append({"kind": "action", "action_id": msg.action_id, "action": action, "target": target,
                                    "owner": owner, "operator": operator, "t_s": msg.t_s, "wall_s": time.time()})
            except OSError as exc:
                log.error("cannot write the mission record %s: %s", self.record.path, exc)
        return msg

    # --- thumbnails ---------------------------------------------------------------------
    def thumbnail(self, det_id: str) -> bytes:
        import cv2

        cached = self.thumbs.get(det_id)
        if cached is not None:
            return cached
        with self.lock:
            found = self.picture.image_of(det_id)
        if found is None:
            raise KeyError(f"no detection {det_id!r} with an image")
        src, box = found
        path = image_path(src)
        if path is None or not path.is_file():
            raise FileNotFoundError(f"image {src!r} of detection {det_id} is not a local file")
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"image {path} does not decode")
        h, w = img.shape[:2]
        x0, y0, x1, y1 = crop_window(w, h, box, self.scenario.camera.image_w_px)
        crop = img[y0:y1, x0:x1]
        s = THUMB_PX / max(crop.shape[:2])
        crop = cv2.resize(crop, (max(1, round(crop.shape[1] * s)), max(1, round(crop.shape[0] * s))),
                          interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_NEAREST)
        ok, jpg = cv2.imencode(".jpg", crop, [cv2.IMWRITE_JPEG_QUALITY, 85])
        if not ok:
            raise ValueError("JPEG encoding failed")
        data = jpg.tobytes()
        if len(self.thumbs) > 300:
            self.thumbs.pop(next(iter(self.thumbs)))
        self.thumbs[det_id] = data
        return data


class Client:
    """One browser: what it has been sent."""

    def __init__(self, ws: web.WebSocketResponse) -> None:
        self.ws = ws
        self.versions: dict[str, int] = {}
        self.capture_seq = 0
        self.alerts_json = ""
        self.uav_sent_wall = 0.0


def _update_for(svc: WebService, client: Client, cache: dict[tuple[str, int], Any], alerts: list[dict[str, Any]],
                alerts_json: str, wall_s: float, full: bool) -> dict[str, Any] | None:
    """The message for one client (lock held): changed sections, new captures, alerts."""
    pic = svc.picture
    sections: dict[str, Any] = {}
    for name in pic.SECTIONS:
        if name == "captures":
            continue
        v = pic.versions[name]
        changed = client.versions.get(name) != v
        if name == "uavs" and not full:   # the biggest section (tracks): at most 2 Hz, at least 1 Hz
            since = wall_s - client.uav_sent_wall
            changed = (changed and since >= UAV_MIN_INTERVAL_S) or since >= UAV_REFRESH_S
        if full or changed:
            key = (name, v)
            if name == "uavs":   # carries wall-time ages: not cacheable across ticks
                sections[name] = pic.section(name, wall_s)
                client.uav_sent_wall = wall_s
            else:
                if key not in cache:
                    cache[key] = pic.section(name, wall_s)
                sections[name] = cache[key]
            client.versions[name] = v
    new_caps = pic.captures_since(0 if full else client.capture_seq)
    if pic.captures:
        client.capture_seq = pic.captures[-1]["seq"]
    msg: dict[str, Any] = {"type": "full" if full else "update", "wall_s": wall_s, "mission_now_s": svc.clock.now(),
                           "sections": sections}
    if new_caps or full:
        msg["captures"] = new_caps
    if full or alerts_json != client.alerts_json:
        msg["alerts"] = alerts
        client.alerts_json = alerts_json
    if not full and not sections and "captures" not in msg and "alerts" not in msg:
        return None
    return msg


def build_app(svc: WebService) -> web.Application:
    app = web.Application()
    clients: set[Client] = set()

    async def index(request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-cache"})

    async def scenario(request: web.Request) -> web.Response:
        return web.Response(text=svc.scenario_json, content_type="application/json")

    async def state(request: web.Request) -> web.Response:
        wall = time.time()
        with svc.lock:
            svc.picture.expire_actions(wall)
            alerts = svc.picture.alerts(svc.clock.now(), wall)
            body = {"wall_s": wall, "mission_now_s": svc.clock.now(),
                    "sections": {n: svc.picture.section(n, wall) for n in svc.picture.SECTIONS},
                    "alerts": alerts, "versions": dict(svc.picture.versions)}
        return web.Response(text=_json(body), content_type="application/json")

    async def health(request: web.Request) -> web.Response:
        st = svc.status_message()
        return web.Response(text=_json({"service": SERVICE, "instance": svc.instance, "state": st.state,
                                        "bus_connected": svc.picture.bus_connected, "counters": st.counters}),
                            content_type="application/json")

    async def field_png(request: web.Request) -> web.Response:
        with svc.lock:
            png = svc.field_png
        if not png:
            raise web.HTTPNotFound(text="no FieldSnapshot received yet")
        return web.Response(body=png, content_type="image/png", headers={"Cache-Control": "no-store"})

    async def thumb(request: web.Request) -> web.Response:
        det_id = request.match_info["det_id"]
        try:
            data = await asyncio.get_running_loop().run_in_executor(None, svc.thumbnail, det_id)
        except KeyError as exc:
            svc.count("thumb_errors")
            raise web.HTTPNotFound(text=str(exc)) from None
        except (FileNotFoundError, ValueError) as exc:
            svc.count("thumb_errors")
            log.warning("thumbnail of %s: %s", det_id, exc)
            raise web.HTTPNotFound(text=str(exc)) from None
        svc.count("thumbs_served")
        return web.Response(body=data, content_type="image/jpeg", headers={"Cache-Control": "max-age=3600"})

    async def action(request: web.Request) -> web.Response:
        try:
            body = await request.json()
            if not isinstance(body, dict):
                raise ValueError("body is not a JSON object")
            name, target = str(body.get("action", "")), str(body.get("target", ""))
            operator = str(body.get("operator", "")) or f"web@{request.remote}"
            msg = await asyncio.get_running_loop().run_in_executor(None, svc.send_action, name, target, operator)
        except ValueError as exc:
            svc.count("actions_refused")
            log.error("action refused: %s", exc)
            return web.json_response({"ok": False, "error": str(exc)}, status=400)
        except ConnectionError as exc:
            svc.count("actions_refused")
            return web.json_response({"ok": False, "error": str(exc)}, status=503)
        return web.json_response({"ok": True, "action_id": msg.action_id, "owner": ACTION_OWNERS[name]})

    async def ws_handler(request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=1 << 20)
        await ws.prepare(request)
        client = Client(ws)
        wall = time.time()
        with svc.lock:
            alerts = svc.picture.alerts(svc.clock.now(), wall)
            first = _update_for(svc, client, {}, alerts, _json(alerts), wall, full=True)
        svc.count("ws_connects")
        try:
            await ws.send_str(_json(first))
        except (ConnectionError, RuntimeError):
            svc.count("ws_disconnects")
            return ws
        clients.add(client)
        svc.counters["ws_clients"] = len(clients)
        try:
            async for m in ws:   # the page only talks over HTTP; this keeps the socket read
                if m.type == WSMsgType.ERROR:
                    break
        finally:
            clients.discard(client)
            svc.counters["ws_clients"] = len(clients)
            svc.count("ws_disconnects")
        return ws

    async def push_loop(app: web.Application) -> None:
        while True:
            await asyncio.sleep(PUSH_INTERVAL_S)
            if not clients:
                continue
            wall = time.time()
            cache: dict[tuple[str, int], Any] = {}
            out: list[tuple[Client, str]] = []
            with svc.lock:
                svc.picture.expire_actions(wall)
                alerts = svc.picture.alerts(svc.clock.now(), wall)
                alerts_json = _json(alerts)
                for c in list(clients):
                    msg = _update_for(svc, c, cache, alerts, alerts_json, wall, full=False)
                    if msg is not None:
                        out.append((c, _json(msg)))
            for c, text in out:
                try:
                    await asyncio.wait_for(c.ws.send_str(text), timeout=2.0)
                    svc.counters["updates_sent"] += 1
                except Exception as exc:   # vanished or stuck browser: drop it, keep the rest
                    log.info("dropping a browser client: %s", type(exc).__name__)
                    clients.discard(c)
                    svc.counters["ws_clients"] = len(clients)
                    try:
                        await c.ws.close()
                    except Exception:
                        pass

    async def on_startup(app: web.Application) -> None:
        app["push"] = asyncio.create_task(push_loop(app))

    async def on_shutdown(app: web.Application) -> None:   # before aiohttp waits for open handlers
        app["push"].cancel()
        for c in list(clients):
            try:
                await c.ws.close()
            except Exception:
                pass

    app.on_startup.append(on_startup)
    app.on_shutdown.append(on_shutdown)
    app.router.add_get("/", index)
    app.router.add_get("/api/scenario", scenario)
    app.router.add_get("/api/state", state)
    app.router.add_get("/api/health", health)
    app.router.add_get("/api/field.png", field_png)
    app.router.add_get("/api/thumb/{det_id}.jpg", thumb)
    app.router.add_post("/api/action", action)
    app.router.add_get("/ws", ws_handler)
    app.router.add_static("/static/", STATIC_DIR, show_index=False)
    return app


async def _serve(svc: WebService, host: str, port: int) -> int:
    app = build_app(svc)
    runner = web.AppRunner(app, access_log=None, shutdown_timeout=2.0)
    await runner.setup()
    site = web.TCPSite(runner, host, port)
    await site.start()
    sockets = site._server.sockets if site._server is not None else []   # the real port when port=0
    actual = sockets[0].getsockname()[1] if sockets else port
    svc.bridge.start()
    shown = f"[{host}]" if ":" in host else host
    print(f"valun web ready http://{shown}:{actual}/", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    log.info("stopping")
    svc.stop.set()
    await runner.cleanup()
    await loop.run_in_executor(None, svc.bridge.join, 5.0)
    return 0


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="valun web", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="valun_bay", help="scenario name or TOML path")
    ap.add_argument("--mission-id", type=int, default=1)
    ap.add_argument("--host", default="127.0.0.1", help="address to listen on")
    ap.add_argument("--port", type=int, default=8088, help="TCP port (0: any free port)")
    ap.add_argument("--state-dir", default="runs/web", help="folder of the mission record (operator decisions)")
    ap.add_argument("--instance", default=None, help="liveliness/status instance name (default: host-port)")
    ap.add_argument("--ack-timeout-s", type=float, default=PictureConfig.ack_timeout_s,
                    help="wall seconds an operator action waits for its ActionAck before it is flagged")
    ap.add_argument("--link-timeout-s", type=float, default=PictureConfig.link_timeout_s,
                    help="wall seconds without telemetry before a UAV's link counts as lost")
    args = ap.parse_args(argv)
    try:
        scenario = load_scenario(args.scenario)
    except (FileNotFoundError, KeyError, ValueError) as exc:
        log.error("cannot load scenario %s: %s", args.scenario, exc)
        return 2
    instance = args.instance or f"{socket.gethostname()}-{args.port}"
    config = PictureConfig(ack_timeout_s=args.ack_timeout_s, link_timeout_s=args.link_timeout_s)
    svc = WebService(scenario, args.mission_id, Path(args.state_dir), instance, config=config)
    return asyncio.run(_serve(svc, args.host, args.port))

"""The operator picture: what the GCS map shows, built from bus messages (pure, no I/O).

Every ``on_*`` method takes one decoded message plus the wall time it arrived
(``wall_s``, Unix seconds) and updates the picture; nothing here reads a clock, a file or
the network, so the server (services/web/server.py) and the tests feed it the same way.
``section(name)`` gives a JSON-ready view of one part of the picture and ``versions``
tells which parts changed; ``alerts(mission_now_s, wall_s)`` derives the alerts the
operator must not miss.

Frames and units: positions are the mission's ENU frame in metres (``x``/``y``,
shared.geo via ``scenario.frame``), headings degrees clockwise from north, mission times
UTC Unix seconds (``t_s``), wall times Unix seconds. Link staleness is judged on wall
time (messages travel at wall speed whatever the mission clock's scale); flow staleness
on mission time (``T_u`` is a mission period).
"""
from __future__ import annotations

import math
import re
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.detector.objects import FusionConfig, LeewaySchedule, ObjectFuser, detection_id, flow_drift
from shared.camera import footprint_enu, nadir_quaternion
from shared.messages import (ActionAck, ClockState, Detection, DrifterFix, FieldSnapshot, FlowField, ImageCapture,
                             OperatorAction, ServiceStatus, UavCommand, UavTelemetry)
from shared.leeway import CATEGORIES
from shared.scenario import Scenario
from shared.messages import FlightMode, FlowStatus, OperatorVerb, ServiceState, UavAction

# Actions the page can ask for, and the service that owns (executes and acknowledges) each.
ACTION_OWNERS: dict[str, str] = {
    "send_home": "gcs",
    "pause": "gcs",
    "resume": "gcs",
    "set_leeway_category": "gcs",   # target: a shared.leeway category (the search object)
    "confirm_detection": "web",
    "reject_detection": "web",
}

# "inferno"-like colour stops (value 0..1 -> RGB) for the m overlay and its scale bar.
COLORMAP_STOPS: tuple[tuple[float, tuple[int, int, int]], ...] = (
    (0.00, (0, 0, 4)), (0.13, (31, 12, 72)), (0.25, (85, 15, 109)), (0.38, (136, 34, 106)),
    (0.50, (186, 54, 85)), (0.63, (227, 89, 51)), (0.75, (249, 140, 10)), (0.88, (249, 201, 50)),
    (1.00, (252, 255, 164)),
)


@dataclass
class PictureConfig:
    link_timeout_s: float = 5.0        # wall s without telemetry before a UAV link counts as lost
    track_window_s: float = 1800.0     # mission s of drifter track kept
    track_min_step_m: float = 8.0      # a track point is kept when it moved this far
    max_track_points: int = 400
    arrow_spacing_m: float = 400.0     # flow arrows on a lattice this coarse
    max_captures: int = 5000
    max_detections: int = 500
    flow_stale_factor: float = 1.5     # flow older than this times T_u is stale
    ack_timeout_s: float = 6.0         # wall s an action waits for its ActionAck
    max_actions: int = 50
    max_field_px: int = 400            # the m overlay is block-summed down to this size
    low_link_quality: float = 0.5      # MAVLink link quality below this is a warning


def _r(v: float, nd: int = 1) -> float | None:
    """Round for JSON; None for NaN/inf (JSON has no NaN)."""
    if v is None or not math.isfinite(v):
        return None
    return round(float(v), nd)


def colormap_lut() -> np.ndarray:
    """[256, 3] uint8 RGB lookup table from ``COLORMAP_STOPS``."""
    xs = np.array([s[0] for s in COLORMAP_STOPS])
    rgb = np.array([s[1] for s in COLORMAP_STOPS], dtype=float)
    t = np.linspace(0.0, 1.0, 256)
    return np.stack([np.interp(t, xs, rgb[:, c]) for c in range(3)], axis=1).round().astype(np.uint8)


def block_sum(a: np.ndarray, k: int) -> np.ndarray:
    """Sum k x k blocks of a [ny, nx] array (edges padded with 0); k = 1 returns a copy."""
    if k <= 1:
        return a.astype(np.float64, copy=True)
    ny, nx = a.shape
    py, px = (-ny) % k, (-nx) % k
    p = np.pad(np.nan_to_num(a.astype(np.float64)), ((0, py), (0, px)))
    return p.reshape(p.shape[0] // k, k, p.shape[1] // k, k).sum(axis=(1, 3))


def field_rgba(m: np.ndarray, cell_m: float, max_px: int = 400) -> tuple[np.ndarray, float, float]:
    """The m overlay: ([h, w, 4] uint8 RGBA with row 0 = NORTH edge, block size in grid
    cells, max density per km^2). m is probability per cell on a grid of ``cell_m``;
    colour shows the density (probability per km^2) scaled to the current maximum, and
    cells holding no probability are transparent."""
    k = max(1, math.ceil(max(m.shape) / max_px))
    mm = np.clip(block_sum(m, k), 0.0, None)
    density = mm / ((k * cell_m) ** 2) * 1e6
    vmax = float(density.max()) if density.size else 0.0
    v = density / vmax if vmax > 0 else np.zeros_like(density)
    lut = colormap_lut()
    idx = np.clip((v * 255).round().astype(int), 0, 255)
    rgba = np.zeros(v.shape + (4,), np.uint8)
    rgba[..., :3] = lut[idx]
    # faint where little is left so the coastline and tracks stay readable
    alpha = np.where(v > 0.01, 60 + 150 * np.sqrt(v), 0.0)
    rgba[..., 3] = np.clip(alpha, 0, 255).astype(np.uint8)
    return rgba[::-1].copy(), float(k), vmax


def _parse_int(s: str) -> int | None:
    m = re.search(r"(\d+)$", s)
    return int(m.group(1)) if m else None


class _Track:
    """A decimated polyline of (t_s, x, y) points."""

    def __init__(self, min_step_m: float, max_points: int) -> None:
        self.min_step_m = min_step_m
        self.points: deque[tuple[float, float, float]] = deque(maxlen=max_points)

    def add(self, t_s: float, x: float, y: float) -> None:
        if self.points:
            _, lx, ly = self.points[-1]
            if math.hypot(x - lx, y - ly) < self.min_step_m:
                return
        self.points.append((t_s, x, y))

    def drop_before(self, t_s: float) -> None:
        while self.points and self.points[0][0] < t_s:
            self.points.popleft()

    def xy(self) -> list[list[float]]:
        return [[round(x, 1), round(y, 1)] for _, x, y in self.points]


class OperatorPicture:
    """Everything the operator's page shows, kept from bus messages."""

    SECTIONS = ("uavs", "drifters", "flow", "field", "captures", "detections", "objects", "services", "actions",
                "clock", "mission")

    def __init__(self, scenario: Scenario, mission_id: int = 1, config: PictureConfig | None = None,
                 fusion: FusionConfig | None = None, recall: float | None = None) -> None:
        self.scenario = scenario
        self.frame = scenario.frame
        self.config = config or PictureConfig()
        try:
            self.mission = scenario.mission(mission_id)
        except KeyError:
            self.mission = None
        self.T_u_s = scenario.flow.T_u_s
        self.versions: dict[str, int] = {s: 0 for s in self.SECTIONS}
        self.counters: dict[str, int] = {}
        self.uavs: dict[int, dict[str, Any]] = {}
        self._uav_tracks: dict[int, _Track] = {}
        self.drifters: dict[int, dict[str, Any]] = {}
        self._drifter_tracks: dict[int, _Track] = {}
        self.flow: dict[str, Any] | None = None
        self.field: dict[str, Any] | None = None
        self.field_rgba: np.ndarray | None = None
        self.captures: list[dict[str, Any]] = []
        self._capture_ids: set[str] = set()
        self.capture_seq = 0
        self.detections: dict[str, dict[str, Any]] = {}
        self.capture_index: dict[str, dict[str, Any]] = {}   # capture_id -> image info (for crops)
        self.decisions: dict[str, dict[str, Any]] = {}       # detection or object id -> confirm/reject record
        # detections fused into objects (services/detector/objects.py), carried by the latest flow
        self._flows: list[FlowField] = []
        self.fuser = ObjectFuser(fusion or FusionConfig(recall=float(recall) if recall else FusionConfig.recall))
        self.services: dict[str, dict[str, Any]] = {}        # "service/instance" -> liveliness + status
        self.actions: dict[str, dict[str, Any]] = {}
        self.clock: ClockState | None = None
        self.bus_connected = False
        self.bus_since_wall_s = 0.0
        self.paused = False

    # --- bookkeeping ------------------------------------------------------------------
    def _bump(self, section: str) -> None:
        self.versions[section] += 1

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + n

    # --- intake -----------------------------------------------------------------------
    def on_telemetry(self, msg: UavTelemetry, wall_s: float) -> None:
        if not (math.isfinite(msg.lat) and math.isfinite(msg.lon)):
            self.count("bad_telemetry")
            return
        x, y = self.frame.to_enu(msg.lat, msg.lon)
        u = self.uavs.get(msg.uav_id)
        if u is None:
            u = {"id": msg.uav_id, "search_s": 0.0, "transit_s": 0.0, "command": "", "t_s": msg.t_s,
                 "operator_home": False}
            self.uavs[msg.uav_id] = u
            self._uav_tracks[msg.uav_id] = _Track(self.config.track_min_step_m, self.config.max_track_points)
        elif msg.t_s < u["t_s"] and not msg.late:
            self.count("telemetry_out_of_order")
            return
        dt = msg.t_s - u["t_s"]
        if msg.armed and 0 < dt < 30.0:   # longer gaps are outages, not flight time we know of
            if self._is_searching(u, msg):
                u["search_s"] += dt
            else:
                u["transit_s"] += dt
        if msg.late:   # journal replay after an outage: the track only
            self._uav_tracks[msg.uav_id].add(msg.t_s, x, y)
            self._bump("uavs")
            return
        u.update(t_s=msg.t_s, x=x, y=y, lat=msg.lat, lon=msg.lon, alt_m=msg.alt_m, heading_deg=msg.heading_deg,
                 speed_mps=msg.speed_mps, battery_frac=msg.battery_frac, battery_remaining_s=msg.battery_remaining_s,
                 mode=msg.mode, armed=msg.armed, link_quality=msg.link_quality, state=msg.state, seq=msg.seq,
                 wall_s=wall_s)
        self._uav_tracks[msg.uav_id].add(msg.t_s, x, y)
        if msg.alt_m > 1.0:
            q = nadir_quaternion(msg.heading_deg)
            u["footprint"] = np.round(footprint_enu(self.scenario.camera, x, y, msg.alt_m, q), 1).tolist()
        else:
            u["footprint"] = None
        self._bump("uavs")

    @staticmethod
    def _is_searching(u: dict[str, Any], msg: UavTelemetry) -> bool:
        """Search time is flight under a search command in the agent's mission state
        (services.uav_agent.statemachine: MISSION); the rest of the flight is transit."""
        if u.get("command") and u["command"] != UavAction.SEARCH:
            return False
        state = (msg.state or "").upper()
        if state:
            return state == "MISSION" or "SEARCH" in state
        return msg.mode.upper() == FlightMode.GUIDED

    def on_command(self, msg: UavCommand, wall_s: float) -> None:
        u = self.uavs.get(msg.uav_id)
        if u is None:
            u = {"id": msg.uav_id, "search_s": 0.0, "transit_s": 0.0, "t_s": msg.t_s, "operator_home": False}
            self.uavs[msg.uav_id] = u
            self._uav_tracks[msg.uav_id] = _Track(self.config.track_min_step_m, self.config.max_track_points)
        if u.get("command") != msg.action:
            u["command"] = msg.action
            self._bump("uavs")
        if msg.action == UavAction.SEARCH and self.paused:
            self.paused = False
            self._bump("mission")

    def on_fix(self, msg: DrifterFix, wall_s: float) -> None:
        if not (math.isfinite(msg.x_m) and math.isfinite(msg.y_m)):
            self.count("bad_fix")
            return
        d = self.drifters.get(msg.drifter_id)
        if d is None:
            d = {"id": msg.drifter_id, "mmsi": msg.mmsi, "t_s": -math.inf}
            self.drifters[msg.drifter_id] = d
            self._drifter_tracks[msg.drifter_id] = _Track(2.0, self.config.max_track_points)
        track = self._drifter_tracks[msg.drifter_id]
        track.add(msg.t_s, msg.x_m, msg.y_m)
        if msg.t_s >= d["t_s"]:
            ve = msg.ve_track_mps if math.isfinite(msg.ve_track_mps) else msg.ve_mps
            vn = msg.vn_track_mps if math.isfinite(msg.vn_track_mps) else msg.vn_mps
            d.update(t_s=msg.t_s, x=msg.x_m, y=msg.y_m, role=msg.role, ve_mps=ve, vn_mps=vn,
                     sog_mps=msg.sog_mps, cog_deg=msg.cog_deg, wall_s=wall_s)
            track.drop_before(msg.t_s - self.config.track_window_s)
        self._bump("drifters")

    def on_flow(self, msg: FlowField, wall_s: float) -> None:
        g = msg.grid
        arrows: list[list[float]] = []
        u, v = np.asarray(msg.u_mps, float), np.asarray(msg.v_mps, float)
        if u.shape == (g.ny, g.nx) and v.shape == u.shape and g.cell_m > 0:
            k = max(1, int(round(self.config.arrow_spacing_m / g.cell_m)))
            for j in range(k // 2, g.ny, k):
                for i in range(k // 2, g.nx, k):
                    uu, vv = u[j, i], v[j, i]
                    if not (math.isfinite(uu) and math.isfinite(vv)) or (uu == 0.0 and vv == 0.0):
                        continue   # land
                    arrows.append([round(g.x0_m + (i + 0.5) * g.cell_m, 1), round(g.y0_m + (j + 0.5) * g.cell_m, 1),
                                   round(float(uu), 4), round(float(vv), 4)])
            if msg.status == FlowStatus.OK:
                self._flows = [f for f in self._flows if f.t_valid_s != msg.t_valid_s][-5:] + [msg]
                self.fuser.drift = flow_drift(self._flows)
        elif msg.status == FlowStatus.OK:
            self.count("bad_flow_grid")
        speeds = [math.hypot(a[2], a[3]) for a in arrows]
        self.flow = {"t_valid_s": msg.t_valid_s, "status": msg.status, "detail": msg.detail,
                     "E_d_mps": _r(msg.E_d_mps, 4), "validation_error_mps": _r(msg.validation_error_mps, 4),
                     "S_m": _r(msg.S_m, 1), "S_validation_m": _r(msg.S_validation_m, 1), "D_m2s": _r(msg.D_m2s, 3),
                     "n_fit": msg.n_fit, "n_validation": msg.n_validation, "evaluations": msg.evaluations,
                     "wall_fit_s": _r(msg.wall_s, 1), "arrows": arrows, "max_speed_mps": _r(max(speeds, default=0.0), 3),
                     "wall_s": wall_s}
        self._bump("flow")

    @staticmethod
    def snapshot_ok(msg: FieldSnapshot) -> bool:
        g = msg.grid
        return np.asarray(msg.m).shape == (g.ny, g.nx) and g.cell_m > 0

    def on_snapshot(self, msg: FieldSnapshot, wall_s: float,
                    overlay: tuple[np.ndarray, float, float] | None = None) -> None:
        """``overlay``: ``field_rgba(m, ...)`` already computed (the server does it outside
        its lock)."""
        g = msg.grid
        m = np.asarray(msg.m)
        if not self.snapshot_ok(msg):
            self.count("bad_snapshot")
            return
        rgba, k, vmax = overlay if overlay is not None else field_rgba(m, g.cell_m, self.config.max_field_px)
        self.field_rgba = rgba
        self.field = {"t_s": msg.t_s, "eta": _r(msg.eta, 7), "mass_out": _r(msg.mass_out, 7),
                      "expected_found": _r(msg.expected_found, 3), "D_m2s": _r(msg.D_m2s, 3),
                      "captures_applied": msg.captures_applied, "mass": _r(float(np.nansum(m)), 5),
                      "extent": [g.x0_m, g.x0_m + g.nx * g.cell_m, g.y0_m, g.y0_m + g.ny * g.cell_m],
                      "max_density_per_km2": _r(vmax, 3), "px": [int(rgba.shape[1]), int(rgba.shape[0])],
                      "wall_s": wall_s}
        self._bump("field")

    def _footprint_of(self, msg: ImageCapture) -> list[list[float]] | None:
        fp = np.asarray(msg.footprint_latlon, float)
        if fp.shape == (4, 2) and np.all(np.isfinite(fp)):
            xs, ys = self.frame.to_enu(fp[:, 0], fp[:, 1])
            return np.round(np.stack([xs, ys], axis=1), 1).tolist()
        q = np.asarray(msg.q_wxyz, float)
        if not (math.isfinite(msg.lat) and math.isfinite(msg.lon) and msg.alt_m > 1.0):
            return None
        x, y = self.frame.to_enu(msg.lat, msg.lon)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 0.5:
            q = nadir_quaternion(msg.heading_deg)
        try:
            return np.round(footprint_enu(self.scenario.camera, x, y, msg.alt_m, q), 1).tolist()
        except Exception:   # a camera pointing at the horizon has no footprint
            return None

    def on_capture(self, msg: ImageCapture, wall_s: float) -> None:
        if msg.capture_id in self._capture_ids:
            return   # re-delivered (journal replay)
        fp = self._footprint_of(msg)
        if fp is not None:
            self.fuser.add_capture(msg.capture_id, msg.t_s, fp, bool(msg.success))
            self._bump("objects")
        self.capture_seq += 1
        item = {"seq": self.capture_seq, "id": msg.capture_id, "uav": msg.uav_id, "t_s": msg.t_s,
                "ok": bool(msg.success), "fp": fp}
        self._capture_ids.add(msg.capture_id)
        self.captures.append(item)
        if len(self.captures) > self.config.max_captures:
            gone = self.captures.pop(0)
            self._capture_ids.discard(gone["id"])
        self.capture_index[msg.capture_id] = {"file_url": msg.file_url, "uav": msg.uav_id, "t_s": msg.t_s}
        if len(self.capture_index) > 4 * self.config.max_captures:
            self.capture_index.pop(next(iter(self.capture_index)))
        u = self.uavs.get(msg.uav_id)
        if u is not None:
            key = "captures_ok" if msg.success else "captures_failed"
            u[key] = u.get(key, 0) + 1
            self._bump("uavs")
        self._bump("captures")

    @staticmethod
    def detection_id(msg: Detection) -> str:
        """Stable id of a detection: its capture and box (so a re-delivery is the same)."""
        return detection_id(msg.capture_id, msg.cls, msg.box_px)

    def on_detection(self, msg: Detection, wall_s: float) -> str | None:
        b = np.asarray(msg.box_px, float).ravel()
        if b.size < 4 or not np.all(np.isfinite(b[:4])):
            self.count("bad_detection")
            return None
        det_id = self.detection_id(msg)
        x = y = None
        if math.isfinite(msg.lat) and math.isfinite(msg.lon):
            x, y = self.frame.to_enu(msg.lat, msg.lon)
        self.detections[det_id] = {"id": det_id, "capture_id": msg.capture_id, "uav": msg.uav_id, "t_s": msg.t_s,
                                   "cls": msg.cls, "score": _r(msg.score, 3), "box_px": [float(v) for v in b[:4]],
                                   "x": _r(x, 1) if x is not None else None, "y": _r(y, 1) if y is not None else None,
                                   "lat": _r(msg.lat, 6), "lon": _r(msg.lon, 6), "image": msg.image,
                                   "decision": self.decisions.get(det_id, {}).get("decision", ""),
                                   "object": None}
        if x is not None:
            oid = self.fuser.add_detection(det_id, msg.capture_id, msg.uav_id, msg.t_s, msg.cls, float(msg.score),
                                           float(x), float(y), b[:4])
            self.detections[det_id]["object"] = oid
            dec = self.decisions.get(oid or "", {}).get("decision")
            if dec:
                self.detections[det_id]["decision"] = dec
            self._bump("objects")
        while len(self.detections) > self.config.max_detections:
            self.detections.pop(next(iter(self.detections)))
        self._bump("detections")
        return det_id

    def image_of(self, det_id: str) -> tuple[str, list[float]] | None:
        """(image path or URL, box) of a detection: its own image, else its capture's file."""
        d = self.detections.get(det_id)
        if d is None:
            return None
        src = d["image"] or self.capture_index.get(d["capture_id"], {}).get("file_url", "")
        return (src, d["box_px"]) if src else None

    def set_decision(self, det_id: str, decision: str, record: dict[str, Any]) -> bool:
        """Record an operator's confirm/reject of an object (all its views) or of one
        detection; False when neither is known."""
        self.decisions[det_id] = dict(record, decision=decision)
        obj = self.fuser.objects.get(det_id)
        ids = [v.det_id for v in obj.views] if obj is not None else [det_id]
        for i in record.get("views", []):            # a recorded object decision, replayed before its views
            self.decisions.setdefault(i, dict(record, decision=decision))
        found = obj is not None
        for i in ids:
            d = self.detections.get(i)
            if d is not None:
                d["decision"] = decision
                found = True
        if found:
            self._bump("detections")
            self._bump("objects")
        return found

    def objects_view(self) -> list[dict[str, Any]]:
        """The fused objects, scored by their covering images, most recent first."""
        out = []
        for o in self.fuser.scored():
            lat, lon = self.frame.to_latlon(o.x_m, o.y_m)
            best = o.best
            out.append({"id": o.object_id, "cls": o.cls, "state": o.state, "p_real": _r(o.p_real, 3),
                        "seen": o.seen, "covering": o.covering, "n_views": len(o.views),
                        "x": _r(o.x_m, 1), "y": _r(o.y_m, 1), "lat": _r(float(lat), 6), "lon": _r(float(lon), 6),
                        "t_s": o.t_s, "t_first_s": o.views[0].t_s, "best": best.det_id,
                        "best_score": _r(best.score, 3), "uavs": sorted({v.uav_id for v in o.views}),
                        "views": [v.det_id for v in o.views],
                        "decision": self.decisions.get(o.object_id, {}).get("decision", "")})
        return out

    def on_status(self, msg: ServiceStatus, wall_s: float) -> None:
        key = f"{msg.service}/{msg.instance}"
        s = self.services.setdefault(key, {"service": msg.service, "instance": msg.instance, "alive": None})
        s.update(state=msg.state, counters=dict(msg.counters), t_s=msg.t_s, status_wall_s=wall_s)
        if msg.service == "gcs":
            self._gcs_leeway(msg)
        self._bump("services")

    def _gcs_leeway(self, msg: ServiceStatus) -> None:
        """The leeway the GCS believes (its status; from the wind estimate, not the truth)
        carries the board objects with the current (services/detector/objects.py)."""
        d = msg.detail or {}
        e, n = d.get("leeway_east_mps"), d.get("leeway_north_mps")
        if not (isinstance(e, (int, float)) and isinstance(n, (int, float))):
            return
        sched = (self.fuser.leeway or LeewaySchedule()).with_entry(float(msg.t_s), float(e), float(n))
        if sched is not self.fuser.leeway:
            self.fuser.set_leeway(sched)
            self._bump("objects")

    def on_alive(self, key: str, alive: bool, wall_s: float) -> None:
        """A liveliness token ``valun/<scenario>/alive/<service>/<instance>`` appeared/vanished."""
        parts = key.split("/")
        if len(parts) < 2:
            return
        service, instance = parts[-2], parts[-1]
        s = self.services.setdefault(f"{service}/{instance}", {"service": service, "instance": instance})
        if s.get("alive") != alive:
            s["alive"] = alive
            s["alive_wall_s"] = wall_s
            self._bump("services")

    def set_alive_set(self, alive_keys: list[str], wall_s: float) -> None:
        """The full set of live tokens (after a (re)connection): known ones missing are down."""
        now = {"/".join(k.split("/")[-2:]) for k in alive_keys}
        for k in alive_keys:
            self.on_alive(k, True, wall_s)
        for key, s in self.services.items():
            if s.get("alive") and key not in now:
                s["alive"] = False
                s["alive_wall_s"] = wall_s
                self._bump("services")

    def set_bus(self, connected: bool, wall_s: float) -> None:
        if connected != self.bus_connected:
            self.bus_connected = connected
            self.bus_since_wall_s = wall_s
            self._bump("services")

    def on_clock(self, msg: ClockState, wall_s: float) -> None:
        self.clock = msg
        self._bump("clock")

    # --- operator actions --------------------------------------------------------------
    def on_action_sent(self, action: OperatorAction, owner: str, wall_s: float) -> None:
        self.actions[action.action_id] = {"action_id": action.action_id, "action": action.action,
                                          "target": action.target, "owner": owner, "t_s": action.t_s,
                                          "sent_wall_s": wall_s, "state": "pending", "detail": "", "by": ""}
        while len(self.actions) > self.config.max_actions:
            self.actions.pop(next(iter(self.actions)))
        self._bump("actions")

    def on_ack(self, msg: ActionAck, wall_s: float) -> None:
        a = self.actions.get(msg.action_id)
        if a is None:
            return   # another operator's action
        a.update(state="ok" if msg.ok else "refused", detail=msg.detail, by=msg.by, ack_wall_s=wall_s)
        if msg.ok and a["action"] == OperatorVerb.PAUSE:
            self.paused = True
            self._bump("mission")
        elif msg.ok and a["action"] == OperatorVerb.RESUME:
            self.paused = False
            self._bump("mission")
        elif msg.ok and a["action"] == OperatorVerb.SEND_HOME:
            uid = _parse_int(a["target"])
            if uid in self.uavs:
                self.uavs[uid]["operator_home"] = True
                self._bump("uavs")
        self._bump("actions")

    def expire_actions(self, wall_s: float) -> None:
        for a in self.actions.values():
            if a["state"] == "pending" and wall_s - a["sent_wall_s"] > self.config.ack_timeout_s:
                a["state"] = "no_ack"
                a["detail"] = f"no acknowledgement from {a['owner']} within {self.config.ack_timeout_s:.0f} s"
                self._bump("actions")

    # --- derived -------------------------------------------------------------------------
    def uav_link_ok(self, u: dict[str, Any], wall_s: float) -> bool:
        if "wall_s" not in u or wall_s - u["wall_s"] > self.config.link_timeout_s:
            return False
        agent = self.services.get(f"uav-agent/{u['id']}")
        return not (agent is not None and agent.get("alive") is False)

    def alerts(self, mission_now_s: float, wall_s: float) -> list[dict[str, Any]]:
        """Alerts for the operator, most severe first: ``{id, level, kind, text}``, level
        ``critical`` | ``warning`` | ``info``."""
        out: list[dict[str, Any]] = []
        if not self.bus_connected:
            out.append({"id": "bus", "level": "critical", "kind": "bus_down",
                        "text": "Message bus (router) unreachable: the picture is frozen"})
        for uid in sorted(self.uavs):
            u = self.uavs[uid]
            if "wall_s" not in u:
                continue
            if not self.uav_link_ok(u, wall_s):
                age = wall_s - u["wall_s"]
                out.append({"id": f"link-{uid}", "level": "critical", "kind": "uav_link_lost", "uav": uid,
                            "text": f"UAV {uid}: link lost (no telemetry for {age:.0f} s)"})
            elif u.get("link_quality", 1.0) < self.config.low_link_quality:
                out.append({"id": f"linkq-{uid}", "level": "warning", "kind": "uav_link_poor", "uav": uid,
                            "text": f"UAV {uid}: poor MAVLink link ({100 * u['link_quality']:.0f}% of messages)"})
            mode, state = str(u.get("mode", "")).upper(), str(u.get("state", "")).lower()
            if mode in (FlightMode.RTL, FlightMode.LAND) or "return" in state or "rtl" in state or u.get("command") == UavAction.RETURN:
                why = "operator's order" if u.get("operator_home") else "battery / failsafe"
                out.append({"id": f"rtl-{uid}", "level": "warning" if u.get("operator_home") else "critical",
                            "kind": "uav_return", "uav": uid,
                            "text": f"UAV {uid}: returning home ({mode or state}, {why}; battery "
                                    f"{100 * u.get('battery_frac', float('nan')):.0f}%)"})
        if self.flow is not None:
            age = mission_now_s - self.flow["t_valid_s"]
            if self.flow["status"] != FlowStatus.OK:
                out.append({"id": "flow-status", "level": "critical", "kind": "flow_failed",
                            "text": f"Flow fit {self.flow['status']}: {self.flow['detail'] or 'no detail'}"})
            elif age > self.config.flow_stale_factor * self.T_u_s:
                out.append({"id": "flow-stale", "level": "warning", "kind": "flow_stale",
                            "text": f"Flow fit stale: {age / 60:.0f} min old (T_u {self.T_u_s / 60:.0f} min)"})
        elif self.mission is not None and mission_now_s > self.mission.start_s:
            out.append({"id": "flow-none", "level": "warning", "kind": "flow_stale",
                        "text": "No flow fit received yet"})
        if self.bus_connected:
            for key in sorted(self.services):
                s = self.services[key]
                if s.get("alive") is False:
                    out.append({"id": f"svc-{key}", "level": "critical", "kind": "service_down", "service": key,
                                "text": f"Service {key} down (liveliness lost)"})
                elif s.get("state") == ServiceState.DEGRADED:
                    out.append({"id": f"svcd-{key}", "level": "warning", "kind": "service_degraded",
                                "service": key, "text": f"Service {key} degraded"})
        if self.paused:
            out.append({"id": "paused", "level": "info", "kind": "paused", "text": "Search paused: UAVs hold"})
        rank = {"critical": 0, "warning": 1, "info": 2}
        out.sort(key=lambda a: rank[a["level"]])
        return out

    # --- views -----------------------------------------------------------------------------
    def section(self, name: str, wall_s: float = 0.0) -> Any:
        if name == "uavs":
            out = []
            for uid in sorted(self.uavs):
                u = self.uavs[uid]
                v = {k: (_r(val, 2) if isinstance(val, float) else val) for k, val in u.items()
                     if k not in ("wall_s", "lat", "lon")}
                v["lat"], v["lon"] = _r(u.get("lat", math.nan), 6), _r(u.get("lon", math.nan), 6)
                v["track"] = self._uav_tracks[uid].xy()
                v["link_ok"] = self.uav_link_ok(u, wall_s) if "wall_s" in u else False
                v["telemetry_age_s"] = _r(wall_s - u["wall_s"], 1) if "wall_s" in u else None
                out.append(v)
            return out
        if name == "drifters":
            return [{"id": d["id"], "mmsi": d["mmsi"], "role": d.get("role", ""), "t_s": d["t_s"],
                     "x": _r(d["x"]), "y": _r(d["y"]), "ve_mps": _r(d["ve_mps"], 3), "vn_mps": _r(d["vn_mps"], 3),
                     "track": self._drifter_tracks[i].xy()}
                    for i, d in sorted(self.drifters.items())]
        if name == "flow":
            return self.flow
        if name == "field":
            return self.field
        if name == "captures":
            return self.captures
        if name == "detections":
            return sorted(self.detections.values(), key=lambda d: d["t_s"], reverse=True)
        if name == "objects":
            return self.objects_view()
        if name == "services":
            return {"bus_connected": self.bus_connected,
                    "list": [dict(s, key=k) for k, s in sorted(self.services.items())]}
        if name == "actions":
            return sorted(self.actions.values(), key=lambda a: a["sent_wall_s"], reverse=True)
        if name == "clock":
            c = self.clock
            return None if c is None else {"t0_wall_s": c.t0_wall_s, "t0_mission_s": c.t0_mission_s,
                                           "scale": c.scale, "paused": c.paused}
        if name == "mission":
            return {"paused": self.paused}
        raise KeyError(name)

    def captures_since(self, seq: int) -> list[dict[str, Any]]:
        """Captures newer than ``seq`` (the page keeps the older ones)."""
        if not self.captures or self.captures[-1]["seq"] <= seq:
            return []
        lo = 0
        hi = len(self.captures)
        while lo < hi:   # captures are in seq order
            mid = (lo + hi) // 2
            if self.captures[mid]["seq"] <= seq:
                lo = mid + 1
            else:
                hi = mid
        return self.captures[lo:]


def scenario_view(scenario: Scenario, mission_id: int = 1, simplify_m: float = 4.0) -> dict[str, Any]:
    """Static map data of a scenario for the page: land polygons (ENU m, clipped to the
    mission box), the box, target deployment circles, drifter launch points, UAV launch
    points, land unit, mission times, T_u and the colour map of the m overlay."""
    import shapely
    from shapely.geometry import MultiPolygon, Polygon

    dom = scenario.domain
    frame = scenario.frame
    x0, y0, x1, y1 = dom.box_m.bounds
    margin = 300.0
    clip = shapely.box(x0 - margin, y0 - margin, x1 + margin, y1 + margin)
    land = dom.land_m.intersection(clip).simplify(simplify_m, preserve_topology=True)
    polys = list(land.geoms) if isinstance(land, MultiPolygon) else ([land] if isinstance(land, Polygon) else
                                                                     [g for g in getattr(land, "geoms", [])
                                                                      if isinstance(g, Polygon)])
    rings = []
    for p in polys:
        if p.is_empty:
            continue
        rings.append([np.round(np.asarray(p.exterior.coords), 1).tolist()]
                     + [np.round(np.asarray(r.coords), 1).tolist() for r in p.interiors])

    def enu(lat: float, lon: float) -> list[float]:
        x, y = frame.to_enu(lat, lon)
        return [round(x, 1), round(y, 1)]

    mission = None
    try:
        ms = scenario.mission(mission_id)
        mission = {"id": ms.id, "start_s": ms.start_s, "end_s": ms.end_s, "deployment": ms.deployment,
                   "uavs": list(ms.uavs), "start_clock": scenario.unix_to_clock(ms.start_s),
                   "end_clock": scenario.unix_to_clock(ms.end_s)}
    except KeyError:
        pass
    lut = colormap_lut()
    return {
        "name": scenario.name,
        "utc_offset_h": scenario.utc_offset_h,
        "box": [x0, x1, y0, y1],
        "land": rings,
        "deployments": [{"name": d.name, "time_s": d.time_s, "center": enu(d.center.lat, d.center.lon),
                         "radius_m": d.radius_m, "n_targets": d.n_targets,
                         "active": mission is not None and d.name == mission["deployment"]}
                        for d in scenario.deployments],
        "drifter_deployments": [{"name": g.name, "time_s": g.time_s,
                                 "drifters": [{"id": d.id, "role": d.role, "xy": enu(d.lat, d.lon)} for d in g.drifters]}
                                for g in scenario.drifter_deployments],
        "uavs": [{"id": u.id, "launch": enu(u.launch.lat, u.launch.lon), "speed_mps": u.speed_mps,
                  "endurance_s": u.endurance_s} for u in scenario.uavs],
        "land_unit": enu(scenario.land_unit.lat, scenario.land_unit.lon),
        "mission": mission,
        "T_u_s": scenario.flow.T_u_s,
        "camera": {"footprint_w_m": scenario.camera.footprint_w_m, "footprint_h_m": scenario.camera.footprint_h_m},
        "colormap": ["#%02x%02x%02x" % tuple(int(c) for c in lut[i]) for i in range(0, 256, 32)] +
                    ["#%02x%02x%02x" % tuple(int(c) for c in lut[255])],
        "actions": ACTION_OWNERS,
        "search_object": {"category": scenario.search.category, "categories": sorted(CATEGORIES)},
    }

"""Mission files that ground stations load (pure: text and dicts in, text and dicts out;
no I/O here, the callers read and write the files).

- The MAVLink plain-text waypoint file ``QGC WPL 110`` (mavlink.io "File Formats",
  Mission Plain-Text File Format), which Mission Planner, QGroundControl and MAVProxy
  (``wp load``) read: a header line, then one tab-separated line per item
  ``INDEX CURRENT FRAME COMMAND P1 P2 P3 P4 X/LAT Y/LON Z/ALT AUTOCONTINUE``; item 0 is the
  home position (ArduPilot's convention), frame 0 (global, AMSL).
- QGroundControl's ``.plan`` (JSON; QGC developer guide "Plan File Format", version 1):
  ``fileType`` "Plan", ``version`` 1, ``groundStation``, ``mission`` {``version`` 2,
  ``firmwareType`` (MAV_AUTOPILOT, 3 ArduPilot), ``vehicleType`` (MAV_TYPE, 2
  quadrotor), ``cruiseSpeed``, ``hoverSpeed``, ``plannedHomePosition`` [lat, lon, alt
  AMSL], ``items`` of ``SimpleItem`` {type, command, frame, params[7], autoContinue,
  doJumpId, and for items with a position AMSLAltAboveTerrain, Altitude, AltitudeMode}},
  ``geoFence`` {circles, polygons, version 2}, ``rallyPoints`` {points, version 2}.

Items are ``WaypointItem``: MAVLink command ids and frames (common.xml), latitude and
longitude in degrees, altitude in metres in the item's frame (3 =
MAV_FRAME_GLOBAL_RELATIVE_ALT: above home).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

# MAVLink ids (common.xml) used by Valun's missions
CMD_NAV_WAYPOINT = 16
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_CHANGE_SPEED = 178
CMD_DO_SET_CAM_TRIGG_DIST = 206
CMD_IMAGE_START_CAPTURE = 2000
CMD_IMAGE_STOP_CAPTURE = 2001
FRAME_GLOBAL = 0
FRAME_MISSION = 2
FRAME_GLOBAL_RELATIVE_ALT = 3
NAV_WITH_POSITION = (CMD_NAV_WAYPOINT, CMD_NAV_LAND, CMD_NAV_TAKEOFF)
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_TYPE_QUADROTOR = 2
ALTITUDE_MODE_RELATIVE = 1      # QGC AltitudeMode: relative to home


@dataclass(frozen=True)
class WaypointItem:
    """One mission item: ``p1``..``p4`` the command's parameters; ``lat``/``lon`` degrees
    (0, 0: none), ``alt`` metres in ``frame``."""

    command: int
    frame: int = FRAME_GLOBAL_RELATIVE_ALT
    p1: float = 0.0
    p2: float = 0.0
    p3: float = 0.0
    p4: float = 0.0
    lat: float = 0.0
    lon: float = 0.0
    alt: float = 0.0
    autocontinue: bool = True

    @property
    def params(self) -> tuple[float, float, float, float, float, float, float]:
        return (self.p1, self.p2, self.p3, self.p4, self.lat, self.lon, self.alt)


def takeoff(alt_m: float, lat: float = 0.0, lon: float = 0.0) -> WaypointItem:
    return WaypointItem(CMD_NAV_TAKEOFF, lat=lat, lon=lon, alt=alt_m)


def waypoint(lat: float, lon: float, alt_m: float, hold_s: float = 0.0) -> WaypointItem:
    return WaypointItem(CMD_NAV_WAYPOINT, p1=hold_s, lat=lat, lon=lon, alt=alt_m)


def change_speed(speed_mps: float) -> WaypointItem:
    """DO_CHANGE_SPEED: p1 speed type 1 (ground speed), p2 m/s, p3 -1 (throttle unchanged)."""
    return WaypointItem(CMD_DO_CHANGE_SPEED, FRAME_MISSION, 1.0, float(speed_mps), -1.0)


def camera_interval(interval_s: float, count: int = 0) -> WaypointItem:
    """IMAGE_START_CAPTURE: p2 interval s, p3 images (0: until stopped)."""
    return WaypointItem(CMD_IMAGE_START_CAPTURE, FRAME_MISSION, 0.0, float(interval_s), float(count))


def camera_stop() -> WaypointItem:
    return WaypointItem(CMD_IMAGE_STOP_CAPTURE, FRAME_MISSION)


def camera_distance(dist_m: float, trigger_now: bool = True) -> WaypointItem:
    """DO_SET_CAM_TRIGG_DIST: p1 metres between images (0: stop), p3 1 = one image now."""
    return WaypointItem(CMD_DO_SET_CAM_TRIGG_DIST, FRAME_MISSION, float(dist_m), 0.0, 1.0 if trigger_now else 0.0)


def return_to_launch() -> WaypointItem:
    return WaypointItem(CMD_NAV_RETURN_TO_LAUNCH, FRAME_MISSION)


def _num(v: float) -> str:
    return repr(float(v)) if math.isfinite(v) else "0"


def to_qgc_wpl(home_lat: float, home_lon: float, home_alt_amsl_m: float, items: list[WaypointItem]) -> str:
    """The QGC WPL 110 text: item 0 the home position, then ``items``."""
    rows = [WaypointItem(CMD_NAV_WAYPOINT, FRAME_GLOBAL, lat=home_lat, lon=home_lon, alt=home_alt_amsl_m)] + list(items)
    lines = ["QGC WPL 110"]
    for k, it in enumerate(rows):
        vals = [str(k), "1" if k == 0 else "0", str(it.frame), str(it.command)] + [_num(p) for p in it.params]
        lines.append("\t".join(vals + ["1" if it.autocontinue else "0"]))
    return "\n".join(lines) + "\n"


def parse_qgc_wpl(text: str) -> tuple[tuple[float, float, float], list[WaypointItem]]:
    """((home lat, lon, alt AMSL), items after home) of a QGC WPL 110 file; ValueError if bad."""
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines or not lines[0].startswith("QGC WPL 110"):
        raise ValueError("not a QGC WPL 110 waypoint file")
    rows = []
    for n, ln in enumerate(lines[1:], start=2):
        f = ln.split()
        if len(f) != 12:
            raise ValueError(f"line {n}: {len(f)} fields, 12 expected")
        try:
            idx, _cur, frame, cmd = (int(v) for v in f[:4])
            p = [float(v) for v in f[4:11]]
            auto = int(f[11])
        except ValueError:
            raise ValueError(f"line {n}: not numbers") from None
        if idx != len(rows):
            raise ValueError(f"line {n}: index {idx}, expected {len(rows)}")
        rows.append(WaypointItem(cmd, frame, *p, autocontinue=bool(auto)))
    if not rows:
        raise ValueError("no home item")
    home = rows[0]
    return (home.lat, home.lon, home.alt), rows[1:]


def to_qgc_plan(home_lat: float, home_lon: float, home_alt_amsl_m: float, items: list[WaypointItem],
                cruise_speed_mps: float, hover_speed_mps: float, ground_station: str = "Valun",
                firmware_type: int = MAV_AUTOPILOT_ARDUPILOTMEGA, vehicle_type: int = MAV_TYPE_QUADROTOR) -> dict:
    """The QGroundControl .plan document (a JSON-able dict)."""
    out = []
    for k, it in enumerate(items, start=1):
        d = {"type": "SimpleItem", "command": it.command, "frame": it.frame,
             "params": [float(p) for p in it.params], "autoContinue": bool(it.autocontinue), "doJumpId": k}
        if it.command in NAV_WITH_POSITION:
            d.update({"AMSLAltAboveTerrain": None, "Altitude": float(it.alt), "AltitudeMode": ALTITUDE_MODE_RELATIVE})
        out.append(d)
    return {
        "fileType": "Plan", "version": 1, "groundStation": ground_station,
        "mission": {"version": 2, "firmwareType": firmware_type, "vehicleType": vehicle_type,
                    "cruiseSpeed": float(cruise_speed_mps), "hoverSpeed": float(hover_speed_mps),
                    "globalPlanAltitudeMode": ALTITUDE_MODE_RELATIVE,
                    "plannedHomePosition": [float(home_lat), float(home_lon), float(home_alt_amsl_m)],
                    "items": out},
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "rallyPoints": {"points": [], "version": 2},
    }


def parse_qgc_plan(doc: dict) -> tuple[tuple[float, float, float], list[WaypointItem]]:
    """((home lat, lon, alt AMSL), items) of a .plan document's SimpleItems; ValueError if
    it is not a plan or holds complex items (surveys: export them as waypoints first)."""
    if doc.get("fileType") != "Plan" or "mission" not in doc:
        raise ValueError("not a QGroundControl plan")
    mis = doc["mission"]
    home = mis.get("plannedHomePosition") or [0.0, 0.0, 0.0]
    items = []
    for it in mis.get("items", []):
        if it.get("type") != "SimpleItem":
            raise ValueError(f"plan item of type {it.get('type')!r}: only SimpleItem is supported")
        p = [0.0 if v is None else float(v) for v in it["params"]]
        items.append(WaypointItem(int(it["command"]), int(it["frame"]), *p, autocontinue=bool(it.get("autoContinue",
                                                                                                        True))))
    return (float(home[0]), float(home[1]), float(home[2])), items

"""``valun uav-agent``: the per-UAV edge agent between the GCS (Zenoh) and the vehicle
(MAVLink 2, e.g. ArduCopter or ``valun sim-uav``).

- runs the mission state machine (services.uav_agent.statemachine): GUIDED, arm, take
  off, camera on, follow the GCS's UavCommand (keys.uav_command(id)) by velocity+yaw
  targets streamed at 8 Hz (mission time; capped at ``--max-setpoint-wall-hz``), return
  on the GCS's order, the operator's ``send_home`` (keys.operator_action("uav-<id>")) or
  its own safety rules (battery, geofence), hold or continue when the GCS goes silent;
- publishes UavTelemetry on keys.uav_telemetry(id) and one ImageCapture per
  CAMERA_IMAGE_CAPTURED on keys.uav_capture(id), with the image footprint on the sea
  (shared.camera) as lat/lon corners;
- journals everything it publishes (services.uav_agent.journal) and re-delivers, in
  order and marked late, what the GCS may have missed during an outage (GCS liveliness
  keys.alive("gcs", "*"));
- records the vehicle's MAVLink stream (both directions) as a .tlog in ``--state-dir``.
"""
from __future__ import annotations

import argparse
import logging
import math
import select
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.uav_agent.guidance import Fence, GuidanceConfig, Setpoint, guide
from services.uav_agent.journal import Journal
from shared.mavlink import Rate, TlogWriter, mavlink, open_mavlink, parse_signing_key
from services.uav_agent.mission_upload import MissionUploader, WireItem
from services.uav_agent.statemachine import Action, AgentConfig, MissionStateMachine, Observation, State
from shared.camera import footprint_enu, quat_to_matrix
from shared.clock import MissionClock
from shared.bus import connect_bus
from shared.keys import Keys
from shared.messages import (ActionAck, ClockState, ImageCapture, OperatorAction, ServiceStatus, UavCommand,
                             UavTelemetry)
from shared.scenario import Scenario, load_scenario
from shared.messages import FlightMode, OperatorVerb, UavAction

log = logging.getLogger("valun.uav_agent")

#: UavTelemetry on the bus: (Hz of mission time, at most this many per wall second)
TELEMETRY_RATE = (2.0, 10.0)

MODE_NUMBERS = {"STABILIZE": 0, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9}
MODE_NAMES = {v: k for k, v in MODE_NUMBERS.items()}
MASK_VELOCITY_YAW = 0b0000_1001_1100_0111   # use vx, vy, vz, yaw
MASK_POSITION_YAW = 0b0000_1001_1111_1000   # use lat, lon, alt, yaw
COMMAND_ACTIONS = ("search", "hold", "return", "resume", "land")


def image_top_heading_deg(q_wxyz: np.ndarray) -> float:
    """Heading (deg clockwise from north) the top of the image faces: the gimbal's -z
    axis in NED. Euler yaw is undefined for a nadir camera (pitch -90 deg)."""
    r = quat_to_matrix(q_wxyz)
    return math.degrees(math.atan2(-r[1, 2], -r[0, 2])) % 360.0


@dataclass
class VehicleView:
    """What the agent knows of its vehicle, from its MAVLink stream (mission times)."""

    heartbeat_t: float = -math.inf
    armed: bool = False
    mode: str = "UNKNOWN"
    lat: float = math.nan
    lon: float = math.nan
    alt_amsl_m: float = math.nan
    alt_m: float = math.nan              # above home
    ve_mps: float = 0.0
    vn_mps: float = 0.0
    heading_deg: float = 0.0
    position_t: float = -math.inf
    gps_fix: int = 0
    battery_frac: float = math.nan
    battery_remaining_s: float = math.nan
    home_lat: float = math.nan
    home_lon: float = math.nan
    camera_on: bool = False
    statustext: list[str] = field(default_factory=list)


class UavAgent:
    def __init__(self, scenario: Scenario, uav_id: int, url: str, state_dir: Path, clock: MissionClock, bus: Any,
                 *, signing_key: bytes | None = None, on_gcs_loss: str = "hold", vehicle_sysid: int | None = None,
                 command_timeout_s: float = 10.0, fence_margin_m: float = 50.0, ack_grace_s: float = 12.0,
                 max_setpoint_wall_hz: float = 150.0, baud: int = 57600,
                 vehicle_params: dict[str, float] | None = None, mission: list[WireItem] | None = None) -> None:
        self.scenario, self.uav_id, self.clock, self.bus = scenario, uav_id, clock, bus
        self.keys = Keys(scenario.name)
        self.frame = scenario.frame
        self.spec = scenario.uav(uav_id)
        self.fence = Fence.from_scenario(scenario, fence_margin_m)
        self.vehicle_sysid = vehicle_sysid or uav_id
        self.guidance = GuidanceConfig(altitude_m=self.spec.altitude_m)
        self.sm = MissionStateMachine(AgentConfig(takeoff_alt_m=self.spec.altitude_m,
                                                  camera_interval_s=scenario.camera.interval_s,
                                                  on_gcs_loss=on_gcs_loss, command_timeout_s=command_timeout_s,
                                                  reserve_s=self.spec.reserve_s,
                                                  flight_mode="AUTO" if mission else "GUIDED"))
        # AUTO mode: the mission (e.g. `valun plan`'s) is uploaded before the launch and flown
        # by the vehicle itself; the agent streams no guided setpoints then
        self.uploader = MissionUploader(mission) if mission else None
        self._upload_failed_wall = -math.inf
        state_dir.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(clock.now()))
        self.tlog = TlogWriter(state_dir / f"uav{uav_id}-{stamp}.tlog")
        self.journal = Journal(state_dir / f"uav{uav_id}-journal.msgpack", ack_grace_s=ack_grace_s,
                               late_after_s=max(3 * scenario.camera.interval_s, 10.0))
        if self.journal.restored:
            log.info("journal: %d undelivered records from a previous run will be re-sent", self.journal.restored)
        self.conn = open_mavlink(url, source_system=255, source_component=mavlink.MAV_COMP_ID_MISSIONPLANNER,
                                 signing_key=signing_key, baud=baud)
        self.conn.mav.set_send_callback(self._on_sent)
        self.v = VehicleView()
        self.counters: dict[str, int] = {k: 0 for k in (
            "mavlink_rx", "mavlink_bad", "commands", "commands_bad", "commands_stale", "captures",
            "captures_failed", "captures_duplicate", "captures_requested", "captures_unrecovered", "telemetry", "published", "late_sent", "setpoints",
            "vehicle_acks_rejected", "operator_actions", "journal_acked")}
        self._lock = threading.Lock()
        self.command: UavCommand | None = None
        self.command_rx_t = -math.inf
        self.operator_home = False
        self.gcs_tokens: set[str] = set()
        self.images_seen: set[int] = set()
        self.max_image_index = -1
        self.missing: dict[int, list[float]] = {}   # image index -> [last request t, requests]
        self.hold_xy: tuple[float, float] | None = None
        self.last_setpoint: Setpoint | None = None
        last_tel = self.journal.last_by_key.get(self.keys.uav_telemetry(uav_id))
        self.telemetry_seq = int(getattr(last_tel, "seq", 0))   # numbering goes on after a restart
        self.setpoint_rate = Rate(8.0, max_setpoint_wall_hz)   # >= 5 Hz with loop jitter
        # 2 Hz (mission), up to 50 Hz wall: several heartbeats within the vehicle's
        # FS_GCS_TIMEOUT even on a fast mission clock
        self.heartbeat_rate = Rate(2.0, 50.0)
        self.telemetry_rate = Rate(*TELEMETRY_RATE)
        self._lq_counts = (0, 0)
        self.stop = threading.Event()
        self._wake = threading.Event()
        self._last_status_wall = 0.0
        self._bad_log_wall = 0.0
        # vehicle parameters the agent sets at connect (PARAM_SET until PARAM_VALUE confirms):
        # FS_GCS_ENABLE, because ArduCopter's GCS failsafe is off unless it is set
        self.params_wanted: dict[str, float] = dict(vehicle_params or {})
        self.params_confirmed: set[str] = set()
        self._param_tries = 0
        self._param_last_wall = -math.inf

    # ------------------------------------------------------------ bus inputs -------
    def on_command(self, _key: str, cmd: UavCommand) -> None:
        if cmd.uav_id != self.uav_id or cmd.action not in COMMAND_ACTIONS:
            self.counters["commands_bad"] += 1
            log.warning("ignoring a command for uav %s with action %r", cmd.uav_id, cmd.action)
            return
        with self._lock:
            prev = self.command
            if prev is not None and cmd.t_s < prev.t_s - 1e-6:
                self.counters["commands_stale"] += 1
                return
            self.command, self.command_rx_t = cmd, self.clock.now()
        self.counters["commands"] += 1

    def on_operator(self, _key: str, act: OperatorAction) -> None:
        self.counters["operator_actions"] += 1
        ok = act.action == OperatorVerb.SEND_HOME
        if ok:
            with self._lock:
                self.operator_home = True
            log.warning("operator %s: send home", act.operator or "?")
        try:
            self.bus.publish(self.keys.action_ack, ActionAck(act.action_id, ok, f"uav-agent-{self.uav_id}",
                                                              "returning home" if ok else
                                                              f"{act.action} is not handled by the UAV agent",
                                                              self.clock.now()))
        except Exception as exc:
            log.warning("cannot acknowledge operator action: %s", exc)

    def on_gcs_alive(self, key: str, alive: bool) -> None:
        with self._lock:
            (self.gcs_tokens.add if alive else self.gcs_tokens.discard)(key)
        log.info("GCS %s %s", key, "alive" if alive else "gone")
        self._wake.set()

    @property
    def gcs_alive(self) -> bool:
        with self._lock:
            return bool(self.gcs_tokens)

    # ------------------------------------------------------------- MAVLink ---------
    def _on_sent(self, msg: Any) -> None:
        self.tlog.write(self.clock.now(), msg.get_msgbuf())

    def _receive(self, now: float) -> None:
        for _ in range(1000):
            try:
                msg = self.conn.recv_msg()
            except Exception as exc:
                self.counters["mavlink_bad"] += 1
                log.warning("bad MAVLink input: %s", exc)
                continue
            if msg is None:
                return
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                self.counters["mavlink_bad"] += 1
                if time.monotonic() - self._bad_log_wall > 10:
                    self._bad_log_wall = time.monotonic()
                    log.warning("rejected MAVLink packet: %s", getattr(msg, "reason", "bad data"))
                continue
            self.tlog.write(now, msg.get_msgbuf())
            if msg.get_srcSystem() != self.vehicle_sysid:
                continue
            self.counters["mavlink_rx"] += 1
            try:
                self._handle(msg, mtype, now)
            except Exception:
                self.counters["mavlink_bad"] += 1
                log.exception("failed to handle %s", mtype)

    def _handle(self, msg: Any, mtype: str, now: float) -> None:
        v = self.v
        if mtype == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return
            v.heartbeat_t = now
            v.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            v.mode = MODE_NAMES.get(msg.custom_mode, f"MODE{msg.custom_mode}")
        elif mtype == "GLOBAL_POSITION_INT":
            v.lat, v.lon = msg.lat / 1e7, msg.lon / 1e7
            v.alt_amsl_m, v.alt_m = msg.alt / 1000.0, msg.relative_alt / 1000.0
            v.vn_mps, v.ve_mps = msg.vx / 100.0, msg.vy / 100.0
            if msg.hdg != 65535:
                v.heading_deg = msg.hdg / 100.0
            v.position_t = now
            if not v.armed and not math.isfinite(v.home_lat) and v.gps_fix >= 3:
                v.home_lat, v.home_lon = v.lat, v.lon
        elif mtype == "GPS_RAW_INT":
            v.gps_fix = msg.fix_type
        elif mtype == "HOME_POSITION":
            v.home_lat, v.home_lon = msg.latitude / 1e7, msg.longitude / 1e7
        elif mtype == "BATTERY_STATUS":
            if msg.battery_remaining >= 0:
                v.battery_frac = msg.battery_remaining / 100.0
            v.battery_remaining_s = (float(msg.time_remaining) if getattr(msg, "time_remaining", 0) > 0
                                     else v.battery_frac * self.spec.endurance_s)
        elif mtype == "SYS_STATUS":
            if msg.battery_remaining >= 0 and not math.isfinite(v.battery_remaining_s):
                v.battery_frac = msg.battery_remaining / 100.0
                v.battery_remaining_s = v.battery_frac * self.spec.endurance_s
        elif mtype == "COMMAND_ACK":
            ok = msg.result == mavlink.MAV_RESULT_ACCEPTED
            if msg.command == mavlink.MAV_CMD_IMAGE_START_CAPTURE and ok:
                v.camera_on = True
            elif msg.command == mavlink.MAV_CMD_IMAGE_STOP_CAPTURE and ok:
                v.camera_on = False
            if not ok:
                self.counters["vehicle_acks_rejected"] += 1
                log.warning("vehicle refused command %d: result %d", msg.command, msg.result)
        elif mtype == "CAMERA_IMAGE_CAPTURED":
            self._capture(msg, now)
        elif mtype == "CAMERA_CAPTURE_STATUS":
            # images the camera has taken that never reached us (lost at the end of a run)
            for idx in range(self.max_image_index + 1, int(msg.image_count)):
                self.missing.setdefault(idx, [-math.inf, 0])
        elif mtype in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and self.uploader is not None:
            it = self.uploader.on_request(int(msg.seq), time.monotonic())
            if it is not None:
                self.conn.mav.mission_item_int_send(self.vehicle_sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, it.seq, it.frame,
                                                    it.command, 0, it.autocontinue, it.p1, it.p2, it.p3, it.p4, it.x,
                                                    it.y, it.z, 0)
        elif mtype == "MISSION_ACK" and self.uploader is not None and msg.mission_type == 0:
            self.uploader.on_ack(int(msg.type))
            if self.uploader.state == "done":
                log.info("mission of %d items uploaded", self.uploader.count)
            elif self.uploader.state == "failed":
                log.error("mission upload failed: %s", self.uploader.detail)
        elif mtype == "PARAM_VALUE":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
            name = name.split("\x00")[0]
            want = self.params_wanted.get(name)
            if want is not None and abs(float(msg.param_value) - want) <= 1e-3 * max(1.0, abs(want)):
                if name not in self.params_confirmed:
                    log.info("vehicle parameter %s = %g", name, want)
                self.params_confirmed.add(name)
        elif mtype == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            log.info("vehicle: %s", text.rstrip("\x00"))

    def _capture(self, msg: Any, now: float) -> None:
        idx = int(msg.image_index)
        if idx in self.images_seen:
            self.counters["captures_duplicate"] += 1
            return
        self.images_seen.add(idx)
        self.missing.pop(idx, None)
        for gap in range(self.max_image_index + 1, idx):
            if gap not in self.images_seen:
                self.missing.setdefault(gap, [-math.inf, 0])   # [last request t, requests]
        self.max_image_index = max(self.max_image_index, idx)
        q = np.array([float(c) for c in msg.q], dtype=np.float64)
        lat, lon, alt = msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0
        ok = msg.capture_result == 1
        heading = image_top_heading_deg(q) if np.linalg.norm(q) > 0.5 else self.v.heading_deg
        fp = np.zeros((0, 2))
        if np.linalg.norm(q) > 0.5 and alt > 0.5:
            x, y = self.frame.to_enu(lat, lon)
            corners = footprint_enu(self.scenario.camera, x, y, alt, q)
            if np.all(np.isfinite(corners)):
                la, lo = self.frame.to_latlon(corners[:, 0], corners[:, 1])
                fp = np.stack([la, lo], axis=1)
        url = msg.file_url if isinstance(msg.file_url, str) else msg.file_url.decode(errors="replace")
        t_cap = msg.time_utc / 1e6 if msg.time_utc > 0 else now
        cap = ImageCapture(self.uav_id, f"{self.uav_id}-{idx}", idx, t_cap, lat, lon, alt, q, heading, ok,
                           url.rstrip("\x00"), fp)
        self.counters["captures"] += 1
        if not ok:
            self.counters["captures_failed"] += 1
        self.journal.append(self.keys.uav_capture(self.uav_id), t_cap, cap)
        self._wake.set()

    def request_missing_captures(self, now: float) -> None:
        """Ask the vehicle again for CAMERA_IMAGE_CAPTURED records lost on the link (gaps in
        image_index): MAV_CMD_REQUEST_MESSAGE(263, index), every 2 s, up to 10 times."""
        if not self.missing or now - self.v.heartbeat_t > 2.0:
            return
        sent = 0
        for idx, st in sorted(self.missing.items()):
            if st[1] >= 10:
                continue
            if now - st[0] >= 2.0 and sent < 5:
                st[0], st[1] = now, st[1] + 1
                sent += 1
                self.counters["captures_requested"] += 1
                self._command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED, idx)
        for idx in [i for i, st in self.missing.items() if st[1] >= 10 and now - st[0] > 5.0]:
            del self.missing[idx]
            self.counters["captures_unrecovered"] += 1
            log.error("capture %d-%d never arrived from the vehicle", self.uav_id, idx)

    PARAM_RETRY_WALL_S = 1.0
    PARAM_TRIES = 10

    @property
    def params_ready(self) -> bool:
        """The wanted parameters are confirmed, or the vehicle never answered them (a
        vehicle without them, e.g. not ArduPilot: logged once, then the mission goes on)."""
        return set(self.params_wanted) <= self.params_confirmed or self._param_tries >= self.PARAM_TRIES

    def set_vehicle_params(self, now: float) -> None:
        """PARAM_SET of each wanted parameter not yet confirmed by a PARAM_VALUE, once a
        second (wall) while the vehicle is heard, up to PARAM_TRIES times."""
        if self.params_ready or now - self.v.heartbeat_t > 2.0:
            return
        if time.monotonic() - self._param_last_wall < self.PARAM_RETRY_WALL_S:
            return
        self._param_last_wall = time.monotonic()
        self._param_tries += 1
        for name, value in self.params_wanted.items():
            if name not in self.params_confirmed:
                ptype = mavlink.MAV_PARAM_TYPE_REAL32 if value != int(value) else mavlink.MAV_PARAM_TYPE_INT32
                self.conn.mav.param_set_send(self.vehicle_sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, name.encode(),
                                             float(value), ptype)
        if self.params_ready:
            log.error("vehicle did not confirm parameters %s: flying with its own settings",
                      sorted(set(self.params_wanted) - self.params_confirmed))

    def upload_mission(self, now: float) -> None:
        """Drive the mission upload (services.uav_agent.mission_upload) once the vehicle is
        heard; a failed upload starts again after 3 s (wall)."""
        up = self.uploader
        if up is None or up.state == "done" or now - self.v.heartbeat_t > 2.0:
            return
        if up.state == "failed":
            if not math.isfinite(self._upload_failed_wall):
                self._upload_failed_wall = time.monotonic()
            if time.monotonic() - self._upload_failed_wall < 3.0:
                return
            self._upload_failed_wall = -math.inf
            up.restart()
        if up.poll(time.monotonic()):
            self.conn.mav.mission_count_send(self.vehicle_sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, up.count, 0)

    @property
    def vehicle_ready(self) -> bool:
        return self.params_ready and (self.uploader is None or self.uploader.state == "done")

    def _command_long(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.vehicle_sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, command, 0, *p)

    def _do(self, a: Action) -> None:
        log.info("-> vehicle: %s %s%s", a.kind, a.mode, f" {a.value:g}" if a.value else "")
        if a.kind == "set_mode":
            self._command_long(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                               MODE_NUMBERS[a.mode])
        elif a.kind == "arm":
            self._command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        elif a.kind == "takeoff":
            self._command_long(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, a.value)
        elif a.kind == "camera_start":
            self._command_long(mavlink.MAV_CMD_IMAGE_START_CAPTURE, 0, a.value, 0)
        elif a.kind == "camera_stop":
            self._command_long(mavlink.MAV_CMD_IMAGE_STOP_CAPTURE)

    def _send_setpoint(self, sp: Setpoint) -> None:
        sysid, comp = self.vehicle_sysid, mavlink.MAV_COMP_ID_AUTOPILOT1
        yaw = math.radians(sp.yaw_deg)
        frame = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        if sp.kind == "velocity":
            self.conn.mav.set_position_target_global_int_send(0, sysid, comp, frame, MASK_VELOCITY_YAW, 0, 0, 0.0,
                                                              sp.vn_mps, sp.ve_mps, -sp.vu_mps, 0, 0, 0, yaw, 0)
        else:
            lat, lon = self.frame.to_latlon(sp.x_m, sp.y_m)
            self.conn.mav.set_position_target_global_int_send(0, sysid, comp, frame, MASK_POSITION_YAW,
                                                              int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                              float(sp.alt_m), 0, 0, 0, 0, 0, 0, yaw, 0)
        self.counters["setpoints"] += 1
        self.last_setpoint = sp

    # -------------------------------------------------------------- control --------
    def _position_enu(self) -> tuple[float, float] | None:
        if not (math.isfinite(self.v.lat) and math.isfinite(self.v.lon)):
            return None
        return self.frame.to_enu(self.v.lat, self.v.lon)

    def _dist_home(self, xy: tuple[float, float] | None) -> float:
        v = self.v
        if xy is None:
            return 0.0
        if math.isfinite(v.home_lat):
            hx, hy = self.frame.to_enu(v.home_lat, v.home_lon)
        else:
            hx, hy = self.frame.to_enu(self.spec.launch.lat, self.spec.launch.lon)
        return math.hypot(xy[0] - hx, xy[1] - hy)

    def observe(self, now: float) -> Observation:
        v, xy = self.v, self._position_enu()
        with self._lock:
            cmd, rx_t, home = self.command, self.command_rx_t, self.operator_home
        outside = False
        if xy is not None and v.armed:
            f, m = self.fence, self.fence.margin_m
            outside = not (f.x_min - m <= xy[0] <= f.x_max + m and f.y_min - m <= xy[1] <= f.y_max + m)
        return Observation(
            t_s=now, vehicle_seen=now - v.heartbeat_t <= self.sm.cfg.vehicle_timeout_s, gps_ok=v.gps_fix >= 3,
            armed=v.armed, mode=v.mode, alt_m=v.alt_m if math.isfinite(v.alt_m) else 0.0,
            battery_remaining_s=v.battery_remaining_s, dist_home_m=self._dist_home(xy), camera_on=v.camera_on,
            gcs_alive=self.gcs_alive, command=cmd, command_age_s=now - rx_t, operator_home=home,
            outside_fence=outside, vehicle_ready=self.vehicle_ready)

    def control(self, now: float) -> None:
        obs = self.observe(now)
        state_before = self.sm.state
        for a in self.sm.update(obs):
            self._do(a)
        if self.sm.state != state_before:
            log.info("state %s -> %s %s", state_before.value, self.sm.state.value, self.sm.reason)
            self._last_status_wall = 0.0   # report the new state at once
        if not self.sm.controls_vehicle or self.v.mode != FlightMode.GUIDED:
            self.hold_xy = None
            return
        if not self.setpoint_rate.due(now, self.clock.scale):
            return
        xy = self._position_enu()
        if xy is None:
            return
        fresh = obs.gcs_alive and obs.command is not None and obs.command_age_s <= self.sm.cfg.command_timeout_s
        cmd = obs.command if self.sm.state != State.CAMERA else None
        holding = cmd is None or not fresh or cmd.action == UavAction.HOLD
        if holding and self.hold_xy is None:
            self.hold_xy = xy        # where holding / continuing began
        elif not holding:
            self.hold_xy = None
        sp = guide(cmd, fresh and self.sm.state != State.CAMERA, self.sm.cfg.on_gcs_loss, xy[0], xy[1], obs.alt_m,
                   self.v.heading_deg, self.hold_xy, self.frame, self.fence, self.guidance)
        self._send_setpoint(sp)

    def _link_quality(self) -> float:
        c, l_ = self.conn.mav_count, self.conn.mav_loss
        dc, dl = c - self._lq_counts[0], l_ - self._lq_counts[1]
        self._lq_counts = (c, l_)
        return dc / (dc + dl) if dc + dl > 0 else 0.0

    def telemetry(self, now: float) -> None:
        v = self.v
        if not math.isfinite(v.lat) or now - v.heartbeat_t > self.sm.cfg.vehicle_timeout_s * 4:
            return
        self.telemetry_seq += 1
        msg = UavTelemetry(self.uav_id, now, v.lat, v.lon, v.alt_m, v.heading_deg, math.hypot(v.ve_mps, v.vn_mps),
                           v.battery_frac if math.isfinite(v.battery_frac) else 0.0,
                           v.battery_remaining_s if math.isfinite(v.battery_remaining_s) else 0.0,
                           v.mode, v.armed, self._link_quality(), self.sm.state.value, self.telemetry_seq)
        self.counters["telemetry"] += 1
        self.journal.append(self.keys.uav_telemetry(self.uav_id), now, msg)
        self._wake.set()

    # ------------------------------------------------------------- delivery --------
    def deliver_loop(self) -> None:
        """Publishes journal records in order whenever the GCS is alive."""
        tel_key = self.keys.uav_telemetry(self.uav_id)
        while not self.stop.is_set():
            self._wake.wait(0.05)
            self._wake.clear()
            wall = time.monotonic()
            self.journal.set_gcs(self.gcs_alive, wall)
            for key, msg in self.journal.to_send(self.clock.now(), wall):
                try:
                    if key == tel_key and not msg.late:
                        self.bus.publish_state(key, msg, block=False)
                    else:
                        self.bus.publish(key, msg, block=key != tel_key)
                    self.counters["published"] += 1
                    if getattr(msg, "late", False):
                        self.counters["late_sent"] += 1
                except Exception as exc:  # e.g. the session closing: stays in the journal
                    log.warning("publish failed: %s", exc)
            self.counters["journal_acked"] += self.journal.acknowledge(wall)

    def status(self) -> None:
        if time.monotonic() - self._last_status_wall < 5.0:
            return
        self._last_status_wall = time.monotonic()
        c = dict(self.counters)
        c["journal_pending"] = self.journal.pending
        try:
            self.bus.publish_state(self.keys.status(f"uav-agent-{self.uav_id}"), ServiceStatus(
                "uav-agent", str(self.uav_id), self.clock.now(), "running" if self.sm.state != State.WAIT_VEHICLE
                else "starting", c, {"state": self.sm.state.value, "reason": self.sm.reason, "mode": self.v.mode,
                                     "gcs_alive": self.gcs_alive, "tlog": str(self.tlog.path)}), block=False)
        except Exception as exc:
            log.warning("status publish failed: %s", exc)

    # ---------------------------------------------------------------- loop ---------
    def run(self) -> None:
        deliver = threading.Thread(target=self.deliver_loop, name="deliver", daemon=True)
        deliver.start()
        fd = self.conn.fd
        last_flush = time.monotonic()
        while not self.stop.is_set():
            now = self.clock.now()
            self._receive(now)
            self.set_vehicle_params(now)
            if self.params_ready:
                self.upload_mission(now)
            self.control(now)
            self.request_missing_captures(now)
            scale = self.clock.scale
            if self.heartbeat_rate.due(now, scale):
                self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                             mavlink.MAV_STATE_ACTIVE)
            if self.telemetry_rate.due(now, scale):
                self.telemetry(now)
            self.status()
            if time.monotonic() - last_flush > 1.0:
                self.tlog.flush()
                last_flush = time.monotonic()
            try:
                select.select([fd], [], [], 0.01)
            except (OSError, ValueError):
                time.sleep(0.01)
        self._wake.set()
        deliver.join(2)

    def close(self) -> None:
        self.tlog.close()
        self.journal.close()
        try:
            self.conn.close()
        except Exception:
            pass


def read_mission_file(path: Path) -> list[WireItem]:
    """A .plan (JSON) or QGC WPL 110 file as the upload's items (home first)."""
    import json

    from services.uav_agent import mission_files as mf
    from services.uav_agent.mission_upload import wire_items

    text = Path(path).read_text()
    if text.lstrip().startswith("{"):
        home, items = mf.parse_qgc_plan(json.loads(text))
    else:
        home, items = mf.parse_qgc_wpl(text)
    if not items:
        raise ValueError(f"{path}: no mission items")
    return wire_items(home, items)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="valun uav-agent", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--id", type=int, default=1, help="UAV id in the scenario")
    ap.add_argument("--mavlink", default=None,
                    help="vehicle link: udpin:HOST:PORT, udpout:, tcp:HOST:PORT, serial:DEV[:BAUD]; "
                         "default udpin:127.0.0.1:<14550+10*id>")
    ap.add_argument("--baud", type=int, default=57600)
    ap.add_argument("--state-dir", default="state", help="journal and .tlog files")
    ap.add_argument("--signing-key", default=None, help="MAVLink 2 signing secret, 64 hex digits")
    ap.add_argument("--on-gcs-loss", choices=("hold", "continue"), default="hold",
                    help="when the GCS's liveliness or commands stop: hold position, or finish the last leg")
    ap.add_argument("--command-timeout-s", type=float, default=10.0, help="mission seconds without a command = lost")
    ap.add_argument("--vehicle-sysid", type=int, default=None, help="vehicle's MAVLink system id, default --id")
    ap.add_argument("--fence-margin-m", type=float, default=50.0)
    ap.add_argument("--max-setpoint-wall-hz", type=float, default=150.0,
                    help="cap on the guided-target stream in wall time (8 Hz mission time below it)")
    ap.add_argument("--fs-gcs-enable", type=int, default=1,
                    help="FS_GCS_ENABLE the agent sets on the vehicle at connect (ArduCopter: 0 off, 1 RTL, "
                         "5 LAND; its default is off); -1 leaves the vehicle's setting")
    ap.add_argument("--vehicle-param", action="append", default=[], metavar="NAME=VALUE",
                    help="another vehicle parameter to set at connect (repeatable), e.g. FS_GCS_TIMEOUT=5")
    ap.add_argument("--mission-file", type=Path, default=None,
                    help="fly this mission in AUTO instead of streaming guided setpoints: a QGroundControl .plan or "
                         "a QGC WPL 110 waypoint file (e.g. from `valun plan`), uploaded before the launch")
    ap.add_argument("--ack-grace-s", type=float, default=12.0,
                    help="wall seconds the GCS must stay alive after a record for it to count as delivered")
    return ap


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    scenario = load_scenario(args.scenario)
    try:
        scenario.uav(args.id)
        key = parse_signing_key(args.signing_key) if args.signing_key else None
        vehicle_params = {"FS_GCS_ENABLE": float(args.fs_gcs_enable)} if args.fs_gcs_enable >= 0 else {}
        for text in args.vehicle_param:
            name, sep, value = text.partition("=")
            if not sep:
                raise ValueError(f"--vehicle-param {text!r}: expected NAME=VALUE")
            vehicle_params[name.strip().upper()] = float(value)
        mission = read_mission_file(args.mission_file) if args.mission_file else None
    except (KeyError, ValueError, OSError) as exc:
        log.error("%s", exc)
        return 2
    clock = MissionClock.from_env()
    keys = Keys(scenario.name)
    url = args.mavlink or f"udpin:127.0.0.1:{14550 + 10 * args.id}"
    early_stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: early_stop.set())
    bus = connect_bus(early_stop)
    if bus is None:
        return 0
    agent = UavAgent(scenario, args.id, url, Path(args.state_dir), clock, bus, signing_key=key,
                     on_gcs_loss=args.on_gcs_loss, vehicle_sysid=args.vehicle_sysid,
                     command_timeout_s=args.command_timeout_s, fence_margin_m=args.fence_margin_m,
                     ack_grace_s=args.ack_grace_s, max_setpoint_wall_hz=args.max_setpoint_wall_hz,
                     baud=args.baud, vehicle_params=vehicle_params, mission=mission)
    bus.subscribe(keys.uav_command(args.id), agent.on_command, expect=UavCommand, maxsize=100)
    bus.subscribe(keys.operator_action(f"uav-{args.id}"), agent.on_operator, expect=OperatorAction, maxsize=100)
    bus.subscribe(keys.clock, lambda _k, st: clock.update(st), expect=ClockState, maxsize=10)
    bus.watch_alive(keys.alive("gcs", "*"), agent.on_gcs_alive)
    bus.alive(keys.alive("uav-agent", str(args.id)))
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: agent.stop.set())
    log.info("uav-agent %d: vehicle on %s (signing %s), on GCS loss %s, tlog %s", args.id, url,
             "on" if key else "off", args.on_gcs_loss, agent.tlog.path)
    print(f"valun uav-agent ready {args.id}", flush=True)
    try:
        agent.run()
    finally:
        agent.close()
        bus.close()
    log.info("uav-agent %d stopped in %s: %s", args.id, agent.sm.state.value, agent.counters)
    return 0

"""``valun sim-uav``: a simulated multirotor speaking MAVLink 2 like ArduCopter (guided
control by COMMAND_LONG / COMMAND_INT / SET_POSITION_TARGET_*, DO_REPOSITION and the
guided MISSION_ITEM; the mission protocol and AUTO; the parameter protocol over the
vehicle core's ArduCopter parameter subset), with a camera that renders images of the
simulated sea.

It integrates simulators.uav.vehicle in mission time (MissionClock.from_env), so an
accelerated clock flies the same flight faster. The commands it understands are listed
in simulators/uav/README.md. Telemetry rates are mission-time rates, capped at
``--max-wall-hz`` per stream in wall time.

Fault injection: ``--capture-fail-rate`` (capture_result 0, no image), ``--link-outage
START:DUR`` (mission seconds after start; nothing sent, everything received dropped),
``--gps-noise-m`` (Gauss-Markov error on every reported position).

With a Zenoh router configured (VALUN_ZENOH_CONNECT / VALUN_ZENOH_CONFIG), it renders
the targets and drifters of the latest SeaTruth (keys.sim_truth), declares its liveliness
and publishes a ServiceStatus; without one it renders an empty sea.
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import queue
import select
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shared.mavlink import Rate, mavlink, open_mavlink, parse_signing_key
from shared.camera import nadir_quaternion
from shared.clock import MissionClock
from shared.keys import Keys
from shared.messages import ClockState, FlightMode, SeaTruth, ServiceStatus
from shared.scenario import Scenario, load_scenario
from simulators.uav.vehicle import (MODE_NAMES, MODE_NUMBERS, NAV_COMMANDS, PARAM_BY_NAME, PARAMS, CameraTimer,
                                    GpsNoise, MissionItem, OutageSchedule, Vehicle, VehicleParams)

log = logging.getLogger("valun.sim_uav")

MAV_RESULT_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
MAV_RESULT_TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
MAV_RESULT_DENIED = mavlink.MAV_RESULT_DENIED
MAV_RESULT_UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
MAV_RESULT_FAILED = mavlink.MAV_RESULT_FAILED

FORCE_DISARM_MAGIC = 21196
TYPE_MASK_POS_IGNORE = 0b111
TYPE_MASK_VEL_IGNORE = 0b111 << 3
TYPE_MASK_YAW_IGNORE = 1 << 10
TYPE_MASK_YAW_RATE_IGNORE = 1 << 11

SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
           | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)

# Stream rates (Hz, mission time) like ArduPilot's SRn_* defaults for a telemetry radio.
STREAM_HZ = {"HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "BATTERY_STATUS": 1.0, "GPS_RAW_INT": 5.0,
             "GLOBAL_POSITION_INT": 10.0, "ATTITUDE": 10.0, "VFR_HUD": 4.0, "HOME_POSITION": 0.2,
             "CAMERA_CAPTURE_STATUS": 1.0, "MISSION_CURRENT": 1.0}

CRUISE_CURRENT_A = 28.0
MAV_PARAM_TYPES = {"INT8": mavlink.MAV_PARAM_TYPE_INT8, "INT16": mavlink.MAV_PARAM_TYPE_INT16,
                   "INT32": mavlink.MAV_PARAM_TYPE_INT32, "REAL32": mavlink.MAV_PARAM_TYPE_REAL32}
# frames of mission items and COMMAND_INT whose z is above home / above sea level
FRAMES_REL = (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
              mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)
FRAMES_AMSL = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT)
MISSION_UPLOAD_RETRY_WALL_S = 0.5
MISSION_UPLOAD_TRIES = 10


@dataclass
class _Upload:
    """A mission upload in progress (MISSION_COUNT received, items being requested)."""

    count: int
    src: tuple[int, int]
    items: list[MissionItem]
    last_request_wall: float = 0.0
    tries: int = 0


@dataclass
class _CaptureJob:
    t_s: float
    image_index: int
    ok: bool
    lat: float
    lon: float
    alt_amsl_m: float
    rel_alt_m: float
    q_wxyz: np.ndarray
    render: dict[str, Any] | None   # renderer arguments, None: no image
    path: Path | None


class SimUav:
    """The MAVLink adapter around a Vehicle core."""

    def __init__(self, scenario: Scenario, uav_id: int, url: str, image_dir: Path, clock: MissionClock,
                 params: VehicleParams, *, signing_key: bytes | None = None, capture_fail_rate: float = 0.0,
                 outages: list[tuple[float, float]] | None = None, gps_noise_m: float = 0.0,
                 battery_frac: float = 1.0, render_w_px: int | None = None, home_alt_m: float = 0.0,
                 seed: int | None = None, max_wall_hz: float = 50.0, bus: Any = None) -> None:
        self.scenario, self.uav_id, self.clock, self.bus = scenario, uav_id, clock, bus
        self.image_dir = image_dir
        self.image_dir.mkdir(parents=True, exist_ok=True)
        spec = scenario.uav(uav_id)
        frame = scenario.frame
        self.frame = frame
        hx, hy = frame.to_enu(spec.launch.lat, spec.launch.lon)
        self.home_alt_m = home_alt_m
        now = clock.now()
        self.t_boot_s = now
        self.vehicle = Vehicle(params, hx, hy, now, battery_frac=battery_frac)
        self.camera = CameraTimer()
        self.capture_fail_rate = float(capture_fail_rate)
        self.outages = OutageSchedule(now, list(outages or []))
        seed = seed if seed is not None else uav_id
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.gps = GpsNoise(gps_noise_m, seed=seed + 1000)
        self._gps_t = now
        self.render_w_px = int(render_w_px or scenario.camera.render_w_px)
        self.counters: dict[str, int] = {k: 0 for k in (
            "rx_packets", "rx_bad", "rx_dropped_outage", "tx_dropped_outage", "commands", "commands_rejected",
            "targets", "targets_rejected", "captures", "captures_failed", "images_written", "render_errors",
            "render_skipped", "objects_rendered", "failsafes", "sea_truth", "params_set", "params_rejected",
            "missions_uploaded", "mission_items_rejected")}
        self.streams = {name: Rate(hz, max_wall_hz) for name, hz in STREAM_HZ.items()}
        self.conn = open_mavlink(url, source_system=uav_id, source_component=mavlink.MAV_COMP_ID_AUTOPILOT1,
                                 signing_key=signing_key)
        self._orig_write = self.conn.write
        self.conn.write = self._write  # the radio: nothing leaves during an outage
        self.truth: SeaTruth | None = None
        self._truth_lock = threading.Lock()
        self._jobs: queue.Queue[_CaptureJob | None] = queue.Queue()
        self._done: queue.Queue[tuple[_CaptureJob, str]] = queue.Queue()
        self.captured: dict[int, tuple[_CaptureJob, str]] = {}   # image index -> record, for re-requests
        self._renderer = _load_renderer()
        self._worker = threading.Thread(target=self._render_loop, name="render", daemon=True)
        self._worker.start()
        self.stop = threading.Event()
        self._last_status_wall = 0.0
        self._rejected_log_wall = 0.0
        self._upload: _Upload | None = None
        self.vehicle.p.sysid_thismav = uav_id

    # ------------------------------------------------------------------ radio ------
    def _write(self, buf: bytes) -> None:
        if self.outages.active(self.clock.now()):
            self.counters["tx_dropped_outage"] += 1
            return
        self._orig_write(buf)

    def on_truth(self, _key: str, msg: SeaTruth) -> None:
        with self._truth_lock:
            self.truth = msg
        self.counters["sea_truth"] += 1

    # ------------------------------------------------------------------ loop -------
    def run(self) -> None:
        fd = self.conn.fd
        while not self.stop.is_set():
            now = self.clock.now()
            self.vehicle.link_time_scale = max(1.0, float(self.clock.scale))   # FS_GCS_TIMEOUT is real time
            self._receive(now)
            # step exactly to each due capture so that its pose is the pose at that time
            while self.camera.capturing and self.camera.next_s is not None and self.camera.next_s <= now:
                tc = self.camera.next_s
                self._step_to(tc)
                self._capture(*self.camera.take())
            self._step_to(now)
            self._events()
            self._upload_retry()
            self._send_streams(now)
            self._send_finished_captures()
            self._status()
            try:
                select.select([fd], [], [], 0.01)
            except (OSError, ValueError):
                time.sleep(0.01)
        self._jobs.put(None)
        self._worker.join(5)
        self._send_finished_captures()

    def _step_to(self, t_s: float) -> None:
        """Step the vehicle; a distance trigger (DO_SET_CAM_TRIGG_DIST) takes its image at
        the pose where it fired."""
        v = self.vehicle
        for _ in range(100_000):
            v.step_to(t_s)
            if not v.pop_trigger():
                return
            self._capture(v.s.t_s, self.camera.take_now())

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:
            pass

    def _receive(self, now: float) -> None:
        for _ in range(500):
            try:
                msg = self.conn.recv_msg()
            except Exception as exc:  # a garbled datagram must not stop the vehicle
                self.counters["rx_bad"] += 1
                log.warning("bad MAVLink input: %s", exc)
                continue
            if msg is None:
                return
            if self.outages.active(now):
                self.counters["rx_dropped_outage"] += 1
                continue
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                self.counters["rx_bad"] += 1
                if time.monotonic() - self._rejected_log_wall > 10:
                    self._rejected_log_wall = time.monotonic()
                    log.warning("rejected packet: %s", getattr(msg, "reason", "bad data"))
                continue
            if msg.get_srcSystem() == self.uav_id:
                continue
            self.counters["rx_packets"] += 1
            if mtype == "HEARTBEAT" and msg.get_srcSystem() == int(self.vehicle.p.sysid_mygcs):
                # ArduCopter's GCS failsafe counts from the last heartbeat of SYSID_MYGCS
                self.vehicle.heard_gcs_heartbeat(now)
            try:
                self._handle(msg, mtype)
            except Exception:
                self.counters["rx_bad"] += 1
                log.exception("failed to handle %s", mtype)

    # --------------------------------------------------------------- commands ------
    def _for_me(self, target_system: int) -> bool:
        return target_system in (0, self.uav_id)

    def _ack(self, command: int, result: int, msg: Any) -> None:
        if result != MAV_RESULT_ACCEPTED:
            self.counters["commands_rejected"] += 1
        self.conn.mav.command_ack_send(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _handle(self, msg: Any, mtype: str) -> None:
        v = self.vehicle
        if mtype == "COMMAND_LONG":
            if not self._for_me(msg.target_system):
                return
            self.counters["commands"] += 1
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            self._ack(msg.command, self._command(msg.command, p, None), msg)
        elif mtype == "COMMAND_INT":
            if not self._for_me(msg.target_system):
                return
            self.counters["commands"] += 1
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
            self._ack(msg.command, self._command(msg.command, p, msg.frame), msg)
        elif mtype.startswith("MISSION_") or mtype.startswith("PARAM_"):
            if getattr(msg, "target_system", 0) in (0, self.uav_id):
                self._protocol(msg, mtype)
        elif mtype == "SET_MODE":
            if not self._for_me(msg.target_system):
                return
            self.counters["commands"] += 1
            ok = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) and v.set_mode(int(msg.custom_mode))[0]
            self._ack(mavlink.MAVLINK_MSG_ID_SET_MODE, MAV_RESULT_ACCEPTED if ok else MAV_RESULT_DENIED, msg)
        elif mtype == "SET_POSITION_TARGET_GLOBAL_INT":
            if self._for_me(msg.target_system):
                self._target_global(msg)
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_me(msg.target_system):
                self._target_local(msg)

    def _command(self, c: int, p: tuple[float, ...], frame: int | None) -> int:
        """One command from COMMAND_LONG (``frame`` None, p5/p6 floats) or COMMAND_INT
        (``frame`` given, p5/p6 = x/y integers, degE7 for positions); the MAV_RESULT."""
        v = self.vehicle
        if c == mavlink.MAV_CMD_DO_REPOSITION:
            if frame is None:
                return MAV_RESULT_UNSUPPORTED     # as ArduPilot: a position command is COMMAND_INT only
            xyz = self._global_to_local(frame, p[4] / 1e7, p[5] / 1e7, p[6])
            if xyz is None:
                return MAV_RESULT_DENIED
            change = bool(int(p[1]) & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE)
            ok, why = v.goto(*xyz, speed_mps=p[0] if p[0] > 0 else None, change_mode=change)
            log.info("reposition to %.0f %.0f at %.0f m: %s", *xyz, why)
            return MAV_RESULT_ACCEPTED if ok else MAV_RESULT_DENIED
        if c == mavlink.MAV_CMD_MISSION_START:
            if int(p[0]) > 0:
                v.set_mission_current(int(p[0]))
            ok, why = v.set_mode("AUTO")
            log.info("mission start: %s", why)
            return MAV_RESULT_ACCEPTED if ok else MAV_RESULT_DENIED
        if c == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            return MAV_RESULT_ACCEPTED if v.set_mission_current(int(p[0]))[0] else MAV_RESULT_DENIED
        if c == mavlink.MAV_CMD_DO_SET_CAM_TRIGG_DIST:
            return MAV_RESULT_ACCEPTED if v.set_camera_trigger_distance(float(p[0]), p[2] >= 0.5)[0] else \
                MAV_RESULT_DENIED
        if c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            ok, why = v.arm() if p[0] >= 0.5 else v.disarm(force=int(p[1]) == FORCE_DISARM_MAGIC)
            log.info("%s: %s", "arm" if p[0] >= 0.5 else "disarm", why)
            return MAV_RESULT_ACCEPTED if ok else MAV_RESULT_DENIED
        if c == mavlink.MAV_CMD_NAV_TAKEOFF:
            ok, why = v.takeoff(float(p[6]))
            log.info("takeoff to %.1f m: %s", p[6], why)
            return MAV_RESULT_ACCEPTED if ok else MAV_RESULT_DENIED
        if c == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return MAV_RESULT_UNSUPPORTED
            ok, why = v.set_mode(int(p[1]))
            log.info("mode %s: %s", MODE_NAMES.get(int(p[1]), int(p[1])), why)
            return MAV_RESULT_ACCEPTED if ok else MAV_RESULT_DENIED
        if c == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return MAV_RESULT_ACCEPTED if v.set_mode("RTL")[0] else MAV_RESULT_DENIED
        if c == mavlink.MAV_CMD_NAV_LAND:
            return MAV_RESULT_ACCEPTED if v.set_mode("LAND")[0] else MAV_RESULT_DENIED
        if c == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            if p[1] > 0 and math.isfinite(p[1]):
                v.speed_override_mps = min(float(p[1]), v.p.max_speed_mps)
            return MAV_RESULT_ACCEPTED
        if c == mavlink.MAV_CMD_IMAGE_START_CAPTURE:
            ok, why = self.camera.start(self.clock.now(), float(p[1]), int(p[2]))
            log.info("camera start every %.1f s (%d images): %s", p[1], int(p[2]), why)
            return MAV_RESULT_ACCEPTED if ok else MAV_RESULT_DENIED
        if c == mavlink.MAV_CMD_IMAGE_STOP_CAPTURE:
            self.camera.stop()
            log.info("camera stop")
            return MAV_RESULT_ACCEPTED
        if c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = _msg_name(int(p[0]))
            if name not in self.streams:
                return MAV_RESULT_UNSUPPORTED
            us = p[1]
            self.streams[name].hz = STREAM_HZ[name] if us == 0 else (0.0 if us < 0 else 1e6 / us)
            return MAV_RESULT_ACCEPTED
        if c == mavlink.MAV_CMD_REQUEST_MESSAGE and int(p[0]) == mavlink.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED:
            # the camera protocol's way to recover a missed image record: p2 = image index
            rec = self.captured.get(int(p[1]))
            if rec is None:
                return MAV_RESULT_DENIED
            self._send_capture(*rec)
            return MAV_RESULT_ACCEPTED
        if c == mavlink.MAV_CMD_REQUEST_MESSAGE:
            name = _msg_name(int(p[0]))
            if name not in self.streams:
                return MAV_RESULT_UNSUPPORTED
            self._send(name, self.clock.now())
            return MAV_RESULT_ACCEPTED
        return MAV_RESULT_UNSUPPORTED

    def _global_to_local(self, frame: int, lat: float, lon: float, z: float) -> tuple[float, float, float] | None:
        """(x_m, y_m ENU, alt_m above home) of a global position in ``frame``; None if the
        frame is not a global one."""
        if frame in FRAMES_AMSL:
            alt = z - self.home_alt_m
        elif frame in FRAMES_REL:
            alt = z     # over the sea, terrain height is the home height (0)
        else:
            return None
        x, y = self.frame.to_enu(lat, lon)
        return float(x), float(y), float(alt)

    # ------------------------------------------------- mission and parameter protocols --
    def _protocol(self, msg: Any, mtype: str) -> None:
        """The MAVLink mission protocol (upload, download, clear, set current; guided
        go-to by MISSION_ITEM(_INT) current = 2) and the parameter protocol."""
        mav, v = self.conn.mav, self.vehicle
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        mission_type = getattr(msg, "mission_type", 0)
        if mtype in ("MISSION_ITEM_INT", "MISSION_ITEM") and msg.current == 2:
            self._guided_item(msg, mtype, src)
        elif mtype.startswith("MISSION_") and mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            # no geofence or rally points in the simulator: empty lists, uploads refused
            if mtype == "MISSION_REQUEST_LIST":
                mav.mission_count_send(*src, 0, mission_type)
            elif mtype in ("MISSION_COUNT", "MISSION_CLEAR_ALL"):
                mav.mission_ack_send(*src, mavlink.MAV_MISSION_ACCEPTED if mtype == "MISSION_CLEAR_ALL" or
                                     msg.count == 0 else mavlink.MAV_MISSION_UNSUPPORTED, mission_type)
        elif mtype == "MISSION_COUNT":
            if msg.count == 0:
                v.set_mission([])
                self._upload = None
                mav.mission_ack_send(*src, mavlink.MAV_MISSION_ACCEPTED, 0)
                return
            self._upload = _Upload(int(msg.count), src, [])
            self._request_next()
        elif mtype in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            up = self._upload
            if up is None:
                mav.mission_ack_send(*src, mavlink.MAV_MISSION_ERROR, 0)
                return
            if msg.seq != len(up.items):
                self._request_next()
                return
            item = self._mission_item(msg, mtype)
            if item is None:
                self.counters["mission_items_rejected"] += 1
                self._upload = None
                mav.mission_ack_send(*src, mavlink.MAV_MISSION_UNSUPPORTED_FRAME, 0)
                return
            up.items.append(item)
            up.tries = 0
            if len(up.items) < up.count:
                self._request_next()
                return
            v.set_mission(up.items)
            self._upload = None
            self.counters["missions_uploaded"] += 1
            log.info("mission of %d items received", len(up.items))
            mav.mission_ack_send(*src, mavlink.MAV_MISSION_ACCEPTED, 0)
        elif mtype == "MISSION_REQUEST_LIST":
            mav.mission_count_send(*src, max(len(v.mission), 1), 0)
        elif mtype in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self._send_item(int(msg.seq), src, as_int=mtype == "MISSION_REQUEST_INT")
        elif mtype == "MISSION_CLEAR_ALL":
            v.set_mission([])
            self._upload = None
            mav.mission_ack_send(*src, mavlink.MAV_MISSION_ACCEPTED, 0)
        elif mtype == "MISSION_SET_CURRENT":
            v.set_mission_current(int(msg.seq))
        elif mtype == "PARAM_REQUEST_LIST":
            for k, d in enumerate(PARAMS):
                self._param_value(d.name, k)
        elif mtype == "PARAM_REQUEST_READ":
            name = _param_name(msg.param_id)
            if msg.param_index >= 0 and msg.param_index < len(PARAMS):
                name = PARAMS[msg.param_index].name
            if name in PARAM_BY_NAME:
                self._param_value(name)
        elif mtype == "PARAM_SET":
            name = _param_name(msg.param_id)
            if name not in PARAM_BY_NAME:
                self.counters["params_rejected"] += 1
                log.warning("PARAM_SET of unknown parameter %r", name)
                return
            ok, why = v.set_param(name, float(msg.param_value))
            self.counters["params_set" if ok else "params_rejected"] += 1
            (log.info if ok else log.warning)("param %s", why)
            if not ok:
                mav.statustext_send(mavlink.MAV_SEVERITY_WARNING, why.encode()[:50])
            self._param_value(name)   # the value now in force, as ArduPilot answers

    def _param_value(self, name: str, index: int | None = None) -> None:
        d = PARAM_BY_NAME[name]
        k = index if index is not None else PARAMS.index(d)
        self.conn.mav.param_value_send(name.encode(), float(self.vehicle.get_param(name)),
                                       MAV_PARAM_TYPES[d.mav_type], len(PARAMS), k)

    def _request_next(self) -> None:
        up = self._upload
        if up is None:
            return
        up.last_request_wall = time.monotonic()
        up.tries += 1
        self.conn.mav.mission_request_int_send(*up.src, len(up.items), 0)

    def _upload_retry(self) -> None:
        up = self._upload
        if up is None or time.monotonic() - up.last_request_wall < MISSION_UPLOAD_RETRY_WALL_S:
            return
        if up.tries >= MISSION_UPLOAD_TRIES:
            log.warning("mission upload abandoned at item %d of %d", len(up.items), up.count)
            self.conn.mav.mission_ack_send(*up.src, mavlink.MAV_MISSION_OPERATION_CANCELLED, 0)
            self._upload = None
            return
        self._request_next()

    def _mission_item(self, msg: Any, mtype: str) -> MissionItem | None:
        """A received MISSION_ITEM(_INT) in the vehicle's frame; None for a frame it cannot fly."""
        if mtype == "MISSION_ITEM_INT":
            xi, yi = int(msg.x), int(msg.y)
        else:
            xi, yi = int(round(msg.x * 1e7)), int(round(msg.y * 1e7))
        params = (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4))
        wire = (int(msg.frame), xi, yi, float(msg.z))
        item = MissionItem(int(msg.seq), int(msg.command), params, autocontinue=bool(msg.autocontinue), wire=wire)
        if msg.command not in NAV_COMMANDS or msg.seq == 0:
            item.has_position = False
            return item
        if xi == 0 and yi == 0:
            item.has_position = False
            if msg.frame in FRAMES_AMSL:
                item.alt_m = float(msg.z) - self.home_alt_m
            elif msg.frame in FRAMES_REL or msg.frame == mavlink.MAV_FRAME_MISSION:
                item.alt_m = float(msg.z)
            else:
                return None
            return item
        xyz = self._global_to_local(int(msg.frame), xi / 1e7, yi / 1e7, float(msg.z))
        if xyz is None:
            return None
        item.x_m, item.y_m, item.alt_m = xyz
        return item

    def _send_item(self, seq: int, src: tuple[int, int], as_int: bool) -> None:
        v = self.vehicle
        if seq == 0:   # item 0 is the home position (AMSL), as ArduPilot sends it
            lat, lon = self.frame.to_latlon(*v.home)
            wire = (mavlink.MAV_FRAME_GLOBAL, int(round(lat * 1e7)), int(round(lon * 1e7)), self.home_alt_m)
            cmd, params, auto = mavlink.MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 0.0, 0.0), 1
        elif seq < len(v.mission):
            it = v.mission[seq]
            wire, cmd, params, auto = it.wire, it.command, it.params, int(it.autocontinue)
        else:
            self.conn.mav.mission_ack_send(*src, mavlink.MAV_MISSION_INVALID_SEQUENCE, 0)
            return
        current = int(seq == v.mission_seq)
        if as_int:
            self.conn.mav.mission_item_int_send(*src, seq, wire[0], cmd, current, auto, *params, wire[1], wire[2],
                                                wire[3], 0)
        else:
            self.conn.mav.mission_item_send(*src, seq, wire[0], cmd, current, auto, *params, wire[1] / 1e7,
                                            wire[2] / 1e7, wire[3], 0)

    def _guided_item(self, msg: Any, mtype: str, src: tuple[int, int]) -> None:
        """MISSION_ITEM(_INT) with current = 2: ArduPilot's guided go-to (GUIDED only)."""
        self.counters["commands"] += 1
        lat, lon = (msg.x / 1e7, msg.y / 1e7) if mtype == "MISSION_ITEM_INT" else (msg.x, msg.y)
        xyz = self._global_to_local(int(msg.frame), lat, lon, float(msg.z))
        ok, why = (False, f"unsupported frame {msg.frame}") if xyz is None else (
            self.vehicle.goto(*xyz) if self.vehicle.s.mode == "GUIDED" else (False, "not in GUIDED"))
        log.info("guided go-to %.7f %.7f %.1f m: %s", lat, lon, msg.z, why)
        self.conn.mav.mission_ack_send(*src, mavlink.MAV_MISSION_ACCEPTED if ok else mavlink.MAV_MISSION_ERROR, 0)

    def _reject_target(self, why: str) -> None:
        self.counters["targets_rejected"] += 1
        if time.monotonic() - self._rejected_log_wall > 10:
            self._rejected_log_wall = time.monotonic()
            log.warning("guided target rejected: %s", why)

    def _target_global(self, msg: Any) -> None:
        mask = msg.type_mask
        yaw = None if mask & TYPE_MASK_YAW_IGNORE else math.degrees(msg.yaw)
        yaw_rate = None if mask & TYPE_MASK_YAW_RATE_IGNORE else math.degrees(msg.yaw_rate)
        if not mask & TYPE_MASK_POS_IGNORE:
            frame = msg.coordinate_frame
            if frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
                alt = msg.alt - self.home_alt_m
            elif frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                           mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT):
                alt = msg.alt   # over the sea, terrain height is the home height (0)
            else:
                return self._reject_target(f"unsupported frame {frame}")
            x, y = self.frame.to_enu(msg.lat_int / 1e7, msg.lon_int / 1e7)
            ok, why = self.vehicle.set_position_target(x, y, alt, yaw)
        elif not mask & TYPE_MASK_VEL_IGNORE:
            ok, why = self.vehicle.set_velocity_target(msg.vy, msg.vx, -msg.vz, yaw, yaw_rate)
        else:
            return self._reject_target("neither position nor velocity in type_mask")
        self.counters["targets"] += 1
        if not ok:
            self._reject_target(why)

    def _target_local(self, msg: Any) -> None:
        mask, frame, v = msg.type_mask, msg.coordinate_frame, self.vehicle
        yaw = None if mask & TYPE_MASK_YAW_IGNORE else math.degrees(msg.yaw)
        yaw_rate = None if mask & TYPE_MASK_YAW_RATE_IGNORE else math.degrees(msg.yaw_rate)
        if frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED):
            h = math.radians(v.s.heading_deg)   # body forward/right -> north/east
            n = msg.x * math.cos(h) - msg.y * math.sin(h)
            e = msg.x * math.sin(h) + msg.y * math.cos(h)
            vn = msg.vx * math.cos(h) - msg.vy * math.sin(h)
            ve = msg.vx * math.sin(h) + msg.vy * math.cos(h)
            base = (v.s.x_m, v.s.y_m, v.s.alt_m)
        elif frame == mavlink.MAV_FRAME_LOCAL_OFFSET_NED:
            n, e, vn, ve = msg.x, msg.y, msg.vx, msg.vy
            base = (v.s.x_m, v.s.y_m, v.s.alt_m)
        elif frame == mavlink.MAV_FRAME_LOCAL_NED:
            n, e, vn, ve = msg.x, msg.y, msg.vx, msg.vy
            base = (v.home[0], v.home[1], 0.0)
        else:
            return self._reject_target(f"unsupported frame {frame}")
        if not mask & TYPE_MASK_POS_IGNORE:
            ok, why = v.set_position_target(base[0] + e, base[1] + n, base[2] - msg.z, yaw)
        elif not mask & TYPE_MASK_VEL_IGNORE:
            ok, why = v.set_velocity_target(ve, vn, -msg.vz, yaw, yaw_rate)
        else:
            return self._reject_target("neither position nor velocity in type_mask")
        self.counters["targets"] += 1
        if not ok:
            self._reject_target(why)

    # ---------------------------------------------------------------- events -------
    def _events(self) -> None:
        for ev in self.vehicle.pop_events():
            if ev.startswith("failsafe"):
                self.counters["failsafes"] += 1
                log.warning("FAILSAFE %s", ev)
                self.conn.mav.statustext_send(mavlink.MAV_SEVERITY_WARNING, ev.replace("_", " ").encode()[:50])
            elif ev in ("landed", "disarmed", "takeoff_complete"):
                log.info("vehicle %s", ev)
                self.conn.mav.statustext_send(mavlink.MAV_SEVERITY_INFO, ev.replace("_", " ").encode()[:50])
            elif ev == "velocity_target_expired":
                log.info("velocity target expired: holding position")
            elif ev.startswith("mission_current:"):
                self.conn.mav.mission_current_send(int(ev.split(":")[1]), len(self.vehicle.mission))
            elif ev.startswith("mission_item_reached:"):
                seq = int(ev.split(":")[1])
                log.info("mission item %d reached", seq)
                self.conn.mav.mission_item_reached_send(seq)
            elif ev.startswith("camera_start:"):
                _, interval, total = ev.split(":")
                ok, why = self.camera.start(self.vehicle.s.t_s, float(interval), int(total))
                log.info("mission: camera every %s s: %s", interval, why)
            elif ev == "camera_stop":
                self.camera.stop()
                log.info("mission: camera stop")
            elif ev == "mission_complete":
                log.info("mission complete")
                self.conn.mav.statustext_send(mavlink.MAV_SEVERITY_INFO, b"mission complete")
            elif ev.startswith("mission_item_skipped:"):
                log.warning("mission item %s: command %s not simulated, skipped", *ev.split(":")[1:])

    # ---------------------------------------------------------------- camera -------
    def _reported_xy(self, now: float) -> tuple[float, float]:
        dx, dy = self.gps.step(now - self._gps_t)
        self._gps_t = now
        return self.vehicle.s.x_m + dx, self.vehicle.s.y_m + dy

    def _capture(self, t_s: float, image_index: int) -> None:
        s = self.vehicle.s
        ok = bool(self.rng.random() >= self.capture_fail_rate)
        self.counters["captures"] += 1
        if not ok:
            self.counters["captures_failed"] += 1
        x_rep, y_rep = self._reported_xy(t_s)
        lat, lon = self.frame.to_latlon(x_rep, y_rep)
        q = nadir_quaternion(s.heading_deg)
        render = None
        path = None
        if ok and self._renderer is not None and s.alt_m + self.home_alt_m >= 1.0:
            if self._jobs.qsize() > 8:
                self.counters["render_skipped"] += 1
                log.warning("renderer behind: capture %d without image", image_index)
            else:
                path = self.image_dir / f"uav{self.uav_id}_{image_index:05d}.jpg"
                render = dict(x_m=s.x_m, y_m=s.y_m, alt_m=s.alt_m + self.home_alt_m, q_wxyz=q,
                              objects=self._objects_in_view(s.x_m, s.y_m, s.alt_m + self.home_alt_m),
                              seed=self.seed * 1_000_003 + image_index, width_px=self.render_w_px)
        self._jobs.put(_CaptureJob(t_s, image_index, ok, lat, lon, s.alt_m + self.home_alt_m, s.alt_m, q,
                                   render, path))

    def _objects_in_view(self, x_m: float, y_m: float, alt_m: float) -> list[Any]:
        with self._truth_lock:
            truth = self.truth
        if truth is None or self._renderer is None:
            return []
        SceneObject = self._renderer[1]
        cam = self.scenario.camera
        reach = 0.5 * math.hypot(cam.footprint_w_m, cam.footprint_h_m) * max(alt_m, 1.0) / cam.nominal_altitude_m + 5
        out = []
        for kind, ids, xy in (("target", truth.target_ids, truth.target_xy_m),
                              ("drifter", truth.drifter_ids, truth.drifter_xy_m)):
            xy = np.asarray(xy, dtype=float).reshape(-1, 2)
            near = np.hypot(xy[:, 0] - x_m, xy[:, 1] - y_m) <= reach
            for i in np.flatnonzero(near):
                oid = int(ids[i]) if i < len(ids) else int(i)
                # floating objects have no known orientation: a fixed one per object
                out.append(SceneObject(kind, float(xy[i, 0]), float(xy[i, 1]), (oid * 137.5) % 360.0, object_id=oid))
        return out

    def _render_loop(self) -> None:
        import cv2

        while True:
            job = self._jobs.get()
            if job is None:
                return
            url = ""
            if job.render is not None and job.path is not None and self._renderer is not None:
                try:
                    img, labels = self._renderer[0](self.scenario.camera, **job.render)
                    self.counters["objects_rendered"] += len(labels)
                    tmp = job.path.with_suffix(".part.jpg")
                    if not cv2.imwrite(str(tmp), img, [cv2.IMWRITE_JPEG_QUALITY, 92]):
                        raise OSError(f"cannot write {tmp}")
                    os.replace(tmp, job.path)   # readers never see half an image
                    url = job.path.resolve().as_uri()
                    self.counters["images_written"] += 1
                except Exception:
                    self.counters["render_errors"] += 1
                    log.exception("rendering capture %d failed", job.image_index)
            self._done.put((job, url))

    def _send_finished_captures(self) -> None:
        while True:
            try:
                job, url = self._done.get_nowait()
            except queue.Empty:
                return
            self.captured[job.image_index] = (job, url)
            self._send_capture(job, url)

    def _send_capture(self, job: _CaptureJob, url: str) -> None:
        self.conn.mav.camera_image_captured_send(
            int((job.t_s - self.t_boot_s) * 1000), int(job.t_s * 1e6), 0,
            int(round(job.lat * 1e7)), int(round(job.lon * 1e7)), int(round(job.alt_amsl_m * 1000)),
            int(round(job.rel_alt_m * 1000)), [float(v) for v in job.q_wxyz], job.image_index,
            1 if job.ok else 0, url.encode()[:205])

    # --------------------------------------------------------------- telemetry -----
    def _send_streams(self, now: float) -> None:
        scale = self.clock.scale
        for name, rate in self.streams.items():
            if rate.due(now, scale):
                self._send(name, now)

    def _send(self, name: str, now: float) -> None:
        v, s, mav = self.vehicle, self.vehicle.s, self.conn.mav
        boot_ms = int((now - self.t_boot_s) * 1000) & 0xFFFFFFFF
        if name == "HEARTBEAT":
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
            if s.mode == FlightMode.GUIDED:
                base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
            if s.armed:
                base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            status = mavlink.MAV_STATE_ACTIVE if s.armed else mavlink.MAV_STATE_STANDBY
            if s.armed and v._battery_failsafe:
                status = mavlink.MAV_STATE_CRITICAL
            mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                               MODE_NUMBERS[s.mode], status)
        elif name == "SYS_STATUS":
            mav.sys_status_send(SENSORS, SENSORS, SENSORS, 200, self._voltage_mv(), self._current_ca(),
                                int(round(s.battery_frac * 100)), 0, 0, 0, 0, 0, 0)
        elif name == "BATTERY_STATUS":
            cells = int(v.p.cells)
            cell = self._voltage_mv() // cells
            frac = s.battery_frac
            state = (mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL if v._battery_failsafe == "critical" else
                     mavlink.MAV_BATTERY_CHARGE_STATE_LOW if v._battery_failsafe == "low" else
                     mavlink.MAV_BATTERY_CHARGE_STATE_OK)
            mav.battery_status_send(0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767,
                                    [cell] * cells + [65535] * (10 - cells), self._current_ca(),
                                    int((1 - frac) * v.p.battery_capacity_mah), -1, int(round(frac * 100)),
                                    int(v.time_remaining_s), state)
        elif name == "GPS_RAW_INT":
            x, y = self._reported_xy(now)
            lat, lon = self.frame.to_latlon(x, y)
            cog = math.degrees(math.atan2(s.ve_mps, s.vn_mps)) % 360.0
            mav.gps_raw_int_send(int(now * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)),
                                 int(round(lon * 1e7)), int(round((s.alt_m + self.home_alt_m) * 1000)),
                                 int(max(self.gps.sigma_m, 0.6) * 100), 150, int(s.ground_speed_mps * 100),
                                 int(cog * 100) % 36000, 16)
        elif name == "GLOBAL_POSITION_INT":
            x, y = self._reported_xy(now)
            lat, lon = self.frame.to_latlon(x, y)
            mav.global_position_int_send(boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                         int(round((s.alt_m + self.home_alt_m) * 1000)), int(round(s.alt_m * 1000)),
                                         int(round(s.vn_mps * 100)), int(round(s.ve_mps * 100)),
                                         int(round(-s.vu_mps * 100)), int(round(s.heading_deg * 100)) % 36000)
        elif name == "ATTITUDE":
            yaw = math.radians((s.heading_deg + 180.0) % 360.0 - 180.0)
            mav.attitude_send(boot_ms, s.roll_rad, s.pitch_rad, yaw, 0.0, 0.0, math.radians(s.yaw_rate_dps))
        elif name == "VFR_HUD":
            mav.vfr_hud_send(s.ground_speed_mps, s.ground_speed_mps, int(round(s.heading_deg)) % 360,
                             int(min(100, 100 * v.power_rel * 0.55)) if s.armed else 0,
                             s.alt_m + self.home_alt_m, s.vu_mps)
        elif name == "CAMERA_CAPTURE_STATUS":
            cam = self.camera
            # image_count counts the records sent (a rendering may still be in progress)
            mav.camera_capture_status_send(boot_ms, 3 if cam.capturing else 0, 0,
                                           cam.interval_s if cam.capturing else 0.0, 0, 64_000.0,
                                           len(self.captured))
        elif name == "MISSION_CURRENT":
            mav.mission_current_send(v.mission_seq, len(v.mission))
        elif name == "HOME_POSITION":
            lat, lon = self.frame.to_latlon(*v.home)
            mav.home_position_send(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(self.home_alt_m * 1000)),
                                   0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(now * 1e6))

    def _voltage_mv(self) -> int:
        return int(self.vehicle.pack_voltage_v() * 1000)

    def _current_ca(self) -> int:
        s = self.vehicle.s
        return int((self.vehicle.power_rel * CRUISE_CURRENT_A if s.armed else 0.3) * 100)

    def _status(self) -> None:
        if self.bus is None or time.monotonic() - self._last_status_wall < 5.0:
            return
        self._last_status_wall = time.monotonic()
        s = self.vehicle.s
        keys = Keys(self.scenario.name)
        try:
            self.bus.publish_state(keys.status(f"sim-uav-{self.uav_id}"), ServiceStatus(
                "sim-uav", str(self.uav_id), self.clock.now(), "running", dict(self.counters),
                {"mode": s.mode, "armed": s.armed, "alt_m": round(s.alt_m, 1), "battery_frac": round(s.battery_frac, 3),
                 "outage": self.outages.active(self.clock.now())}), block=False)
        except Exception as exc:  # the vehicle flies on without the bus
            log.warning("status publish failed: %s", exc)


def _param_name(param_id: Any) -> str:
    if isinstance(param_id, (bytes, bytearray)):
        param_id = param_id.decode(errors="replace")
    return str(param_id).split("\x00")[0].strip()


def _msg_name(msg_id: int) -> str:
    cls = mavlink.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else ""


def _load_renderer() -> tuple[Any, Any] | None:
    try:
        from shared.render import SceneObject, render_capture
    except ImportError as exc:
        log.warning("no image renderer (%s): captures are reported without images", exc)
        return None
    return render_capture, SceneObject


def _parse_param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise ValueError(f"--param {text!r}: expected NAME=VALUE")
    try:
        return name.strip().upper(), float(value)
    except ValueError:
        raise ValueError(f"--param {text!r}: the value must be a number") from None


def _bus_configured() -> bool:
    return bool(os.environ.get("VALUN_ZENOH_CONNECT") or os.environ.get("VALUN_ZENOH_CONFIG"))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="valun sim-uav", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--id", type=int, default=1, help="UAV id in the scenario; also the MAVLink system id")
    ap.add_argument("--mavlink", default=None, help="MAVLink URL, default udpout:127.0.0.1:<14550+10*id>")
    ap.add_argument("--image-dir", default="images", help="where rendered JPEG images are written")
    ap.add_argument("--signing-key", default=None, help="MAVLink 2 signing secret, 64 hex digits")
    ap.add_argument("--capture-fail-rate", type=float, default=0.0, help="fraction of captures that fail (0..1)")
    ap.add_argument("--link-outage", action="append", default=[], metavar="START:DUR",
                    help="radio outage START mission seconds after start for DUR seconds (repeatable)")
    ap.add_argument("--gps-noise-m", type=float, default=0.0, help="GPS error standard deviation per axis (m)")
    ap.add_argument("--failsafe-link-s", type=float, default=5.0,
                    help="FS_GCS_TIMEOUT: the GCS failsafe (when FS_GCS_ENABLE is set) after this many mission "
                         "seconds without a heartbeat of the ground station")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="initial value of an ArduCopter parameter (repeatable), e.g. FS_GCS_ENABLE=1")
    ap.add_argument("--battery-frac", type=float, default=1.0, help="initial battery charge (0..1)")
    ap.add_argument("--endurance-s", type=float, default=None, help="default: scenario.uavs[].endurance_s")
    ap.add_argument("--max-speed-mps", type=float, default=15.0)
    ap.add_argument("--render-w-px", type=int, default=None, help="image width, default scenario camera.render_w_px")
    ap.add_argument("--full-res", action="store_true", help="render at the camera's full width")
    ap.add_argument("--home-alt-m", type=float, default=0.0, help="take-off point height above sea level")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--max-wall-hz", type=float, default=50.0, help="cap on each stream's wall-clock rate")
    ap.add_argument("--no-bus", action="store_true", help="do not connect to Zenoh even when configured")
    return ap


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    scenario = load_scenario(args.scenario)
    try:
        spec = scenario.uav(args.id)
        key = parse_signing_key(args.signing_key) if args.signing_key else None
        outages = [OutageSchedule.parse(o) for o in args.link_outage]
        if not 0.0 <= args.capture_fail_rate <= 1.0:
            raise ValueError("--capture-fail-rate must be within 0..1")
        initial = [_parse_param(a) for a in args.param]
    except (KeyError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    url = args.mavlink or f"udpout:127.0.0.1:{14550 + 10 * args.id}"
    clock = MissionClock.from_env()
    params = VehicleParams(max_speed_mps=args.max_speed_mps, cruise_speed_mps=spec.speed_mps,
                           endurance_s=args.endurance_s or spec.endurance_s, failsafe_link_s=args.failsafe_link_s)
    probe = Vehicle(params, 0.0, 0.0, 0.0)
    for name, value in initial:
        ok, why = probe.set_param(name, value)
        if not ok:
            log.error("--param: %s", why)
            return 2
    bus = None
    keys = Keys(scenario.name)
    if _bus_configured() and not args.no_bus:
        from shared.bus import connect_bus

        bus = connect_bus(threading.Event(), timeout_s=30.0)
        if bus is None:
            log.error("no Zenoh router: flying without the bus (empty sea in the images, no status)")
    render_w = scenario.camera.image_w_px if args.full_res else args.render_w_px
    sim = SimUav(scenario, args.id, url, Path(args.image_dir), clock, params, signing_key=key,
                 capture_fail_rate=args.capture_fail_rate, outages=outages, gps_noise_m=args.gps_noise_m,
                 battery_frac=args.battery_frac, render_w_px=render_w, home_alt_m=args.home_alt_m, seed=args.seed,
                 max_wall_hz=args.max_wall_hz, bus=bus)
    if bus is not None:
        bus.subscribe(keys.sim_truth, sim.on_truth, expect=SeaTruth, maxsize=4)
        bus.subscribe(keys.clock, lambda _k, st: clock.update(st), expect=ClockState, maxsize=10)
        bus.alive(keys.alive("sim-uav", str(args.id)))
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: sim.stop.set())
    log.info("sim-uav %d on %s (signing %s, bus %s)", args.id, url, "on" if key else "off",
             "on" if bus is not None else "off")
    # t0: the mission time that --link-outage START counts from
    print(f"valun sim-uav ready {args.id} t0={sim.outages.t0_s:.3f}", flush=True)
    try:
        sim.run()
    finally:
        sim.close()
        if bus is not None:
            bus.close()
    log.info("sim-uav %d stopped: %s", args.id, sim.counters)
    return 0

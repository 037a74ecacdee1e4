"""Pure core of the simulated multirotor: kinematics, battery, flight modes, failsafes and
camera timing. No I/O; the MAVLink adapter (simulators/uav/service.py) drives it.

Frames and units: positions are the mission's ENU frame (``x_m`` east, ``y_m`` north) and
``alt_m`` is the height above the take-off point (up positive). Velocities ``ve``/``vn``/
``vu`` are ENU m/s. Headings are degrees clockwise from true north. Time ``t_s`` is
mission time (UTC Unix seconds): the vehicle integrates in mission time, so an
accelerated mission clock runs the flight faster without changing it.

The behaviour follows ArduCopter (Copter 4.x) as far as Valun and a ground station use
it: modes AUTO (3), GUIDED (4), LOITER (5), RTL (6), LAND (9); a guided velocity target
is dropped after ``velocity_timeout_s`` (3 s) and the vehicle then holds position;
take-off only in GUIDED while armed on the ground; RTL climbs to ``rtl_alt_m``, flies
home, lands and disarms; AUTO flies the uploaded mission (``MissionItem``: NAV_WAYPOINT,
NAV_TAKEOFF, NAV_RETURN_TO_LAUNCH, NAV_LAND, DO_CHANGE_SPEED, camera items); battery
failsafes by BATT_LOW_MAH / BATT_CRT_MAH / BATT_LOW_VOLT / BATT_CRT_VOLT with the
BATT_FS_*_ACT actions; the GCS failsafe (FS_GCS_ENABLE, off by default as in ArduCopter)
counts from the last HEARTBEAT of the ground station SYSID_MYGCS and only once one was
heard. ``PARAMS`` is the ArduCopter parameter subset the vehicle obeys (names, units and
value meanings as ArduPilot's Copter parameter reference documents them:
https://ardupilot.org/copter/docs/parameters.html).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

GRAVITY_MPS2 = 9.80665

# ArduCopter custom mode numbers
MODE_NUMBERS: dict[str, int] = {"STABILIZE": 0, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9}
MODE_NAMES: dict[int, str] = {v: k for k, v in MODE_NUMBERS.items()}


@dataclass
class VehicleParams:
    """Limits and failsafe settings (SI units, mission seconds)."""

    max_speed_mps: float = 15.0          # horizontal speed limit
    accel_mps2: float = 2.5              # horizontal acceleration limit
    yaw_rate_dps: float = 60.0           # yaw-rate limit
    climb_mps: float = 3.0               # climb-rate limit
    descent_mps: float = 2.5             # descent-rate limit above land_slow_alt_m
    land_final_mps: float = 0.7          # descent rate below land_slow_alt_m
    land_slow_alt_m: float = 10.0
    vert_accel_mps2: float = 2.5
    guided_speed_mps: float = 10.0       # WPNAV_SPEED: AUTO and guided position targets
    rtl_speed_mps: float = 0.0           # RTL_SPEED (0: guided_speed_mps)
    rtl_alt_m: float = 30.0              # RTL climbs to this height if lower
    cruise_speed_mps: float = 8.0        # the speed at which endurance_s is rated
    endurance_s: float = 1500.0          # flight time from full to empty at cruise speed
    hover_power_frac: float = 0.8        # power at hover relative to cruise
    low_battery_frac: float = 0.10       # failsafe RTL below this charge
    critical_battery_frac: float = 0.04  # failsafe LAND below this charge
    failsafe_link_s: float = 5.0         # FS_GCS_TIMEOUT: GCS failsafe after this long without its heartbeat
    fs_gcs_enable: int = 0               # FS_GCS_ENABLE: 0 off (ArduCopter's default), 1 RTL, 5 LAND, ...
    sysid_mygcs: int = 255               # SYSID_MYGCS: the ground station whose heartbeats count
    battery_capacity_mah: float = 15_300.0
    batt_low_volt: float = 0.0           # BATT_LOW_VOLT (V, resting pack voltage; 0 off)
    batt_crt_volt: float = 0.0           # BATT_CRT_VOLT
    batt_fs_low_act: int = 2             # BATT_FS_LOW_ACT: 0 none, 1 land, 2 RTL, ...
    batt_fs_crt_act: int = 1             # BATT_FS_CRT_ACT
    wp_radius_m: float = 2.0             # WPNAV_RADIUS: a waypoint is reached within this distance
    cells: int = 6                       # 6S LiPo pack
    sysid_thismav: int = 1
    velocity_timeout_s: float = 3.0      # a guided velocity target expires after this
    drag_tilt_per_mps2: float = 0.02     # tilt needed against drag: tan(tilt) = c v|v| / g
    max_step_s: float = 0.05             # integration sub-step


@dataclass
class VehicleState:
    t_s: float
    x_m: float
    y_m: float
    alt_m: float                 # above the take-off point, up
    ve_mps: float = 0.0
    vn_mps: float = 0.0
    vu_mps: float = 0.0
    heading_deg: float = 0.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rate_dps: float = 0.0
    armed: bool = False
    mode: str = "STABILIZE"
    battery_frac: float = 1.0
    on_ground: bool = True

    @property
    def ground_speed_mps(self) -> float:
        return math.hypot(self.ve_mps, self.vn_mps)


@dataclass
class _Target:
    kind: str                    # position | velocity | takeoff | hold
    x_m: float = 0.0
    y_m: float = 0.0
    alt_m: float = 0.0
    ve_mps: float = 0.0
    vn_mps: float = 0.0
    vu_mps: float = 0.0
    yaw_deg: float | None = None
    yaw_rate_dps: float | None = None
    t_set_s: float = 0.0


# MAVLink command ids used in missions (common.xml)
NAV_WAYPOINT, NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF = 16, 20, 21, 22
DO_CHANGE_SPEED, DO_SET_CAM_TRIGG_DIST = 178, 206
IMAGE_START_CAPTURE, IMAGE_STOP_CAPTURE = 2000, 2001
NAV_COMMANDS = (NAV_WAYPOINT, NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF)


@dataclass
class MissionItem:
    """One mission item in the vehicle's frame: ``x_m``/``y_m`` ENU, ``alt_m`` above home;
    ``has_position`` False where latitude and longitude were 0 (ArduPilot: "here").
    ``wire`` keeps the item as received (frame, x, y, z as in MISSION_ITEM_INT) so that a
    download returns what was uploaded."""

    seq: int
    command: int
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    x_m: float = 0.0
    y_m: float = 0.0
    alt_m: float = 0.0
    has_position: bool = True
    autocontinue: bool = True
    wire: tuple[int, int, int, float] = (0, 0, 0, 0.0)   # frame, x (degE7), y (degE7), z


@dataclass(frozen=True)
class ParamDef:
    """An ArduCopter parameter the simulator obeys: its value is ``field`` x ``scale``
    (``field`` in the core's SI units; e.g. RTL_ALT cm = rtl_alt_m x 100)."""

    name: str
    field: str
    scale: float
    mav_type: str            # INT8 | INT16 | INT32 | REAL32 (MAV_PARAM_TYPE_*)
    lo: float
    hi: float
    units: str
    doc: str
    read_only: bool = False


PARAMS: tuple[ParamDef, ...] = (
    ParamDef("SYSID_THISMAV", "sysid_thismav", 1, "INT16", 1, 255, "", "MAVLink system id of this vehicle", True),
    ParamDef("SYSID_MYGCS", "sysid_mygcs", 1, "INT16", 1, 255, "", "system id of the ground station whose "
             "heartbeats keep the GCS failsafe off"),
    ParamDef("FS_GCS_ENABLE", "fs_gcs_enable", 1, "INT8", 0, 7, "", "GCS failsafe: 0 disabled, 1 RTL, 2 continue "
             "in AUTO else RTL, 3 SmartRTL or RTL (RTL here), 4 SmartRTL or LAND (RTL here), 5 LAND, 6 DO_LAND_START "
             "or RTL (RTL here), 7 brake or LAND (LAND here)"),
    ParamDef("FS_GCS_TIMEOUT", "failsafe_link_s", 1, "REAL32", 2, 120, "s", "GCS failsafe after this long "
             "without a heartbeat of SYSID_MYGCS"),
    ParamDef("RTL_ALT", "rtl_alt_m", 100, "INT32", 0, 300000, "cm", "RTL climbs to this altitude above home "
             "first (0: return at the current altitude)"),
    ParamDef("RTL_SPEED", "rtl_speed_mps", 100, "INT16", 0, 2000, "cm/s", "RTL ground speed (0: WPNAV_SPEED)"),
    ParamDef("WPNAV_SPEED", "guided_speed_mps", 100, "REAL32", 10, 2000, "cm/s", "horizontal speed in AUTO and "
             "towards guided position targets"),
    ParamDef("WPNAV_SPEED_UP", "climb_mps", 100, "REAL32", 10, 1000, "cm/s", "climb rate"),
    ParamDef("WPNAV_SPEED_DN", "descent_mps", 100, "REAL32", 10, 500, "cm/s", "descent rate"),
    ParamDef("WPNAV_RADIUS", "wp_radius_m", 100, "REAL32", 5, 1000, "cm", "a waypoint is reached within this "
             "distance"),
    ParamDef("LAND_SPEED", "land_final_mps", 100, "INT16", 30, 200, "cm/s", "descent rate of the final landing "
             "stage (below 10 m)"),
    ParamDef("BATT_CAPACITY", "battery_capacity_mah", 1, "INT32", 0, 1_000_000, "mAh", "battery capacity"),
    ParamDef("BATT_LOW_MAH", "low_battery_frac", 0, "REAL32", 0, 1_000_000, "mAh", "low-battery failsafe when "
             "the remaining capacity falls below this (0: off)"),
    ParamDef("BATT_CRT_MAH", "critical_battery_frac", 0, "REAL32", 0, 1_000_000, "mAh", "critical-battery "
             "failsafe when the remaining capacity falls below this (0: off)"),
    ParamDef("BATT_LOW_VOLT", "batt_low_volt", 1, "REAL32", 0, 100, "V", "low-battery failsafe when the "
             "(sag-compensated) pack voltage falls below this (0: off)"),
    ParamDef("BATT_CRT_VOLT", "batt_crt_volt", 1, "REAL32", 0, 100, "V", "critical-battery failsafe voltage "
             "(0: off)"),
    ParamDef("BATT_FS_LOW_ACT", "batt_fs_low_act", 1, "INT8", 0, 7, "", "low-battery action: 0 none, 1 LAND, "
             "2 RTL, 3 SmartRTL or RTL, 4 SmartRTL or LAND, 5 terminate, 6 DO_LAND_START or RTL, 7 brake or LAND "
             "(SmartRTL, DO_LAND_START: RTL here; terminate, brake: LAND here)"),
    ParamDef("BATT_FS_CRT_ACT", "batt_fs_crt_act", 1, "INT8", 0, 7, "", "critical-battery action (as "
             "BATT_FS_LOW_ACT)"),
)
PARAM_BY_NAME: dict[str, ParamDef] = {d.name: d for d in PARAMS}
# FS_GCS_ENABLE / BATT_FS_*_ACT value -> the mode the simulator switches to
_FS_GCS_MODE = {1: "RTL", 2: "RTL", 3: "RTL", 4: "RTL", 5: "LAND", 6: "RTL", 7: "LAND"}
_BATT_ACT_MODE = {1: "LAND", 2: "RTL", 3: "RTL", 4: "RTL", 5: "LAND", 6: "RTL", 7: "LAND"}


def _wrap180(a_deg: float) -> float:
    return (a_deg + 180.0) % 360.0 - 180.0


class Vehicle:
    """A multirotor integrated in mission time. Commands return ``(ok, reason)``;
    asynchronous happenings (failsafes, landing, target expiry) are queued as event
    strings read with ``pop_events``."""

    def __init__(self, params: VehicleParams, home_x_m: float, home_y_m: float, t_s: float,
                 battery_frac: float = 1.0, heading_deg: float = 0.0) -> None:
        self.p = params
        self.home = (float(home_x_m), float(home_y_m))
        self.s = VehicleState(t_s=float(t_s), x_m=float(home_x_m), y_m=float(home_y_m), alt_m=0.0,
                              heading_deg=heading_deg % 360.0, battery_frac=float(np.clip(battery_frac, 0, 1)))
        self._target: _Target | None = None
        self._rtl_phase = ""
        self._events: list[str] = []
        self._link_last_s: float | None = None
        self._link_failsafe_done = False
        # FS_GCS_TIMEOUT is a radio-link timeout in real seconds: with the mission clock
        # running k times faster than the wall clock (a simulated mission), the link has
        # k x FS_GCS_TIMEOUT mission seconds (the adapter sets k from its clock)
        self.link_time_scale = 1.0
        self._battery_failsafe = ""   # "" | "low" | "critical"
        self._rtl_xy = (0.0, 0.0)
        self._rtl_cruise_alt = params.rtl_alt_m
        self.speed_override_mps: float | None = None
        self.distance_flown_m = 0.0
        self.power_rel = 0.0          # power draw relative to cruise (for the current)
        self.mission: list[MissionItem] = []   # item 0 is home (ArduPilot's convention)
        self.mission_seq = 0                   # the current mission item
        self._auto_started_seq = -1            # the item whose execution has begun
        self._auto_hold_until: float | None = None
        self._auto_done = False
        self.cam_trigg_dist_m = 0.0            # DO_SET_CAM_TRIGG_DIST (0: off)
        self._next_trigger_m = 0.0
        self._triggered = False

    # -------------------------------------------------------------- parameters -------
    def get_param(self, name: str) -> float:
        """An ArduCopter parameter's value in its documented units (KeyError if unknown)."""
        d = PARAM_BY_NAME[name]
        v = float(getattr(self.p, d.field))
        if d.name in ("BATT_LOW_MAH", "BATT_CRT_MAH"):
            return round(v * self.p.battery_capacity_mah, 1)
        return round(v * d.scale, 6)

    def set_param(self, name: str, value: float) -> tuple[bool, str]:
        """Set a parameter (documented units); out-of-range or read-only values are refused."""
        d = PARAM_BY_NAME.get(name)
        if d is None:
            return False, f"unknown parameter {name}"
        if d.read_only:
            return False, f"{name} is read-only in the simulator"
        if not (math.isfinite(value) and d.lo <= value <= d.hi):
            return False, f"{name} = {value} outside {d.lo}..{d.hi} {d.units}"
        if d.mav_type != "REAL32":
            value = float(round(value))
        if d.name in ("BATT_LOW_MAH", "BATT_CRT_MAH"):
            setattr(self.p, d.field, value / max(self.p.battery_capacity_mah, 1.0))
        elif d.mav_type != "REAL32" and d.scale == 1:
            setattr(self.p, d.field, int(value))
        else:
            setattr(self.p, d.field, value / d.scale)
        return True, f"{name} = {value:g}"

    # ---------------------------------------------------------------- mission --------
    def set_mission(self, items: list[MissionItem]) -> None:
        """Replace the mission (item 0: home). The current item becomes 1 (the first after home)."""
        self.mission = list(items)
        self.mission_seq = 1 if len(items) > 1 else 0
        self._auto_started_seq = -1
        self._auto_done = False
        self._events.append(f"mission_current:{self.mission_seq}")

    def set_mission_current(self, seq: int) -> tuple[bool, str]:
        if not 0 <= seq < max(len(self.mission), 1):
            return False, f"no mission item {seq}"
        self.mission_seq = seq
        self._auto_started_seq = -1
        self._auto_done = False
        self._events.append(f"mission_current:{seq}")
        return True, f"mission item {seq}"

    def goto(self, x_m: float, y_m: float, alt_m: float | None, speed_mps: float | None = None,
             change_mode: bool = False) -> tuple[bool, str]:
        """A guided go-to (MAV_CMD_DO_REPOSITION, MISSION_ITEM_INT current = 2): with
        ``change_mode`` an airborne vehicle switches to GUIDED first."""
        if change_mode and self.airborne and self.s.mode != "GUIDED":
            self.set_mode("GUIDED")
        if speed_mps is not None and speed_mps > 0 and math.isfinite(speed_mps):
            self.speed_override_mps = min(float(speed_mps), self.p.max_speed_mps)
        return self.set_position_target(x_m, y_m, self.s.alt_m if alt_m is None else alt_m)

    def set_camera_trigger_distance(self, dist_m: float, trigger_now: bool = False) -> tuple[bool, str]:
        """DO_SET_CAM_TRIGG_DIST: one image every ``dist_m`` metres flown (0: off)."""
        if not (math.isfinite(dist_m) and dist_m >= 0):
            return False, "bad distance"
        self.cam_trigg_dist_m = float(dist_m)
        self._next_trigger_m = self.distance_flown_m + dist_m
        if trigger_now:
            self._triggered = True
        return True, "camera trigger distance"

    def pop_trigger(self) -> bool:
        """True once after a distance trigger (the state is the pose at that moment)."""
        t, self._triggered = self._triggered, False
        return t

    # ---------------------------------------------------------------- battery --------
    def pack_voltage_v(self, loaded: bool = True) -> float:
        """LiPo pack voltage: about 4.15 V per cell full, 3.5 V empty, sagging under load
        (``loaded`` False: the sag-compensated resting voltage)."""
        s = self.s
        cell = 3.5 + 0.65 * s.battery_frac - (0.08 * self.power_rel if (s.armed and loaded) else 0.0)
        return cell * self.p.cells

    # ---------------------------------------------------------------- commands -------
    def pop_events(self) -> list[str]:
        ev, self._events = self._events, []
        return ev

    @property
    def airborne(self) -> bool:
        return self.s.armed and not self.s.on_ground

    def arm(self) -> tuple[bool, str]:
        if self.s.armed:
            return True, "already armed"
        if self.s.mode not in ("GUIDED", "LOITER", "STABILIZE"):
            return False, f"cannot arm in {self.s.mode}"
        if self.s.battery_frac <= self.p.low_battery_frac:
            return False, "battery low"
        self.s.armed = True
        self.s.on_ground = True
        self._target = None
        self._battery_failsafe = ""
        self._link_failsafe_done = False
        return True, "armed"

    def disarm(self, force: bool = False) -> tuple[bool, str]:
        if not self.s.armed:
            return True, "already disarmed"
        if not self.s.on_ground and not force:
            return False, "in the air"
        self._disarm("disarmed")
        return True, "disarmed"

    def set_mode(self, mode: str | int) -> tuple[bool, str]:
        name = MODE_NAMES.get(mode) if isinstance(mode, int) else str(mode).upper()
        if name not in MODE_NUMBERS:
            return False, f"unsupported mode {mode!r}"
        if name == "AUTO" and len(self.mission) < 2:
            return False, "no mission"
        if name in ("RTL", "LAND") and not self.airborne:
            if self.s.armed:
                # on the ground: ArduPilot lands (i.e. stays) and disarms
                self.s.mode = name
                self._disarm("landed")
                return True, name
            self.s.mode = name
            return True, name
        prev = self.s.mode
        if name == prev:
            return True, name          # re-sent mode: keep the current target / RTL phase
        self.s.mode = name
        self._target = None
        self._rtl_phase = ""
        if name == "RTL":
            self._enter_rtl()
        if name == "LOITER" or (name == "GUIDED" and prev != "GUIDED"):
            self._hold_here()
        if name == "AUTO":
            if self.airborne:
                self._hold_here()
            elif self.s.armed:
                first = next((it for it in self.mission[1:] if it.command in NAV_COMMANDS), None)
                if first is None or first.command != NAV_TAKEOFF:
                    self.s.mode = prev
                    return False, "AUTO on the ground needs a mission starting with a take-off"
                # as ArduCopter with AUTO_OPTIONS "take off without raising the throttle"
                self.s.on_ground = False
            self._auto_started_seq = -1
            self._auto_done = False
        return True, name

    def takeoff(self, alt_m: float) -> tuple[bool, str]:
        if self.s.mode != "GUIDED":
            return False, "takeoff needs GUIDED"
        if not self.s.armed:
            return False, "not armed"
        if not self.s.on_ground:
            return False, "already flying"
        if not (alt_m > 0 and math.isfinite(alt_m)):
            return False, "bad altitude"
        self.s.on_ground = False
        self._target = _Target("takeoff", self.s.x_m, self.s.y_m, float(alt_m), t_set_s=self.s.t_s)
        return True, "taking off"

    def _guided_target_ok(self) -> tuple[bool, str]:
        if self.s.mode != "GUIDED":
            return False, "not in GUIDED"
        if not self.airborne:
            return False, "not flying"
        return True, ""

    def set_position_target(self, x_m: float, y_m: float, alt_m: float, yaw_deg: float | None = None
                            ) -> tuple[bool, str]:
        ok, why = self._guided_target_ok()
        if not ok:
            return ok, why
        if not all(math.isfinite(v) for v in (x_m, y_m, alt_m)):
            return False, "non-finite target"
        self._target = _Target("position", float(x_m), float(y_m), max(float(alt_m), 1.0),
                               yaw_deg=yaw_deg, t_set_s=self.s.t_s)
        return True, "position"

    def set_velocity_target(self, ve_mps: float, vn_mps: float, vu_mps: float, yaw_deg: float | None = None,
                            yaw_rate_dps: float | None = None) -> tuple[bool, str]:
        ok, why = self._guided_target_ok()
        if not ok:
            return ok, why
        if not all(math.isfinite(v) for v in (ve_mps, vn_mps, vu_mps)):
            return False, "non-finite target"
        self._target = _Target("velocity", ve_mps=float(ve_mps), vn_mps=float(vn_mps), vu_mps=float(vu_mps),
                               yaw_deg=yaw_deg, yaw_rate_dps=yaw_rate_dps, t_set_s=self.s.t_s)
        return True, "velocity"

    def heard_gcs_heartbeat(self, t_s: float) -> None:
        """A HEARTBEAT of the ground station SYSID_MYGCS arrived (the GCS failsafe counts
        from the last one; before the first, there is no GCS failsafe)."""
        self._link_last_s = t_s
        self._link_failsafe_done = False

    heard_command_link = heard_gcs_heartbeat

    @property
    def link_silence_s(self) -> float | None:
        return None if self._link_last_s is None else self.s.t_s - self._link_last_s

    @property
    def time_remaining_s(self) -> float:
        """Flight time left at cruise speed."""
        return self.s.battery_frac * self.p.endurance_s

    @property
    def target_kind(self) -> str:
        return self._target.kind if self._target else ""

    # ---------------------------------------------------------------- dynamics -------
    def step_to(self, t_s: float) -> VehicleState:
        """Integrate up to mission time ``t_s`` in sub-steps of at most ``max_step_s``."""
        while self.s.t_s < t_s - 1e-9:
            dt = min(self.p.max_step_s, t_s - self.s.t_s)
            self._step(dt)
            if self._triggered:
                break      # a distance trigger: the caller takes the image at this pose
        return self.s

    def _hold_here(self) -> None:
        self._target = _Target("hold", self.s.x_m, self.s.y_m, max(self.s.alt_m, 0.0), t_set_s=self.s.t_s)

    def _disarm(self, event: str) -> None:
        self.s.armed = False
        self.s.on_ground = True
        self.s.ve_mps = self.s.vn_mps = self.s.vu_mps = 0.0
        self.s.roll_rad = self.s.pitch_rad = self.s.yaw_rate_dps = 0.0
        self._target = None
        self._rtl_phase = ""
        self._events.append(event)

    def _failsafes(self) -> None:
        if not self.airborne:
            return
        p, frac, volt = self.p, self.s.battery_frac, self.pack_voltage_v(loaded=False)
        crit = (p.critical_battery_frac > 0 and frac <= p.critical_battery_frac) or (0 < volt <= p.batt_crt_volt)
        low = (p.low_battery_frac > 0 and frac <= p.low_battery_frac) or (0 < volt <= p.batt_low_volt)
        if crit and self._battery_failsafe != "critical":
            self._battery_failsafe = "critical"
            self._failsafe_to(_BATT_ACT_MODE.get(p.batt_fs_crt_act), "failsafe_battery")
        elif low and not self._battery_failsafe:
            self._battery_failsafe = "low"
            self._failsafe_to(_BATT_ACT_MODE.get(p.batt_fs_low_act), "failsafe_battery")
        if (p.fs_gcs_enable and p.failsafe_link_s > 0 and self._link_last_s is not None
                and not self._link_failsafe_done
                and self.s.t_s - self._link_last_s > p.failsafe_link_s * self.link_time_scale):
            self._link_failsafe_done = True
            if not (p.fs_gcs_enable == 2 and self.s.mode == "AUTO"):
                self._failsafe_to(_FS_GCS_MODE.get(int(p.fs_gcs_enable)), "failsafe_link")

    def _failsafe_to(self, mode: str | None, event: str) -> None:
        """Switch to the failsafe's mode (never from LAND to RTL; None: no action)."""
        if mode is None or self.s.mode == mode or self.s.mode == "LAND":
            return
        self.set_mode(mode)
        self._events.append(f"{event}_{mode.lower()}")

    def _horizontal_to(self, x_m: float, y_m: float, speed_mps: float) -> tuple[float, float]:
        """Desired velocity towards a point, slowing so that it can stop there."""
        dx, dy = x_m - self.s.x_m, y_m - self.s.y_m
        d = math.hypot(dx, dy)
        if d < 1e-6:
            return 0.0, 0.0
        v = min(speed_mps, math.sqrt(2 * self.p.accel_mps2 * 0.8 * d), 1.0 * d)
        return v * dx / d, v * dy / d

    def _vertical_to(self, alt_m: float) -> float:
        err = alt_m - self.s.alt_m
        return float(np.clip(1.0 * err, -self._descent_limit(), self.p.climb_mps))

    def _descent_limit(self) -> float:
        return self.p.land_final_mps if self.s.alt_m < self.p.land_slow_alt_m else self.p.descent_mps

    def _desired(self) -> tuple[float, float, float, float | None, float | None]:
        """(ve, vn, vu, yaw_deg or None, yaw_rate_dps or None) the controller aims for."""
        s, p = self.s, self.p
        mode = s.mode
        if mode == "LAND":
            return 0.0, 0.0, -self._descent_limit(), None, None
        if mode == "RTL":
            return self._rtl_desired()
        if mode == "AUTO":
            got = self._auto_desired()
            if got is not None:
                return got
        return self._target_desired()

    def _rtl_desired(self) -> tuple[float, float, float, float | None, float | None]:
        s, p = self.s, self.p
        rtl_speed = p.rtl_speed_mps or p.guided_speed_mps
        if self._rtl_phase == "climb":
            if s.alt_m >= self._rtl_cruise_alt - 0.5:
                self._rtl_phase = "return"
            else:
                ve, vn = self._horizontal_to(self._rtl_xy[0], self._rtl_xy[1], rtl_speed)
                return ve, vn, p.climb_mps, None, None
        if self._rtl_phase == "return":
            if math.hypot(self.home[0] - s.x_m, self.home[1] - s.y_m) < 2.0 and s.ground_speed_mps < 0.5:
                self._rtl_phase = "land"
            else:
                ve, vn = self._horizontal_to(*self.home, self.speed_override_mps or rtl_speed)
                return ve, vn, self._vertical_to(self._rtl_cruise_alt), None, None
        ve, vn = self._horizontal_to(*self.home, 2.0)
        return ve, vn, -self._descent_limit(), None, None

    def _advance_mission(self) -> None:
        it = self.mission[self.mission_seq]
        if it.command in NAV_COMMANDS:
            self._events.append(f"mission_item_reached:{it.seq}")
        if self.mission_seq + 1 < len(self.mission):
            self.mission_seq += 1
            self._events.append(f"mission_current:{self.mission_seq}")
        else:
            self._auto_done = True
            self._events.append("mission_complete")
            self._hold_here()
        self._auto_started_seq = -1
        self._auto_hold_until = None

    def _auto_desired(self) -> tuple[float, float, float, float | None, float | None] | None:
        """AUTO: execute mission items from ``mission_seq``; None: fly the ``_target``
        (a hold after the mission's end)."""
        s, p = self.s, self.p
        for _ in range(len(self.mission) + 1):     # DO items complete at once
            if self._auto_done or not self.mission:
                return None
            if self.mission_seq == 0:               # home is not flown
                self.mission_seq = 1 if len(self.mission) > 1 else 0
                if self.mission_seq == 0:
                    return None
            it = self.mission[self.mission_seq]
            start = self._auto_started_seq != it.seq
            self._auto_started_seq = it.seq
            c = it.command
            if c == NAV_TAKEOFF:
                if start:
                    s.on_ground = False
                    self._target = _Target("takeoff", s.x_m, s.y_m, max(it.alt_m, 1.0), t_set_s=s.t_s)
                if s.alt_m >= max(it.alt_m, 1.0) - 0.5:
                    self._advance_mission()
                    continue
                return self._vertical_only(self._target.x_m, self._target.y_m, self._target.alt_m)
            if c == NAV_WAYPOINT:
                if start:
                    x, y = (it.x_m, it.y_m) if it.has_position else (s.x_m, s.y_m)
                    alt = it.alt_m if it.alt_m > 0 else s.alt_m
                    self._target = _Target("position", x, y, max(alt, 1.0), t_set_s=s.t_s)
                t = self._target
                if (math.hypot(t.x_m - s.x_m, t.y_m - s.y_m) <= max(p.wp_radius_m, 0.5)
                        and abs(t.alt_m - s.alt_m) < 1.0):
                    if self._auto_hold_until is None:
                        self._auto_hold_until = s.t_s + max(it.params[0], 0.0)
                    if s.t_s >= self._auto_hold_until:
                        self._advance_mission()
                        continue
                speed = self.speed_override_mps or p.guided_speed_mps
                ve, vn = self._horizontal_to(t.x_m, t.y_m, speed)
                return ve, vn, self._vertical_to(t.alt_m), None, None
            if c == NAV_RETURN_TO_LAUNCH:
                if start:
                    self._enter_rtl()
                return self._rtl_desired()
            if c == NAV_LAND:
                if start:
                    x, y = (it.x_m, it.y_m) if it.has_position else (s.x_m, s.y_m)
                    self._target = _Target("position", x, y, s.alt_m, t_set_s=s.t_s)
                t = self._target
                if math.hypot(t.x_m - s.x_m, t.y_m - s.y_m) > 2.0:
                    ve, vn = self._horizontal_to(t.x_m, t.y_m, self.speed_override_mps or p.guided_speed_mps)
                    return ve, vn, 0.0, None, None
                ve, vn = self._horizontal_to(t.x_m, t.y_m, 2.0)
                return ve, vn, -self._descent_limit(), None, None
            # DO items: act and go on
            if c == DO_CHANGE_SPEED:
                if it.params[1] > 0 and math.isfinite(it.params[1]):
                    self.speed_override_mps = min(float(it.params[1]), p.max_speed_mps)
            elif c == IMAGE_START_CAPTURE:
                self._events.append(f"camera_start:{it.params[1]:g}:{int(it.params[2])}")
            elif c == IMAGE_STOP_CAPTURE:
                self._events.append("camera_stop")
            elif c == DO_SET_CAM_TRIGG_DIST:
                self.set_camera_trigger_distance(float(it.params[0]), bool(it.params[2]))
            else:
                self._events.append(f"mission_item_skipped:{it.seq}:{c}")
            self._advance_mission()
        return None

    def _vertical_only(self, x_m: float, y_m: float, alt_m: float):
        ve, vn = self._horizontal_to(x_m, y_m, 2.0)
        return ve, vn, self._vertical_to(alt_m), None, None

    def _target_desired(self) -> tuple[float, float, float, float | None, float | None]:
        s, p = self.s, self.p
        t = self._target
        if t is None:
            return 0.0, 0.0, 0.0, None, None
        if t.kind == "velocity":
            if s.t_s - t.t_set_s > p.velocity_timeout_s:
                self._events.append("velocity_target_expired")
                self._hold_here()
                return self._desired()
            return t.ve_mps, t.vn_mps, t.vu_mps, t.yaw_deg, t.yaw_rate_dps
        if t.kind == "takeoff":
            vu = self._vertical_to(t.alt_m)
            ve, vn = self._horizontal_to(t.x_m, t.y_m, 2.0)
            if s.alt_m >= t.alt_m - 0.1:
                self._events.append("takeoff_complete")
                self._hold_here()
            return ve, vn, vu, None, None
        speed = self.speed_override_mps or p.guided_speed_mps
        if t.kind == "hold":
            speed = p.max_speed_mps
        ve, vn = self._horizontal_to(t.x_m, t.y_m, speed)
        return ve, vn, self._vertical_to(t.alt_m), t.yaw_deg, None

    def _step(self, dt: float) -> None:
        s, p = self.s, self.p
        self._failsafes()
        if not s.armed or (s.on_ground and (self._target is None or self._target.kind != "takeoff")):
            # idle on the ground: nothing moves, battery only drains when armed
            s.ve_mps = s.vn_mps = s.vu_mps = 0.0
            if s.armed:
                self._drain(dt, 0.0, 0.0, idle=True)
            s.t_s += dt
            return
        ve_d, vn_d, vu_d, yaw_d, yaw_rate_d = self._desired()
        # speed limit, then acceleration limit on the horizontal velocity vector
        sp = math.hypot(ve_d, vn_d)
        if sp > p.max_speed_mps:
            ve_d, vn_d = ve_d * p.max_speed_mps / sp, vn_d * p.max_speed_mps / sp
        dve, dvn = ve_d - s.ve_mps, vn_d - s.vn_mps
        dv = math.hypot(dve, dvn)
        max_dv = p.accel_mps2 * dt
        if dv > max_dv:
            dve, dvn = dve * max_dv / dv, dvn * max_dv / dv
        ve0, vn0 = s.ve_mps, s.vn_mps
        s.ve_mps += dve
        s.vn_mps += dvn
        vu_d = float(np.clip(vu_d, -self._descent_limit() if s.mode in ("LAND", "RTL") else -p.descent_mps,
                             p.climb_mps))
        s.vu_mps += float(np.clip(vu_d - s.vu_mps, -p.vert_accel_mps2 * dt, p.vert_accel_mps2 * dt))
        # yaw: to the commanded yaw, else at a commanded rate, else along the track
        if yaw_d is None and yaw_rate_d is None and s.ground_speed_mps > 1.0:
            yaw_d = math.degrees(math.atan2(s.ve_mps, s.vn_mps))
        if yaw_d is not None:
            err = _wrap180(yaw_d - s.heading_deg)
            rate = float(np.clip(err / dt, -p.yaw_rate_dps, p.yaw_rate_dps))
        elif yaw_rate_d is not None:
            rate = float(np.clip(yaw_rate_d, -p.yaw_rate_dps, p.yaw_rate_dps))
        else:
            rate = 0.0
        s.yaw_rate_dps = rate
        s.heading_deg = (s.heading_deg + rate * dt) % 360.0
        # integrate (trapezoid on the horizontal)
        s.x_m += 0.5 * (ve0 + s.ve_mps) * dt
        s.y_m += 0.5 * (vn0 + s.vn_mps) * dt
        s.alt_m += s.vu_mps * dt
        self.distance_flown_m += s.ground_speed_mps * dt
        if self.cam_trigg_dist_m > 0 and self.distance_flown_m >= self._next_trigger_m:
            self._next_trigger_m += self.cam_trigg_dist_m
            self._triggered = True
        # tilt from acceleration and drag, in the body frame
        ae, an = dve / dt, dvn / dt
        h = math.radians(s.heading_deg)
        fwd_e, fwd_n = math.sin(h), math.cos(h)
        a_fwd = ae * fwd_e + an * fwd_n
        a_right = ae * fwd_n - an * fwd_e
        v_fwd = s.ve_mps * fwd_e + s.vn_mps * fwd_n
        v_right = s.ve_mps * fwd_n - s.vn_mps * fwd_e
        c = p.drag_tilt_per_mps2
        s.pitch_rad = -math.atan((a_fwd + c * v_fwd * abs(v_fwd)) / GRAVITY_MPS2)
        s.roll_rad = math.atan((a_right + c * v_right * abs(v_right)) / GRAVITY_MPS2)
        self._drain(dt, s.ground_speed_mps, s.vu_mps)
        s.t_s += dt
        if s.alt_m <= 0.0:
            s.alt_m = 0.0
            s.vu_mps = 0.0
            if vu_d < 0:
                self._disarm("landed")

    def _drain(self, dt: float, speed_mps: float, vu_mps: float, idle: bool = False) -> None:
        """Battery: power relative to cruise = hover + (1 - hover) (v / v_cruise)^2, plus
        climbing; the full charge lasts ``endurance_s`` at cruise speed."""
        p = self.p
        if idle:
            rel = 0.05
        else:
            rel = p.hover_power_frac + (1 - p.hover_power_frac) * (speed_mps / p.cruise_speed_mps) ** 2
            rel += 0.15 * max(vu_mps, 0.0) / max(p.climb_mps, 1e-6)
        self.power_rel = rel
        self.s.battery_frac = max(0.0, self.s.battery_frac - rel * dt / p.endurance_s)

    def _enter_rtl(self) -> None:
        """RTL: climb to rtl_alt_m (keeping a higher altitude) over the current point,
        fly home at that altitude, then land."""
        self._rtl_phase = "climb"
        self._rtl_xy = (self.s.x_m, self.s.y_m)
        self._rtl_cruise_alt = max(self.p.rtl_alt_m, self.s.alt_m)


# ------------------------------------------------------------------------ camera -------
class CameraTimer:
    """Interval capture timing (MAV_CMD_IMAGE_START_CAPTURE): the first image at the
    start time, then one every ``interval_s``; ``total`` images (0: until stopped).
    Image indices are zero-based and keep counting over stop/start, like MAVLink's
    image_index."""

    def __init__(self) -> None:
        self.interval_s = 0.0
        self.remaining: int | None = None   # None: unlimited
        self.next_s: float | None = None
        self.image_count = 0

    @property
    def capturing(self) -> bool:
        return self.next_s is not None

    def start(self, t_s: float, interval_s: float, total: int = 0) -> tuple[bool, str]:
        if not math.isfinite(interval_s) or interval_s < 0:
            return False, "bad interval"
        if interval_s == 0 and total != 1:
            return False, "interval 0 needs total 1"
        self.interval_s = float(interval_s)
        self.remaining = int(total) if total > 0 else None
        self.next_s = float(t_s)
        return True, "capturing"

    def stop(self) -> None:
        self.next_s = None
        self.remaining = None

    def take_now(self) -> int:
        """An image outside the interval schedule (a distance trigger): its index."""
        idx = self.image_count
        self.image_count += 1
        return idx

    def take(self) -> tuple[float, int]:
        """Consume the due capture: returns (capture time, image index)."""
        if self.next_s is None:
            raise RuntimeError("camera is not capturing")
        t, idx = self.next_s, self.image_count
        self.image_count += 1
        if self.remaining is not None:
            self.remaining -= 1
        if (self.remaining is not None and self.remaining <= 0) or self.interval_s <= 0:
            self.stop()
        else:
            self.next_s = t + self.interval_s
        return t, idx


# ------------------------------------------------------------------- fault models ------
class GpsNoise:
    """Horizontal GPS error as a first-order Gauss-Markov process (metres, ENU): standard
    deviation ``sigma_m`` per axis, correlation time ``tau_s`` (GNSS errors wander)."""

    def __init__(self, sigma_m: float, tau_s: float = 60.0, seed: int | None = None) -> None:
        self.sigma_m, self.tau_s = float(sigma_m), float(tau_s)
        self.rng = np.random.default_rng(seed)
        self.e = self.rng.normal(0.0, self.sigma_m, 2) if sigma_m > 0 else np.zeros(2)

    def step(self, dt_s: float) -> tuple[float, float]:
        if self.sigma_m <= 0:
            return 0.0, 0.0
        if dt_s > 0:
            a = math.exp(-dt_s / self.tau_s)
            self.e = a * self.e + math.sqrt(1 - a * a) * self.rng.normal(0.0, self.sigma_m, 2)
        return float(self.e[0]), float(self.e[1])


@dataclass
class OutageSchedule:
    """Link outages as (start_s, duration_s) in seconds after ``t0_s`` (mission time)."""

    t0_s: float
    intervals: list[tuple[float, float]] = field(default_factory=list)

    @staticmethod
    def parse(spec: str) -> tuple[float, float]:
        """``"START:DUR"`` (mission seconds) -> (start, duration); ValueError if bad."""
        try:
            a, b = spec.split(":")
            start, dur = float(a), float(b)
        except ValueError:
            raise ValueError(f"bad outage {spec!r}: expected START:DUR in seconds") from None
        if not (math.isfinite(start) and math.isfinite(dur)) or start < 0 or dur <= 0:
            raise ValueError(f"bad outage {spec!r}: START >= 0 and DUR > 0 needed")
        return start, dur

    def active(self, t_s: float) -> bool:
        rel = t_s - self.t0_s
        return any(start <= rel < start + dur for start, dur in self.intervals)

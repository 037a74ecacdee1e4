"""The agent's mission state machine (pure: no I/O, mission time in seconds).

    WAIT_VEHICLE -> PREFLIGHT (GUIDED) -> ARMING -> TAKEOFF -> CAMERA -> MISSION
    MISSION <-> GCS_LOST (hold or continue on the last command)
    MISSION / GCS_LOST -> RETURN (GCS order, operator, battery, geofence breach, vehicle
    failsafe) -> LANDED;  MISSION -> LAND (GCS order) -> LANDED

Each ``update`` takes an Observation of the vehicle and the GCS and returns the actions to
send. Vehicle commands are retried every ``retry_s`` until the vehicle shows their effect.
Safety rules apply whatever the GCS says: battery return when the charge left only covers
the way home plus the reserve, and the vehicle's own RTL/LAND (failsafe or pilot) is
never fought.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

from shared.messages import FlightMode, UavAction, UavCommand


class State(str, Enum):
    WAIT_VEHICLE = "WAIT_VEHICLE"
    PREFLIGHT = "PREFLIGHT"
    ARMING = "ARMING"
    TAKEOFF = "TAKEOFF"
    CAMERA = "CAMERA"
    MISSION = "MISSION"
    GCS_LOST = "GCS_LOST"
    PAUSED = "PAUSED"          # someone else (a pilot, QGC) put the vehicle in another mode
    RETURN = "RETURN"
    LAND = "LAND"
    LANDED = "LANDED"


FLYING_STATES = (State.MISSION, State.GCS_LOST)


@dataclass
class AgentConfig:
    takeoff_alt_m: float = 75.0
    camera_interval_s: float = 3.0
    on_gcs_loss: str = "hold"          # hold | continue
    command_timeout_s: float = 10.0    # a command older than this counts as "commands stopped"
    reserve_s: float = 120.0           # battery reserve kept on arrival home
    return_speed_mps: float = 10.0     # the vehicle's RTL speed
    descent_mps: float = 1.5           # mean descent rate of the final landing
    retry_s: float = 3.0
    vehicle_timeout_s: float = 5.0     # no heartbeat for this long: vehicle lost
    flight_mode: str = "GUIDED"        # GUIDED: the agent streams setpoints; AUTO: the vehicle flies its mission


@dataclass
class Observation:
    t_s: float
    vehicle_seen: bool                 # a heartbeat within vehicle_timeout_s
    gps_ok: bool
    armed: bool
    mode: str                          # GUIDED | LOITER | RTL | LAND | ...
    alt_m: float                       # above home
    battery_remaining_s: float         # flight time left (NaN unknown)
    dist_home_m: float
    camera_on: bool                    # the vehicle accepted IMAGE_START_CAPTURE
    gcs_alive: bool
    command: UavCommand | None = None  # the latest GCS command
    command_age_s: float = math.inf
    operator_home: bool = False        # operator asked to send the UAV home
    outside_fence: bool = False        # beyond the geofence by more than its margin
    vehicle_ready: bool = True         # the agent's vehicle set-up (parameters, mission upload) is done


@dataclass
class Action:
    kind: str                          # set_mode | arm | takeoff | camera_start | camera_stop
    mode: str = ""
    value: float = 0.0


@dataclass
class MissionStateMachine:
    cfg: AgentConfig
    state: State = State.WAIT_VEHICLE
    reason: str = ""                   # why the last safety/return transition happened
    since_s: float = 0.0
    _last_sent: dict[str, float] = field(default_factory=dict)
    transitions: list[tuple[float, str, str]] = field(default_factory=list)

    # -------------------------------------------------------------------------------
    def _go(self, t_s: float, state: State, reason: str = "") -> None:
        if state != self.state:
            self.transitions.append((t_s, state.value, reason))
            self.state, self.since_s = state, t_s
            self._last_sent.clear()
        if reason:
            self.reason = reason

    def _retry(self, t_s: float, action: Action) -> list[Action]:
        key = f"{action.kind}:{action.mode}"
        last = self._last_sent.get(key)
        if last is not None and t_s - last < self.cfg.retry_s:
            return []
        self._last_sent[key] = t_s
        return [action]

    def time_home_s(self, o: Observation) -> float:
        """Flight time from here to landed at home at the RTL speed."""
        return o.dist_home_m / max(self.cfg.return_speed_mps, 0.1) + max(o.alt_m, 0.0) / max(self.cfg.descent_mps, 0.1)

    def battery_must_return(self, o: Observation) -> bool:
        return math.isfinite(o.battery_remaining_s) and o.battery_remaining_s <= self.time_home_s(o) + self.cfg.reserve_s

    def gcs_lost(self, o: Observation) -> bool:
        return not o.gcs_alive or o.command is None or o.command_age_s > self.cfg.command_timeout_s

    # -------------------------------------------------------------------------------
    def update(self, o: Observation) -> list[Action]:
        S, t = State, o.t_s
        if self.state not in (S.WAIT_VEHICLE, S.LANDED) and not o.vehicle_seen:
            # keep the state: commands resume when the vehicle is heard again
            return []
        if self.state == S.WAIT_VEHICLE:
            if not (o.vehicle_seen and o.gps_ok):
                return []
            if o.armed and o.alt_m > 2.0:
                # the agent restarted mid-flight: take the mission up again
                if o.mode in (FlightMode.RTL, FlightMode.LAND):
                    self._go(t, S.RETURN if o.mode == FlightMode.RTL else S.LAND, "vehicle mode at agent start")
                    return []
                self._go(t, S.CAMERA)
                return self.update(o)
            self._go(t, S.PREFLIGHT)
        if self.state == S.PREFLIGHT:
            # a UAV launches on the GCS's order only: before the search starts (the GCS
            # sends no command) it stays on the ground with its battery full
            if self.gcs_lost(o) or o.command.action not in (UavAction.SEARCH, UavAction.RESUME) or not o.vehicle_ready:
                return []
            if o.mode == FlightMode.GUIDED:
                self._go(t, S.ARMING)
            else:
                return self._retry(t, Action("set_mode", "GUIDED"))
        if self.state == S.ARMING:
            if self.battery_must_return(o):
                self._go(t, S.LANDED, "battery too low to fly")
                return []
            if o.mode != FlightMode.GUIDED:
                self._go(t, S.PREFLIGHT)
                return self._retry(t, Action("set_mode", "GUIDED"))
            if not o.armed:
                return self._retry(t, Action("arm"))
            self._go(t, S.TAKEOFF)
        if self.state == S.TAKEOFF:
            if not o.armed:
                self._go(t, S.ARMING)
                return self._retry(t, Action("arm"))
            if o.alt_m >= self.cfg.takeoff_alt_m - 2.0:
                self._go(t, S.CAMERA)
            else:
                if o.alt_m > 1.0:
                    return []   # climbing
                return self._retry(t, Action("takeoff", value=self.cfg.takeoff_alt_m))
        if self.state in (S.RETURN, S.LAND):
            return self._returning(o)
        if self.state == S.LANDED:
            return []
        # airborne states: CAMERA, MISSION, GCS_LOST, PAUSED
        if not o.armed:
            self._go(t, S.LANDED, "disarmed in flight")
            return []
        if o.mode in (FlightMode.RTL, FlightMode.LAND):
            # the vehicle's own failsafe (or a pilot): never fight it
            self._go(t, S.RETURN if o.mode == FlightMode.RTL else S.LAND, f"vehicle switched to {o.mode}")
            return self._retry(t, Action("camera_stop"))
        if self.battery_must_return(o):
            return self._start_return(t, "battery")
        if o.operator_home:
            return self._start_return(t, "operator send_home")
        if o.outside_fence:
            return self._start_return(t, "geofence breach")
        cmd = o.command
        fresh = not self.gcs_lost(o)
        if fresh and cmd is not None and cmd.action == UavAction.RETURN:
            return self._start_return(t, "GCS return order")
        if fresh and cmd is not None and cmd.action == UavAction.LAND:
            self._go(t, S.LAND, "GCS land order")
            return self._retry(t, Action("set_mode", "LAND")) + self._retry(t, Action("camera_stop"))
        if self.state == S.PAUSED:
            if o.mode == self.cfg.flight_mode:
                self._go(t, S.MISSION)
            return []
        if o.mode != self.cfg.flight_mode and self.state in FLYING_STATES:
            self._go(t, S.PAUSED, f"vehicle in {o.mode}")
            return []
        if self.state == S.CAMERA:
            if not o.camera_on:
                return self._retry(t, Action("camera_start", value=self.cfg.camera_interval_s))
            if self.cfg.flight_mode == "AUTO" and o.mode != "AUTO":
                return self._retry(t, Action("set_mode", "AUTO"))
            self._go(t, S.MISSION)
        if self.cfg.flight_mode == "AUTO":
            return []                  # the vehicle flies its mission: a silent GCS changes nothing
        if self.state == S.MISSION and not fresh:
            self._go(t, S.GCS_LOST, f"GCS lost: {self.cfg.on_gcs_loss}")
        elif self.state == S.GCS_LOST and fresh:
            self._go(t, S.MISSION, "GCS back")
        return []

    def _start_return(self, t_s: float, reason: str) -> list[Action]:
        self._go(t_s, State.RETURN, reason)
        return self._retry(t_s, Action("set_mode", "RTL")) + self._retry(t_s, Action("camera_stop"))

    def _returning(self, o: Observation) -> list[Action]:
        t = o.t_s
        if not o.armed and o.alt_m < 1.0:
            self._go(t, State.LANDED, self.reason or "landed")
            return []
        want = "RTL" if self.state == State.RETURN else "LAND"
        if self.state == State.RETURN:
            cmd = o.command
            # only a return the GCS/operator ordered may be taken back by a fresh resume
            if (cmd is not None and cmd.action == UavAction.RESUME and not self.gcs_lost(o)
                    and self.reason in ("GCS return order",) and not self.battery_must_return(o) and o.armed):
                self._go(t, State.CAMERA, "GCS resume")
                return self._retry(t, Action("set_mode", "GUIDED"))
        if o.mode in (FlightMode.RTL, FlightMode.LAND):
            return []   # the vehicle lands itself (RTL ends with a landing)
        return self._retry(t, Action("set_mode", want))

    @property
    def controls_vehicle(self) -> bool:
        """True when the agent streams guided targets."""
        if self.cfg.flight_mode == "AUTO":
            return self.state == State.CAMERA      # holding in GUIDED until AUTO takes over
        return self.state in (State.MISSION, State.GCS_LOST, State.CAMERA)

"""GCS command -> guided target (pure: no I/O).

The GCS sends a UavCommand every control step (3 s): a course and speed, an altitude
and a look-ahead waypoint. The agent turns it into a velocity+yaw target streamed at
5 Hz or more (``velocity_setpoint``), and into a position target at the look-ahead
waypoint (``position_fallback``) when velocity streaming is not appropriate: when the
GCS has gone silent and the policy is "continue" (a position target does not expire on
the vehicle, so the UAV finishes the last leg and holds there), or when the command
carries a waypoint but no usable course/speed.

Everything is in the mission ENU frame (metres, m/s, ``vu`` up) with headings in degrees
clockwise from north. The geofence is the scenario's box (axis-aligned in ENU) shrunk by
``margin_m``: velocity towards a fence edge is limited so that the UAV can stop before
it, and a UAV beyond the edge is pushed back.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from shared.geo import course_speed_to_enu
from shared.messages import UavAction, UavCommand


@dataclass(frozen=True)
class Fence:
    """An axis-aligned ENU box (metres) with an inner margin."""

    x_min: float
    y_min: float
    x_max: float
    y_max: float
    margin_m: float = 50.0

    @classmethod
    def from_scenario(cls, scenario, margin_m: float = 50.0) -> "Fence":
        """The largest ENU rectangle inside the scenario's lon/lat box."""
        lon0, lat0, lon1, lat1 = scenario.bbox_lonlat
        f = scenario.frame
        xs_w = [f.to_enu(lat, lon0)[0] for lat in (lat0, lat1)]
        xs_e = [f.to_enu(lat, lon1)[0] for lat in (lat0, lat1)]
        ys_s = [f.to_enu(lat0, lon)[1] for lon in (lon0, lon1)]
        ys_n = [f.to_enu(lat1, lon)[1] for lon in (lon0, lon1)]
        return cls(max(xs_w), max(ys_s), min(xs_e), min(ys_n), margin_m)

    @property
    def inner(self) -> tuple[float, float, float, float]:
        m = self.margin_m
        return self.x_min + m, self.y_min + m, self.x_max - m, self.y_max - m

    def contains(self, x_m: float, y_m: float, margin: bool = False) -> bool:
        x0, y0, x1, y1 = self.inner if margin else (self.x_min, self.y_min, self.x_max, self.y_max)
        return x0 <= x_m <= x1 and y0 <= y_m <= y1

    def clamp(self, x_m: float, y_m: float) -> tuple[float, float]:
        """The nearest point inside the inner box."""
        x0, y0, x1, y1 = self.inner
        return min(max(x_m, x0), x1), min(max(y_m, y0), y1)

    def limit_velocity(self, x_m: float, y_m: float, ve: float, vn: float, brake_mps2: float = 1.5,
                       push_gain: float = 0.5) -> tuple[float, float]:
        """Velocity limited so that the UAV can stop at the inner edge; beyond the edge a
        velocity back inside (``push_gain`` m/s per metre of excursion)."""
        x0, y0, x1, y1 = self.inner
        ve = _limit_axis(x_m, ve, x0, x1, brake_mps2, push_gain)
        vn = _limit_axis(y_m, vn, y0, y1, brake_mps2, push_gain)
        return ve, vn


def _limit_axis(p: float, v: float, lo: float, hi: float, brake: float, gain: float) -> float:
    d_hi = hi - p
    vmax = math.sqrt(2 * brake * d_hi) if d_hi > 0 else gain * d_hi
    d_lo = p - lo
    vmin = -math.sqrt(2 * brake * d_lo) if d_lo > 0 else -gain * d_lo
    return min(max(v, vmin), vmax)


@dataclass(frozen=True)
class Setpoint:
    """A guided target. kind "velocity": ve/vn/vu (ENU m/s) and yaw; kind "position":
    x/y (ENU m), alt_m (above home) and yaw."""

    kind: str
    yaw_deg: float
    ve_mps: float = 0.0
    vn_mps: float = 0.0
    vu_mps: float = 0.0
    x_m: float = math.nan
    y_m: float = math.nan
    alt_m: float = math.nan


@dataclass(frozen=True)
class GuidanceConfig:
    altitude_m: float = 75.0
    max_speed_mps: float = 12.0
    climb_mps: float = 2.5
    alt_gain: float = 0.5           # m/s of climb per metre of altitude error
    lookahead_s: float = 6.0        # dead-reckoned look-ahead when a command has no waypoint


def _finite(*v: float) -> bool:
    return all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)


def command_is_usable(cmd: UavCommand) -> bool:
    return cmd.action in (UavAction.SEARCH, UavAction.RESUME) and _finite(cmd.course_deg, cmd.speed_mps) and cmd.speed_mps > 0


def target_altitude(cmd: UavCommand | None, cfg: GuidanceConfig) -> float:
    if cmd is not None and _finite(cmd.altitude_m) and cmd.altitude_m > 5.0:
        return float(cmd.altitude_m)
    return cfg.altitude_m


def velocity_setpoint(cmd: UavCommand, x_m: float, y_m: float, alt_m: float, fence: Fence,
                      cfg: GuidanceConfig) -> Setpoint:
    """Velocity + yaw for a search command: the commanded course and speed (capped),
    the climb to hold the commanded altitude, limited by the geofence."""
    speed = min(max(cmd.speed_mps, 0.0), cfg.max_speed_mps)
    ve, vn = course_speed_to_enu(cmd.course_deg, speed)
    ve, vn = fence.limit_velocity(x_m, y_m, ve, vn)
    vu = max(-cfg.climb_mps, min(cfg.climb_mps, cfg.alt_gain * (target_altitude(cmd, cfg) - alt_m)))
    return Setpoint("velocity", cmd.course_deg % 360.0, ve, vn, vu)


def lookahead_point(cmd: UavCommand, x_m: float, y_m: float, frame, cfg: GuidanceConfig) -> tuple[float, float]:
    """The command's look-ahead waypoint in ENU; dead-reckoned along the course when the
    command has none."""
    if _finite(cmd.waypoint_lat, cmd.waypoint_lon):
        return frame.to_enu(cmd.waypoint_lat, cmd.waypoint_lon)
    if _finite(cmd.course_deg, cmd.speed_mps):
        ve, vn = course_speed_to_enu(cmd.course_deg, max(cmd.speed_mps, 0.0))
        return x_m + ve * cfg.lookahead_s, y_m + vn * cfg.lookahead_s
    return x_m, y_m


def position_fallback(cmd: UavCommand, x_m: float, y_m: float, frame, fence: Fence,
                      cfg: GuidanceConfig) -> Setpoint:
    """A position target at the look-ahead waypoint (kept inside the geofence)."""
    wx, wy = fence.clamp(*lookahead_point(cmd, x_m, y_m, frame, cfg))
    yaw = cmd.course_deg % 360.0 if _finite(cmd.course_deg) else math.degrees(math.atan2(wx - x_m, wy - y_m)) % 360
    return Setpoint("position", yaw, x_m=wx, y_m=wy, alt_m=target_altitude(cmd, cfg))


def hold_setpoint(x_m: float, y_m: float, alt_m: float, heading_deg: float, fence: Fence) -> Setpoint:
    hx, hy = fence.clamp(x_m, y_m)
    return Setpoint("position", heading_deg % 360.0, x_m=hx, y_m=hy, alt_m=alt_m)


def guide(cmd: UavCommand | None, fresh: bool, on_gcs_loss: str, x_m: float, y_m: float, alt_m: float,
          heading_deg: float, hold_xy: tuple[float, float] | None, frame, fence: Fence,
          cfg: GuidanceConfig) -> Setpoint:
    """The target for this instant.

    - a fresh search/resume command: velocity + yaw (position fallback when the command
      has a waypoint but no usable course/speed);
    - a fresh hold command, or the GCS silent with policy "hold" (or nothing to
      continue): hold at ``hold_xy`` (the position where holding began);
    - the GCS silent with policy "continue": position target at the last command's
      look-ahead waypoint."""
    hold = hold_xy if hold_xy is not None else (x_m, y_m)
    if cmd is not None and fresh:
        if command_is_usable(cmd):
            return velocity_setpoint(cmd, x_m, y_m, alt_m, fence, cfg)
        if cmd.action in (UavAction.SEARCH, UavAction.RESUME) and _finite(cmd.waypoint_lat, cmd.waypoint_lon):
            return position_fallback(cmd, x_m, y_m, frame, fence, cfg)
        return hold_setpoint(*hold, target_altitude(cmd, cfg), heading_deg, fence)
    if cmd is not None and on_gcs_loss == "continue" and cmd.action in (UavAction.SEARCH, UavAction.RESUME):
        return position_fallback(cmd, *(hold_xy or (x_m, y_m)), frame, fence, cfg)
    return hold_setpoint(*hold, target_altitude(cmd, cfg), heading_deg, fence)

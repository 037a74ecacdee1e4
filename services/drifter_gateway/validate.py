"""Validation of decoded AIS position reports into DrifterFix messages (pure: no I/O).

Time of a fix: AIS position reports carry only the UTC second of the fix (0-59). The
gateway takes its receive time mapped to mission time (its MissionClock, shared with the
simulator through VALUN_CLOCK; UTC in the field) and moves it back to the latest instant
with that UTC second, allowing ``future_s`` of clock skew: a report is taken as
``age = receive - fix`` in [-future_s, 60 - future_s) seconds old. Reports without the
second field get the receive time. Reports older than ``stale_s`` are rejected as stale;
a delay near a minute or more can not be seen from the second field (it aliases).

Checks, in order (the first failing one is the reason):
``no_position`` (lat/lon not available), ``outside_domain`` (beyond the domain box plus
``margin_m``), ``duplicate`` (same MMSI and payload within ``duplicate_window_s``),
``stale``, ``out_of_order`` (not newer than the drifter's last accepted fix),
``implausible_speed`` (reported SOG, or the speed implied by the jump from the last
accepted fix beyond ``jump_tolerance_m`` of GPS noise, above ``max_speed_mps``) and
``implausible_jump`` (the same, when the jump is also over ``max_jump_m``). A drifter
whose first fix was the wild one recovers: two consecutive consistent rejected positions
start a new track.

Velocity: ``ve/vn_mps`` from the reported SOG/COG; ``ve/vn_track_mps`` from the
displacement since the last accepted fix at least ``track_baseline_s`` earlier (the
previous fix if none is that old): with 3 m GPS noise, successive 10 s fixes alone would
give +-0.4 m/s of noise on a 0.1 m/s current.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, fields
from typing import Any

from shared.config import GatewayConfig, parse_section
from shared.geo import KNOT_MPS, course_speed_to_enu
from shared.messages import DrifterFix

from services.drifter_gateway.nmea import AisReport


@dataclass(frozen=True, kw_only=True)
class ValidationConfig(GatewayConfig):
    """The gateway's checks: the scenario's [gateway] section (declared, with units and
    ranges, in shared.config.GatewayConfig) with command-line overrides."""

    @classmethod
    def from_scenario(cls, scenario, **overrides: Any) -> "ValidationConfig":
        kw = {f.name: getattr(scenario.gateway, f.name) for f in fields(GatewayConfig)}
        kw.update({k: float(v) for k, v in overrides.items() if v is not None})
        return cls(**kw)

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None, **overrides: Any) -> "ValidationConfig":
        """From a plain table (tests, benches), checked against the declaration."""
        base = parse_section(GatewayConfig, d, "[gateway]")
        kw = {f.name: getattr(base, f.name) for f in fields(GatewayConfig)}
        kw.update({k: float(v) for k, v in overrides.items() if v is not None})
        return cls(**kw)


def report_time(second: int | None, t_rx_s: float, future_s: float = 5.0) -> float:
    """Mission time of a fix from its UTC second and the receive time (see module doc)."""
    if second is None:
        return float(t_rx_s)
    base = math.floor(t_rx_s + future_s)
    return float(base - ((base - second) % 60))


@dataclass
class _Track:
    last: tuple[float, float, float] | None = None          # (t, x, y) of the last accepted fix
    history: deque = field(default_factory=lambda: deque(maxlen=64))
    candidate: tuple[float, float, float] | None = None     # last position rejected for a jump
    payloads: dict[str, float] = field(default_factory=dict)  # payload -> receive time


@dataclass(frozen=True)
class DrifterIdentity:
    drifter_id: int
    role: str


class Validator:
    """Per-drifter validation state of a gateway."""

    def __init__(self, scenario, config: ValidationConfig | None = None) -> None:
        self.scenario = scenario
        self.config = config or ValidationConfig()
        self.frame = scenario.frame
        x0, y0, x1, y1 = scenario.domain.box_m.bounds
        m = self.config.margin_m
        self.box_m = (x0 - m, y0 - m, x1 + m, y1 + m)
        self._tracks: dict[int, _Track] = {}

    def identity(self, mmsi: int, t_s: float) -> DrifterIdentity:
        """Drifter id and role from the scenario's MMSI table (the deployment in the water
        at t_s first); an unknown MMSI keeps its MMSI as id, role "unknown"."""
        deps = list(self.scenario.drifter_deployments)
        live = self.scenario.drifters_at(t_s)
        if live is not None:
            deps.insert(0, live)
        for dep in deps:
            for d in dep.drifters:
                if d.mmsi == mmsi:
                    return DrifterIdentity(d.id, d.role)
        return DrifterIdentity(int(mmsi), "unknown")

    def check(self, rep: AisReport, t_rx_s: float, wall_s: float = 0.0) -> tuple[DrifterFix | None, str]:
        """A fix, or None and the reason. ``t_rx_s``: receive time in mission time."""
        c = self.config
        if not (math.isfinite(rep.lat) and math.isfinite(rep.lon)):
            return None, "no_position"
        x, y = self.frame.to_enu(rep.lat, rep.lon)
        if not (math.isfinite(x) and math.isfinite(y)):
            return None, "no_position"
        bx0, by0, bx1, by1 = self.box_m
        if not (bx0 <= x <= bx1 and by0 <= y <= by1):
            return None, "outside_domain"
        tr = self._tracks.setdefault(rep.mmsi, _Track())
        seen = tr.payloads.get(rep.payload)
        if seen is not None and abs(t_rx_s - seen) <= c.duplicate_window_s:
            return None, "duplicate"
        tr.payloads[rep.payload] = t_rx_s
        if len(tr.payloads) > 256:  # forget payloads older than the window
            tr.payloads = {p: t for p, t in tr.payloads.items() if t_rx_s - t <= c.duplicate_window_s}
        t = report_time(rep.second, t_rx_s, c.future_s)
        if t_rx_s - t > c.stale_s:
            return None, "stale"
        if tr.last is not None and t <= tr.last[0]:
            return None, "out_of_order"
        sog = rep.sog_kn * KNOT_MPS if math.isfinite(rep.sog_kn) else math.nan
        if math.isfinite(sog) and sog > c.max_speed_mps:
            return None, "implausible_speed"
        if tr.last is not None:
            reason = self._motion_reason(tr.last, t, x, y)
            if reason:
                # a consistent pair of rejected positions means the old anchor was the bad one
                if tr.candidate is not None and t > tr.candidate[0] and not self._motion_reason(tr.candidate, t, x, y):
                    tr.history.clear()
                    tr.last = None
                else:
                    tr.candidate = (t, x, y)
                    return None, reason
        tr.candidate = None
        ve_t = vn_t = math.nan
        if tr.history:
            base = tr.history[-1]
            for h in reversed(tr.history):
                base = h
                if t - h[0] >= c.track_baseline_s:
                    break
            dt = t - base[0]
            if dt > 0:
                ve_t, vn_t = (x - base[1]) / dt, (y - base[2]) / dt
        tr.last = (t, x, y)
        tr.history.append(tr.last)
        cog = rep.cog_deg
        ve, vn = course_speed_to_enu(cog, sog) if math.isfinite(sog) and math.isfinite(cog) else (math.nan, math.nan)
        if math.isfinite(sog) and sog == 0.0:
            ve, vn = 0.0, 0.0  # a beacon at rest may report COG "not available"
        ident = self.identity(rep.mmsi, t)
        return DrifterFix(
            drifter_id=ident.drifter_id, mmsi=rep.mmsi, t_s=t, lat=rep.lat, lon=rep.lon, x_m=float(x), y_m=float(y),
            sog_mps=sog, cog_deg=cog, ve_mps=ve, vn_mps=vn, ve_track_mps=ve_t, vn_track_mps=vn_t,
            role=ident.role, msg_type=rep.msg_type, received_wall_s=wall_s,
        ), ""

    def _motion_reason(self, last: tuple[float, float, float], t: float, x: float, y: float) -> str:
        c = self.config
        dt = t - last[0]
        dist = math.hypot(x - last[1], y - last[2])
        excess = max(0.0, dist - c.jump_tolerance_m)
        if excess > c.max_speed_mps * max(dt, 1e-9):
            return "implausible_jump" if dist > c.max_jump_m else "implausible_speed"
        return ""

    def last_fixes(self) -> dict[int, tuple[float, float, float]]:
        """MMSI -> (t, x, y) of the last accepted fix."""
        return {m: tr.last for m, tr in self._tracks.items() if tr.last is not None}

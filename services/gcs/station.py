"""The ground control station's mission state (core, no I/O): messages in, messages out.

``Station`` owns the m field, the sensor, the HEDAC controller and what it knows of each
UAV. The service (services.gcs.service) feeds it FlowField / UavTelemetry / ImageCapture /
OperatorAction messages and calls ``control_step(t_s)`` every control period; the
station returns the UavCommand of every active UAV. Times are mission time (UTC Unix s),
positions ENU metres (lat/lon only at the message boundary).

- m lives on a lattice of control-period times (services.gcs.timeline): every flow and
  capture goes in at its own mission time, however late it arrives, so m does not depend
  on radio delays or outages; ``field`` is m at the last lattice time reached.
- Flow: a FlowField on any GridSpec is interpolated to the m grid. D is the message's
  per-cell D_field_m2s (the flow fit's ensemble and drift error, services/flow_fit/
  uncertainty.py) when present, else its D_m2s, else estimated from its S_m (shared.drift).
- Leeway: the search object's drift relative to the water that the GCS believes (its
  declared category's leeway x the wind estimate, shared.leeway), a timed input like a
  flow (``on_leeway``): from its time on m moves with current + leeway and D gains the
  leeway's uncertainty term. ``StationConfig.leeway_mps`` is the value before the first
  one (default none). The GCS is never told the truth windage.
  It drives m from its t_valid_s on. If no newer flow arrives, the last one is kept and
  D grows with the time since it became valid beyond one T_u:
  D(t) = D * p ((t - t_valid) / T_u)^(p - 1), capped at D_max (shared.drift.diffusion_growth:
  <r^2> = 4 D T_u ((t - t_valid) / T_u)^p; p is the message's D_growth_exponent, measured
  by the flow fit from its drifters' drift errors at T_u and at flow.growth_lag_s, 2
  (ballistic: a steady field's persisting velocity error) until measured; a value
  outside shared.drift.GROWTH_EXPONENT_RANGE is logged, counted and replaced by 2). A new
  field every T_u does not reset m's spread: D is the larger of that and the same law in
  m's age since its release (the deployment time) with the message's D_sequence_exponent
  p_seq (shared.drift.diffusion_factor; the flow fit measures it from the leave-one-drifter-out
  errors of the fields it published, summed along the drifters' paths; 1, no such growth, in
  a message that does not carry it).
- Captures: de-duplicated by capture_id; a failed one changes nothing; the footprint is
  the message's footprint_latlon when it has 4 corners, else the camera model at the
  capture pose; it is applied at the first lattice time at or after its t_s.
- Patterns (lawnmower, expanding_square, adaptive: services.gcs.baselines): laid at
  the search start over the probability area with the datum drift of the latest flow +
  leeway, the drift updated at the first control step that sees a newer flow, the
  adaptive one re-laid every T_u and when a camera is found failing.
- A failing camera (fewer than half of a UAV's last 20 captures succeeded, from the
  ImageCapture success flags): under HEDAC the UAV is sent home (it could not search the
  mass it flies to and would hold the working UAVs off it); the adaptive pattern re-lays
  its strips over the working UAVs.
- UAVs: known from telemetry; ``lost`` when their agent's liveliness goes away (their
  footprints stay applied and the others keep searching); sent home on low endurance or
  by the operator.
"""
from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass

import numpy as np
import shapely

from services.gcs.baselines import PATTERNS, PatternController, datum_drift
from services.gcs.field import ProbabilityField, face_velocities, initial_uniform_disc, resample_cells, resample_flow
from services.gcs.hedac import GuidanceConfig, HedacController, HedacPotential, UavState, clearance_guard, m_centroid
from services.gcs.sensing import Sensor, capture_footprint
from services.gcs.timeline import CaptureEvent, FieldTimeline, FlowEpoch, LeewayEpoch
from shared.drift import BALLISTIC_EXPONENT, DIFFUSIVE_EXPONENT, GROWTH_EXPONENT_RANGE, diffusion_from_scenario
from shared.domain import SeaGrid
from shared.geo import valid_latlon
from shared.messages import (ActionAck, FieldSnapshot, FlowField, GridSpec, ImageCapture, OperatorAction, UavCommand,
                             UavTelemetry)
from shared.scenario import Scenario
from shared.messages import FlightMode, FlowStatus, OperatorVerb, UavMode

log = logging.getLogger("valun.gcs")


def _area(corners: np.ndarray) -> float:
    x, y = corners[:, 0], corners[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def modelled_recall(scenario: Scenario, override: float | None = None) -> float:
    """The recall r the sensing model assumes: ``override`` (the operator's, e.g. for
    real imagery), else the shipped detector's measured recall for the images flown
    (services.detector.recall.sensing_recall), else ``detector.recall``."""
    if override is not None:
        return float(override)
    try:
        from services.detector.recall import sensing_recall
    except ImportError:
        return float(scenario.detector.recall_override or scenario.detector.recall)
    return float(sensing_recall(scenario).r)


STRATEGIES = ("hedac",) + PATTERNS


def snapshot_blocks(m: np.ndarray, grid: SeaGrid, min_factor: int = 4,
                    max_cells: int = 40_000) -> tuple[GridSpec, np.ndarray]:
    """m [ny, nx] summed over k x k-cell blocks, float32 (probability per block), and the
    blocks' grid. k is ``min_factor`` or, on a larger grid, the least k that keeps the
    snapshot within ``max_cells`` blocks: a snapshot's size (what the bus carries every
    second to the web map and the recorder) stays about 160 kB whatever the area
    (Valun Bay's 400 x 355 cells: k 4, 8.9 k blocks; 1 M cells: k 6; 2 M: k 8)."""
    g = grid
    k = max(1, int(min_factor), math.ceil(math.sqrt(g.ny * g.nx / max(1, int(max_cells)))))
    ny, nx = -(-g.ny // k), -(-g.nx // k)
    pad = np.zeros((ny * k, nx * k))
    pad[:g.ny, :g.nx] = m
    coarse = pad.reshape(ny, k, nx, k).sum(axis=(1, 3)).astype(np.float32)
    return GridSpec(g.x0_m, g.y0_m, g.cell_m * k, nx, ny), coarse


@dataclass
class StationConfig:
    mission_id: int = 1
    strategy: str = "hedac"
    leeway_mps: tuple[float, float] = (0.0, 0.0)
    snapshot_factor: int = 4          # snapshot cells are at least this many m-grid cells wide
    snapshot_max_cells: int = 40_000  # ... and wider where needed to keep a snapshot this small
    telemetry_timeout_s: float = 30.0  # mission seconds without telemetry: not commanded
    sensing_model: str | None = None
    recall: float | None = None        # the sensing model's r; None: modelled_recall(scenario)
    # HEDAC: a UAV whose camera is failing (fewer than half of its last 20 captures
    # succeeded) is sent home instead of flying on the mass it cannot search (it would
    # hold the working UAVs off it); False: it keeps searching
    return_failed_cameras: bool = True
    camera_window: int = 20


class Station:
    def __init__(self, scenario: Scenario, cfg: StationConfig, potential: HedacPotential | None = None) -> None:
        if cfg.strategy not in STRATEGIES:
            raise ValueError(f"unknown strategy {cfg.strategy!r}: {' | '.join(STRATEGIES)}")
        self.scenario, self.cfg = scenario, cfg
        self.grid = scenario.grid
        self.mission = scenario.mission(cfg.mission_id)
        self.deployment = scenario.deployment(self.mission.deployment)
        self.T_u = float(scenario.flow.T_u_s)
        self.D_max = float(scenario.flow.D_max_m2s)
        self.potential = potential or HedacPotential(self.grid, float(scenario.hedac.alpha),
                                                     float(scenario.hedac.beta), solver=scenario.hedac.potential_solver,
                                                     coarsen=scenario.hedac.potential_coarsen)
        self.guidance = GuidanceConfig.from_scenario(scenario)
        self.controller = HedacController(self.potential, self.guidance)
        # the IAMSAR baselines fly through the same station (sensing, battery, commands)
        self.pattern = (None if cfg.strategy == "hedac" else
                        PatternController(cfg.strategy, self.grid, scenario.camera.footprint_w_m,
                                          float(scenario.hedac.control_dt_s), relay_s=self.T_u))
        self.recall = modelled_recall(scenario, cfg.recall)
        self.sensor = Sensor(self.grid, self.recall, cfg.sensing_model or str(scenario.hedac.sensing))
        cx, cy = scenario.frame.to_enu(self.deployment.center.lat, self.deployment.center.lon)
        self.counters: Counter[str] = Counter()
        fld = ProbabilityField(self.grid, initial_uniform_disc(self.grid, cx, cy, self.deployment.radius_m),
                               t_s=self.deployment.time_s)
        D_min = float(scenario.flow.D_min_m2s)
        fld.set_diffusion(D_min)
        self.flow_cells: tuple[float, int, np.ndarray, np.ndarray] | None = None  # newest flow, cell-centred
        self.pattern_flow: tuple[float, int] | None = None    # the flow the pattern's drift came from
        self.timeline = self._timeline(fld, None, -1, D_min, "none yet", self._leeway_epoch(None, *cfg.leeway_mps))
        self.applied: set[str] = set()
        self.flows_seen: set[tuple[float, int]] = set()   # (t_valid_s, window) taken
        self.uavs: dict[int, UavState] = {}
        self.last_telemetry_s: dict[int, float] = {}
        self.lost: set[int] = set()
        self.sent_home: set[int] = set()
        self.paused = False
        self.seq = 0
        self.last_u: np.ndarray | None = None
        self.capture_outcomes: dict[int, list[bool]] = {}   # recent capture success per UAV

    def _timeline(self, fld: ProbabilityField, t_valid_s: float | None, window: int, D_base_m2s: float,
                  detail: str, leeway: LeewayEpoch, growth_exponent: float = BALLISTIC_EXPONENT,
                  sequence_exponent: float = DIFFUSIVE_EXPONENT) -> FieldTimeline:
        """m on the mission-time lattice of the control period, anchored at the deployment
        (the time m's probability was released: D grows with m's age since then)."""
        uf, vf = fld.faces()
        start = FlowEpoch(0, t_valid_s, window, D_base_m2s, uf, vf, detail, growth_exponent, sequence_exponent)
        return FieldTimeline(fld, self.sensor, self.deployment.time_s, self.guidance.control_dt_s, start,
                             T_u_s=self.T_u, D_max_m2s=self.D_max, counters=self.counters,
                             horizon_s=float(self.scenario.hedac.replay_horizon_s), leeway=leeway,
                             release_s=self.deployment.time_s)

    def _leeway_epoch(self, t_valid_s: float | None, east_mps: float, north_mps: float, D_add_m2s: float = 0.0,
                      detail: str = "", k_from: int = 0) -> LeewayEpoch:
        sea = self.grid.sea
        uf, vf = face_velocities(self.grid, np.where(sea, float(east_mps), 0.0), np.where(sea, float(north_mps), 0.0))
        return LeewayEpoch(k_from, t_valid_s, float(east_mps), float(north_mps), float(D_add_m2s), uf, vf, detail)

    @property
    def field(self) -> ProbabilityField:
        """m now, with every flow and capture received so far at its own mission time."""
        return self.timeline.field

    @property
    def latest_flow(self) -> FlowEpoch:
        return self.timeline.flows[-1]

    @property
    def D_base(self) -> float:
        return self.latest_flow.D_base_m2s

    @property
    def flow_detail(self) -> str:
        return self.latest_flow.detail

    # --- inputs -------------------------------------------------------------------------
    def on_flow(self, msg: FlowField) -> bool:
        """Swap in a new flow estimate; False (and counted) when unusable."""
        if msg.status not in (FlowStatus.OK, FlowStatus.STALE):
            self.counters["flow_not_ok"] += 1
            log.warning("flow field status %s (%s): keeping the last flow", msg.status, msg.detail)
            return False
        g = msg.grid
        u, v = np.asarray(msg.u_mps), np.asarray(msg.v_mps)
        if u.shape != (g.ny, g.nx) or v.shape != (g.ny, g.nx) or g.cell_m <= 0:
            self.counters["bad_flow"] += 1
            log.error("flow field arrays %s/%s do not match its grid %dx%d", u.shape, v.shape, g.ny, g.nx)
            return False
        if not (np.isfinite(u).all() and np.isfinite(v).all()):
            u, v = np.nan_to_num(u), np.nan_to_num(v)
            self.counters["flow_nan_zeroed"] += 1
        if (g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny) == (self.grid.x0_m, self.grid.y0_m, self.grid.cell_m,
                                                          self.grid.nx, self.grid.ny):
            uu, vv = np.where(self.grid.sea, u, 0.0), np.where(self.grid.sea, v, 0.0)
        else:
            uu, vv = resample_flow(self.grid, g.x0_m, g.y0_m, g.cell_m, u, v)
        if not math.isfinite(msg.t_valid_s):
            self.counters["bad_flow"] += 1
            log.error("flow field without a valid time (%r)", msg.t_valid_s)
            return False
        uu, vv = np.where(self.grid.sea, uu, 0.0), np.where(self.grid.sea, vv, 0.0)
        uf, vf = face_velocities(self.grid, uu, vv)
        Dc = np.asarray(msg.D_field_m2s, float)
        if Dc.shape == u.shape and np.isfinite(Dc).all() and (Dc >= 0).all():   # per-cell D of the flow fit
            D_base = np.minimum(resample_cells(self.grid, g.x0_m, g.y0_m, g.cell_m, Dc), self.D_max)
        elif math.isfinite(msg.D_m2s) and msg.D_m2s >= 0:
            D_base = float(min(msg.D_m2s, self.D_max))
        elif math.isfinite(msg.S_m):
            D_base = diffusion_from_scenario(self.scenario, msg.S_m, self.T_u)
        else:
            D_base = self.D_base
        # in force from its own time: a fit that arrives late rewrites m since then
        self.flows_seen.add(self.flow_identity(msg))
        ident = self.flow_identity(msg)
        if self.flow_cells is None or ident > self.flow_cells[:2]:
            self.flow_cells = (ident[0], ident[1], uu, vv)
        p = float(msg.D_growth_exponent)
        lo, hi = GROWTH_EXPONENT_RANGE
        if not (math.isfinite(p) and lo <= p <= hi):
            self.counters["flow_bad_growth_exponent"] += 1
            log.error("flow field growth exponent %r outside %s..%s: ballistic (%s) instead", p, lo, hi,
                      BALLISTIC_EXPONENT)
            p = BALLISTIC_EXPONENT
        p_seq = float(msg.D_sequence_exponent)
        if not (math.isfinite(p_seq) and lo <= p_seq <= hi):
            self.counters["flow_bad_sequence_exponent"] += 1
            log.error("flow field sequence exponent %r outside %s..%s: ballistic (%s) instead", p_seq, lo, hi,
                      BALLISTIC_EXPONENT)
            p_seq = BALLISTIC_EXPONENT
        self.timeline.add_flow(float(msg.t_valid_s), int(msg.window), D_base, uf, vf,
                               f"{msg.status} window {msg.window}", p, p_seq)
        self.counters["flows"] += 1
        return True

    @staticmethod
    def flow_identity(msg: FlowField) -> tuple[float, int]:
        return (float(msg.t_valid_s), int(msg.window))

    def on_leeway(self, t_valid_s: float, east_mps: float, north_mps: float, D_add_m2s: float = 0.0,
                  detail: str = "") -> bool:
        """The leeway (ENU m/s relative to the water) and the diffusion its uncertainty adds
        (m^2/s), in force from t_valid_s (a late one replays m); False (counted) when unusable."""
        vals = (t_valid_s, east_mps, north_mps, D_add_m2s)
        if not all(isinstance(x, (int, float)) and math.isfinite(x) for x in vals) or D_add_m2s < 0 \
                or math.hypot(east_mps, north_mps) > 5.0:
            self.counters["bad_leeway"] += 1
            log.error("leeway (%r, %r) m/s, D_add %r m^2/s at %r refused", east_mps, north_mps, D_add_m2s, t_valid_s)
            return False
        e = self._leeway_epoch(float(t_valid_s), east_mps, north_mps, D_add_m2s, detail)
        self.timeline.add_leeway(e.t_valid_s, e.east_mps, e.north_mps, e.D_add_m2s, e.uf_mps, e.vf_mps, detail)
        self.counters["leeways"] += 1
        return True

    def leeway_now(self, t_s: float) -> tuple[float, float]:
        lw = self.timeline.leeway_at(self.timeline.index_at(t_s))
        return (lw.east_mps, lw.north_mps)

    def drift_cells(self, t_s: float) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The newest flow estimate plus the leeway in force at t_s, cell-centred (m/s)."""
        if self.flow_cells is None:
            return None, None
        le, ln = self.leeway_now(t_s)
        sea = self.grid.sea
        return np.where(sea, self.flow_cells[2] + le, 0.0), np.where(sea, self.flow_cells[3] + ln, 0.0)

    def on_telemetry(self, msg: UavTelemetry) -> bool:
        if msg.uav_id not in self.mission.uavs:
            self.counters["telemetry_unknown_uav"] += 1
            return False
        if not valid_latlon(msg.lat, msg.lon) or not math.isfinite(msg.heading_deg):
            self.counters["bad_telemetry"] += 1
            log.warning("UAV %s telemetry with an impossible pose (%s, %s, %s)", msg.uav_id, msg.lat, msg.lon,
                        msg.heading_deg)
            return False
        x, y = self.scenario.frame.to_enu(msg.lat, msg.lon)
        uav = self.uavs.get(msg.uav_id)
        spec = self.scenario.uav(msg.uav_id)
        if uav is None:
            hx, hy = self.scenario.frame.to_enu(spec.launch.lat, spec.launch.lon)
            uav = UavState(msg.uav_id, x, y, msg.heading_deg, spec.speed_mps, spec.altitude_m, hx, hy,
                           spec.endurance_s, spec.reserve_s)
            self.uavs[msg.uav_id] = uav
        uav.x_m, uav.y_m, uav.heading_deg = x, y, float(msg.heading_deg) % 360.0
        # an agent that cannot estimate the time left sends 0: then use the charge
        if math.isfinite(msg.battery_remaining_s) and msg.battery_remaining_s > 0:
            uav.endurance_left_s = float(msg.battery_remaining_s)
        elif math.isfinite(msg.battery_frac) and 0 <= msg.battery_frac <= 1:
            uav.endurance_left_s = float(msg.battery_frac) * spec.endurance_s
        # the agent's own safety rules (battery, failsafe, operator) win: follow its state
        agent_state = (msg.state or "").upper()
        if agent_state == "RETURN" or msg.mode.upper() == FlightMode.RTL:
            if uav.mode in (UavMode.SEARCH, UavMode.HOLD):
                uav.mode = "return"
        elif agent_state == "LANDED" and uav.mode == UavMode.RETURN:
            uav.mode = "landed"
        self.last_telemetry_s[msg.uav_id] = float(msg.t_s)
        self.counters["telemetry"] += 1
        return True

    def footprint_m(self, cap: ImageCapture) -> np.ndarray | None:
        fp = np.asarray(cap.footprint_latlon, float)
        if fp.shape == (4, 2) and np.isfinite(fp).all():
            x, y = self.scenario.frame.to_enu(fp[:, 0], fp[:, 1])
            return np.stack([x, y], axis=1)
        if not valid_latlon(cap.lat, cap.lon) or not math.isfinite(cap.alt_m) or cap.alt_m <= 0:
            return None
        x, y = self.scenario.frame.to_enu(cap.lat, cap.lon)
        cam = self.scenario.camera
        try:
            corners = capture_footprint(cam, x, y, cap.alt_m, cap.heading_deg, cap.q_wxyz)
        except (ValueError, ZeroDivisionError, FloatingPointError):
            corners = None
        nominal = cam.footprint_w_m * cam.footprint_h_m * (cap.alt_m / cam.nominal_altitude_m) ** 2
        if corners is None or not np.isfinite(corners).all() or _area(corners) > 4 * nominal:
            # an attitude that does not look down at the sea (or a bad quaternion): the
            # camera is gimballed nadir, so fall back to the nadir footprint at the heading
            self.counters["capture_attitude_fallback"] += 1
            corners = capture_footprint(cam, x, y, cap.alt_m, cap.heading_deg, None)
        return corners

    def on_capture(self, cap: ImageCapture) -> bool:
        """Take a capture once; True when its footprint goes into m (at its own time)."""
        if cap.capture_id in self.applied:
            self.counters["captures_duplicate"] += 1
            return False
        h = self.capture_outcomes.setdefault(cap.uav_id, [])
        h.append(bool(cap.success))
        del h[:-self.cfg.camera_window]
        if self.pattern is not None:
            self.pattern.note_capture(cap.uav_id, bool(cap.success))
        if not cap.success:
            self.applied.add(cap.capture_id)
            self.counters["captures_failed"] += 1
            return False
        corners = self.footprint_m(cap)
        if corners is None:
            self.counters["bad_capture"] += 1
            log.warning("capture %s has no usable footprint or pose", cap.capture_id)
            return False
        if not math.isfinite(cap.t_s):
            self.counters["bad_capture"] += 1
            log.warning("capture %s has no valid time", cap.capture_id)
            return False
        # applied at its own mission time, however late it came (services.gcs.timeline)
        self.timeline.add_capture(float(cap.t_s), cap.capture_id, cap.uav_id, corners)
        self.applied.add(cap.capture_id)
        self.counters["captures_applied"] += 1
        if cap.late:
            self.counters["captures_late"] += 1
        return True

    def on_alive(self, uav_id: int, alive: bool) -> None:
        if alive:
            # an agent (re)declared: a lost UAV is back (telemetry alone does not revive
            # it: a stale journal replay must not resurrect a UAV that is gone)
            self.lost.discard(uav_id)
            if uav_id in self.uavs and self.uavs[uav_id].mode == UavMode.LOST:
                self.uavs[uav_id].mode = "search"
            return
        self.lost.add(uav_id)
        if uav_id in self.uavs:
            self.uavs[uav_id].mode = "lost"
        self.counters["uav_lost"] += 1
        log.warning("UAV %s lost (agent liveliness gone): its footprints stay, the others keep searching", uav_id)

    def on_action(self, act: OperatorAction, t_s: float) -> ActionAck:
        ok, detail = True, ""
        if act.action == OperatorVerb.SEND_HOME:
            try:
                uid = int(act.target)
            except ValueError:
                uid = -1
            if uid not in self.mission.uavs:
                ok, detail = False, f"unknown UAV {act.target!r}"
            else:
                self.sent_home.add(uid)
                if uid in self.uavs and self.uavs[uid].mode in (UavMode.SEARCH, UavMode.HOLD):
                    self.uavs[uid].mode = "return"
                detail = f"UAV {uid} returning"
        elif act.action == OperatorVerb.PAUSE:
            self.paused = True
            detail = "search paused: UAVs hold"
        elif act.action == OperatorVerb.RESUME:
            self.paused = False
            detail = "search resumed"
        else:
            ok, detail = False, f"gcs does not handle {act.action!r}"
        self.counters["actions_ok" if ok else "actions_refused"] += 1
        return ActionAck(act.action_id, ok, "gcs", detail, t_s)

    # --- evolution and control ------------------------------------------------------------
    def effective_D(self, t_s: float) -> float:
        """D (m^2/s) at t_s from the flow in force then, grown with its age beyond T_u."""
        return self.timeline.D_at(t_s)

    def advance(self, t_s: float) -> int:
        """Evolve m to the last control-lattice time <= t_s (never backwards); returns the
        sub-steps taken."""
        return self.timeline.advance(t_s)

    def camera_failing(self, uav_id: int) -> bool:
        """Most of the UAV's last ``camera_window`` captures failed (a full window seen)."""
        h = self.capture_outcomes.get(uav_id, [])
        return len(h) >= self.cfg.camera_window and sum(h) < 0.5 * len(h)

    def active_uavs(self, t_s: float) -> list[UavState]:
        out = []
        for uid, uav in self.uavs.items():
            if uid in self.lost or uav.mode in (UavMode.LOST, UavMode.LANDED):
                continue
            if t_s - self.last_telemetry_s.get(uid, -math.inf) > self.cfg.telemetry_timeout_s:
                continue
            out.append(uav)
        return out

    def control_step(self, t_s: float) -> list[UavCommand]:
        """Advance m, solve the potential, and command every active UAV."""
        self.advance(t_s)
        if t_s < self.mission.start_s:
            # the drift period: m evolves, the UAVs wait on the ground for the search
            self.counters["steps_before_search"] += 1
            return []
        active = self.active_uavs(t_s)
        if t_s >= self.mission.end_s:
            for uav in active:
                if uav.mode in (UavMode.SEARCH, UavMode.HOLD):
                    uav.mode = "return"
        if self.pattern is not None:
            newest = None if self.flow_cells is None else self.flow_cells[:2]
            if self.pattern.due(active, t_s):
                m = self.field.m
                self.pattern.lay(m, active, t_s, datum_drift(m, self.grid, *self.drift_cells(t_s)))
                self.pattern_flow = newest
            elif self.pattern.follower is not None and newest != self.pattern_flow:
                self.pattern.update_drift(datum_drift(self.field.m, self.grid, *self.drift_cells(t_s)), t_s)
                self.pattern_flow = newest
            cmds = clearance_guard(active, self.pattern.commands(active, t_s, paused=self.paused), self.guidance,
                                   self.controller.max_turn_deg)
        else:
            if self.cfg.return_failed_cameras:
                for uav in active:
                    if uav.mode == "search" and self.camera_failing(uav.uav_id):
                        uav.mode = "return"
                        self.sent_home.add(uav.uav_id)
                        self.counters["camera_failed_sent_home"] += 1
                        log.warning("UAV %s: camera failing (%d of its last %d captures failed): sent home",
                                    uav.uav_id, len(self.capture_outcomes[uav.uav_id]) -
                                    sum(self.capture_outcomes[uav.uav_id]), self.cfg.camera_window)
            self.last_u = self.potential.solve(self.field.density())
            cmds = self.controller.commands(active, self.last_u, m_centroid(self.field.m, self.grid),
                                            paused=self.paused)
        out = []
        for c in cmds:
            self.seq += 1
            lat, lon = self.scenario.frame.to_latlon(c.waypoint_x_m, c.waypoint_y_m)
            out.append(UavCommand(c.uav_id, t_s, self.seq, c.action, c.course_deg, c.speed_mps, c.altitude_m, lat, lon))
        self.counters["steps"] += 1
        self.counters["commands"] += len(out)
        return out

    def snapshot(self, t_s: float) -> FieldSnapshot:
        """m summed over blocks of cells (probability per coarse cell): ``snapshot_blocks``."""
        g = self.grid
        spec, coarse = snapshot_blocks(self.field.m, g, self.cfg.snapshot_factor, self.cfg.snapshot_max_cells)
        n_targets = self.deployment.n_targets
        return FieldSnapshot(t_s, spec, coarse, self.field.eta,
                             self.field.mass_out, self.field.eta * n_targets, self.field.D_m2s,
                             self.counters["captures_applied"])

    # --- persistence ------------------------------------------------------------------
    def checkpoint_parts(self) -> tuple[ProbabilityField, dict, dict[str, np.ndarray]]:
        """What a checkpoint saves: m at the kept state ``hedac.checkpoint_lag_s`` back
        (the base), the meta with the flow epochs and captures since and the head's lattice
        index, and the epochs' face velocities as arrays. A restart replays from the base
        to the head, so an input up to that lag late still goes in at its own time."""
        tl = self.timeline
        base = tl.checkpoint_base(float(self.scenario.hedac.checkpoint_lag_s))
        fld, memory = tl.state_at(base)
        epochs, caps = tl.inputs_after(base)
        meta = self.meta()
        meta["timeline"] = {
            "base_k": base, "head_k": tl.k,
            "flows": [{"k_from": e.k_from, "t_valid_s": e.t_valid_s, "window": e.window,
                       "D_base_m2s": e.D_base_m2s if np.ndim(e.D_base_m2s) == 0 else None, "detail": e.detail,
                       "growth_exponent": e.growth_exponent, "sequence_exponent": e.sequence_exponent}
                      for e in epochs],
            "captures": [{"k": c.k, "t_s": c.t_s, "capture_id": c.capture_id, "uav_id": c.uav_id,
                          "corners_m": np.asarray(c.corners_m).tolist()} for c in caps],
            "pass_memory": {str(u): [shapely.to_wkb(p, hex=True) for p in polys] for u, polys in memory.items()},
            "leeways": [{"k_from": e.k_from, "t_valid_s": e.t_valid_s, "east_mps": e.east_mps,
                         "north_mps": e.north_mps, "D_add_m2s": e.D_add_m2s, "detail": e.detail}
                        for e in tl.leeways_after(base)],
            "flow_cells": None if self.flow_cells is None else list(self.flow_cells[:2]),
        }
        arrays: dict[str, np.ndarray] = {}
        if self.flow_cells is not None:
            arrays["flow_cells_u"], arrays["flow_cells_v"] = self.flow_cells[2], self.flow_cells[3]
        for n, e in enumerate(epochs[1:], 1):     # epoch 0's faces are the saved field's
            arrays[f"flow{n}_uf"], arrays[f"flow{n}_vf"] = e.uf_mps, e.vf_mps
        arrays.update({f"flow{n}_D": e.D_base_m2s for n, e in enumerate(epochs) if np.ndim(e.D_base_m2s)})
        return fld, meta, arrays

    def meta(self) -> dict:
        return {
            "mission_id": self.cfg.mission_id,
            "applied": sorted(self.applied),
            "flows_seen": sorted([t, w] for t, w in self.flows_seen),
            "uavs": {str(k): {"x_m": u.x_m, "y_m": u.y_m, "heading_deg": u.heading_deg, "mode": u.mode,
                              "endurance_left_s": u.endurance_left_s} for k, u in self.uavs.items()},
            "last_telemetry_s": {str(k): v for k, v in self.last_telemetry_s.items()},
            "lost": sorted(self.lost),
            "sent_home": sorted(self.sent_home),
            "paused": self.paused,
            "seq": self.seq,
            "counters": dict(self.counters),
        }

    def restore(self, fld: ProbabilityField, meta: dict, arrays: dict[str, np.ndarray] | None = None) -> None:
        """Take back a checkpoint (``checkpoint_parts``): the base state, the inputs since
        it, replayed to the head."""
        if int(meta.get("mission_id", self.cfg.mission_id)) != self.cfg.mission_id:
            raise ValueError(f"checkpoint is for mission {meta.get('mission_id')}, not {self.cfg.mission_id}")
        tlm = meta["timeline"]
        arrays = arrays or {}
        flows = tlm["flows"]
        memory = {int(u): [shapely.from_wkb(w) for w in ws] for u, ws in tlm.get("pass_memory", {}).items()}
        self.sensor.restore_pass_memory(memory)
        e0 = flows[0]
        D_of = (lambda n, e: np.asarray(arrays[f"flow{n}_D"], float) if e["D_base_m2s"] is None
                else float(e["D_base_m2s"]))
        lws = tlm.get("leeways") or [{"k_from": 0, "t_valid_s": None, "east_mps": self.cfg.leeway_mps[0],
                                      "north_mps": self.cfg.leeway_mps[1], "D_add_m2s": 0.0, "detail": "config"}]
        lw_epochs = [self._leeway_epoch(None if d["t_valid_s"] is None else float(d["t_valid_s"]), d["east_mps"],
                                        d["north_mps"], d["D_add_m2s"], str(d["detail"]), int(d["k_from"]))
                     for d in lws]
        self.timeline = self._timeline(fld, None if e0["t_valid_s"] is None else float(e0["t_valid_s"]),
                                       int(e0["window"]), D_of(0, e0), str(e0["detail"]), lw_epochs[0],
                                       float(e0.get("growth_exponent", BALLISTIC_EXPONENT)),
                                       float(e0.get("sequence_exponent", DIFFUSIVE_EXPONENT)))
        for e in lw_epochs[1:]:
            self.timeline.insert_leeway(e)
        fc = tlm.get("flow_cells")
        if fc is not None and "flow_cells_u" in arrays:
            self.flow_cells = (float(fc[0]), int(fc[1]), np.asarray(arrays["flow_cells_u"], float),
                               np.asarray(arrays["flow_cells_v"], float))
        for n, e in enumerate(flows[1:], 1):
            self.timeline.insert_flow(FlowEpoch(int(e["k_from"]), float(e["t_valid_s"]), int(e["window"]),
                                                D_of(n, e), np.asarray(arrays[f"flow{n}_uf"], float),
                                                np.asarray(arrays[f"flow{n}_vf"], float), str(e["detail"]),
                                                float(e.get("growth_exponent", BALLISTIC_EXPONENT)),
                                                float(e.get("sequence_exponent", DIFFUSIVE_EXPONENT))))
        for c in tlm["captures"]:
            self.timeline.insert_capture(CaptureEvent(int(c["k"]), float(c["t_s"]), str(c["capture_id"]),
                                                      int(c["uav_id"]), np.asarray(c["corners_m"], float)))
        self.timeline.advance(self.timeline.t_at(int(tlm["head_k"])))
        self.applied = set(meta.get("applied", []))
        self.flows_seen = {(float(t), int(w)) for t, w in meta.get("flows_seen", [])}
        for k, d in meta.get("uavs", {}).items():
            uid = int(k)
            spec = self.scenario.uav(uid)
            hx, hy = self.scenario.frame.to_enu(spec.launch.lat, spec.launch.lon)
            self.uavs[uid] = UavState(uid, d["x_m"], d["y_m"], d["heading_deg"], spec.speed_mps, spec.altitude_m,
                                      hx, hy, d["endurance_left_s"], spec.reserve_s, mode=d["mode"])
        self.last_telemetry_s = {int(k): float(v) for k, v in meta.get("last_telemetry_s", {}).items()}
        self.lost = set(int(x) for x in meta.get("lost", []))
        self.sent_home = set(int(x) for x in meta.get("sent_home", []))
        self.paused = bool(meta.get("paused", False))
        self.seq = int(meta.get("seq", 0))
        self.counters.update(meta.get("counters", {}))
        self.counters["restored"] += 1

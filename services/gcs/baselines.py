"""IAMSAR baseline search patterns (core, no I/O): parallel track and expanding square,
laid over the *probability area* of m (the densest cells holding ``area_fraction``, 95 %,
of its mass) and drift-compensated with the latest flow estimate. The live GCS
(services.gcs.station) and ``valun simulate`` (which runs that station) fly them through
``PatternController``; ``plan_pattern`` is the one function that lays them (``valun plan``
exports its timed waypoints as a mission file). Track spacing S is the footprint width
(across track) divided by ``coverage`` (IAMSAR coverage factor C = W / S; 1 by default).

- Parallel track (lawnmower): the area's minimum bounding rectangle in its principal
  axes; legs parallel to the long axis, S apart; with n UAVs the rectangle is split across
  track into n strips flown simultaneously. Each strip starts at its highest-probability
  end (the across-track end whose half of the strip holds more of m, by a factor 1.25;
  IAMSAR: "commence the search where the probability is highest"; between about equal
  halves the end nearer the UAV), at the along-track end nearer the UAV. Outer legs whose
  swath holds under a quarter of the mean swath's mass (an edge already searched, or the
  empty corners of the rectangle) are left out.
  At the end of the pattern it is flown again in reverse.
- Expanding square: from the datum (the m centroid), legs S, S, 2S, 2S, 3S, ... until the
  square covers the area; the k-th of n UAVs flies the pattern rotated by 90/n * k degrees
  (IAMSAR's multi-unit expanding square), then repeats it.
- Adaptive (``adaptive``): the parallel track re-laid every T_u over the then-current
  probability area with the then-latest flow, over the UAVs whose camera works (a UAV
  whose recent captures mostly fail is left out of the strips; the others cover for it).

Drift compensation (IAMSAR "datum drift"): the pattern is laid in a frame that moves with
the water: ``datum_drift`` is the m-weighted mean, over the probability area, of the
latest flow estimate plus the leeway the GCS believes; waypoint k is flown at
``wp_k + drift * (t - t_start)``. When a newer flow arrives the frame's drift is updated
from then on (``PatternController.update_drift``). Waypoints are ENU metres; the same
Dubins turn limit, speed, sensing and battery rules as HEDAC apply (``WaypointFollower``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.gcs.hedac import UavState, course_to, needs_return
from shared.domain import SeaGrid
from shared.messages import UavMode


PATTERNS = ("lawnmower", "expanding_square", "adaptive")


@dataclass
class Pattern:
    """A UAV's waypoint list in the (possibly drifting) pattern frame, ENU metres."""

    uav_id: int
    waypoints: np.ndarray        # [k, 2]
    t_start_s: float
    drift_mps: tuple[float, float] = (0.0, 0.0)
    repeat: bool = True

    def waypoint_at(self, k: int, t_s: float) -> np.ndarray:
        dt = t_s - self.t_start_s
        return self.waypoints[k] + np.array(self.drift_mps) * dt

    def timed(self, start_xy_m, speed_mps: float) -> list[tuple[float, float, float]]:
        """The waypoints on the ground as flown once from ``start_xy_m`` at ``speed_mps``:
        [(t_s, x_m, y_m)], each time the arrival (path length in the water frame / speed)
        and each position the pattern-frame waypoint drifted to that time."""
        out = []
        t = self.t_start_s
        p = np.asarray(start_xy_m, float)
        d = np.asarray(self.drift_mps, float)
        for k in range(len(self.waypoints)):
            # the water-frame distance from where the UAV is (in the water frame) to wp k
            here_w = p - d * (t - self.t_start_s)
            t += float(np.hypot(*(self.waypoints[k] - here_w))) / max(speed_mps, 0.1)
            p = self.waypoint_at(k, t)
            out.append((t, float(p[0]), float(p[1])))
        return out


def datum_drift(m: np.ndarray, grid: SeaGrid, u_mps: np.ndarray | None, v_mps: np.ndarray | None,
                area_fraction: float = 0.95) -> tuple[float, float]:
    """The drift of the datum (ENU m/s): the m-weighted mean of the cell-centred flow
    (current + leeway) over the probability area; (0, 0) without a flow."""
    from services.gcs.hedac import probability_area

    if u_mps is None or v_mps is None:
        return (0.0, 0.0)
    mask = probability_area(m, area_fraction)
    w = m[mask]
    if not mask.any() or w.sum() <= 0:
        return (0.0, 0.0)
    return (float((np.asarray(u_mps)[mask] * w).sum() / w.sum()), float((np.asarray(v_mps)[mask] * w).sum() / w.sum()))


def plan_pattern(strategy: str, grid: SeaGrid, m: np.ndarray, flow_u_mps: np.ndarray | None,
                 flow_v_mps: np.ndarray | None, uavs: list[tuple[int, float, float, float]], t_start_s: float,
                 spacing_m: float, area_fraction: float = 0.95) -> dict[int, list[tuple[float, float, float]]]:
    """The drift-compensated IAMSAR pattern of every UAV, as flown on the ground.

    strategy: ``lawnmower`` / ``adaptive`` (parallel track) or ``expanding_square``;
    grid, m: the m grid and the current m (or any non-negative weight of the probability
    area, e.g. a 0/1 mask) on it; flow_u/v_mps: the latest flow estimate, cell-centred on
    the grid, ENU m/s, leeway included (None: no drift compensation); uavs: (uav_id,
    x_m, y_m, speed_mps) with the UAV's position at t_start_s; spacing_m: the track
    spacing (the footprint width across track); t_start_s: UTC Unix s.
    Returns {uav_id: [(t_s, x_m, y_m), ...]} (ENU metres; one pass of the pattern)."""
    pats = lay_patterns(strategy, grid, m, [(u[0], u[1], u[2]) for u in uavs], t_start_s, spacing_m,
                        datum_drift(m, grid, flow_u_mps, flow_v_mps, area_fraction), area_fraction)
    speed = {u[0]: float(u[3]) for u in uavs}
    pos = {u[0]: (u[1], u[2]) for u in uavs}
    return {p.uav_id: p.timed(pos[p.uav_id], speed[p.uav_id]) for p in pats}


def lay_patterns(strategy: str, grid: SeaGrid, m: np.ndarray, uavs: list[tuple[int, float, float]],
                 t_start_s: float, spacing_m: float, drift_mps=(0.0, 0.0),
                 area_fraction: float = 0.95) -> list[Pattern]:
    """The patterns (pattern frame + drift) of ``plan_pattern``; uavs: (uav_id, x_m, y_m)."""
    if strategy not in PATTERNS:
        raise ValueError(f"unknown pattern {strategy!r}: {' | '.join(PATTERNS)}")
    ids = [u[0] for u in uavs]
    if strategy == "expanding_square":
        return expanding_square(m, grid, ids, spacing_m, t_start_s, drift_mps, area_fraction)
    return parallel_track(m, grid, [np.array([u[1], u[2]], float) for u in uavs], ids, spacing_m, t_start_s,
                          drift_mps, area_fraction)


def area_axes(m: np.ndarray, grid: SeaGrid, area_fraction: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centroid [2], principal axes [2, 2] rows = long then short, extents [2, 2]
    (min, max) along each axis) of the probability area of m."""
    from services.gcs.hedac import probability_area

    mask = probability_area(m, area_fraction)
    X, Y = grid.meshgrid()
    w = m[mask]
    pts = np.stack([X[mask], Y[mask]], axis=1)
    c = (pts * w[:, None]).sum(0) / w.sum()
    d = pts - c
    cov = (d * w[:, None]).T @ d / w.sum()
    evals, evecs = np.linalg.eigh(cov)
    axes = evecs[:, ::-1].T  # long axis first
    proj = d @ axes.T
    h = grid.cell_m / 2
    ext = np.stack([proj.min(0) - h, proj.max(0) + h], axis=1)
    return c, axes, ext


def parallel_track(m: np.ndarray, grid: SeaGrid, starts_xy: list[np.ndarray], uav_ids: list[int],
                   spacing_m: float, t_start_s: float, drift_mps=(0.0, 0.0),
                   area_fraction: float = 0.95, start_bias: float = 1.25,
                   trim_fraction: float = 0.25) -> list[Pattern]:
    """One parallel-track pattern per UAV over its strip of the probability area; a strip
    starts at its across-track half holding more than ``start_bias`` times the other's
    mass, else at the half nearer the UAV; outer legs whose swath holds less than
    ``trim_fraction`` of the mean swath's mass are left out."""
    c, axes, ext = area_axes(m, grid, area_fraction)
    (a0, a1), (b0, b1) = ext
    n = len(uav_ids)
    width = b1 - b0
    n_legs_total = max(1, int(math.ceil(width / spacing_m)))
    # the legs' across-track offsets, centred on the area (the swath n S >= width); at least
    # one leg per UAV, contiguous strips as even as the leg count allows
    n_legs = max(n_legs_total, n)
    offsets = 0.5 * (b0 + b1) + spacing_m * (np.arange(n_legs) - (n_legs - 1) / 2)
    # m's mass across track, to start each strip at its highest-probability end
    from services.gcs.hedac import probability_area

    mask = probability_area(m, area_fraction)
    X, Y = grid.meshgrid()
    cross = (np.stack([X[mask], Y[mask]], axis=1) - c) @ axes[1]
    wm = m[mask]
    # legs over an (already searched) empty edge of the rectangle are not flown: trim the
    # outer legs whose swath holds under a quarter of the mean swath's mass
    band = np.array([wm[np.abs(cross - b) <= spacing_m / 2].sum() for b in offsets])
    keep = np.flatnonzero(band >= trim_fraction * band.mean()) if band.sum() > 0 else np.arange(n_legs)
    if len(keep) >= n:
        offsets = offsets[keep[0]:keep[-1] + 1]
    strips = np.array_split(offsets, n)
    # UAVs sorted across track so that each flies the strip on its side
    order = np.argsort([float((np.asarray(p) - c) @ axes[1]) for p in starts_xy])
    uav_ids = [uav_ids[k] for k in order]
    starts_xy = [starts_xy[k] for k in order]
    out = []
    for k, (uid, start) in enumerate(zip(uav_ids, starts_xy)):
        offs = strips[k]
        if len(offs) > 1:
            mid = 0.5 * (offs[0] + offs[-1])
            lo = float(wm[(cross >= offs[0] - spacing_m / 2) & (cross < mid)].sum())
            hi = float(wm[(cross >= mid) & (cross <= offs[-1] + spacing_m / 2)].sum())
            near_hi = float((np.asarray(start) - c) @ axes[1]) > mid
            # the clearly more probable half first; between two about equal halves
            # (a uniform disc) the one nearer the UAV (no transit across the area)
            if hi > start_bias * lo or (near_hi and lo <= start_bias * hi):
                offs = offs[::-1]
        pts = []
        for leg, b in enumerate(offs):
            ends = (a0, a1) if leg % 2 == 0 else (a1, a0)
            for a in ends:
                pts.append(c + a * axes[0] + b * axes[1])
        pts = np.array(pts)
        # start at the strip corner nearest the UAV: the four ways of flying the strip
        flipped = pts.copy()
        for leg in range(len(offs)):
            flipped[2 * leg], flipped[2 * leg + 1] = pts[2 * leg + 1].copy(), pts[2 * leg].copy()
        # the first leg is the highest-probability one: fly it from its end nearer the UAV
        best = min((pts, flipped), key=lambda p: float(np.hypot(*(p[0] - np.asarray(start)))))
        out.append(Pattern(uid, best, t_start_s, tuple(drift_mps)))
    return out


def expanding_square(m: np.ndarray, grid: SeaGrid, uav_ids: list[int], spacing_m: float, t_start_s: float,
                     drift_mps=(0.0, 0.0), area_fraction: float = 0.95) -> list[Pattern]:
    """One expanding-square pattern per UAV from the m centroid (rotated per UAV)."""
    c, axes, ext = area_axes(m, grid, area_fraction)
    radius = float(np.abs(ext).max())
    n = len(uav_ids)
    out = []
    for k, uid in enumerate(uav_ids):
        rot = math.radians(90.0 / n * k)
        # legs north, east, south, west, ... (course 0, 90, 180, 270) lengths S, S, 2S, 2S, ...
        pts = [c.copy()]
        p = c.copy()
        leg = 0
        while True:
            length = spacing_m * (leg // 2 + 1)
            course = math.radians(90.0 * (leg % 4)) + rot
            p = p + length * np.array([math.sin(course), math.cos(course)])
            pts.append(p.copy())
            leg += 1
            if length / 2 > radius + spacing_m:
                break
        out.append(Pattern(uid, np.array(pts), t_start_s, tuple(drift_mps)))
    return out


@dataclass
class WaypointFollower:
    """Flies patterns: heading toward the current waypoint (Dubins turn limit applied by
    the caller), next waypoint when within ``accept_m`` or when it falls behind."""

    patterns: dict[int, Pattern]
    accept_m: float = 20.0
    index: dict[int, int] = field(default_factory=dict)
    reversed_: dict[int, bool] = field(default_factory=dict)

    def course(self, uav: UavState, t_s: float) -> float:
        pat = self.patterns[uav.uav_id]
        k = self.index.setdefault(uav.uav_id, 0)
        for _ in range(len(pat.waypoints) + 1):
            wp = pat.waypoint_at(k, t_s)
            d = wp - uav.xy
            if float(np.hypot(*d)) > self.accept_m:
                break
            k += 1
            if k >= len(pat.waypoints):
                if not pat.repeat:
                    k = len(pat.waypoints) - 1
                    break
                pat.waypoints = pat.waypoints[::-1].copy()
                k = 1 if len(pat.waypoints) > 1 else 0
        self.index[uav.uav_id] = k
        wp = pat.waypoint_at(k, t_s)
        return course_to(wp[0] - uav.x_m, wp[1] - uav.y_m)

    def next_waypoint(self, uav: UavState, t_s: float) -> np.ndarray:
        pat = self.patterns[uav.uav_id]
        return pat.waypoint_at(self.index.get(uav.uav_id, 0), t_s)


def pattern_needs_return(uav: UavState, dt_s: float) -> bool:
    return needs_return(uav, margin_s=dt_s)


class PatternController:
    """The GCS's IAMSAR patterns (live and in ``valun simulate``): the same command
    interface as HEDAC's controller (services.gcs.hedac.HedacController.commands), the
    pattern laid over the probability area the first time it is asked (at the search
    start) with the latest flow's datum drift, the drift updated when a newer flow comes,
    and (``adaptive``) re-laid every ``relay_s`` over the then-current area and whenever a
    UAV's camera is found failing. Track spacing: the footprint width; battery return and
    landing as for HEDAC."""

    def __init__(self, strategy: str, grid: SeaGrid, spacing_m: float, control_dt_s: float,
                 home_radius_m: float = 30.0, relay_s: float = 600.0, camera_window: int = 20,
                 camera_ok_fraction: float = 0.5, area_fraction: float = 0.95) -> None:
        if strategy not in PATTERNS:
            raise ValueError(f"unknown pattern {strategy!r}")
        self.strategy, self.grid, self.spacing_m = strategy, grid, spacing_m
        self.control_dt_s, self.home_radius_m = control_dt_s, home_radius_m
        self.relay_s, self.area_fraction = float(relay_s), float(area_fraction)
        self.camera_window, self.camera_ok_fraction = int(camera_window), float(camera_ok_fraction)
        self.follower: WaypointFollower | None = None
        self.drift_mps: tuple[float, float] = (0.0, 0.0)
        self.laid_at_s: float | None = None
        self.layouts = 0
        self.captures: dict[int, list[bool]] = {}     # recent capture outcomes per UAV
        self.failing: set[int] = set()                 # cameras the last lay covered for

    # --- what the GCS learns -----------------------------------------------------------
    def note_capture(self, uav_id: int, success: bool) -> None:
        h = self.captures.setdefault(uav_id, [])
        h.append(bool(success))
        del h[:-self.camera_window]

    def camera_failing(self, uav_id: int) -> bool:
        """Most of the UAV's last ``camera_window`` captures failed (a full window seen)."""
        h = self.captures.get(uav_id, [])
        return len(h) >= self.camera_window and sum(h) < self.camera_ok_fraction * len(h)

    def due(self, uavs: list[UavState], t_s: float) -> bool:
        """True when the pattern must be (re-)laid now."""
        if self.follower is None:
            return bool(uavs)
        if self.strategy != "adaptive" or not uavs:
            return False
        if t_s - self.laid_at_s >= self.relay_s - 1e-6:
            return True
        return {u.uav_id for u in uavs if self.camera_failing(u.uav_id)} != self.failing

    # --- planning ------------------------------------------------------------------------
    def lay(self, m: np.ndarray, uavs: list[UavState], t_s: float, drift_mps=None) -> None:
        """Lay the pattern over m's probability area now (drift: the datum's, m/s)."""
        if drift_mps is not None:
            self.drift_mps = (float(drift_mps[0]), float(drift_mps[1]))
        search = sorted((u for u in uavs if u.mode == "search"), key=lambda u: u.uav_id) or \
            sorted(uavs, key=lambda u: u.uav_id)
        failing = {u.uav_id for u in search if self.strategy == "adaptive" and self.camera_failing(u.uav_id)}
        working = [u for u in search if u.uav_id not in failing] or search
        pats = lay_patterns(self.strategy, self.grid, m, [(u.uav_id, u.x_m, u.y_m) for u in working], t_s,
                            self.spacing_m, self.drift_mps, self.area_fraction)
        for u in search:
            if u in working:
                continue
            # a failing camera still flies (its few good images count): the whole area,
            # from its other end
            (p,) = lay_patterns(self.strategy, self.grid, m, [(u.uav_id, u.x_m, u.y_m)], t_s, self.spacing_m,
                                self.drift_mps, self.area_fraction)
            p.waypoints = p.waypoints[::-1].copy()
            pats.append(p)
        old = self.follower.patterns if self.follower is not None else {}
        pats_by = {p.uav_id: p for p in pats}
        for uid, p in old.items():   # a UAV not searching now keeps its old pattern
            pats_by.setdefault(uid, p)
        self.follower = WaypointFollower(pats_by)
        self.laid_at_s, self.failing = float(t_s), failing
        self.layouts += 1

    def update_drift(self, drift_mps, t_s: float) -> None:
        """From t_s on the pattern frame drifts at ``drift_mps`` (a newer flow)."""
        d = (float(drift_mps[0]), float(drift_mps[1]))
        if self.follower is not None and d != self.drift_mps:
            for p in self.follower.patterns.values():
                p.waypoints = p.waypoints + np.array(p.drift_mps) * (t_s - p.t_start_s)
                p.t_start_s, p.drift_mps = float(t_s), d
        self.drift_mps = d

    def commands(self, uavs: list[UavState], t_s: float, paused: bool = False):
        from services.gcs.hedac import Command

        out = []
        for uav in uavs:
            if uav.mode not in (UavMode.SEARCH, UavMode.RETURN, UavMode.HOLD):
                continue
            if uav.mode == UavMode.SEARCH and needs_return(uav, margin_s=self.control_dt_s):
                uav.mode = "return"
            if uav.mode == UavMode.RETURN and uav.home_distance_m() <= self.home_radius_m:
                uav.mode = "landed"
                out.append(Command(uav.uav_id, "land", uav.heading_deg, 0.0, uav.altitude_m, uav.home_x_m,
                                   uav.home_y_m))
                continue
            if uav.mode == UavMode.RETURN:
                out.append(Command(uav.uav_id, "return", course_to(uav.home_x_m - uav.x_m, uav.home_y_m - uav.y_m),
                                   uav.speed_mps, uav.altitude_m, uav.home_x_m, uav.home_y_m))
            elif paused or uav.mode == UavMode.HOLD or self.follower is None or uav.uav_id not in self.follower.patterns:
                out.append(Command(uav.uav_id, "hold", uav.heading_deg, 0.0, uav.altitude_m, uav.x_m, uav.y_m))
            else:
                course = self.follower.course(uav, t_s)
                wp = self.follower.next_waypoint(uav, t_s)
                out.append(Command(uav.uav_id, "search", course, uav.speed_mps, uav.altitude_m,
                                   float(wp[0]), float(wp[1])))
        return out

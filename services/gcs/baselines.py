"""IAMSAR baseline search patterns (core, no I/O): parallel track and expanding square.

Both are laid over the *probability area* at search start: the densest cells of m that
hold ``area_fraction`` (95 %) of its mass. Track spacing S is the footprint width
(across track) divided by ``coverage`` (IAMSAR coverage factor C = W / S; 1 by default).

- Parallel track (lawnmower): the area's minimum bounding rectangle in its principal
  axes; legs parallel to the long axis, S apart; with n UAVs the rectangle is split across
  track into n strips flown simultaneously, each UAV starting at its strip's corner
  nearest to it. At the end of the pattern it is flown again in reverse.
- Expanding square: from the datum (the m centroid), legs S, S, 2S, 2S, 3S, ... until the
  square covers the area; the k-th of n UAVs flies the pattern rotated by 90/n * k degrees
  (IAMSAR's multi-unit expanding square), then repeats it.

Patterns are waypoints in ENU metres. With ``drift_mps`` (the datum's drift: the mean
flow estimate at the centroid, plus leeway) the pattern is laid in a frame that moves
with the water ("datum drift" correction); every waypoint is then offset by
drift * (t - t_start) when flown. The same Dubins turn limit, speed, sensing and battery
rules as HEDAC apply (``WaypointFollower``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.gcs.hedac import UavState, course_to, needs_return
from shared.domain import SeaGrid
from shared.messages import UavMode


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
                   area_fraction: float = 0.95) -> list[Pattern]:
    """One parallel-track pattern per UAV over its strip of the probability area."""
    c, axes, ext = area_axes(m, grid, area_fraction)
    (a0, a1), (b0, b1) = ext
    n = len(uav_ids)
    width = b1 - b0
    n_legs_total = max(1, int(math.ceil(width / spacing_m)))
    # the legs' across-track offsets, centred on the area (the swath n S >= width); at least
    # one leg per UAV, contiguous strips as even as the leg count allows
    n_legs = max(n_legs_total, n)
    offsets = 0.5 * (b0 + b1) + spacing_m * (np.arange(n_legs) - (n_legs - 1) / 2)
    strips = np.array_split(offsets, n)
    out = []
    for k, (uid, start) in enumerate(zip(uav_ids, starts_xy)):
        offs = strips[k]
        pts = []
        for leg, b in enumerate(offs):
            ends = (a0, a1) if leg % 2 == 0 else (a1, a0)
            for a in ends:
                pts.append(c + a * axes[0] + b * axes[1])
        pts = np.array(pts)
        # start at the strip corner nearest the UAV: the four ways of flying the strip
        cands = [pts, pts[::-1]]
        flipped = pts.copy()
        for leg in range(len(offs)):
            flipped[2 * leg], flipped[2 * leg + 1] = pts[2 * leg + 1].copy(), pts[2 * leg].copy()
        cands += [flipped, flipped[::-1]]
        best = min(cands, key=lambda p: float(np.hypot(*(p[0] - np.asarray(start)))))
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
    """The live GCS's IAMSAR patterns: the same command interface as HEDAC's controller
    (services.gcs.hedac.HedacController.commands), the pattern laid over the probability
    area the first time it is asked (at the search start), track spacing the footprint
    width, battery return and landing as for HEDAC."""

    def __init__(self, strategy: str, grid: SeaGrid, spacing_m: float, control_dt_s: float,
                 home_radius_m: float = 30.0) -> None:
        if strategy not in ("lawnmower", "expanding_square"):
            raise ValueError(f"unknown pattern {strategy!r}")
        self.strategy, self.grid, self.spacing_m = strategy, grid, spacing_m
        self.control_dt_s, self.home_radius_m = control_dt_s, home_radius_m
        self.follower: WaypointFollower | None = None

    def lay(self, m: np.ndarray, uavs: list[UavState], t_s: float) -> None:
        ids = sorted(u.uav_id for u in uavs)
        by_id = {u.uav_id: u for u in uavs}
        if self.strategy == "lawnmower":
            pats = parallel_track(m, self.grid, [by_id[i].xy for i in ids], ids, self.spacing_m, t_s)
        else:
            pats = expanding_square(m, self.grid, ids, self.spacing_m, t_s)
        self.follower = WaypointFollower({p.uav_id: p for p in pats})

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

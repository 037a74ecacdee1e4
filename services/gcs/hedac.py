"""HEDAC potential and UAV guidance (core, no I/O).

Potential: services/gcs/potential.py (HedacPotential, re-exported here): alpha lap(u) -
beta u + rho = 0 on the sea cells with zero normal derivative on every boundary, solved
directly (the reference), on a coarser lattice, or by AMG-preconditioned CG.

Guidance (Dubins vehicle, constant speed): each control step the heading turns toward
grad(u)/|grad(u)| at the UAV's position by at most ``speed / min_turn_radius * dt``,
blended with a repulsion from UAVs closer than twice the minimum clearance and a pull
back inside the box near its edges. Headings/courses are degrees clockwise from north;
positions ENU metres. A UAV goes home (its launch point) when its remaining endurance
only covers the flight back plus the reserve.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.gcs.potential import HedacPotential  # noqa: F401  (re-exported)
from shared.domain import SeaGrid
from shared.messages import UavAction, UavMode


def wrap_deg(a: float) -> float:
    """Angle to (-180, 180]."""
    a = (a + 180.0) % 360.0 - 180.0
    return 180.0 if a == -180.0 else a


def course_to(dx: float, dy: float) -> float:
    """Course (deg clockwise from north) of the ENU vector (dx, dy)."""
    return math.degrees(math.atan2(dx, dy)) % 360.0


@dataclass
class UavState:
    """A UAV as the controller sees it (ENU metres, degrees, seconds)."""

    uav_id: int
    x_m: float
    y_m: float
    heading_deg: float
    speed_mps: float
    altitude_m: float
    home_x_m: float
    home_y_m: float
    endurance_left_s: float
    reserve_s: float
    mode: str = "search"        # search | return | landed | hold | lost
    search_s: float = 0.0
    transit_s: float = 0.0
    entered_area: bool = False
    extra: dict = field(default_factory=dict)

    @property
    def xy(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m])

    def home_distance_m(self) -> float:
        return math.hypot(self.home_x_m - self.x_m, self.home_y_m - self.y_m)


@dataclass
class GuidanceConfig:
    control_dt_s: float = 3.0
    min_turn_radius_m: float = 40.0
    min_clearance_m: float = 50.0
    box_margin_m: float = 150.0
    lookahead_s: float = 9.0
    home_radius_m: float = 20.0
    # a UAV whose potential is below this fraction of the field's maximum (about 900 m
    # from the mass at sqrt(alpha/beta) = 224 m), or that is over land, is far from what
    # is left to search: it flies straight to the m centroid (transit); there the
    # gradient is weak and shaped by the coast's Neumann walls rather than by m
    far_fraction: float = 0.02

    @classmethod
    def from_scenario(cls, scenario) -> "GuidanceConfig":
        h = scenario.hedac
        return cls(control_dt_s=float(h.control_dt_s), min_turn_radius_m=float(h.min_turn_radius_m),
                   min_clearance_m=float(h.min_clearance_m))


def needs_return(uav: UavState, margin_s: float = 0.0) -> bool:
    """True when the remaining endurance covers only the flight home plus the reserve."""
    t_home = uav.home_distance_m() / max(uav.speed_mps, 0.1)
    return uav.endurance_left_s <= t_home + uav.reserve_s + margin_s


def limited_turn(heading_deg: float, desired_deg: float, max_turn_deg: float) -> float:
    """The heading after turning toward ``desired_deg`` by at most ``max_turn_deg``."""
    d = wrap_deg(desired_deg - heading_deg)
    return (heading_deg + max(-max_turn_deg, min(max_turn_deg, d))) % 360.0


def _separation_and_box(uav: UavState, others: list[UavState], box: tuple[float, float, float, float],
                        cfg: GuidanceConfig) -> tuple[np.ndarray, float]:
    """Repulsion vector from close UAVs and the box edges, and its weight (0 = none)."""
    push = np.zeros(2)
    weight = 0.0
    # react early enough to turn 90 degrees at the closing speed of two UAVs
    omega = max(uav.speed_mps, 0.1) / cfg.min_turn_radius_m
    r_act = cfg.min_clearance_m + 2.0 * uav.speed_mps * (math.pi / 2) / omega + uav.speed_mps * cfg.control_dt_s
    th = math.radians(uav.heading_deg)
    fwd = np.array([math.sin(th), math.cos(th)])
    right = np.array([math.cos(th), -math.sin(th)])
    for o in others:
        d = uav.xy - o.xy
        dist = float(np.hypot(*d))
        if dist >= r_act:
            continue
        tho = math.radians(o.heading_deg)
        rel_v = uav.speed_mps * fwd - o.speed_mps * np.array([math.sin(tho), math.cos(tho)])
        closing = float(np.dot(d, rel_v)) < 0
        if not closing and dist > 1.5 * cfg.min_clearance_m:
            continue
        s = (r_act - dist) / max(r_act - cfg.min_clearance_m, 1e-6)
        away = d / dist if dist > 1e-6 else right
        # away from the other, and to starboard so that both UAVs of a head-on pair
        # turn the same way (as vessels do) instead of mirroring each other
        push += s * (away + 0.7 * right)
        weight = max(weight, 4.0 * s)
    x_min, x_max, y_min, y_max = box
    m = cfg.box_margin_m
    for dist, normal in ((uav.x_m - x_min, (1, 0)), (x_max - uav.x_m, (-1, 0)),
                         (uav.y_m - y_min, (0, 1)), (y_max - uav.y_m, (0, -1))):
        if dist < m:
            s = (m - dist) / m
            push += 2.0 * s * np.asarray(normal, float)
            weight = max(weight, 2.0 * s)
    return push, weight


def desired_course(uav: UavState, grad: tuple[float, float], others: list[UavState],
                   box: tuple[float, float, float, float], cfg: GuidanceConfig) -> float:
    """The course the UAV wants: along grad u, bent away from close UAVs and box edges."""
    g = np.array(grad, float)
    gn = float(np.hypot(*g))
    base = g / gn if gn > 0 else np.array([math.sin(math.radians(uav.heading_deg)),
                                            math.cos(math.radians(uav.heading_deg))])
    push, w = _separation_and_box(uav, others, box, cfg)
    if w > 0:
        pn = float(np.hypot(*push))
        if pn > 0:
            v = base + (w * 3.0) * push / pn
            if np.hypot(*v) > 1e-9:
                base = v
    return course_to(base[0], base[1])


def advance_dubins(x_m: float, y_m: float, heading_deg: float, turn_deg: float, speed_mps: float,
                   dt_s: float) -> tuple[float, float, float]:
    """Fly ``dt_s`` at constant speed while turning uniformly by ``turn_deg`` (exact arc)."""
    th0 = math.radians(heading_deg)
    dth = math.radians(turn_deg)
    if abs(dth) < 1e-9:
        return (x_m + speed_mps * dt_s * math.sin(th0), y_m + speed_mps * dt_s * math.cos(th0), heading_deg % 360)
    w = dth / dt_s
    r = speed_mps / w
    x = x_m + r * (math.cos(th0) - math.cos(th0 + dth))
    y = y_m + r * (math.sin(th0 + dth) - math.sin(th0))
    return x, y, (heading_deg + turn_deg) % 360.0


@dataclass
class Command:
    """One control decision for one UAV (mirrors shared.messages.UavCommand)."""

    uav_id: int
    action: str          # search | return | hold | land
    course_deg: float
    speed_mps: float
    altitude_m: float
    waypoint_x_m: float
    waypoint_y_m: float
    turn_deg: float = 0.0


class HedacController:
    """Turns a potential into one command per UAV per control step."""

    def __init__(self, potential: HedacPotential, cfg: GuidanceConfig) -> None:
        self.potential, self.cfg = potential, cfg
        g = potential.grid
        self.box = g.extent_m

    def max_turn_deg(self, speed_mps: float) -> float:
        omega = speed_mps / self.cfg.min_turn_radius_m
        return math.degrees(omega * self.cfg.control_dt_s)

    def commands(self, uavs: list[UavState], u: np.ndarray, m_centroid_xy: tuple[float, float] | None,
                 paused: bool = False) -> list[Command]:
        """Commands for every UAV; updates each UAV's ``mode`` (search -> return)."""
        cfg = self.cfg
        active = [x for x in uavs if x.mode in (UavMode.SEARCH, UavMode.RETURN, UavMode.HOLD)]
        if not active:
            return []
        xs = np.array([x.x_m for x in active])
        ys = np.array([x.y_m for x in active])
        gx, gy = self.potential.gradient(u, xs, ys)
        u_here = self.potential.grid.bilinear(u, xs, ys)
        u_max = float(u.max()) if u.size else 0.0
        over_sea = self.potential.grid.is_sea(xs, ys)
        out = []
        for k, uav in enumerate(active):
            others = [o for o in active if o is not uav]
            if uav.mode == UavMode.SEARCH and needs_return(uav, margin_s=cfg.control_dt_s):
                uav.mode = "return"
            if uav.mode == UavMode.RETURN and uav.home_distance_m() <= cfg.home_radius_m:
                uav.mode = "landed"
                out.append(Command(uav.uav_id, "land", uav.heading_deg, 0.0, uav.altitude_m, uav.home_x_m,
                                   uav.home_y_m, 0.0))
                continue
            if uav.mode == UavMode.RETURN:
                want = course_to(uav.home_x_m - uav.x_m, uav.home_y_m - uav.y_m)
                action = "return"
            elif paused or uav.mode == UavMode.HOLD:
                want = (uav.heading_deg + self.max_turn_deg(uav.speed_mps)) % 360  # orbit in place
                action = "hold"
            else:
                far = u_max <= 0 or u_here[k] < cfg.far_fraction * u_max or not over_sea[k]
                if far and m_centroid_xy is not None:
                    grad = (m_centroid_xy[0] - uav.x_m, m_centroid_xy[1] - uav.y_m)
                else:
                    grad = (float(gx[k]), float(gy[k]))
                want = desired_course(uav, grad, others, self.box, cfg)
                action = "search"
            max_turn = self.max_turn_deg(uav.speed_mps)
            new_heading = limited_turn(uav.heading_deg, want, max_turn)
            turn = wrap_deg(new_heading - uav.heading_deg)
            la = cfg.lookahead_s * uav.speed_mps
            if action == UavAction.RETURN:
                wx, wy = uav.home_x_m, uav.home_y_m
            else:
                wx = uav.x_m + la * math.sin(math.radians(new_heading))
                wy = uav.y_m + la * math.cos(math.radians(new_heading))
            out.append(Command(uav.uav_id, action, new_heading, uav.speed_mps, uav.altitude_m, wx, wy, turn))
        return clearance_guard(active, out, cfg, self.max_turn_deg)


def _arc_path(x: float, y: float, heading_deg: float, turn_deg: float, speed_mps: float, dt_s: float,
              steps: int) -> np.ndarray:
    """[steps + 1, 2] positions flying ``steps`` control periods, turning ``turn_deg`` in each."""
    out = np.empty((steps + 1, 2))
    out[0] = (x, y)
    h = heading_deg
    for k in range(steps):
        x, y, h = advance_dubins(x, y, h, turn_deg, speed_mps, dt_s)
        out[k + 1] = (x, y)
    return out


CLEARANCE_HORIZON_STEPS = 5     # 15 s at 3 s: longer than a 180 degree turn at 40 m radius and 8 m/s
CLEARANCE_MARGIN_M = 15.0       # planned separation beyond min_clearance_m


def clearance_guard(uavs: list[UavState], cmds: list[Command], cfg: GuidanceConfig, max_turn_deg) -> list[Command]:
    """Keep every pair of flying UAVs at least ``min_clearance_m`` apart, whatever steered
    them (HEDAC or a pattern controller).

    Prioritised: UAVs in order of id keep their command when, flown for
    CLEARANCE_HORIZON_STEPS control periods at the command's (rate-limited) turn and
    speed, it stays min_clearance_m from the planned paths of the UAVs before them;
    otherwise they take, of the turns {hard and half starboard, straight, half and hard
    port}, the nearest to the command whose path keeps min_clearance_m + CLEARANCE_MARGIN_M
    (or, if none does, the largest separation), an escape manoeuvre in the manner of Ivic, Sikirica, Crnkovic, EAAI 116
    (2022) 105441 (collision avoidance with a minimum clearance for Dubins vehicles).
    Landing UAVs are left alone (they are leaving the air).

    The trigger is the clearance itself, not clearance + margin: the predicted path holds
    the turn for the whole horizon, so it is pessimistic, and a guard that fired at the
    margin turned UAVs 110-130 m apart away from their HEDAC course (mission 1 lost its
    second target in every seed, 18 Dec); the margin is what an escape aims for."""
    by_id = {c.uav_id: c for c in cmds}
    planned: list[np.ndarray] = []
    trigger = cfg.min_clearance_m
    need = cfg.min_clearance_m + CLEARANCE_MARGIN_M
    out: dict[int, Command] = {}
    for uav in sorted(uavs, key=lambda u: u.uav_id):
        c = by_id.get(uav.uav_id)
        if c is None or c.action == "land":
            continue
        mt = max_turn_deg(uav.speed_mps)
        cmd_turn = wrap_deg(limited_turn(uav.heading_deg, c.course_deg, mt) - uav.heading_deg)
        speed = float(c.speed_mps)

        def path(turn: float) -> np.ndarray:
            return _arc_path(uav.x_m, uav.y_m, uav.heading_deg, turn, speed, cfg.control_dt_s,
                             CLEARANCE_HORIZON_STEPS)

        best = (cmd_turn, path(cmd_turn))
        if planned and speed > 0:
            best_key = None
            for turn in (cmd_turn, mt, 0.5 * mt, 0.0, -0.5 * mt, -mt):
                p = path(turn)
                dmin = min(float(np.min(np.hypot(*(p - q).T))) for q in planned)
                if turn == cmd_turn and dmin >= trigger:
                    best = (turn, p)
                    break
                key = (min(dmin, need), -abs(wrap_deg(turn - cmd_turn)))
                if best_key is None or key > best_key:
                    best, best_key = (turn, p), key
        turn, p = best
        if turn != cmd_turn:
            heading = (uav.heading_deg + turn) % 360.0
            la = cfg.lookahead_s * uav.speed_mps
            wx, wy = ((c.waypoint_x_m, c.waypoint_y_m) if c.action == "return" else
                      (uav.x_m + la * math.sin(math.radians(heading)), uav.y_m + la * math.cos(math.radians(heading))))
            c = Command(c.uav_id, c.action, heading, c.speed_mps, c.altitude_m, wx, wy, turn)
        out[c.uav_id] = c
        planned.append(p)
    return [out.get(c.uav_id, c) for c in cmds]


def m_centroid(m: np.ndarray, grid: SeaGrid) -> tuple[float, float] | None:
    tot = float(m.sum())
    if tot <= 0:
        return None
    X, Y = grid.x_centers_m, grid.y_centers_m
    return float((m.sum(axis=0) * X).sum() / tot), float((m.sum(axis=1) * Y).sum() / tot)


def probability_area(m: np.ndarray, fraction: float = 0.95) -> np.ndarray:
    """Bool mask of the densest cells that together hold ``fraction`` of m's mass."""
    flat = m.ravel()
    tot = flat.sum()
    if tot <= 0:
        return np.zeros(m.shape, bool)
    order = np.argsort(flat)[::-1]
    csum = np.cumsum(flat[order])
    k = min(int(np.searchsorted(csum, fraction * tot)), len(flat) - 1)
    # every cell at least as dense as the k-th: ties (a uniform area) stay together
    return (m >= flat[order[k]]) & (m > 0)

"""HEDAC potential and UAV guidance (core, no I/O).

Potential: alpha lap(u) - beta u + rho = 0 on the sea cells, rho = m / cell area (1/m^2),
zero normal derivative on every boundary (coast and open box edges), discretised with
the 5-point finite-volume Laplacian whose coast/edge faces carry no flux. The matrix
(beta I - alpha L) is symmetric positive definite and fixed for a mission: it is
factorised once (scipy.sparse.linalg.splu with a symmetric ordering) and every control
step is one back-substitution. Land cells get the value of the nearest sea cell, so the
gradient is defined everywhere a UAV can fly and is ~0 across the coast (Neumann).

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
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse.linalg import splu

from shared.domain import SeaGrid


class HedacPotential:
    """The factorised HEDAC operator on a sea grid."""

    def __init__(self, grid: SeaGrid, alpha: float = 5000.0, beta: float = 0.1, dtype=np.float32) -> None:
        if alpha <= 0 or beta <= 0:
            raise ValueError("alpha and beta must be positive")
        self.grid, self.alpha, self.beta = grid, float(alpha), float(beta)
        sea = grid.sea
        ny, nx = grid.shape
        self.n = int(sea.sum())
        idx = -np.ones(grid.shape, dtype=np.int64)
        idx[sea] = np.arange(self.n)
        self._flat = np.flatnonzero(sea.ravel())
        w = self.alpha / grid.cell_m ** 2
        diag = np.full(self.n, self.beta)
        rows, cols = [], []
        for dj, di in ((0, 1), (1, 0)):
            both = sea[:ny - dj, :nx - di] & sea[dj:, di:]
            a, b = idx[:ny - dj, :nx - di][both], idx[dj:, di:][both]
            rows += [a, b]
            cols += [b, a]
            np.add.at(diag, a, w)
            np.add.at(diag, b, w)
        r = np.concatenate(rows + [np.arange(self.n)])
        c = np.concatenate(cols + [np.arange(self.n)])
        vals = np.concatenate([np.full(sum(len(x) for x in rows), -w), diag])
        self.matrix = sp.csc_matrix((vals, (r, c)), shape=(self.n, self.n))
        # symmetric matrix: a minimum-degree ordering of A^T + A halves the fill of COLAMD.
        # Single precision (default) halves the back-substitution's memory traffic and
        # time; its ~1e-5 relative error is far below what steering by grad u notices.
        self.dtype = np.dtype(dtype)
        self._lu = splu(self.matrix.astype(self.dtype), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
        # nearest sea cell of every cell, to extend u over land
        _, (jn, in_) = ndimage.distance_transform_edt(~sea, return_indices=True)
        self._nearest = (jn, in_)

    def solve(self, density: np.ndarray) -> np.ndarray:
        """u [ny, nx] for a source density [ny, nx] (1/m^2); land filled from the nearest sea."""
        rhs = np.asarray(density, float).ravel()[self._flat]
        # scale to O(1) so single precision keeps its relative accuracy whatever m's units
        scale = float(np.abs(rhs).max()) or 1.0
        x = self._lu.solve((rhs / scale).astype(self.dtype)).astype(float) * scale
        u = np.zeros(self.grid.shape)
        u.ravel()[self._flat] = x
        jn, in_ = self._nearest
        return u[jn, in_]

    def gradient(self, u: np.ndarray, x_m, y_m) -> tuple[np.ndarray, np.ndarray]:
        """grad u at points (central differences of the bilinear interpolant, one cell)."""
        h = self.grid.cell_m
        x, y = np.asarray(x_m, float), np.asarray(y_m, float)
        gx = (self.grid.bilinear(u, x + h, y) - self.grid.bilinear(u, x - h, y)) / (2 * h)
        gy = (self.grid.bilinear(u, x, y + h) - self.grid.bilinear(u, x, y - h)) / (2 * h)
        return gx, gy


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
        active = [x for x in uavs if x.mode in ("search", "return", "hold")]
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
            if uav.mode == "search" and needs_return(uav, margin_s=cfg.control_dt_s):
                uav.mode = "return"
            if uav.mode == "return" and uav.home_distance_m() <= cfg.home_radius_m:
                uav.mode = "landed"
                out.append(Command(uav.uav_id, "land", uav.heading_deg, 0.0, uav.altitude_m, uav.home_x_m,
                                   uav.home_y_m, 0.0))
                continue
            if uav.mode == "return":
                want = course_to(uav.home_x_m - uav.x_m, uav.home_y_m - uav.y_m)
                action = "return"
            elif paused or uav.mode == "hold":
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
            if action == "return":
                wx, wy = uav.home_x_m, uav.home_y_m
            else:
                wx = uav.x_m + la * math.sin(math.radians(new_heading))
                wy = uav.y_m + la * math.cos(math.radians(new_heading))
            out.append(Command(uav.uav_id, action, new_heading, uav.speed_mps, uav.altitude_m, wx, wy, turn))
        return out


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

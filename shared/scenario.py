"""Scenario configuration: one TOML file describes a mission (see scenarios/valun_bay.toml);
every key is declared once in shared.config (type, default, unit, range, meaning).

Mission time everywhere in Valun is UTC Unix seconds (float). The scenario's clock times
("10:15") are local times on ``mission.date`` at ``mission.utc_offset_h``.
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import datetime as dt
import math
import tomllib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from shared.config import (AisConfig, CameraConfig, ConfigError, DemoConfig, DetectorConfig, DomainConfig,
                           FlowConfig, GatewayConfig, HedacConfig, LandUnitConfig, LatLonConfig, MissionConfig,
                           SearchConfig, SimWindConfig, TruthConfig, format_config, parse_sections)
from shared.domain import SeaDomain, SeaGrid
from shared.geo import LocalFrame
from shared.leeway import CATEGORIES

REPO_ROOT = Path(__file__).resolve().parent.parent
SCENARIO_DIR = REPO_ROOT / "scenarios"


@dataclass(frozen=True)
class LatLon:
    lat: float
    lon: float


@dataclass(frozen=True)
class DrifterSpec:
    id: int
    mmsi: int
    role: str  # "fit" | "validation"
    lat: float
    lon: float


@dataclass(frozen=True)
class DrifterDeployment:
    name: str
    time_s: float  # UTC Unix seconds
    drifters: tuple[DrifterSpec, ...]


@dataclass(frozen=True)
class TargetDeployment:
    name: str
    time_s: float
    center: LatLon
    radius_m: float
    pattern: str
    n_targets: int


@dataclass(frozen=True)
class MissionSpec:
    id: int
    start_s: float
    end_s: float
    deployment: str
    uavs: tuple[int, ...]

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s


@dataclass(frozen=True)
class UavSpec:
    id: int
    speed_mps: float
    altitude_m: float
    endurance_s: float
    reserve_s: float
    launch: LatLon


@dataclass(frozen=True)
class CameraSpec:
    image_w_px: int
    image_h_px: int
    footprint_w_m: float  # across track at the nominal altitude
    footprint_h_m: float  # along track
    interval_s: float
    render_w_px: int
    nominal_altitude_m: float

    @property
    def hfov_rad(self) -> float:
        return 2 * math.atan(self.footprint_w_m / 2 / self.nominal_altitude_m)

    @property
    def vfov_rad(self) -> float:
        return 2 * math.atan(self.footprint_h_m / 2 / self.nominal_altitude_m)

    @property
    def focal_px(self) -> float:
        """Pinhole focal length in pixels of the full-size image (square pixels)."""
        return self.image_w_px / 2 / math.tan(self.hfov_rad / 2)


@dataclass(frozen=True)
class Scenario:
    """A parsed scenario: every section typed by its declaration in shared.config.

    ``flow``, ``hedac``, ``ais``, ``detector``, ``search``, ``gateway`` are read by the
    services, ``demo`` by the mission runner (services.mission); ``truth`` and ``sim_wind``
    describe the simulated world and are read by simulators/ only
    (tests/test_truth_boundary.py)."""

    path: Path
    name: str
    date: dt.date
    utc_offset_h: float
    origin: LatLon
    bbox_lonlat: tuple[float, float, float, float]
    coastline_path: Path
    cell_m: float
    flow_cell_m: float
    land_unit: LatLon
    land_unit_alt_m: float
    ais_udp_port: int
    flow: FlowConfig
    truth: TruthConfig
    sim_wind: SimWindConfig
    search: SearchConfig
    ais: AisConfig
    gateway: GatewayConfig
    hedac: HedacConfig
    detector: DetectorConfig
    demo: DemoConfig
    camera: CameraSpec
    uavs: tuple[UavSpec, ...]
    deployments: tuple[TargetDeployment, ...]
    missions: tuple[MissionSpec, ...]
    drifter_deployments: tuple[DrifterDeployment, ...]
    config: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)  # section -> declaration

    # --- time -----------------------------------------------------------------------
    def clock_to_unix(self, hhmm: str) -> float:
        """Local "HH:MM[:SS]" on the scenario date -> UTC Unix seconds."""
        parts = [int(p) for p in hhmm.split(":")]
        while len(parts) < 3:
            parts.append(0)
        tz = dt.timezone(dt.timedelta(hours=self.utc_offset_h))
        return dt.datetime(self.date.year, self.date.month, self.date.day, *parts, tzinfo=tz).timestamp()

    def unix_to_clock(self, t_s: float) -> str:
        tz = dt.timezone(dt.timedelta(hours=self.utc_offset_h))
        return dt.datetime.fromtimestamp(t_s, tz).strftime("%H:%M:%S")

    # --- geometry -------------------------------------------------------------------
    @cached_property
    def frame(self) -> LocalFrame:
        return LocalFrame(self.origin.lat, self.origin.lon)

    @cached_property
    def domain(self) -> SeaDomain:
        return SeaDomain.from_geojson(self.coastline_path, self.bbox_lonlat, self.frame)

    @cached_property
    def grid(self) -> SeaGrid:
        """The m-field / HEDAC grid at ``domain.cell_m``."""
        return self.domain.grid(self.cell_m)

    @cached_property
    def flow_grid(self) -> SeaGrid:
        """The coarser grid of the Navier-Stokes surrogate."""
        return self.domain.grid(self.flow_cell_m)

    def mission(self, mission_id: int) -> MissionSpec:
        for m in self.missions:
            if m.id == mission_id:
                return m
        raise KeyError(f"scenario {self.name} has no mission {mission_id}")

    def deployment(self, name: str) -> TargetDeployment:
        for d in self.deployments:
            if d.name == name:
                return d
        raise KeyError(f"scenario {self.name} has no target deployment {name}")

    def uav(self, uav_id: int) -> UavSpec:
        for u in self.uavs:
            if u.id == uav_id:
                return u
        raise KeyError(f"scenario {self.name} has no UAV {uav_id}")

    def drifters_at(self, t_s: float) -> DrifterDeployment | None:
        """The drifter deployment in the water at mission time t (latest one before t)."""
        live = [d for d in self.drifter_deployments if d.time_s <= t_s]
        return max(live, key=lambda d: d.time_s) if live else None

    def target_positions_m(self, deployment: str) -> np.ndarray:
        """Initial target positions [n, 2] ENU metres: centre + plus pattern at 2/3 radius."""
        d = self.deployment(deployment)
        cx, cy = self.frame.to_enu(d.center.lat, d.center.lon)
        if d.pattern != "plus":
            raise ValueError(f"unknown target pattern {d.pattern!r}")
        r = d.radius_m * 2.0 / 3.0
        angles = np.arange(d.n_targets) * 2 * np.pi / d.n_targets
        return np.stack([cx + r * np.cos(angles), cy + r * np.sin(angles)], axis=1)


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval (lower, upper) of a binomial proportion (Wilson 1927)."""
    if n <= 0:
        raise ValueError("n must be positive")
    p = successes / n
    den = 1 + z * z / n
    centre = p + z * z / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (centre - half) / den, (centre + half) / den


def wilson_lower(successes: int, n: int, z: float = 1.96) -> float:
    """Lower bound of the Wilson score interval of a binomial proportion."""
    return wilson_interval(successes, n, z)[0]


def _latlon(d: LatLonConfig) -> LatLon:
    return LatLon(d.lat, d.lon)


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.exists():
        return p.resolve()
    cand = SCENARIO_DIR / f"{name_or_path}.toml"
    if cand.exists():
        return cand
    raise FileNotFoundError(f"no scenario {name_or_path!r} (looked for {p} and {cand})")


def _display(path: Path) -> str:
    try:
        return str(path.relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


def load_scenario(name_or_path: str | Path = "valun_bay") -> Scenario:
    """Load a scenario by name (scenarios/<name>.toml) or by path. Raises ConfigError
    (naming the file, section and key) for a value that does not match its declaration."""
    path = resolve_scenario_path(name_or_path)
    where = _display(path)
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML: {exc}") from exc
    c = parse_sections(raw, where)
    if c["search"].category not in CATEGORIES:
        raise ConfigError(f"{where} [search] category: unknown leeway category {c['search'].category!r} "
                          f"(one of shared.leeway.CATEGORIES, e.g. FV-DEBRIS, PIW-1)")
    m: MissionConfig = c["mission"]
    try:
        date = dt.date.fromisoformat(m.date)
    except ValueError as exc:
        raise ConfigError(f"{where} [mission] date: {exc}") from exc
    tz = dt.timezone(dt.timedelta(hours=m.utc_offset_h))

    def t(hhmm: str, key: str) -> float:
        try:
            parts = [int(p) for p in hhmm.split(":")] + [0, 0]
            return dt.datetime(date.year, date.month, date.day, parts[0], parts[1], parts[2], tzinfo=tz).timestamp()
        except ValueError as exc:
            raise ConfigError(f"{where} {key}: bad clock time {hhmm!r} (HH:MM[:SS]): {exc}") from exc

    dom: DomainConfig = c["domain"]
    cam: CameraConfig = c["camera"]
    lu: LandUnitConfig = c["land_unit"]
    uavs = tuple(UavSpec(u.id, u.speed_mps, u.altitude_m, u.endurance_s, u.reserve_s, _latlon(u.launch))
                 for u in c["uavs"])
    nominal_alt = uavs[0].altitude_m if uavs else 75.0
    return Scenario(
        path=path,
        name=m.name,
        date=date,
        utc_offset_h=m.utc_offset_h,
        origin=_latlon(m.origin),
        bbox_lonlat=dom.bbox,
        coastline_path=(path.parent / dom.coastline).resolve(),
        cell_m=dom.cell_m,
        flow_cell_m=dom.flow_cell_m,
        land_unit=LatLon(lu.lat, lu.lon),
        land_unit_alt_m=lu.alt_m,
        ais_udp_port=lu.ais_udp_port,
        flow=c["flow"],
        truth=c["truth"],
        sim_wind=c["sim_wind"],
        search=c["search"],
        ais=c["ais"],
        gateway=c["gateway"],
        hedac=c["hedac"],
        detector=c["detector"],
        demo=c["demo"],
        camera=CameraSpec(cam.image_w_px, cam.image_h_px, cam.footprint_w_m, cam.footprint_h_m, cam.interval_s,
                          cam.render_w_px or cam.image_w_px, nominal_alt),
        uavs=uavs,
        deployments=tuple(
            TargetDeployment(d.name, t(d.time, f"[[deployments]][{i}] time"), _latlon(d.center), d.radius_m,
                             d.pattern, d.n_targets)
            for i, d in enumerate(c["deployments"])
        ),
        missions=tuple(
            MissionSpec(x.id, t(x.start, f"[[missions]][{i}] start"), t(x.end, f"[[missions]][{i}] end"),
                        x.deployment, x.uavs)
            for i, x in enumerate(c["missions"])
        ),
        drifter_deployments=tuple(
            DrifterDeployment(g.name, t(g.time, f"[[drifter_deployments]][{i}] time"), tuple(
                DrifterSpec(d.id, d.mmsi, d.role, d.lat, d.lon) for d in g.drifters))
            for i, g in enumerate(c["drifter_deployments"])
        ),
        config=c,
    )


def main(argv: list[str] | None = None) -> int:
    """``valun scenario show S``: the resolved configuration with units and ranges."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="valun scenario", description="show a scenario's resolved configuration")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sh = sub.add_parser("show", help="print every section with its values, units, meaning and valid range")
    sh.add_argument("scenario", nargs="?", default="valun_bay", help="name (scenarios/<name>.toml) or path")
    sh.add_argument("--section", action="append", default=[], help="only these sections")
    a = ap.parse_args(argv)
    try:
        sc = load_scenario(a.scenario)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"valun scenario: {exc}", file=sys.stderr)
        return 2
    secs = {k: v for k, v in sc.config.items() if not a.section or k in a.section}
    print(f"# {_display(sc.path)}: resolved configuration (defaults filled in; shared/config.py declares each key)")
    print(format_config(secs))
    return 0

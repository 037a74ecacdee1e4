"""Scenario configuration: one TOML file describes a mission (see scenarios/valun_bay.toml).

Mission time everywhere in Valun is UTC Unix seconds (float). The scenario's clock times
("10:15") are local times on ``mission.date`` at ``mission.utc_offset_h``.
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import datetime as dt
import json
import math
import tomllib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from shared.domain import SeaDomain, SeaGrid
from shared.geo import LocalFrame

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
    """A parsed scenario. ``raw`` keeps every table for the sections a service owns."""

    path: Path
    raw: dict[str, Any]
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
    flow: dict[str, Any]
    truth: dict[str, Any]
    ais: dict[str, Any]
    hedac: dict[str, Any]
    detector: dict[str, Any]
    camera: CameraSpec
    uavs: tuple[UavSpec, ...]
    deployments: tuple[TargetDeployment, ...]
    missions: tuple[MissionSpec, ...]
    drifter_deployments: tuple[DrifterDeployment, ...]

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

    @property
    def detector_recall(self) -> float:
        """The detector's recall r used by the sensing model.

        With the shipped model's metrics file: the lower end of the 95 % Wilson interval
        of its measured board recall (tp of n_gt), so a small held-out set that found
        every board does not make the sensing model treat one image as certain (r = 1
        would zero m under every footprint); the measured recall itself when the counts
        are missing. Without the file: the configured value (the paper's 0.68)."""
        src = self.detector.get("recall_source")
        if src:
            p = REPO_ROOT / src
            if p.exists():
                try:
                    metrics = json.loads(p.read_text())
                    boards = metrics["boards"]
                    per_class = metrics.get("per_class", {}).get("target", {})
                    tp = boards.get("tp", per_class.get("tp"))
                    n = boards.get("n_gt", per_class.get("n_gt"))
                    if tp is not None and n:
                        return wilson_lower(int(tp), int(n))
                    return float(boards["recall"])
                except (KeyError, ValueError, TypeError):
                    pass
        return float(self.detector["recall"])


def wilson_lower(successes: int, n: int, z: float = 1.96) -> float:
    """Lower bound of the Wilson score interval of a binomial proportion."""
    if n <= 0:
        raise ValueError("n must be positive")
    p = successes / n
    den = 1 + z * z / n
    centre = p + z * z / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (centre - half) / den


def _latlon(d: dict[str, Any]) -> LatLon:
    return LatLon(float(d["lat"]), float(d["lon"]))


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.exists():
        return p.resolve()
    cand = SCENARIO_DIR / f"{name_or_path}.toml"
    if cand.exists():
        return cand
    raise FileNotFoundError(f"no scenario {name_or_path!r} (looked for {p} and {cand})")


def load_scenario(name_or_path: str | Path = "valun_bay") -> Scenario:
    """Load a scenario by name (scenarios/<name>.toml) or by path."""
    path = resolve_scenario_path(name_or_path)
    raw = tomllib.loads(path.read_text())
    m = raw["mission"]
    date = dt.date.fromisoformat(m["date"])
    off = float(m.get("utc_offset_h", 0))
    tz = dt.timezone(dt.timedelta(hours=off))

    def t(hhmm: str) -> float:
        parts = [int(p) for p in hhmm.split(":")] + [0, 0]
        return dt.datetime(date.year, date.month, date.day, parts[0], parts[1], parts[2], tzinfo=tz).timestamp()

    dom = raw["domain"]
    cam = raw["camera"]
    uavs = tuple(
        UavSpec(int(u["id"]), float(u["speed_mps"]), float(u["altitude_m"]), float(u["endurance_s"]),
                float(u.get("reserve_s", 120.0)), _latlon(u["launch"]))
        for u in raw.get("uavs", [])
    )
    nominal_alt = uavs[0].altitude_m if uavs else 75.0
    return Scenario(
        path=path,
        raw=raw,
        name=m["name"],
        date=date,
        utc_offset_h=off,
        origin=_latlon(m["origin"]),
        bbox_lonlat=tuple(float(v) for v in dom["bbox"]),
        coastline_path=(path.parent / dom["coastline"]).resolve(),
        cell_m=float(dom.get("cell_m", 20.0)),
        flow_cell_m=float(dom.get("flow_cell_m", 100.0)),
        land_unit=_latlon(raw["land_unit"]),
        land_unit_alt_m=float(raw["land_unit"].get("alt_m", 0.0)),
        ais_udp_port=int(raw["land_unit"].get("ais_udp_port", 10110)),
        flow=dict(raw.get("flow", {})),
        truth=dict(raw.get("truth", {})),
        ais=dict(raw.get("ais", {})),
        hedac=dict(raw.get("hedac", {})),
        detector=dict(raw.get("detector", {})),
        camera=CameraSpec(int(cam["image_w_px"]), int(cam["image_h_px"]), float(cam["footprint_w_m"]),
                          float(cam["footprint_h_m"]), float(cam["interval_s"]),
                          int(cam.get("render_w_px", cam["image_w_px"])), nominal_alt),
        uavs=uavs,
        deployments=tuple(
            TargetDeployment(d["name"], t(d["time"]), _latlon(d["center"]), float(d["radius_m"]),
                             d.get("pattern", "plus"), int(d.get("n_targets", 4)))
            for d in raw.get("deployments", [])
        ),
        missions=tuple(
            MissionSpec(int(x["id"]), t(x["start"]), t(x["end"]), x["deployment"], tuple(int(u) for u in x["uavs"]))
            for x in raw.get("missions", [])
        ),
        drifter_deployments=tuple(
            DrifterDeployment(g["name"], t(g["time"]), tuple(
                DrifterSpec(int(d["id"]), int(d["mmsi"]), d.get("role", "fit"), float(d["lat"]), float(d["lon"]))
                for d in g["drifters"]))
            for g in raw.get("drifter_deployments", [])
        ),
    )

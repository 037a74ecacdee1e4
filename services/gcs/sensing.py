"""Image sensing on the m field (core, no I/O).

Each successful capture multiplies m by (1 - r * f) cell by cell, where f is the exact
fraction of the cell covered by the image footprint (a rectangle on the sea, ENU metres)
and r the detector's recall: for a density uniform within a cell this is m *= (1 - r)
over exactly the footprint. Failed captures change nothing.

Models (``Sensor.model``):
- ``per_image`` (the paper's): every image is a separate detection chance, so a point
  seen by two overlapping consecutive images is multiplied twice.
- ``per_pass``: a point gets one chance per pass of a UAV: the part of a new footprint
  already covered by that UAV's recent footprints (the same pass) is not applied again.

The simulator's detection draws use the same geometry (``Sensor.detection_chance``), so
the m field and the drawn detections always agree.

Footprint of a nadir camera: ``footprint_w_m`` across track by ``footprint_h_m`` along
track at the nominal altitude (scaled linearly with altitude), centred below the UAV and
rotated by the camera heading (degrees clockwise from north). When a capture carries the
footprint corners (``shared.camera.footprint_enu``), those are used instead.
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import shapely

from services.gcs.field import ProbabilityField, cell_coverage
from shared.domain import SeaGrid


def nadir_footprint(x_m: float, y_m: float, heading_deg: float, width_m: float, length_m: float) -> np.ndarray:
    """Corners [4, 2] ENU metres of a ``width_m`` (across) x ``length_m`` (along the
    heading) rectangle centred at (x_m, y_m): front-left, front-right, back-right,
    back-left (the image's top-left, top-right, bottom-right, bottom-left)."""
    th = math.radians(heading_deg)
    fwd = np.array([math.sin(th), math.cos(th)])      # along track, ENU
    right = np.array([math.cos(th), -math.sin(th)])   # across track, to starboard
    c = np.array([x_m, y_m])
    hw, hl = width_m / 2, length_m / 2
    return np.array([c + hl * fwd - hw * right, c + hl * fwd + hw * right,
                     c - hl * fwd + hw * right, c - hl * fwd - hw * right])


@dataclass
class SensingResult:
    applied: bool
    mass_removed: float = 0.0
    cells: int = 0
    area_m2: float = 0.0


@dataclass
class Sensor:
    """Applies captures to a ProbabilityField and answers detection chances.

    ``recall`` r in 0..1; ``model`` per_image | per_pass; ``pass_memory`` is how many of a
    UAV's previous footprints count as the same pass (consecutive images overlap only
    with their next one or two)."""

    grid: SeaGrid
    recall: float
    model: str = "per_image"
    pass_memory: int = 3
    _recent: dict[int, deque] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if not 0.0 <= self.recall <= 1.0:
            raise ValueError(f"recall {self.recall} outside 0..1")
        if self.model not in ("per_image", "per_pass"):
            raise ValueError(f"unknown sensing model {self.model!r}")

    def effective_polygon(self, uav_id: int, corners_m: np.ndarray, remember: bool = True) -> shapely.Geometry:
        """The part of a footprint that gets a detection chance under the sensing model."""
        poly = shapely.Polygon(np.asarray(corners_m, float))
        if not poly.is_valid:
            poly = shapely.make_valid(poly)
        eff = poly
        if self.model == "per_pass":
            recent = self._recent.setdefault(uav_id, deque(maxlen=self.pass_memory))
            if recent:
                eff = poly.difference(shapely.union_all(list(recent)))
            if remember:
                recent.append(poly)
        return eff

    def apply(self, fld: ProbabilityField, uav_id: int, corners_m: np.ndarray, success: bool = True,
              polygon: shapely.Geometry | None = None) -> SensingResult:
        """Apply one capture. ``polygon`` is the effective polygon when the caller already
        computed it (the simulator does, to draw detections on the same geometry)."""
        if not success:
            return SensingResult(False)
        eff = polygon if polygon is not None else self.effective_polygon(uav_id, corners_m)
        j, i, frac = cell_coverage(self.grid, eff)
        if len(j) == 0:
            return SensingResult(True)
        removed = fld.multiply_cells(j, i, 1.0 - self.recall * frac)
        return SensingResult(True, removed, int(len(j)), float(eff.area))

    def detection_chance(self, polygon: shapely.Geometry, xy_m: np.ndarray) -> np.ndarray:
        """Probability [n] that each point target is detected by an image whose effective
        polygon is ``polygon``: r inside it, 0 outside."""
        xy = np.atleast_2d(np.asarray(xy_m, float))
        if polygon.is_empty or len(xy) == 0:
            return np.zeros(len(xy))
        inside = shapely.contains_xy(polygon, xy[:, 0], xy[:, 1]) | shapely.intersects_xy(polygon.boundary, xy[:, 0], xy[:, 1])
        return np.where(inside, self.recall, 0.0)

    def pass_memory_state(self) -> dict[int, list]:
        """The per_pass memory (each UAV's recent footprints), to restore later."""
        return {u: list(d) for u, d in self._recent.items()}

    def restore_pass_memory(self, state: dict[int, list]) -> None:
        self._recent = {u: deque(v, maxlen=self.pass_memory) for u, v in state.items()}

    def forget(self, uav_id: int) -> None:
        """End the current pass of a UAV (per_pass model)."""
        self._recent.pop(uav_id, None)


def capture_footprint(camera, x_m: float, y_m: float, alt_m: float, heading_deg: float,
                      q_wxyz: np.ndarray | None = None) -> np.ndarray:
    """Footprint corners [4, 2] ENU metres of a capture from its pose, through the shared
    pinhole model (shared.camera); a nadir camera at the heading when no attitude is given."""
    from shared.camera import footprint_enu, nadir_quaternion

    q = nadir_quaternion(heading_deg) if q_wxyz is None or len(np.ravel(q_wxyz)) != 4 else np.asarray(q_wxyz, float)
    return footprint_enu(camera, x_m, y_m, alt_m, q)

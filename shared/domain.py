"""The sea domain of a mission: coastline polygon, bounding box, raster grid.

Grid convention (every numeric core uses it): a regular grid in the mission's ENU frame,
``cell_m`` metres square; arrays are indexed ``[j, i]`` with ``j`` northward (row 0 is the
southern row) and ``i`` eastward. Cell (j, i) spans
``x0_m + i*cell_m .. x0_m + (i+1)*cell_m`` east and ``y0_m + j*cell_m .. +cell_m`` north.
``sea[j, i]`` is True for water. Faces between a sea cell and a land cell are coast (no
flux, no slip); faces of sea cells on the outer edge of the grid are open boundaries
(water continues outside the box).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import shapely
from scipy import ndimage
from shapely.geometry import Polygon, box, shape
from shapely.ops import unary_union

from shared.geo import LocalFrame


@dataclass(frozen=True)
class SeaGrid:
    """A raster of the sea domain in ENU metres (see module docstring for indexing)."""

    x0_m: float
    y0_m: float
    cell_m: float
    nx: int
    ny: int
    sea: np.ndarray  # bool [ny, nx]

    @property
    def shape(self) -> tuple[int, int]:
        return (self.ny, self.nx)

    @property
    def cell_area_m2(self) -> float:
        return self.cell_m * self.cell_m

    @property
    def x_centers_m(self) -> np.ndarray:
        return self.x0_m + (np.arange(self.nx) + 0.5) * self.cell_m

    @property
    def y_centers_m(self) -> np.ndarray:
        return self.y0_m + (np.arange(self.ny) + 0.5) * self.cell_m

    def meshgrid(self) -> tuple[np.ndarray, np.ndarray]:
        """(X_m, Y_m) cell-centre coordinates, each [ny, nx]."""
        return np.meshgrid(self.x_centers_m, self.y_centers_m)

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the grid's outer edges."""
        return (self.x0_m, self.x0_m + self.nx * self.cell_m, self.y0_m, self.y0_m + self.ny * self.cell_m)

    def cell_index(self, x_m, y_m):
        """Indices (j, i) of the cell containing (x_m, y_m); clipped to the grid."""
        i = np.clip(np.floor((np.asarray(x_m) - self.x0_m) / self.cell_m).astype(int), 0, self.nx - 1)
        j = np.clip(np.floor((np.asarray(y_m) - self.y0_m) / self.cell_m).astype(int), 0, self.ny - 1)
        return j, i

    def inside(self, x_m, y_m):
        """True where (x_m, y_m) lies inside the grid's box."""
        x_min, x_max, y_min, y_max = self.extent_m
        x, y = np.asarray(x_m), np.asarray(y_m)
        return (x >= x_min) & (x < x_max) & (y >= y_min) & (y < y_max)

    def is_sea(self, x_m, y_m):
        """True where (x_m, y_m) is inside the box and on a sea cell."""
        j, i = self.cell_index(x_m, y_m)
        return np.asarray(self.inside(x_m, y_m)) & self.sea[j, i]

    @cached_property
    def distance_to_coast_m(self) -> np.ndarray:
        """[ny, nx] distance from each sea cell centre to the nearest land cell (metres);
        0 on land. The box edge is not coast."""
        padded = np.pad(self.sea, 1, mode="edge")
        d = ndimage.distance_transform_edt(padded) * self.cell_m
        return np.where(self.sea, d[1:-1, 1:-1], 0.0)

    def bilinear(self, field: np.ndarray, x_m, y_m) -> np.ndarray:
        """Bilinear interpolation of a cell-centred [ny, nx] field at points (clamped)."""
        fx = (np.asarray(x_m, dtype=float) - self.x0_m) / self.cell_m - 0.5
        fy = (np.asarray(y_m, dtype=float) - self.y0_m) / self.cell_m - 0.5
        fx = np.clip(fx, 0.0, self.nx - 1.0)
        fy = np.clip(fy, 0.0, self.ny - 1.0)
        i0 = np.minimum(np.floor(fx).astype(int), self.nx - 2) if self.nx > 1 else np.zeros_like(fx, int)
        j0 = np.minimum(np.floor(fy).astype(int), self.ny - 2) if self.ny > 1 else np.zeros_like(fy, int)
        tx, ty = fx - i0, fy - j0
        f00 = field[j0, i0]
        f01 = field[j0, i0 + 1]
        f10 = field[j0 + 1, i0]
        f11 = field[j0 + 1, i0 + 1]
        return (1 - ty) * ((1 - tx) * f00 + tx * f01) + ty * ((1 - tx) * f10 + tx * f11)


@dataclass(frozen=True)
class SeaDomain:
    """Coastline + bounding box of a mission, in the mission's ENU frame."""

    frame: LocalFrame
    bbox_lonlat: tuple[float, float, float, float]  # (lon_min, lat_min, lon_max, lat_max)
    land_lonlat: shapely.Geometry  # land polygons, lon/lat degrees
    land_m: shapely.Geometry  # land polygons, ENU metres
    box_m: Polygon  # the bounding box, ENU metres (axis-aligned in ENU)

    @classmethod
    def from_geojson(cls, path: str | Path, bbox_lonlat: tuple[float, float, float, float],
                     frame: LocalFrame) -> "SeaDomain":
        """Load GSHHG-style GeoJSON: features with ``properties.level`` 1 are land; lakes
        (level 2) stay land since they are not connected to the sea."""
        data = json.loads(Path(path).read_text())
        polys = [shape(f["geometry"]) for f in data["features"]
                 if int(f.get("properties", {}).get("level", 1)) == 1]
        land = unary_union(polys)
        lon_min, lat_min, lon_max, lat_max = bbox_lonlat
        clip = box(lon_min - 0.02, lat_min - 0.02, lon_max + 0.02, lat_max + 0.02)
        land = land.intersection(clip)
        land_m = shapely.transform(land, lambda c: np.column_stack(frame.to_enu(c[:, 1], c[:, 0])))
        xs, ys = frame.to_enu(np.array([lat_min, lat_min, lat_max, lat_max]),
                              np.array([lon_min, lon_max, lon_min, lon_max]))
        box_m = box(float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max()))
        return cls(frame, tuple(bbox_lonlat), land, land_m, box_m)

    @cached_property
    def sea_m(self) -> shapely.Geometry:
        """Sea polygon(s) inside the box, ENU metres."""
        return self.box_m.difference(self.land_m)

    def grid(self, cell_m: float) -> SeaGrid:
        """Rasterise the box at ``cell_m``; a cell is sea when its centre is in water."""
        x_min, y_min, x_max, y_max = self.box_m.bounds
        nx = int(np.floor((x_max - x_min) / cell_m))
        ny = int(np.floor((y_max - y_min) / cell_m))
        xc = x_min + (np.arange(nx) + 0.5) * cell_m
        yc = y_min + (np.arange(ny) + 0.5) * cell_m
        X, Y = np.meshgrid(xc, yc)
        shapely.prepare(self.land_m)
        land = shapely.contains_xy(self.land_m, X.ravel(), Y.ravel()).reshape(ny, nx)
        return SeaGrid(float(x_min), float(y_min), float(cell_m), nx, ny, ~land)

    def is_sea_point(self, x_m: float, y_m: float) -> bool:
        return bool(shapely.contains_xy(self.box_m, x_m, y_m) and not shapely.contains_xy(self.land_m, x_m, y_m))

    def distance_to_coast_m(self, x_m, y_m):
        """Exact distance (metres) from points to the coastline polygon boundary."""
        pts = shapely.points(np.asarray(x_m, float), np.asarray(y_m, float))
        return shapely.distance(self.land_m, pts)

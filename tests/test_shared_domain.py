"""shared.domain: coastline polygon, land-mask raster, distance to coast, grid helpers;
on a synthetic island with known answers and on the real Valun Bay coastline."""
import json

import numpy as np
import pytest

from shared.domain import SeaDomain, SeaGrid
from shared.geo import LocalFrame
from shared.scenario import load_scenario

FRAME = LocalFrame(45.0, 14.0)


@pytest.fixture(scope="module")
def island(tmp_path_factory):
    """A box about 2.2 x 1.6 km with a square island of about 440 m in the middle, a lake
    (level 2) inside it, and a far-away island outside the box."""
    path = tmp_path_factory.mktemp("dom") / "coast.geojson"

    def square(lon0, lat0, d_deg, level):
        ring = [[lon0 - d_deg, lat0 - d_deg], [lon0 + d_deg, lat0 - d_deg], [lon0 + d_deg, lat0 + d_deg],
                [lon0 - d_deg, lat0 + d_deg], [lon0 - d_deg, lat0 - d_deg]]
        return {"type": "Feature", "properties": {"level": level}, "geometry": {"type": "Polygon", "coordinates": [ring]}}

    feats = [square(14.0, 45.0, 0.002, 1), square(14.0, 45.0, 0.0005, 2), square(15.0, 46.0, 0.01, 1)]
    path.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    return SeaDomain.from_geojson(path, (13.986, 44.993, 14.014, 45.007), FRAME)


def test_polygon_and_box_in_enu(island):
    x_min, y_min, x_max, y_max = island.box_m.bounds
    assert x_max - x_min == pytest.approx(2 * 0.014 * 111_320 * np.cos(np.radians(45)), rel=0.01)
    assert y_max - y_min == pytest.approx(0.014 * 111_132, rel=0.01)
    # one island (the lake stays land; the far island is clipped away), about 440 m square
    assert island.land_m.area == pytest.approx((0.004 * 111_320 * np.cos(np.radians(45))) * (0.004 * 111_132), rel=0.02)
    assert island.sea_m.area == pytest.approx(island.box_m.area - island.land_m.area, rel=1e-6)
    assert not island.is_sea_point(0.0, 0.0) and island.is_sea_point(600.0, 0.0)
    assert not island.is_sea_point(5000.0, 0.0)  # outside the box


@pytest.mark.parametrize("cell_m", [10.0, 25.0, 50.0])
def test_land_mask_raster(island, cell_m):
    g = island.grid(cell_m)
    x_min, y_min, x_max, y_max = island.box_m.bounds
    assert (g.nx, g.ny) == (int((x_max - x_min) // cell_m), int((y_max - y_min) // cell_m))
    assert g.sea.shape == (g.ny, g.nx) and g.sea.dtype == bool
    land_area = (~g.sea).sum() * g.cell_area_m2
    assert land_area == pytest.approx(island.land_m.area, rel=4 * cell_m / 440)
    # row 0 is the southern row, column 0 the western: the island is in the middle
    j, i = g.cell_index(0.0, 0.0)
    assert not g.sea[j, i] and g.sea[0, 0] and g.sea[-1, -1]
    assert g.is_sea(x_min + 1, y_min + 1) and not g.is_sea(0.0, 0.0)
    assert not g.is_sea(x_max + 100, 0.0)


def test_distance_to_coast(island):
    g = island.grid(10.0)
    east, north = island.land_m.bounds[2], island.land_m.bounds[3]  # the island's half sizes
    # exact distance to the polygon: a point east of the island
    assert island.distance_to_coast_m(east + 300.0, 0.0) == pytest.approx(300.0, abs=0.5)
    d = island.distance_to_coast_m(np.array([east + 50.0, 0.0]), np.array([0.0, north + 100.0]))
    assert d == pytest.approx([50.0, 100.0], abs=5.0)
    # raster distance: within a cell of the exact distance on sea cells; 0 on land
    X, Y = g.meshgrid()
    exact = island.distance_to_coast_m(X, Y)
    r = g.distance_to_coast_m
    assert np.all(r[~g.sea] == 0.0)
    assert np.max(np.abs(r[g.sea] - exact[g.sea])) <= 1.5 * g.cell_m
    # the box edge is not coast: the far corner is as far as the island, not 0
    assert r[0, 0] == pytest.approx(exact[0, 0], abs=1.5 * g.cell_m)


def test_grid_helpers():
    sea = np.ones((3, 4), bool)
    g = SeaGrid(100.0, 200.0, 10.0, 4, 3, sea)
    assert g.shape == (3, 4) and g.cell_area_m2 == 100.0
    assert g.extent_m == (100.0, 140.0, 200.0, 230.0)
    assert np.allclose(g.x_centers_m, [105, 115, 125, 135]) and np.allclose(g.y_centers_m, [205, 215, 225])
    assert g.cell_index(139.9, 229.9) == (2, 3)
    assert tuple(map(int, g.cell_index(-1e9, 1e9))) == (2, 0)  # clipped
    assert list(g.inside(np.array([100.0, 140.0]), np.array([200.0, 200.0]))) == [True, False]
    X, Y = g.meshgrid()
    field = 2.0 * X - 3.0 * Y  # bilinear interpolation is exact for a linear field
    pts_x, pts_y = np.array([107.0, 121.3, 130.0]), np.array([207.0, 219.9, 225.0])
    assert g.bilinear(field, pts_x, pts_y) == pytest.approx(2.0 * pts_x - 3.0 * pts_y)
    # outside: clamped to the edge cells
    assert g.bilinear(field, 0.0, 205.0) == pytest.approx(2.0 * 105.0 - 3.0 * 205.0)


def test_valun_bay_domain():
    sc = load_scenario("valun_bay")
    g = sc.grid
    assert g.cell_m == 20.0 and g.shape == (400, 355)
    assert 0.5 < g.sea.mean() < 0.75
    assert sc.flow_grid.cell_m == 100.0 and sc.flow_grid.sea.mean() == pytest.approx(g.sea.mean(), abs=0.02)
    # the land unit is on land, the bay's centre at sea, the sea is one connected water body
    x, y = sc.frame.to_enu(sc.land_unit.lat, sc.land_unit.lon)
    assert not g.is_sea(x, y) and not sc.domain.is_sea_point(x, y)
    from scipy import ndimage

    labels, n = ndimage.label(g.sea)
    sizes = np.bincount(labels.ravel())[1:]
    assert sizes.max() > 0.99 * g.sea.sum()
    assert g.distance_to_coast_m.max() > 2000.0

"""The compiled convex coverage kernel (services.gcs.field) against shapely's exact clipping."""
from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from services.gcs.field import _cell_coverage_shapely, _convex_coverage_kernel, cell_coverage, convex_cell_coverage
from services.gcs.sensing import Sensor, capture_footprint, nadir_footprint
from shared.domain import SeaGrid
from shared.scenario import load_scenario

# an off-origin grid (like Valun Bay's: x0, y0 thousands of metres negative, 20 m cells)
X0_M, Y0_M, CELL_M, NX, NY = -3554.2739563357745, -3999.7010716461864, 20.0, 40, 30


def grid() -> SeaGrid:
    return SeaGrid(X0_M, Y0_M, CELL_M, NX, NY, np.ones((NY, NX), bool))


def dense(g: SeaGrid, jif) -> np.ndarray:
    j, i, f = jif
    out = np.zeros(g.shape)
    out[j, i] = f
    return out


def assert_same(g: SeaGrid, poly: shapely.Geometry, tol: float = 1e-12, kernel: bool = True) -> None:
    if kernel:   # the polygon does go the compiled way
        xy = shapely.get_coordinates(poly)
        assert _convex_coverage_kernel(xy, g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny)[0]
    new = cell_coverage(g, poly)
    old = _cell_coverage_shapely(g, poly)
    assert np.abs(dense(g, new) - dense(g, old)).max(initial=0.0) <= tol
    # the same cells (none lies within round-off of the 1e-12 cut here) in the same order
    assert np.array_equal(new[0], old[0]) and np.array_equal(new[1], old[1])
    # row-major over the bounding box, j outer
    key = new[0] * g.nx + new[1]
    assert np.all(np.diff(key) > 0)
    assert np.all(new[2] > 1e-12) and np.all(new[2] <= 1.0)
    # the covered area is the polygon's area inside the grid
    box = shapely.box(g.x0_m, g.y0_m, g.x0_m + g.nx * g.cell_m, g.y0_m + g.ny * g.cell_m)
    inside = shapely.intersection(poly, box).area
    assert new[2].sum() * g.cell_area_m2 == pytest.approx(inside, rel=1e-11, abs=1e-9)


def random_centre(rng, g: SeaGrid) -> tuple[float, float]:
    # anywhere over the grid and a little beyond, so some footprints hang over the edges
    return (g.x0_m + rng.uniform(-3, g.nx + 3) * g.cell_m, g.y0_m + rng.uniform(-3, g.ny + 3) * g.cell_m)


def random_size(rng) -> float:
    # from a fraction of a cell to many cells (log-uniform 0.05 .. 15 cells)
    return CELL_M * math.exp(rng.uniform(math.log(0.05), math.log(15.0)))


def random_convex(rng, centre, k: int, radius_m: float) -> np.ndarray:
    """k vertices on an ellipse at sorted random angles (convex), random orientation."""
    ang = np.sort(rng.uniform(0, 2 * math.pi, k))
    a, b = radius_m, radius_m * rng.uniform(0.2, 1.0)
    rot = rng.uniform(0, 2 * math.pi)
    x, y = a * np.cos(ang), b * np.sin(ang)
    xy = np.c_[centre[0] + x * math.cos(rot) - y * math.sin(rot), centre[1] + x * math.sin(rot) + y * math.cos(rot)]
    return xy if rng.random() < 0.5 else xy[::-1]


def test_rotated_rectangles_match_shapely():
    g = grid()
    rng = np.random.default_rng(17)
    for _ in range(400):
        c = random_centre(rng, g)
        fp = nadir_footprint(c[0], c[1], rng.uniform(0, 360), random_size(rng), random_size(rng))
        if rng.random() < 0.5:
            fp = fp[::-1]                      # counter-clockwise as well as clockwise
        if rng.random() < 0.5:
            fp = np.vstack([fp, fp[:1]])       # the closing vertex repeated
        assert_same(g, shapely.Polygon(fp))


@pytest.mark.parametrize("k", [3, 4, 6])
def test_random_convex_polygons_match_shapely(k):
    g = grid()
    rng = np.random.default_rng(100 + k)
    for _ in range(300):
        xy = random_convex(rng, random_centre(rng, g), k, random_size(rng))
        assert_same(g, shapely.Polygon(xy))
        # the kernel entry on the bare vertex array gives the same
        a, b = convex_cell_coverage(g, xy), cell_coverage(g, shapely.Polygon(xy))
        assert all(np.array_equal(p, q) for p, q in zip(a, b))


def test_footprints_aligned_with_cell_edges():
    g = grid()
    h = g.cell_m
    for (i0, j0, wi, hj) in [(3, 4, 1, 1), (3, 4, 5, 2), (0, 0, 4, 3), (NX - 3, NY - 2, 5, 5), (-2, 10, 4, 1),
                             (10, -1, 1, 3)]:
        x, y = g.x0_m + i0 * h, g.y0_m + j0 * h
        poly = shapely.box(x, y, x + wi * h, y + hj * h)
        assert_same(g, poly)
        j, i, f = cell_coverage(g, poly)
        assert np.allclose(f, 1.0, rtol=0, atol=1e-12)
        assert len(f) == sum(1 for jj in range(j0, j0 + hj) for ii in range(i0, i0 + wi) if 0 <= jj < NY and 0 <= ii < NX)
    # half-cell offsets and a diamond with its vertices on cell corners
    x, y = g.x0_m + 5.5 * h, g.y0_m + 7 * h
    assert_same(g, shapely.box(x, y, x + 3 * h, y + 2.5 * h))
    cx, cy = g.x0_m + 10 * h, g.y0_m + 10 * h
    assert_same(g, shapely.Polygon([(cx + 3 * h, cy), (cx, cy + 3 * h), (cx - 3 * h, cy), (cx, cy - 3 * h)]))


def test_camera_footprints_match_shapely():
    sc = load_scenario("valun_bay")
    g = sc.grid
    rng = np.random.default_rng(5)
    sea = np.argwhere(g.sea)
    for _ in range(100):
        j, i = sea[rng.integers(len(sea))]
        x, y = g.x0_m + (i + rng.random()) * g.cell_m, g.y0_m + (j + rng.random()) * g.cell_m
        fp = capture_footprint(sc.camera, x, y, rng.uniform(40.0, 120.0), rng.uniform(0, 360))
        assert_same(g, shapely.Polygon(fp))


def test_outside_the_grid_and_degenerate_give_no_cells():
    g = grid()
    far = nadir_footprint(g.x0_m - 500.0, g.y0_m - 500.0, 30.0, 95.0, 53.4)
    assert len(cell_coverage(g, shapely.Polygon(far))[0]) == 0
    x, y = g.x0_m + 100.0, g.y0_m + 100.0
    for xy in ([(x, y), (x + 50.0, y), (x + 100.0, y)],                 # collinear
               [(x, y), (x + 50.0, y + 50.0), (x, y), (x + 50.0, y + 50.0)],
               [(x, y), (x, y), (x, y)]):
        for j_i_f in (convex_cell_coverage(g, np.array(xy)), cell_coverage(g, shapely.Polygon(xy))):
            assert len(j_i_f[0]) == 0 and len(j_i_f[2]) == 0


def test_non_convex_and_multipolygon_take_the_shapely_path():
    g = grid()
    x, y = g.x0_m + 100.0, g.y0_m + 100.0
    ell = shapely.Polygon([(x, y), (x + 130.0, y), (x + 130.0, y + 45.0), (x + 47.0, y + 45.0), (x + 47.0, y + 160.0),
                           (x, y + 160.0)])
    two = shapely.MultiPolygon([shapely.box(x, y, x + 33.0, y + 27.0), shapely.box(x + 200.0, y + 10.0, x + 260.0, y + 90.0)])
    holed = shapely.box(x, y, x + 200.0, y + 150.0).difference(shapely.box(x + 50.0, y + 40.0, x + 90.0, y + 77.0))
    for poly in (ell, two, holed):
        xy = shapely.get_coordinates(shapely.get_exterior_ring(poly)) if poly.geom_type == "Polygon" else None
        if xy is not None and poly is ell:
            assert not _convex_coverage_kernel(xy, g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny)[0]
            with pytest.raises(ValueError):
                convex_cell_coverage(g, xy)
        new, old = cell_coverage(g, poly), _cell_coverage_shapely(g, poly)
        assert all(np.array_equal(p, q) for p, q in zip(new, old))       # identical: the same code ran
        assert new[2].sum() * g.cell_area_m2 == pytest.approx(poly.area, rel=1e-12)
    # a self-intersecting ring that turns one way only (a pentagram) is not taken as convex
    ang = np.pi / 2 + np.arange(5) * 4 * np.pi / 5
    star = np.c_[x + 100.0 * np.cos(ang), y + 100.0 * np.sin(ang)]
    assert not _convex_coverage_kernel(star, g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny)[0]
    # nor one that doubles back on itself (a spike)
    spike = np.array([(x, y), (x + 100.0, y), (x + 100.0, y + 50.0), (x + 100.0, y + 120.0), (x + 100.0, y + 50.0),
                      (x, y + 50.0)])
    assert not _convex_coverage_kernel(spike, g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny)[0]


def test_collinear_vertices_still_convex():
    # a rectangle with extra vertices on its edges (as a clipped or unioned footprint has)
    g = grid()
    x, y = g.x0_m + 101.3, g.y0_m + 77.7
    xy = np.array([(x, y), (x + 40.0, y), (x + 95.0, y), (x + 95.0, y + 20.0), (x + 95.0, y + 53.4), (x, y + 53.4)])
    assert _convex_coverage_kernel(xy, g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny)[0]
    assert_same(g, shapely.Polygon(xy))


def test_per_pass_sensing_unchanged_on_both_paths():
    # per_pass: the first footprint (convex) goes the kernel way, the later differences
    # (non-convex or several pieces) the shapely way; the field matches shapely throughout
    g = grid()
    fp = [nadir_footprint(g.x0_m + 300.0 + 7.0 * k, g.y0_m + 200.0 + 24.0 * k, 10.0 * k, 95.0, 53.4) for k in range(6)]
    s = Sensor(g, 0.5, "per_pass")
    m_new = np.full(g.shape, 1.0 / (g.nx * g.ny))
    m_old = m_new.copy()
    for c in fp:
        eff = s.effective_polygon(3, c)
        for m, fn in ((m_new, cell_coverage), (m_old, _cell_coverage_shapely)):
            j, i, f = fn(g, eff)
            m[j, i] *= 1.0 - 0.5 * f
    assert np.abs(m_new - m_old).max() <= 1e-15


def test_deployment_disc_goes_the_kernel_way():
    # initial_uniform_disc's buffered circle (256 vertices, convex) uses the kernel too
    g = grid()
    disc = shapely.Point(g.x0_m + 377.7, g.y0_m + 301.2).buffer(180.0, quad_segs=64)
    assert_same(g, disc)
    small = shapely.Point(g.x0_m + 10.3, g.y0_m + 590.0).buffer(7.0, quad_segs=64)    # hangs over the edge
    assert_same(g, small)

"""Image sensing: exact footprint rasterisation, m *= (1 - r), per-image vs per-pass."""
from __future__ import annotations

import numpy as np
import pytest
import shapely

from services.gcs.field import ProbabilityField, cell_coverage
from services.gcs.sensing import Sensor, capture_footprint, nadir_footprint
from shared.domain import SeaGrid
from shared.scenario import load_scenario


def grid(nx=60, ny=60, cell=20.0, land=None):
    sea = np.ones((ny, nx), bool) if land is None else ~land
    return SeaGrid(0.0, 0.0, cell, nx, ny, sea)


@pytest.mark.parametrize("heading", [0.0, 17.0, 45.0, 90.0, 133.3, 271.0])
def test_footprint_area_exact(heading):
    g = grid()
    corners = nadir_footprint(601.3, 587.9, heading, 95.0, 53.4)
    j, i, frac = cell_coverage(g, shapely.Polygon(corners))
    assert frac.sum() * g.cell_area_m2 == pytest.approx(95.0 * 53.4, rel=1e-9)
    assert frac.max() <= 1.0 and frac.min() > 0
    # the rectangle's long side is across track
    th = np.radians(heading)
    across = corners[1] - corners[0]
    assert np.hypot(*across) == pytest.approx(95.0)
    assert np.dot(across, [np.sin(th), np.cos(th)]) == pytest.approx(0.0, abs=1e-9)


def test_camera_model_footprint_matches_nadir_rectangle():
    sc = load_scenario()
    for h in (0.0, 30.0, 200.0):
        a = capture_footprint(sc.camera, 10.0, -5.0, 75.0, h)
        b = nadir_footprint(10.0, -5.0, h, sc.camera.footprint_w_m, sc.camera.footprint_h_m)
        assert np.allclose(a, b, atol=1e-6)


def test_capture_removes_r_times_covered_mass():
    g = grid()
    m = np.where(g.sea, 1.0, 0.0)
    fld = ProbabilityField(g, m / m.sum())
    density = 1.0 / (g.nx * g.ny * g.cell_area_m2)
    s = Sensor(g, 0.68)
    res = s.apply(fld, 1, nadir_footprint(610.0, 610.0, 33.0, 95.0, 53.4))
    assert res.applied
    assert res.mass_removed == pytest.approx(0.68 * density * 95.0 * 53.4, rel=1e-9)
    assert fld.eta == pytest.approx(res.mass_removed, rel=1e-12)
    assert fld.total + fld.mass_sensed == pytest.approx(1.0, abs=1e-14)
    # a cell fully inside the footprint is multiplied by exactly (1 - r)
    j, i = g.cell_index(610.0, 610.0)
    assert fld.m[j, i] == pytest.approx((1 - 0.68) / (g.nx * g.ny))


def test_failed_capture_changes_nothing():
    g = grid()
    fld = ProbabilityField(g, np.full(g.shape, 1.0 / (g.nx * g.ny)))
    before = fld.m.copy()
    res = Sensor(g, 0.68).apply(fld, 1, nadir_footprint(600.0, 600.0, 0.0, 95.0, 53.4), success=False)
    assert not res.applied
    assert np.array_equal(before, fld.m)


def test_land_cells_untouched_and_coverage_on_sea_only():
    land = np.zeros((60, 60), bool)
    land[:, :30] = True
    g = grid(land=land)
    m = np.where(g.sea, 1.0, 0.0)
    fld = ProbabilityField(g, m / m.sum())
    Sensor(g, 1.0).apply(fld, 1, nadir_footprint(600.0, 600.0, 0.0, 95.0, 53.4))
    assert np.all(fld.m[~g.sea] == 0)
    # half the footprint lies on land: only the sea half is sensed
    assert fld.mass_sensed * m.sum() == pytest.approx(95.0 * 53.4 / 2 / g.cell_area_m2, rel=1e-9)


def test_per_pass_counts_the_overlap_once():
    g = grid()
    fp = [nadir_footprint(600.0, 500.0 + 24.0 * k, 0.0, 95.0, 53.4) for k in range(5)]
    fields = {}
    for model in ("per_image", "per_pass"):
        fld = ProbabilityField(g, np.full(g.shape, 1.0 / (g.nx * g.ny)))
        s = Sensor(g, 0.5, model)
        for c in fp:
            s.apply(fld, 7, c)
        fields[model] = fld
    union = shapely.union_all([shapely.Polygon(c) for c in fp]).area
    # per pass: every point of the swept strip multiplied once by (1 - r); cells split
    # between two images are multiplied by (1 - r f1)(1 - r f2) (m uniform within a cell),
    # slightly less than 1 - r (f1 + f2)
    once = 0.5 * union / g.cell_area_m2
    got = fields["per_pass"].mass_sensed * g.nx * g.ny
    assert once * 0.93 < got <= once
    assert fields["per_image"].mass_sensed > fields["per_pass"].mass_sensed


def test_detection_chance_uses_the_same_polygon():
    g = grid()
    s = Sensor(g, 0.68, "per_pass")
    p1 = s.effective_polygon(1, nadir_footprint(600.0, 600.0, 0.0, 95.0, 53.4))
    p2 = s.effective_polygon(1, nadir_footprint(600.0, 624.0, 0.0, 95.0, 53.4))
    pts = np.array([[600.0, 600.0], [600.0, 645.0], [800.0, 800.0]])
    assert s.detection_chance(p1, pts).tolist() == [0.68, 0.0, 0.0]
    # the second image adds a chance only where it is new
    assert s.detection_chance(p2, pts).tolist() == [0.0, 0.68, 0.0]

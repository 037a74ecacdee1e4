"""shared.scenario: the Valun Bay field trial as the paper describes it, times, lookups,
loading by name or path, and errors for what does not exist.

The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
import datetime as dt
import shutil

import numpy as np
import pytest

from shared.geo import haversine_m
from shared.scenario import load_scenario, resolve_scenario_path

SC = load_scenario("valun_bay")


def _positions(dep):
    lat = np.array([d.lat for d in dep.drifters])
    lon = np.array([d.lon for d in dep.drifters])
    return lat, lon


def test_identity_time_and_geometry():
    assert SC.name == "valun_bay" and SC.date == dt.date(2025, 6, 4) and SC.utc_offset_h == 2
    assert SC.coastline_path.exists() and SC.coastline_path.name == "cres_coastline_gshhg_f.geojson"
    assert SC.clock_to_unix("10:15") == dt.datetime(2025, 6, 4, 8, 15, tzinfo=dt.timezone.utc).timestamp()
    assert SC.unix_to_clock(SC.clock_to_unix("14:17:30")) == "14:17:30"
    lon_min, lat_min, lon_max, lat_max = SC.bbox_lonlat
    assert lon_min < SC.origin.lon < lon_max and lat_min < SC.origin.lat < lat_max
    assert SC.frame.to_enu(SC.origin.lat, SC.origin.lon) == pytest.approx((0, 0), abs=1e-6)
    assert SC.ais_udp_port == 10110 and SC.cell_m == 20.0


def test_twelve_drifters_in_two_deployments():
    assert [d.name for d in SC.drifter_deployments] == ["A", "B"]
    for dep in SC.drifter_deployments:
        assert len(dep.drifters) == 12 and len({d.mmsi for d in dep.drifters}) == 12
        roles = [d.role for d in dep.drifters]
        assert roles.count("fit") == 9 and roles.count("validation") == 3
        lat, lon = _positions(dep)
        x, y = SC.frame.to_enu(lat, lon)
        assert SC.grid.is_sea(x, y).all()  # every drifter starts in the water
        c = SC.deployment(dep.name).center
        dist = haversine_m(lat, lon, c.lat, c.lon)
        fit = np.array([r == "fit" for r in roles])
        near = fit & (dist < 600)
        assert near.sum() == 5                          # 5 near the targets
        assert (fit & (dist > 1500)).sum() == 4         # 4 spread over the bay
        assert SC.drifters_at(dep.time_s + 1).name == dep.name
    # the same 12 beacons are deployed twice
    a, b = SC.drifter_deployments
    assert [d.mmsi for d in a.drifters] == [d.mmsi for d in b.drifters]
    assert SC.drifters_at(a.time_s - 1) is None
    assert SC.unix_to_clock(a.time_s) == "10:10:00" and SC.unix_to_clock(b.time_s) == "14:12:00"


def test_targets_plus_pattern_and_distances():
    lu = SC.land_unit
    a, b = SC.deployments
    assert (a.name, SC.unix_to_clock(a.time_s), a.radius_m, a.n_targets) == ("A", "10:15:00", 300.0, 4)
    assert (b.name, SC.unix_to_clock(b.time_s), b.radius_m, b.n_targets) == ("B", "14:17:00", 250.0, 4)
    assert haversine_m(lu.lat, lu.lon, a.center.lat, a.center.lon) == pytest.approx(1400, abs=100)
    assert haversine_m(lu.lat, lu.lon, b.center.lat, b.center.lon) == pytest.approx(3750, abs=150)
    for d in (a, b):
        p = SC.target_positions_m(d.name)
        cx, cy = SC.frame.to_enu(d.center.lat, d.center.lon)
        r = np.hypot(p[:, 0] - cx, p[:, 1] - cy)
        assert p.shape == (4, 2) and np.all(r < d.radius_m) and np.allclose(r, r[0])
        # a plus: opposite targets are diametrically opposite, neighbours at right angles
        v = p - [cx, cy]
        assert np.allclose(v[0], -v[2]) and np.allclose(v[1], -v[3]) and abs(v[0] @ v[1]) < 1e-6
        assert SC.grid.is_sea(p[:, 0], p[:, 1]).all()
    # opposite sides of the bay as seen from the land unit
    xa, ya = SC.frame.to_enu(a.center.lat, a.center.lon)
    xb, yb = SC.frame.to_enu(b.center.lat, b.center.lon)
    xl, yl = SC.frame.to_enu(lu.lat, lu.lon)
    assert xb < xa < xl


def test_uavs_missions_camera():
    assert [u.id for u in SC.uavs] == [1, 2]
    for u in SC.uavs:
        assert (u.speed_mps, u.altitude_m) == (8.0, 75.0)
        assert haversine_m(u.launch.lat, u.launch.lon, SC.land_unit.lat, SC.land_unit.lon) < 50
    got = [(m.id, SC.unix_to_clock(m.start_s), SC.unix_to_clock(m.end_s), m.deployment, m.uavs) for m in SC.missions]
    assert got == [(1, "11:20:00", "11:45:00", "A", (1, 2)), (2, "12:00:00", "12:10:00", "A", (1, 2)),
                   (3, "14:45:00", "15:05:00", "B", (1,))]
    assert SC.mission(3).duration_s == 1200.0
    cam = SC.camera
    assert (cam.footprint_w_m, cam.footprint_h_m, cam.interval_s) == (95.0, 53.4, 3.0)
    # the pinhole model reproduces the footprint at the nominal altitude
    assert 2 * 75.0 * np.tan(cam.hfov_rad / 2) == pytest.approx(95.0)
    assert 2 * 75.0 * np.tan(cam.vfov_rad / 2) == pytest.approx(53.4)
    assert cam.focal_px == pytest.approx(cam.image_w_px / 2 / (47.5 / 75.0))
    assert SC.hedac.alpha == 5000.0 and SC.hedac.beta == 0.1
    assert SC.flow.T_u_s == 600.0
    assert SC.search.category == "FV-DEBRIS"


def test_lookups_fail_clearly():
    with pytest.raises(KeyError, match="no mission 7"):
        SC.mission(7)
    with pytest.raises(KeyError, match="no target deployment"):
        SC.deployment("Z")
    with pytest.raises(KeyError, match="no UAV"):
        SC.uav(5)
    with pytest.raises(FileNotFoundError):
        load_scenario("atlantis")


def test_load_by_path_resolves_relative_coastline(tmp_path):
    src = resolve_scenario_path("valun_bay")
    (tmp_path / "data").mkdir()
    shutil.copy(src.parent / "data" / "cres_coastline_gshhg_f.geojson", tmp_path / "data")
    text = src.read_text().replace('name = "valun_bay"', 'name = "copy_bay"')
    (tmp_path / "copy.toml").write_text(text)
    sc = load_scenario(tmp_path / "copy.toml")
    assert sc.name == "copy_bay" and sc.coastline_path == (tmp_path / "data" / "cres_coastline_gshhg_f.geojson")
    assert sc.grid.shape == SC.grid.shape

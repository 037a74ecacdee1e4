"""Georeferencing geometry: pixel -> lat/lon from the capture's pose."""
from __future__ import annotations

import math

import numpy as np
import pytest

from services.detector.georef import error_table, georef_error_m, latlon_to_pixel, pixel_to_latlon
from shared.camera import ground_to_pixel, image_size_px, nadir_quaternion
from shared.geo import haversine_m
from shared.scenario import load_scenario


@pytest.fixture(scope="module")
def sc():
    return load_scenario("valun_bay")


@pytest.mark.parametrize("heading,pitch,roll", [(0, -90, 0), (37, -90, 0), (210, -87, 2), (300, -92, -3)])
def test_exact_telemetry_within_3m(sc, heading, pitch, roll):
    """Targets placed in the scenario's ENU frame, projected into the image, brought back
    to lat/lon from the capture telemetry: error <= 3 m at 75 m (it is ~mm)."""
    cam, frame = sc.camera, sc.frame
    rng = np.random.default_rng(heading)
    uav_x, uav_y = 1500.0, -2200.0
    lat, lon = frame.to_latlon(uav_x, uav_y)
    q = nadir_quaternion(heading, pitch, roll)
    gx = uav_x + rng.uniform(-45, 45, 50)
    gy = uav_y + rng.uniform(-25, 25, 50)
    for w in (cam.image_w_px, cam.render_w_px):
        u, v = ground_to_pixel(cam, gx, gy, uav_x, uav_y, 75.0, q, image_w_px=w)
        W, H = image_size_px(cam, w)
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        assert inside.sum() > 30
        la, lo = pixel_to_latlon(cam, u[inside], v[inside], lat, lon, 75.0, q, image_w_px=w)
        tla, tlo = frame.to_latlon(gx[inside], gy[inside])
        err = haversine_m(la, lo, tla, tlo)
        assert err.max() <= 3.0
        assert err.max() < 0.05


def test_inverse_and_heading_fallback(sc):
    cam = sc.camera
    lat, lon = 44.93, 14.37
    q = nadir_quaternion(123.0)
    la, lo = pixel_to_latlon(cam, 100.0, 2000.0, lat, lon, 75.0, q)
    u, v = latlon_to_pixel(cam, la, lo, lat, lon, 75.0, q)
    assert abs(u - 100.0) < 1e-3 and abs(v - 2000.0) < 1e-3
    # no quaternion in the telemetry: a nadir camera at the heading
    la2, lo2 = pixel_to_latlon(cam, 100.0, 2000.0, lat, lon, 75.0, np.zeros(0), heading_deg=123.0)
    assert haversine_m(la, lo, la2, lo2) < 1e-3
    # the top of the image looks ahead: heading 90 -> image top is east of the UAV
    la3, lo3 = pixel_to_latlon(cam, cam.image_w_px / 2, 0.0, lat, lon, 75.0, nadir_quaternion(90.0))
    assert lo3 > lon and abs(la3 - lat) < 1e-6


def test_error_growth(sc):
    cam = sc.camera
    assert georef_error_m(cam)["max_m"] < 1e-9
    h = [georef_error_m(cam, heading_err_deg=d)["max_m"] for d in (1, 2, 5, 10)]
    a = [georef_error_m(cam, alt_err_m=d)["max_m"] for d in (1, 2, 5, 10)]
    assert all(x < y for x, y in zip(h, h[1:])) and all(x < y for x, y in zip(a, a[1:]))
    corner_r = math.hypot(cam.footprint_w_m / 2, cam.footprint_h_m / 2)
    assert h[0] == pytest.approx(2 * corner_r * math.sin(math.radians(0.5)), rel=0.02)   # ~0.95 m
    assert a[2] == pytest.approx(corner_r * 5 / 75, rel=0.02)                            # ~3.6 m
    assert georef_error_m(cam, heading_err_deg=10)["centre_m"] < 1e-6  # rotation about nadir
    tilt = georef_error_m(cam, attitude_err_deg=1.0)["centre_m"]
    assert tilt == pytest.approx(75 * math.tan(math.radians(1)), rel=0.05)
    rows = error_table(cam)
    assert len(rows) == 25 and rows[0]["max_m"] == 0.0

"""shared.geo: the mission's ENU frame (round trip, accuracy against geodesics and
haversine), course/speed conversions, position validity."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyproj import Geod

from shared.geo import (KNOT_MPS, LocalFrame, course_speed_to_enu, enu_to_course_speed, haversine_m,
                        valid_latlon)

FRAME = LocalFrame(44.936, 14.365)
GEOD = Geod(ellps="WGS84")


def test_origin_and_axes():
    assert FRAME.to_enu(44.936, 14.365) == pytest.approx((0.0, 0.0), abs=1e-6)
    x, y = FRAME.to_enu(44.936, 14.375)   # east of the origin
    assert x > 0 and abs(y) < 1.0
    x, y = FRAME.to_enu(44.946, 14.365)   # north
    assert y == pytest.approx(1111.8, abs=2.0) and abs(x) < 1e-6


@settings(max_examples=200, deadline=None)
@given(st.floats(-10_000, 10_000), st.floats(-10_000, 10_000))
def test_round_trip_enu_latlon_enu(x, y):
    lat, lon = FRAME.to_latlon(x, y)
    x2, y2 = FRAME.to_enu(lat, lon)
    assert abs(x2 - x) < 1e-6 and abs(y2 - y) < 1e-6


def test_round_trip_arrays_keep_shape():
    lat = np.linspace(44.90, 44.97, 12).reshape(3, 4)
    lon = np.linspace(14.32, 14.41, 12).reshape(3, 4)
    x, y = FRAME.to_enu(lat, lon)
    assert x.shape == (3, 4)
    lat2, lon2 = FRAME.to_latlon(x, y)
    assert np.abs(lat2 - lat).max() < 1e-10 and np.abs(lon2 - lon).max() < 1e-10


def test_enu_distances_match_geodesics_and_haversine():
    rng = np.random.default_rng(1)
    lat = 44.936 + rng.uniform(-0.05, 0.05, (200, 2))
    lon = 14.365 + rng.uniform(-0.07, 0.07, (200, 2))
    x, y = FRAME.to_enu(lat, lon)
    d_enu = np.hypot(x[:, 1] - x[:, 0], y[:, 1] - y[:, 0])
    _, _, d_geod = GEOD.inv(lon[:, 0], lat[:, 0], lon[:, 1], lat[:, 1])
    # the local transverse Mercator keeps scale error far below GPS noise within the box
    assert np.max(np.abs(d_enu - d_geod)) < 0.05
    d_hav = haversine_m(lat[:, 0], lon[:, 0], lat[:, 1], lon[:, 1])
    # the sphere differs from the ellipsoid by a few tenths of a percent at most
    assert np.max(np.abs(d_enu - d_hav) / np.maximum(d_hav, 1.0)) < 0.005


def test_haversine_known_values():
    assert haversine_m(0.0, 0.0, 0.0, 1.0) == pytest.approx(2 * math.pi * 6_371_008.8 / 360, rel=1e-9)
    assert haversine_m(44.9, 14.3, 44.9, 14.3) == 0.0
    assert haversine_m(np.zeros(3), np.zeros(3), np.ones(3), np.zeros(3)).shape == (3,)


@pytest.mark.parametrize("course,ve,vn", [(0, 0, 1), (90, 1, 0), (180, 0, -1), (270, -1, 0)])
def test_course_speed_enu(course, ve, vn):
    e, n = course_speed_to_enu(course, 1.0)
    assert (e, n) == pytest.approx((ve, vn), abs=1e-12)
    c, s = enu_to_course_speed(ve, vn)
    assert c == pytest.approx(course % 360) and s == pytest.approx(1.0)


@given(st.floats(0, 359.999), st.floats(0.01, 20))
def test_course_speed_round_trip(course, speed):
    c, s = enu_to_course_speed(*course_speed_to_enu(course, speed))
    assert s == pytest.approx(speed, rel=1e-9)
    assert min(abs(c - course), 360 - abs(c - course)) < 1e-6


def test_valid_latlon_and_bad_origin():
    assert valid_latlon(44.9, 14.3)
    assert not valid_latlon(91.0, 0.0) and not valid_latlon(0.0, -181.0)
    assert not valid_latlon(math.nan, 0.0) and not valid_latlon(0.0, math.inf)
    assert KNOT_MPS == pytest.approx(0.514444, rel=1e-5)
    with pytest.raises(ValueError):
        LocalFrame(95.0, 0.0)

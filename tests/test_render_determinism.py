"""The shared image renderer: deterministic per seed, labels from the real geometry."""
from __future__ import annotations

import math

import numpy as np
import pytest

from shared.camera import ground_to_pixel, image_size_px, nadir_quaternion
from shared.scenario import load_scenario
from shared.render import SceneObject, render_capture


@pytest.fixture(scope="module")
def camera():
    return load_scenario("valun_bay").camera


def _scene():
    return [SceneObject("target", 5.0, 3.0, 30.0, 0), SceneObject("drifter", -12.0, -4.0, 0.0, 1),
            SceneObject("boat", 20.0, -10.0, 120.0, 2), SceneObject("target", 500.0, 0.0, 0.0, 3)]


def test_same_seed_same_image(camera):
    q = nadir_quaternion(40.0)
    a, la = render_capture(camera, 0.0, 0.0, 75.0, q, _scene(), seed=11, width_px=660)
    b, lb = render_capture(camera, 0.0, 0.0, 75.0, q, _scene(), seed=11, width_px=660)
    assert a.dtype == np.uint8 and a.shape == (*image_size_px(camera, 660)[::-1], 3)
    assert np.array_equal(a, b)
    assert la == lb
    c, _ = render_capture(camera, 0.0, 0.0, 75.0, q, _scene(), seed=12, width_px=660)
    assert not np.array_equal(a, c)


def test_labels_follow_the_camera_geometry(camera):
    q = nadir_quaternion(75.0, -88.0, 1.5)
    objs = _scene()
    for w in (660, 1320):
        img, labels = render_capture(camera, 100.0, 50.0, 75.0, q, [SceneObject(o.kind, o.x_m + 100, o.y_m + 50,
                                     o.heading_deg, o.object_id) for o in objs], seed=3, width_px=w)
        by_id = {l.object_id: l for l in labels}
        assert 3 not in by_id  # 500 m away: outside the footprint
        assert {0, 1, 2} <= set(by_id)
        for o in objs[:2]:
            u, v = ground_to_pixel(camera, o.x_m + 100, o.y_m + 50, 100.0, 50.0, 75.0, q, image_w_px=w)
            lab = by_id[o.object_id]
            assert abs((lab.x_min + lab.x_max) / 2 - u) < 0.6 and abs((lab.y_min + lab.y_max) / 2 - v) < 0.6
        board = by_id[0]
        gsd = 95.0 * (75.0 / 75.0) / w
        # a 0.5 m square rotated by ~30-75 deg relative to the image spans 0.5..0.71 m
        assert 0.5 / gsd * 0.95 < board.x_max - board.x_min < 0.5 * math.sqrt(2) / gsd * 1.05


def test_board_is_yellow_where_labelled(camera):
    q = nadir_quaternion(0.0)
    img, labels = render_capture(camera, 0.0, 0.0, 75.0, q, [SceneObject("target", 0.0, 0.0, 10.0)], seed=5,
                                 width_px=1320, distractors=False)
    lab = labels[0]
    cx, cy = int((lab.x_min + lab.x_max) / 2), int((lab.y_min + lab.y_max) / 2)
    b, g, r = img[cy, cx].astype(int)
    assert r > 120 and g > 100 and b < min(r, g) - 40

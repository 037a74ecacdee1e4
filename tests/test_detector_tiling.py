"""Tiled inference: tiles cover the frame, cores partition it, and an object on a tile
border is reported once (shipped weights)."""
from __future__ import annotations

import numpy as np
import pytest

from services.detector.tiling import WEIGHTS_PATH, Det, Detector, _cores, nms, tile_grid


@pytest.mark.parametrize("w,h,tile,ov", [(5280, 2970, 1024, 96), (1320, 742, 1024, 96), (1000, 600, 256, 64)])
def test_tiles_cover_and_cores_partition(w, h, tile, ov):
    tiles = tile_grid(w, h, tile, ov)
    cov = np.zeros((h, w), np.int32)
    own = np.zeros((h, w), np.int32)
    for (x0, y0, x1, y1), (cx0, cy0, cx1, cy1) in zip(tiles, _cores(tiles, w, h)):
        assert x1 - x0 <= tile and y1 - y0 <= tile
        cov[y0:y1, x0:x1] += 1
        own[int(cy0):int(cy1), int(cx0):int(cx1)] += 1
        # the core stays at least overlap/2 inside every interior tile edge
        assert (x0 == 0 or cx0 - x0 >= ov / 2 - 1) and (x1 == w or x1 - cx1 >= ov / 2 - 1)
    assert cov.min() >= 1
    assert own.min() == 1 and own.max() == 1
    xs = sorted({t[0] for t in tiles})
    ends = sorted({t[2] for t in tiles})
    assert all(e - s >= ov for s, e in zip(xs[1:], ends[:-1]))
    # no more tiles than tiles of the full length would take, and no longer than needed
    for n_px, starts in ((w, xs), (h, sorted({t[1] for t in tiles}))):
        assert len(starts) == (1 if n_px <= tile else -(-(n_px - ov) // (tile - ov)))


def test_tiles_are_only_as_long_as_the_overlap_needs():
    tiles = tile_grid(5280, 2970, 1056, 96)
    assert {t[2] - t[0] for t in tiles} == {960} and {t[3] - t[1] for t in tiles} == {1056}
    assert len(tiles) == 18
    assert {t[2] - t[0] for t in tile_grid(1320, 742, 1056, 96)} == {720}


def test_nms_merges_duplicates_only_within_a_class():
    a = Det("target", 0.9, 10, 10, 40, 40)
    b = Det("target", 0.8, 12, 11, 41, 42)
    c = Det("drifter", 0.7, 12, 11, 41, 42)
    d = Det("target", 0.6, 100, 100, 130, 130)
    out = nms([a, b, c, d])
    assert [x.score for x in out] == [0.9, 0.7, 0.6]


@pytest.mark.skipif(not WEIGHTS_PATH.exists(), reason="no shipped weights")
def test_board_on_a_tile_border_is_detected_once():
    from services.detector.data import altitude_for_gsd
    from shared.camera import ground_sampling_distance_m, nadir_quaternion, pixel_to_ground_enu
    from shared.scenario import load_scenario
    from shared.render import SceneObject, render_capture

    cam = load_scenario("valun_bay").camera
    w = 1320
    alt = altitude_for_gsd(cam, 0.018, w)   # full-resolution scale on a smaller frame
    gsd = ground_sampling_distance_m(cam, alt, w)
    det = Detector(tile=320, overlap=64, threads=1)
    tiles = tile_grid(w, 742, det.tile, det.overlap)
    cores = _cores(tiles, w, 742)
    q = nadir_quaternion(0.0)
    # boards centred on core borders (seen by two or four tiles), one on a corner
    border_x = sorted({c[2] for c in cores})[:3]
    border_y = sorted({c[3] for c in cores})[0]
    pts = [(border_x[0], 200.0), (border_x[1], 500.0), (border_x[2], border_y), (660.0, border_y)]
    objs = []
    for i, (u, v) in enumerate(pts):
        gx, gy = pixel_to_ground_enu(cam, u, v, 0.0, 0.0, alt, q, image_w_px=w)
        objs.append(SceneObject("target", float(gx), float(gy), 20.0 * i, i))
    hits = 0
    for seed in (101, 102):
        img, labels = render_capture(cam, 0.0, 0.0, alt, q, objs, seed=seed, width_px=w)
        dets = [d for d in det.detect(img, gsd_m=gsd) if d.cls == "target"]
        for lab in labels:
            cx, cy = (lab.x_min + lab.x_max) / 2, (lab.y_min + lab.y_max) / 2
            near = [d for d in dets if abs(d.center[0] - cx) < 20 and abs(d.center[1] - cy) < 20]
            assert len(near) <= 1, f"board {lab.object_id} reported {len(near)} times"
            hits += len(near)
    assert hits >= 7  # and found (8 boards in all)


def test_bench_keeps_up_with_two_uavs_when_a_frame_takes_at_most_half_the_interval():
    from services.detector.bench import keeps_up

    assert keeps_up(1.5, 2, 3.0) == {"s_per_frame": 1.5, "utilisation": 1.0, "keeps_up": True, "max_s_per_frame": 1.5}
    assert not keeps_up(1.6, 2, 3.0)["keeps_up"] and keeps_up(1.6, 1, 3.0)["keeps_up"]


def test_inference_model_folds_batchnorm_without_changing_the_outputs():
    import torch

    from services.detector.model import CenterNetSmall
    from services.detector.tiling import inference_model

    torch.manual_seed(0)
    model = CenterNetSmall()
    model.train()
    model(torch.rand(2, 3, 128, 128))          # running statistics that are not the identity
    model.eval()
    fused = inference_model(model)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())   # the model itself is untouched
    x = torch.rand(1, 3, 160, 96)
    with torch.inference_mode():
        a, b = model(x), fused(x)
    for k in ("heatmap", "size", "offset"):
        assert torch.allclose(a[k], b[k], atol=1e-4, rtol=1e-4)
    # B, G, R input: the first convolution and the colour mean permuted, the same function
    bgr = inference_model(model, bgr_input=True)
    with torch.inference_mode():
        c = bgr(x.flip(1).contiguous(memory_format=torch.channels_last))
    for k in ("heatmap", "size", "offset"):
        assert torch.allclose(a[k], c[k], atol=1e-4, rtol=1e-4)


@pytest.mark.skipif(not WEIGHTS_PATH.exists(), reason="no shipped weights")
def test_tiles_on_worker_threads_give_the_same_detections():
    import torch

    from services.detector.evaluate import TEST_SEED0, render_heldout
    from shared.scenario import load_scenario

    cam = load_scenario("valun_bay").camera
    img, _, gsd = render_heldout(cam, TEST_SEED0, cam.render_w_px)
    threads = torch.get_num_threads()
    one = Detector(workers=1, tile=320, overlap=64)
    two = Detector(workers=2, tile=320, overlap=64)
    try:
        a, b = one.detect(img, gsd_m=gsd), two.detect(img, gsd_m=gsd)
    finally:
        two.close()
    assert torch.get_num_threads() == threads     # the workers' one torch thread is theirs alone
    assert len(a) == len(b) > 0
    for d, e in zip(a, b):
        assert d.cls == e.cls and abs(d.score - e.score) < 1e-3 and np.allclose(d.box, e.box, atol=0.1)

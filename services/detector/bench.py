"""``valun bench detector``: seconds per full-resolution frame, and whether the detector
keeps up with the UAVs.

Renders one 5280 x 2970 held-out frame and times ``Detector.detect`` on it (tiled fine
pass + coarse boat pass, decoding and merging included, image loading excluded) on
``--threads`` CPU threads (default 2), in float32 and in bfloat16, and on CUDA when a
GPU is present, with the tiles on ``--threads`` worker threads of one torch thread each
(the detector's CPU default), and in float32 once more with the tiles in sequence on
all the threads (``fp32_tiles_in_sequence``, the earlier default). Also times a frame
at the simulator's rendering width and the renderer.

Two figures per precision (``goals``):

- seconds per full frame against the goal ``GOAL_S_PER_FRAME`` (1.5 s on 2 CPU threads,
  issue 15);
- keeping up: ``--uavs`` UAVs (default 2) each take one image per ``camera.interval_s``
  (3 s), so one detector on these threads must finish an image in interval / uavs; the
  utilisation ``uavs * s_per_frame / interval`` is below 1 when it keeps up (a queue
  would otherwise grow without bound).

Prints one JSON document.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

GOAL_S_PER_FRAME = 1.5   # seconds per full frame on 2 CPU threads (issue 15)


def _time(fn, repeat: int) -> dict[str, float]:
    fn()  # warm-up (allocations, oneDNN kernel selection)
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return {"median_s": round(float(np.median(ts)), 3), "min_s": round(float(np.min(ts)), 3), "runs": repeat}


def keeps_up(s_per_frame: float, uavs: int, interval_s: float) -> dict:
    """Whether one detector taking ``s_per_frame`` per image keeps up with ``uavs`` UAVs
    each taking an image every ``interval_s``: utilisation uavs * s / interval <= 1."""
    util = uavs * s_per_frame / interval_s
    return {"s_per_frame": s_per_frame, "utilisation": round(util, 3), "keeps_up": bool(util <= 1.0),
            "max_s_per_frame": round(interval_s / uavs, 3)}


def _same(a, b, iou_min: float = 0.5) -> str:
    """How many detections of b match one of a (same class, IoU >= iou_min): 'k/n'."""
    from services.detector.tiling import iou

    box = lambda d: np.array([d.x_min, d.y_min, d.x_max, d.y_max], float)  # noqa: E731
    k = sum(any(x.cls == y.cls and float(iou(box(x), box(y))[0, 0]) >= iou_min for x in a) for y in b)
    return f"{k}/{len(b)} (fp32 {len(a)})"


def main(argv: list[str]) -> int:
    from services.detector.evaluate import TEST_SEED0, render_heldout
    from services.detector.tiling import Detector, tile_grid
    from shared.scenario import load_scenario

    ap = argparse.ArgumentParser(prog="valun bench detector")
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--tile", type=int, default=1056)
    ap.add_argument("--weights", default="")
    ap.add_argument("--uavs", type=int, default=2, help="UAVs whose images one detector must keep up with")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    cam = load_scenario(a.scenario).camera
    interval_s = float(cam.interval_s)
    t0 = time.perf_counter()
    img, labels, gsd = render_heldout(cam, TEST_SEED0)
    render_full_s = time.perf_counter() - t0
    small, _, gsd_small = render_heldout(cam, TEST_SEED0, cam.render_w_px)
    t0 = time.perf_counter()
    render_heldout(cam, TEST_SEED0 + 1, cam.render_w_px)
    render_small_s = time.perf_counter() - t0
    tiles = tile_grid(img.shape[1], img.shape[0], a.tile, 96)
    res: dict = {"frame_px": [img.shape[1], img.shape[0]], "threads": a.threads, "goal_s_per_frame": GOAL_S_PER_FRAME,
                 "uavs": a.uavs, "image_interval_s": interval_s,
                 "tile_px": a.tile, "tiles": len(tiles),
                 "tile_size_px": sorted({(t[2] - t[0], t[3] - t[1]) for t in tiles}),
                 "cpu": {}, "render_s": {"full": round(render_full_s, 3), "sim_width": round(render_small_s, 3)}}
    dets = {}
    for name, bf16 in (("fp32", False), ("bf16", True)):
        det = Detector(a.weights or None, device="cpu", tile=a.tile, bf16=bf16)
        res["workers"] = det.workers
        r = _time(lambda: det.detect(img, gsd_m=gsd), a.repeat)
        dets[name] = det.detect(img, gsd_m=gsd)
        r["detections"] = len(dets[name])
        res["cpu"][name] = r
    res["cpu"]["bf16"]["same_detections_as_fp32"] = _same(dets["fp32"], dets["bf16"])
    # the same frame with the tiles one after another on every thread (intra-op only)
    det = Detector(a.weights or None, device="cpu", tile=a.tile, workers=1)
    res["cpu"]["fp32_tiles_in_sequence"] = _time(lambda: det.detect(img, gsd_m=gsd), a.repeat)
    det = Detector(a.weights or None, device="cpu", tile=a.tile)
    res["cpu"]["sim_width_fp32"] = _time(lambda: det.detect(small, gsd_m=gsd_small), a.repeat)
    res["seconds_per_frame_cpu"] = res["cpu"]["fp32"]["median_s"]
    res["goals"] = {name: keeps_up(res["cpu"][k]["median_s"], a.uavs, interval_s)
                    for name, k in (("full_fp32", "fp32"), ("full_bf16", "bf16"), ("sim_width_fp32", "sim_width_fp32"))}
    for name in ("full_fp32", "full_bf16"):
        res["goals"][name]["meets_s_per_frame_goal"] = res["cpu"][name[5:]]["median_s"] <= GOAL_S_PER_FRAME
    if torch.cuda.is_available():
        res["cuda"] = {}
        for name, bf16 in (("fp32", False), ("bf16", True)):
            det = Detector(a.weights or None, device="cuda", tile=a.tile, batch=8, bf16=bf16)

            def run():
                det.detect(img, gsd_m=gsd)
                torch.cuda.synchronize()
            res["cuda"][name] = _time(run, a.repeat)
        res["cuda"]["device"] = torch.cuda.get_device_name(0)
    else:
        res["cuda"] = None
    print(json.dumps(res, indent=2))
    return 0

"""``valun bench detector``: seconds per full-resolution frame.

Renders one 5280 x 2970 held-out frame and times ``Detector.detect`` on it (tiled fine
pass + coarse boat pass, decoding and merging included, image loading excluded) on
``--threads`` CPU threads (default 2; target <= 3 s per frame, the camera interval),
in float32 and in bfloat16, and on CUDA when a GPU is present. Also times a frame at the
simulator's rendering width and the renderer itself. Prints one JSON document.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

TARGET_S = 3.0


def _time(fn, repeat: int) -> dict[str, float]:
    fn()  # warm-up (allocations, oneDNN kernel selection)
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return {"median_s": round(float(np.median(ts)), 3), "min_s": round(float(np.min(ts)), 3), "runs": repeat}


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
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    cam = load_scenario(a.scenario).camera
    t0 = time.perf_counter()
    img, labels, gsd = render_heldout(cam, TEST_SEED0)
    render_full_s = time.perf_counter() - t0
    small, _, gsd_small = render_heldout(cam, TEST_SEED0, cam.render_w_px)
    t0 = time.perf_counter()
    render_heldout(cam, TEST_SEED0 + 1, cam.render_w_px)
    render_small_s = time.perf_counter() - t0
    res: dict = {"frame_px": [img.shape[1], img.shape[0]], "threads": a.threads, "target_s": TARGET_S,
                 "tile_px": a.tile, "tiles": len(tile_grid(img.shape[1], img.shape[0], a.tile, 96)),
                 "cpu": {}, "render_s": {"full": round(render_full_s, 3), "sim_width": round(render_small_s, 3)}}
    for name, bf16 in (("fp32", False), ("bf16", True)):
        det = Detector(a.weights or None, device="cpu", tile=a.tile, bf16=bf16)
        r = _time(lambda: det.detect(img, gsd_m=gsd), a.repeat)
        r["detections"] = len(det.detect(img, gsd_m=gsd))
        res["cpu"][name] = r
    det = Detector(a.weights or None, device="cpu", tile=a.tile)
    res["cpu"]["sim_width_fp32"] = _time(lambda: det.detect(small, gsd_m=gsd_small), a.repeat)
    res["seconds_per_frame_cpu"] = res["cpu"]["fp32"]["median_s"]
    res["meets_target_cpu"] = res["seconds_per_frame_cpu"] <= TARGET_S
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

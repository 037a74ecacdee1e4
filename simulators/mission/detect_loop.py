"""Detector in the loop for ``valun simulate`` / ``valun bench strategies --detector``.

Instead of a draw with the true detection probability, a successful image is rendered
(shared.render.render_capture, at the camera's ``render_w_px`` as the simulated
UAVs deliver them, seeded by mission seed and capture) with the true targets in view, and
the shipped detector (services.detector.tiling.Detector through
services.detector.service.detections_for_capture: tiled inference and georeferencing, as
the live detector service) decides: a true target counts as found when a ``target``
detection is georeferenced within ``match_radius_m`` (the report's 20 m) of it. Images
without a true target in their footprint are not rendered (their detections cannot find
a target; the detector's false alarms are not scored here), which keeps the mode to a few
renders per minute of search.
"""
from __future__ import annotations

import numpy as np
import shapely

from services.gcs.sensing import capture_footprint
from shared.camera import nadir_quaternion


class DetectorInLoop:
    def __init__(self, scenario, seed: int, weights: str | None = None, threads: int = 1,
                 match_radius_m: float = 20.0) -> None:
        from services.detector.tiling import Detector

        self.sc, self.seed, self.match_radius_m = scenario, int(seed), float(match_radius_m)
        self.detector = Detector(weights, device="cpu", threads=threads)
        self.rendered = 0
        self.found = 0

    def __call__(self, cap, targets_xy_m: np.ndarray) -> np.ndarray:
        from services.detector.service import detections_for_capture
        from shared.render import SceneObject, render_capture

        sc = self.sc
        xy = np.atleast_2d(np.asarray(targets_xy_m, float))
        x, y = sc.frame.to_enu(cap.lat, cap.lon)
        corners = capture_footprint(sc.camera, x, y, cap.alt_m, cap.heading_deg)
        poly = shapely.Polygon(corners)
        inside = shapely.contains_xy(poly, xy[:, 0], xy[:, 1])
        hits = np.zeros(len(xy), bool)
        if not inside.any():
            return hits
        q = nadir_quaternion(cap.heading_deg)
        objs = [SceneObject("target", float(xy[n, 0]), float(xy[n, 1]), float((n * 37) % 90), object_id=int(n))
                for n in np.flatnonzero(inside)]
        img, _ = render_capture(sc.camera, x, y, cap.alt_m, q, objs, seed=self.seed * 1_000_003 + cap.image_index
                                * 7 + cap.uav_id, width_px=sc.camera.render_w_px)
        self.rendered += 1
        cap_q = type(cap)(**{**cap.__dict__, "q_wxyz": q})
        dets = [d for d in detections_for_capture(self.detector, sc.camera, cap_q, img) if d.cls == "target"]
        if dets:
            dxy = np.array([sc.frame.to_enu(d.lat, d.lon) for d in dets], float)
            for n in np.flatnonzero(inside):
                if np.min(np.hypot(*(dxy - xy[n]).T)) <= self.match_radius_m:
                    hits[n] = True
        self.found += int(hits.sum())
        return hits

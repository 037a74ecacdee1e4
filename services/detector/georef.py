"""Georeferencing: image pixel -> latitude/longitude on the sea surface.

The ray through a pixel is intersected with the sea (a plane at the camera's height
``alt_m`` below it) with the scenario camera's pinhole model (shared.camera), from the
UAV's position and gimbal attitude at the capture; ENU metres are converted to WGS84
through a local transverse Mercator frame at the capture point (shared.geo), whose
scale error is negligible over an image footprint.

``georef_error_m`` tells how far a pixel's ground point moves for a given heading,
attitude or altitude error of the telemetry (the geometry's error budget).
"""
from __future__ import annotations

import math

import numpy as np

from shared.camera import ground_to_pixel, image_size_px, nadir_quaternion, pixel_to_ground_enu
from shared.geo import LocalFrame
from shared.scenario import CameraSpec


def capture_attitude(q_wxyz, heading_deg: float) -> np.ndarray:
    """The capture's gimbal quaternion, or a nadir one at ``heading_deg`` when the
    telemetry carries none (missing, zero or non-finite)."""
    q = np.asarray(q_wxyz if q_wxyz is not None else [], float).reshape(-1)
    if q.size == 4 and np.all(np.isfinite(q)) and np.linalg.norm(q) > 1e-6:
        return q / np.linalg.norm(q)
    if not math.isfinite(heading_deg):
        raise ValueError("capture has neither an attitude quaternion nor a heading")
    return nadir_quaternion(heading_deg)


def pixel_to_latlon(camera: CameraSpec, u_px, v_px, lat: float, lon: float, alt_m: float, q_wxyz,
                    heading_deg: float = math.nan, image_w_px: int | None = None):
    """Pixel(s) of an image ``image_w_px`` wide (default the camera's full width) taken
    at (lat, lon, alt_m above the sea) with gimbal attitude ``q_wxyz`` (FRD -> NED) ->
    (lat, lon) degrees. Pixels whose ray misses the sea give NaN."""
    frame = LocalFrame(lat, lon)
    q = capture_attitude(q_wxyz, heading_deg)
    e, n = pixel_to_ground_enu(camera, u_px, v_px, 0.0, 0.0, alt_m, q, image_w_px=image_w_px)
    e, n = np.asarray(e, float), np.asarray(n, float)
    ok = np.isfinite(e) & np.isfinite(n)
    la = np.full(e.shape, np.nan)
    lo = np.full(e.shape, np.nan)
    if np.any(ok):
        a, b = frame.to_latlon(e[ok], n[ok])
        la[ok], lo[ok] = a, b
    if la.ndim == 0:
        return float(la), float(lo)
    return la, lo


def latlon_to_pixel(camera: CameraSpec, plat, plon, lat: float, lon: float, alt_m: float, q_wxyz,
                    heading_deg: float = math.nan, image_w_px: int | None = None):
    """Inverse of ``pixel_to_latlon``: sea point(s) (lat, lon) -> pixel (u, v)."""
    frame = LocalFrame(lat, lon)
    q = capture_attitude(q_wxyz, heading_deg)
    gx, gy = frame.to_enu(plat, plon)
    return ground_to_pixel(camera, gx, gy, 0.0, 0.0, alt_m, q, image_w_px=image_w_px)


def georef_error_m(camera: CameraSpec, alt_m: float = 75.0, heading_err_deg: float = 0.0,
                   alt_err_m: float = 0.0, attitude_err_deg: float = 0.0, heading_deg: float = 0.0,
                   n: int = 9) -> dict[str, float]:
    """How far the georeferenced point moves (m) when the telemetry's heading, altitude
    or camera tilt is off by the given amounts, over an n x n grid of
    pixels of a nadir image from ``alt_m``: ``{"mean_m", "max_m", "centre_m"}``.

    For a nadir camera a heading error rotates the footprint about the nadir point (error
    2 r sin(dh/2) at distance r from it: ~0.95 m per degree at the corners from 75 m), an
    altitude error scales it (r * da / alt: 3.6 m at the corners for 5 m), a tilt error
    shifts it (~alt * tan(dt): 1.3 m per degree)."""
    w, h = image_size_px(camera)
    uu, vv = np.meshgrid(np.linspace(0, w, n), np.linspace(0, h, n))
    q_true = nadir_quaternion(heading_deg)
    e0, n0 = pixel_to_ground_enu(camera, uu, vv, 0.0, 0.0, alt_m, q_true)
    # at nadir a roll turns the image about the optical axis like a heading error does,
    # so the tilt error is applied as a pitch error
    q_bad = nadir_quaternion(heading_deg + heading_err_deg, -90.0 + attitude_err_deg)
    e1, n1 = pixel_to_ground_enu(camera, uu, vv, 0.0, 0.0, alt_m + alt_err_m, q_bad)
    d = np.hypot(e1 - e0, n1 - n0)
    c = n // 2
    return {"mean_m": float(np.nanmean(d)), "max_m": float(np.nanmax(d)), "centre_m": float(d[c, c])}


def error_table(camera: CameraSpec, alt_m: float = 75.0, heading_errs_deg=(0.0, 1.0, 2.0, 5.0, 10.0),
                alt_errs_m=(0.0, 1.0, 2.0, 5.0, 10.0)) -> list[dict[str, float]]:
    """Rows {heading_err_deg, alt_err_m, mean_m, max_m} over a grid of telemetry errors."""
    rows = []
    for dh in heading_errs_deg:
        for da in alt_errs_m:
            r = georef_error_m(camera, alt_m, dh, da)
            rows.append({"heading_err_deg": dh, "alt_err_m": da, "mean_m": round(r["mean_m"], 3),
                         "max_m": round(r["max_m"], 3)})
    return rows

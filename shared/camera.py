"""Pinhole camera geometry of a UAV's gimballed camera over a flat sea.

Frames:
- ENU (metres, x east, y north, z up) is the mission frame (shared.geo).
- NED (north, east, down) is MAVLink's local frame; attitudes are NED quaternions.
- The gimbal frame is FRD (x forward, y right, z down). Its attitude ``q_wxyz`` rotates
  gimbal vectors into NED. A nadir camera has yaw = heading, pitch = -90 deg, roll = 0.
- The optical axis is the gimbal's +x; image columns ``u`` (rightwards) follow the gimbal
  +y and image rows ``v`` (downwards) the gimbal +z. For a nadir camera the top of the
  image therefore looks ahead of the UAV and the image's width spans across track.

Pixels are continuous coordinates with (0, 0) at the top-left corner of the top-left
pixel; the principal point is the image centre. ``image_w_px`` lets the same camera be
used at a reduced rendering width (the focal length scales with it).
"""
from __future__ import annotations

import math

import numpy as np

from shared.scenario import CameraSpec


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Aerospace ZYX Euler angles (NED) -> quaternion [w, x, y, z]."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


def quat_to_matrix(q_wxyz) -> np.ndarray:
    """Rotation matrix (body -> NED) of a unit quaternion [w, x, y, z]."""
    w, x, y, z = np.asarray(q_wxyz, dtype=float) / np.linalg.norm(q_wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quat_to_euler(q_wxyz) -> tuple[float, float, float]:
    """Quaternion -> (roll, pitch, yaw) radians, ZYX aerospace convention."""
    w, x, y, z = np.asarray(q_wxyz, dtype=float) / np.linalg.norm(q_wxyz)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def nadir_quaternion(heading_deg: float, pitch_deg: float = -90.0, roll_deg: float = 0.0) -> np.ndarray:
    """Gimbal attitude (FRD -> NED) of a camera looking down, image top towards heading."""
    return quat_from_euler(math.radians(roll_deg), math.radians(pitch_deg), math.radians(heading_deg))


def _intrinsics(camera: CameraSpec, image_w_px: int | None) -> tuple[float, float, float, float, float]:
    w = float(image_w_px or camera.image_w_px)
    scale = w / camera.image_w_px
    h = camera.image_h_px * scale
    f_u = camera.image_w_px / 2 / math.tan(camera.hfov_rad / 2) * scale
    f_v = camera.image_h_px / 2 / math.tan(camera.vfov_rad / 2) * scale
    return w, h, f_u, f_v, scale


def image_size_px(camera: CameraSpec, image_w_px: int | None = None) -> tuple[int, int]:
    """(width, height) pixels of the camera's image rendered at ``image_w_px``."""
    w, h, *_ = _intrinsics(camera, image_w_px)
    return int(round(w)), int(round(h))


def pixel_to_ground_enu(camera: CameraSpec, u_px, v_px, x_m: float, y_m: float, alt_m: float, q_wxyz,
                        image_w_px: int | None = None):
    """Pixel(s) -> sea-surface point(s) (x_m east, y_m north) in ENU.

    ``alt_m`` is the camera height above the sea. Rays that do not hit the sea (looking
    at or above the horizon) give NaN."""
    w, h, f_u, f_v, _ = _intrinsics(camera, image_w_px)
    u = np.asarray(u_px, dtype=float)
    v = np.asarray(v_px, dtype=float)
    ray_g = np.stack([np.ones_like(u), (u - w / 2) / f_u, (v - h / 2) / f_v], axis=-1)
    ray_ned = ray_g @ quat_to_matrix(q_wxyz).T
    down = ray_ned[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(down > 1e-9, alt_m / down, np.nan)
    north = y_m + t * ray_ned[..., 0]
    east = x_m + t * ray_ned[..., 1]
    return east, north


def ground_to_pixel(camera: CameraSpec, gx_m, gy_m, x_m: float, y_m: float, alt_m: float, q_wxyz,
                    image_w_px: int | None = None):
    """Sea-surface point(s) (ENU) -> pixel (u, v). Points behind the camera give NaN."""
    w, h, f_u, f_v, _ = _intrinsics(camera, image_w_px)
    d_ned = np.stack([np.asarray(gy_m, float) - y_m, np.asarray(gx_m, float) - x_m,
                      np.full(np.broadcast(np.asarray(gx_m), np.asarray(gy_m)).shape, float(alt_m))], axis=-1)
    d_g = d_ned @ quat_to_matrix(q_wxyz)  # NED -> gimbal (transpose of body->NED)
    fwd = d_g[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(fwd > 1e-9, w / 2 + f_u * d_g[..., 1] / fwd, np.nan)
        v = np.where(fwd > 1e-9, h / 2 + f_v * d_g[..., 2] / fwd, np.nan)
    return u, v


def footprint_enu(camera: CameraSpec, x_m: float, y_m: float, alt_m: float, q_wxyz) -> np.ndarray:
    """Image footprint on the sea, [4, 2] ENU corners: top-left, top-right, bottom-right,
    bottom-left of the image."""
    w, h = float(camera.image_w_px), float(camera.image_h_px)
    e, n = pixel_to_ground_enu(camera, np.array([0.0, w, w, 0.0]), np.array([0.0, 0.0, h, h]),
                               x_m, y_m, alt_m, q_wxyz)
    return np.stack([e, n], axis=1)


def ground_sampling_distance_m(camera: CameraSpec, alt_m: float, image_w_px: int | None = None) -> float:
    """Metres per pixel at the image centre of a nadir camera at ``alt_m``."""
    _, _, f_u, _, _ = _intrinsics(camera, image_w_px)
    return alt_m / f_u

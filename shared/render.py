"""Procedural camera images of the sea with search targets, drifters and boats: the
vehicle simulator's camera (simulators.uav) and the detector's training and evaluation
data (services.detector) draw with this one renderer. It knows no truth of its own:
the caller places the objects.

``render_capture`` draws what the UAV's camera would see from a pose: sea colour and
wave texture at the image's ground sampling distance, sun glint, whitecaps and foam,
floating debris and yellowish glint (hard negatives for the detector); under the declared
conditions (``named_conditions``: sea state, glint, clutter) also wind-row foam streaks
and unlabelled small craft of board size; then the objects
(0.5 x 0.5 m yellow boards, partly washed over; ~0.4 m drifter buoys; boats of several
metres with wakes), lens blur, sensor noise and JPEG artefacts.

Objects are placed by their sea-surface position (ENU metres) and projected through the
camera model (shared.camera.ground_to_pixel), so the returned pixel boxes follow the real
geometry of the pose. Everything random is drawn from ``seed``: the same arguments give
the same image, byte for byte.

Pixels: continuous coordinates, (0, 0) at the top-left corner of the top-left pixel (as
shared.camera); boxes are ``x_min, y_min, x_max, y_max`` in those coordinates.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np

from shared.camera import ground_sampling_distance_m, ground_to_pixel, image_size_px
from shared.scenario import CameraSpec

KINDS = ("target", "drifter", "boat")

BOARD_SIDE_M = 0.5
DRIFTER_DIAMETER_M = 0.4


@dataclass(frozen=True)
class SceneObject:
    """An object floating on the sea. ``heading_deg`` clockwise from north (boards: the
    rotation of the square; boats: the bow direction). ``size_m``: board side, drifter
    diameter or boat length; NaN for the kind's default."""

    kind: str                   # target | drifter | boat
    x_m: float                  # ENU east
    y_m: float                  # ENU north
    heading_deg: float = 0.0
    object_id: int = -1
    size_m: float = math.nan


@dataclass(frozen=True)
class Label:
    """The pixel box of an object in the rendered image (clipped to the image)."""

    cls: str
    x_min: float
    y_min: float
    x_max: float
    y_max: float
    object_id: int = -1
    visible_frac: float = 1.0   # box area inside the image / whole box area

    @property
    def box(self) -> np.ndarray:
        return np.array([self.x_min, self.y_min, self.x_max, self.y_max], dtype=np.float32)


@dataclass(frozen=True)
class SeaConditions:
    """The look of one image; drawn from the seed by ``SeaConditions.draw``."""

    sea_bgr: tuple[float, float, float]
    wave_amp: float             # relative brightness modulation of the waves
    wave_len_m: float
    wave_dir_rad: float
    glint: float                # 0 (overcast) .. 1 (strong sun glint)
    glint_warm: float           # 0 white .. 1 warm/yellow sparkles (low sun)
    whitecaps: float            # 0 calm .. 1 many whitecaps
    debris: float               # relative amount of floating debris
    blur_px_full: float         # lens/motion blur sigma at full resolution
    noise_dn: float             # sensor noise standard deviation (0..255 scale)
    jpeg_quality: int
    exposure: float
    washed_prob: float          # chance that a board is partly washed over
    # drawn only when > 0, from their own random stream (the default draw leaves them 0,
    # so every image of the default look is unchanged by their existence)
    foam_streaks: float = 0.0   # 0 .. 1: wind-row foam lines along the wind (rough sea)
    small_craft: float = 0.0    # 0 .. 1: unlabelled floats of board size (fenders, pot buoys, a
                                # capsized kayak or SUP board): the hardest negatives for "target"

    @staticmethod
    def draw(rng: np.random.Generator) -> "SeaConditions":
        # sea colours from deep blue to turquoise/greenish coastal water (BGR 0..1)
        palette = np.array([[0.42, 0.26, 0.08], [0.50, 0.36, 0.14], [0.45, 0.40, 0.20], [0.36, 0.34, 0.18],
                            [0.55, 0.45, 0.25], [0.30, 0.22, 0.10], [0.48, 0.42, 0.32]])
        a, b = rng.integers(0, len(palette), 2)
        t = rng.random()
        sea = (palette[a] * t + palette[b] * (1 - t)) * rng.uniform(0.75, 1.25)
        return SeaConditions(
            sea_bgr=tuple(float(c) for c in np.clip(sea, 0.03, 0.8)),
            wave_amp=float(rng.uniform(0.04, 0.22)),
            wave_len_m=float(rng.uniform(0.6, 4.0)),
            wave_dir_rad=float(rng.uniform(0, math.pi)),
            glint=float(rng.beta(1.2, 2.0)),
            glint_warm=float(rng.beta(1.0, 2.5)),
            whitecaps=float(rng.beta(1.0, 3.0)),
            debris=float(rng.uniform(0.0, 1.0)),
            blur_px_full=float(rng.uniform(0.5, 2.0)),
            noise_dn=float(rng.uniform(1.0, 6.0)),
            jpeg_quality=int(rng.integers(60, 96)),
            exposure=float(rng.uniform(0.8, 1.2)),
            washed_prob=float(rng.uniform(0.1, 0.5)),
        )


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------

def _smooth_noise(rng: np.random.Generator, w: int, h: int, cell_px: float) -> np.ndarray:
    """Value noise with features of ~cell_px pixels, zero mean, unit-ish std, [h, w] f32."""
    cell_px = max(cell_px, 1.0)
    gw, gh = max(2, int(math.ceil(w / cell_px)) + 2), max(2, int(math.ceil(h / cell_px)) + 2)
    grid = rng.standard_normal((gh, gw), dtype=np.float32)
    if cell_px <= 1.0:
        return grid[:h, :w]
    up = cv2.resize(grid, (int(gw * cell_px), int(gh * cell_px)), interpolation=cv2.INTER_CUBIC)
    return up[:h, :w]


def _aa_poly(canvas: np.ndarray, pts_px: np.ndarray, color, alpha: float = 1.0) -> None:
    """Anti-aliased filled polygon, alpha-blended, on a float32 BGR canvas in place."""
    h, w = canvas.shape[:2]
    pts = pts_px - 0.5  # cv2 puts pixel centres at integers
    x0, y0 = np.floor(pts.min(axis=0)).astype(int) - 2
    x1, y1 = np.ceil(pts.max(axis=0)).astype(int) + 3
    x0c, y0c, x1c, y1c = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x0c >= x1c or y0c >= y1c:
        return
    mask = np.zeros((y1c - y0c, x1c - x0c), np.float32)
    shift = 4
    p = np.round((pts - [x0c, y0c]) * (1 << shift)).astype(np.int32)
    cv2.fillPoly(mask, [p], 1.0, lineType=cv2.LINE_AA, shift=shift)
    _blend(canvas, (x0c, y0c), mask * alpha, color)


def _blend(canvas: np.ndarray, origin: tuple[int, int], alpha_mask: np.ndarray, color) -> None:
    x0, y0 = origin
    h, w = alpha_mask.shape
    roi = canvas[y0:y0 + h, x0:x0 + w]
    a = alpha_mask[..., None]
    col = np.asarray(color, np.float32)
    if col.ndim == 3:  # per-pixel colour patch
        roi *= 1 - a
        roi += a * col
    else:
        roi *= 1 - a
        roi += a * col.reshape(1, 1, 3)


def _box_of(pts: np.ndarray, w: int, h: int) -> tuple[float, float, float, float, float] | None:
    x0, y0 = pts.min(axis=0)
    x1, y1 = pts.max(axis=0)
    area = max((x1 - x0) * (y1 - y0), 1e-9)
    cx0, cy0, cx1, cy1 = max(x0, 0.0), max(y0, 0.0), min(x1, float(w)), min(y1, float(h))
    if cx1 <= cx0 or cy1 <= cy0:
        return None
    return float(cx0), float(cy0), float(cx1), float(cy1), float((cx1 - cx0) * (cy1 - cy0) / area)


class _Projector:
    """Ground (ENU) -> pixel for one pose, plus local metres-per-pixel."""

    def __init__(self, camera: CameraSpec, x_m, y_m, alt_m, q_wxyz, width_px: int) -> None:
        self.args = (camera, x_m, y_m, alt_m, q_wxyz)
        self.width_px = width_px
        self.w, self.h = image_size_px(camera, width_px)
        self.gsd = ground_sampling_distance_m(camera, alt_m, width_px)

    def __call__(self, gx, gy) -> np.ndarray:
        camera, x_m, y_m, alt_m, q = self.args
        u, v = ground_to_pixel(camera, gx, gy, x_m, y_m, alt_m, q, image_w_px=self.width_px)
        return np.stack([np.asarray(u), np.asarray(v)], axis=-1)


def _local_poly(cx, cy, heading_deg, pts_body_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body points (x right/starboard, y forward, metres) -> ENU for a heading."""
    hd = math.radians(heading_deg)
    fwd = np.array([math.sin(hd), math.cos(hd)])
    right = np.array([math.cos(hd), -math.sin(hd)])
    xy = np.array([cx, cy]) + pts_body_m[:, :1] * right + pts_body_m[:, 1:2] * fwd
    return xy[:, 0], xy[:, 1]


def _visible(proj: _Projector, pts_px: np.ndarray, margin: float) -> bool:
    if not np.all(np.isfinite(pts_px)):
        return False
    x0, y0 = pts_px.min(axis=0)
    x1, y1 = pts_px.max(axis=0)
    return x1 > -margin and y1 > -margin and x0 < proj.w + margin and y0 < proj.h + margin


# --------------------------------------------------------------------------------------
# the sea
# --------------------------------------------------------------------------------------

def _sea(rng: np.random.Generator, cond: SeaConditions, w: int, h: int, gsd: float) -> tuple[np.ndarray, np.ndarray]:
    """Background BGR float32 [h, w, 3] and the glint-zone weight [h, w].

    The sea's features are >= ~12 cm (>= 6 px at full resolution), so the brightness
    field is built at half size for frames wider than 2640 px and enlarged once."""
    k = 2 if w > 2640 else 1
    ws, hs, g = -(-w // k), -(-h // k), gsd * k
    lum = _smooth_noise(rng, ws, hs, 15.0 / g) * 0.06
    lum += _smooth_noise(rng, ws, hs, 3.0 / g) * 0.05
    # directional waves: two sinusoids with a noisy phase (cheaper than rotating a
    # stretched noise field)
    kw = 2 * math.pi * g / cond.wave_len_m
    d = cond.wave_dir_rad
    phase = _smooth_noise(rng, ws, hs, cond.wave_len_m * 2.5 / g) * 1.8
    xs = np.arange(ws, dtype=np.float32)[None, :]
    ys = np.arange(hs, dtype=np.float32)[:, None]
    waves = np.sin(kw * (xs * math.cos(d) + ys * math.sin(d)) + phase)
    waves += 0.6 * np.sin(1.7 * kw * (xs * math.cos(d + 0.5) + ys * math.sin(d + 0.5)) + 1.3 * phase)
    lum += waves * (cond.wave_amp / 1.6)
    lum += _smooth_noise(rng, ws, hs, max(0.12 / g, 1.0)) * (cond.wave_amp * 0.35)
    # glint zone: a broad bright region (sun reflection), possibly outside the image
    gx, gy = rng.uniform(-0.3, 1.3) * ws, rng.uniform(-0.3, 1.3) * hs
    gr = rng.uniform(0.3, 0.9) * max(ws, hs)
    zx = np.exp(-0.5 * ((np.arange(ws, dtype=np.float32) - gx) / gr) ** 2)
    zy = np.exp(-0.5 * ((np.arange(hs, dtype=np.float32) - gy) / gr) ** 2)
    zone = (zy[:, None] * zx[None, :]).astype(np.float32)
    lum += zone * (0.25 * cond.glint)
    lum += 1.0
    if k > 1:
        lum = cv2.resize(lum, (ws * k, hs * k), interpolation=cv2.INTER_LINEAR)[:h, :w]
        zone = cv2.resize(zone, (ws * k, hs * k), interpolation=cv2.INTER_LINEAR)[:h, :w]
    img = lum[..., None] * np.asarray(cond.sea_bgr, np.float32).reshape(1, 1, 3)
    return img, np.ascontiguousarray(zone)


def _sparkles(rng: np.random.Generator, img: np.ndarray, zone: np.ndarray, cond: SeaConditions, gsd: float) -> None:
    """Sun glint: small bright facets, denser in the glint zone; warm when the sun is low."""
    h, w = zone.shape
    area_m2 = w * h * gsd * gsd
    n = int(rng.poisson(cond.glint * area_m2 * 6.0))
    if n == 0:
        return
    xs = rng.uniform(0, w, n)
    ys = rng.uniform(0, h, n)
    keep = rng.random(n) < (0.05 + 0.95 * zone[ys.astype(int), xs.astype(int)])
    xs, ys = xs[keep], ys[keep]
    n = len(xs)
    if n == 0:
        return
    inten = rng.uniform(0.5, 3.0, n).astype(np.float32)
    # facet size ~1-6 cm: sub-pixel at coarse GSD, so its energy is spread (dimmer)
    size_m = rng.uniform(0.01, 0.06, n)
    size_px = size_m / gsd
    inten *= np.minimum(size_px, 1.0) ** 2
    flat = np.bincount(ys.astype(np.int64) * w + xs.astype(np.int64), weights=inten, minlength=h * w)
    mask = flat.astype(np.float32).reshape(h, w)
    sigma = max(0.6, float(np.median(size_px)) * 0.5)
    mask = cv2.GaussianBlur(mask, (0, 0), sigma) * (2 * math.pi * sigma * sigma) ** 0.5
    warm = cond.glint_warm
    tint = np.array([1.0 - 0.75 * warm, 1.0 - 0.15 * warm, 1.0], np.float32)
    img += mask[..., None] * tint.reshape(1, 1, 3)


def _whitecaps(rng: np.random.Generator, proj: _Projector, img: np.ndarray, cond: SeaConditions,
               cx: float, cy: float, half_w_m: float, half_h_m: float) -> None:
    """Whitecaps and foam streaks: clusters of soft white ellipses on the ground."""
    gsd = proj.gsd
    h, w = img.shape[:2]
    area = 4 * half_w_m * half_h_m
    n = int(rng.poisson(cond.whitecaps * area / 60.0))
    for _ in range(min(n, 400)):
        u, v = rng.uniform(0, w), rng.uniform(0, h)
        n_blobs = int(rng.integers(1, 6))
        for _ in range(n_blobs):
            du, dv = rng.normal(0, 0.5 / gsd, 2)
            a_px = max(rng.uniform(0.1, 1.2) / gsd, 0.7)
            b_px = max(a_px * rng.uniform(0.2, 0.8), 0.6)
            ang = math.degrees(cond.wave_dir_rad) + rng.normal(0, 20)
            _soft_ellipse(img, u + du, v + dv, a_px, b_px, ang, (0.95, 0.97, 0.97), rng.uniform(0.3, 0.9))


def _soft_ellipse(img: np.ndarray, u: float, v: float, a_px: float, b_px: float, ang_deg: float, color,
                  alpha: float, soft: float = 0.35) -> None:
    h, w = img.shape[:2]
    r = int(math.ceil(max(a_px, b_px) * (1 + 2 * soft))) + 2
    x0, y0, x1, y1 = int(u) - r, int(v) - r, int(u) + r + 1, int(v) + r + 1
    x0c, y0c, x1c, y1c = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x0c >= x1c or y0c >= y1c:
        return
    yy, xx = np.mgrid[y0c:y1c, x0c:x1c].astype(np.float32)
    dx, dy = xx + 0.5 - u, yy + 0.5 - v
    c, s = math.cos(math.radians(ang_deg)), math.sin(math.radians(ang_deg))
    p = (dx * c + dy * s) / a_px
    q = (-dx * s + dy * c) / b_px
    rr = np.sqrt(p * p + q * q)
    m = np.clip((1 + soft - rr) / (2 * soft), 0, 1).astype(np.float32) * alpha
    _blend(img, (x0c, y0c), m, color)


def _debris_and_false_targets(rng: np.random.Generator, img: np.ndarray, cond: SeaConditions, gsd: float) -> None:
    """Floating debris (weed, wood, plastic) and yellowish glint blobs: hard negatives."""
    h, w = img.shape[:2]
    area = w * h * gsd * gsd
    n = int(rng.poisson(cond.debris * area / 250.0))
    for _ in range(min(n, 300)):
        u, v = rng.uniform(0, w), rng.uniform(0, h)
        size = rng.uniform(0.08, 0.7) / gsd
        k = int(rng.integers(3, 8))
        ang = np.sort(rng.uniform(0, 2 * math.pi, k))
        rad = size / 2 * rng.uniform(0.3, 1.0, k) * np.array([1.0, rng.uniform(0.2, 1.0)])[np.arange(k) % 2]
        pts = np.stack([u + rad * np.cos(ang), v + rad * np.sin(ang)], axis=1)
        kind = rng.random()
        if kind < 0.35:      # brown wood / weed
            col = np.array([0.12, 0.22, 0.30]) * rng.uniform(0.6, 1.4)
        elif kind < 0.55:    # dark green seaweed
            col = np.array([0.12, 0.25, 0.15]) * rng.uniform(0.6, 1.4)
        elif kind < 0.80:    # whitish / grey plastic, foam
            col = np.full(3, rng.uniform(0.55, 0.95))
        else:                # faded, low-saturation yellowish / beige plastic
            col = np.array([0.45, 0.70, 0.80]) * rng.uniform(0.7, 1.1)
        _aa_poly(img, pts, col, rng.uniform(0.5, 1.0))
    # yellowish glint: bright warm blobs of board size, soft-edged, low saturation
    n = int(rng.poisson(cond.glint * cond.glint_warm * area / 150.0 + 0.3 * cond.glint))
    for _ in range(min(n, 200)):
        u, v = rng.uniform(0, w), rng.uniform(0, h)
        a_px = max(rng.uniform(0.06, 0.35) / gsd, 0.8)
        col = (rng.uniform(0.45, 0.8), rng.uniform(0.8, 1.0), 1.0)
        _soft_ellipse(img, u, v, a_px, a_px * rng.uniform(0.3, 1.0), rng.uniform(0, 180), col,
                      rng.uniform(0.4, 0.9), soft=rng.uniform(0.3, 0.8))


# --------------------------------------------------------------------------------------
# objects
# --------------------------------------------------------------------------------------

def _draw_board(rng, proj: _Projector, img: np.ndarray, obj: SceneObject, cond: SeaConditions) -> np.ndarray | None:
    s = (BOARD_SIDE_M if math.isnan(obj.size_m) else obj.size_m) / 2
    body = np.array([[-s, -s], [s, -s], [s, s], [-s, s]])
    gx, gy = _local_poly(obj.x_m, obj.y_m, obj.heading_deg, body)
    pts = proj(gx, gy)
    if not _visible(proj, pts, 4):
        return None
    yellow = np.array([rng.uniform(0.0, 0.25), rng.uniform(0.72, 0.92), rng.uniform(0.88, 1.0)])
    yellow *= rng.uniform(0.75, 1.1)
    _aa_poly(img, pts, yellow * 0.55, 0.8)                         # waterline / shadow rim
    inner = pts + (pts.mean(axis=0) - pts) * min(0.12, 1.0 / max(proj.w, 1))
    _aa_poly(img, inner, yellow, 1.0)
    if rng.random() < cond.washed_prob:
        # a wave washes over part of the board: sea colour (or foam) over a cut-off part
        c = pts.mean(axis=0)
        ang = rng.uniform(0, 2 * math.pi)
        nrm = np.array([math.cos(ang), math.sin(ang)])
        side = np.linalg.norm(pts[1] - pts[0])
        off = rng.uniform(-0.1, 0.5) * side
        big = side * 3
        t = np.array([-nrm[1], nrm[0]])
        cut = np.array([c + nrm * off + t * big, c + nrm * (off + big) + t * big,
                        c + nrm * (off + big) - t * big, c + nrm * off - t * big])
        foam = rng.random() < 0.4
        col = (0.9, 0.93, 0.93) if foam else np.asarray(cond.sea_bgr) * rng.uniform(0.9, 1.3)
        _clip_poly_blend(img, pts, cut, col, rng.uniform(0.4, 0.8))
    return pts


def _clip_poly_blend(img, poly_a: np.ndarray, poly_b: np.ndarray, color, alpha: float) -> None:
    """Blend ``color`` over the intersection of two convex polygons."""
    ok, inter = cv2.intersectConvexConvex(poly_a.astype(np.float32), poly_b.astype(np.float32))
    if ok > 0 and inter is not None and len(inter) >= 3:
        _aa_poly(img, inter.reshape(-1, 2).astype(np.float64), color, alpha)


def _draw_drifter(rng, proj: _Projector, img: np.ndarray, obj: SceneObject) -> np.ndarray | None:
    r = (DRIFTER_DIAMETER_M if math.isnan(obj.size_m) else obj.size_m) / 2
    ang = np.linspace(0, 2 * math.pi, 24, endpoint=False)
    circ = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    gx, gy = _local_poly(obj.x_m, obj.y_m, obj.heading_deg, circ * r)
    pts = proj(gx, gy)
    if not _visible(proj, pts, 4):
        return None
    orange = np.array([rng.uniform(0.0, 0.15), rng.uniform(0.35, 0.55), rng.uniform(0.85, 1.0)])
    style = rng.random()
    body = orange if style < 0.6 else np.array([0.92, 0.92, 0.90])
    _aa_poly(img, pts, body * 0.6, 0.9)
    _aa_poly(img, pts + (pts.mean(axis=0) - pts) * 0.12, body, 1.0)
    # top cap / antenna base: a smaller disc of the other colour
    cap = np.array([0.92, 0.92, 0.90]) if style < 0.6 else orange
    gx2, gy2 = _local_poly(obj.x_m, obj.y_m, obj.heading_deg, circ * r * rng.uniform(0.35, 0.55))
    _aa_poly(img, proj(gx2, gy2), cap, 1.0)
    gx3, gy3 = _local_poly(obj.x_m, obj.y_m, obj.heading_deg, circ * r * 0.12)
    _aa_poly(img, proj(gx3, gy3), (0.1, 0.1, 0.1), 0.9)
    return pts


def _draw_boat(rng, proj: _Projector, img: np.ndarray, obj: SceneObject) -> np.ndarray | None:
    length = rng.uniform(4.0, 10.0) if math.isnan(obj.size_m) else obj.size_m
    beam = length * rng.uniform(0.3, 0.42)
    L, B = length / 2, beam / 2
    hull = np.array([[0.0, L], [B * 0.55, L * 0.7], [B, L * 0.25], [B, -L * 0.85], [B * 0.85, -L],
                     [-B * 0.85, -L], [-B, -L * 0.85], [-B, L * 0.25], [-B * 0.55, L * 0.7]])
    gx, gy = _local_poly(obj.x_m, obj.y_m, obj.heading_deg, hull)
    pts = proj(gx, gy)
    if not _visible(proj, pts, 8 * length / proj.gsd):
        return None
    # wake first (behind and under the hull): Kelvin arms at ~19.5 deg and a turbulent trail
    wake_len = length * rng.uniform(2.0, 6.0)
    arm = math.tan(math.radians(19.5))
    n_seg = 12
    for side in (-1, 1):
        prev = None
        for i in range(n_seg + 1):
            t = i / n_seg
            y = -L - t * wake_len
            x = side * (B + arm * t * wake_len)
            p = proj(*_local_poly(obj.x_m, obj.y_m, obj.heading_deg, np.array([[x, y]])))[0]
            if prev is not None and np.all(np.isfinite(p)):
                thick = max(1, int(round(rng.uniform(0.2, 0.6) / proj.gsd)))
                _line(img, prev, p, thick, (0.92, 0.94, 0.94), 0.7 * (1 - t) + 0.05)
            prev = p
    trail = np.array([[-B * 0.8, -L], [B * 0.8, -L], [B * 1.6, -L - wake_len * 0.7], [-B * 1.6, -L - wake_len * 0.7]])
    _aa_poly(img, proj(*_local_poly(obj.x_m, obj.y_m, obj.heading_deg, trail)), (0.85, 0.88, 0.88), 0.18)
    hull_col = [(0.95, 0.95, 0.95), (0.8, 0.8, 0.78), (0.55, 0.25, 0.1), (0.15, 0.15, 0.6), (0.2, 0.2, 0.2)][
        int(rng.integers(0, 5))]
    _aa_poly(img, pts, np.asarray(hull_col) * 0.7, 1.0)
    _aa_poly(img, pts + (pts.mean(axis=0) - pts) * 0.08, hull_col, 1.0)
    deck = hull * np.array([0.78, 0.85])
    deck_col = [(0.75, 0.8, 0.82), (0.35, 0.45, 0.55), (0.9, 0.9, 0.9)][int(rng.integers(0, 3))]
    _aa_poly(img, proj(*_local_poly(obj.x_m, obj.y_m, obj.heading_deg, deck)), deck_col, 1.0)
    cab = np.array([[-B * 0.5, L * 0.15], [B * 0.5, L * 0.15], [B * 0.5, -L * 0.3], [-B * 0.5, -L * 0.3]])
    _aa_poly(img, proj(*_local_poly(obj.x_m, obj.y_m, obj.heading_deg, cab)), (0.3, 0.3, 0.32), 0.9)
    return pts


def _line(img, p0, p1, thick: int, color, alpha: float) -> None:
    h, w = img.shape[:2]
    lo = np.floor(np.minimum(p0, p1)).astype(int) - thick - 2
    hi = np.ceil(np.maximum(p0, p1)).astype(int) + thick + 3
    x0, y0 = max(lo[0], 0), max(lo[1], 0)
    x1, y1 = min(hi[0], w), min(hi[1], h)
    if x0 >= x1 or y0 >= y1:
        return
    mask = np.zeros((y1 - y0, x1 - x0), np.float32)
    a = (np.asarray(p0) - 0.5 - [x0, y0]) * 16
    b = (np.asarray(p1) - 0.5 - [x0, y0]) * 16
    cv2.line(mask, tuple(int(v) for v in np.round(a)), tuple(int(v) for v in np.round(b)), 1.0, thick,
             cv2.LINE_AA, shift=4)
    _blend(img, (x0, y0), mask * alpha, color)


# --------------------------------------------------------------------------------------
# the camera
# --------------------------------------------------------------------------------------

def _finish(rng: np.random.Generator, img: np.ndarray, cond: SeaConditions, scale: float) -> np.ndarray:
    """Exposure, vignetting, blur, sensor noise, 8-bit quantisation and JPEG."""
    h, w = img.shape[:2]
    vx = 1 - 0.15 * ((np.arange(w, dtype=np.float32) / w - 0.5) * 2) ** 2
    vy = 1 - 0.15 * ((np.arange(h, dtype=np.float32) / h - 0.5) * 2) ** 2
    gain = (vy[:, None] * vx[None, :]) * np.float32(cond.exposure * 255.0)
    sigma = cond.blur_px_full * scale
    if sigma > 0.3:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    # luminance noise shared by the channels, plus weaker colour noise (drawn at half
    # size for big frames: drawing it is most of a full frame's cost otherwise)
    lum_noise = rng.standard_normal((h, w), dtype=np.float32) * np.float32(cond.noise_dn)
    k = 2 if w > 2640 else 1
    col = rng.standard_normal((-(-h // k), -(-w // k), 3), dtype=np.float32) * np.float32(cond.noise_dn * 0.4)
    if k > 1:
        col = cv2.resize(col, (col.shape[1] * k, col.shape[0] * k), interpolation=cv2.INTER_NEAREST)[:h, :w]
    out = img if img.flags.writeable else img.copy()
    out *= gain[..., None]
    out += lum_noise[..., None]
    out += col
    img8 = np.clip(out, 0, 255, out=out).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", img8, [cv2.IMWRITE_JPEG_QUALITY, cond.jpeg_quality])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else img8


def _foam_streaks(rng: np.random.Generator, img: np.ndarray, cond: SeaConditions, gsd: float) -> None:
    """Wind rows: long thin whitish foam lines along the wave direction, broken into
    dashes (several metres long, 5-30 cm wide)."""
    h, w = img.shape[:2]
    area = w * h * gsd * gsd
    n = int(rng.poisson(cond.foam_streaks * area / 400.0))
    d = cond.wave_dir_rad + math.pi / 2          # streaks run across the wave crests, along the wind
    for _ in range(min(n, 150)):
        u, v = rng.uniform(0, w), rng.uniform(0, h)
        length_px = rng.uniform(3.0, 15.0) / gsd
        ang = d + rng.normal(0, 0.08)
        for k in range(int(rng.integers(3, 9))):
            t = rng.uniform(-0.5, 0.5) * length_px
            a_px = max(rng.uniform(0.3, 1.5) / gsd, 0.8)
            b_px = max(rng.uniform(0.025, 0.15) / gsd, 0.5)
            _soft_ellipse(img, u + t * math.cos(ang), v + t * math.sin(ang), a_px, b_px, math.degrees(ang),
                          (0.92, 0.95, 0.95), rng.uniform(0.25, 0.7), soft=0.6)


def _small_craft(rng: np.random.Generator, img: np.ndarray, cond: SeaConditions, gsd: float) -> None:
    """Unlabelled floats at board size, the colours a search sees: orange/red fenders and
    pot buoys (0.3-0.7 m), white fenders, a yellow-orange SUP board or capsized kayak hull
    end-on (0.6-1.2 m long, 0.3-0.6 m wide); saturated colours, hard edges."""
    h, w = img.shape[:2]
    area = w * h * gsd * gsd
    n = int(rng.poisson(cond.small_craft * area / 1500.0))
    for _ in range(min(n, 60)):
        u, v = rng.uniform(0, w), rng.uniform(0, h)
        kind = rng.random()
        if kind < 0.45:      # orange / red fender or pot buoy
            col = (rng.uniform(0.0, 0.15), rng.uniform(0.2, 0.5), rng.uniform(0.8, 1.0))
            a = b = rng.uniform(0.15, 0.35) / gsd
        elif kind < 0.65:    # white fender
            col = (0.9, 0.92, 0.92)
            a, b = rng.uniform(0.2, 0.4) / gsd, rng.uniform(0.1, 0.2) / gsd
        else:                # a hull or board: yellow-orange, elongated
            col = (rng.uniform(0.0, 0.2), rng.uniform(0.45, 0.8), rng.uniform(0.85, 1.0))
            a, b = rng.uniform(0.3, 0.6) / gsd, rng.uniform(0.15, 0.3) / gsd
        _soft_ellipse(img, u, v, max(a, 0.7), max(b, 0.6), rng.uniform(0, 180), col, rng.uniform(0.8, 1.0),
                      soft=0.15)


# the conditions the detector is evaluated under (services/detector/evaluate.py), declared
# here with the look they give: "mixed" is the renderer's own draw (what the UAV simulator renders)
SEA_STATES = ("mixed", "calm", "rough")
GLINTS = ("mixed", "none", "strong")
CLUTTERS = ("mixed", "hard")


def named_conditions(rng: np.random.Generator, sea_state: str = "mixed", glint: str = "mixed",
                     clutter: str = "mixed") -> SeaConditions | None:
    """The look of a declared condition; None when every axis is ``mixed`` (the renderer
    draws its own). Each named axis overrides its fields of a draw from ``rng``:

    - sea state: ``calm`` (waves 0.05, whitecaps 0.02, boards rarely washed over),
      ``rough`` (waves 0.22, whitecaps 0.8, wind-row foam streaks 0.7, boards washed over half the time);
    - glint: ``none`` (overcast), ``strong`` (a low sun: glint 0.85-1, warm 0.6-1);
    - clutter: ``hard`` (debris 0.8-1 and small craft of board size 1.0).
    """
    for name, val, allowed in (("sea_state", sea_state, SEA_STATES), ("glint", glint, GLINTS),
                               ("clutter", clutter, CLUTTERS)):
        if val not in allowed:
            raise ValueError(f"unknown {name} {val!r} (one of {allowed})")
    if sea_state == glint == clutter == "mixed":
        return None
    c = SeaConditions.draw(rng)
    rep: dict = {}
    if sea_state == "calm":
        rep.update(wave_amp=0.05, whitecaps=0.02, washed_prob=0.1)
    elif sea_state == "rough":
        rep.update(wave_amp=0.22, whitecaps=0.8, washed_prob=0.5, foam_streaks=0.7)
    if glint == "none":
        rep.update(glint=0.0, glint_warm=0.0)
    elif glint == "strong":
        rep.update(glint=float(rng.uniform(0.85, 1.0)), glint_warm=float(rng.uniform(0.6, 1.0)))
    if clutter == "hard":
        rep.update(debris=float(rng.uniform(0.8, 1.0)), small_craft=1.0)
    return dataclasses.replace(c, **rep)


def render_capture(camera: CameraSpec, x_m: float, y_m: float, alt_m: float, q_wxyz, objects, seed: int,
                   width_px: int | None = None, conditions: SeaConditions | None = None,
                   distractors: bool = True) -> tuple[np.ndarray, list[Label]]:
    """Render the camera image seen from a pose.

    ``x_m, y_m`` ENU metres of the camera, ``alt_m`` its height above the sea,
    ``q_wxyz`` the gimbal attitude (FRD -> NED, shared.camera), ``objects`` SceneObjects
    (ENU), ``width_px`` the rendered width (default the camera's full width; the height
    follows the camera's aspect ratio). Returns (BGR uint8 image [h, w, 3], labels), one
    label per object whose box is at least partly inside the image.
    """
    width_px = int(width_px or camera.image_w_px)
    proj = _Projector(camera, x_m, y_m, alt_m, q_wxyz, width_px)
    w, h, gsd = proj.w, proj.h, proj.gsd
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x5EA]))
    cond = conditions or SeaConditions.draw(rng)
    img, zone = _sea(rng, cond, w, h, gsd)
    _sparkles(rng, img, zone, cond, gsd)
    if distractors:
        _whitecaps(rng, proj, img, cond, x_m, y_m, w * gsd / 2, h * gsd / 2)
        _debris_and_false_targets(rng, img, cond, gsd)
        if cond.foam_streaks > 0 or cond.small_craft > 0:
            xrng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0xC1A7]))
            if cond.foam_streaks > 0:
                _foam_streaks(xrng, img, cond, gsd)
            if cond.small_craft > 0:
                _small_craft(xrng, img, cond, gsd)
    labels: list[Label] = []
    # boats first: wakes may run under boards and drifters, never over them
    order = sorted(range(len(objects)), key=lambda i: objects[i].kind != "boat")
    for i in order:
        obj = objects[i]
        orng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 1 + i]))
        if obj.kind == "target":
            pts = _draw_board(orng, proj, img, obj, cond)
        elif obj.kind == "drifter":
            pts = _draw_drifter(orng, proj, img, obj)
        elif obj.kind == "boat":
            pts = _draw_boat(orng, proj, img, obj)
        else:
            raise ValueError(f"unknown object kind {obj.kind!r}")
        if pts is None:
            continue
        box = _box_of(pts, w, h)
        if box is not None:
            labels.append(Label(obj.kind, *box[:4], object_id=obj.object_id, visible_frac=box[4]))
    scale = width_px / camera.image_w_px
    return _finish(rng, img, cond, scale), labels


def random_scene(rng: np.random.Generator, cx_m: float, cy_m: float, half_w_m: float, half_h_m: float,
                 n_targets: int = 4, n_drifters: int = 2, n_boats: int = 0, start_id: int = 0) -> list[SceneObject]:
    """Objects scattered uniformly over a rectangle around (cx, cy) (axis-aligned ENU)."""
    out = []
    for kind, n in (("target", n_targets), ("drifter", n_drifters), ("boat", n_boats)):
        for _ in range(n):
            out.append(SceneObject(kind, float(cx_m + rng.uniform(-half_w_m, half_w_m)),
                                   float(cy_m + rng.uniform(-half_h_m, half_h_m)), float(rng.uniform(0, 360)),
                                   object_id=start_id + len(out)))
    return out

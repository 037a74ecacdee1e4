"""Training and evaluation data: procedural tiles from the shared renderer, and a user's
labelled images in YOLO txt format.

A *sample* is ``(image BGR uint8 [h, w, 3], boxes float32 [n, 4] x_min y_min x_max y_max
pixels, classes int64 [n], ignore bool [n])``; ignored boxes (objects mostly outside the
tile, or boats seen too closely to be judged) are neither positives nor negatives.

Tiles are rendered at a chosen ground sampling distance (metres per pixel) by placing
the camera at the altitude that gives that GSD at the tile's width: the projection is the
real one (shared.camera), only the footprint is smaller. Two GSD bands are used:
``FINE`` around the full-resolution 1.8 cm/px (boards ~28 px) and ``COARSE`` around the
7.2 cm/px the UAV simulator renders at (boards ~7 px, boats 50-140 px), which is also the
scale of the detector's coarse pass for boats on full-resolution frames.

Hard negatives (issue 15): a declared fraction of the pool (``train.pool_seeds``,
``--hard-fraction``) is rendered by ``render_hard_tile`` under the renderer's named hard
looks (``HARD_LOOKS``: strong glint, rough sea with foam streaks, hard clutter with
unlabelled small craft and debris of board size, and their combinations), at the same
two GSD bands (the paper's 60-100 m at either image width), seeds ``HARD_SEED0 + i``.

YOLO format: ``images/<name>.<jpg|png>`` and ``labels/<name>.txt`` with one line per
object ``class_id cx cy w h`` (normalised to the image size); class ids index
``model.CLASSES``.
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from services.detector.model import CLASSES
from shared.camera import nadir_quaternion
from shared.scenario import CameraSpec
from shared.render import SceneObject, named_conditions, render_capture

log = logging.getLogger("valun.detector.data")

FINE_GSD_M = (0.014, 0.024)
COARSE_GSD_M = (0.055, 0.09)
CLASS_ID = {c: i for i, c in enumerate(CLASSES)}
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")

# Hard-negative tiles (issue 15): rendered under the renderer's declared hard looks
# (shared.render.named_conditions) instead of its own random draw. Seeds HARD_SEED0 + i,
# a range no evaluation renders from (evaluate: validation 10 M, test 20 M, conditions
# 30 M and its pass neighbours 37 M / 51 M, the tuning passes 40 M / 47 M / 61 M); the image seed of a hard tile is its tile
# seed, so the range is the whole of what it renders.
HARD_SEED0 = 60_000_000
HARD_SEED0_ROUND2 = 62_000_000   # a second fine-tune's new hard tiles (``--hard-seed0``)
# expected unlabelled small craft per hard-clutter tile: the named density (one per
# 1500 m², about 3.4 in a 1320 px frame from 75 m) would put 0.4 in a coarse 448 px tile and
# 0.02 in a fine one, too few to learn from; hard-clutter tiles raise it to this many
HARD_CRAFT_PER_TILE = 3.0
# (sea state, glint, clutter) and weight: hard clutter (unlabelled small craft and debris of
# board size: the worst false objects) most often, then strong glint and rough sea with
# foam streaks, and their combinations
HARD_LOOKS: tuple[tuple[tuple[str, str, str], float], ...] = (
    (("mixed", "mixed", "hard"), 3.0),
    (("mixed", "strong", "mixed"), 2.0),
    (("rough", "mixed", "mixed"), 2.0),
    (("mixed", "strong", "hard"), 1.0),
    (("rough", "mixed", "hard"), 1.0),
    (("rough", "strong", "mixed"), 1.0),
    (("rough", "strong", "hard"), 1.0),
)


@dataclass
class Sample:
    image: np.ndarray
    boxes: np.ndarray      # float32 [n, 4]
    classes: np.ndarray    # int64 [n]
    ignore: np.ndarray     # bool [n]
    name: str = ""
    render_seed: int = -1  # the image seed render_capture got (-1: not rendered here)


def altitude_for_gsd(camera: CameraSpec, gsd_m: float, width_px: int) -> float:
    """Camera height (m) giving ``gsd_m`` metres per pixel at the centre of a nadir image
    rendered ``width_px`` wide."""
    focal = camera.focal_px * width_px / camera.image_w_px
    return gsd_m * focal


def tile_scene(camera: CameraSpec, seed: int, width_px: int = 448, gsd_m: float | None = None,
               coarse: bool | None = None, look: tuple[str, str, str] | None = None):
    """What ``render_tile`` renders, without rendering: (altitude m, attitude, objects,
    coarse, image seed). The image seed is the tile's own draw, or ``seed`` under a
    named ``look``."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xDE7]))
    if coarse is None:
        coarse = bool(rng.random() < 0.45)
    if gsd_m is None:
        gsd_m = float(rng.uniform(*(COARSE_GSD_M if coarse else FINE_GSD_M)))
    alt = altitude_for_gsd(camera, gsd_m, width_px)
    heading = float(rng.uniform(0, 360))
    q = nadir_quaternion(heading, pitch_deg=-90 + rng.normal(0, 2), roll_deg=rng.normal(0, 2))
    height_px = width_px * camera.image_h_px / camera.image_w_px
    half_w, half_h = width_px * gsd_m / 2, height_px * gsd_m / 2
    r = math.hypot(half_w, half_h) * 1.05  # a disc covering the rotated footprint
    objs: list[SceneObject] = []

    def place(kind: str, n: int, size=math.nan) -> None:
        for _ in range(n):
            rad, ang = r * math.sqrt(rng.random()), rng.uniform(0, 2 * math.pi)
            objs.append(SceneObject(kind, rad * math.cos(ang), rad * math.sin(ang), float(rng.uniform(0, 360)),
                                    len(objs), size))

    # densities per tile, so that most tiles hold something and some hold nothing
    place("target", int(rng.choice([0, 1, 1, 2, 2, 3, 4, 6] if not coarse else [0, 1, 2, 4, 6, 8, 10])))
    place("drifter", int(rng.choice([0, 0, 1, 1, 2] if not coarse else [0, 1, 2, 3])))
    if coarse and rng.random() < 0.6:
        place("boat", int(rng.integers(1, 3)))
    elif not coarse and rng.random() < 0.08:
        place("boat", 1)
    # clusters: a board next to a drifter or another board (the paper's deployments)
    if objs and rng.random() < 0.3:
        o = objs[int(rng.integers(len(objs)))]
        if o.kind != "boat":
            d = rng.uniform(0.6, 3.0)
            a = rng.uniform(0, 2 * math.pi)
            objs.append(SceneObject("target", o.x_m + d * math.cos(a), o.y_m + d * math.sin(a),
                                    float(rng.uniform(0, 360)), len(objs)))
    img_seed = int(rng.integers(2**31))
    return alt, q, objs, coarse, (img_seed if look is None else int(seed))


def render_tile(camera: CameraSpec, seed: int, width_px: int = 448, gsd_m: float | None = None,
                coarse: bool | None = None, look: tuple[str, str, str] | None = None) -> Sample:
    """One procedural training tile. ``seed`` fixes everything (scene and image).

    ``look``: (sea state, glint, clutter) of ``shared.render.named_conditions`` to render
    under instead of the renderer's own draw (then the image seed is ``seed`` itself);
    None (the default) is the tile exactly as before hard negatives existed."""
    alt, q, objs, coarse, img_seed = tile_scene(camera, seed, width_px, gsd_m, coarse, look)
    cond = None
    if look is not None:
        cond = named_conditions(np.random.default_rng(np.random.SeedSequence([seed, 0x4A7D])), *look)
        if cond is not None and cond.small_craft > 0:
            gsd = alt / (camera.focal_px * width_px / camera.image_w_px)
            area = width_px * (width_px * camera.image_h_px / camera.image_w_px) * gsd * gsd
            cond = dataclasses.replace(cond, small_craft=max(cond.small_craft, HARD_CRAFT_PER_TILE * 1500.0 / area))
    img, labels = render_capture(camera, 0.0, 0.0, alt, q, objs, seed=img_seed, width_px=width_px, conditions=cond)
    boxes = np.array([l.box for l in labels], np.float32).reshape(-1, 4)
    classes = np.array([CLASS_ID[l.cls] for l in labels], np.int64)
    ignore = np.array([l.visible_frac < 0.5 or (l.cls == "boat" and not coarse) for l in labels], bool)
    name = f"synthetic-{seed}" if look is None else f"hard-{seed}-{'-'.join(look)}"
    return Sample(img, boxes, classes, ignore, name=name, render_seed=img_seed)


def hard_look(seed: int) -> tuple[str, str, str]:
    """The declared hard look of hard-negative tile ``seed`` (HARD_LOOKS by weight)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x4A7E]))
    w = np.array([x[1] for x in HARD_LOOKS], float)
    return HARD_LOOKS[int(rng.choice(len(HARD_LOOKS), p=w / w.sum()))][0]


def render_hard_tile(camera: CameraSpec, seed: int, width_px: int = 448) -> Sample:
    """A hard-negative tile: ``render_tile`` (same scales, 60-100 m equivalent GSD bands,
    same object densities, so most hold boards too) under ``hard_look(seed)``."""
    return render_tile(camera, seed, width_px=width_px, look=hard_look(seed))


def is_hard_tile(i: int, fraction: float) -> bool:
    """Whether pool tile ``i`` is a hard-negative one: exactly floor(n * fraction) of the
    first n tiles are, spread evenly (deterministic, no draw)."""
    if fraction <= 0:
        return False
    return math.floor((i + 1) * fraction + 1e-9) > math.floor(i * fraction + 1e-9)


# --------------------------------------------------------------------------------------
# YOLO txt format
# --------------------------------------------------------------------------------------

def write_yolo(root: str | Path, name: str, image: np.ndarray, boxes: np.ndarray, classes: np.ndarray,
               ext: str = ".png") -> Path:
    """Write ``root/images/<name><ext>`` and ``root/labels/<name>.txt``; returns the image path."""
    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "labels").mkdir(parents=True, exist_ok=True)
    h, w = image.shape[:2]
    img_path = root / "images" / f"{name}{ext}"
    if not cv2.imwrite(str(img_path), image):
        raise OSError(f"could not write {img_path}")
    lines = []
    for (x0, y0, x1, y1), c in zip(np.asarray(boxes, float).reshape(-1, 4), np.asarray(classes).reshape(-1)):
        lines.append(f"{int(c)} {(x0 + x1) / 2 / w:.6f} {(y0 + y1) / 2 / h:.6f} {(x1 - x0) / w:.6f} {(y1 - y0) / h:.6f}")
    (root / "labels" / f"{name}.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
    return img_path


def parse_yolo_labels(text: str, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """YOLO label text -> (boxes px [n, 4], classes [n]). Raises ValueError on bad lines."""
    boxes, classes = [], []
    for i, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 5:
            raise ValueError(f"line {i}: expected 5 fields, got {len(parts)}")
        c = int(parts[0])
        cx, cy, bw, bh = (float(p) for p in parts[1:])
        if not 0 <= c < len(CLASSES):
            raise ValueError(f"line {i}: class id {c} outside 0..{len(CLASSES) - 1}")
        if not all(math.isfinite(v) for v in (cx, cy, bw, bh)) or bw <= 0 or bh <= 0:
            raise ValueError(f"line {i}: bad box {parts[1:]}")
        boxes.append([(cx - bw / 2) * width, (cy - bh / 2) * height, (cx + bw / 2) * width, (cy + bh / 2) * height])
        classes.append(c)
    return np.array(boxes, np.float32).reshape(-1, 4), np.array(classes, np.int64)


def read_yolo(root: str | Path) -> list[Sample]:
    """All labelled images under ``root`` (images/ + labels/). An image without a label
    file has no objects; unreadable images and bad label files are logged and skipped."""
    root = Path(root)
    out = []
    for img_path in sorted((root / "images").iterdir()) if (root / "images").is_dir() else []:
        if img_path.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        img = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
        if img is None:
            log.error("unreadable image %s: skipped", img_path)
            continue
        lab = root / "labels" / f"{img_path.stem}.txt"
        try:
            boxes, classes = parse_yolo_labels(lab.read_text() if lab.exists() else "", img.shape[1], img.shape[0])
        except ValueError as exc:
            log.error("bad label file %s: %s: skipped", lab, exc)
            continue
        out.append(Sample(img, boxes, classes, np.zeros(len(classes), bool), name=img_path.stem))
    return out


def random_crop(sample: Sample, rng: np.random.Generator, w: int, h: int, scale: float = 1.0) -> Sample:
    """A ``w`` x ``h`` crop of a (possibly large) labelled image, after resizing by
    ``scale``; boxes cut by the crop to less than half are ignored."""
    img = sample.image
    boxes = sample.boxes.copy()
    if scale != 1.0:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        boxes *= scale
    H, W = img.shape[:2]
    if W < w or H < h:
        pad = np.zeros((max(H, h), max(W, w), 3), np.uint8)
        pad[:H, :W] = img
        img, H, W = pad, pad.shape[0], pad.shape[1]
    x0 = int(rng.integers(0, W - w + 1))
    y0 = int(rng.integers(0, H - h + 1))
    crop = np.ascontiguousarray(img[y0:y0 + h, x0:x0 + w])
    b = boxes - np.array([x0, y0, x0, y0], np.float32)
    area = np.maximum((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]), 1e-6)
    bc = np.stack([b[:, 0].clip(0, w), b[:, 1].clip(0, h), b[:, 2].clip(0, w), b[:, 3].clip(0, h)], axis=1)
    vis = (bc[:, 2] - bc[:, 0]).clip(0) * (bc[:, 3] - bc[:, 1]).clip(0) / area
    keep = vis > 0
    return Sample(crop, bc[keep], sample.classes[keep], (sample.ignore[keep] | (vis[keep] < 0.5)), sample.name)

"""Full-resolution tiled inference.

A 5280 x 2970 frame is never shrunk for the small objects: it is cut into overlapping
tiles (the overlap is larger than any board or drifter), each tile's detections are kept
only where their centre falls in the tile's own *core* (the tiles' cores partition the
frame, split at the middle of each overlap; a small margin keeps an object whose centre
the two tiles place on either side of the split), and a class-wise NMS merges what is
left of duplicates. So an object on a tile border is reported once, by the tile that sees
it whole.

Boats (several metres) are larger than the network's receptive field at 1.8 cm/px; they
are found in a *coarse pass* over the frame resized to ~7 cm/px, the scale the network
was trained on for boats (and the scale the UAV simulator renders at). Frames already
at a coarse scale get one pass for every class.

At the coarse scale the "target" detections then pass the second-stage verifier when the
checkpoint carries one (services.detector.verify: a crop classifier trained on the
detector's own false positives; ``Detector.verifier``, None for none).
"""
from __future__ import annotations

import copy
import logging
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch.fx.experimental.optimization import fuse

from services.detector.model import CLASSES, STRIDE, CenterNetSmall, model_from_checkpoint
from services.detector.verify import Verifier

log = logging.getLogger("valun.detector")
WEIGHTS_PATH = Path(__file__).resolve().parent / "weights" / "detector.pt"
METRICS_PATH = WEIGHTS_PATH.parent / "metrics.json"

# scales (m/px) the network was trained on (services.detector.data): images outside a
# band are resampled to its reference scale for that pass
FINE_GSD_M, FINE_BAND_M = 0.018, (0.013, 0.026)        # full resolution: boards ~28 px
COARSE_GSD_M, COARSE_BAND_M = 0.072, (0.052, 0.095)    # simulator width: boards ~7 px
FINE_MAX_GSD_M = 0.026    # coarser than this, one (coarse-scale) pass sees every class
SMALL_CLASSES = ("target", "drifter")


@dataclass
class Det:
    """One detection: class, score and the pixel box in the analysed image."""

    cls: str
    score: float
    x_min: float
    y_min: float
    x_max: float
    y_max: float

    @property
    def box(self) -> np.ndarray:
        return np.array([self.x_min, self.y_min, self.x_max, self.y_max], np.float32)

    @property
    def center(self) -> tuple[float, float]:
        return (self.x_min + self.x_max) / 2, (self.y_min + self.y_max) / 2


def tile_grid(width: int, height: int, tile: int, overlap: int) -> list[tuple[int, int, int, int]]:
    """Tiles (x0, y0, x1, y1) covering the image with at least ``overlap`` px between
    neighbours, spread evenly; a dimension smaller than ``tile`` gets one tile. Per
    dimension the fewest tiles of at most ``tile`` px are used, each only as long as they
    need to be (rounded up to 16 px) for that overlap: a 5280 px width takes six 960 px
    tiles rather than six of 1056, 9 % fewer pixels through the network."""
    def spans(n_px: int) -> list[tuple[int, int]]:
        if n_px <= tile:
            return [(0, n_px)]
        n = math.ceil((n_px - overlap) / (tile - overlap))
        length = min(tile, n_px, -(-math.ceil((n_px + (n - 1) * overlap) / n) // 16) * 16)
        return [(a, a + length) for a in (round(i * (n_px - length) / (n - 1)) for i in range(n))]

    return [(x0, y0, x1, y1) for y0, y1 in spans(height) for x0, x1 in spans(width)]


def _cores(tiles: list[tuple[int, int, int, int]], width: int, height: int) -> list[tuple[float, float, float, float]]:
    """Each tile's core: split at the middle of the overlap with each neighbour."""
    xs = sorted({(t[0], t[2]) for t in tiles})
    ys = sorted({(t[1], t[3]) for t in tiles})

    def bounds(spans: list[tuple[int, int]], n_px: int) -> dict[tuple[int, int], tuple[float, float]]:
        out = {}
        for i, (a, b) in enumerate(spans):
            lo = 0.0 if i == 0 else (a + spans[i - 1][1]) / 2
            hi = float(n_px) if i == len(spans) - 1 else (spans[i + 1][0] + b) / 2
            out[(a, b)] = (lo, hi)
        return out

    bx, by = bounds(xs, width), bounds(ys, height)
    out = []
    for x0, y0, x1, y1 in tiles:
        (lx, hx), (ly, hy) = bx[(x0, x1)], by[(y0, y1)]
        out.append((lx, ly, hx, hy))
    return out


def decode(out: dict[str, torch.Tensor], score_min: float, topk: int = 256) -> list[list[tuple[int, float, np.ndarray]]]:
    """Network output -> per image a list of (class id, score, box [4] px)."""
    heat = torch.sigmoid(out["heatmap"].float())
    peaks = heat == F.max_pool2d(heat, 3, 1, 1)
    heat = heat * peaks
    n, c, h, w = heat.shape
    scores, idx = heat.reshape(n, -1).topk(min(topk, c * h * w))
    res = []
    size = out["size"].float()
    off = out["offset"].float()
    for b in range(n):
        keep = scores[b] >= score_min
        s, ii = scores[b][keep], idx[b][keep]
        cls = ii // (h * w)
        pix = ii % (h * w)
        yy, xx = pix // w, pix % w
        ox, oy = off[b, 0, yy, xx], off[b, 1, yy, xx]
        bw, bh = torch.exp(size[b, 0, yy, xx].clamp(-3, 6)) * STRIDE, torch.exp(size[b, 1, yy, xx].clamp(-3, 6)) * STRIDE
        cx, cy = (xx.float() + ox) * STRIDE, (yy.float() + oy) * STRIDE
        boxes = torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], 1).numpy()
        res.append([(int(k), float(v), bx) for k, v, bx in zip(cls.tolist(), s.tolist(), boxes)])
    return res


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes a [n, 4] with b [m, 4] -> [n, m]."""
    a = a.reshape(-1, 1, 4)
    b = b.reshape(1, -1, 4)
    iw = (np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0])).clip(0)
    ih = (np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1])).clip(0)
    inter = iw * ih
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    return inter / np.maximum(area_a + area_b - inter, 1e-9)


def nms(dets: list[Det], iou_max: float = 0.3) -> list[Det]:
    """Class-wise greedy non-maximum suppression (by score)."""
    out: list[Det] = []
    for c in {d.cls for d in dets}:
        ds = sorted((d for d in dets if d.cls == c), key=lambda d: -d.score)
        boxes = np.array([d.box for d in ds]).reshape(-1, 4)
        alive = np.ones(len(ds), bool)
        for i in range(len(ds)):
            if not alive[i]:
                continue
            out.append(ds[i])
            if i + 1 < len(ds):
                ov = iou(boxes[i], boxes[i + 1:])[0]
                alive[i + 1:] &= ov <= iou_max
    return sorted(out, key=lambda d: -d.score)


def thresholds_from(ck: dict) -> dict[str, float]:
    """Per-class operating thresholds of a checkpoint (``thresholds``, or one
    ``threshold`` for all; 0.3 when it has neither)."""
    base = float(ck.get("threshold", 0.3))
    per = ck.get("thresholds") or {}
    return {c: float(per.get(c, base)) for c in CLASSES}


def inference_model(model: CenterNetSmall, bgr_input: bool = False) -> torch.nn.Module:
    """The network for inference: a copy in eval mode with each BatchNorm folded into the
    convolution before it (torch.fx.experimental.optimization.fuse: the same function up
    to float rounding, about 15 % less time per frame on 2 CPU threads, the same
    detections on the bench's frames), its weights in channels-last memory order (the
    layout of an HxWx3 image; oneDNN's convolutions are faster in it on CPU). With
    ``bgr_input`` it takes the channels in OpenCV's B, G, R order: the first convolution's
    input channels and the colour mean are permuted instead of the image (exact: the
    same sums in another order). The model itself (e.g. one being trained) is left as it
    is. Falls back to the unfused copy if the graph cannot be traced."""
    m = copy.deepcopy(model).eval()
    if bgr_input:
        with torch.no_grad():
            first = m.stem[0][0]
            first.weight.copy_(first.weight[:, [2, 1, 0]].clone())
            m.mean.copy_(m.mean[:, [2, 1, 0]].clone())
    try:
        m = fuse(m)
    except Exception as exc:  # an untraceable variant: unfused is correct, only slower
        log.warning("BatchNorm folding failed (%s): running unfused", exc)
    return m.to(memory_format=torch.channels_last)


class Detector:
    """The trained network with tiled, two-scale inference.

    On the CPU the tiles of a pass run on ``workers`` threads (default: torch's thread
    count when the detector is built), each with one torch thread: this network's small
    convolutions gain only 1.3x from a second intra-op thread, and two tiles at once
    nearly 2x (``valun bench detector``). On a GPU the tiles go in batches of ``batch``."""

    def __init__(self, weights: str | Path | None = None, device: str | None = None, threads: int | None = None,
                 tile: int = 1056, overlap: int = 96, batch: int = 2, bf16: bool = False,
                 workers: int | None = None, use_verifier: bool = True) -> None:
        if threads:
            torch.set_num_threads(threads)
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        path = Path(weights) if weights else WEIGHTS_PATH
        ck = torch.load(path, map_location="cpu", weights_only=False)
        self.thresholds = thresholds_from(ck)
        self.weights_path = path
        self.verifier = Verifier.from_checkpoint(ck) if use_verifier else None
        self._setup(model_from_checkpoint(ck), tile, overlap, batch, bf16, workers)

    @classmethod
    def from_model(cls, model: CenterNetSmall, thresholds: dict[str, float] | float = 0.3,
                   verifier: Verifier | None = None, **kw) -> "Detector":
        """A detector around an in-memory model (and optionally its second-stage ``verifier``)."""
        self = cls.__new__(cls)
        self.verifier = verifier
        self.device = next(model.parameters()).device
        self.thresholds = thresholds_from({"thresholds": thresholds} if isinstance(thresholds, dict)
                                          else {"threshold": thresholds})
        self.weights_path = None
        self._setup(model, kw.get("tile", 1056), kw.get("overlap", 96), kw.get("batch", 2), kw.get("bf16", False),
                    kw.get("workers"))
        return self

    def _setup(self, model: CenterNetSmall, tile: int, overlap: int, batch: int, bf16: bool,
               workers: int | None) -> None:
        self.model = inference_model(model, bgr_input=True).to(self.device)
        self.tile, self.overlap, self.batch, self.bf16 = tile, overlap, batch, bf16
        if self.device.type != "cpu":
            self.workers = 1
        else:
            self.workers = max(1, int(workers or torch.get_num_threads()))
            if self.workers > 1:
                self.batch = 1
        self._pool: ThreadPoolExecutor | None = None

    def _map(self, fn, items: list) -> list:
        """fn over items, on the worker threads (each with one torch thread) when there are several."""
        if self.workers == 1 or len(items) < 2:
            return [fn(i) for i in items]
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="detector-tile",
                                            initializer=torch.set_num_threads, initargs=(1,))
        return list(self._pool.map(fn, items))

    def close(self) -> None:
        """Stop the worker threads (a later call starts them again)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    @torch.inference_mode()
    def _infer(self, img: np.ndarray, group: list[tuple[int, int, int, int]], score_min: float):
        th = max(t[3] - t[1] for t in group)
        tw = max(t[2] - t[0] for t in group)
        ph, pw = -(-th // 16) * 16, -(-tw // 16) * 16
        batch = np.zeros((len(group), ph, pw, 3), np.uint8)
        for k, (x0, y0, x1, y1) in enumerate(group):
            crop = img[y0:y1, x0:x1]
            batch[k] = cv2.copyMakeBorder(crop, 0, ph - crop.shape[0], 0, pw - crop.shape[1], cv2.BORDER_REFLECT)
        # N, H, W, C as N, C, H, W: channels-last, B, G, R as the model takes them (inference_model)
        x = torch.from_numpy(batch).permute(0, 3, 1, 2).float().div_(255.0).to(self.device)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            out = self.model(x)
        return decode(out, score_min)

    def run_tiles(self, img: np.ndarray, score_min: float, classes: tuple[str, ...] | None = None) -> list[Det]:
        """Tiled inference over one image at its own resolution."""
        h, w = img.shape[:2]
        tiles = tile_grid(w, h, self.tile, self.overlap)
        cores = _cores(tiles, w, h)
        keep_cls = {CLASSES.index(c) for c in (classes or CLASSES)}
        m = self.overlap / 6
        starts = list(range(0, len(tiles), self.batch))
        results = self._map(lambda s0: self._infer(img, tiles[s0:s0 + self.batch], score_min), starts)
        dets: list[Det] = []
        for start, decoded in zip(starts, results):
            group = tiles[start:start + self.batch]
            for k, per in enumerate(decoded):
                x0, y0, _, _ = group[k]
                cx0, cy0, cx1, cy1 = cores[start + k]
                for cid, s, b in per:
                    if cid not in keep_cls:
                        continue
                    bx = b + np.array([x0, y0, x0, y0], np.float32)
                    cx, cy = (bx[0] + bx[2]) / 2, (bx[1] + bx[3]) / 2
                    # the neighbouring tile owns it; the margin keeps an object whose
                    # centre two tiles estimate on either side of the split (the NMS
                    # below merges the two)
                    if not (cx0 - m <= cx < cx1 + m and cy0 - m <= cy < cy1 + m):
                        continue
                    bx = np.clip(bx, 0, [w, h, w, h])
                    dets.append(Det(CLASSES[cid], s, *map(float, bx)))
        return nms(dets)

    @property
    def threshold(self) -> float:
        """The boards' operating threshold."""
        return self.thresholds["target"]

    def detect(self, img: np.ndarray, gsd_m: float | None = None, score_min: float | None = None) -> list[Det]:
        """All detections in a BGR image whose ground sampling distance is ``gsd_m``
        (metres per pixel; default: the full-resolution camera's 1.8 cm when the image
        is wider than 2600 px, else the simulator's coarse scale), above each class's
        operating threshold, or above ``score_min`` for every class when given."""
        if score_min is None:
            dets = self._detect(img, gsd_m, min(self.thresholds.values()))
            return [d for d in dets if d.score >= self.thresholds[d.cls]]
        return self._detect(img, gsd_m, score_min)

    def _detect(self, img: np.ndarray, gsd_m: float | None, thr: float) -> list[Det]:
        h, w = img.shape[:2]
        if gsd_m is None or not math.isfinite(gsd_m) or gsd_m <= 0:
            gsd_m = 95.0 / w if w > 2600 else COARSE_GSD_M
        if gsd_m > FINE_MAX_GSD_M:
            dets = self._pass(img, gsd_m, COARSE_BAND_M, COARSE_GSD_M, thr, None)
            return dets if self.verifier is None else self.verifier.filter(img, dets, gsd_m)
        fine = self._pass(img, gsd_m, FINE_BAND_M, FINE_GSD_M, thr, SMALL_CLASSES)
        coarse = self._pass(img, gsd_m, COARSE_BAND_M, COARSE_GSD_M, thr, ("boat",))
        return sorted(fine + coarse, key=lambda d: -d.score)

    def _pass(self, img: np.ndarray, gsd_m: float, band: tuple[float, float], target_gsd_m: float, thr: float,
              classes: tuple[str, ...] | None) -> list[Det]:
        """One tiled pass at native size when the image's scale is inside the band the
        network was trained on, else on the image resampled to ``target_gsd_m``."""
        if band[0] <= gsd_m <= band[1]:
            return self.run_tiles(img, thr, classes)
        h, w = img.shape[:2]
        f = gsd_m / target_gsd_m
        interp = cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR
        small = cv2.resize(img, (max(16, round(w * f)), max(16, round(h * f))), interpolation=interp)
        sx, sy = w / small.shape[1], h / small.shape[0]
        return [Det(d.cls, d.score, d.x_min * sx, d.y_min * sy, d.x_max * sx, d.y_max * sy)
                for d in self.run_tiles(small, thr, classes)]

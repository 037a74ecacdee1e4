"""Second-stage board verifier: a small classifier on a metric crop around each "target"
detection at the simulator's scale, trained on the detector's own mistakes.

Why: at 7.2 cm/px a 0.5 m board is ~7 px, and the persistent false objects left after
hard-negative fine-tuning (README, issue 15) are board-sized yellow-orange floats (a
capsized kayak or SUP board end-on, fenders) that the detector scores like boards in
every image of a pass, so the object fusion's overlap cannot flag them. The detector
regresses square boxes for them (its size head was trained on square boards); their
true extent and shape are in the pixels around the centre. A cascade's second stage,
trained on the first stage's false positives (hard-negative mining: Sung & Poggio 1998;
Viola & Jones 2001 for the cascade), looks only at those crops.

- Crop (``metric_crop``): ``CROP_M`` x ``CROP_M`` metres around the detection's centre,
  resampled to ``CROP_PX`` px (6.25 cm/px at the defaults), so that the verifier sees
  absolute size whatever the altitude; bilinear, edges reflected.
- Net (``VerifierNet``): four 3x3 convolutions (16-16-32-32 channels, BatchNorm, ReLU,
  two 2x2 max-pools), global average and max pooling, one linear layer: p(board | crop).
- Where: only at the coarse scale (ground sampling distance > tiling.FINE_MAX_GSD_M, the
  simulator's images); full-resolution frames are not changed.
- Gate: a "target" detection with p < ``tau`` is dropped. ``tau`` is fixed when the
  verifier is trained, as the ``KEEP`` quantile of p over the verifier's own validation
  boards that the detector finds at its operating threshold (held-out tiles): by
  construction it keeps 99.5 % of them there; the detector's thresholds and the
  figures of metrics.json are then re-measured with the gate in place
  (``valun detector eval --write-metrics``).
- Data (``mine``): coarse-scale training tiles (``data.render_tile(..., coarse=True)``)
  at seeds ``VERIFIER_SEED0 + i`` (their ground sampling distance the coarse tiles' own
  draw, 0.055-0.09 m/px), every other one under a hard look of ``data.HARD_LOOKS``
  (``data.hard_look``); the shipped detector run on each at
  ``MINE_SCORE_MIN``: detections matching a board (IoU >= 0.3) are positives, those
  matching no board (IoU < 0.1 with every board, ignored ones included) negatives, and
  every visible board is also a positive at its labelled centre (boards the detector
  scores low must not teach the verifier that they are not boards). Nothing of these
  tiles comes from the evaluation's seeds (tests/test_detector_hard_negatives.py).

The verifier travels inside the detector's checkpoint (key ``verifier``); a detector
re-trained or fine-tuned afterwards has new mistakes and drops it (train.save).
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

log = logging.getLogger("valun.detector.verify")

CROP_M = 2.0           # crop side, metres on the ground
CROP_PX = 32           # crop side, pixels (6.25 cm/px)
MINE_PAD_PX = 4        # mined crops are CROP_PX + 2 MINE_PAD_PX wide: random shifts of +-0.25 m in training
MINE_SCORE_MIN = 0.15  # detections mined down to this score (below every operating threshold)
KEEP = 0.005           # tau: this quantile of p over the validation boards found at the operating threshold
VERIFIER_SEED0 = 64_000_000   # mining tiles: VERIFIER_SEED0 + i (disjoint from training and evaluation seeds)


def mining_tile(i: int, seed0: int = VERIFIER_SEED0, hard_fraction: float = 0.5) -> tuple[int, tuple[str, str, str] | None]:
    """(seed, look or None) of mining tile ``i``; its ground sampling distance is the coarse
    tile's own draw (data.COARSE_GSD_M, the detector's coarse training band)."""
    from services.detector.data import hard_look, is_hard_tile

    seed = seed0 + i
    return seed, (hard_look(seed) if is_hard_tile(i, hard_fraction) else None)


def metric_crop(img: np.ndarray, cx_px: float, cy_px: float, gsd_m: float, crop_m: float = CROP_M,
                crop_px: int = CROP_PX, pad_px: int = 0) -> np.ndarray:
    """A (crop_px + 2 pad) square BGR crop of ``img`` centred on pixel (cx, cy) (pixel
    centres at integer + 0.5, the boxes' convention), covering crop_m metres over crop_px
    pixels at the image's ``gsd_m`` metres per pixel."""
    s = crop_m / crop_px / gsd_m            # input pixels per output pixel
    n = crop_px + 2 * pad_px
    # dst(x, y) = src(s (x + 0.5 - n / 2) + cx - 0.5, ...)
    M = np.array([[s, 0.0, cx_px - 0.5 + s * (0.5 - n / 2)], [0.0, s, cy_px - 0.5 + s * (0.5 - n / 2)]])
    return cv2.warpAffine(img, M, (n, n), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)


class VerifierNet(nn.Module):
    def __init__(self, c1: int = 16, c2: int = 32) -> None:
        super().__init__()

        def cbr(a: int, b: int) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(a, b, 3, 1, 1, bias=False), nn.BatchNorm2d(b), nn.ReLU(inplace=True))

        self.features = nn.Sequential(cbr(3, c1), cbr(c1, c1), nn.MaxPool2d(2), cbr(c1, c2), cbr(c2, c2),
                                      nn.MaxPool2d(2), cbr(c2, c2))
        self.fc = nn.Linear(2 * c2, 1)
        self.c1, self.c2 = c1, c2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [N, 3, H, W] BGR in 0..1 -> logit [N]."""
        f = self.features(x)
        return self.fc(torch.cat([f.mean((2, 3)), f.amax((2, 3))], 1)).squeeze(1)


def to_tensor(crops: np.ndarray) -> torch.Tensor:
    """[N, H, W, 3] uint8 BGR -> [N, 3, H, W] float 0..1."""
    return torch.from_numpy(np.ascontiguousarray(crops)).permute(0, 3, 1, 2).float().div_(255.0)


@dataclass
class Verifier:
    net: VerifierNet
    tau: float
    crop_m: float = CROP_M
    crop_px: int = CROP_PX
    cls: str = "target"
    meta: dict | None = None

    @torch.inference_mode()
    def probs(self, img: np.ndarray, centres_px, gsd_m: float) -> np.ndarray:
        """p(board) for each (cx, cy) pixel centre of ``img``."""
        pts = list(centres_px)
        if not pts:
            return np.zeros(0)
        crops = np.stack([metric_crop(img, cx, cy, gsd_m, self.crop_m, self.crop_px) for cx, cy in pts])
        return torch.sigmoid(self.net(to_tensor(crops))).numpy().astype(float)

    def filter(self, img: np.ndarray, dets: list, gsd_m: float) -> list:
        """``dets`` (tiling.Det, coordinates of ``img``) without the verifier's class's
        detections whose p < tau; at the fine scale (gsd_m <= tiling.FINE_MAX_GSD_M) all
        of them, unchanged: the verifier acts only at the coarse scale."""
        from services.detector.tiling import FINE_MAX_GSD_M

        idx = [i for i, d in enumerate(dets) if d.cls == self.cls]
        if not idx or not gsd_m > FINE_MAX_GSD_M:
            return dets
        p = self.probs(img, [dets[i].center for i in idx], gsd_m)
        drop = {i for i, pi in zip(idx, p) if pi < self.tau}
        return [d for i, d in enumerate(dets) if i not in drop]

    def to_checkpoint(self) -> dict:
        return {"state_dict": {k: v.detach().cpu() for k, v in self.net.state_dict().items()},
                "c1": self.net.c1, "c2": self.net.c2, "tau": float(self.tau), "crop_m": float(self.crop_m),
                "crop_px": int(self.crop_px), "cls": self.cls, "meta": self.meta or {}}

    @classmethod
    def from_checkpoint(cls, ck: dict | None) -> "Verifier | None":
        """The verifier stored in a detector checkpoint (its ``verifier`` key), or None."""
        v = (ck or {}).get("verifier")
        if not v:
            return None
        net = VerifierNet(int(v.get("c1", 16)), int(v.get("c2", 32)))
        net.load_state_dict(v["state_dict"])
        return cls(net.eval(), float(v["tau"]), float(v.get("crop_m", CROP_M)), int(v.get("crop_px", CROP_PX)),
                   str(v.get("cls", "target")), dict(v.get("meta", {})))


# --------------------------------------------------------------------------------------
# mining and training
# --------------------------------------------------------------------------------------

@dataclass
class Mined:
    crops: np.ndarray      # [n, CROP_PX + 2 pad, same, 3] uint8
    label: np.ndarray      # [n] 1 board, 0 not
    score: np.ndarray      # [n] the detector's score (NaN: a labelled board's centre, not a detection)
    tile: np.ndarray       # [n] tile index


def mine(camera, detector, n_tiles: int, seed0: int = VERIFIER_SEED0, hard_fraction: float = 0.5,
         tile_w_px: int = 448, progress=None) -> Mined:
    """Crops from ``n_tiles`` coarse-scale tiles (module docstring)."""
    from services.detector.data import CLASS_ID, render_tile, tile_scene
    from services.detector.tiling import iou

    crops, labels, scores, tiles = [], [], [], []
    t0 = time.perf_counter()
    tid = CLASS_ID["target"]
    for i in range(n_tiles):
        seed, look = mining_tile(i, seed0, hard_fraction)
        alt = tile_scene(camera, seed, tile_w_px, coarse=True, look=look)[0]
        gsd = alt / (camera.focal_px * tile_w_px / camera.image_w_px)
        s = render_tile(camera, seed, width_px=tile_w_px, coarse=True, look=look)
        tb = s.boxes[s.classes == tid]
        ign = s.ignore[s.classes == tid]
        for b in tb[~ign]:
            crops.append(metric_crop(s.image, (b[0] + b[2]) / 2, (b[1] + b[3]) / 2, gsd, pad_px=MINE_PAD_PX))
            labels.append(1), scores.append(math.nan), tiles.append(i)
        dets = [d for d in detector.detect(s.image, gsd_m=gsd, score_min=MINE_SCORE_MIN) if d.cls == "target"]
        for d in dets:
            ov = iou(d.box[None], tb)[0] if len(tb) else np.zeros(0)
            vis = ov[~ign] if len(ov) else ov
            if len(vis) and vis.max() >= 0.3:
                lab = 1
            elif not len(ov) or ov.max() < 0.1:
                lab = 0
            else:
                continue
            cx, cy = d.center
            crops.append(metric_crop(s.image, cx, cy, gsd, pad_px=MINE_PAD_PX))
            labels.append(lab), scores.append(float(d.score)), tiles.append(i)
        if progress and (i + 1) % 250 == 0:
            progress(f"mined {i + 1}/{n_tiles} tiles: {sum(labels)} board and {len(labels) - sum(labels)} "
                     f"other crops ({time.perf_counter() - t0:.0f} s)")
    n = CROP_PX + 2 * MINE_PAD_PX
    return Mined(np.stack(crops) if crops else np.zeros((0, n, n, 3), np.uint8), np.array(labels, np.int64),
                 np.array(scores, float), np.array(tiles, np.int64))


def _augment(batch: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random shift (the pad), 90-degree rotation, flip and colour gain of mined crops."""
    n = len(batch)
    out = np.empty((n, CROP_PX, CROP_PX, 3), np.uint8)
    off = rng.integers(0, 2 * MINE_PAD_PX + 1, (n, 2))
    for k in range(n):
        c = batch[k, off[k, 0]:off[k, 0] + CROP_PX, off[k, 1]:off[k, 1] + CROP_PX]
        c = np.rot90(c, int(rng.integers(4)))
        if rng.random() < 0.5:
            c = c[:, ::-1]
        out[k] = c
    gain = rng.uniform(0.85, 1.15, (n, 1, 1, 3))
    return np.clip(out * gain, 0, 255).astype(np.uint8)


def centre(batch: np.ndarray) -> np.ndarray:
    """The unshifted CROP_PX crops of mined crops."""
    return batch[:, MINE_PAD_PX:MINE_PAD_PX + CROP_PX, MINE_PAD_PX:MINE_PAD_PX + CROP_PX]


def train_net(m: Mined, steps: int = 3000, batch: int = 128, lr: float = 2e-3, seed: int = 0,
              progress=None) -> VerifierNet:
    """Binary cross-entropy, classes balanced in each batch, AdamW with a cosine schedule."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = VerifierNet()
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.05)
    pos, neg = np.flatnonzero(m.label == 1), np.flatnonzero(m.label == 0)
    if not len(pos) or not len(neg):
        raise ValueError("mining found no boards or no false detections: nothing to train on")
    net.train()
    t0 = time.perf_counter()
    for step in range(steps):
        idx = np.concatenate([rng.choice(pos, batch // 2), rng.choice(neg, batch - batch // 2)])
        x = to_tensor(_augment(m.crops[idx], rng))
        y = torch.from_numpy(m.label[idx].astype(np.float32))
        loss = F.binary_cross_entropy_with_logits(net(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if progress and (step + 1) % 500 == 0:
            progress(f"step {step + 1}/{steps} loss {loss.item():.4f} ({time.perf_counter() - t0:.0f} s)")
    return net.eval()


@torch.inference_mode()
def predict(net: VerifierNet, crops: np.ndarray, batch: int = 512) -> np.ndarray:
    """p(board) of mined crops (their centres)."""
    c = centre(crops)
    return np.concatenate([torch.sigmoid(net(to_tensor(c[k:k + batch]))).numpy() for k in range(0, len(c), batch)]
                          or [np.zeros(0)]).astype(float)


def choose_tau(p: np.ndarray, label: np.ndarray, score: np.ndarray, threshold: float, keep: float = KEEP) -> float:
    """The ``keep`` quantile of p over the board detections scoring >= ``threshold``."""
    sel = (label == 1) & np.isfinite(score) & (score >= threshold)
    if not sel.any():
        raise ValueError("no validation board detection at the operating threshold")
    return float(np.quantile(p[sel], keep))


def summary(p: np.ndarray, m: Mined, tau: float, threshold: float) -> dict:
    """What the gate keeps and drops among the detections at the operating threshold."""
    det = np.isfinite(m.score) & (m.score >= threshold)
    b, f = det & (m.label == 1), det & (m.label == 0)
    return {"boards_at_threshold": int(b.sum()), "boards_kept": int((b & (p >= tau)).sum()),
            "false_at_threshold": int(f.sum()), "false_kept": int((f & (p >= tau)).sum()),
            "labelled_boards": int((~np.isfinite(m.score)).sum()),
            "labelled_boards_kept": int(((~np.isfinite(m.score)) & (p >= tau)).sum())}


def mining_render_seeds(camera, n_tiles: int, seed0: int = VERIFIER_SEED0, hard_fraction: float = 0.5,
                        tile_w_px: int = 448) -> set[int]:
    """Every seed ``mine`` renders from (tile seeds and the image seeds the renderer gets),
    to check against the evaluation's (tests/test_detector_verifier.py)."""
    from services.detector.data import tile_scene

    out: set[int] = set()
    for i in range(n_tiles):
        seed, look = mining_tile(i, seed0, hard_fraction)
        out |= {seed, tile_scene(camera, seed, tile_w_px, coarse=True, look=look)[4]}
    return out

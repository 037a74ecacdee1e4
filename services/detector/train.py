"""Training of the detector: CenterNet targets and losses, a pool of procedural tiles
(optionally mixed with a user's YOLO-format images), AdamW with a cosine schedule.

Seeds: training tiles use seeds ``TRAIN_SEED0 + i``; the validation split (operating
threshold) and the held-out test set (reported accuracy) use the disjoint ranges in
services.detector.evaluate, never seen in training.

The shipped weights: the base run ``valun detector train``, fine-tuned from it with hard
negatives (``--init services/detector/weights/detector.pt --hard-fraction 0.5 --lr 1e-3
...``: the exact commands are in services/detector/README.md), then given the second-stage
verifier (``valun detector train-verifier``, services.detector.verify). ``save`` writes a
checkpoint without a verifier: one trained on another network's mistakes does not carry
over to a re-trained or fine-tuned one.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from services.detector.data import HARD_SEED0, Sample, is_hard_tile, random_crop, read_yolo, render_hard_tile, render_tile
from services.detector.model import CLASSES, STRIDE, CenterNetSmall, model_from_checkpoint, n_parameters

log = logging.getLogger("valun.detector.train")

TRAIN_SEED0 = 0
TILE_W, TILE_H = 448, 256


@dataclass
class TrainConfig:
    n_tiles: int = 2400            # procedural pool size
    steps: int = 1500
    batch: int = 12
    lr: float = 3e-3
    weight_decay: float = 1e-4
    time_budget_s: float = 1200.0  # training wall time (after rendering the pool) at most
    seed: int = 0
    yolo_dir: str = ""             # optional user images (images/ + labels/)
    yolo_fraction: float = 0.3     # share of each batch from the user's images
    device: str = ""
    threads: int = 1               # one thread: on a shared 2-core machine two threads run 5-10x slower
    bf16: bool = False             # bfloat16 autocast (on CPU its backward pass is slower than fp32)
    hard_fraction: float = 0.0     # share of the pool rendered under named hard looks (data.HARD_LOOKS)
    hard_seed0: int = HARD_SEED0   # the hard tiles' seeds: hard_seed0 + i (another range: new hard tiles)
    init: str = ""                 # start from these weights (fine-tuning) instead of a fresh model


def gaussian_sigma(w_px: float, h_px: float) -> float:
    """Heatmap splat width in cells for an object of w x h pixels."""
    return max(0.6, 0.16 * math.sqrt(max(w_px * h_px, 1.0)) / STRIDE)


def encode_targets(boxes: np.ndarray, classes: np.ndarray, ignore: np.ndarray, h_px: int, w_px: int) -> dict[str, np.ndarray]:
    """Dense CenterNet targets at stride 4 for one image."""
    H, W = h_px // STRIDE, w_px // STRIDE
    C = len(CLASSES)
    hm = np.zeros((C, H, W), np.float32)
    hm_w = np.ones((C, H, W), np.float32)
    size = np.zeros((2, H, W), np.float32)
    off = np.zeros((2, H, W), np.float32)
    reg = np.zeros((H, W), np.float32)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    for (x0, y0, x1, y1), c, ign in zip(boxes, classes, ignore):
        bw, bh = x1 - x0, y1 - y0
        if bw <= 0.5 or bh <= 0.5:
            continue
        if ign:
            i0, j0 = int(max(x0 // STRIDE - 1, 0)), int(max(y0 // STRIDE - 1, 0))
            i1, j1 = int(min(x1 // STRIDE + 2, W)), int(min(y1 // STRIDE + 2, H))
            hm_w[c, j0:j1, i0:i1] = 0.0
            continue
        cx, cy = (x0 + x1) / 2 / STRIDE, (y0 + y1) / 2 / STRIDE
        ci, cj = int(cx), int(cy)
        if not (0 <= ci < W and 0 <= cj < H):
            continue
        s = gaussian_sigma(bw, bh)
        r = int(3 * s) + 1
        j0, j1, i0, i1 = max(cj - r, 0), min(cj + r + 1, H), max(ci - r, 0), min(ci + r + 1, W)
        g = np.exp(-((xx[j0:j1, i0:i1] - ci) ** 2 + (yy[j0:j1, i0:i1] - cj) ** 2) / (2 * s * s))
        hm[c, j0:j1, i0:i1] = np.maximum(hm[c, j0:j1, i0:i1], g)
        hm[c, cj, ci] = 1.0
        size[:, cj, ci] = (math.log(bw / STRIDE), math.log(bh / STRIDE))
        off[:, cj, ci] = (cx - ci, cy - cj)
        reg[cj, ci] = 1.0
    return {"hm": hm, "hm_w": hm_w, "size": size, "off": off, "reg": reg}


def detection_loss(out: dict[str, torch.Tensor], t: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
    """CenterNet focal loss on the heatmap + L1 on log-size and offset at centres."""
    logits = out["heatmap"].float()
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    gt, w = t["hm"], t["hm_w"]
    pos = (gt >= 1.0).float()
    neg = (1 - pos) * w
    log_p = F.logsigmoid(logits).clamp(min=math.log(1e-4))
    log_1p = F.logsigmoid(-logits).clamp(min=math.log(1e-4))
    pos_loss = -(((1 - p) ** 2) * log_p * pos).sum()
    neg_loss = -((1 - gt) ** 4 * p ** 2 * log_1p * neg).sum()
    n_pos = pos.sum().clamp(min=1.0)
    hm_loss = (pos_loss + neg_loss) / n_pos
    reg = t["reg"].unsqueeze(1)
    n_reg = reg.sum().clamp(min=1.0)
    size_loss = (F.l1_loss(out["size"].float(), t["size"], reduction="none") * reg).sum() / n_reg
    off_loss = (F.l1_loss(out["offset"].float(), t["off"], reduction="none") * reg).sum() / n_reg
    total = hm_loss + size_loss + off_loss
    return total, {"hm": float(hm_loss.detach()), "size": float(size_loss.detach()), "off": float(off_loss.detach())}


def _fit_tile(s: Sample) -> Sample:
    """Pad or crop a sample to the training tile size (TILE_W x TILE_H)."""
    h, w = s.image.shape[:2]
    if (h, w) == (TILE_H, TILE_W):
        return s
    img = cv2.copyMakeBorder(s.image, 0, max(TILE_H - h, 0), 0, max(TILE_W - w, 0), cv2.BORDER_REFLECT)
    img = np.ascontiguousarray(img[:TILE_H, :TILE_W])
    out = random_crop(Sample(img, s.boxes, s.classes, s.ignore, s.name), np.random.default_rng(0), TILE_W, TILE_H)
    return dataclasses.replace(out, render_seed=s.render_seed)


def pool_seeds(n: int, seed0: int = TRAIN_SEED0, hard_fraction: float = 0.0,
               hard_seed0: int = HARD_SEED0) -> list[tuple[int, bool]]:
    """(tile seed, hard) of each pool tile: tile i is ``seed0 + i`` under the renderer's
    own look, or, for the floor(n * hard_fraction) tiles ``data.is_hard_tile`` picks
    (evenly spread), the hard-negative tile ``hard_seed0 + i``."""
    return [(hard_seed0 + i, True) if is_hard_tile(i, hard_fraction) else (seed0 + i, False) for i in range(n)]


def build_pool(camera, n: int, seed0: int = TRAIN_SEED0, log_every: int = 400, hard_fraction: float = 0.0,
               hard_seed0: int = HARD_SEED0) -> list[Sample]:
    """The procedural training pool (``pool_seeds``); hard_fraction 0 is the original pool."""
    pool = []
    t0 = time.perf_counter()
    for i, (seed, hard) in enumerate(pool_seeds(n, seed0, hard_fraction, hard_seed0)):
        tile = render_hard_tile(camera, seed, width_px=TILE_W) if hard else render_tile(camera, seed, width_px=TILE_W)
        pool.append(_fit_tile(tile))
        if log_every and (i + 1) % log_every == 0:
            log.info("rendered %d/%d tiles (%.1f s)", i + 1, n, time.perf_counter() - t0)
    return pool


def augment(s: Sample, rng: np.random.Generator) -> Sample:
    """Flips and a mild colour jitter (the renderer already varies everything else)."""
    img, b = s.image, s.boxes.copy()
    h, w = img.shape[:2]
    if rng.random() < 0.5:
        img = img[:, ::-1]
        b[:, [0, 2]] = w - b[:, [2, 0]]
    if rng.random() < 0.5:
        img = img[::-1]
        b[:, [1, 3]] = h - b[:, [3, 1]]
    img = np.ascontiguousarray(img)
    if rng.random() < 0.5:
        gain = rng.uniform(0.85, 1.15, 3).astype(np.float32)
        img = np.clip(img.astype(np.float32) * gain, 0, 255).astype(np.uint8)
    return Sample(img, b, s.classes, s.ignore, s.name)


def make_batch(samples: list[Sample], device: torch.device) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    imgs = np.stack([s.image for s in samples])
    x = torch.from_numpy(imgs[..., ::-1].copy()).permute(0, 3, 1, 2).float().div_(255.0)
    tg = [encode_targets(s.boxes, s.classes, s.ignore, s.image.shape[0], s.image.shape[1]) for s in samples]
    t = {k: torch.from_numpy(np.stack([g[k] for g in tg])).to(device) for k in tg[0]}
    return x.to(device), t


def train(camera, cfg: TrainConfig, out_path: str | Path | None = None, model: CenterNetSmall | None = None,
          pool: list[Sample] | None = None, progress=None,
          meta_extra: dict | None = None) -> tuple[CenterNetSmall, list[float]]:
    """Train (or continue training) a model; returns it and the per-step losses.
    ``meta_extra``: further entries of the saved checkpoint's meta (the CLI's command)."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    device = torch.device(cfg.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    rng = np.random.default_rng(cfg.seed)
    t_start = time.perf_counter()
    if pool is None:
        pool = build_pool(camera, cfg.n_tiles, hard_fraction=cfg.hard_fraction, hard_seed0=cfg.hard_seed0)
    user = read_yolo(cfg.yolo_dir) if cfg.yolo_dir else []
    if cfg.yolo_dir:
        log.info("%d user images from %s", len(user), cfg.yolo_dir)
    init_ck: dict = {}
    if model is None and cfg.init:
        model, init_ck = load_model(cfg.init)
        log.info("fine-tuning from %s", cfg.init)
    model = model or CenterNetSmall()
    model.to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    losses: list[float] = []
    t_train = time.perf_counter()
    step = 0
    for step in range(cfg.steps):
        # the schedule runs on whichever ends first, the steps or the time budget, so a
        # run on a busy machine still anneals its learning rate to the end
        done = max(step / cfg.steps, (time.perf_counter() - t_train) / max(cfg.time_budget_s, 1e-9))
        if done >= 1.0:
            log.warning("time budget %.0f s reached at step %d/%d", cfg.time_budget_s, step, cfg.steps)
            break
        warm = min(1.0, (step + 1) / max(1, min(50, cfg.steps // 10)))
        for g in opt.param_groups:
            g["lr"] = cfg.lr * warm * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * done)))
        items = []
        for _ in range(cfg.batch):
            if user and rng.random() < cfg.yolo_fraction:
                u = user[int(rng.integers(len(user)))]
                # user frames are seen at full resolution and at the coarse scale
                scale = 1.0 if u.image.shape[1] < 2600 or rng.random() < 0.6 else 0.25
                items.append(augment(random_crop(u, rng, TILE_W, TILE_H, scale), rng))
            else:
                items.append(augment(pool[int(rng.integers(len(pool)))], rng))
        x, t = make_batch(items, device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
            out = model(x)
        loss, parts = detection_loss(out, t)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        losses.append(float(loss.detach()))
        if progress and (step % 50 == 0 or step == cfg.steps - 1):
            progress(step, cfg.steps, float(np.mean(losses[-50:])), parts, time.perf_counter() - t_train)
    model.eval()
    if out_path:
        meta = {"train": asdict(cfg), "steps_done": len(losses), "final_loss": float(np.mean(losses[-50:])),
                "wall_s": time.perf_counter() - t_start, **(meta_extra or {})}
        thresholds = None
        if init_ck:
            # a fine-tuned model keeps its parent's operating thresholds until
            # ``valun detector eval --write-metrics`` chooses its own
            meta["init_meta"] = init_ck.get("meta", {})
            if init_ck.get("thresholds") or "threshold" in init_ck:
                from services.detector.tiling import thresholds_from
                thresholds = thresholds_from(init_ck)
                meta["thresholds_from"] = cfg.init
        save(model, out_path, meta, thresholds=thresholds)
    return model, losses


def save(model: CenterNetSmall, path: str | Path, meta: dict | None = None,
         thresholds: dict[str, float] | None = None) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ck = {"config": asdict(model.cfg), "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
          "classes": list(CLASSES), "n_parameters": n_parameters(model), "meta": meta or {}}
    if thresholds is not None:
        ck["thresholds"] = {c: float(t) for c, t in thresholds.items()}
        ck["threshold"] = float(thresholds["target"])
    torch.save(ck, path)


def load_model(path: str | Path) -> tuple[CenterNetSmall, dict]:
    ck = torch.load(path, map_location="cpu", weights_only=False)
    return model_from_checkpoint(ck), ck

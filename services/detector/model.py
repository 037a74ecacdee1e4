"""A small anchor-free (CenterNet-style) detector in plain PyTorch.

Input: BGR uint8 images converted to float tensors [N, 3, H, W] in 0..1 (``to_tensor``).
Output at stride 4 (one cell = 4x4 input pixels):

- ``heatmap`` [N, C, H/4, W/4]: per-class object-centre logits (sigmoid -> score),
- ``size``    [N, 2, H/4, W/4]: box width and height as log(pixels / 4),
- ``offset``  [N, 2, H/4, W/4]: sub-cell centre offset in cells (0..1).

The backbone goes down to stride 32 and comes back up to stride 4 (a U-shaped
feature pyramid), a receptive field of several hundred pixels: plenty for 28 px boards
at full resolution and for whole boats (50-140 px) once the frame is seen at the coarse
(~7 cm/px) scale (see tiling.Detector.detect, which runs a fine and a coarse pass).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

CLASSES: tuple[str, ...] = ("target", "drifter", "boat")
STRIDE = 4


def conv_bn(c_in: int, c_out: int, stride: int = 1, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, stride, k // 2, bias=False), nn.BatchNorm2d(c_out),
                         nn.ReLU(inplace=True))


class Block(nn.Module):
    """Residual 3x3 + 3x3 block."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.a = conv_bn(c, c)
        self.b = nn.Sequential(nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.b(self.a(x)))


@dataclass(frozen=True)
class ModelConfig:
    widths: tuple[int, int, int, int] = (12, 24, 40, 64)   # channels at stride 2, 4, 8, 16
    head: int = 24
    n_classes: int = len(CLASSES)
    w32: int = 80   # channels of a stride-32 level (0: none), context for whole boats


def model_from_checkpoint(ck: dict) -> "CenterNetSmall":
    """The network of a checkpoint written by services.detector.train.save."""
    cfg = dict(ck.get("config", {}))
    cfg.setdefault("w32", 0)  # checkpoints from before the stride-32 level
    cfg["widths"] = tuple(cfg.get("widths", ModelConfig.widths))
    model = CenterNetSmall(ModelConfig(**cfg))
    model.load_state_dict(ck["state_dict"])
    return model.eval()


class CenterNetSmall(nn.Module):
    def __init__(self, cfg: ModelConfig = ModelConfig()) -> None:
        super().__init__()
        w2, w4, w8, w16 = cfg.widths
        self.cfg = cfg
        self.stem = nn.Sequential(conv_bn(3, w2, 2), conv_bn(w2, w4, 2))          # /4
        self.s4 = Block(w4)
        self.down8 = conv_bn(w4, w8, 2)
        self.s8 = Block(w8)
        self.down16 = conv_bn(w8, w16, 2)
        self.s16 = nn.Sequential(Block(w16), Block(w16))
        if cfg.w32:
            self.down32 = conv_bn(w16, cfg.w32, 2)
            self.s32 = Block(cfg.w32)
            self.lat16 = conv_bn(cfg.w32, w16, k=1)
            self.up16 = conv_bn(w16, w16)
        self.lat8 = conv_bn(w16, w8, k=1)
        self.up8 = conv_bn(w8, w8)
        self.lat4 = conv_bn(w8, w4, k=1)
        self.up4 = conv_bn(w4, cfg.head)
        self.hm = nn.Conv2d(cfg.head, cfg.n_classes, 1)
        self.wh = nn.Conv2d(cfg.head, 2, 1)
        self.off = nn.Conv2d(cfg.head, 2, 1)
        # focal-loss prior: start with a low object probability everywhere
        nn.init.constant_(self.hm.bias, -4.6)
        self.register_buffer("mean", torch.tensor([0.45, 0.40, 0.30]).view(1, 3, 1, 1))

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        x = (x - self.mean) * 4.0
        f4 = self.s4(self.stem(x))
        f8 = self.s8(self.down8(f4))
        f16 = self.s16(self.down16(f8))
        if self.cfg.w32:
            f32 = self.s32(self.down32(f16))
            f16 = self.up16(f16 + F.interpolate(self.lat16(f32), size=f16.shape[-2:], mode="nearest"))
        u8 = self.up8(f8 + F.interpolate(self.lat8(f16), size=f8.shape[-2:], mode="nearest"))
        u4 = self.up4(f4 + F.interpolate(self.lat4(u8), size=f4.shape[-2:], mode="nearest"))
        return {"heatmap": self.hm(u4), "size": self.wh(u4), "offset": self.off(u4)}


def to_tensor(bgr: np.ndarray) -> torch.Tensor:
    """HxWx3 uint8 BGR -> [1, 3, H, W] float in 0..1 (RGB order)."""
    t = torch.from_numpy(np.ascontiguousarray(bgr[..., ::-1])).permute(2, 0, 1).float().div_(255.0)
    return t.unsqueeze(0)


def n_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())

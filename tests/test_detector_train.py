"""A short training run lowers the loss; targets encode what the decoder reads back."""
from __future__ import annotations

import numpy as np
import torch

from services.detector.data import random_crop
from services.detector.model import CLASSES, CenterNetSmall
from services.detector.tiling import decode
from services.detector.train import TrainConfig, build_pool, detection_loss, encode_targets, make_batch, train
from shared.scenario import load_scenario


def test_targets_decode_back_to_the_boxes():
    boxes = np.array([[30.0, 40.0, 58.0, 67.0], [200.0, 100.0, 270.0, 150.0]], np.float32)
    t = encode_targets(boxes, np.array([0, 2]), np.zeros(2, bool), 256, 448)
    logit = np.where(t["hm"] >= 1.0, 8.0, -8.0).astype(np.float32)
    out = {"heatmap": torch.from_numpy(logit)[None], "size": torch.from_numpy(t["size"])[None],
           "offset": torch.from_numpy(t["off"])[None]}
    res = sorted(decode(out, 0.5)[0], key=lambda r: r[0])
    assert [r[0] for r in res] == [0, 2]
    np.testing.assert_allclose(np.stack([r[2] for r in res]), boxes, atol=1e-3)


def test_short_training_lowers_the_loss():
    cam = load_scenario("valun_bay").camera
    # small crops keep this quick on a busy 2-core machine
    rng = np.random.default_rng(0)
    pool = [random_crop(s, rng, 160, 128) for s in build_pool(cam, 12, seed0=5_000_000, log_every=0)]
    pool = [s for s in pool if len(s.classes)] + [s for s in pool if not len(s.classes)][:2]
    torch.manual_seed(0)
    model = CenterNetSmall()
    x, t = make_batch(pool[:8], torch.device("cpu"))

    def held_loss() -> float:
        model.eval()
        with torch.no_grad():
            return float(detection_loss(model(x), t)[0])

    before = held_loss()
    cfg = TrainConfig(steps=50, batch=4, lr=3e-3, time_budget_s=60, device="cpu", threads=1)
    model, losses = train(cam, cfg, model=model, pool=pool)
    after = held_loss()
    assert len(losses) >= 10
    assert after < 0.75 * before, (before, after)
    assert np.mean(losses[-5:]) < np.mean(losses[:5])
    assert model.hm.out_channels == len(CLASSES)

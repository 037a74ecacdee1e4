"""Hard-negative training tiles (issue 15) and fine-tuning from existing weights."""
from __future__ import annotations

from collections import Counter

import numpy as np
import torch

from services.detector import data, evaluate
from services.detector.cli import main as detector_cli
from services.detector.model import CenterNetSmall
from services.detector.train import TrainConfig, load_model, pool_seeds, save
from shared.scenario import load_scenario


def test_hard_tiles_are_the_declared_fraction_and_spread_evenly():
    for n, f in ((40, 0.25), (1600, 0.5), (2400, 0.3), (7, 0.5)):
        seeds = pool_seeds(n, hard_fraction=f)
        hard = [i for i, (_, h) in enumerate(seeds) if h]
        assert len(hard) == int(n * f + 1e-9)
        assert all(s == data.HARD_SEED0 + i for i, (s, h) in enumerate(seeds) if h)
        assert all(s == i for i, (s, h) in enumerate(seeds) if not h)
        if len(hard) > 1:   # evenly spread: no gap wider than the fraction's period (+1)
            assert max(np.diff(hard)) <= int(np.ceil(1 / f)) + 1
        assert pool_seeds(n, hard_fraction=f) == seeds   # deterministic
    # no fraction: the original pool, seeds 0 .. n-1
    assert pool_seeds(50) == [(i, False) for i in range(50)]


def test_hard_looks_are_named_conditions_drawn_by_weight():
    looks = Counter(data.hard_look(data.HARD_SEED0 + i) for i in range(3000))
    declared = dict(data.HARD_LOOKS)
    assert set(looks) == set(declared)
    total = sum(declared.values())
    for look, w in declared.items():
        assert look != ("mixed", "mixed", "mixed")
        assert abs(looks[look] / 3000 - w / total) < 0.03, (look, looks[look])
    assert [data.hard_look(data.HARD_SEED0 + i) for i in range(20)] == \
        [data.hard_look(data.HARD_SEED0 + i) for i in range(20)]


def test_hard_tile_is_deterministic_and_rendered_under_its_look():
    cam = load_scenario("valun_bay").camera
    seed = next(data.HARD_SEED0 + i for i in range(100) if data.hard_look(data.HARD_SEED0 + i)[2] == "hard")
    a, b = data.render_hard_tile(cam, seed), data.render_hard_tile(cam, seed)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.boxes, b.boxes)
    assert a.render_seed == seed and a.name.startswith(f"hard-{seed}-")
    assert a.name.endswith("-hard")
    # the same scene under the renderer's own look is another image
    plain = data.render_tile(cam, seed)
    assert not np.array_equal(plain.image, a.image)


def test_training_seeds_are_disjoint_from_every_evaluation_seed():
    """Tile seeds and the image seeds the renderer gets, for the default pool and the
    fine-tune's (2400 tiles, half hard), against the validation/test splits, the accuracy
    test's frames and every image of the condition passes (as many as 64 + 32 passes)."""
    cam = load_scenario("valun_bay").camera
    held = evaluate.heldout_render_seeds() | evaluate.heldout_render_seeds(n_frames=64)
    cond = evaluate.condition_render_seeds(64, 32)
    assert evaluate.condition_render_seeds(12, 6) <= cond
    assert len(evaluate.condition_render_seeds(12, 6)) == 3 * 18
    used: set[int] = set()
    for n, f, h0 in ((2400, 0.0, data.HARD_SEED0), (2400, 0.5, data.HARD_SEED0), (2400, 0.5, data.HARD_SEED0_ROUND2)):
        for s, hard in pool_seeds(n, hard_fraction=f, hard_seed0=h0):
            used.add(s)
            look = data.hard_look(s) if hard else None
            used.add(data.tile_scene(cam, s, look=look)[4])
    assert not used & held
    assert not used & cond
    # the tuning set of passes (choices are made there) is disjoint from training and the reported passes
    tune = evaluate.condition_render_seeds(64, 32, seed0=evaluate.CONDITIONS_TUNING_SEED0)
    assert not used & tune and not tune & cond and not tune & held


def test_fine_tune_starts_from_the_given_weights(tmp_path):
    torch.manual_seed(3)
    parent = CenterNetSmall()
    init = tmp_path / "parent.pt"
    save(parent, init, {"note": "parent"}, thresholds={"target": 0.61, "drifter": 0.4, "boat": 0.45})
    out = tmp_path / "child.pt"
    # learning rate 0: two steps through the CLI leave the parent's convolution weights as they were
    rc = detector_cli(["train", "--init", str(init), "--tiles", "4", "--hard-fraction", "0.5", "--steps", "2",
                       "--batch", "2", "--lr", "0", "--threads", "1", "--device", "cpu", "--no-eval",
                       "--out", str(out)])
    assert rc == 0
    child, ck = load_model(out)
    ps, cs = parent.state_dict(), child.state_dict()
    conv = [k for k, v in ps.items() if k.endswith("weight") and v.ndim == 4]
    assert conv and all(torch.equal(ps[k], cs[k]) for k in conv)
    assert ck["thresholds"]["target"] == 0.61        # the parent's thresholds travel until re-measured
    assert ck["meta"]["train"]["init"] == str(init) and ck["meta"]["train"]["hard_fraction"] == 0.5
    assert ck["meta"]["steps_done"] == 2 and ck["meta"]["init_meta"] == {"note": "parent"}
    assert ck["meta"]["command"].startswith("valun detector train --init ")
    # and a learning rate moves them from there (a fresh model would differ everywhere)
    cfg = TrainConfig(steps=2, batch=2, lr=1e-3, device="cpu", threads=1, init=str(init), time_budget_s=60)
    from services.detector.train import build_pool, train
    pool = build_pool(load_scenario("valun_bay").camera, 4, log_every=0, hard_fraction=0.5)
    moved, _ = train(load_scenario("valun_bay").camera, cfg, pool=pool)
    ms = moved.state_dict()
    diff = [float((ms[k] - ps[k]).abs().max()) for k in conv]
    assert 0 < max(diff) < 0.05

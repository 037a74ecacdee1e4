"""The second-stage board verifier (services.detector.verify, issue 15)."""
from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from services.detector import evaluate, verify
from services.detector.tiling import Det, Detector
from services.detector.train import load_model
from shared.scenario import load_scenario


def _board_image(gsd_m: float, side_m: float = 0.5, w_px: int = 200, centre=(100.0, 80.0)) -> np.ndarray:
    img = np.full((160, w_px, 3), (90, 60, 20), np.uint8)      # BGR sea
    h = side_m / gsd_m / 2
    cx, cy = centre
    cv2.rectangle(img, (round(cx - h), round(cy - h)), (round(cx + h) - 1, round(cy + h) - 1), (30, 200, 240), -1)
    return img


def test_metric_crop_covers_the_same_ground_at_any_scale():
    """A 0.5 m board covers the same pixels of the 2 m crop at 5 and at 8 cm/px."""
    a = verify.metric_crop(_board_image(0.05), 100.0, 80.0, 0.05)
    b = verify.metric_crop(_board_image(0.08), 100.0, 80.0, 0.08)
    assert a.shape == b.shape == (verify.CROP_PX, verify.CROP_PX, 3)
    ya = (a[..., 1] > 130).sum()
    yb = (b[..., 1] > 130).sum()
    expected = (0.5 / (verify.CROP_M / verify.CROP_PX)) ** 2       # 8 x 8 crop pixels
    assert abs(ya - expected) <= 0.3 * expected and abs(yb - expected) <= 0.3 * expected
    # centred: the board's pixels are symmetric about the crop's centre
    for c in (a, b):
        ys, xs = np.nonzero(c[..., 1] > 130)
        assert abs(xs.mean() - (verify.CROP_PX - 1) / 2) < 0.75 and abs(ys.mean() - (verify.CROP_PX - 1) / 2) < 0.75
    # padded crops hold the plain crop at their centre
    p = verify.metric_crop(_board_image(0.05), 100.0, 80.0, 0.05, pad_px=verify.MINE_PAD_PX)
    assert np.array_equal(verify.centre(p[None])[0], a)


def _shapes(rng, n):
    """Mined-like crops: square yellow boards (1) against elongated yellow hulls (0)."""
    crops, labels = [], []
    for k in range(n):
        gsd = rng.uniform(0.055, 0.09)
        img = np.full((160, 200, 3), (90, 60, 20), np.uint8)
        if k % 2:
            img = _board_image(gsd)
        else:
            a, b = rng.uniform(0.35, 0.6) / gsd, rng.uniform(0.1, 0.18) / gsd
            cv2.ellipse(img, (100, 80), (round(a), round(b)), float(rng.uniform(0, 180)), 0, 360, (30, 190, 235), -1)
        crops.append(verify.metric_crop(img, 100.0, 80.0, gsd, pad_px=verify.MINE_PAD_PX))
        labels.append(k % 2)
    lab = np.array(labels)
    return verify.Mined(np.stack(crops), lab, np.where(lab == 1, 0.8, 0.7), np.arange(n))


def test_verifier_learns_a_separable_set_and_its_gate_keeps_the_chosen_share():
    rng = np.random.default_rng(4)
    torch.set_num_threads(1)
    net = verify.train_net(_shapes(rng, 120), steps=150, batch=32, lr=3e-3, seed=1)
    val = _shapes(rng, 80)
    p = verify.predict(net, val.crops)
    assert p[val.label == 1].mean() > 0.8 and p[val.label == 0].mean() < 0.2
    tau = verify.choose_tau(p, val.label, val.score, 0.5, keep=0.05)
    s = verify.summary(p, val, tau, 0.5)
    assert s["boards_at_threshold"] == 40 and s["boards_kept"] >= 38
    assert s["false_kept"] <= 10


def test_gate_drops_only_low_target_detections_and_round_trips_through_a_checkpoint():
    torch.manual_seed(0)
    v = verify.Verifier(verify.VerifierNet().eval(), tau=0.5)
    img = _board_image(0.072)
    dets = [Det("target", 0.9, 90, 70, 110, 90), Det("drifter", 0.9, 10, 10, 20, 20), Det("target", 0.6, 150, 20, 160, 30)]
    p = v.probs(img, [d.center for d in dets if d.cls == "target"], 0.072)
    kept = v.filter(img, dets, 0.072)
    assert any(d.cls == "drifter" for d in kept)
    assert [d for d in kept if d.cls == "target"] == [d for d, pi in zip([dets[0], dets[2]], p) if pi >= 0.5]
    back = verify.Verifier.from_checkpoint({"verifier": v.to_checkpoint()})
    assert back.tau == 0.5 and np.allclose(back.probs(img, [(100.0, 80.0)], 0.072), v.probs(img, [(100.0, 80.0)], 0.072))
    assert verify.Verifier.from_checkpoint({}) is None
    # at the fine scale (a full frame's 1.8 cm/px) the gate lets everything through
    shut = verify.Verifier(verify.VerifierNet().eval(), tau=1.5)
    assert shut.filter(img, dets, 0.018) == dets and shut.filter(img, dets, 0.072) == [dets[1]]


def test_detector_applies_the_gate_at_the_coarse_scale_only():
    """A gate that drops every board (tau above 1) removes the targets of a 1320 px frame
    and leaves a full-resolution frame's alone."""
    cam = load_scenario("valun_bay").camera
    model, ck = load_model(Detector().weights_path)
    shut = verify.Verifier(verify.VerifierNet().eval(), tau=1.5)
    objs, q, _ = evaluate.heldout_scene(cam, 20_005_000, 75.0, 1320)
    from shared.render import render_capture
    img, _ = render_capture(cam, 0.0, 0.0, 75.0, q, objs, seed=20_005_000, width_px=1320)
    plain = Detector.from_model(model, ck["thresholds"]).detect(img, gsd_m=0.072)
    gated = Detector.from_model(model, ck["thresholds"], verifier=shut).detect(img, gsd_m=0.072)
    assert any(d.cls == "target" for d in plain)
    assert not any(d.cls == "target" for d in gated)
    assert [d for d in gated] == [d for d in plain if d.cls != "target"]
    # at 1.8 cm/px (a full frame's scale) the gate is not applied
    small = img[:400, :600]
    a = Detector.from_model(model, ck["thresholds"], tile=320, overlap=64).detect(small, gsd_m=0.018)
    b = Detector.from_model(model, ck["thresholds"], verifier=shut, tile=320, overlap=64).detect(small, gsd_m=0.018)
    assert a == b


def test_mining_seeds_are_disjoint_from_every_evaluation_seed():
    cam = load_scenario("valun_bay").camera
    used = verify.mining_render_seeds(cam, 6000)
    assert len(used) > 6000
    held = evaluate.heldout_render_seeds() | evaluate.heldout_render_seeds(n_frames=64)
    cond = evaluate.condition_render_seeds(64, 32)
    tune = evaluate.condition_render_seeds(64, 32, seed0=evaluate.CONDITIONS_TUNING_SEED0)
    assert not used & held and not used & cond and not used & tune


def test_mining_labels_boards_and_false_detections():
    cam = load_scenario("valun_bay").camera
    det = Detector(threads=1, workers=1, use_verifier=False)
    m = verify.mine(cam, det, 12)
    n = verify.CROP_PX + 2 * verify.MINE_PAD_PX
    assert m.crops.shape[1:] == (n, n, 3) and len(m.crops) == len(m.label) == len(m.score) == len(m.tile)
    assert (m.label == 1).sum() > 10
    # every labelled board appears once as a centre crop (score NaN), detections carry their score
    assert np.isnan(m.score[m.label == 1]).any() and np.isfinite(m.score).any()
    assert np.all(m.score[np.isfinite(m.score)] >= verify.MINE_SCORE_MIN)
    assert set(m.tile) <= set(range(12)) and not math.isnan(float(m.label.mean()))


def test_evaluation_keeps_the_first_stage_for_the_thresholds():
    """run_frames with a verifier: the gated detections are scored, the detector's own are
    kept (evaluate.measure chooses the thresholds on them); full-resolution frames are not gated."""
    cam = load_scenario("valun_bay").camera
    model, ck = load_model(Detector().weights_path)
    shut = verify.Verifier(verify.VerifierNet().eval(), tau=1.5)
    det = Detector.from_model(model, ck["thresholds"])
    fr = evaluate.run_frames(cam, det, [evaluate.TEST_SEED0 + 5000], 1320, verifier=shut)[0]
    assert fr.first_stage is not None and any(d.cls == "target" for d in fr.first_stage)
    assert not any(d.cls == "target" for d in fr.dets)
    back = fr.before_verifier()
    assert back.dets is fr.first_stage and back.first_stage is None and back.labels is fr.labels
    plain = evaluate.FrameResult([], [])
    assert plain.before_verifier() is plain

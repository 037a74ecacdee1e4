"""The shipped weights on a small held-out synthetic set (seeds never used in training):
board recall >= 0.90 at precision >= 0.90 at the shipped operating threshold."""
from __future__ import annotations

import json

import pytest

from services.detector.data import altitude_for_gsd
from services.detector.evaluate import (TEST_SEED0, FrameResult, fp_per_empty_frame, match, pr_at,
                                        render_empty, render_heldout)
from services.detector.tiling import METRICS_PATH, WEIGHTS_PATH, Detector
from services.detector.recall import sensing_recall
from shared.scenario import load_scenario, wilson_lower

pytestmark = pytest.mark.skipif(not WEIGHTS_PATH.exists(), reason="no shipped weights")


def test_shipped_weights_reach_the_goal():
    cam = load_scenario("valun_bay").camera
    det = Detector(threads=1)  # one thread: the test machine is shared
    # frames at the full-resolution scale (1.8 cm/px) on a 1320 px frame: the same
    # pixels a full frame's tiles see, at a sixteenth of the cost
    w = 1320
    alt = altitude_for_gsd(cam, 0.018, w)
    frames = []
    for i in range(14):
        img, labels, gsd = render_heldout(cam, TEST_SEED0 + 5000 + i, w, alt_m=alt)
        frames.append(FrameResult(labels, det.detect(img, gsd_m=gsd)))
    st = match(frames)["target"]
    p, r, tp, fp = pr_at(st, det.threshold)
    assert st.n_gt >= 50
    assert r >= 0.90 and p >= 0.90, f"boards: recall {r:.3f} precision {p:.3f} ({tp} tp, {fp} fp of {st.n_gt})"


def test_few_false_boards_on_empty_sea():
    """Empty-sea frames at the simulator's width (what the onboard detector sees on
    almost every capture of a search): hardly any board detections at the threshold."""
    cam = load_scenario("valun_bay").camera
    det = Detector(threads=1)
    frames = []
    for i in range(16):
        img, labels, gsd = render_empty(cam, TEST_SEED0 + 6000 + i, cam.render_w_px)
        assert labels == []
        frames.append(FrameResult(labels, det.detect(img, gsd_m=gsd), empty=True))
    # measured on 72 held-out empty frames: 0.153 per frame (metrics.json sim_res; base weights 0.125)
    assert fp_per_empty_frame(frames, "target", det.threshold) <= 0.5


def test_metrics_file_is_what_the_scenario_reads():
    m = json.loads(METRICS_PATH.read_text())
    b = m["boards"]
    assert b["recall"] >= 0.90 and b["precision"] >= 0.90
    assert b["tp"] == round(b["recall"] * b["n_gt"])
    # the sensing model takes the lower end of the Wilson interval of tp of n_gt, for the
    # images the detector gets (full resolution here)
    got = sensing_recall(load_scenario("valun_bay"), image_w_px=m["full_res"]["width_px"], metrics=m)
    row = next(r for r in m["recall_conditions"]["rows"] if r["width_px"] == got.width_px
               and r["altitude_m"] == 75.0 and r["sea_state"] == "mixed") if "recall_conditions" in m else b
    assert got.r == pytest.approx(wilson_lower(row["tp"], row["n_gt"]))
    # both resolutions report every class, with false positives per empty-sea frame
    for per_class in (m["per_class"], m["sim_res"]["per_class"]):
        assert set(per_class) == {"target", "drifter", "boat"}
        for c in per_class.values():
            assert {"precision", "recall", "ap50", "fp_per_empty_frame"} <= set(c)
            assert c["fp_per_empty_frame"] is not None
    assert m["full_res"]["n_empty"] > 0 and m["sim_res"]["n_empty"] > 0

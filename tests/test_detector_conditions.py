"""Figures per flight condition on passes of overlapping images (services/detector/evaluate.py
score_pass) and the renderer's declared conditions (shared/render.py named_conditions)."""
from __future__ import annotations

import numpy as np
import pytest

from services.detector.evaluate import PASS_SPACING_M, Condition, PassFrame, score_pass
from services.detector.tiling import Det
from shared.camera import ground_to_pixel, nadir_quaternion
from shared.render import Label, SeaConditions, named_conditions
from shared.scenario import load_scenario

CAM = load_scenario("valun_bay").camera
W = 1320


def _frame(y_m: float, boards: dict[int, tuple[float, float]], seen: set[int], false_at=()) -> PassFrame:
    """A northward image at (0, y_m), 75 m: labels of the boards inside, detections of ``seen``
    and false ones at ground points ``false_at``."""
    q = nadir_quaternion(0.0)
    labels, dets = [], []
    for oid, (x, y) in boards.items():
        u, v = ground_to_pixel(CAM, x, y, 0.0, y_m, 75.0, q, image_w_px=W)
        if 5 < u < W - 5 and 5 < v < 737:
            labels.append(Label("target", u - 3.5, v - 3.5, u + 3.5, v + 3.5, oid, 1.0))
            if oid in seen:
                dets.append(Det("target", 0.9, u - 3.5, v - 3.5, u + 3.5, v + 3.5))
    for x, y in false_at:
        u, v = ground_to_pixel(CAM, x, y, 0.0, y_m, 75.0, q, image_w_px=W)
        dets.append(Det("target", 0.8, u - 3, v - 3, u + 3, v + 3))
    return PassFrame(0.0, y_m, 75.0, q, W, labels, dets)


def test_a_board_missed_in_one_image_is_still_found_per_object_and_a_lone_false_alarm_is_suspicious():
    boards = {0: (0.0, 0.0), 1: (20.0, 10.0)}
    frames = [_frame(-PASS_SPACING_M, boards, {1}), _frame(0.0, boards, {1}, false_at=[(-30.0, -5.0)]),
              _frame(PASS_SPACING_M, boards, {0, 1})]
    s = score_pass(CAM, frames, 0.5, recall=0.9)
    assert s["images"] == 3 and s["fp_image"] == 1
    assert s["n_objects"] == 2 and s["objects_found"] == 2          # board 0 seen only in the last image
    assert s["objects_alerted"] == 1     # ... so its object is suspicious: the operator is not asked about it
    assert s["tp_image"] < s["n_gt_image"]                          # ... but missed per image
    assert s["false_objects"] == 1 and s["false_objects_not_suspicious"] == 0   # seen once, covered twice
    assert s["area_m2"] == pytest.approx(95.0 * 53.4, rel=0.02)
    # the same false alarm in two of the three images covering it is one false object, still
    # suspicious (LR = r/q (1-r)/(1-q) = 0.43: the first view is the prior's); in all three
    # (a persistent clutter object) it is not
    frames[2] = _frame(PASS_SPACING_M, boards, {0, 1}, false_at=[(-30.0, -5.0)])
    s = score_pass(CAM, frames, 0.5, recall=0.9)
    assert s["fp_image"] == 2 and s["false_objects"] == 1 and s["false_objects_not_suspicious"] == 0
    frames[0] = _frame(-PASS_SPACING_M, boards, {1}, false_at=[(-30.0, -5.0)])
    s = score_pass(CAM, frames, 0.5, recall=0.9)
    assert s["fp_image"] == 3 and s["false_objects"] == 1 and s["false_objects_not_suspicious"] == 1
    # a box off a board (IoU < 0.5) where that image missed the board joins the board's object: no false object
    frames = [_frame(-PASS_SPACING_M, boards, {0, 1}), _frame(0.0, boards, {1}, false_at=[(0.4, 0.4)]),
              _frame(PASS_SPACING_M, boards, {0, 1})]
    s = score_pass(CAM, frames, 0.5, recall=0.9)
    assert s["objects_alerted"] == 2 and s["false_objects"] == 0
    # a second box on a board's edge in an image that also boxed the board: a false detection
    # per image (IoU < 0.5), but the same thing as an object (the same-image merge, objects.py)
    frames = [_frame(-PASS_SPACING_M, boards, {0, 1}), _frame(0.0, boards, {0, 1}, false_at=[(0.5, 0.3)]),
              _frame(PASS_SPACING_M, boards, {0, 1})]
    s = score_pass(CAM, frames, 0.5, recall=0.9)
    assert s["fp_image"] == 1 and s["false_objects"] == 0 and s["objects_alerted"] == 2
    s = score_pass(CAM, frames, 0.5, recall=0.9, fusion={"same_image_merge_m": 0.0})
    assert s["fp_image"] == 1 and s["false_objects"] == 1                  # before the merge: its own object


def test_declared_conditions():
    assert named_conditions(np.random.default_rng(0)) is None                 # mixed: the renderer's draw
    rough = named_conditions(np.random.default_rng(0), sea_state="rough")
    assert isinstance(rough, SeaConditions) and rough.foam_streaks > 0 and rough.whitecaps == 0.8
    assert named_conditions(np.random.default_rng(0), glint="none").glint == 0.0
    hard = named_conditions(np.random.default_rng(0), clutter="hard")
    assert hard.small_craft == 1.0 and hard.debris >= 0.8
    assert SeaConditions.draw(np.random.default_rng(0)).small_craft == 0.0    # the default look has none
    with pytest.raises(ValueError, match="glint"):
        named_conditions(np.random.default_rng(0), glint="blinding")
    assert Condition.parse("1320:60") == Condition(1320, 60.0)
    assert Condition.parse("1320:75:rough:strong:hard") == Condition(1320, 75.0, "rough", "strong", "hard")
    with pytest.raises(ValueError):
        Condition.parse("1320:75:stormy")


def test_the_scenario_declares_the_renderers_conditions():
    """[detector] sea_state / glint / clutter choose the recall row: the renderer's names."""
    import dataclasses

    from shared.config import DetectorConfig
    from shared.render import CLUTTERS, GLINTS, SEA_STATES

    meta = {f.name: f.metadata for f in dataclasses.fields(DetectorConfig)}
    assert set(meta["sea_state"]["choices"]) == set(SEA_STATES)
    assert set(meta["glint"]["choices"]) == set(GLINTS) and set(meta["clutter"]["choices"]) == set(CLUTTERS)


@pytest.mark.heavy
def test_measure_conditions_on_one_pass():
    """One populated pass of three rendered 1320 px images through the shipped weights."""
    from services.detector.evaluate import measure_conditions
    from services.detector.tiling import WEIGHTS_PATH, thresholds_from
    from services.detector.train import load_model

    if not WEIGHTS_PATH.exists():
        pytest.skip("no shipped weights")
    model, ck = load_model(str(WEIGHTS_PATH))
    (row,) = measure_conditions(CAM, model, thresholds_from(ck), [Condition(W, 75.0)], 1, n_empty=0)
    assert row["images"] == 3 and row["n_gt"] > 0 and 0 <= row["tp"] <= row["n_gt"]
    assert row["objects"] > 0 and row["objects_found"] <= row["objects"]

"""Detections fused into objects and scored by the images that covered them (services/detector/objects.py)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from services.detector.objects import FusionConfig, ObjectFuser
from services.gcs.sensing import nadir_footprint


def _pass(fuser: ObjectFuser, uav: int, t0: float, x0: float, y: float, n: int, heading: float = 90.0,
          speed: float = 8.0, dt: float = 3.0) -> list[tuple[str, float, float]]:
    """n images along an eastward track: (capture_id, t, x_centre)."""
    out = []
    for k in range(n):
        t = t0 + k * dt
        x = x0 + speed * (t - t0)
        cid = f"{uav}-{int(t)}"
        fuser.add_capture(cid, t, nadir_footprint(x, y, heading, 95.0, 53.4), True)
        out.append((cid, t, x))
    return out


def test_a_board_seen_in_every_covering_image_is_one_object_strong_when_seen_again():
    f = ObjectFuser(FusionConfig(recall=0.9))
    caps = _pass(f, 1, 0.0, -60.0, 0.0, 16)
    covering = [c for c in caps if abs(c[2] - 0.0) < 53.4 / 2 - 3.0]        # along-track half length
    assert len(covering) == 2
    rng = np.random.default_rng(0)
    ids = {f.add_detection(f"d{k}", cid, 1, t, "target", 0.8, rng.normal(0, 2), rng.normal(0, 2))
           for k, (cid, t, _) in enumerate(covering)}
    assert len(ids) == 1
    (o,) = f.scored()
    assert len(o.views) == len(covering) and o.seen == o.covering == len(covering)
    # the first view made the object (its evidence is the prior pi = 0.5); the second is r / q = 3
    assert o.likelihood_ratio == pytest.approx(0.9 / 0.3) and o.p_real == pytest.approx(0.75)
    assert o.state == "candidate"
    # a second pass sees it in both its images again: LR = 3^3, P(real) 0.96
    caps2 = _pass(f, 2, 100.0, -60.0, 0.0, 16)
    for k, (cid, t, x) in enumerate(caps2):
        if abs(x) < 53.4 / 2 - 3.0:
            f.add_detection(f"e{k}", cid, 2, t, "target", 0.8, rng.normal(0, 2), rng.normal(0, 2))
    (o,) = f.scored()
    assert o.seen == o.covering == 4 and o.likelihood_ratio == pytest.approx(27.0)
    assert o.state == "strong" and o.p_real >= 0.85
    assert abs(o.x_m) < 3 and abs(o.y_m) < 3


def test_seen_once_when_the_overlapping_images_saw_nothing_is_suspicious():
    f = ObjectFuser(FusionConfig(recall=0.9, recur_false=0.3, prior_real=0.5))
    caps = _pass(f, 1, 0.0, -60.0, 0.0, 16)
    covering = [c for c in caps if abs(c[2]) < 53.4 / 2 - 3.0]
    cid, t, _ = covering[0]
    f.add_detection("glint", cid, 1, t, "target", 0.6, 1.0, 0.0)
    (o,) = f.scored()
    assert o.seen == 1 and o.covering == len(covering) == 2        # a pass covers a point about twice
    assert o.state == "suspicious" and o.likelihood_ratio == pytest.approx(0.1 / 0.7)   # the other image's miss
    _pass(f, 2, 100.0, -60.0, 0.0, 16)                              # a second pass sees nothing there either
    (o,) = f.scored()
    assert o.covering == 4 and o.p_real < 0.01


def test_nearby_objects_and_boxes_in_one_image_stay_apart():
    f = ObjectFuser()
    f.add_capture("1-0", 0.0, nadir_footprint(0, 0, 90.0, 95.0, 53.4))
    f.add_capture("1-3", 3.0, nadir_footprint(24, 0, 90.0, 95.0, 53.4))
    a = f.add_detection("a", "1-0", 1, 0.0, "target", 0.9, 0.0, 0.0)
    b = f.add_detection("b", "1-0", 1, 0.0, "target", 0.9, 6.0, 0.0)      # same image: two boards
    c = f.add_detection("c", "1-3", 1, 3.0, "target", 0.9, 40.0, 10.0)     # 40 m away: another one
    d = f.add_detection("d", "1-3", 1, 3.0, "target", 0.9, 0.5, 0.3)       # the first board again
    e = f.add_detection("e", "1-3", 1, 3.0, "drifter", 0.9, 6.2, 0.1)      # another class
    assert len({a, b, c, e}) == 4 and d == a
    assert f.add_detection("d", "1-3", 1, 3.0, "target", 0.9, 0.5, 0.3) == a   # a re-delivery is not a new view
    assert len(f.objects[a].views) == 2


def test_a_board_boxed_twice_in_one_image_is_one_view_of_one_object():
    f = ObjectFuser(FusionConfig(recall=0.9))
    f.add_capture("1-0", 0.0, nadir_footprint(0, 0, 90.0, 95.0, 53.4))
    f.add_capture("1-3", 3.0, nadir_footprint(24, 0, 90.0, 95.0, 53.4))
    a = f.add_detection("a", "1-0", 1, 0.0, "target", 0.9, 0.0, 0.0)
    b = f.add_detection("b", "1-0", 1, 0.0, "target", 0.5, 0.6, 0.4)      # a second box on its edge
    c = f.add_detection("c", "1-0", 1, 0.0, "target", 0.9, 2.0, 0.0)      # 2 m away: another board
    d = f.add_detection("d", "1-3", 1, 3.0, "target", 0.9, 0.1, 0.1)      # the board in the next image
    assert b == a and d == a and c != a
    (o,) = [x for x in f.scored() if x.object_id == a]
    assert len(o.views) == 3 and o.seen == o.covering == 2                # two images, each once
    assert o.likelihood_ratio == pytest.approx(0.9 / 0.3)
    # the position is the mean over images of each image's mean view
    assert o.x_m == pytest.approx((0.3 + 0.1) / 2) and o.y_m == pytest.approx((0.2 + 0.1) / 2)
    # merging switched off: the second box is an object of its own
    g = ObjectFuser(FusionConfig(recall=0.9, same_image_merge_m=0.0))
    g.add_capture("1-0", 0.0, nadir_footprint(0, 0, 90.0, 95.0, 53.4))
    assert g.add_detection("a", "1-0", 1, 0.0, "target", 0.9, 0.0, 0.0) != \
        g.add_detection("b", "1-0", 1, 0.0, "target", 0.5, 0.6, 0.4)
    with pytest.raises(ValueError):
        FusionConfig(same_image_merge_m=-1.0)


def test_a_later_pass_finds_the_object_where_the_water_carried_it():
    u = 0.2                                                              # m/s east

    def drift(x, y, t0, t1):
        return x + u * (t1 - t0), y

    for fn, same in ((drift, True), (None, False)):
        f = ObjectFuser(FusionConfig(drift_sigma_mps=0.02), drift=fn)
        f.add_capture("1-0", 0.0, nadir_footprint(0, 0, 90.0, 95.0, 53.4))
        f.add_capture("2-600", 600.0, nadir_footprint(120, 0, 0.0, 95.0, 53.4))
        a = f.add_detection("a", "1-0", 1, 0.0, "target", 0.9, 0.0, 0.0)
        b = f.add_detection("b", "2-600", 2, 600.0, "target", 0.9, 121.0, 1.0)
        assert (a == b) is same
        if same:
            o = f.objects[a]
            assert o.x_m == pytest.approx(120.5, abs=1.0) and o.t_s == 600.0
            assert {v.uav_id for v in o.views} == {1, 2}


def test_failed_captures_and_bad_input():
    f = ObjectFuser()
    f.add_capture("1-0", 0.0, nadir_footprint(0, 0, 90.0, 95.0, 53.4), success=False)   # saw nothing
    f.add_capture("1-3", 3.0, np.full((4, 2), np.nan))                                   # no footprint
    assert f.add_detection("x", "1-9", 1, 9.0, "target", 0.5, float("nan"), 0.0) is None
    oid = f.add_detection("y", "1-9", 1, 9.0, "target", 0.5, 0.0, 0.0)
    (o,) = f.scored()
    assert o.object_id == oid and o.covering == 1 and o.seen == 1          # its own (unreported) image
    with pytest.raises(ValueError, match="recall"):
        FusionConfig(recall=1.0)


def test_boards_move_with_current_and_leeway_drifters_with_the_current_only():
    """The leeway the GCS believes carries the board objects (not drifters) with the current."""
    from services.detector.objects import LeewaySchedule, flow_drift
    from shared.messages import FlowField, GridSpec

    g = GridSpec(-500.0, -500.0, 10.0, 100, 100)
    flow = FlowField(0.0, g, np.full((100, 100), 0.1, np.float32), np.zeros((100, 100), np.float32), status="ok")
    lw = LeewaySchedule().with_entry(300.0, 0.0, 0.05)       # in force from before the first entry too
    assert lw.with_entry(400.0, 0.0, 0.05) is lw              # an unchanged value is not a new entry
    assert lw.displacement(0.0, 600.0) == pytest.approx((0.0, 30.0))
    lw2 = lw.with_entry(450.0, 0.05, 0.0)                     # a new leeway from 450 s
    assert lw2.displacement(0.0, 600.0) == pytest.approx((7.5, 22.5))
    assert lw2.displacement(600.0, 0.0) == pytest.approx((-7.5, -22.5))
    assert lw2.with_entry(300.0, 0.05, 0.0).t_from_s == (300.0,)   # an older entry replaces the later ones
    d = flow_drift([flow])
    assert d(0.0, 0.0, 0.0, 600.0, leeway=lw) == pytest.approx((60.0, 30.0), abs=1e-3)
    f = ObjectFuser(FusionConfig(drift_sigma_mps=0.01), drift=d, leeway=lw)
    f.add_capture("1-0", 0.0, nadir_footprint(0, 0, 90.0, 95.0, 53.4))
    f.add_capture("2-600", 600.0, nadir_footprint(60, 30, 0.0, 95.0, 53.4))
    a = f.add_detection("a", "1-0", 1, 0.0, "target", 0.9, 0.0, 0.0)
    b = f.add_detection("b", "2-600", 2, 600.0, "target", 0.9, 61.0, 31.0)
    assert a == b and f.objects[a].y_m == pytest.approx(30.5, abs=1.0)
    c = f.add_detection("c", "1-0", 1, 0.0, "drifter", 0.9, 5.0, 0.0)
    assert f.position_at(f.objects[c], 600.0) == pytest.approx((65.0, 0.0), abs=1e-3)
    # with the current only, the board found 31 m downwind is another object (gate 3 x 8.2 m)
    g2 = ObjectFuser(FusionConfig(drift_sigma_mps=0.01), drift=d)
    g2.add_detection("a", "1-0", 1, 0.0, "target", 0.9, 0.0, 0.0)
    assert g2.add_detection("b", "2-600", 2, 600.0, "target", 0.9, 61.0, 31.0) != "obj_a"


def test_the_score_likelihood_is_one_piece_of_evidence_per_object():
    from services.detector.objects import ScoreLikelihood, fusion_config

    lk = ScoreLikelihood(a=-8.0, b=16.0, n_real=150, n_false=15, threshold=0.45)
    assert lk.ratio(0.9) == pytest.approx(ScoreLikelihood.G_MAX)               # clipped
    assert lk.ratio(0.46) < 0.1 < 1.0 < lk.ratio(0.7) and lk.ratio(float("nan")) == 1.0
    cfg = fusion_config({"score_likelihood": {"target": lk.to_dict(), "boat": {"a": "x"}}}, recall=0.9)
    assert cfg.recall == 0.9 and [c for c, _ in cfg.score_likelihood] == ["target"]    # the broken entry left out
    assert cfg.score_ratio("drifter", 0.46) == 1.0
    assert fusion_config({}, None).score_likelihood == () and fusion_config(None, 1.5).recall == 0.99
    assert fusion_config({"score_likelihood": [1, 2]}, 0.9).score_likelihood == ()
    assert fusion_config({"score_likelihood": {"target": lk.to_dict()}}, 0.9, score_likelihood=()).score_likelihood == ()

    def one_view(score: float, cfg: FusionConfig):
        f = ObjectFuser(cfg)
        f.add_capture("a", 0.0, nadir_footprint(0.0, 0.0, 90.0, 95.0, 53.4), True)    # one image covers it
        f.add_detection("d", "a", 1, 0.0, "target", score, 1.0, 0.0)
        (o,) = f.scored()
        return o

    plain = FusionConfig(recall=0.9)
    assert one_view(0.46, plain).state == one_view(0.8, plain).state == "candidate"   # overlap alone: alike
    low, high = one_view(0.46, cfg), one_view(0.8, cfg)
    assert low.state == "suspicious" and high.state == "candidate"     # a high score does not raise LR ...
    assert low.likelihood_ratio == pytest.approx(lk.ratio(0.46))      # no other image: the score alone
    assert high.likelihood_ratio == pytest.approx(1.0)
    raising = dataclasses.replace(cfg, score_raises=True)               # ... unless asked to
    assert one_view(0.8, raising).state == "strong" and one_view(0.46, raising).state == "suspicious"
    # two views: the ratio of their mean score, once
    f = ObjectFuser(cfg)
    f.add_capture("a", 0.0, nadir_footprint(0.0, 0.0, 90.0, 95.0, 53.4), True)
    f.add_capture("b", 3.0, nadir_footprint(24.0, 0.0, 90.0, 95.0, 53.4), True)
    f.add_detection("d1", "a", 1, 0.0, "target", 0.5, 1.0, 0.0)
    f.add_detection("d2", "b", 1, 3.0, "target", 0.7, 1.0, 0.0)
    (o,) = f.scored()
    assert o.seen == o.covering == 2
    assert o.likelihood_ratio == pytest.approx((0.9 / 0.3) * min(lk.ratio(0.6), 1.0))


def test_score_likelihood_fit_recovers_a_logistic_law():
    from services.detector.evaluate import ClassStats, score_likelihood
    from services.detector.objects import ScoreLikelihood

    rng = np.random.default_rng(3)
    s = rng.uniform(0.45, 1.0, 4000)
    real = rng.uniform(size=s.size) < 1 / (1 + np.exp(-(-6.0 + 10.0 * s)))
    d = score_likelihood(ClassStats(int(real.sum()), s.tolist(), real.tolist()), 0.45)
    assert d["a"] == pytest.approx(-6.0, abs=0.8) and d["b"] == pytest.approx(10.0, abs=1.2)
    assert d["n_real"] + d["n_false"] == 4000
    lk = ScoreLikelihood.from_dict(d)
    assert lk.ratio(0.95) > 1 > lk.ratio(0.5)
    # too few false alarms to say anything: none
    assert score_likelihood(ClassStats(10, [0.9] * 10 + [0.5] * 3, [True] * 10 + [False] * 3), 0.45) is None
    # separable data stay finite
    sep = score_likelihood(ClassStats(10, [0.9] * 10 + [0.5] * 10, [True] * 10 + [False] * 10), 0.45)
    assert np.isfinite(sep["a"]) and np.isfinite(sep["b"]) and sep["b"] > 0

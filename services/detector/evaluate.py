"""Accuracy of the detector: precision, recall and AP@0.5 per class on held-out frames.

Held-out frames are whole camera images rendered from 75 m with seeds from ranges that
training never uses: ``VAL_SEED0 + i`` (validation split: the per-class operating
thresholds are chosen there) and ``TEST_SEED0 + i`` (test split: the reported figures). Two image
scales are measured: the camera's full resolution (5280 px wide, 1.8 cm/px, the paper's
setting and the offline mode's) and the UAV simulator's rendering width
(``camera.render_w_px``, 7.2 cm/px, what the onboard detector sees in simulation).

Both splits mix *populated* frames (``heldout_scene``: 3-9 boards, drifters, sometimes a
boat) with *empty-sea* frames (``render_empty``: sea, glint, whitecaps/foam, debris and
yellowish hard negatives, no labelled object), as a real search sees mostly empty sea:
the thresholds are chosen where false positives on empty frames count against the
precision, and every class reports its false positives per empty frame. (The renderer
draws wakes only behind boats, so there are no boat-less wakes among the empty frames.)

Matching: per class, detections by falling score take the unmatched ground-truth box of
highest IoU when it is >= 0.5 (true positive), else count as false positives. Objects
mostly outside the frame (< 50 % of the box inside) are "don't care": a detection on
them is neither a true nor a false positive, and they are not counted as missed.
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from services.detector.model import CLASSES
from services.detector.tiling import Detector, iou
from shared.camera import ground_sampling_distance_m, image_size_px, nadir_quaternion, pixel_to_ground_enu
from shared.scenario import CameraSpec
from shared.render import Label, SceneObject, SeaConditions, render_capture

VAL_SEED0 = 10_000_000
TEST_SEED0 = 20_000_000
DEFAULT_FRAMES = 8        # populated full-resolution frames per split
SIM_FRAMES_PER_FULL = 3   # populated simulator-width frames per full-resolution one
EMPTY_PER_FULL = 2        # empty-sea frames per populated frame at full resolution
EMPTY_PER_SIM = 3         # ... and at the simulator width (cheap: 1320 px)
# seed offsets inside a split (VAL_SEED0 / TEST_SEED0 + offset + i)
FULL_OFF, SIM_OFF, FULL_EMPTY_OFF, SIM_EMPTY_OFF = 0, 1000, 2000, 3000
IOU_MIN = 0.5
MIN_PRECISION = 0.9


@dataclass
class FrameResult:
    labels: list[Label]
    dets: list            # tiling.Det, all above the low scoring floor
    empty: bool = False   # an empty-sea frame (no labelled object)


@dataclass
class ClassStats:
    n_gt: int = 0
    scores: list[float] = field(default_factory=list)
    tp: list[bool] = field(default_factory=list)


def heldout_scene(camera: CameraSpec, seed: int, alt_m: float = 75.0, width_px: int | None = None,
                  heading_deg: float | None = None) -> tuple[list[SceneObject], np.ndarray, float]:
    """Objects for one held-out frame, placed uniformly over the image footprint (plus a
    margin, so some are cut by the border); returns (objects, q_wxyz, heading)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xE7A1]))
    heading = float(rng.uniform(0, 360)) if heading_deg is None else heading_deg
    q = nadir_quaternion(heading, -90 + rng.normal(0, 1.5), rng.normal(0, 1.5))
    w, h = image_size_px(camera, width_px)
    objs: list[SceneObject] = []

    def place(kind: str, n: int) -> None:
        for _ in range(n):
            u, v = rng.uniform(-0.03, 1.03) * w, rng.uniform(-0.03, 1.03) * h
            gx, gy = pixel_to_ground_enu(camera, u, v, 0.0, 0.0, alt_m, q, image_w_px=width_px)
            objs.append(SceneObject(kind, float(gx), float(gy), float(rng.uniform(0, 360)), len(objs)))

    place("target", int(rng.integers(3, 9)))
    place("drifter", int(rng.integers(1, 4)))
    if rng.random() < 0.5:
        place("boat", 1)
    # a board near a drifter, as deployed in the field
    for o in list(objs):
        if o.kind == "drifter" and rng.random() < 0.4:
            d, a = rng.uniform(0.8, 3.0), rng.uniform(0, 2 * math.pi)
            objs.append(SceneObject("target", o.x_m + d * math.cos(a), o.y_m + d * math.sin(a),
                                    float(rng.uniform(0, 360)), len(objs)))
    return objs, q, heading


def render_heldout(camera: CameraSpec, seed: int, width_px: int | None = None, alt_m: float = 75.0):
    objs, q, _ = heldout_scene(camera, seed, alt_m, width_px)
    img, labels = render_capture(camera, 0.0, 0.0, alt_m, q, objs, seed=seed, width_px=width_px)
    return img, labels, ground_sampling_distance_m(camera, alt_m, width_px)


def render_empty(camera: CameraSpec, seed: int, width_px: int | None = None, alt_m: float = 75.0):
    """An empty-sea frame (same pose distribution as ``heldout_scene``, no objects);
    every other seed gets a hard sea (much debris, strong warm glint: the yellowish
    blobs that look like boards). Returns (image, [] labels, gsd m/px)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xE3E7]))
    q = nadir_quaternion(float(rng.uniform(0, 360)), -90 + rng.normal(0, 1.5), rng.normal(0, 1.5))
    cond = SeaConditions.draw(rng)
    if seed % 2:
        cond = dataclasses.replace(cond, debris=float(rng.uniform(0.6, 1.0)), glint=float(rng.uniform(0.5, 1.0)),
                                   glint_warm=float(rng.uniform(0.5, 1.0)), whitecaps=float(rng.uniform(0.2, 0.8)))
    img, labels = render_capture(camera, 0.0, 0.0, alt_m, q, [], seed=seed, width_px=width_px, conditions=cond)
    return img, labels, ground_sampling_distance_m(camera, alt_m, width_px)


def run_frames(camera: CameraSpec, detector: Detector, seeds, width_px: int | None, score_floor: float = 0.05,
               progress=None, empty: bool = False) -> list[FrameResult]:
    out = []
    t0 = time.perf_counter()
    render = render_empty if empty else render_heldout
    for k, s in enumerate(seeds):
        img, labels, gsd = render(camera, s, width_px)
        out.append(FrameResult(labels, detector.detect(img, gsd_m=gsd, score_min=score_floor), empty=empty))
        if progress and (k + 1) % 8 == 0:
            progress(f"  {k + 1}/{len(seeds)} {'empty' if empty else 'populated'} frames at {img.shape[1]} px "
                     f"({time.perf_counter() - t0:.0f} s)")
    return out


def fp_per_empty_frame(frames: list[FrameResult], cls: str, threshold: float) -> float | None:
    """Detections of ``cls`` at or above ``threshold`` per empty-sea frame (all false)."""
    empties = [fr for fr in frames if fr.empty]
    if not empties:
        return None
    n = sum(1 for fr in empties for d in fr.dets if d.cls == cls and d.score >= threshold)
    return n / len(empties)


def match(frames: list[FrameResult], threshold: float = 0.0) -> dict[str, ClassStats]:
    stats = {c: ClassStats() for c in CLASSES}
    for fr in frames:
        for c in CLASSES:
            gts = [l for l in fr.labels if l.cls == c]
            care = np.array([l.visible_frac >= 0.5 for l in gts], bool)
            stats[c].n_gt += int(care.sum())
            ds = sorted((d for d in fr.dets if d.cls == c and d.score >= threshold), key=lambda d: -d.score)
            if not ds:
                continue
            gt_boxes = np.array([l.box for l in gts]).reshape(-1, 4)
            used = np.zeros(len(gts), bool)
            ious = iou(np.array([d.box for d in ds]), gt_boxes) if len(gts) else np.zeros((len(ds), 0))
            for i, d in enumerate(ds):
                cand = np.where(~used, ious[i], -1.0) if len(gts) else np.zeros(0)
                j = int(np.argmax(cand)) if len(cand) else -1
                if j >= 0 and cand[j] >= IOU_MIN:
                    used[j] = True
                    if care[j]:
                        stats[c].scores.append(d.score)
                        stats[c].tp.append(True)
                    continue  # a match on a don't-care object counts for nothing
                stats[c].scores.append(d.score)
                stats[c].tp.append(False)
    return stats


def pr_at(st: ClassStats, threshold: float) -> tuple[float, float, int, int]:
    """(precision, recall, true positives, false positives) at a score threshold."""
    s = np.asarray(st.scores)
    tp = np.asarray(st.tp, bool)
    keep = s >= threshold
    n_tp, n_fp = int(tp[keep].sum()), int((~tp[keep]).sum())
    prec = n_tp / (n_tp + n_fp) if n_tp + n_fp else 1.0
    rec = n_tp / st.n_gt if st.n_gt else float("nan")
    return prec, rec, n_tp, n_fp


def average_precision(st: ClassStats) -> float:
    """Area under the precision envelope (all-point interpolation, as VOC/COCO AP50)."""
    if st.n_gt == 0:
        return float("nan")
    order = np.argsort(-np.asarray(st.scores), kind="stable")
    tp = np.asarray(st.tp, bool)[order]
    if len(tp) == 0:
        return 0.0
    ctp = np.cumsum(tp)
    cfp = np.cumsum(~tp)
    rec = ctp / st.n_gt
    prec = ctp / np.maximum(ctp + cfp, 1)
    mrec = np.concatenate([[0.0], rec, [rec[-1]]])
    mpre = np.concatenate([[1.0], prec, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    idx = np.where(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


def choose_threshold(st: ClassStats, min_precision: float = MIN_PRECISION) -> float:
    """The operating threshold: among the thresholds with precision >= ``min_precision``
    those of the highest recall, and of these the median (a margin on both sides for
    unseen data); when none reaches the precision, the best F1."""
    cands = sorted(set(np.round(np.asarray(st.scores), 4).tolist()) | {0.3})
    rows = []
    for t in cands:
        p, r, _, _ = pr_at(st, t)
        if math.isfinite(r):
            rows.append((t, p, r, 2 * p * r / (p + r) if p + r else 0.0))
    if not rows:
        return 0.3
    ok = [x for x in rows if x[1] >= min_precision and x[2] > 0]  # no detections is no operating point
    if ok:
        best_r = max(x[2] for x in ok)
        plateau = [x[0] for x in ok if x[2] >= best_r - 1e-9]
        return float(plateau[len(plateau) // 2])
    return float(max(rows, key=lambda x: x[3])[0])


def summarize(stats: dict[str, ClassStats], thresholds: dict[str, float],
              frames: list[FrameResult] | None = None) -> dict[str, dict]:
    """Per class at its threshold; with ``frames`` also the false positives per empty
    frame (``fp_per_empty_frame``; ``fp_empty`` and ``fp_populated`` split ``fp``)."""
    out = {}
    for c, st in stats.items():
        p, r, n_tp, n_fp = pr_at(st, thresholds[c])
        out[c] = {"precision": round(p, 4), "recall": round(r, 4) if math.isfinite(r) else None,
                  "ap50": round(average_precision(st), 4) if st.n_gt else None,
                  "n_gt": st.n_gt, "tp": n_tp, "fp": n_fp, "threshold": round(thresholds[c], 4)}
        if frames is not None:
            n_fp_empty = sum(1 for fr in frames if fr.empty for d in fr.dets
                             if d.cls == c and d.score >= thresholds[c])
            fpe = fp_per_empty_frame(frames, c, thresholds[c])
            out[c]["fp_per_empty_frame"] = round(fpe, 4) if fpe is not None else None
            out[c]["fp_empty"] = n_fp_empty
            out[c]["fp_populated"] = n_fp - n_fp_empty
    return out


def _split(camera: CameraSpec, det: Detector, seed0: int, n_full: int, n_sim: int, n_full_empty: int,
           n_sim_empty: int, say) -> tuple[list[FrameResult], list[FrameResult]]:
    """(full-resolution frames, simulator-width frames) of one split, populated + empty."""
    w_sim = camera.render_w_px
    full = run_frames(camera, det, [seed0 + FULL_OFF + i for i in range(n_full)], None, progress=say)
    full += run_frames(camera, det, [seed0 + FULL_EMPTY_OFF + i for i in range(n_full_empty)], None,
                       progress=say, empty=True)
    sim = run_frames(camera, det, [seed0 + SIM_OFF + i for i in range(n_sim)], w_sim, progress=say)
    sim += run_frames(camera, det, [seed0 + SIM_EMPTY_OFF + i for i in range(n_sim_empty)], w_sim,
                      progress=say, empty=True)
    return full, sim


def _seeds(seed0: int, off: int, n: int) -> str:
    return f"{seed0 + off}..{seed0 + off + n - 1}" if n else "none"


def measure(camera: CameraSpec, model, n_frames: int = DEFAULT_FRAMES, threshold: float | None = None,
            progress=None, sim_res: bool = True, empty_per_full: int = EMPTY_PER_FULL,
            empty_per_sim: int = EMPTY_PER_SIM, sim_per_full: int = SIM_FRAMES_PER_FULL) -> dict:
    """Choose the per-class thresholds on the validation split (full-resolution frames
    and frames at the simulator's width, populated and empty-sea, together: one detector
    serves both) and report the test split at full resolution (``boards`` and
    ``per_class``) and at the simulator's width (``sim_res``, ``boards_sim``).
    ``threshold`` forces one threshold for all."""
    det = Detector.from_model(model)
    t0 = time.perf_counter()
    say = progress or (lambda *_: None)
    w_sim = camera.render_w_px
    n_full, n_sim = n_frames, (sim_per_full * n_frames if sim_res else 0)
    n_full_e, n_sim_e = empty_per_full * n_full, empty_per_sim * n_sim
    say(f"validation split: {n_full} populated + {n_full_e} empty full-resolution frames, "
        f"{n_sim} populated + {n_sim_e} empty at {w_sim} px")
    val_full, val_sim = _split(camera, det, VAL_SEED0, n_full, n_sim, n_full_e, n_sim_e, say)
    val_stats = match(val_full + val_sim)
    if threshold is None:
        thresholds = {c: choose_threshold(val_stats[c]) for c in CLASSES}
    else:
        thresholds = {c: float(threshold) for c in CLASSES}
    t_val = time.perf_counter() - t0
    say(f"operating thresholds {thresholds} ({t_val:.0f} s); test split")
    test_full, test_sim = _split(camera, det, TEST_SEED0, n_full, n_sim, n_full_e, n_sim_e, say)

    def describe(seed0: int, n: int, n_e: int, off: int, off_e: int, what: str) -> str:
        return (f"{n} populated + {n_e} empty-sea {what} frames from 75 m, seeds {_seeds(seed0, off, n)} "
                f"(populated), {_seeds(seed0, off_e, n_e)} (empty)")

    per_class = summarize(match(test_full), thresholds, test_full)
    b = per_class["target"]
    full_set = describe(TEST_SEED0, n_full, n_full_e, FULL_OFF, FULL_EMPTY_OFF,
                        f"full-resolution {camera.image_w_px}x{camera.image_h_px}")
    metrics = {
        "boards": {"recall": b["recall"], "precision": b["precision"], "threshold": b["threshold"],
                   "ap50": b["ap50"], "n_gt": b["n_gt"], "tp": b["tp"], "fp": b["fp"],
                   "fp_per_empty_frame": b["fp_per_empty_frame"], "iou_min": IOU_MIN, "set": full_set},
        "per_class": per_class,
        "full_res": {"width_px": camera.image_w_px, "n_populated": n_full, "n_empty": n_full_e, "set": full_set},
        "threshold": b["threshold"],
        "thresholds": {c: round(t, 4) for c, t in thresholds.items()},
        "threshold_rule": f"per class on the validation split: highest recall at precision >= {MIN_PRECISION} "
                          "(median threshold of that plateau), false positives on empty frames included",
        "validation": {"seeds": f"full: {_seeds(VAL_SEED0, FULL_OFF, n_full)} populated, "
                                f"{_seeds(VAL_SEED0, FULL_EMPTY_OFF, n_full_e)} empty; {w_sim} px: "
                                f"{_seeds(VAL_SEED0, SIM_OFF, n_sim)} populated, "
                                f"{_seeds(VAL_SEED0, SIM_EMPTY_OFF, n_sim_e)} empty",
                       "per_class": summarize(val_stats, thresholds, val_full + val_sim),
                       "full_res": summarize(match(val_full), thresholds, val_full),
                       "wall_s": round(t_val, 1)},
    }
    if sim_res:
        sim_class = summarize(match(test_sim), thresholds, test_sim)
        sb = sim_class["target"]
        sim_set = describe(TEST_SEED0, n_sim, n_sim_e, SIM_OFF, SIM_EMPTY_OFF, f"{w_sim} px")
        metrics["sim_res"] = {"width_px": w_sim, "n_populated": n_sim, "n_empty": n_sim_e, "set": sim_set,
                              "per_class": sim_class}
        metrics["boards_sim"] = {k: sb[k] for k in ("recall", "precision", "threshold", "ap50", "n_gt", "tp", "fp",
                                                    "fp_per_empty_frame")} | {"width_px": w_sim, "set": sim_set}
        metrics["validation"]["sim_res"] = summarize(match(val_sim), thresholds, val_sim)
    from services.detector.georef import error_table
    metrics["georef_error_m"] = {"note": "ground error of a pixel from 75 m for telemetry errors (nadir camera, "
                                         "over the image; exact telemetry: < 0.05 m)",
                                 "table": error_table(camera, 75.0, (0.0, 1.0, 2.0, 5.0), (0.0, 2.0, 5.0))}
    metrics["wall_s"] = round(time.perf_counter() - t0, 1)
    metrics["paper"] = {"precision": 0.861, "recall": 0.68}
    return metrics


def evaluate_yolo(model, root: str, thresholds: dict[str, float]) -> dict:
    """Precision/recall/AP per class on a user's labelled folder (native resolution)."""
    from services.detector.data import read_yolo

    det = Detector.from_model(model)
    frames = []
    for s in read_yolo(root):
        labels = [Label(CLASSES[int(c)], *map(float, b)) for b, c in zip(s.boxes, s.classes)]
        frames.append(FrameResult(labels, det.detect(s.image, score_min=0.05)))
    return {"images": len(frames), "per_class": summarize(match(frames), thresholds)}


# --- recall per flight condition (the sensing model's r; services.detector.recall) --------
CONDITIONS_SEED0 = 30_000_000   # a third held-out range: neither training, validation nor test
SEA_STATES = ("mixed", "calm", "rough")


def sea_conditions(state: str, rng: np.random.Generator) -> SeaConditions | None:
    """The renderer's look for a named sea state: ``mixed`` is the renderer's own draw
    (what the UAV simulator renders), ``calm`` few waves and whitecaps, ``rough`` many
    whitecaps, high waves and boards often washed over."""
    if state == "mixed":
        return None
    c = SeaConditions.draw(rng)
    if state == "calm":
        return dataclasses.replace(c, wave_amp=0.05, whitecaps=0.02, washed_prob=0.1)
    if state == "rough":
        return dataclasses.replace(c, wave_amp=0.22, whitecaps=0.8, washed_prob=0.5)
    raise ValueError(f"unknown sea state {state!r} (one of {SEA_STATES})")


def measure_conditions(camera: CameraSpec, model, thresholds: dict[str, float],
                       conditions: list[tuple[int, float, str]], n_frames: int, progress=None) -> list[dict]:
    """Board recall for each (render width px, altitude m, sea state) on ``n_frames``
    populated held-out frames each (seeds CONDITIONS_SEED0 + i, the same scenes for every
    condition: a paired comparison), at the shipped operating threshold. Each row carries
    tp, n_gt, the recall and the lower end of its 95 % Wilson interval."""
    from shared.scenario import wilson_lower

    det = Detector.from_model(model)
    say = progress or (lambda *_: None)
    rows = []
    for width, alt, sea in conditions:
        t0 = time.perf_counter()
        frames = []
        for i in range(n_frames):
            seed = CONDITIONS_SEED0 + i
            objs, q, _ = heldout_scene(camera, seed, alt, width)
            cond = sea_conditions(sea, np.random.default_rng(np.random.SeedSequence([seed, 0x5EA])))
            img, labels = render_capture(camera, 0.0, 0.0, alt, q, objs, seed=seed, width_px=width, conditions=cond)
            gsd = ground_sampling_distance_m(camera, alt, width)
            frames.append(FrameResult(labels, det.detect(img, gsd_m=gsd, score_min=0.05)))
        st = match(frames)["target"]
        _, r, tp, fp = pr_at(st, thresholds["target"])
        row = {"width_px": int(width), "altitude_m": float(alt), "sea_state": sea, "n_frames": n_frames,
               "n_gt": st.n_gt, "tp": tp, "fp": fp, "recall": round(r, 4) if math.isfinite(r) else None,
               "recall_wilson_lower": round(wilson_lower(tp, st.n_gt), 4) if st.n_gt else None,
               "wall_s": round(time.perf_counter() - t0, 1)}
        say(f"  {width} px, {alt:.0f} m, {sea}: recall {row['recall']} ({tp}/{st.n_gt}), "
            f"Wilson lower {row['recall_wilson_lower']} ({row['wall_s']} s)")
        rows.append(row)
    return rows

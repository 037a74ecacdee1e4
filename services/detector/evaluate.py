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
from shared.render import SEA_STATES as RENDER_SEA_STATES
from shared.render import Label, SceneObject, SeaConditions, named_conditions, render_capture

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
    dets: list            # tiling.Det, all above the low scoring floor (after the verifier, if any)
    empty: bool = False   # an empty-sea frame (no labelled object)
    first_stage: list | None = None   # the detector's own detections, before the verifier (None: no verifier)

    def before_verifier(self) -> "FrameResult":
        """The frame as the detector alone saw it (the operating thresholds are chosen there)."""
        return self if self.first_stage is None else FrameResult(self.labels, self.first_stage, self.empty)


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
               progress=None, empty: bool = False, verifier=None) -> list[FrameResult]:
    """Detections on rendered held-out frames; with a ``verifier`` (services.detector.verify)
    the detector's own are kept as ``first_stage`` and the gated ones are ``dets``
    (``Verifier.filter`` acts at the coarse scale only, as in tiling.Detector)."""
    out = []
    t0 = time.perf_counter()
    render = render_empty if empty else render_heldout
    for k, s in enumerate(seeds):
        img, labels, gsd = render(camera, s, width_px)
        dets = detector.detect(img, gsd_m=gsd, score_min=score_floor)
        out.append(FrameResult(labels, dets if verifier is None else verifier.filter(img, dets, gsd), empty=empty,
                               first_stage=None if verifier is None else dets))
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


def score_likelihood(st: ClassStats, threshold: float, min_each: int = 5) -> dict | None:
    """The score's likelihood ratio for one class (services.detector.objects.ScoreLikelihood
    as a dict): a logistic regression of P(real | s) on the detections at or above the
    operating threshold (Newton's method on the two parameters, a weak ridge 1e-3 so that
    separable data stay finite); None with fewer than ``min_each`` real or false ones."""
    s = np.asarray(st.scores, float)
    y = np.asarray(st.tp, bool)
    keep = s >= threshold
    s, y = s[keep], y[keep].astype(float)
    n_real, n_false = int(y.sum()), int(len(y) - y.sum())
    if n_real < min_each or n_false < min_each:
        return None
    X = np.column_stack([np.ones_like(s), s])
    w = np.array([math.log(n_real / n_false), 0.0])
    for _ in range(100):
        p = 1.0 / (1.0 + np.exp(-(X @ w)))
        grad = X.T @ (y - p) - 1e-3 * w
        H = (X * (p * (1 - p))[:, None]).T @ X + 1e-3 * np.eye(2)
        step = np.linalg.solve(H, grad)
        w = w + step
        if np.max(np.abs(step)) < 1e-10:
            break
    from services.detector.objects import ScoreLikelihood

    return ScoreLikelihood(round(float(w[0]), 4), round(float(w[1]), 4), n_real, n_false,
                           round(float(threshold), 4)).to_dict()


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
           n_sim_empty: int, say, verifier=None) -> tuple[list[FrameResult], list[FrameResult]]:
    """(full-resolution frames, simulator-width frames) of one split, populated + empty."""
    w_sim = camera.render_w_px
    v = verifier
    full = run_frames(camera, det, [seed0 + FULL_OFF + i for i in range(n_full)], None, progress=say, verifier=v)
    full += run_frames(camera, det, [seed0 + FULL_EMPTY_OFF + i for i in range(n_full_empty)], None,
                       progress=say, empty=True, verifier=v)
    sim = run_frames(camera, det, [seed0 + SIM_OFF + i for i in range(n_sim)], w_sim, progress=say, verifier=v)
    sim += run_frames(camera, det, [seed0 + SIM_EMPTY_OFF + i for i in range(n_sim_empty)], w_sim,
                      progress=say, empty=True, verifier=v)
    return full, sim


def _seeds(seed0: int, off: int, n: int) -> str:
    return f"{seed0 + off}..{seed0 + off + n - 1}" if n else "none"


def measure(camera: CameraSpec, model, n_frames: int = DEFAULT_FRAMES, threshold: float | None = None,
            progress=None, sim_res: bool = True, empty_per_full: int = EMPTY_PER_FULL,
            empty_per_sim: int = EMPTY_PER_SIM, sim_per_full: int = SIM_FRAMES_PER_FULL, verifier=None) -> dict:
    """Choose the per-class thresholds on the validation split (full-resolution frames
    and frames at the simulator's width, populated and empty-sea, together: one detector
    serves both) and report the test split at full resolution (``boards`` and
    ``per_class``) and at the simulator's width (``sim_res``, ``boards_sim``).
    ``threshold`` forces one threshold for all. ``verifier``: the checkpoint's second stage
    (services.detector.verify.Verifier.from_checkpoint), None for none. The thresholds are
    the detector's (chosen on its own detections, before the verifier: a cascade's stages
    are set one after the other, and the verifier acts only at the coarse scale, so its
    fewer false boards there must not lower the threshold both scales share); every figure
    after that, the score likelihood included, is of the detections as served (after it)."""
    det = Detector.from_model(model)
    t0 = time.perf_counter()
    say = progress or (lambda *_: None)
    w_sim = camera.render_w_px
    n_full, n_sim = n_frames, (sim_per_full * n_frames if sim_res else 0)
    n_full_e, n_sim_e = empty_per_full * n_full, empty_per_sim * n_sim
    say(f"validation split: {n_full} populated + {n_full_e} empty full-resolution frames, "
        f"{n_sim} populated + {n_sim_e} empty at {w_sim} px")
    val_full, val_sim = _split(camera, det, VAL_SEED0, n_full, n_sim, n_full_e, n_sim_e, say, verifier)
    val_stats = match(val_full + val_sim)
    if threshold is None:
        first = match([f.before_verifier() for f in val_full + val_sim])
        thresholds = {c: choose_threshold(first[c]) for c in CLASSES}
    else:
        thresholds = {c: float(threshold) for c in CLASSES}
    t_val = time.perf_counter() - t0
    say(f"operating thresholds {thresholds} ({t_val:.0f} s); test split")
    test_full, test_sim = _split(camera, det, TEST_SEED0, n_full, n_sim, n_full_e, n_sim_e, say, verifier)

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
                          "(median threshold of that plateau), false positives on empty frames included; "
                          "the detector's own detections (before the second-stage verifier)",
        "verifier": (None if verifier is None else
                     {"tau": round(float(verifier.tau), 4), "scale": "gsd > 2.6 cm/px (the simulator's images)",
                      "meta": verifier.meta or {}}),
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
    # how much a detection's score says about it being real (the object fusion's evidence)
    lks = {c: score_likelihood(val_stats[c], thresholds[c]) for c in CLASSES}
    metrics["score_likelihood"] = {c: v for c, v in lks.items() if v is not None}
    metrics["score_likelihood_rule"] = ("per class on the validation split (both scales): logistic P(real | score) "
                                        "of the detections at or above the operating threshold "
                                        "(services.detector.objects.ScoreLikelihood)")
    metrics["wall_s"] = round(time.perf_counter() - t0, 1)
    metrics["paper"] = {"precision": 0.861, "recall": 0.68}
    return metrics


def carry_recall_conditions(prev: dict, metrics: dict) -> str:
    """Keep the per-condition table (``recall_conditions``, the GCS's r) of the metrics
    file ``prev`` in the new ``metrics`` of ``measure`` when the target threshold it was
    measured at is the new one (the table is 4-decimal rounded); else leave it out. Returns
    why it was left out ("" when carried or there was none). Mutates ``metrics``."""
    table = prev.get("recall_conditions") if isinstance(prev, dict) else None
    if not isinstance(table, dict) or table.get("threshold") is None:
        return ""
    new = float(metrics["thresholds"]["target"])
    if abs(float(table["threshold"]) - round(new, 4)) <= 5e-5:
        metrics["recall_conditions"] = table
        return ""
    return f"the target threshold moved ({float(table['threshold']):.4f} -> {new:.4f}): recall_conditions dropped"


def evaluate_yolo(model, root: str, thresholds: dict[str, float], verifier=None) -> dict:
    """Precision/recall/AP per class on a user's labelled folder (native resolution)."""
    from services.detector.data import read_yolo

    det = Detector.from_model(model, verifier=verifier)
    frames = []
    for s in read_yolo(root):
        labels = [Label(CLASSES[int(c)], *map(float, b)) for b, c in zip(s.boxes, s.classes)]
        frames.append(FrameResult(labels, det.detect(s.image, score_min=0.05)))
    return {"images": len(frames), "per_class": summarize(match(frames), thresholds)}


# --- figures per flight condition (the sensing model's r; services.detector.recall) ------
CONDITIONS_SEED0 = 30_000_000   # a third held-out range: neither training, validation nor test
CONDITIONS_EMPTY_OFF = 5000     # empty-sea passes: CONDITIONS_SEED0 + 5000 + i
SEA_STATES = RENDER_SEA_STATES
PASS_SPACING_M = 24.0           # between images along track (8 m/s, one image per 3 s: the paper's camera)


def sea_conditions(state: str, rng: np.random.Generator) -> SeaConditions | None:
    """The renderer's look for a named sea state (shared.render.named_conditions)."""
    return named_conditions(rng, sea_state=state)


@dataclass(frozen=True)
class Condition:
    """A flight condition: render width (px), altitude (m), and the renderer's declared
    sea state, glint and clutter (shared.render.named_conditions)."""

    width_px: int
    altitude_m: float
    sea_state: str = "mixed"
    glint: str = "mixed"
    clutter: str = "mixed"

    @staticmethod
    def parse(text: str) -> "Condition":
        """``WIDTH:ALT[:SEA[:GLINT[:CLUTTER]]]``, e.g. ``1320:75``, ``1320:75:rough``, ``1320:75:mixed:strong:hard``."""
        p = text.strip().split(":")
        if not 2 <= len(p) <= 5:
            raise ValueError(f"condition {text!r}: WIDTH:ALT[:SEA[:GLINT[:CLUTTER]]]")
        c = Condition(int(p[0]), float(p[1]), *p[2:])
        named_conditions(np.random.default_rng(0), c.sea_state, c.glint, c.clutter)   # validates the names
        return c


@dataclass
class PassFrame:
    """One image of a pass: its pose (ENU m, m, attitude), width, labels and detections."""

    x_m: float
    y_m: float
    alt_m: float
    q_wxyz: np.ndarray
    width_px: int
    labels: list[Label]
    dets: list


def _matched_ids(fr: PassFrame, cls: str, threshold: float) -> tuple[dict[int, object], list]:
    """Greedy IoU >= 0.5 matching (as ``match``): {object id found: its detection} and the
    false detections."""
    gts = [l for l in fr.labels if l.cls == cls]
    ds = sorted((d for d in fr.dets if d.cls == cls and d.score >= threshold), key=lambda d: -d.score)
    found, false = {}, []
    if not ds:
        return found, false
    ious = iou(np.array([d.box for d in ds]), np.array([l.box for l in gts]).reshape(-1, 4)) if gts else None
    used = np.zeros(len(gts), bool)
    for i, d in enumerate(ds):
        if gts:
            cand = np.where(~used, ious[i], -1.0)
            j = int(np.argmax(cand))
            if cand[j] >= IOU_MIN:
                used[j] = True
                if gts[j].visible_frac >= 0.5:
                    found[gts[j].object_id] = d
                continue            # a match on a don't-care object counts for nothing
        false.append(d)
    return found, false


def score_pass(camera: CameraSpec, frames: list[PassFrame], threshold: float, recall: float,
               cls: str = "target", metrics: dict | None = None, fusion: dict | None = None) -> dict:
    """Per-image and per-object figures of one pass of images over a scene (pure).

    The middle frame is the one scored per object: its boards (fully inside it) are
    covered by it and by the neighbours that overlap it, as in a pass (about 2.2 images
    per point at 24 m spacing and 53.4 m along track). Per image: every frame's boards
    (box >= 50 % inside) and its false detections. Per object: every detection of all
    frames, georeferenced with the exact pose, is fused into objects (``ObjectFuser``
    with the per-image ``recall``, the score likelihoods of ``metrics`` and the FusionConfig
    fields in ``fusion``: objects.fusion_config), as the operator's panel fuses them. A board is found
    when any frame detected it, and *alerted* when an object holding one of its
    detections is not marked suspicious (what the operator is asked about); the objects
    made only of false detections that lie inside the middle frame's footprint are the
    false objects, counted with their state. Returns counts; ``area_m2`` is the middle
    footprint's area."""
    from services.detector.objects import ObjectFuser, _inside_convex, fusion_config
    from shared.camera import footprint_enu

    mid = frames[len(frames) // 2]
    fuser = ObjectFuser(fusion_config(metrics, recall, **(fusion or {})))
    n_gt_img = tp_img = fp_img = 0
    true_dets: dict[int, list[str]] = {}          # board id -> its detections' ids
    false_ids: set[str] = set()
    for k, fr in enumerate(frames):
        cid = f"f{k}"
        fuser.add_capture(cid, float(k), footprint_enu(camera, fr.x_m, fr.y_m, fr.alt_m, fr.q_wxyz))
        found, false = _matched_ids(fr, cls, threshold)
        n_gt_img += sum(1 for l in fr.labels if l.cls == cls and l.visible_frac >= 0.5)
        tp_img += len(found)
        fp_img += len(false)

        def add(det_id: str, d) -> str:
            u, v = d.center
            gx, gy = pixel_to_ground_enu(camera, u, v, fr.x_m, fr.y_m, fr.alt_m, fr.q_wxyz, image_w_px=fr.width_px)
            fuser.add_detection(det_id, cid, 1, float(k), cls, float(d.score), float(gx), float(gy))
            return det_id

        for oid, d in found.items():
            true_dets.setdefault(oid, []).append(add(f"{cid}-t{oid}", d))
        false_ids |= {add(f"{cid}-f{j}", d) for j, d in enumerate(false)}
    objects = [l.object_id for l in mid.labels if l.cls == cls and l.visible_frac >= 1.0]
    mid_fp = footprint_enu(camera, mid.x_m, mid.y_m, mid.alt_m, mid.q_wxyz)
    scored = {o.object_id: o for o in fuser.scored()}
    alerted = {oid for oid, ids in true_dets.items()
               if any(scored[fuser.object_of(i)].state != "suspicious" for i in ids)}
    false_obj = [o for o in scored.values() if all(v.det_id in false_ids for v in o.views)
                 and _inside_convex(mid_fp, o.x_m, o.y_m, 0.0)]
    x, y = mid_fp[:, 0], mid_fp[:, 1]
    area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
    return {"images": len(frames), "n_gt_image": n_gt_img, "tp_image": tp_img, "fp_image": fp_img,
            "n_objects": len(objects), "objects_found": sum(1 for i in objects if i in true_dets),
            "objects_alerted": sum(1 for i in objects if i in alerted),
            "false_objects": len(false_obj),
            "false_objects_not_suspicious": sum(1 for o in false_obj if o.state != "suspicious"),
            "area_m2": area}


CONDITIONS_TUNING_SEED0 = 40_000_000   # the tuning set of passes (``--condition-seed0``): choices made there


def condition_render_seeds(n_frames: int, n_empty: int, n_images: int = 3, seed0: int = CONDITIONS_SEED0) -> set[int]:
    """Every seed ``measure_conditions`` renders from (scene, look and image seeds of all
    images of every pass), to check against the training tiles' (issue 15)."""
    out: set[int] = set()
    for i in range(n_frames + n_empty):
        seed = seed0 + (CONDITIONS_EMPTY_OFF + i - n_frames if i >= n_frames else i)
        out |= {seed if k == n_images // 2 else seed + 7_000_000 * (k + 1) for k in range(n_images)}
    return out


def heldout_render_seeds(n_frames: int = DEFAULT_FRAMES, empty_per_full: int = EMPTY_PER_FULL,
                         empty_per_sim: int = EMPTY_PER_SIM, sim_per_full: int = SIM_FRAMES_PER_FULL) -> set[int]:
    """Every seed of the validation and test splits of ``measure`` (and the accuracy
    test's TEST_SEED0 + 5000 / + 6000 frames, up to 1000 each)."""
    n_sim = sim_per_full * n_frames
    out: set[int] = set()
    for s0 in (VAL_SEED0, TEST_SEED0):
        for off, n in ((FULL_OFF, n_frames), (SIM_OFF, n_sim), (FULL_EMPTY_OFF, empty_per_full * n_frames),
                       (SIM_EMPTY_OFF, empty_per_sim * n_sim)):
            out |= set(range(s0 + off, s0 + off + n))
    out |= set(range(TEST_SEED0 + 5000, TEST_SEED0 + 7000))
    return out


def _pass_poses(heading_deg: float, n: int = 3) -> list[tuple[float, float]]:
    """Camera positions (ENU m) of n images PASS_SPACING_M apart along track (the heading), centred on (0, 0)."""
    h = math.radians(heading_deg)
    return [((k - n // 2) * PASS_SPACING_M * math.sin(h), (k - n // 2) * PASS_SPACING_M * math.cos(h))
            for k in range(n)]


def measure_conditions(camera: CameraSpec, model, thresholds: dict[str, float], conditions: list,
                       n_frames: int, progress=None, n_empty: int | None = None,
                       metrics: dict | None = None, fusion: dict | None = None,
                       seed0: int = CONDITIONS_SEED0, verifier=None) -> list[dict]:
    """Figures per ``Condition`` (or a (width, altitude, sea) tuple) on passes of three
    images at ``PASS_SPACING_M`` (``score_pass``): ``n_frames`` populated scenes (seeds
    CONDITIONS_SEED0 + i: the same scenes in every condition, a paired comparison; the
    middle image is the frame of ``heldout_scene``) and ``n_empty`` empty-sea passes
    (CONDITIONS_SEED0 + CONDITIONS_EMPTY_OFF + i; default n_frames / 2), at the shipped
    operating threshold. Each row: per-image board recall (tp / n_gt, its 95 % Wilson
    lower bound: the GCS's r), per-object recall, precision per image, false detections
    per 100 images and per km² of image area, false objects (all, and not marked
    suspicious) per 100 images and per km² of sea searched (the middle footprints).
    Per-object rates count the middle image's footprint as the footprint_h / spacing
    images of new sea a pass adds there. ``metrics`` (the model's metrics.json) gives the
    object fusion its score likelihoods, measured on the validation split; ``fusion``
    other FusionConfig fields (e.g. ``score_likelihood=()``: the overlap alone).
    ``seed0``: another scene range (a tuning set that leaves the reported one unseen).
    ``verifier``: as in ``measure``."""
    from shared.scenario import wilson_lower

    det = Detector.from_model(model, verifier=verifier)
    say = progress or (lambda *_: None)
    thr = thresholds["target"]
    n_empty = n_frames // 2 if n_empty is None else n_empty
    rows = []
    for cond in conditions:
        c = cond if isinstance(cond, Condition) else Condition(*cond)
        t0 = time.perf_counter()
        passes = []        # (empty, frames): scored once the condition's per-image recall is known
        for i in range(n_frames + n_empty):
            empty = i >= n_frames
            seed = seed0 + (CONDITIONS_EMPTY_OFF + i - n_frames if empty else i)
            objs, q, heading = heldout_scene(camera, seed, c.altitude_m, c.width_px)
            if empty:
                objs = []
            look = named_conditions(np.random.default_rng(np.random.SeedSequence([seed, 0x5EA])),
                                    c.sea_state, c.glint, c.clutter)
            gsd = ground_sampling_distance_m(camera, c.altitude_m, c.width_px)
            frames = []
            for k, (px, py) in enumerate(_pass_poses(heading)):
                img, labels = render_capture(camera, px, py, c.altitude_m, q, objs, seed=seed if k == 1 else
                                             seed + 7_000_000 * (k + 1), width_px=c.width_px, conditions=look)
                frames.append(PassFrame(px, py, c.altitude_m, q, c.width_px, labels,
                                        det.detect(img, gsd_m=gsd, score_min=0.05)))
            passes.append((empty, frames))
        # the per-image recall first (the fuser's r is the GCS's: its Wilson lower bound)
        n_gt = sum(score_pass(camera, f, thr, 0.5)["n_gt_image"] for e, f in passes if not e)
        tp = sum(score_pass(camera, f, thr, 0.5)["tp_image"] for e, f in passes if not e)
        r_low = wilson_lower(tp, n_gt) if n_gt else 0.5
        tot = {"pop": {}, "empty": {}}
        for e, f in passes:
            sp = score_pass(camera, f, thr, r_low, metrics=metrics, fusion=fusion)
            d = tot["empty" if e else "pop"]
            for k, v in sp.items():
                d[k] = d.get(k, 0) + v
        a, b = tot["pop"], tot["empty"]
        images = a.get("images", 0) + b.get("images", 0)
        fp_img = a.get("fp_image", 0) + b.get("fp_image", 0)
        area_km2 = (a.get("area_m2", 0) + b.get("area_m2", 0)) / 1e6
        per_pass_images = camera.footprint_h_m * c.altitude_m / camera.nominal_altitude_m / PASS_SPACING_M
        new_images = (n_frames + n_empty) * per_pass_images        # images' worth of new sea in the scored footprints
        f_obj = a.get("false_objects", 0) + b.get("false_objects", 0)
        f_ns = a.get("false_objects_not_suspicious", 0) + b.get("false_objects_not_suspicious", 0)
        r = lambda x: round(x, 4) if x is not None and math.isfinite(x) else None  # noqa: E731
        row = {"width_px": c.width_px, "altitude_m": c.altitude_m, "sea_state": c.sea_state, "glint": c.glint,
               "clutter": c.clutter, "n_frames": n_frames, "n_empty_passes": n_empty, "images": images,
               "n_gt": n_gt, "tp": tp, "fp": fp_img,
               "recall": r(tp / n_gt) if n_gt else None,
               "recall_wilson_lower": r(wilson_lower(tp, n_gt)) if n_gt else None,
               "precision": r(tp / (tp + a.get("fp_image", 0))) if tp + a.get("fp_image", 0) else None,
               "false_per_100_images": r(100.0 * fp_img / images),
               # per km² of image area (each image's footprint counted: the images overlap)
               "false_per_km2": r(fp_img / (area_km2 * images / (n_frames + n_empty))) if area_km2 else None,
               "objects": a.get("n_objects", 0), "objects_found": a.get("objects_found", 0),
               "recall_per_object": r(a["objects_found"] / a["n_objects"]) if a.get("n_objects") else None,
               "recall_per_object_wilson_lower": r(wilson_lower(a["objects_found"], a["n_objects"]))
               if a.get("n_objects") else None,
               # found as an object the operator is asked about (not marked suspicious)
               "objects_alerted": a.get("objects_alerted", 0),
               "recall_per_object_alerted": r(a["objects_alerted"] / a["n_objects"]) if a.get("n_objects") else None,
               "recall_per_object_alerted_wilson_lower": r(wilson_lower(a["objects_alerted"], a["n_objects"]))
               if a.get("n_objects") else None,
               "false_objects": f_obj, "false_objects_not_suspicious": f_ns,
               "false_objects_per_100_images": r(100.0 * f_obj / new_images),
               "false_objects_not_suspicious_per_100_images": r(100.0 * f_ns / new_images),
               "false_objects_per_km2": r(f_obj / area_km2) if area_km2 else None,
               "area_km2": r(area_km2), "wall_s": round(time.perf_counter() - t0, 1)}
        say(f"  {c}: recall/image {row['recall']} ({tp}/{n_gt}), /object {row['recall_per_object']} "
            f"({row['objects_found']}/{row['objects']}; alerted {row['objects_alerted']}), "
            f"false/100 images {row['false_per_100_images']}, "
            f"false objects/100 images {row['false_objects_per_100_images']} "
            f"(not suspicious {row['false_objects_not_suspicious_per_100_images']}) ({row['wall_s']} s)")
        rows.append(row)
    return rows

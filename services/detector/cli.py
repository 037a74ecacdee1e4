"""``valun detector train | eval | serve``.

- ``train``: renders procedural tiles (and optionally mixes a user's YOLO-format images),
  trains the model, then (unless ``--no-eval``) chooses the operating threshold on the
  validation split and measures the held-out test set, writing the weights and
  ``metrics.json`` beside them.
- ``eval``: the same measurement for existing weights (``--write-metrics`` to update
  the metrics file that the scenario's sensing model reads).
- ``train-verifier``: mines the detector's mistakes on coarse-scale tiles and trains the
  second-stage crop verifier into its checkpoint (services.detector.verify).
- ``serve``: the live detector service on the land unit (services.detector.service).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

log = logging.getLogger("valun.detector")


def _train(argv: list[str]) -> int:
    from services.detector import evaluate
    from services.detector.tiling import METRICS_PATH, WEIGHTS_PATH
    from services.detector.train import TrainConfig, save, train
    from shared.scenario import load_scenario

    d = TrainConfig()
    ap = argparse.ArgumentParser(prog="valun detector train")
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--out", default=str(WEIGHTS_PATH))
    ap.add_argument("--tiles", type=int, default=d.n_tiles, help="procedural training tiles")
    ap.add_argument("--steps", type=int, default=d.steps)
    ap.add_argument("--batch", type=int, default=d.batch)
    ap.add_argument("--lr", type=float, default=d.lr)
    ap.add_argument("--time-budget-s", type=float, default=d.time_budget_s)
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--yolo", default="", help="folder with images/ and labels/ (YOLO txt) to mix in")
    ap.add_argument("--yolo-fraction", type=float, default=d.yolo_fraction)
    ap.add_argument("--device", default="", help="cpu | cuda (default: cuda when present)")
    ap.add_argument("--threads", type=int, default=d.threads)
    ap.add_argument("--hard-fraction", type=float, default=d.hard_fraction,
                    help="share of the tiles rendered as hard negatives under named looks (strong glint, rough sea, "
                         "hard clutter and combinations: services.detector.data.HARD_LOOKS), seeds data.HARD_SEED0 + i")
    ap.add_argument("--hard-seed0", type=int, default=d.hard_seed0,
                    help="first hard-tile seed (default data.HARD_SEED0; data.HARD_SEED0_ROUND2 = 62000000 gives a "
                         "second fine-tune new hard tiles)")
    ap.add_argument("--init", default="", metavar="WEIGHTS",
                    help="fine-tune: start from these weights (use a lower --lr and fewer --steps); their "
                         "thresholds are kept until an eval chooses new ones")
    ap.add_argument("--no-eval", action="store_true", help="skip threshold choice and held-out metrics")
    ap.add_argument("--eval-frames", type=int, default=evaluate.DEFAULT_FRAMES)
    a = ap.parse_args(argv)
    sc = load_scenario(a.scenario)
    cfg = TrainConfig(n_tiles=a.tiles, steps=a.steps, batch=a.batch, lr=a.lr, time_budget_s=a.time_budget_s,
                      seed=a.seed, yolo_dir=a.yolo, yolo_fraction=a.yolo_fraction, device=a.device, threads=a.threads,
                      hard_fraction=a.hard_fraction, hard_seed0=a.hard_seed0, init=a.init)

    def progress(step, total, loss, parts, wall):
        print(f"step {step + 1}/{total} loss {loss:.3f} (hm {parts['hm']:.3f} size {parts['size']:.3f} "
              f"off {parts['off']:.3f}) {wall:.0f}s", flush=True)

    command = "valun detector train " + " ".join(argv)
    model, losses = train(sc.camera, cfg, out_path=a.out, progress=progress, meta_extra={"command": command})
    print(f"weights written to {a.out}", flush=True)
    if a.no_eval:
        return 0
    metrics = evaluate.measure(sc.camera, model, n_frames=a.eval_frames, progress=print)
    import torch
    meta = dict(torch.load(a.out, map_location="cpu", weights_only=False).get("meta", {}))
    metrics["training"] = meta
    save(model, a.out, meta, thresholds=metrics["thresholds"])
    out_metrics = Path(a.out).with_name(METRICS_PATH.name)
    out_metrics.write_text(json.dumps(metrics, indent=2) + "\n")
    print(json.dumps({k: metrics[k] for k in ("boards", "per_class", "thresholds")}, indent=2))
    return 0


def _train_verifier(argv: list[str]) -> int:
    import torch

    from services.detector import verify
    from services.detector.tiling import WEIGHTS_PATH, Detector
    from shared.scenario import load_scenario

    ap = argparse.ArgumentParser(prog="valun detector train-verifier")
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--weights", default=str(WEIGHTS_PATH), help="the detector whose mistakes are mined")
    ap.add_argument("--out", default="", help="checkpoint to write (default: --weights, in place)")
    ap.add_argument("--tiles", type=int, default=6000, help="coarse-scale mining tiles (the last --val-share "
                                                              "of them only choose tau)")
    ap.add_argument("--val-share", type=float, default=0.2)
    ap.add_argument("--hard-fraction", type=float, default=0.5)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", type=float, default=verify.KEEP,
                    help="tau: this quantile of p over the validation boards found at the operating threshold")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    sc = load_scenario(a.scenario)
    det = Detector(a.weights, threads=a.threads, workers=1, use_verifier=False)
    thr = det.thresholds["target"]
    m = verify.mine(sc.camera, det, a.tiles, hard_fraction=a.hard_fraction, progress=lambda s: print(s, flush=True))
    n_tr = int(round(a.tiles * (1.0 - a.val_share)))
    part = lambda k: verify.Mined(m.crops[k], m.label[k], m.score[k], m.tile[k])  # noqa: E731
    tr, va = part(m.tile < n_tr), part(m.tile >= n_tr)
    net = verify.train_net(tr, steps=a.steps, lr=a.lr, seed=a.seed, progress=lambda s: print(s, flush=True))
    p = verify.predict(net, va.crops)
    tau = verify.choose_tau(p, va.label, va.score, thr, a.keep)
    stats = verify.summary(p, va, tau, thr)
    meta = {"command": "valun detector train-verifier " + " ".join(argv), "tiles": a.tiles, "train_tiles": n_tr,
            "seeds": f"{verify.VERIFIER_SEED0}..{verify.VERIFIER_SEED0 + a.tiles - 1}",
            "train_crops": {"boards": int(tr.label.sum()), "other": int((tr.label == 0).sum())},
            "detector_threshold": thr, "keep_quantile": a.keep, "validation": stats}
    ck = torch.load(a.weights, map_location="cpu", weights_only=False)     # the detector's checkpoint, + verifier
    ck["verifier"] = verify.Verifier(net, tau, meta=meta).to_checkpoint()
    out = a.out or a.weights
    torch.save(ck, out)
    print(json.dumps({"tau": round(tau, 4), **meta}, indent=2), flush=True)
    print(f"verifier written into {out}; re-measure with valun detector eval --write-metrics", flush=True)
    return 0


def _eval(argv: list[str]) -> int:
    from services.detector import evaluate
    from services.detector.tiling import METRICS_PATH, WEIGHTS_PATH
    from services.detector.train import load_model
    from shared.scenario import load_scenario

    ap = argparse.ArgumentParser(prog="valun detector eval")
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--weights", default=str(WEIGHTS_PATH))
    ap.add_argument("--frames", type=int, default=evaluate.DEFAULT_FRAMES,
                    help="populated full-resolution frames per split (x3 at the simulator width)")
    ap.add_argument("--empty-per-full", type=int, default=evaluate.EMPTY_PER_FULL,
                    help="empty-sea frames per populated full-resolution frame")
    ap.add_argument("--empty-per-sim", type=int, default=evaluate.EMPTY_PER_SIM,
                    help="empty-sea frames per populated simulator-width frame")
    ap.add_argument("--yolo", default="", help="evaluate on a labelled folder (images/ + labels/) instead")
    ap.add_argument("--threshold", type=float, default=None, help="score threshold (default: the weights')")
    ap.add_argument("--write-metrics", action="store_true", help=f"write {METRICS_PATH.name} beside the weights")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-verifier", action="store_true",
                    help="without the checkpoint's second-stage verifier (services.detector.verify)")
    ap.add_argument("--conditions", default="",
                    help="only the table per flight condition: WIDTH:ALT[:SEA[:GLINT[:CLUTTER]]],... (e.g. "
                         "1320:75:mixed,1320:75:mixed:strong,1320:75:mixed:mixed:hard; SEA mixed|calm|rough, "
                         "GLINT mixed|none|strong, CLUTTER mixed|hard: shared.render.named_conditions); with --write-metrics merged into metrics.json "
                         "as recall_conditions (the GCS chooses r from it: services.detector.recall)")
    ap.add_argument("--condition-frames", type=int, default=16, help="populated passes (scenes) per condition")
    ap.add_argument("--condition-empty", type=int, default=-1,
                    help="empty-sea passes per condition (default: half --condition-frames)")
    ap.add_argument("--condition-seed0", type=int, default=None,
                    help="first scene seed of the condition passes (default evaluate.CONDITIONS_SEED0; "
                         "evaluate.CONDITIONS_TUNING_SEED0 = 40000000 is the tuning set that leaves the reported "
                         "one unseen)")
    ap.add_argument("--score-evidence", choices=("lower", "both", "none"), default="lower",
                    help="how the object fusion uses the score likelihood: lower (default: a low score can make "
                         "an object suspicious, a high one does not rescue it), both, none (the overlap alone)")
    ap.add_argument("--keep-rows", default="",
                    help="with --write-metrics: keep the existing mixed-sea recall_conditions rows of these "
                         "widths (e.g. 5280: measured before, too slow to repeat; the default look is unchanged) "
                         "beside the new ones")
    a = ap.parse_args(argv)
    import torch
    torch.set_num_threads(a.threads)
    sc = load_scenario(a.scenario)
    model, ck = load_model(a.weights)
    from services.detector.verify import Verifier
    verifier = None if a.no_verifier else Verifier.from_checkpoint(ck)
    print(f"second-stage verifier: {'none' if verifier is None else f'tau {verifier.tau:.3f}'}", flush=True)
    if a.write_metrics and a.no_verifier and ck.get("verifier"):
        print("--write-metrics measures the weights as they are served: not with --no-verifier", file=sys.stderr)
        return 2
    if a.conditions:
        from services.detector.tiling import thresholds_from
        conds = [evaluate.Condition.parse(item) for item in a.conditions.split(",")]
        thr = thresholds_from(ck)
        n_empty = a.condition_frames // 2 if a.condition_empty < 0 else a.condition_empty
        mp = Path(a.weights).with_name(METRICS_PATH.name)
        metrics = json.loads(mp.read_text()) if mp.exists() else {}
        if a.write_metrics and (a.condition_seed0 is not None or a.score_evidence != "lower"):
            print("--write-metrics writes only the reported table (default --condition-seed0 and --score-evidence)",
                  file=sys.stderr)
            return 2
        fusion = {"lower": {}, "both": {"score_raises": True}, "none": {"score_likelihood": ()}}[a.score_evidence]
        seed0 = evaluate.CONDITIONS_SEED0 if a.condition_seed0 is None else a.condition_seed0
        rows = evaluate.measure_conditions(sc.camera, model, thr, conds, a.condition_frames, progress=print,
                                           n_empty=n_empty, metrics=metrics, fusion=fusion, seed0=seed0,
                                           verifier=verifier)
        e0 = seed0 + evaluate.CONDITIONS_EMPTY_OFF
        table = {"rows": rows, "threshold": round(thr["target"], 4),
                 "set": f"passes of 3 images {evaluate.PASS_SPACING_M:g} m apart along track: "
                        f"{a.condition_frames} populated scenes per condition, seeds "
                        f"{seed0}..{seed0 + a.condition_frames - 1} "
                        f"(the same scenes in every condition), and {n_empty} empty-sea passes, seeds "
                        f"{e0}..{e0 + n_empty - 1}",
                 "object_evidence": (f"overlap and score likelihood (metrics.json score_likelihood, {a.score_evidence})"
                                     if metrics.get("score_likelihood") and a.score_evidence != "none"
                                     else "overlap only"),
                 "command": "valun detector eval " + " ".join(argv)}
        print(json.dumps(table, indent=2))
        if a.write_metrics:
            keep = {int(w) for w in a.keep_rows.split(",") if w.strip()}
            prev = metrics.get("recall_conditions") or {}
            old = [dict(r, set=r.get("set", prev.get("set", "")), command=r.get("command", prev.get("command", "")))
                   for r in prev.get("rows", [])
                   if int(r["width_px"]) in keep and r.get("sea_state") == "mixed"
                   and r.get("glint", "mixed") == r.get("clutter", "mixed") == "mixed"]
            new_keys = {(r["width_px"], r["altitude_m"], r["sea_state"]) for r in rows}
            table["rows"] = rows + [r for r in old if (r["width_px"], r["altitude_m"], r["sea_state"]) not in new_keys]
            metrics["recall_conditions"] = table
            mp.write_text(json.dumps(metrics, indent=2) + "\n")
        return 0
    if a.yolo:
        from services.detector.model import CLASSES
        from services.detector.tiling import thresholds_from
        thr = {c: a.threshold for c in CLASSES} if a.threshold is not None else thresholds_from(ck)
        res = evaluate.evaluate_yolo(model, a.yolo, thr, verifier=verifier)
        print(json.dumps(res, indent=2))
        return 0
    metrics = evaluate.measure(sc.camera, model, n_frames=a.frames, progress=print, threshold=a.threshold,
                               empty_per_full=a.empty_per_full, empty_per_sim=a.empty_per_sim, verifier=verifier)
    print(json.dumps(metrics, indent=2))
    if a.write_metrics:
        metrics["training"] = ck.get("meta", {})
        metrics["command"] = "valun detector eval " + " ".join(argv)
        mp = Path(a.weights).with_name(METRICS_PATH.name)
        prev = json.loads(mp.read_text()) if mp.exists() else {}
        why = evaluate.carry_recall_conditions(prev, metrics)
        if why:
            print(f"{why}: re-run the per-condition passes (services/detector/README.md)", file=sys.stderr)
        mp.write_text(json.dumps(metrics, indent=2) + "\n")
        # the operating threshold travels with the weights
        ck["threshold"] = float(metrics["threshold"])
        ck["thresholds"] = dict(metrics["thresholds"])
        torch.save(ck, a.weights)
    return 0


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("train", "train-verifier", "eval", "serve"):
        print("usage: valun detector {train|train-verifier|eval|serve} [options]", file=sys.stderr)
        return 2
    if argv[0] == "train":
        return _train(argv[1:])
    if argv[0] == "train-verifier":
        return _train_verifier(argv[1:])
    if argv[0] == "eval":
        return _eval(argv[1:])
    from services.detector.service import main as serve
    return serve(argv[1:])

"""``valun bench strategies``: HEDAC against the IAMSAR patterns on the in-process mission
simulator (same cores, same UAVs, sensing and detection draws), averaged over seeds.
Prints JSON: targets detected per strategy, the HEDAC / lawnmower ratio, targets found
per flight minute, the detected count part-way through the search, and how closely eta
tracks the detected fraction.

The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from simulators.mission.run import (STRATEGIES, _parse_capture_success, default_cache_dir, prepare, run_seed,
                                    summarize)
from shared.scenario import load_scenario


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="valun bench strategies", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--mission", type=int, default=1)
    ap.add_argument("--seeds", default="1..20", help="A..B inclusive")
    ap.add_argument("--capture-success", default="1.0", help="e.g. 2:0.1 for the paper's failing camera on UAV 2")
    ap.add_argument("--at-s", type=float, default=300.0, help="also report the detected count at this search time")
    args = ap.parse_args(argv)
    a, b = (int(x) for x in args.seeds.split(".."))
    seeds = list(range(a, b + 1))
    sc = load_scenario(args.scenario)
    cs = _parse_capture_success(args.capture_success)
    out: dict = {"scenario": sc.name, "mission": args.mission, "seeds": f"{a}..{b}", "capture_success": args.capture_success,
                 "detector_recall": sc.detector_recall, "strategies": {}}
    for strategy in STRATEGIES:
        prep = prepare(sc, args.mission, "auto", True, "tvd", default_cache_dir(), need_potential=strategy == "hedac")
        runs = [run_seed(prep, strategy, s, "uniform", None, cs, 30.0, True, None) for s in seeds]
        summ = summarize(strategy, runs, prep, {})
        flight_min = np.mean([sum(u["search_s"] + u["transit_s"] for u in r["uavs"]) for r in runs]) / 60.0
        at = []
        for r in runs:
            tl = r["timeline"]
            k = int(np.searchsorted(tl["t_rel_s"], args.at_s))
            at.append(tl["detected"][min(k, len(tl["detected"]) - 1)])
        out["strategies"][strategy] = {
            "targets_detected": summ["targets_detected"], "targets_total": summ["targets_total"],
            "eta_final": summ["eta_final"], "eta_tracking_max_abs_error": summ["eta_tracking_max_abs_error"],
            "targets_per_flight_minute": summ["targets_detected"] / flight_min if flight_min > 0 else None,
            f"targets_detected_at_{int(args.at_s)}_s": float(np.mean(at)),
            "search_s_total_per_run": summ["search_s_total_per_run"],
            "transit_s_total_per_run": summ["transit_s_total_per_run"],
            "compute_ms_per_step_median": summ["compute_ms_per_step_median"], "flow_source": summ["flow_source"],
        }
    s = out["strategies"]
    lm = s["lawnmower"]["targets_detected"]
    out["hedac_over_lawnmower"] = s["hedac"]["targets_detected"] / lm if lm > 0 else None
    key = f"targets_detected_at_{int(args.at_s)}_s"
    lm_at = s["lawnmower"][key]
    out[f"hedac_over_lawnmower_at_{int(args.at_s)}_s"] = s["hedac"][key] / lm_at if lm_at > 0 else None
    print(json.dumps(out, indent=1))
    return 0

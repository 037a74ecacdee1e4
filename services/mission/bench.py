"""``valun bench mission``: the demo mission as real processes, measured. Prints JSON:
wall time of the run, GCS control-step time while every service runs, end-to-end latency
from a capture to its sensing update in m, and payload bytes per second on each stream."""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from services.mission.mission import MissionOptions, run_mission
from shared.messages import FlowStatus


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="valun bench mission", description=__doc__.split("\n\n")[0])
    ap.add_argument("--mission-id", type=int, default=1)
    ap.add_argument("--search-minutes", type=float, default=None, help="shorten the search (default: the mission's)")
    ap.add_argument("--drift-scale", type=float, default=60.0)
    ap.add_argument("--search-scale", type=float, default=6.0)
    ap.add_argument("--run-dir", default=None)
    args = ap.parse_args(argv)
    run_dir = Path(args.run_dir) if args.run_dir else Path(tempfile.mkdtemp(prefix="valun-bench-mission-"))
    m = run_mission(MissionOptions(mission_id=args.mission_id, search_minutes=args.search_minutes,
                                   drift_scale=args.drift_scale, search_scale=args.search_scale, web=True,
                                   run_dir=run_dir, progress_s=1e9))
    g = m.get("gcs_status", {})
    out = {
        "wall_s": m["wall_s"], "search_wall_s": m["search_wall_s"], "time_scale": m["time_scale"],
        "gcs_step_ms_median": g.get("step_ms_median"), "gcs_step_ms_p90": g.get("step_ms_p90"),
        "gcs_steps_measured": g.get("steps_measured"),
        "capture_to_m_latency_mission_s_median": g.get("capture_latency_mission_s_median"),
        "capture_to_m_latency_wall_s_median": g.get("capture_latency_wall_s_median"),
        "bytes_per_s": m["bytes_per_s"],
        "targets_detected": m["targets_detected"], "targets_total": m["targets_total"], "eta_final": m["eta_final"],
        "fit_wall_s": [w["fit_wall_s"] for w in m["flow_windows"] if w["status"] == FlowStatus.OK],
        "run_dir": str(run_dir),
    }
    print(json.dumps(out, indent=1))
    return 0

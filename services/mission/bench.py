"""``valun bench mission``: the demo mission as real processes, measured. Prints JSON:
wall time of the run, GCS control-step time while every service runs, end-to-end latency
from a capture to its sensing update in m, payload bytes per second on each stream, and
over the search the bus load per UAV (bytes/s and messages/s per key class), the GCS's
command cadence and the agents' telemetry rate (services.mission.busload).

Many UAVs: ``--scenario kvarner --mission-id 2`` flies 16 UAV agents and simulators
(docs/scenarios.md has the figures measured on 2 cores)."""
from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import tempfile
import threading
from pathlib import Path

from services.mission.mission import MissionOptions, run_mission
from shared.messages import FlowStatus


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="valun bench mission", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--mission-id", type=int, default=1)
    ap.add_argument("--uavs", type=int, default=None, help="fly the mission's first N UAVs (default: all)")
    ap.add_argument("--search-minutes", type=float, default=None, help="shorten the search (default: the mission's)")
    ap.add_argument("--drift-scale", type=float, default=None, help="default: the scenario's [demo] (valun demo)")
    ap.add_argument("--search-scale", type=float, default=None, help="default: the scenario's [demo] (valun demo)")
    ap.add_argument("--start", default="deployment",
                    help="mission clock start: deployment (the whole drift period) | HH:MM (the drift cut short: "
                         "the GCS drifts m from the loss at its first step)")
    ap.add_argument("--no-detector", action="store_true", help="leave the detector out (the bus load of the rest)")
    ap.add_argument("--no-web", action="store_true")
    ap.add_argument("--run-dir", default=None)
    args = ap.parse_args(argv)
    run_dir = Path(args.run_dir) if args.run_dir else Path(tempfile.mkdtemp(prefix="valun-bench-mission-"))
    stop = threading.Event()   # SIGINT/SIGTERM: the run stops its services and reports what it has
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with contextlib.redirect_stdout(sys.stderr):   # the run's progress: stdout is the JSON
        m = run_mission(MissionOptions(scenario=args.scenario, mission_id=args.mission_id, n_uavs=args.uavs,
                                       search_minutes=args.search_minutes, drift_scale=args.drift_scale,
                                       search_scale=args.search_scale, detector=not args.no_detector,
                                       web=not args.no_web, run_dir=run_dir, progress_s=1e9,
                                       free_mavlink_ports=True, start=args.start), stop)
    g = m.get("gcs_status", {})
    out = {
        "scenario": m["scenario"], "mission_id": args.mission_id, "uavs": (m.get("bus") or {}).get("uavs"),
        "wall_s": m["wall_s"], "search_wall_s": m["search_wall_s"], "time_scale": m["time_scale"],
        "restarts": {k: v for k, v in m["restarts"].items() if v},
        "gcs_step_ms_median": g.get("step_ms_median"), "gcs_step_ms_p90": g.get("step_ms_p90"),
        "gcs_steps_measured": g.get("steps_measured"),
        "gcs_drift_step_ms_median": g.get("drift_step_ms_median"), "gcs_drift_step_ms_max": g.get("drift_step_ms_max"),
        "capture_to_m_latency_mission_s_median": g.get("capture_latency_mission_s_median"),
        "capture_to_m_latency_wall_s_median": g.get("capture_latency_wall_s_median"),
        "bytes_per_s": m["bytes_per_s"],
        "bus": m.get("bus"),
        "targets_detected": m["targets_detected"], "targets_total": m["targets_total"], "eta_final": m["eta_final"],
        "fit_wall_s": [w["fit_wall_s"] for w in m["flow_windows"] if w["status"] == FlowStatus.OK],
        "run_dir": str(run_dir),
    }
    print(json.dumps(out, indent=1))
    return 0

"""``valun demo`` (``make demo``): a scenario's mission end to end (default Valun Bay's
first; ``--scenario kvarner`` the open-water search, docs/scenarios.md), as real processes,
through the one mission runner (services.mission.mission.run_mission). ``--drifters-only``
runs the drifter pipeline alone (router, sea simulator, gateway) for ``--duration-s``
mission seconds; its outputs are described in services.mission.drifters.
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import argparse
import signal
import threading
from pathlib import Path

from services.mission.mission import MissionOptions, run_mission


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="valun demo", description="Run a scenario's search mission (default Valun "
                                 "Bay) end to end (every service a process over the Zenoh router); --drifters-only "
                                 "runs only the drifter pipeline for --duration-s.")
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--mission-id", type=int, default=1,
                    help="the scenario's mission (Valun Bay 1: 11:20-11:45, 2: 12:00-12:10, 3: 14:45-15:05; "
                         "kvarner 1: 6 UAVs, 2: 16 UAVs)")
    ap.add_argument("--uavs", type=int, default=None, help="number of UAVs (default: the mission's)")
    ap.add_argument("--strategy", default="hedac", choices=["hedac", "lawnmower", "expanding_square"])
    ap.add_argument("--drift-scale", type=float, default=None,
                    help="clock speed before the search (default: the scenario's [demo] drift_scale, 60)")
    ap.add_argument("--search-scale", type=float, default=None,
                    help="clock speed during the search (default: the scenario's [demo] search_scale, 6, lowered "
                         "to [demo] images_per_wall_s x camera interval / UAVs: Valun Bay 6, kvarner mission 1 2)")
    ap.add_argument("--search-minutes", type=float, default=None, help="shorten the search")
    ap.add_argument("--camera-fail", action="append", default=[], metavar="UAV:RATE",
                    help="camera failure rate of a UAV (the paper's first mission: 2:0.9)")
    ap.add_argument("--no-detector", action="store_true")
    ap.add_argument("--no-web", action="store_true")
    ap.add_argument("--run-dir", default=None, help="output folder (default runs/<timestamp>)")
    ap.add_argument("--drifters-only", action="store_true", help="only the drifter pipeline (router, sea-sim, gateway)")
    ap.add_argument("--duration-s", type=float, default=3600.0, help="--drifters-only: simulated seconds")
    ap.add_argument("--time-scale", type=float, default=60.0, help="--drifters-only: mission s per wall s")
    ap.add_argument("--start", default="deployment", help="--drifters-only: deployment | mission | HH:MM[:SS]")
    ap.add_argument("--lead-s", type=float, default=6.0, help="--drifters-only: wall seconds for start-up")
    args = ap.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    fails = {}
    for item in args.camera_fail:
        uid, rate = item.split(":")
        fails[int(uid)] = float(rate)
    opts = MissionOptions(args.scenario, args.mission_id, args.uavs, args.strategy, args.drift_scale,
                          args.search_scale, args.search_minutes, fails, not args.no_detector, not args.no_web,
                          Path(args.run_dir) if args.run_dir else None)
    if args.drifters_only:
        opts.drifters_only, opts.duration_s, opts.drift_scale = True, args.duration_s, args.time_scale
        opts.start, opts.lead_s = args.start, args.lead_s
    try:
        m = run_mission(opts, stop)
    except (RuntimeError, TimeoutError, ValueError, KeyError) as exc:
        print(f"valun demo: {exc}")
        return 1
    if args.drifters_only:
        err = m.get("fix_error_m", {})
        print(f"valun demo: {m['fixes']} fixes from {m['drifters_heard']} drifters, {m['start']}-{m['end']} "
              f"({m['duration_s']:.0f} s simulated in {m['wall_s']:.0f} s)"
              + (f"; fix error vs truth median {err['median']:.1f} m, p95 {err['p95']:.1f} m" if err else ""))
        print(f"valun demo: wrote {m['run_dir']}: {', '.join(m['outputs'])}")
        return 0 if m["fixes"] > 0 and not m["interrupted"] else 1
    print(f"valun demo: {m['targets_detected']}/{m['targets_total']} targets detected, eta {m['eta_final']}, "
          f"search {m['search_s']} s, transit {m['transit_s']} s, {m['wall_s']:.0f} s wall")
    print(f"valun demo: wrote {m['run_dir']} (report.html, metrics.json, detections.geojson, tracks.geojson, "
          f"tracks.kml, flows.nc)")
    return 0 if not m["interrupted"] else 1

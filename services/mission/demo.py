"""``valun demo`` (``make demo``): the Valun Bay mission end to end, as real processes.

This stage runs the drifter pipeline: the router, the sea simulator and the land unit's
AIS gateway start as separate processes under the supervisor of ``valun up``; the
drifters transmit AIS over UDP for one simulated hour (accelerated), the gateway
publishes the fixes on the bus and the demo's recorders write ``runs/<timestamp>/``:

- ``fixes.csv`` (``time,id,lat,lon,ve,vn,role``, the format ``valun flowfit --drifters``
  reads) and ``fixes.geojson``;
- ``drifters.png``: the tracks on the real coastline;
- ``truth.csv`` and the fix error against the simulator's truth;
- ``status.json`` (the last status of every service) and ``summary.json``;
- ``state/``: the services' logs and the gateway's raw NMEA log.

Growing the demo: add services to ``SERVICES`` (names of the supervisor's service plan)
and a recorder (``key``, ``expect``, ``on_message``, ``finish``) to ``RECORDERS``.
"""
from __future__ import annotations

import argparse
import bisect
import csv
import datetime as dt
import json
import logging
import math
import signal
import socket
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np

from services.mission import fixes as fixes_io
from services.supervisor import Network, ProcessSupervisor, mission_start, select, service_plan
from shared.clock import MissionClock
from shared.keys import Keys
from shared.messages import DrifterFix, SeaTruth, ServiceStatus
from shared.scenario import REPO_ROOT, Scenario, load_scenario

log = logging.getLogger("valun.demo")

# Services of the supervisor's plan that this stage of the demo runs (router implied).
SERVICES: list[str] = ["gateway", "sea-sim"]


# ======================================================================================
# Recorders: subscribe to one key expression, write their outputs at the end
# ======================================================================================

class Recorder(Protocol):
    key: str
    expect: type | None

    def on_message(self, key: str, msg: Any) -> None: ...

    def finish(self, run: "RunContext") -> dict[str, Any]:
        """Write outputs under ``run.dir``; return entries for summary.json."""
        ...


@dataclass
class RunContext:
    scenario: Scenario
    keys: Keys
    dir: Path
    t_start_s: float
    t_end_s: float
    results: dict[str, Any] = field(default_factory=dict)  # what earlier recorders returned


class FixRecorder:
    """DrifterFix on every drifter -> fixes.csv, fixes.geojson, drifters.png."""

    def __init__(self, keys: Keys) -> None:
        self.key, self.expect = keys.drifter_fix("*"), DrifterFix
        self.fixes: list[DrifterFix] = []
        self._lock = threading.Lock()

    def on_message(self, key: str, msg: DrifterFix) -> None:
        with self._lock:
            self.fixes.append(msg)

    def window(self, run: RunContext) -> list[DrifterFix]:
        """Fixes inside the run's mission-time window, each (drifter, time) once (a
        late joiner's latest-value reply may repeat the last fix)."""
        with self._lock:
            seen, out = set(), []
            for f in self.fixes:
                k = (f.drifter_id, f.t_s)
                if run.t_start_s <= f.t_s <= run.t_end_s and k not in seen:
                    seen.add(k)
                    out.append(f)
        return sorted(out, key=lambda f: (f.t_s, f.drifter_id))

    def finish(self, run: RunContext) -> dict[str, Any]:
        fixes = self.window(run)
        n = fixes_io.write_csv(run.dir / "fixes.csv", fixes)
        fixes_io.write_geojson(run.dir / "fixes.geojson", fixes)
        run.results["fixes"] = fixes
        per = Counter(f.drifter_id for f in fixes)
        dep = run.scenario.drifters_at(run.t_start_s)
        interval_s = run.scenario.ais.interval_s
        expected = len(dep.drifters) * int((run.t_end_s - run.t_start_s) // interval_s) if dep else 0
        return {"fixes": n, "fixes_expected": expected, "drifters_heard": len(per),
                "fixes_per_drifter": dict(sorted(per.items())),
                "outputs": ["fixes.csv", "fixes.geojson"]}


class TruthRecorder:
    """SeaTruth (simulation only) -> truth.csv and the fixes' position error."""

    def __init__(self, keys: Keys) -> None:
        self.key, self.expect = keys.sim_truth, SeaTruth
        self.samples: dict[float, SeaTruth] = {}
        self._lock = threading.Lock()

    def on_message(self, key: str, msg: SeaTruth) -> None:
        with self._lock:
            self.samples[msg.t_s] = msg

    def tracks(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """drifter id -> (t_s [n], xy_m [n, 2]) in time order."""
        by_id: dict[int, list[tuple[float, float, float]]] = defaultdict(list)
        with self._lock:
            samples = sorted(self.samples.values(), key=lambda s: s.t_s)
        for s in samples:
            for did, (x, y) in zip(s.drifter_ids.tolist(), s.drifter_xy_m.tolist()):
                by_id[int(did)].append((s.t_s, x, y))
        return {d: (np.array([r[0] for r in rows]), np.array([r[1:] for r in rows])) for d, rows in by_id.items()}

    def finish(self, run: RunContext) -> dict[str, Any]:
        tracks = self.tracks()
        run.results["truth_tracks"] = tracks
        with open(run.dir / "truth.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["time", "id", "x_m", "y_m", "lat", "lon"])
            for did, (t, xy) in sorted(tracks.items()):
                lat, lon = run.scenario.frame.to_latlon(xy[:, 0], xy[:, 1])
                for k in range(len(t)):
                    w.writerow([f"{t[k]:.3f}", did, f"{xy[k, 0]:.2f}", f"{xy[k, 1]:.2f}", f"{lat[k]:.7f}", f"{lon[k]:.7f}"])
        errors = fix_errors_m(run.results.get("fixes", []), tracks)
        out: dict[str, Any] = {"truth_samples": len(self.samples), "outputs": ["truth.csv"]}
        if errors.size:
            out["fix_error_m"] = {"median": float(np.median(errors)), "p95": float(np.percentile(errors, 95)),
                                  "max": float(errors.max()), "n": int(errors.size),
                                  "gps_noise_m": run.scenario.truth.gps_noise_m}
        return out


class StatusRecorder:
    """ServiceStatus of every service -> status.json (the last one of each)."""

    def __init__(self, keys: Keys) -> None:
        self.key, self.expect = keys.status("*"), ServiceStatus
        self.last: dict[str, ServiceStatus] = {}
        self._lock = threading.Lock()

    def on_message(self, key: str, msg: ServiceStatus) -> None:
        with self._lock:
            self.last[f"{msg.service}/{msg.instance}"] = msg

    def finish(self, run: RunContext) -> dict[str, Any]:
        from shared.messages import to_jsonable

        with self._lock:
            doc = {k: to_jsonable(v) for k, v in sorted(self.last.items())}
        (run.dir / "status.json").write_text(json.dumps(doc, indent=1, default=str))
        gw = next((v for k, v in doc.items() if k.startswith("gateway/")), None)
        return {"gateway_counters": gw["counters"] if gw else {}, "outputs": ["status.json"]}


class TrackMap:
    """Not a subscriber: draws drifters.png from what the recorders collected."""

    key, expect = "", None

    def on_message(self, key: str, msg: Any) -> None:
        pass

    def finish(self, run: RunContext) -> dict[str, Any]:
        plot_tracks(run.scenario, run.results.get("fixes", []), run.dir / "drifters.png",
                    truth=run.results.get("truth_tracks"), t_range=(run.t_start_s, run.t_end_s))
        return {"outputs": ["drifters.png"]}


# Order matters: later recorders use what earlier ones put in RunContext.results.
RECORDERS: list[Callable[[Keys], Recorder]] = [FixRecorder, TruthRecorder, StatusRecorder, lambda keys: TrackMap()]


# ======================================================================================
# Pure helpers
# ======================================================================================

def fix_errors_m(fixes: list[DrifterFix], truth: dict[int, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Distance (m) from each fix to its drifter's true position at the fix time
    (linear interpolation between truth samples; fixes outside the truth's time span
    are left out)."""
    out = []
    for f in fixes:
        tr = truth.get(f.drifter_id)
        if tr is None or len(tr[0]) == 0 or not (tr[0][0] <= f.t_s <= tr[0][-1]):
            continue
        t, xy = tr
        k = min(max(bisect.bisect_left(t.tolist(), f.t_s), 1), len(t) - 1) if len(t) > 1 else 0
        if len(t) == 1:
            p = xy[0]
        else:
            a = (f.t_s - t[k - 1]) / (t[k] - t[k - 1]) if t[k] > t[k - 1] else 0.0
            p = xy[k - 1] + a * (xy[k] - xy[k - 1])
        out.append(math.hypot(f.x_m - p[0], f.y_m - p[1]))
    return np.asarray(out)


def plot_tracks(scenario: Scenario, fixes: list[DrifterFix], path: Path,
                truth: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
                t_range: tuple[float, float] | None = None) -> None:
    """PNG map: the coastline (land filled), each drifter's received track (fit solid,
    validation dashed) with start and end marks, the true tracks thin, the land unit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from shapely.geometry import MultiPolygon, Polygon

    lon_min, lat_min, lon_max, lat_max = scenario.bbox_lonlat
    fig, ax = plt.subplots(figsize=(8.5, 9.0), dpi=110)
    ax.set_facecolor("#dcecf7")
    land = scenario.domain.land_lonlat
    polys = land.geoms if isinstance(land, MultiPolygon) else [land] if isinstance(land, Polygon) else \
        [g for g in getattr(land, "geoms", []) if isinstance(g, Polygon)]
    for p in polys:
        x, y = p.exterior.xy
        ax.fill(x, y, color="#e8dcc0", ec="#8a7a5a", lw=0.6, zorder=1)
    if truth:
        for did, (t, xy) in truth.items():
            if len(t) < 2:
                continue
            lat, lon = scenario.frame.to_latlon(xy[:, 0], xy[:, 1])
            ax.plot(lon, lat, color="0.35", lw=0.6, alpha=0.7, zorder=2)
    by_id: dict[int, list[DrifterFix]] = defaultdict(list)
    for f in sorted(fixes, key=lambda f: f.t_s):
        by_id[f.drifter_id].append(f)
    cmap = plt.get_cmap("tab20")
    for n, (did, fs) in enumerate(sorted(by_id.items())):
        lon = [f.lon for f in fs]
        lat = [f.lat for f in fs]
        style = "--" if fs[0].role == "validation" else "-"
        c = cmap(n % 20)
        ax.plot(lon, lat, style, color=c, lw=1.4, zorder=3, label=f"{did} ({fs[0].role}, {len(fs)})")
        ax.plot(lon[0], lat[0], "o", color=c, ms=4, zorder=4)
        ax.plot(lon[-1], lat[-1], "^", color=c, ms=6, mec="k", mew=0.5, zorder=4)
    lu = scenario.land_unit
    ax.plot(lu.lon, lu.lat, "*", color="crimson", ms=13, mec="k", zorder=5, label="land unit")
    for d in _deployments_in(scenario, t_range):
        ring = np.linspace(0, 2 * np.pi, 73)
        cx, cy = scenario.frame.to_enu(d.center.lat, d.center.lon)
        lat, lon = scenario.frame.to_latlon(cx + d.radius_m * np.cos(ring), cy + d.radius_m * np.sin(ring))
        ax.plot(lon, lat, ":", color="k", lw=0.8, zorder=2)
        ax.annotate(f"targets {d.name}", (d.center.lon, d.center.lat), fontsize=7, ha="center", va="center")
    ax.set_xlim(lon_min, lon_max)
    ax.set_ylim(lat_min, lat_max)
    ax.set_aspect(1.0 / math.cos(math.radians(scenario.origin.lat)))
    ax.set_xlabel("longitude (deg E)")
    ax.set_ylabel("latitude (deg N)")
    when = ""
    if t_range:
        when = f" {scenario.unix_to_clock(t_range[0])[:5]}-{scenario.unix_to_clock(t_range[1])[:5]} local"
    ax.set_title(f"{scenario.name}: received drifter tracks{when}, {len(fixes)} fixes\n"
                 "solid fit, dashed validation, o start, ^ end, grey truth", fontsize=9)
    ax.legend(fontsize=6.5, loc="upper right", ncol=2, framealpha=0.85)
    ax.text(0.01, 0.005, "coastline: GSHHG (LGPL-3.0-or-later)", transform=ax.transAxes, fontsize=6, color="0.3")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _deployments_in(scenario: Scenario, t_range: tuple[float, float] | None):
    """Target deployments in the water during ``t_range`` (all when no range)."""
    deps = sorted(scenario.deployments, key=lambda d: d.time_s)
    if t_range is None:
        return deps
    out = []
    for k, d in enumerate(deps):
        replaced_at = deps[k + 1].time_s if k + 1 < len(deps) else math.inf
        if d.time_s <= t_range[1] and replaced_at > t_range[0]:
            out.append(d)
    return out


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ======================================================================================
# The run
# ======================================================================================

def run_demo(scenario_arg: str = "valun_bay", mission_id: int = 1, duration_s: float = 3600.0,
             time_scale: float = 60.0, start: str = "deployment", run_dir: Path | None = None,
             lead_s: float = 6.0, services: list[str] | None = None,
             stop: threading.Event | None = None, ready_timeout_s: float = 90.0) -> dict[str, Any]:
    """Run the demo; returns the summary (also written to ``run_dir/summary.json``)."""
    wall0 = time.time()
    scenario = load_scenario(scenario_arg)
    keys = Keys(scenario.name)
    stop = stop or threading.Event()
    if run_dir is None:
        run_dir = REPO_ROOT / "runs" / dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    run_dir = Path(run_dir).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    t_start = mission_start(scenario, mission_id, start)
    t_end = t_start + duration_s
    # the clock reaches t_start ``lead_s`` wall seconds from now: the services are up by
    # then, so the hour is recorded from its first report
    clock = MissionClock(t_start, time_scale, t0_wall_s=time.time() + lead_s)
    net = Network.local(_free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_STREAM), "127.0.0.1")
    plan = select(service_plan(scenario, scenario_arg, mission_id, run_dir / "state", net), services or SERVICES)
    sup = ProcessSupervisor(plan, keys, clock, net.router_connect, run_dir / "state", status_interval_s=15.0)
    recorders = [make(keys) for make in RECORDERS]
    log.info("demo: %s from %s for %.0f s at %gx -> %s", scenario.name, scenario.unix_to_clock(t_start),
             duration_s, time_scale, run_dir)
    bus = None
    try:
        sup.start()
        from shared.bus import Bus

        bus = Bus(mode="client", connect=[net.router_connect])
        for r in recorders:
            if r.key:
                bus.subscribe(r.key, r.on_message, expect=r.expect)
        t_ready_end = time.monotonic() + ready_timeout_s
        while not all(c.state == "ready" for c in sup.children):
            sup.poll()
            bad = [c for c in sup.children if c.state in ("missing", "failed")]
            if bad or time.monotonic() > t_ready_end:
                who = bad or [c for c in sup.children if c.state != "ready"]
                raise RuntimeError("not ready: " + "; ".join(f"{c.spec.name} ({c.state}):\n{sup.tail(c, 1500)}"
                                                             for c in who))
            time.sleep(0.05)
        # one full simulated duration from when every service runs (normally t_start:
        # the lead covers the start-up, but a loaded machine may take longer)
        if clock.now() > t_start:
            log.warning("services were ready %.0f mission s after the start; recording from then", clock.now() - t_start)
            t_start = clock.now()
            t_end = t_start + duration_s
        print(f"valun demo ready: {', '.join(s.name for s in plan)}; mission {scenario.unix_to_clock(t_start)} "
              f"-> {scenario.unix_to_clock(t_end)} at {time_scale:g}x, about "
              f"{(t_end - clock.now()) / time_scale:.0f} s", flush=True)
        last_report = time.monotonic()
        # a little past the end: sentences still in flight (the link's delays)
        while not stop.is_set() and clock.now() < t_end + min(30.0, 2.0 * time_scale):
            sup.poll()
            if time.monotonic() - last_report > 10.0:
                fr = recorders[0]
                print(f"  mission {scenario.unix_to_clock(max(clock.now(), t_start))}: "
                      f"{len(getattr(fr, 'fixes', []))} fixes received", flush=True)
                last_report = time.monotonic()
            stop.wait(0.1)
        restarts = {c.spec.name: c.restarts for c in sup.children}
    finally:
        if bus is not None:
            bus.close()
        sup.stop()
    run = RunContext(scenario, keys, run_dir, t_start, min(t_end, clock.now()))
    summary: dict[str, Any] = {
        "scenario": scenario.name, "mission_id": mission_id, "start": scenario.unix_to_clock(t_start),
        "end": scenario.unix_to_clock(run.t_end_s), "t_start_s": t_start, "t_end_s": run.t_end_s,
        "duration_s": run.t_end_s - t_start, "time_scale": time_scale, "services": [s.name for s in plan],
        "restarts": restarts, "interrupted": stop.is_set(), "outputs": [],
    }
    for r in recorders:
        part = r.finish(run)
        summary["outputs"] += part.pop("outputs", [])
        summary.update(part)
    summary["wall_s"] = time.time() - wall0
    summary["run_dir"] = str(run_dir)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="valun demo", description="Run the Valun Bay search mission end to end "
                                 "(every service a process over the Zenoh router); --drifters-only runs only "
                                 "the drifter pipeline for --duration-s.")
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--mission-id", type=int, default=1, help="1: 11:20-11:45, 2: 12:00-12:10, 3: 14:45-15:05")
    ap.add_argument("--uavs", type=int, default=None, help="number of UAVs (default: the mission's)")
    ap.add_argument("--strategy", default="hedac", choices=["hedac", "lawnmower", "expanding_square"])
    ap.add_argument("--drift-scale", type=float, default=60.0, help="clock speed before the search")
    ap.add_argument("--search-scale", type=float, default=6.0, help="clock speed during the search")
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
    if not args.drifters_only:
        from services.mission.mission import MissionOptions, run_mission

        fails = {}
        for item in args.camera_fail:
            uid, rate = item.split(":")
            fails[int(uid)] = float(rate)
        opts = MissionOptions(args.scenario, args.mission_id, args.uavs, args.strategy, args.drift_scale,
                              args.search_scale, args.search_minutes, fails, not args.no_detector, not args.no_web,
                              Path(args.run_dir) if args.run_dir else None)
        try:
            m = run_mission(opts, stop)
        except (RuntimeError, TimeoutError, ValueError, KeyError) as exc:
            print(f"valun demo: {exc}")
            return 1
        print(f"valun demo: {m['targets_detected']}/{m['targets_total']} targets detected, eta {m['eta_final']}, "
              f"search {m['search_s']} s, transit {m['transit_s']} s, {m['wall_s']:.0f} s wall")
        print(f"valun demo: wrote {m['run_dir']} (report.html, metrics.json, detections.geojson, tracks.geojson, "
              f"tracks.kml, flows.nc)")
        return 0 if not m["interrupted"] else 1
    try:
        s = run_demo(args.scenario, args.mission_id, args.duration_s, args.time_scale, args.start,
                     Path(args.run_dir) if args.run_dir else None, args.lead_s, stop=stop)
    except (RuntimeError, TimeoutError, ValueError, KeyError) as exc:
        print(f"valun demo: {exc}")
        return 1
    err = s.get("fix_error_m", {})
    print(f"valun demo: {s['fixes']} fixes from {s['drifters_heard']} drifters, {s['start']}-{s['end']} "
          f"({s['duration_s']:.0f} s simulated in {s['wall_s']:.0f} s)"
          + (f"; fix error vs truth median {err['median']:.1f} m, p95 {err['p95']:.1f} m" if err else ""))
    print(f"valun demo: wrote {s['run_dir']}: {', '.join(s['outputs'])}")
    return 0 if s["fixes"] > 0 and not s["interrupted"] else 1

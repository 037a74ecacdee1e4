"""The one mission runner (``valun demo``, ``make demo``, ``valun bench mission``, the
fault tests): the whole mission over the distributed system.

Every service runs as its own process under the supervisor of ``valun up``, talking over
the Zenoh router: sea simulator, drifter gateway, flow-fit, GCS, the UAV simulators with
their agents, the detector and the web map. The mission clock starts when the drifters
go into the water and runs fast (``drift_scale``) through the drift period; a minute
before the search it slows to ``search_scale`` so the UAVs, the cameras and the detector
keep up. Every message is recorded (services.mission.record) and the run's outputs are
written by services.mission.report into ``runs/<id>/``.

``drifters_only``: the drifter pipeline alone (router, sea simulator, gateway) for
``duration_s`` mission seconds at ``drift_scale`` from ``start``; the same recorder, and
services.mission.drifters writes its outputs (fixes, truth, track map) and summary.json.
"""
from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import json
import logging
import math
import shutil
import socket
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from services.mission import drifters, report
from services.mission.busload import bus_load
from services.mission.record import BusRecorder
from services.supervisor.backend_process import ProcessSupervisor
from services.supervisor.plan import Network, mission_start, select, service_plan
from shared.clock import MissionClock
from shared.keys import Keys
from shared.scenario import REPO_ROOT, Scenario, load_scenario, resolve_scenario_path
from shared.messages import DetectionClass, FlowStatus

log = logging.getLogger("valun.mission")

#: the services of ``--drifters-only`` (the router is always in a plan)
DRIFTER_SERVICES: list[str] = ["gateway", "sea-sim"]


@dataclass
class MissionOptions:
    scenario: str = "valun_bay"
    mission_id: int = 1
    n_uavs: int | None = None            # None: the mission's UAVs
    strategy: str = "hedac"              # hedac | lawnmower | expanding_square
    drift_scale: float | None = None     # mission s per wall s before the search (None: the scenario's [demo])
    search_scale: float | None = None    # ... during the search (None: [demo], see demo_scales)
    search_minutes: float | None = None  # shorten the search (tests, benchmarks)
    capture_fail: dict[int, float] = field(default_factory=dict)  # uav id -> failure rate
    detector: bool = True
    web: bool = True
    run_dir: Path | None = None
    drain_wall_s: float = 60.0           # wait for the detector's queue after the search
    progress_s: float = 10.0             # print progress every ... wall seconds
    extra_args: dict[str, list[str]] = field(default_factory=dict)  # service name -> extra argv
    # fault tests: called with the MissionContext on every loop pass (~10 Hz wall)
    # while the mission runs, and once after the search with every service still up
    # a free UDP port per UAV's MAVLink link instead of 14550+10N: runs side by side
    # (tests) must not fly each other's vehicles
    free_mavlink_ports: bool = False
    prefix: dict[str, list[str]] = field(default_factory=dict)  # service name -> command prefix (netns tests)
    router_host: str = "127.0.0.1"      # the router listens here (0.0.0.0: reachable from namespaces)
    router_port: int | None = None      # None: a free one
    on_tick: Callable[["MissionContext"], None] | None = None
    on_end: Callable[["MissionContext"], None] | None = None
    # the drifter pipeline alone (DRIFTER_SERVICES) for duration_s mission seconds at
    # drift_scale from start (deployment | mission | HH:MM[:SS]; a whole mission starts its
    # clock there too: the drift period cut short); lead_s: wall seconds the services have
    # to start before the clock reaches the start
    drifters_only: bool = False
    duration_s: float = 3600.0
    start: str = "deployment"
    lead_s: float = 8.0
    ready_timeout_s: float = 90.0


@dataclass
class MissionContext:
    """What a hook sees of a running mission (services.mission.mission.run_mission)."""

    sup: ProcessSupervisor
    clock: MissionClock
    rec: BusRecorder
    scenario: Scenario
    keys: Keys
    run_dir: Path


def demo_scales(scenario: Scenario, mission, drift_scale: float | None = None,
                search_scale: float | None = None) -> tuple[float, float, str]:
    """The clock scales of a run: those given, else the scenario's ``[demo]``: its
    drift_scale, and its search_scale lowered so that the mission's UAVs, one image each
    per camera.interval_s of mission time, ask the UAV simulators' renderers (and the
    detector) for at most ``images_per_wall_s`` images per wall second in all. Returns
    (drift, search, why) with why saying where the search scale came from."""
    d = scenario.demo
    drift = float(d.drift_scale if drift_scale is None else drift_scale)
    if search_scale is not None:
        return drift, float(search_scale), "given"
    search, why = float(d.search_scale), "[demo] search_scale"
    n = len(mission.uavs)
    if d.images_per_wall_s > 0 and n > 0:
        cap = d.images_per_wall_s * float(scenario.camera.interval_s) / n
        if cap < search:
            search = cap
            why = (f"[demo] images_per_wall_s {d.images_per_wall_s:g}: {n} UAVs, an image each per "
                   f"{scenario.camera.interval_s:g} s")
    return drift, search, why


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def derived_scenario(opts: MissionOptions, run_dir: Path) -> Path:
    """Write the scenario the run uses into the run folder: the mission's UAV list cut
    to ``n_uavs`` and the search shortened to ``search_minutes`` (the services read it
    like any scenario), so a run is reproducible from its own folder."""
    src = resolve_scenario_path(opts.scenario)
    text = src.read_text()
    raw = tomllib.loads(text)
    changed = False
    for m in raw.get("missions", []):
        if int(m["id"]) != opts.mission_id:
            continue
        if opts.n_uavs is not None:
            ids = [u["id"] for u in raw["uavs"]][: opts.n_uavs]
            m["uavs"] = ids
            changed = True
        if opts.search_minutes is not None:
            h, mi = (int(x) for x in m["start"].split(":")[:2])
            end = dt.datetime(2000, 1, 1, h, mi) + dt.timedelta(minutes=opts.search_minutes)
            m["end"] = end.strftime("%H:%M:%S")
            changed = True
    dst = run_dir / "scenario.toml"
    if not changed:
        shutil.copy(src, dst)
    else:
        dst.write_text(_to_toml(raw))
    # the coastline travels with it
    coast = Path(raw["domain"]["coastline"])
    (run_dir / coast.parent).mkdir(parents=True, exist_ok=True)
    shutil.copy(src.parent / coast, run_dir / coast)
    return dst


def _to_toml(d: dict) -> str:
    """A small TOML writer for the scenario's shapes (tables, arrays of tables, inline
    tables of scalars, arrays of scalars/inline tables)."""
    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + " }"
        raise TypeError(type(v))

    out: list[str] = []
    for name, table in d.items():
        if isinstance(table, list) and table and all(isinstance(t, dict) for t in table):
            for t in table:
                out.append(f"[[{name}]]")
                out += [f"{k} = {val(x)}" for k, x in t.items()]
                out.append("")
        elif isinstance(table, dict):
            out.append(f"[{name}]")
            out += [f"{k} = {val(x)}" for k, x in table.items()]
            out.append("")
        else:
            out.insert(0, f"{name} = {val(table)}")
    return "\n".join(out)


def build_plan(scenario: Scenario, scenario_arg: str, opts: MissionOptions, state_dir: Path, net: Network):
    plan = service_plan(scenario, scenario_arg, opts.mission_id, state_dir, net)
    if opts.drifters_only:
        plan = select(plan, DRIFTER_SERVICES)
    keep = []
    ports = {uid: _free_port(socket.SOCK_DGRAM) for uid in scenario.mission(opts.mission_id).uavs} \
        if opts.free_mavlink_ports else {}
    for spec in plan:
        if spec.name == "detector" and not opts.detector:
            continue
        if spec.name == "web" and not opts.web:
            continue
        argv = list(spec.argv)
        if spec.name == "gcs" and "--strategy" in argv:
            argv[argv.index("--strategy") + 1] = opts.strategy
        if spec.command == "sim-uav":
            uid = int(spec.alive_instance)
            if uid in opts.capture_fail:
                argv += ["--capture-fail-rate", str(opts.capture_fail[uid])]
        if spec.command in ("sim-uav", "uav-agent") and int(spec.alive_instance) in ports:
            i = argv.index("--mavlink") + 1
            argv[i] = argv[i].rsplit(":", 1)[0] + f":{ports[int(spec.alive_instance)]}"
        argv += opts.extra_args.get(spec.name, [])
        keep.append(type(spec)(**{**spec.__dict__, "argv": tuple(argv),
                                  "prefix": tuple(opts.prefix.get(spec.name, spec.prefix))}))
    return keep


def _progress_line(scenario: Scenario, clock: MissionClock, rec) -> str:
    r = rec.record
    ok = [f for f in r.flows if f.status == FlowStatus.OK]
    fit = (f"fits {len(ok)} (E_d {ok[-1].E_d_mps:.3f} m/s, D {ok[-1].D_m2s:.2f} m2/s)" if ok else "fits 0")
    eta = f"eta {max(r.last_snapshot.eta, 0.0):.3f}" if r.last_snapshot is not None else "eta -"
    caps = list(r.captures.values())
    dets = sum(1 for d in r.detections if d.cls == DetectionClass.TARGET)
    return (f"  {scenario.unix_to_clock(clock.now())}  x{clock.scale:g}  fixes {len(r.fixes)}  {fit}  {eta}  "
            f"captures {sum(c.success for c in caps)}/{len(caps)}  target detections {dets}")


@contextlib.contextmanager
def _recording(sup: ProcessSupervisor, net: Network, keys: Keys) -> Iterator[BusRecorder]:
    """The supervisor's services started and a recorder of the whole key space on the bus;
    all of it closed and stopped afterwards, whatever happened."""
    from shared.bus import Bus

    bus = rec = None
    try:
        sup.start()
        bus = Bus(mode="client", connect=[net.router_connect])
        rec = BusRecorder(bus, keys)
        yield rec
    finally:
        if rec is not None:
            rec.close()
        if bus is not None:
            bus.close()
        sup.stop()


def run_mission(opts: MissionOptions, stop: threading.Event | None = None) -> dict[str, Any]:
    """Run one mission end to end; returns the metrics (also in ``run_dir/metrics.json``)."""
    wall0 = time.time()
    stop = stop or threading.Event()
    run_dir = Path(opts.run_dir or REPO_ROOT / "runs" / dt.datetime.now().strftime("%Y%m%d-%H%M%S")).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    scen_path = derived_scenario(opts, run_dir)
    scenario = load_scenario(scen_path)
    mission = scenario.mission(opts.mission_id)
    drift_scale, search_scale, scale_why = demo_scales(scenario, mission, opts.drift_scale, opts.search_scale)
    opts = dataclasses.replace(opts, drift_scale=drift_scale, search_scale=search_scale)
    keys = Keys(scenario.name)
    t0 = mission_start(scenario, opts.mission_id, opts.start)
    slow_at = mission.start_s - 60.0
    clock = MissionClock(t0, opts.drift_scale, t0_wall_s=time.time() + opts.lead_s)
    net = Network.local(_free_port(socket.SOCK_DGRAM), opts.router_port or _free_port(socket.SOCK_STREAM),
                        opts.router_host,
                        web_port=_free_port(socket.SOCK_STREAM))
    plan = build_plan(scenario, str(scen_path), opts, run_dir / "state", net)
    sup = ProcessSupervisor(plan, keys, clock, net.router_connect, run_dir / "state", status_interval_s=15.0)
    if opts.drifters_only:
        return _run_drifters(opts, stop, wall0, run_dir, scenario, keys, clock, net, plan, sup, t0)
    print(f"valun demo: {scenario.name} mission {mission.id} ({scenario.unix_to_clock(mission.start_s)}-"
          f"{scenario.unix_to_clock(mission.end_s)}), {len(mission.uavs)} UAV(s), strategy {opts.strategy}; "
          f"drift from {scenario.unix_to_clock(t0)} at x{opts.drift_scale:g}, search at x{opts.search_scale:g} "
          f"({scale_why}); -> {run_dir}", flush=True)
    wall_search = [None, None]
    with _recording(sup, net, keys) as rec:
        rec_t0 = time.time()
        rec.record.search_start_s = mission.start_s
        web = next((s for s in plan if s.name == "web"), None)
        if web is not None:
            print(f"valun demo: live map at http://127.0.0.1:{net.web_port}/", flush=True)
        ctx = MissionContext(sup, clock, rec, scenario, keys, run_dir)
        last = time.monotonic()
        slowed = False
        while not stop.is_set() and clock.now() < mission.end_s:
            sup.poll()
            if opts.on_tick is not None:
                opts.on_tick(ctx)
            if "search_start" not in rec.record.marks and clock.now() >= mission.start_s:
                rec.mark("search_start", time.time(), clock.now())   # the bus load's window (busload.py)
            if not slowed and clock.now() >= slow_at:
                st = clock.set_scale(opts.search_scale)
                sup.status_bus.publish_state(keys.clock, st)
                slowed = True
                wall_search[0] = time.time()
                print(f"valun demo: search phase, clock x{opts.search_scale:g}", flush=True)
            if time.monotonic() - last >= opts.progress_s:
                print(_progress_line(scenario, clock, rec), flush=True)
                last = time.monotonic()
            stop.wait(0.1)
        wall_search[1] = time.time()
        rec.mark("search_end", wall_search[1], clock.now())
        # the detector works through the captures still queued
        if opts.detector and not stop.is_set():
            t_end = time.monotonic() + opts.drain_wall_s
            n_last, quiet_since = -1, time.monotonic()
            while time.monotonic() < t_end and not stop.is_set():
                sup.poll()
                n = len(rec.record.detections)
                pending = _detector_backlog(rec)
                if n != n_last:
                    n_last, quiet_since = n, time.monotonic()
                # done when the detector's queue is empty (its status every 2 s), or stuck
                if (pending == 0 and time.monotonic() - quiet_since > 3.0) or time.monotonic() - quiet_since > 20.0:
                    break
                stop.wait(0.5)
        print(_progress_line(scenario, clock, rec), flush=True)
        if opts.on_end is not None:
            opts.on_end(ctx)
        restarts = {c.spec.name: c.restarts for c in sup.children}
    record = rec.record
    wall = time.time() - wall0
    rec_wall = max(1e-6, time.time() - rec_t0)
    extra = {"strategy": opts.strategy, "wall_s": round(wall, 1), "restarts": restarts,
             "time_scale": {"drift": opts.drift_scale, "search": opts.search_scale},
             "search_wall_s": None if wall_search[0] is None else round(wall_search[1] - wall_search[0], 1),
             "interrupted": stop.is_set(), "run_dir": str(run_dir),
             # payload bytes per wall second on each stream (ids folded), as one client sees them
             "bytes_per_s": {k: round(v / rec_wall, 1) for k, v in sorted(record.bytes_by_key.items())}}
    gcs = record.statuses.get("gcs")
    if gcs is not None:
        extra["gcs_status"] = {k: v for k, v in gcs.detail.items() if k != "uavs"}
    if "search_start" in record.marks:
        # the search's bus load per UAV and key class, command cadence, telemetry rate
        extra["bus"] = bus_load(record, record.marks["search_start"], record.marks["search_end"], mission.uavs,
                                float(scenario.hedac.control_dt_s))
    metrics = report.write_outputs(run_dir, scenario, mission, record, extra)
    return metrics


def _detector_backlog(rec) -> int:
    st = rec.record.statuses.get("detector")
    if st is None:
        return 0
    try:
        return int(st.detail.get("queue", st.counters.get("queue", 0)))
    except (TypeError, ValueError):
        return 0


def _run_drifters(opts: MissionOptions, stop: threading.Event, wall0: float, run_dir: Path, scenario: Scenario,
                  keys: Keys, clock: MissionClock, net: Network, plan, sup: ProcessSupervisor,
                  t_start: float) -> dict[str, Any]:
    """``drifters_only``: record ``duration_s`` of the drifter pipeline from when every
    service is ready; returns the summary (also ``run_dir/summary.json``)."""
    t_end = t_start + opts.duration_s
    log.info("demo: %s drifters from %s for %.0f s at %gx -> %s", scenario.name, scenario.unix_to_clock(t_start),
             opts.duration_s, opts.drift_scale, run_dir)
    with _recording(sup, net, keys) as rec:
        ctx = MissionContext(sup, clock, rec, scenario, keys, run_dir)
        t_ready_end = time.monotonic() + opts.ready_timeout_s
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
            log.warning("services were ready %.0f mission s after the start; recording from then",
                        clock.now() - t_start)
            t_start = clock.now()
            t_end = t_start + opts.duration_s
        print(f"valun demo ready: {', '.join(s.name for s in plan)}; mission {scenario.unix_to_clock(t_start)} "
              f"-> {scenario.unix_to_clock(t_end)} at {opts.drift_scale:g}x, about "
              f"{(t_end - clock.now()) / opts.drift_scale:.0f} s", flush=True)
        last = time.monotonic()
        # a little past the end: sentences still in flight (the link's delays)
        while not stop.is_set() and clock.now() < t_end + min(30.0, 2.0 * opts.drift_scale):
            sup.poll()
            if opts.on_tick is not None:
                opts.on_tick(ctx)
            if time.monotonic() - last >= opts.progress_s:
                print(f"  mission {scenario.unix_to_clock(max(clock.now(), t_start))}: "
                      f"{len(rec.record.fixes)} fixes received", flush=True)
                last = time.monotonic()
            stop.wait(0.1)
        if opts.on_end is not None:
            opts.on_end(ctx)
        restarts = {c.spec.name: c.restarts for c in sup.children}
    t_end = min(t_end, clock.now())
    summary: dict[str, Any] = {
        "scenario": scenario.name, "mission_id": opts.mission_id, "start": scenario.unix_to_clock(t_start),
        "end": scenario.unix_to_clock(t_end), "t_start_s": t_start, "t_end_s": t_end,
        "duration_s": t_end - t_start, "time_scale": opts.drift_scale, "services": [s.name for s in plan],
        "restarts": restarts, "interrupted": stop.is_set(),
    }
    summary.update(drifters.write_outputs(run_dir, scenario, rec.record, t_start, t_end))
    summary["wall_s"] = time.time() - wall0
    summary["run_dir"] = str(run_dir)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary

"""``valun sea-sim``: the simulated sea of a scenario.

    valun sea-sim --scenario S --ais-udp HOST:PORT [--faults JSON] [--ledger FILE]

- Drifters of the deployment in the water are advected by the truth current (RK4,
  simulators.sea.truth) from their deployment time; targets with the current plus
  leeway. Mission time comes from VALUN_CLOCK (default: the first drifter deployment,
  at ``--scale``) or a newer ClockState on ``keys.clock``. Started hours into a mission,
  the sim first catches up the drift, then prints ready; a process that falls more than
  ``scenario.ais.max_late_s`` (30 s) behind skips the reports it is late for (the gateway
  would reject them as stale) but never the drift.
- Each drifter sends an AIS position report (type ``scenario.ais.msg_type``, 18 by
  default) every ``scenario.ais.interval_s`` mission seconds, stamped with the report's
  mission time (its UTC second on the air), with GPS noise (``truth.gps_noise_m``
  standard deviation per axis), as one UDP datagram per sentence to ``--ais-udp``.
  Drifters report at whole mission seconds, staggered by id so they are not in lockstep;
  each also sends a class B static report (type 24) every ``static_interval_s``.
- The link's faults (simulators.sea.ais.AisFaults) come from ``scenario.ais.faults``
  overridden by ``--faults`` (JSON). ``--ledger`` writes one JSON line per line sent or
  withheld with its fate, so a test can account for every sentence.
- The land unit's weather station (simulators.sea.wind) sends the truth wind with the
  ``[sim_wind]`` error as NMEA 0183 MWV and MWD sentences every ``sim_wind.interval_s`` to
  the same address (the gateway takes them like a real station's); the targets' true
  windage is never sent.
- SeaTruth (true drifter and target positions) is published on ``keys.sim_truth`` every
  ``interval_s`` of mission time and when a deployment changes; ``keys.sim_current``
  answers a query with the truth current as a FlowField on ``scenario.grid`` (or on the
  GridSpec sent as the query payload) at the mission time now (or at ``t_s=<s>`` given
  as a selector parameter).
"""
from __future__ import annotations

import argparse
import heapq
import itertools
import json
import logging
import math
import socket
import sys
import threading
import time
from collections import Counter

import numpy as np

from shared.bus import Bus
from shared.clock import MissionClock
from shared.geo import enu_to_course_speed
from shared.keys import Keys
from shared.lifecycle import stop_on_signals
from shared.messages import ClockState, FlowField, GridSpec, SeaTruth, ServiceStatus, decode, encode
from shared.scenario import load_scenario

from simulators.sea.ais import AisFaults, FaultInjector, Outgoing, encode_position, encode_static
from simulators.sea.truth import Drift, SeaTruthModel
from simulators.sea.wind import WindReporter

log = logging.getLogger("valun.sea-sim")
SERVICE = "sea-sim"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="valun sea-sim", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--ais-udp", metavar="HOST:PORT", help="gateway's NMEA UDP (default 127.0.0.1:<scenario port>)")
    ap.add_argument("--faults", default="", help="JSON object of AIS faults (overrides scenario.ais.faults)")
    ap.add_argument("--ledger", default="", help="JSON lines file: every line sent or withheld, with its fate")
    ap.add_argument("--seed", type=int, help="truth seed (default scenario.truth.seed)")
    ap.add_argument("--scale", type=float, default=1.0, help="clock scale when VALUN_CLOCK is not set")
    ap.add_argument("--instance", default="1")
    ap.add_argument("--status-interval", type=float, default=2.0, help="wall seconds between status messages")
    return ap


def grid_spec(g) -> GridSpec:
    return GridSpec(g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny)


class SeaSim:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        sc = self.scenario = load_scenario(args.scenario)
        self.keys = Keys(sc.name)
        self.model = SeaTruthModel(sc, args.seed)
        first = min(d.time_s for d in sc.drifter_deployments) if sc.drifter_deployments else time.time()
        self.clock = MissionClock.from_env(first, args.scale)
        self.interval_s = sc.ais.interval_s
        self.static_interval_s = sc.ais.static_interval_s
        self.msg_type = sc.ais.msg_type
        faults = dict(sc.ais.faults or {})
        if args.faults:
            faults.update(json.loads(args.faults))
        self.faults = AisFaults.from_dict(faults)
        self.injector = FaultInjector(self.faults)
        seed = self.model.params.seed
        self.gps_rng = np.random.default_rng(seed + 1000)
        self.gps_noise_m = self.model.params.gps_noise_m
        host, _, port = (args.ais_udp or f"127.0.0.1:{sc.ais_udp_port}").rpartition(":")
        self.dest = (host or "127.0.0.1", int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.ledger = open(args.ledger, "a", buffering=1) if args.ledger else None
        self.counters: Counter[str] = Counter()
        self.stop = threading.Event()
        self.bus: Bus | None = None
        self._outbox: list[tuple[float, int, Outgoing]] = []
        self._seq = itertools.count()
        self._drifters: Drift | None = None
        self._drifter_dep = None
        self._targets: Drift | None = None
        self._target_dep = None
        self._mmsi: dict[int, int] = {}
        self._pending_deploys: list[float] = []
        self.next_report: dict[int, float] = {}
        self.next_static: dict[int, float] = {}
        self.next_truth = 0.0
        self._clock_changed = threading.Event()
        self.max_late_s = sc.ais.max_late_s
        self.wind = WindReporter(sc)   # the land unit's weather station: MWV/MWD to the gateway
        self.next_wind = math.inf

    # --- state of the sea ---------------------------------------------------------------
    def _sync_deployments(self, t: float) -> bool:
        """Put the deployments in the water at t; True when that changed."""
        changed = False
        dep = self.scenario.drifters_at(t)  # None before the first one (the clock moved back)
        if dep is not self._drifter_dep:
            self._drifter_dep, self._drifters, self._mmsi = dep, None, {}
            if dep is not None:
                ids, xy0, t0 = self.model.drifter_start(dep.name)
                self._drifters = Drift(self.model, ids, xy0, t0)
                self._mmsi = {d.id: d.mmsi for d in dep.drifters}
                log.info("drifter deployment %s in the water (%d drifters)", dep.name, len(ids))
            changed = True
        live = [d for d in self.scenario.deployments if d.time_s <= t]
        tdep = max(live, key=lambda d: d.time_s) if live else None
        if tdep is not self._target_dep:
            self._target_dep, self._targets = tdep, None
            if tdep is not None:
                ids, xy0, t0 = self.model.target_start(tdep.name)
                self._targets = Drift(self.model, ids, xy0, t0, windage=True)
                log.info("target deployment %s in the water (%d targets)", tdep.name, len(ids))
            changed = True
        return changed

    def truth(self, t: float) -> SeaTruth:
        if self._drifters is not None:
            d_ids, d_xy = self._drifters.ids, self._drifters.at(t)
        else:
            d_ids, d_xy = np.zeros(0, np.int32), np.zeros((0, 2))
        if self._targets is not None:
            t_ids, t_xy = self._targets.ids, self._targets.at(t)
        else:
            t_ids, t_xy = np.zeros(0, np.int32), np.zeros((0, 2))
        return SeaTruth(t, d_ids.astype(np.int32), d_xy, t_ids.astype(np.int32), t_xy,
                        self._target_dep.name if self._target_dep else "")

    # --- AIS ------------------------------------------------------------------------
    def _report(self, drifter_id: int, t: float) -> None:
        drift = self._drifters
        k = int(np.nonzero(drift.ids == drifter_id)[0][0])
        xy = drift.at(t)[k]
        since = t - drift.t0_s
        if self.faults.is_silent(drifter_id, since):
            self.counters["silent"] += 1
            self._record(Outgoing(t, "", "silent", self._mmsi[drifter_id], t))
            return
        u, v = self.model.velocity(xy[0], xy[1], t)
        # a beacon's SOG/COG come from GPS Doppler: the drifter's velocity plus a little noise
        ve = float(u) + float(self.gps_rng.normal(0, 0.01))
        vn = float(v) + float(self.gps_rng.normal(0, 0.01))
        cog, sog = enu_to_course_speed(ve, vn)
        noise = self.gps_rng.normal(0.0, self.gps_noise_m, 2)
        mmsi = self._mmsi[drifter_id]

        def encode_at(dx: float, dy: float) -> list[str]:
            lat, lon = self.scenario.frame.to_latlon(xy[0] + noise[0] + dx, xy[1] + noise[1] + dy)
            return encode_position(mmsi, lat, lon, sog, cog, t, self.msg_type)

        for o in self.injector.report(drifter_id, mmsi, t, encode_at):
            self.counters[f"fate_{o.fate}"] += 1
            if not o.line:
                self._record(o)
                continue
            heapq.heappush(self._outbox, (o.due_s, next(self._seq), o))
        self.counters["reports"] += 1

    def _static(self, drifter_id: int, t: float) -> None:
        if self.faults.is_silent(drifter_id, t - self._drifters.t0_s):
            return
        for s in encode_static(self._mmsi[drifter_id], f"DRIFTER {drifter_id}"):
            heapq.heappush(self._outbox, (t, next(self._seq), Outgoing(t, s, "static", self._mmsi[drifter_id], t)))
            self.counters["fate_static"] += 1

    def _record(self, o: Outgoing) -> None:
        if self.ledger is not None:
            self.ledger.write(json.dumps({"fate": o.fate, "mmsi": o.mmsi, "t_report_s": o.t_report_s,
                                          "due_s": o.due_s, "line": o.line}) + "\n")

    def _send_due(self, now: float) -> None:
        while self._outbox and self._outbox[0][0] <= now:
            _, _, o = heapq.heappop(self._outbox)
            try:
                self.sock.sendto((o.line + "\r\n").encode("ascii"), self.dest)
                self.counters["sentences_sent"] += 1
            except OSError as exc:  # nobody listening yet is not an error on UDP, but a bad route is
                self.counters["send_errors"] += 1
                self.bus.rlog.warning("udp-send", "cannot send AIS to %s: %s", self.dest, exc)
            self._record(o)

    # --- queryable -----------------------------------------------------------------------
    def _on_current_query(self, query) -> None:
        try:
            t = self.clock.now()
            params = str(query.parameters or "")
            for kv in params.split(";"):
                k, _, v = kv.partition("=")
                if k.strip() == "t_s" and v:
                    t = float(v)
            spec = grid_spec(self.scenario.grid)
            if query.payload is not None and len(query.payload.to_bytes()):
                spec = decode(query.payload.to_bytes(), GridSpec)
            xs = spec.x0_m + (np.arange(spec.nx) + 0.5) * spec.cell_m
            ys = spec.y0_m + (np.arange(spec.ny) + 0.5) * spec.cell_m
            X, Y = np.meshgrid(xs, ys)
            u, v = self.model.velocity(X, Y, t)
            msg = FlowField(t, spec, u.astype(np.float32), v.astype(np.float32), status="ok",
                            detail="sea-sim truth current")
            query.reply(self.keys.sim_current, encode(msg))
            self.counters["current_queries"] += 1
        except Exception as exc:  # DecodeError, a bad t_s, ...: answer, count, keep serving
            self.counters["bad_queries"] += 1
            log.warning("bad sim_current query: %s", exc)
            try:
                query.reply_err(f"bad query: {exc}")
            except Exception:
                pass

    def status(self, state: str) -> ServiceStatus:
        t = self.clock.now()
        return ServiceStatus(SERVICE, self.args.instance, t, state, dict(self.counters),
                             {"dest": f"{self.dest[0]}:{self.dest[1]}", "faults": self.faults.__dict__ | {"silent": [list(s) for s in self.faults.silent]},
                              "drifter_deployment": self._drifter_dep.name if self._drifter_dep else "",
                              "target_deployment": self._target_dep.name if self._target_dep else "",
                              "clock": self.clock.to_env()})

    # --- main loop --------------------------------------------------------------------
    def _next_report_times(self, t: float) -> dict[int, float]:
        """Next whole-second report time >= t per drifter (staggered by id)."""
        dep = self._drifter_dep
        out = {}
        for d in dep.drifters:
            offset = float((d.id * 3) % max(1, int(self.interval_s)))
            base = dep.time_s + offset
            k = max(0, math.ceil((t - base) / self.interval_s - 1e-9))
            out[d.id] = base + k * self.interval_s
        return out

    def _reset_schedule(self, t: float) -> None:
        self.next_report = self._next_report_times(t) if self._drifter_dep else {}
        self.next_static = {i: x + self.static_interval_s / 2 for i, x in self.next_report.items()}
        self.next_truth = t  # on change: publish the new truth at once

    def _events(self):
        yield from ((t, 0, 0) for t in self._pending_deploys[:1])
        yield from ((t, 1, i) for i, t in self.next_report.items())
        yield from ((t, 2, i) for i, t in self.next_static.items())
        yield (self.next_truth, 3, 0)
        yield (self.next_wind, 4, 0)

    def _process_due(self, now: float) -> None:
        """Handle every event due by mission time ``now`` in time order (catching up
        when the process fell behind), then send the lines due. Reports more than
        ``max_late_s`` behind (the gateway would call them stale) are skipped, and so are
        truth ticks but the latest: the drift itself is always computed."""
        while not self.stop.is_set():
            t, kind, i = min(self._events())
            if t > now:
                break
            late = now - t > self.max_late_s
            if kind == 0:
                self._pending_deploys.pop(0)
                if self._sync_deployments(t):
                    self._reset_schedule(t)
            elif kind == 1:
                if late:
                    self.counters["reports_skipped_late"] += 1
                else:
                    self._report(i, t)
                self.next_report[i] = t + self.interval_s
            elif kind == 2:
                if not late:
                    self._static(i, t)
                self.next_static[i] = t + self.static_interval_s
            elif kind == 3:
                if not late:
                    self.bus.publish_state(self.keys.sim_truth, self.truth(t))
                    self.counters["truth_published"] += 1
                self.next_truth = t + self.interval_s
            else:
                if not late:
                    for line in self.wind.sentences(t):
                        heapq.heappush(self._outbox, (t, next(self._seq), Outgoing(t, line, "wind", 0, t)))
                    self.counters["wind_reports"] += 1
                self.next_wind = t + self.wind.cfg.interval_s
        self._send_due(now)

    def _on_clock(self, key: str, st: ClockState) -> None:
        if st != self.clock.state:
            self.clock.update(st)
            self._clock_changed.set()

    def _start_at_clock(self) -> None:
        """Catch up the drift since the deployments (seconds of CPU when started hours
        into a mission), then schedule from the clock as it is after that."""
        self._sync_deployments(self.clock.now())
        self.truth(self.clock.now())
        now = self.clock.now()
        self._sync_deployments(now)
        self._pending_deploys = sorted(d.time_s for d in (*self.scenario.drifter_deployments, *self.scenario.deployments)
                                       if d.time_s > now)
        self._reset_schedule(now)
        self.next_wind = float(self.wind.report_times(now, now + self.wind.cfg.interval_s + 1)[0])

    def run(self) -> int:
        self.bus = Bus()
        self.bus.alive(self.keys.alive(SERVICE, self.args.instance))
        qable = self.bus.session.declare_queryable(self.keys.sim_current, self._on_current_query)
        # the supervisor may move the clock (a new ClockState on the bus replaces VALUN_CLOCK's)
        self.bus.subscribe(self.keys.clock, self._on_clock, expect=ClockState, maxsize=16)
        for st in self.bus.get_latest(self.keys.clock, ClockState, timeout_s=0.5):
            self._on_clock(self.keys.clock, st)
        self._clock_changed.clear()
        self._start_at_clock()
        status_key = self.keys.status(SERVICE)
        self.bus.publish_state(status_key, self.status("running"))
        print(f"valun {SERVICE} ready", flush=True)
        next_status = time.monotonic() + self.args.status_interval
        try:
            while not self.stop.is_set():
                t_next = min(self._events())[0]
                if self._outbox:
                    t_next = min(t_next, self._outbox[0][0])
                ahead = t_next - self.clock.now()
                if ahead > 0:
                    # bounded sleep: the status stays periodic and a clock change is seen
                    wait = min(self.clock.wall_delay(ahead), max(0.0, next_status - time.monotonic()), 0.5)
                    if self.stop.wait(wait):
                        break
                if self._clock_changed.is_set():
                    self._clock_changed.clear()
                    self._outbox.clear()  # lines scheduled on the old time line
                    log.info("mission clock changed: %s", self.clock.state)
                    self._start_at_clock()
                self._process_due(self.clock.now())
                if time.monotonic() >= next_status:
                    self.bus.publish_state(status_key, self.status("running"))
                    next_status = time.monotonic() + self.args.status_interval
        finally:
            try:
                self.bus.publish_state(status_key, self.status("stopping"))
            except Exception:
                pass
            try:
                qable.undeclare()
            except Exception:
                pass
            if self.ledger is not None:
                self.ledger.close()
            self.sock.close()
            log.info("stopping: %s", dict(self.counters))
            self.bus.close()
        return 0


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    sim = SeaSim(args)
    stop_on_signals(sim.stop)
    return sim.run()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

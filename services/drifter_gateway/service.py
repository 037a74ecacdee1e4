"""``valun gateway``: the land unit's AIS drifter gateway.

    valun gateway --scenario S --udp HOST:PORT [--tcp HOST:PORT] [--serial DEV[:BAUD]]
                  [--replay FILE [--fast]] --log-dir DIR

Reads NMEA from its sources, appends every raw line to the daily raw log (before
anything else is done with it), decodes and validates it (services.drifter_gateway.core)
and publishes one DrifterFix per accepted report on ``keys.drifter_fix(id)`` (a state
stream: late joiners get each drifter's latest fix), and one WindEstimate per valid MWV/MWD
wind sentence of the land unit's weather station on ``keys.wind("station")``. Its ServiceStatus (counts by
reason, last fix per drifter) goes on ``keys.status("gateway")`` every
``--status-interval`` wall seconds. Each rejection reason is logged once per interval
with the number of lines it hit since. Mission time comes from VALUN_CLOCK (the real
UTC clock otherwise) or a newer ClockState on ``keys.clock``; a fix's time is the
receive time corrected to the report's UTC second (see validate.py). A replay-only
gateway exits when the replay ends.
"""
from __future__ import annotations

import argparse
import logging
import queue
import sys
import threading
import time
from collections import Counter

from shared.bus import Bus
from shared.clock import MissionClock
from shared.keys import Keys
from shared.lifecycle import stop_on_signals
from shared.messages import ClockState, ServiceStatus
from shared.scenario import load_scenario

from services.drifter_gateway.core import GatewayCore, Result
from services.drifter_gateway.rawlog import LogRecord, RawLog
from services.drifter_gateway.sources import (RawLine, ReplaySource, SerialSource, TcpClientSource, UdpSource,
                                              parse_hostport)
from services.drifter_gateway.validate import ValidationConfig

log = logging.getLogger("valun.gateway")
SERVICE = "gateway"


class RejectionLog:
    """Log each rejection reason at most once per interval, with how many it hit."""

    def __init__(self, interval_s: float = 10.0) -> None:
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._since: Counter[str] = Counter()

    def note(self, reason: str, line: str, detail: str) -> None:
        self._since[reason] += 1
        now = time.monotonic()
        if now - self._last.get(reason, -1e18) >= self.interval_s:
            n = self._since.pop(reason)
            self._last[reason] = now
            log.warning("rejected (%s) x%d in the last %.0fs, e.g. %r%s", reason, n, self.interval_s,
                        line[:100], f" ({detail})" if detail else "")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="valun gateway", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--udp", metavar="HOST:PORT", help="listen for NMEA datagrams (default 0.0.0.0:<scenario port> "
                    "when no other source is given)")
    ap.add_argument("--tcp", metavar="HOST:PORT", action="append", default=[], help="AIS receiver to connect to")
    ap.add_argument("--serial", metavar="DEV[:BAUD]", action="append", default=[])
    ap.add_argument("--replay", metavar="FILE", action="append", default=[], help="raw log or NMEA file to replay")
    ap.add_argument("--fast", action="store_true", help="replay as fast as possible (default: original timing)")
    ap.add_argument("--log-dir", default="runs/nmea", help="daily raw NMEA logs go here")
    ap.add_argument("--instance", default="1")
    ap.add_argument("--status-interval", type=float, default=2.0, help="wall seconds between status messages")
    ap.add_argument("--log-interval", type=float, default=10.0, help="wall seconds between logs of one reason")
    ap.add_argument("--stale-s", type=float, help="reject fixes older than this (mission s)")
    ap.add_argument("--margin-m", type=float, help="domain margin (m)")
    ap.add_argument("--fsync-interval", type=float, default=0.2,
                    help="most wall seconds between fsyncs of the raw log (0: every write; it is kill-safe anyway)")
    ap.add_argument("--no-fsync", action="store_true", help="skip fsync of the raw log (kill-safe, not power-safe)")
    return ap


class Gateway:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.scenario = load_scenario(args.scenario)
        self.keys = Keys(self.scenario.name)
        self.clock = MissionClock.from_env()
        cfg = ValidationConfig.from_scenario(self.scenario, stale_s=args.stale_s, margin_m=args.margin_m)
        self.core = GatewayCore(self.scenario, cfg)
        self.rawlog = RawLog(args.log_dir, fsync=not args.no_fsync, fsync_interval_s=args.fsync_interval)
        self.stop = threading.Event()
        self.queue: queue.Queue[list[RawLine]] = queue.Queue()
        self.rejections = RejectionLog(args.log_interval)
        self.bus: Bus | None = None
        self.sources = []
        self.counters: Counter[str] = Counter()

    def log_raw(self, batch: list[RawLine]) -> None:
        """Raw log first (on the source thread): whatever happens next, the line is on disk."""
        try:
            self.rawlog.append([LogRecord(r.t_rx_s, r.wall_s, r.source, r.raw) for r in batch])
        except OSError as exc:
            self.counters["rawlog_errors"] += 1
            log.error("cannot write the raw NMEA log: %s", exc)

    def open_sources(self) -> None:
        a = self.args
        common = (self.queue, self.clock, self.stop, self.log_raw)
        udp = a.udp
        if udp is None and not (a.tcp or a.serial or a.replay):
            udp = f"0.0.0.0:{self.scenario.ais_udp_port}"
        if udp:
            host, port = parse_hostport(udp)
            self.sources.append(UdpSource(host, port, *common))
        for t in a.tcp:
            host, port = parse_hostport(t, "127.0.0.1")
            self.sources.append(TcpClientSource(host, port, *common))
        for s in a.serial:
            dev, _, baud = s.rpartition(":") if ":" in s else (s, "", "")
            self.sources.append(SerialSource(dev, int(baud or 38400), *common))
        for r in a.replay:  # replayed lines are already in a log: not logged again
            self.sources.append(ReplaySource(r, a.fast, *common[:3]))
        for s in self.sources:
            s.start()

    def replay_only_done(self) -> bool:
        reps = [s for s in self.sources if isinstance(s, ReplaySource)]
        return bool(reps) and len(reps) == len(self.sources) and all(s.done.is_set() for s in reps)

    def handle(self, batch: list[RawLine]) -> None:
        for r in batch:
            try:
                res = self.core.process(r.raw, r.t_rx_s, r.wall_s)
            except Exception:  # a bug on one line must not stop the gateway (the line is logged)
                self.counters["internal_errors"] += 1
                log.exception("failed on line %r", r.raw[:100])
                continue
            self.publish(res)

    def publish(self, res: Result) -> None:
        for rej in res.rejections:
            self.rejections.note(rej.reason, rej.line, rej.detail)
        for fix in res.fixes:
            try:
                self.bus.publish_state(self.keys.drifter_fix(fix.drifter_id), fix)
            except Exception as exc:  # the bus going away must not lose the log or the counts
                self.counters["publish_errors"] += 1
                log.error("cannot publish fix: %s", exc)
        for w in res.winds:  # the weather station's wind (MWV/MWD on the same inputs)
            try:
                self.bus.publish_state(self.keys.wind("station"), w)
            except Exception as exc:
                self.counters["publish_errors"] += 1
                log.error("cannot publish wind: %s", exc)

    def status(self, state: str) -> ServiceStatus:
        now = self.clock.now()
        counters = self.core.counters()
        counters.update(self.counters)
        counters["raw_logged"] = self.rawlog.lines
        last = {str(i): {"mmsi": f.mmsi, "t_s": f.t_s, "age_s": round(now - f.t_s, 1), "lat": f.lat, "lon": f.lon,
                         "role": f.role}
                for i, f in sorted(self.core.last_fix.items())}
        sources = {s.source_name: {"lines": s.lines, "errors": s.errors, "connected": s.connected}
                   for s in self.sources}
        return ServiceStatus(SERVICE, self.args.instance, now, state, counters,
                             {"last_fix": last, "sources": sources, "log_dir": str(self.rawlog.dir),
                              "last_wind": ({"t_s": w.t_s, "speed_mps": w.speed_mps, "from_deg": w.from_deg}
                                            if (w := self.core.last_wind) is not None else None)})

    def run(self) -> int:
        self.bus = Bus()
        self.bus.alive(self.keys.alive(SERVICE, self.args.instance))
        # the supervisor may move the clock (a new ClockState on the bus replaces VALUN_CLOCK's)
        self.bus.subscribe(self.keys.clock, lambda k, st: self.clock.update(st), expect=ClockState, maxsize=16)
        for st in self.bus.get_latest(self.keys.clock, ClockState, timeout_s=0.5):
            self.clock.update(st)
        self.open_sources()
        status_key = self.keys.status(SERVICE)
        self.bus.publish_state(status_key, self.status("running"))
        print(f"valun {SERVICE} ready", flush=True)
        next_status = time.monotonic() + self.args.status_interval
        try:
            while not self.stop.is_set():
                try:
                    batch = self.queue.get(timeout=0.1)
                except queue.Empty:
                    batch = None
                if batch:
                    self.handle(batch)
                self.rawlog.sync_if_due()
                if time.monotonic() >= next_status:
                    self.publish(self.core.flush(self.clock.now()))
                    self.bus.publish_state(status_key, self.status("running"))
                    next_status = time.monotonic() + self.args.status_interval
                if batch is None and self.replay_only_done() and self.queue.empty():
                    break
        finally:
            self.stop.set()
            for s in self.sources:
                s.join(timeout=2.0)
            while True:  # drain what the sources had received
                try:
                    self.handle(self.queue.get_nowait())
                except queue.Empty:
                    break
            self.rawlog.close()
            try:
                self.bus.publish_state(status_key, self.status("stopping"))
            except Exception:
                pass
            log.info("stopping: %s", self.core.counters())
            self.bus.close()
        return 0


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    gw = Gateway(args)
    stop_on_signals(gw.stop)
    return gw.run()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

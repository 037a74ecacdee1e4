"""``valun gcs``: the ground control station service (Zenoh adapter around Station).

Subscribes: FlowField (keys.flow_field, plus its latest value at start), UavTelemetry
(keys.uav_telemetry('*')), ImageCapture (keys.uav_capture('*')), OperatorAction
(keys.operator_action('gcs')), WindEstimate (keys.wind('*'), plus their latest values at
start: the leeway, see LeewayFromWind) and the liveliness of the UAV agents
(keys.alive('uav-agent', id)). Publishes every control step (scenario.hedac.control_dt_s
of mission time) one UavCommand per active UAV on keys.uav_command(id), FieldSnapshot on
keys.field_snapshot (publish_state, at most ``--snapshot-hz`` per wall second),
ServiceStatus on keys.status('gcs'), ActionAck on keys.action_ack.

Handlers only queue messages; the control loop (main thread) applies them, so the state
has a single writer. State dir: a checkpoint at every flow update and every
``--checkpoint-every`` steps (its parts taken in the loop, written on a background
thread: services.gcs.checkpoint.CheckpointWriter; on exit in the loop); every capture and flow field is journalled before it is
applied. On start the checkpoint is restored and the journalled captures and flows it had
not taken are given to the station again (each at its own mission time).
"""
from __future__ import annotations

import argparse
import logging
import math
import queue
import signal
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from services.gcs.checkpoint import CaptureJournal, CheckpointWriter, FlowJournal, LeewayJournal, resume
from services.gcs.inputs import InputRecorder, control_step
from services.gcs.station import Station, StationConfig
from shared.bus import Bus
from shared.clock import MissionClock
from shared.keys import Keys
from services.detector.recall import sensing_recall
from shared.leeway import LeewayFromWind
from shared.messages import (ActionAck, ClockState, FlowField, ImageCapture, OperatorAction, ServiceStatus,
                             UavTelemetry, WindEstimate)
from shared.scenario import load_scenario

log = logging.getLogger("valun.gcs")

#: a control step this long (wall ms) is logged with the lattice steps it advanced and replayed
SLOW_STEP_MS = 1000.0


def parse_leeway(text: str) -> tuple[float, float] | None:
    """'wind' (the declared category's leeway in the wind estimates on the bus): None;
    'none': no leeway; 'E,N': a fixed leeway the operator knows, m/s (no added spread)."""
    if text == "wind":
        return None
    if text == "none":
        return (0.0, 0.0)
    e, n = (float(v) for v in text.split(","))
    return (e, n)


class GcsService:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.scenario = load_scenario(args.scenario)
        self.keys = Keys(self.scenario.name)
        fixed = parse_leeway(args.leeway)
        self.recall = sensing_recall(self.scenario, args.mission_id, args.image_width_px, args.recall)
        log.info("sensing recall r = %.3f (%s)", self.recall.r, self.recall.source)
        self.station = Station(self.scenario, StationConfig(args.mission_id, args.strategy, fixed or (0.0, 0.0),
                                                            sensing_model=args.sensing, recall=self.recall.r,
                                                            return_failed_cameras=not args.keep_failed_cameras))
        self.mission = self.station.mission
        # the leeway from the wind estimates on the bus (unless the operator fixed it)
        self.leeway = None if fixed is not None else LeewayFromWind(self.scenario, self.mission,
                                                                     args.category or self.scenario.search.category)
        self.clock = MissionClock.from_env(default_mission_s=self.mission.start_s)
        self.step_ms: deque[float] = deque(maxlen=5000)
        self.drift_step_ms: deque[float] = deque(maxlen=5000)   # the steps before the search
        self.capture_latency_s: deque[float] = deque(maxlen=5000)
        self.state_dir = Path(args.state_dir)
        self.ckpt = CheckpointWriter(self.state_dir)
        self.inbox: queue.Queue = queue.Queue()
        self.stop = threading.Event()
        self.instance = str(args.mission_id)
        self.dt = self.station.guidance.control_dt_s
        # every input in the order applied, and each control step (services.gcs.inputs.InputRecorder)
        self.recorder = InputRecorder(Path(args.record_inputs)) if getattr(args, "record_inputs", None) else None

    # --- handlers (worker threads): queue only -------------------------------------------
    def _queue(self, kind: str):
        def handler(key: str, msg) -> None:
            self.inbox.put((kind, key, msg))
        return handler

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            uid = int(key.rsplit("/", 1)[-1])
        except ValueError:
            return
        self.inbox.put(("alive", key, (uid, alive)))

    # --- the loop --------------------------------------------------------------------------
    def restore(self) -> None:
        resume(self.station, self.state_dir)

    def checkpoint(self, wait: bool = False) -> None:
        """Take the checkpoint's parts now (in the loop) and write them on the writer's
        thread (``wait``: here, after any write in progress; on exit)."""
        self.ckpt.submit(self.station.checkpoint_parts(), wait=wait)
        c = self.station.counters
        c["checkpoints"], c["checkpoint_errors"] = self.ckpt.written, self.ckpt.errors
        c["checkpoints_superseded"] = self.ckpt.superseded

    def drain(self, bus: Bus, journal: CaptureJournal, flow_journal: FlowJournal) -> bool:
        """Apply everything queued; True when a new flow was taken (checkpoint due)."""
        st = self.station
        new_flow = False
        while True:
            try:
                kind, key, msg = self.inbox.get_nowait()
            except queue.Empty:
                return new_flow
            if self.recorder is not None and kind != "clock":
                self.recorder.append(kind, self.clock.now(), msg)
            try:
                if kind == "flow":
                    if st.flow_identity(msg) not in st.flows_seen:
                        flow_journal.append(msg)
                    # in force from its own t_valid_s: the station replays m since then
                    new_flow = st.on_flow(msg) or new_flow
                elif kind == "telemetry":
                    st.on_telemetry(msg)
                elif kind == "capture":
                    fresh = msg.capture_id not in st.applied
                    if fresh:
                        journal.append(msg)
                    if st.on_capture(msg) and fresh and not msg.late:
                        # capture event -> applied to m, in mission seconds (wall = / scale)
                        self.capture_latency_s.append(self.clock.now() - msg.t_s)
                elif kind == "alive":
                    st.on_alive(*msg)
                elif kind == "wind":
                    if self.leeway is None or not self.leeway.add(msg):
                        st.counters["wind_ignored"] += 1
                    else:
                        st.counters["wind_estimates"] += 1
                elif kind == "action" and msg.action == "set_leeway_category":
                    bus.publish(self.keys.action_ack, self.set_category(msg))
                elif kind == "action":
                    ack = st.on_action(msg, self.clock.now())
                    bus.publish(self.keys.action_ack, ack)
                elif kind == "clock":
                    self.clock.update(msg)
            except Exception:  # a bad message must not stop the station
                st.counters["handler_errors"] += 1
                log.exception("failed to apply %s from %s", kind, key)

    def set_category(self, msg: OperatorAction) -> ActionAck:
        """Operator action ``set_leeway_category`` (target: a shared.leeway category name)."""
        if self.leeway is None:
            return ActionAck(msg.action_id, False, "gcs", "the leeway is fixed (--leeway)", self.clock.now())
        try:
            self.leeway.set_category(msg.target)
        except ValueError as exc:
            return ActionAck(msg.action_id, False, "gcs", str(exc)[:200], self.clock.now())
        log.info("operator %s: search object category %s", msg.operator or "?", msg.target)
        return ActionAck(msg.action_id, True, "gcs", f"category {msg.target}", self.clock.now())

    def status(self, state: str) -> ServiceStatus:
        st = self.station
        counters = dict(st.counters)
        counters.update({f"bus_{k}": v for k, v in self.bus.counters.items()})
        return ServiceStatus("gcs", self.instance, self.clock.now(), state, counters,
                             {"eta": st.field.eta, "mass_out": st.field.mass_out, "D_m2s": st.field.D_m2s,
                              "flow": st.flow_detail, "paused": st.paused, "lost": sorted(st.lost),
                              "uavs": {str(k): u.mode for k, u in st.uavs.items()},
                              "step_ms": round(self.last_step_ms, 2), "recall": self.recall.r,
                              "recall_source": self.recall.source, **self.leeway_detail(), **self.timing()})

    def leeway_detail(self) -> dict:
        if self.leeway is None:
            return {"leeway": "fixed by --leeway"}
        est = self.leeway.last
        out = {"leeway_category": self.leeway.category, "wind_source": self.leeway.source_in_use,
               "leeway": est.detail if est is not None else "no wind estimate yet"}
        if est is not None:
            out.update(leeway_east_mps=est.east_mps, leeway_north_mps=est.north_mps, leeway_D_add_m2s=est.D_add_m2s)
        return out

    def timing(self) -> dict:
        """Control-step time (wall ms; in the search, and ``drift_*`` before it) and
        capture-to-m latency (mission s) over the recent window, for `valun bench mission`."""
        out = {}
        if self.step_ms:
            a = np.asarray(self.step_ms)
            out.update(step_ms_median=round(float(np.median(a)), 2), step_ms_p90=round(float(np.percentile(a, 90)), 2),
                       steps_measured=int(a.size))
        if self.drift_step_ms:
            a = np.asarray(self.drift_step_ms)
            out.update(drift_step_ms_median=round(float(np.median(a)), 2),
                       drift_step_ms_max=round(float(a.max()), 2), drift_steps_measured=int(a.size))
        if self.capture_latency_s:
            a = np.asarray(self.capture_latency_s)
            out.update(capture_latency_mission_s_median=round(float(np.median(a)), 3),
                       capture_latency_wall_s_median=round(float(np.median(a)) / max(self.clock.scale, 1e-9), 3))
        return out

    def run(self) -> int:
        self.restore()
        self.bus = bus = Bus()
        k = self.keys
        journal, flow_journal = CaptureJournal(self.state_dir), FlowJournal(self.state_dir)
        leeway_journal = LeewayJournal(self.state_dir)
        bus.subscribe(k.flow_field, self._queue("flow"), expect=FlowField, maxsize=16)
        bus.subscribe(k.uav_telemetry("*"), self._queue("telemetry"), expect=UavTelemetry)
        bus.subscribe(k.uav_capture("*"), self._queue("capture"), expect=ImageCapture)
        bus.subscribe(k.operator_action("gcs"), self._queue("action"), expect=OperatorAction)
        bus.subscribe(k.clock, self._queue("clock"), expect=ClockState, maxsize=16)
        bus.subscribe(k.wind("*"), self._queue("wind"), expect=WindEstimate, maxsize=64)
        bus.watch_alive(k.alive("uav-agent", "*"), self._on_alive)
        bus.alive(k.alive("gcs", self.instance))
        for msg in bus.get_latest(k.flow_field, FlowField, timeout_s=1.0):
            self.inbox.put(("flow", k.flow_field, msg))
        for msg in bus.get_latest(k.wind("*"), WindEstimate, timeout_s=1.0):
            self.inbox.put(("wind", k.wind(msg.source), msg))
        self.last_step_ms = 0.0
        bus.publish_state(k.status("gcs"), self.status("starting"))
        print("valun gcs ready", flush=True)
        next_t = max(self.clock.now(), self.station.field.t_s)
        last_snap = last_status = -math.inf
        steps = 0
        try:
            while not self.stop.is_set():
                if not self.clock.sleep_until(next_t, self.stop):
                    break
                now = self.clock.now()
                t0 = time.perf_counter()
                new_flow = self.drain(bus, journal, flow_journal)
                if self.recorder is not None:
                    self.recorder.append("step", now, None)
                if self.leeway is not None:
                    try:
                        if self.leeway.step(self.station, now):
                            leeway_journal.append(*self.leeway.last_given)
                    except Exception:  # a bad estimate must not stop the station
                        self.station.counters["leeway_errors"] += 1
                        log.exception("leeway update failed")
                tl = self.station.timeline
                k_before, replayed_before = tl.k, self.station.counters["replayed_steps"]
                try:
                    cmds = control_step(self.station, now, self.leeway)   # the one rule (services.gcs.inputs)
                except Exception:  # keep the station up; the next step tries again
                    self.station.counters["step_errors"] += 1
                    log.exception("control step failed")
                    cmds = []
                for c in cmds:
                    bus.publish(k.uav_command(c.uav_id), c)
                self.last_step_ms = (time.perf_counter() - t0) * 1e3
                if self.last_step_ms >= SLOW_STEP_MS:   # where the time went (docs/scenarios.md)
                    log.info("slow control step at %s: %.2f s wall, %d lattice steps advanced, %d replayed "
                             "(replays %d so far)", self.scenario.unix_to_clock(now), self.last_step_ms / 1e3,
                             tl.k - k_before, self.station.counters["replayed_steps"] - replayed_before,
                             self.station.counters["replays"])
                if now >= self.mission.start_s:
                    self.step_ms.append(self.last_step_ms)
                else:
                    self.drift_step_ms.append(self.last_step_ms)
                steps += 1
                wall = time.monotonic()
                if wall - last_snap >= 1.0 / self.args.snapshot_hz:
                    bus.publish_state(k.field_snapshot, self.station.snapshot(now))
                    last_snap = wall
                if new_flow or steps % self.args.checkpoint_every == 0:
                    self.checkpoint()
                if wall - last_status >= self.args.status_interval:
                    bus.publish_state(k.status("gcs"), self.status("running"))
                    last_status = wall
                # fixed cadence in mission time; when behind, skip to now rather than burst
                next_t = max(next_t + self.dt, self.clock.now())
        finally:
            self.drain(bus, journal, flow_journal)
            self.checkpoint(wait=True)
            try:
                bus.publish_state(k.status("gcs"), self.status("stopping"))
            except Exception:
                pass
            journal.close()
            flow_journal.close()
            leeway_journal.close()
            bus.close()
        return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="valun gcs", description="ground control station: m field, sensing, HEDAC")
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--mission-id", type=int, default=1)
    ap.add_argument("--strategy", choices=("hedac", "lawnmower", "expanding_square"), default="hedac")
    ap.add_argument("--state-dir", default="state/gcs")
    ap.add_argument("--checkpoint-every", type=int, default=20, help="control steps between checkpoints")
    ap.add_argument("--snapshot-hz", type=float, default=1.0)
    ap.add_argument("--status-interval", type=float, default=2.0, help="wall seconds between statuses")
    ap.add_argument("--record-inputs", default=None,
                    help="write every input the station is given, in order, with each control step (JSON lines; "
                         "valun simulate's replay gives the same commands)")
    ap.add_argument("--leeway", default="wind",
                    help="wind: the search object's leeway in the wind estimates on the bus (default) | none | "
                         "E,N: a fixed leeway in m/s")
    ap.add_argument("--category", default=None,
                    help="leeway category of the search object (default [search] category; shared.leeway)")
    ap.add_argument("--keep-failed-cameras", action="store_true",
                    help="HEDAC: a UAV whose camera fails (under half of its last 20 captures) keeps searching "
                         "instead of being sent home")
    ap.add_argument("--recall", type=float, default=None,
                    help="the sensing model's recall r, overriding the measured one (real imagery)")
    ap.add_argument("--image-width-px", type=int, default=None,
                    help="width of the images the detector gets, to choose r (default [detector] image_w_px)")
    ap.add_argument("--sensing", choices=("per_image", "per_pass"), default=None)
    args = ap.parse_args(argv)
    args.snapshot_hz = min(max(args.snapshot_hz, 0.01), 1.0)
    args.checkpoint_every = max(1, args.checkpoint_every)
    try:
        svc = GcsService(args)
    except (ValueError, KeyError, FileNotFoundError) as exc:  # ConfigError is a ValueError
        print(f"valun gcs: {exc}", file=sys.stderr)
        return 2

    def on_signal(signum, frame) -> None:
        svc.stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    return svc.run()


if __name__ == "__main__":
    sys.exit(main())

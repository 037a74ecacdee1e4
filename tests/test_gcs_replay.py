"""One code path: a live `valun gcs` (real process, real Zenoh router) records the inputs it
applied, in order; `valun simulate`'s path (services.gcs.inputs.replay on a fresh Station
and leeway updater) given that recording issues the very commands the live GCS published."""
from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from services.gcs.inputs import read_inputs, replay
from services.gcs.station import Station, StationConfig
from shared.camera import nadir_quaternion
from shared.clock import MissionClock
from shared.keys import Keys
from shared.leeway import LeewayFromWind
from shared.messages import FlowField, GridSpec, ImageCapture, UavCommand, UavTelemetry, WindEstimate
from conftest import wait_for

pytestmark = [pytest.mark.integration, pytest.mark.slow]

SCALE = 10.0


def wait(cond, timeout_s: float = 60.0):
    return wait_for(cond, timeout_s)


class Uavs(threading.Thread):
    """Two UAVs flying straight legs near the datum, telemetry at 10 Hz wall, an image
    every 3 mission seconds (UAV 2's every other one failing)."""

    def __init__(self, bus, scenario, clock, start_xy):
        super().__init__(daemon=True)
        self.bus, self.sc, self.clock = bus, scenario, clock
        self.k = Keys(scenario.name)
        self.xy = {u: np.array(p, float) for u, p in start_xy.items()}
        self.heading = {1: 80.0, 2: 260.0}
        self.stop = threading.Event()
        self.n_images = {1: 0, 2: 0}

    def run(self):
        seq = 0
        t_last = self.clock.now()
        t_img = t_last
        while not self.stop.wait(0.1):
            now = self.clock.now()
            seq += 1
            for uid, xy in self.xy.items():
                th = math.radians(self.heading[uid])
                xy += 8.0 * (now - t_last) * np.array([math.sin(th), math.cos(th)])
                lat, lon = self.sc.frame.to_latlon(*xy)
                self.bus.publish(self.k.uav_telemetry(uid),
                                 UavTelemetry(uid, now, lat, lon, 75.0, self.heading[uid], 8.0, 0.8, 1200.0,
                                              "GUIDED", True, state="SEARCH", seq=seq))
            if now - t_img >= 3.0:
                t_img = now
                for uid, xy in self.xy.items():
                    self.n_images[uid] += 1
                    n = self.n_images[uid]
                    lat, lon = self.sc.frame.to_latlon(*xy)
                    ok = uid == 1 or n % 2 == 0
                    self.bus.publish(self.k.uav_capture(uid),
                                     ImageCapture(uid, f"{uid}-{n}", n, now, lat, lon, 75.0,
                                                  nadir_quaternion(self.heading[uid]), self.heading[uid], ok))
            t_last = now


def test_live_gcs_commands_equal_the_replay_of_its_inputs(services, bus, scenario, tmp_path):
    k = Keys(scenario.name)
    mis = scenario.mission(1)
    dep = scenario.deployment(mis.deployment)
    clock = MissionClock(mis.start_s, SCALE)
    env = {"VALUN_CLOCK": clock.to_env()}
    rec = tmp_path / "inputs.jsonl"
    live: list[UavCommand] = []
    bus.subscribe(k.uav_command("*"), lambda key, m: live.append(m), expect=UavCommand)
    g = scenario.flow_grid
    bus.publish_state(k.flow_field, FlowField(mis.start_s - 600, GridSpec(g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny),
                                              np.full(g.shape, 0.04, np.float32), np.full(g.shape, -0.02, np.float32),
                                              D_m2s=0.8, window=5))
    bus.publish_state(k.wind("station"), WindEstimate(mis.start_s - 60, "station", 3.6, 34.0))
    gcs = services.start("gcs", "--scenario", "valun_bay", "--mission-id", "1", "--strategy", "hedac",
                         "--state-dir", str(tmp_path / "state"), "--record-inputs", str(rec), env=env)
    gcs.wait_for("valun gcs ready", 120)
    cx, cy = scenario.frame.to_enu(dep.center.lat, dep.center.lon)
    bus.alive(k.alive("uav-agent", "1"))
    bus.alive(k.alive("uav-agent", "2"))
    uavs = Uavs(bus, scenario, clock, {1: (cx - 400.0, cy - 100.0), 2: (cx + 400.0, cy + 100.0)})
    uavs.start()
    try:
        wait(lambda: sum(c.uav_id == 1 for c in live) >= 25 and sum(c.uav_id == 2 for c in live) >= 25)
        # a second flow, fitted for a time already past (the station replays m since then)
        bus.publish_state(k.flow_field, FlowField(clock.now() - 30, GridSpec(g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny),
                                                  np.full(g.shape, -0.03, np.float32), np.zeros(g.shape, np.float32),
                                                  D_m2s=1.2, window=6))
        n = len(live)
        wait(lambda: len(live) >= n + 20)
    finally:
        uavs.stop.set()
        uavs.join(2)
    assert gcs.stop() == 0
    time.sleep(0.3)

    events = read_inputs(rec)
    kinds = {e[0] for e in events}
    assert {"flow", "wind", "telemetry", "capture", "step", "alive"} <= kinds
    st = Station(scenario, StationConfig(1, "hedac", (0.0, 0.0)))
    lw = LeewayFromWind(scenario, mis, scenario.search.category)
    again = {c.seq: c for c in replay(st, events, lw)}
    assert st.counters["flows"] == 2 and st.counters["captures_applied"] > 10 and st.counters["leeways"] >= 1
    got = [c for c in live if c.seq in again]
    assert len(got) >= 40 and len(got) >= 0.9 * len(live)
    for c in got:
        r = again[c.seq]
        assert (r.uav_id, r.action, r.t_s) == (c.uav_id, c.action, c.t_s)
        assert r.course_deg == c.course_deg and r.speed_mps == c.speed_mps
        assert r.waypoint_lat == c.waypoint_lat and r.waypoint_lon == c.waypoint_lon

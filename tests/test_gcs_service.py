"""`valun gcs` over a real Zenoh router: telemetry/captures/flow in, commands and snapshots out,
operator actions, a lost UAV, checkpoint and restart."""
from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from shared.camera import nadir_quaternion
from shared.clock import MissionClock
from shared.keys import Keys
from shared.messages import (ActionAck, FieldSnapshot, FlowField, GridSpec, ImageCapture, OperatorAction,
                             ServiceStatus, UavCommand, UavTelemetry)
from shared.scenario import load_scenario
from conftest import wait_for

pytestmark = pytest.mark.integration

SCALE = 10.0


@pytest.fixture(scope="module")
def scenario():
    return load_scenario()


def wait(cond, timeout_s: float = 20.0):
    return wait_for(cond, timeout_s)


class Telemetry(threading.Thread):
    """Publishes telemetry of UAVs 1 and 2 hovering by the deployment area."""

    def __init__(self, bus, scenario, clock, positions):
        super().__init__(daemon=True)
        self.bus, self.sc, self.clock, self.positions = bus, scenario, clock, positions
        self.stop = threading.Event()
        self.keys = Keys(scenario.name)

    def run(self):
        seq = 0
        while not self.stop.wait(0.1):
            seq += 1
            for uid, (x, y) in list(self.positions.items()):
                lat, lon = self.sc.frame.to_latlon(x, y)
                self.bus.publish(self.keys.uav_telemetry(uid),
                                 UavTelemetry(uid, self.clock.now(), lat, lon, 75.0, 90.0, 8.0, 0.8, 1200.0,
                                              "GUIDED", True, seq=seq))


def test_gcs_service_end_to_end(services, bus, scenario, tmp_path):
    k = Keys(scenario.name)
    mis = scenario.mission(1)
    dep = scenario.deployment(mis.deployment)
    clock = MissionClock(mis.start_s, SCALE)
    env = {"VALUN_CLOCK": clock.to_env()}
    state = tmp_path / "gcs-state"
    cmds: dict[int, list[UavCommand]] = {1: [], 2: []}
    acks: list[ActionAck] = []
    statuses: list[ServiceStatus] = []
    bus.subscribe(k.uav_command("*"), lambda key, m: cmds[m.uav_id].append(m), expect=UavCommand)
    bus.subscribe(k.action_ack, lambda key, m: acks.append(m), expect=ActionAck)
    bus.subscribe(k.status("gcs"), lambda key, m: statuses.append(m), expect=ServiceStatus)

    # the flow-fit's field is there before the GCS starts: it must pick the latest up
    g = scenario.flow_grid
    flow = FlowField(mis.start_s - 600, GridSpec(g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny),
                     np.full(g.shape, 0.04, np.float32), np.zeros(g.shape, np.float32), D_m2s=0.8)
    bus.publish_state(k.flow_field, flow)

    args = ["gcs", "--scenario", "valun_bay", "--mission-id", "1", "--strategy", "hedac",
            "--state-dir", str(state), "--checkpoint-every", "5"]
    gcs = services.start(*args, env=env)
    gcs.wait_for("valun gcs ready", 60)

    cx, cy = scenario.frame.to_enu(dep.center.lat, dep.center.lon)
    agent1 = bus.alive(k.alive("uav-agent", "1"))
    bus.alive(k.alive("uav-agent", "2"))
    positions = {1: (cx - 300.0, cy), 2: (cx + 300.0, cy)}
    tele = Telemetry(bus, scenario, clock, positions)
    tele.start()
    try:
        wait(lambda: len(cmds[1]) >= 3 and len(cmds[2]) >= 3)
        c = cmds[1][-1]
        assert c.action == "search" and c.speed_mps == 8.0 and c.altitude_m == 75.0
        assert np.isfinite(c.waypoint_lat) and np.isfinite(c.waypoint_lon)
        # one command per control step (3 s mission = 0.3 s wall at x10)
        seqs = [m.seq for m in cmds[1]]
        assert seqs == sorted(seqs)

        snaps = wait(lambda: bus.get_latest(k.field_snapshot, FieldSnapshot))
        assert snaps[0].eta == pytest.approx(0.0, abs=1e-9)
        assert snaps[0].m.sum() == pytest.approx(1.0 - snaps[0].mass_out, abs=1e-4)

        # a capture over the m centroid
        lat, lon = scenario.frame.to_latlon(cx + 0.04 * 4500, cy)
        cap = ImageCapture(1, "1-1", 1, clock.now(), lat, lon, 75.0, nadir_quaternion(90.0), 90.0, True)
        bus.publish(k.uav_capture(1), cap)
        bus.publish(k.uav_capture(1), cap)          # a duplicate changes nothing
        bus.publish(k.uav_capture(1), ImageCapture(1, "1-2", 2, clock.now(), lat, lon, 75.0,
                                                   nadir_quaternion(90.0), 90.0, False))  # failed: no change
        bus.put_raw(k.uav_capture(1), b"\x00not msgpack")
        # the capture is counted on receipt and enters m at its lattice step (the next one when
        # it is stamped after the head): under load a snapshot can fall in between
        snap = wait(lambda: [s for s in bus.get_latest(k.field_snapshot, FieldSnapshot)
                             if s.captures_applied == 1 and s.eta > 0.01])[0]
        assert snap.eta > 0.01
        eta1 = snap.eta

        # operator: send UAV 2 home
        bus.publish(k.operator_action("gcs"), OperatorAction("op-1", "send_home", "2", clock.now(), "test"))
        wait(lambda: acks)
        assert acks[0].ok and acks[0].action_id == "op-1"
        wait(lambda: cmds[2] and cmds[2][-1].action == "return")

        # UAV 1's agent disappears: no more commands for it, UAV 2 still served
        agent1.undeclare()
        positions.pop(1)
        time.sleep(0.5)
        n1 = len(cmds[1])
        n2 = len(cmds[2])
        time.sleep(1.0)
        assert len(cmds[1]) <= n1 + 1
        assert len(cmds[2]) > n2 + 1
        st = wait(lambda: [s for s in statuses if s.counters.get("uav_lost", 0) >= 1])[-1]
        assert st.counters["captures_applied"] == 1
        assert st.counters["bus_decode_errors"] >= 1
        assert st.detail["uavs"]["1"] == "lost"
        assert st.detail["flow"].startswith("ok") and st.counters["flows"] == 1   # the latest, fetched at start
        assert st.detail["D_m2s"] >= 0.8
    finally:
        tele.stop.set()
        tele.join(2)

    # stop (SIGTERM checkpoints), restart from the state dir
    assert gcs.stop() == 0
    assert (state / "gcs-checkpoint.npz").exists()
    meta = json.loads(str(np.load(state / "gcs-checkpoint.npz")["meta"]))
    assert "1-1" in meta["applied"]
    gcs2 = services.start(*args, env=env)
    gcs2.wait_for("valun gcs ready", 60)
    snap = wait(lambda: [s for s in bus.get_latest(k.field_snapshot, FieldSnapshot) if s.t_s > cap.t_s])[0]
    assert snap.captures_applied == 1
    assert snap.eta == pytest.approx(eta1, rel=0.05)
    # the same capture delivered again (an agent's journal replay) is not applied twice
    bus.publish(k.uav_capture(1), cap)
    time.sleep(1.0)
    snap = bus.get_latest(k.field_snapshot, FieldSnapshot)[0]
    assert snap.captures_applied == 1
    assert gcs2.stop() == 0

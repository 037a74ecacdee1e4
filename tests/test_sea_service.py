"""``valun sea-sim`` as a real process: started late in the mission it advects from the
deployment times, publishes SeaTruth every 10 mission seconds and on a deployment change,
sends AIS on time, and stops cleanly on SIGTERM."""
import socket
import threading
import time

import numpy as np
import pytest
from pyais import decode

from conftest import free_port
from shared.clock import MissionClock
from shared.keys import Keys
from shared.messages import SeaTruth, ServiceStatus
from shared.scenario import load_scenario
from simulators.sea.truth import SeaTruthModel

pytestmark = pytest.mark.integration

SCENARIO = load_scenario("valun_bay")
KEYS = Keys(SCENARIO.name)


def test_truth_stream_across_a_redeployment(services, bus):
    t_b = next(d.time_s for d in SCENARIO.drifter_deployments if d.name == "B")
    clock = MissionClock(t_b - 900.0, 100.0)  # start-up (seconds on a loaded machine) is minutes at 100x
    services.env["VALUN_CLOCK"] = clock.to_env()
    truth, lock = [], threading.Lock()
    bus.subscribe(KEYS.sim_truth, lambda k, m: (lock.acquire(), truth.append(m), lock.release()), SeaTruth)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", free_port(socket.SOCK_DGRAM)))
    rx.settimeout(0.2)
    time.sleep(0.3)
    sim = services.start("sea-sim", "--ais-udp", f"127.0.0.1:{rx.getsockname()[1]}", "--status-interval", "0.3")
    sim.wait_for("valun sea-sim ready", 60)
    lines, t_end = [], time.time() + 15.0
    while time.time() < t_end and clock.now() < t_b + 60.0:
        try:
            data = rx.recv(4096)
        except socket.timeout:
            continue
        lines.append((clock.now(), data.decode().strip()))
    (status,) = bus.get_latest(KEYS.status("sea-sim"), ServiceStatus)
    assert sim.stop() == 0
    with lock:
        msgs = sorted(truth, key=lambda m: m.t_s)
    assert len(msgs) >= 10
    ts = np.array([m.t_s for m in msgs])
    gaps = np.diff(ts)
    # every 10 s of mission time; a loaded machine may stall the sim past max_late_s (30 s)
    assert np.all(gaps > 0) and np.mean(gaps <= 10.0 + 1e-6) > 0.9 and gaps.max() <= 60.0
    assert any(m.t_s == t_b for m in msgs)  # published on the change
    model = SeaTruthModel(SCENARIO)
    first, last = msgs[0], msgs[-1]
    assert first.t_s < t_b <= last.t_s
    for m, dep in ((first, "A"), (last, "B")):
        ids, xy = model.drifter_positions(dep, m.t_s)
        assert list(m.drifter_ids) == list(ids)
        np.testing.assert_allclose(m.drifter_xy_m, xy, atol=0.05)  # the sim steps in smaller pieces
    tids, txy = model.target_tracks("A", [first.t_s, last.t_s])  # deployment B of targets is at 14:17
    for m, xy in zip((first, last), txy):
        assert m.target_deployment == "A" and list(m.target_ids) == list(tids)
        np.testing.assert_allclose(m.target_xy_m, xy, atol=0.05)
    # AIS: position reports, sent at their mission time (UTC second on the air)
    reports = [(t_rx, decode(s)) for t_rx, s in lines if s.startswith("!AIVDM")]
    pos = [(t_rx, m) for t_rx, m in reports if m.msg_type == 18]
    assert len({m.mmsi for _, m in pos}) == 12
    for t_rx, m in pos:
        age = (int(t_rx) - m.second) % 60
        assert age <= 20, age  # 20 mission s = 0.2 s wall at 100x
    assert status.counters["reports"] > 0 and status.counters["truth_published"] >= 10


def test_follows_a_clock_change_on_the_bus(services, bus):
    """The supervisor may move the mission clock (ClockState on keys.clock): the sim
    jumps with it, deployments and all."""
    from shared.messages import ClockState

    t_a = SCENARIO.drifter_deployments[0].time_s
    t_b = next(d.time_s for d in SCENARIO.drifter_deployments if d.name == "B")
    services.env["VALUN_CLOCK"] = MissionClock(t_a, 60.0).to_env()
    truth, lock = [], threading.Lock()
    bus.subscribe(KEYS.sim_truth, lambda k, m: (lock.acquire(), truth.append(m), lock.release()), SeaTruth)
    sim = services.start("sea-sim", "--ais-udp", f"127.0.0.1:{free_port(socket.SOCK_DGRAM)}")
    sim.wait_for("valun sea-sim ready", 60)
    time.sleep(0.5)
    jump = ClockState(time.time(), t_b + 100.0, 60.0)
    bus.publish(KEYS.clock, jump)
    t_end = time.time() + 15
    while time.time() < t_end:
        with lock:
            late = [m for m in truth if m.t_s >= t_b + 100.0]
        if len(late) >= 3:
            break
        time.sleep(0.1)
    assert sim.stop() == 0
    assert len(late) >= 3, [m.t_s for m in truth][-5:]
    with lock:
        early = [m for m in truth if m.t_s < t_a + 3600]
    assert early and all(m.t_s < t_b for m in early)
    m = late[0]
    ids, xy = SeaTruthModel(SCENARIO).drifter_positions("B", m.t_s)
    np.testing.assert_allclose(m.drifter_xy_m, xy, atol=0.05)
    assert "mission clock changed" in sim.log_path.read_text()

"""Link loss between the GCS and one UAV for 60 s of mission time, the whole mission as
real processes: the UAV's agent and simulator run in their own network namespace (the
UAV's end of the radio link, MAVLink on the namespace's loopback), joined to the
machine's namespace (router, GCS, everything else) by a veth pair whose end goes down.

The UAV keeps to its failsafe (GCS lost: hold, no commands followed), every capture
reaches the GCS after the link returns (the agent's journal re-delivers what the GCS may
have missed, the GCS de-duplicates by capture_id), and none is applied twice.
"""
import os
import socket
import subprocess

import numpy as np
import pytest

from services.gcs.checkpoint import CaptureJournal
from services.mission.mission import run_mission
from shared.scenario import load_scenario
from tests import netns
from tests.fault_support import gcs_station, short_mission

pytestmark = pytest.mark.timeout(300)


def _ip(*args):
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@pytest.fixture
def uav_host():
    """A namespace for the UAV, 10.204.<n>.2, reaching the machine at 10.204.<n>.1."""
    reason = netns.unavailable()
    if reason:
        pytest.skip(reason)
    netns.remove_stale()
    n = os.getpid() % 200 + 20
    ns, veth = f"{netns.PREFIX}{os.getpid()}f-uav", f"vf{os.getpid()}"[:15]
    _ip("netns", "add", ns)
    try:
        _ip("-n", ns, "link", "set", "lo", "up")
        _ip("link", "add", veth, "type", "veth", "peer", "name", "eth0", "netns", ns)
        _ip("addr", "add", f"10.204.{n}.1/30", "dev", veth)
        _ip("link", "set", veth, "up")
        _ip("-n", ns, "addr", "add", f"10.204.{n}.2/30", "dev", "eth0")
        _ip("-n", ns, "link", "set", "eth0", "up")
        yield {"ns": ns, "veth": veth, "host_addr": f"10.204.{n}.1"}
    finally:
        netns._delete_namespace(ns)   # its end of the veth goes with it
        subprocess.run(["ip", "link", "del", veth], capture_output=True)


def test_uav_link_lost_for_60_s_every_capture_reaches_the_gcs_once(tmp_path, uav_host):
    run = tmp_path / "run"
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    prefix = ["ip", "netns", "exec", uav_host["ns"], "env",
              f"VALUN_ZENOH_CONNECT=tcp/{uav_host['host_addr']}:{port}"]
    s = {}
    outage_s = 60.0
    CUT_AFTER_S = 200.0   # into the search: the UAV is over m by then, so its captures matter

    arrivals = s.setdefault("flow_arrivals", [])
    cap_arrivals = s.setdefault("capture_arrivals", {})

    def on_tick(ctx):
        now, start = ctx.clock.now(), ctx.scenario.mission(1).start_s
        flows = ctx.rec.record.flows
        while len(arrivals) < len(flows):   # when each field reached the bus (mission time)
            arrivals.append((now, flows[len(arrivals)]))
        for cid in list(ctx.rec.record.captures):
            cap_arrivals.setdefault(cid, now)
        if "cut" not in s and now >= start + CUT_AFTER_S:
            s["cut"], s["commands_at_cut"] = now, ctx.rec.record.commands[1]
            _ip("link", "set", uav_host["veth"], "down")
        elif "cut" in s and "restore" not in s and now >= s["cut"] + outage_s:
            s["restore"], s["commands_at_restore"] = now, ctx.rec.record.commands[1]
            _ip("link", "set", uav_host["veth"], "up")

    def on_end(ctx):
        if "restore" not in s:
            _ip("link", "set", uav_host["veth"], "up")
        s["telemetry"] = list(ctx.rec.record.telemetry[1])

    metrics = run_mission(short_mission(run, search_minutes=6, search_scale=5.0, router_host="0.0.0.0",
                                        router_port=port, on_tick=on_tick, on_end=on_end,
                                        prefix={"uav-agent-1": prefix, "sim-uav-1": prefix}))
    assert "restore" in s
    assert all(v == 0 for v in metrics["restarts"].values()), metrics["restarts"]
    cut, restore = s["cut"], s["restore"]

    # failsafe: within the command timeout the agent holds (its own telemetry, recorded
    # on its side and re-delivered late, says so) and flies in place
    tel = [t for t in s["telemetry"] if cut + 15.0 <= t.t_s <= restore - 2.0]
    assert len(tel) >= 20, len(tel)
    assert {t.state for t in tel} == {"GCS_LOST"}, {t.state for t in tel}
    frame = load_scenario(run / "scenario.toml").frame
    xy = [frame.to_enu(t.lat, t.lon) for t in tel]
    spread = max(((a[0] - xy[0][0]) ** 2 + (a[1] - xy[0][1]) ** 2) ** 0.5 for a in xy)
    assert spread < 60.0, spread       # holding (orbit/loiter), not flying 8 m/s x 45 s on
    assert any(t.late for t in s["telemetry"]), "nothing re-delivered late"
    after = [t for t in s["telemetry"] if t.t_s > restore + 20.0]
    assert after and after[-1].state in ("MISSION", "RETURN", "LANDED"), [t.state for t in after[-3:]]

    # every capture the agent made reached the GCS, once
    gcs_got = {c.capture_id for c in CaptureJournal.read(run / "state" / "gcs")}
    st = gcs_station(run)
    made = _agent_captures(run)
    assert len(made) >= 30
    in_outage = {c for c, t in made.items() if cut <= t <= restore}
    assert len(in_outage) >= 15, len(in_outage)
    assert set(made) <= gcs_got, sorted(set(made) - gcs_got)[:10]
    assert set(made) <= st.applied
    assert st.counters["captures_applied"] + st.counters.get("captures_failed", 0) == len(st.applied)
    assert st.counters["captures_late"] >= len(in_outage) - 2

    # m afterwards: the service's (with the outage: the late captures applied when they
    # came) against an in-process replay of the same fields and captures without it
    sc = load_scenario(run / "scenario.toml")
    caps = [c for c in CaptureJournal.read(run / "state" / "gcs")]
    ref = replay_m(sc, s["flow_arrivals"], caps, st.field.t_s)
    lost = replay_m(sc, s["flow_arrivals"], caps, st.field.t_s, skip=in_outage)
    # the GCS applies a late capture to m as it is when the capture arrives (m has drifted
    # a little since): the same replay with each capture at its arrival time
    late = replay_m(sc, s["flow_arrivals"], caps, st.field.t_s, at=s["capture_arrivals"])
    diff = np.abs(st.field.m - ref.field.m).sum()
    diff_late = np.abs(st.field.m - late.field.m).sum()
    effect = np.abs(lost.field.m - ref.field.m).sum()      # what the outage's captures did to m
    print(f"m L1: service vs replay {diff:.3e} (captures at arrival {diff_late:.3e}), outage captures' "
          f"effect {effect:.3e}; eta service {st.field.eta:.5f} replay {ref.field.eta:.5f} "
          f"(at arrival {late.field.eta:.5f}) without them {lost.field.eta:.5f}")
    assert effect > 1e-3, "the outage's captures did not change m: nothing compared"
    # eta, the search's measure, agrees to a few per cent of what these captures add;
    # the cell-by-cell m to well within their effect (measured 13-21 %): the rest is the replay's
    # coarser timing (fields swapped at the 10 Hz poll of an x150 clock, control steps
    # not in phase with the service's), not lost or doubled sensing
    eta_effect = ref.field.eta - lost.field.eta
    assert eta_effect > 1e-3
    assert st.field.eta == pytest.approx(ref.field.eta, abs=0.1 * eta_effect)
    assert st.field.eta == pytest.approx(late.field.eta, abs=0.1 * eta_effect)
    assert diff_late < 0.4 * effect and diff < 0.6 * effect


def _agent_captures(run):
    """capture_id -> t_s of every capture record in the agent's journal file."""
    import msgpack

    from shared.messages import ImageCapture, decode

    out = {}
    with open(run / "state" / "uav-agent-1" / "uav1-journal.msgpack", "rb") as f:
        for rec in msgpack.Unpacker(f, raw=False):
            if isinstance(rec, dict) and "msg" in rec and "/capture" in rec["key"]:
                cap = decode(rec["msg"], ImageCapture)
                out[cap.capture_id] = cap.t_s
    return out


def replay_m(scenario, arrivals, captures, t_end_s, skip=frozenset(), at=None):
    """m from applying the recorded fields (at the mission time they reached the bus) and
    captures (at their own time: no outage; or at ``at[capture_id]``) in-process, as the
    GCS's core does."""
    from services.gcs.service import parse_leeway
    from services.gcs.station import Station, StationConfig

    st = Station(scenario, StationConfig(1, "hedac", parse_leeway("auto", scenario)))
    events = [(max(t, f.t_valid_s), 0, f) for t, f in arrivals if f.status in ("ok", "stale")]
    at = at or {}
    events += [(max(c.t_s, at.get(c.capture_id, c.t_s)), 1, c) for c in captures if c.capture_id not in skip]
    dt = st.guidance.control_dt_s
    for t, kind, msg in sorted(events, key=lambda e: (e[0], e[1])):
        while st.field.t_s + dt < t:       # the GCS's control-step cadence
            st.advance(st.field.t_s + dt)
        st.advance(t)
        st.on_flow(msg) if kind == 0 else st.on_capture(msg)
    while st.field.t_s + dt < t_end_s:
        st.advance(st.field.t_s + dt)
    st.advance(t_end_s)
    return st

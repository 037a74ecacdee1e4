"""Link loss between the GCS and one UAV for 60 s of mission time, the whole mission as
real processes: the UAV's agent and simulator run in their own network namespace (the
UAV's end of the radio link, MAVLink on the namespace's loopback), joined to the
machine's namespace (router, GCS, everything else) by a veth pair whose end goes down.

The UAV keeps to its failsafe (GCS lost: hold, no commands followed), every capture
reaches the GCS after the link returns (the agent's journal re-delivers what the GCS may
have missed, the GCS de-duplicates by capture_id), none is applied twice, and m afterwards
equals, to round-off, the m of a station that had every capture on time (the GCS puts
each late capture at its own mission time: services.gcs.timeline).
"""

import numpy as np
import pytest

from services.gcs.checkpoint import CaptureJournal, FlowJournal, LeewayJournal
from services.mission.mission import run_mission
from shared.scenario import load_scenario
from conftest import free_port
from tests.fault_support import gcs_station, joined_host_or_skip, short_mission

# heavy (deselected by default) since 20 Dec: a whole mission (127 s here, more on CI); with it the default suite took 1285 s on
# CI (over the 20-minute budget). The same faults are covered in the default suite at service level:
# tests/test_uav_safety.py, test_uav_flight.py (link and router outages), test_gcs_service.py and
# test_flowfit_service.py (restart from checkpoints). Run with -m heavy.
pytestmark = [pytest.mark.timeout(300), pytest.mark.heavy]


@pytest.fixture
def uav_host():
    """The UAV's end of the radio link: a namespace joined to the machine by a veth pair."""
    with joined_host_or_skip("uav") as host:
        yield host


def test_uav_link_lost_for_60_s_every_capture_reaches_the_gcs_once(tmp_path, uav_host):
    run = tmp_path / "run"
    port = free_port()
    prefix = uav_host.prefix(port)
    s = {}
    outage_s = 60.0
    CUT_AFTER_S = 200.0   # into the search: the UAV is over m by then, so its captures matter

    def on_tick(ctx):
        now, start = ctx.clock.now(), ctx.scenario.mission(1).start_s
        if "cut" not in s and now >= start + CUT_AFTER_S:
            s["cut"], s["commands_at_cut"] = now, ctx.rec.record.commands[1]
            uav_host.cut()
        elif "cut" in s and "restore" not in s and now >= s["cut"] + outage_s:
            s["restore"], s["commands_at_restore"] = now, ctx.rec.record.commands[1]
            uav_host.restore()

    def on_end(ctx):
        if "restore" not in s:
            uav_host.restore()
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

    # m afterwards: the service's (the outage's captures came a minute late) against an
    # in-process station given the same flows and captures on time, and without them
    sc = load_scenario(run / "scenario.toml")
    caps = CaptureJournal.read(run / "state" / "gcs")
    flows = FlowJournal.read(run / "state" / "gcs")
    lws = LeewayJournal.read(run / "state" / "gcs")
    assert lws, "the GCS took no leeway from the wind"
    ref = replay_m(sc, flows, caps, st.field.t_s, leeways=lws)
    lost = replay_m(sc, flows, caps, st.field.t_s, skip=in_outage, leeways=lws)
    diff = np.abs(st.field.m - ref.field.m).max()
    effect = np.abs(lost.field.m - ref.field.m).sum()      # what the outage's captures did to m
    print(f"m: service vs on-time replay max |dm| {diff:.3e}, outage captures' effect (L1) {effect:.3e}; "
          f"eta service {st.field.eta:.6f} replay {ref.field.eta:.6f} without them {lost.field.eta:.6f}; "
          f"replays {st.counters['replays']} ({st.counters['replayed_steps']} steps)")
    # the comparison below is to 1e-12; the outage's captures must move m far more than that
    # for it to say anything. Their effect depends on where the held UAV loiters (mostly over
    # what it had searched): 7e-4 to a few 1e-3 of m's unit mass on this machine and CI.
    assert effect > 1e-6, "the outage's captures did not change m: nothing compared"
    assert st.counters["captures_beyond_replay"] == 0
    assert st.counters["captures_replayed"] >= len(in_outage) - 2
    # each late capture went in at its own mission time: the same m to round-off
    assert diff <= 1e-12 * float(ref.field.m.max())
    assert st.field.eta == pytest.approx(ref.field.eta, abs=1e-12)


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


def replay_m(scenario, flows, captures, t_end_s, skip=frozenset(), leeways=()):
    """m from giving a fresh GCS station core every field and capture (but ``skip``) at
    the start, as if each had arrived on time, then evolving it to t_end_s."""
    from services.gcs.station import Station, StationConfig

    st = Station(scenario, StationConfig(1, "hedac"))
    for lw in leeways:                # the leeways the GCS took from the wind, at their times
        st.on_leeway(*lw)
    for f in flows:
        st.on_flow(f)
    for c in captures:
        if c.capture_id not in skip:
            st.on_capture(c)
    st.advance(t_end_s)
    return st

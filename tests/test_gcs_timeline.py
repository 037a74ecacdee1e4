"""m does not depend on when its inputs arrive (services.gcs.timeline through the Station):
late captures and late flows give the m of a run that had them on time, bit for bit."""
from __future__ import annotations

import random

import numpy as np
import pytest

from services.gcs.checkpoint import resume, save_checkpoint
from services.gcs.station import Station, StationConfig
from shared.camera import nadir_quaternion
from shared.messages import FlowField, GridSpec, ImageCapture


def station(scenario, potential, sensing="per_image"):
    return Station(scenario, StationConfig(1, "hedac", sensing_model=sensing), potential)


def flow(scenario, t_valid, window, u, v, D=1.0):
    g = scenario.flow_grid
    X, Y = g.meshgrid()
    # a sheared field, so that where and when a footprint lands matters
    uu = (u + 0.02 * np.sin(Y / 700.0)).astype(np.float32)
    vv = (v + 0.02 * np.cos(X / 900.0)).astype(np.float32)
    return FlowField(t_valid, GridSpec(g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny), uu, vv, D_m2s=D, window=window)


def sweep(scenario, st, t_start, n, dt=2.0):
    """Captures flown east-west across the deployment disc, one every dt seconds."""
    c = st.deployment.center
    cx, cy = scenario.frame.to_enu(c.lat, c.lon)
    out = []
    for k in range(n):
        x = cx - 400 + 17.0 * k
        y = cy + 120 * np.sin(k / 9.0)
        lat, lon = scenario.frame.to_latlon(x, y)
        uid = 1 + k % 2
        out.append(ImageCapture(uid, f"{uid}-{k}", k, t_start + dt * k + 0.37, lat, lon, 75.0, nadir_quaternion(90.0),
                                90.0, True))
    return out


def run(st, events, t_end, control_dt=3.0):
    """Feed (arrival time, message) pairs at a control cadence, as the service does."""
    events = sorted(events, key=lambda e: e[0])
    t = st.field.t_s
    i = 0
    while t < t_end:
        t = min(t + control_dt, t_end)
        while i < len(events) and events[i][0] <= t:
            msg = events[i][1]
            (st.on_flow if isinstance(msg, FlowField) else st.on_capture)(msg)
            i += 1
        st.advance(t)
    return st


def scenario_inputs(scenario, st):
    t0 = st.deployment.time_s
    start = scenario.mission(1).start_s
    flows = [flow(scenario, t0, 0, 0.03, -0.02, 0.5), flow(scenario, t0 + 600, 1, 0.05, -0.01, 0.8),
             flow(scenario, t0 + 1200, 2, 0.01, 0.03, 1.2)]
    caps = sweep(scenario, st, t0 + 900, 120)
    return t0, start, flows, caps


def test_late_captures_and_flows_give_the_on_time_m(scenario, potential):
    ref = station(scenario, potential)
    t0, _, flows, caps = scenario_inputs(scenario, ref)
    t_end = t0 + 1500
    on_time = [(f.t_valid_s, f) for f in flows] + [(c.t_s, c) for c in caps]
    run(ref, on_time, t_end)

    late = station(scenario, potential)
    outage = range(30, 60)                    # 60 s of captures held back, then all at once
    arrive = [(f.t_valid_s + (150.0 if f.window == 1 else 20.0), f) for f in flows]   # fits take time
    arrive += [(caps[59].t_s + 4.0 if k in outage else c.t_s + 1.5, c) for k, c in enumerate(caps)]
    run(late, arrive, t_end)

    lost = station(scenario, potential)
    run(lost, [e for e in on_time if not (isinstance(e[1], ImageCapture) and e[1].image_index in outage)], t_end)

    effect = np.abs(lost.field.m - ref.field.m).sum()
    assert effect > 1e-3                      # the held-back captures matter
    assert late.field.t_s == ref.field.t_s
    np.testing.assert_allclose(late.field.m, ref.field.m, rtol=0, atol=1e-15)
    assert late.field.eta == pytest.approx(ref.field.eta, abs=1e-14)
    assert late.field.mass_out == pytest.approx(ref.field.mass_out, abs=1e-14)
    assert late.counters["replays"] > 0 and late.counters["captures_replayed"] >= len(outage)
    assert late.counters["flows_replayed"] >= 1
    assert late.counters["captures_beyond_replay"] == 0


def test_any_arrival_order_gives_the_same_m(scenario, potential):
    base = station(scenario, potential, "per_pass")
    t0, _, flows, caps = scenario_inputs(scenario, base)
    t_end = t0 + 1500
    run(base, [(f.t_valid_s, f) for f in flows] + [(c.t_s, c) for c in caps], t_end)
    shuffled = station(scenario, potential, "per_pass")
    msgs = flows + caps
    random.Random(7).shuffle(msgs)
    # all of it arrives, in a random order, in the last 10 minutes
    run(shuffled, [(t_end - 600 + 4 * k, m) for k, m in enumerate(msgs)], t_end)
    assert shuffled.counters["captures_applied"] == len(caps)
    np.testing.assert_allclose(shuffled.field.m, base.field.m, rtol=0, atol=1e-15)


def test_duplicates_refits_and_inputs_beyond_the_horizon(scenario, potential):
    st = station(scenario, potential)
    t0, _, flows, caps = scenario_inputs(scenario, st)
    run(st, [(f.t_valid_s, f) for f in flows] + [(c.t_s, c) for c in caps[:20]], t0 + 1000)
    m_before = st.field.m.copy()
    # the same field again (a restarted flow-fit republishing it): nothing to redo
    assert st.on_flow(flows[1])
    assert st.counters["flows_repeated"] == 1
    assert np.array_equal(st.field.m, m_before)
    # a refit of window 1 with another result replaces it from its time on
    assert st.on_flow(flow(scenario, flows[1].t_valid_s, 1, 0.0, 0.0, 0.8))
    assert not np.array_equal(st.field.m, m_before)
    assert sum(e.window == 1 for e in st.timeline.flows) <= 1
    # an input older than every kept state is applied at the oldest one, counted
    st.timeline.horizon_s = 120.0
    st.advance(t0 + 1300)
    old = sweep(scenario, st, t0 + 905, 1)[0]
    old = ImageCapture(old.uav_id, "old-1", 0, t0 + 905.0, old.lat, old.lon, 75.0, old.q_wxyz, 90.0, True)
    assert st.on_capture(old)
    st.advance(t0 + 1303)
    assert st.counters["captures_beyond_replay"] == 1


def test_kept_states_stay_bounded(scenario, potential):
    st = station(scenario, potential)
    t0 = st.deployment.time_s
    st.on_flow(flow(scenario, t0, 0, 0.03, -0.02, 0.5))
    st.advance(t0 + 3 * 3600)
    tl = st.timeline
    # dense (60 s / 3 s), mid (900 s / 30 s), far (7200 s / 300 s): about 74
    assert len(tl.kept) <= 80
    assert (tl.k - tl.oldest_kept) * tl.step_s <= tl.horizon_s + tl.step_s
    assert len(tl.flows) == 1


def test_checkpoint_keeps_captures_not_yet_in_m(tmp_path, scenario, potential):
    st = station(scenario, potential)
    t0, _, flows, caps = scenario_inputs(scenario, st)
    run(st, [(f.t_valid_s, f) for f in flows[:2]] + [(c.t_s, c) for c in caps[:10]], t0 + 905)
    ahead = caps[10:14]                        # taken after the field's time: pending
    for c in ahead:
        assert st.on_capture(c)
    # the field stands at the lattice time <= t0 + 905 s: these (and one of the ten) wait
    assert {c.capture_id for c in ahead} <= {e.capture_id for e in st.timeline.pending_captures()}
    save_checkpoint(tmp_path, *st.checkpoint_parts())
    st2 = station(scenario, potential)
    resume(st2, tmp_path)
    for s in (st, st2):
        s.on_flow(flows[2])
        s.advance(t0 + 1300)
    np.testing.assert_allclose(st2.field.m, st.field.m, rtol=0, atol=1e-15)
    assert st2.applied == st.applied


@pytest.mark.parametrize("sensing", ["per_image", "per_pass"])
def test_a_restarted_station_still_places_late_captures_exactly(tmp_path, scenario, potential, sensing):
    """The checkpoint holds m a little behind the head and the inputs since: captures
    taken before the crash but delivered after the restart still go in at their time."""
    ref = station(scenario, potential, sensing)
    t0, _, flows, caps = scenario_inputs(scenario, ref)
    t_end = t0 + 1300
    run(ref, [(f.t_valid_s, f) for f in flows] + [(c.t_s, c) for c in caps], t_end)

    crash_t = caps[50].t_s + 10.0
    held = {c.capture_id for c in caps[35:50]}      # taken in the 40 s before the crash, delivered after
    before = station(scenario, potential, sensing)
    run(before, [(f.t_valid_s, f) for f in flows if f.t_valid_s <= crash_t]
        + [(c.t_s + 1.0, c) for c in caps if c.t_s + 1.0 <= crash_t and c.capture_id not in held], crash_t)
    save_checkpoint(tmp_path, *before.checkpoint_parts())

    after = station(scenario, potential, sensing)
    resume(after, tmp_path)
    assert after.field.t_s == before.field.t_s
    np.testing.assert_array_equal(after.field.m, before.field.m)
    rest = [(crash_t + 5.0, c) for c in caps if c.capture_id in held]
    rest += [(max(c.t_s + 1.0, crash_t), c) for c in caps if c.t_s + 1.0 > crash_t]
    rest += [(f.t_valid_s, f) for f in flows if f.t_valid_s > crash_t]
    run(after, rest, t_end)
    assert after.counters["captures_beyond_replay"] == 0
    np.testing.assert_allclose(after.field.m, ref.field.m, rtol=0, atol=1e-15)

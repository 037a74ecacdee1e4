"""The station's leeway as a timed input (late = on time, bit for bit; kept across a
checkpoint) and the live IAMSAR patterns' drift compensation from the latest flow + leeway."""
from __future__ import annotations

import numpy as np
import pytest

from services.gcs.baselines import datum_drift
from services.gcs.station import Station, StationConfig
from shared.messages import FlowField, GridSpec, UavTelemetry


def flow_msg(scenario, t, u=0.05, v=-0.03, D=1.5, window=0):
    g = scenario.flow_grid
    return FlowField(t, GridSpec(g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny),
                     np.full(g.shape, u, np.float32), np.full(g.shape, v, np.float32), D_m2s=D, window=window)


def centroid(scenario, m):
    X, Y = scenario.grid.meshgrid()
    return (m * X).sum() / m.sum(), (m * Y).sum() / m.sum()


def test_leeway_is_a_timed_input(scenario, potential):
    dep = scenario.deployment(scenario.mission(1).deployment)
    t0 = dep.time_s
    on_time = Station(scenario, StationConfig(1, "hedac"), potential)
    on_time.on_flow(flow_msg(scenario, t0))
    assert on_time.on_leeway(t0 + 600, -0.04, -0.06, 2.0, "test")
    on_time.advance(t0 + 1800)
    late = Station(scenario, StationConfig(1, "hedac"), potential)
    late.on_flow(flow_msg(scenario, t0))
    late.advance(t0 + 1800)
    without = late.field.m.copy()
    assert late.on_leeway(t0 + 600, -0.04, -0.06, 2.0, "test")     # arrives 20 min late
    assert np.array_equal(late.field.m, on_time.field.m)
    assert late.counters["leeways_replayed"] == 1
    # it moved m by the leeway over the 1200 s it was in force, and D gained D_add
    (xa, ya), (xb, yb) = centroid(scenario, late.field.m), centroid(scenario, without)
    assert xa - xb == pytest.approx(-0.04 * 1200, rel=0.15) and ya - yb == pytest.approx(-0.06 * 1200, rel=0.15)
    assert late.effective_D(t0 + 1700) == pytest.approx(1.5 * 2 * 1700 / 600 + 2.0)   # the flow's D grows with age
    assert late.leeway_now(t0 + 1700) == (-0.04, -0.06) and late.leeway_now(t0 + 300) == (0.0, 0.0)
    # the same leeway again changes nothing; impossible ones are refused and counted
    assert late.on_leeway(t0 + 600, -0.04, -0.06, 2.0, "test")
    assert late.counters["leeways_repeated"] == 1
    assert not late.on_leeway(float("nan"), 0.0, 0.0) and not late.on_leeway(t0, 9.0, 0.0)
    assert late.counters["bad_leeway"] == 2
    # a checkpoint keeps the leeway epochs: the restored station goes on identically
    fld, meta, arrays = late.checkpoint_parts()
    again = Station(scenario, StationConfig(1, "hedac"), potential)
    again.restore(fld, meta, arrays)
    late.advance(t0 + 2400)
    again.advance(t0 + 2400)
    assert np.array_equal(again.field.m, late.field.m)
    assert again.leeway_now(t0 + 2400) == (-0.04, -0.06)


@pytest.mark.parametrize("strategy", ["lawnmower", "expanding_square", "adaptive"])
def test_live_patterns_are_drift_compensated_from_the_latest_flow(scenario, potential, strategy):
    mis = scenario.mission(1)
    st = Station(scenario, StationConfig(1, strategy), potential)
    st.on_flow(flow_msg(scenario, mis.start_s - 600))
    st.on_leeway(mis.start_s - 600, -0.04, -0.06)
    st.advance(mis.start_s)
    cx, cy = centroid(scenario, st.field.m)
    for uid, dx in ((1, -300.0), (2, 300.0)):
        lat, lon = scenario.frame.to_latlon(cx + dx, cy - 500)
        st.on_telemetry(UavTelemetry(uid, mis.start_s, lat, lon, 75.0, 0.0, 8.0, 0.8, 1400.0, "GUIDED", True))
    cmds = st.control_step(mis.start_s)
    assert {c.uav_id for c in cmds} == {1, 2} and all(c.action == "search" for c in cmds)
    want = datum_drift(st.field.m, scenario.grid, *st.drift_cells(mis.start_s))
    assert want == pytest.approx((0.05 - 0.04, -0.03 - 0.06), abs=2e-3)
    pats = st.pattern.follower.patterns
    assert all(p.drift_mps == pytest.approx(want) for p in pats.values())
    # a newer flow: the pattern frame drifts with it from the next control step on
    st.on_flow(flow_msg(scenario, mis.start_s + 2, u=-0.1, v=0.0, window=1))
    st.control_step(mis.start_s + 3)
    assert all(p.drift_mps == pytest.approx((-0.1 - 0.04, -0.06), abs=2e-3)
               for p in st.pattern.follower.patterns.values())

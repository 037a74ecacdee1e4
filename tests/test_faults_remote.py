"""The remote workstation (flow-fit) unreachable for two flow windows, the whole
mission as real processes: the GCS keeps evolving m on the last field with a growing D,
and fits resume when the workstation is back.

How the workstation is made unreachable: the flow-fit process group is stopped
(SIGSTOP) and continued (SIGCONT): it neither receives fixes nor publishes fields, and
its Zenoh session survives (the stop is shorter in wall time than the link lease), as
with a network outage shorter than the lease. The cut of a real link in a network
namespace is the UAV-link test's (tests/test_faults_uav_link.py); here the stop keeps
the test independent of namespace permissions.
"""
import os
import signal

import pytest

from services.mission.mission import run_mission
from tests.fault_support import short_mission

pytestmark = pytest.mark.timeout(300)


def test_flow_fit_unreachable_for_two_windows_gcs_grows_D_then_fits_resume(tmp_path):
    run = tmp_path / "run"
    s = {"snaps": [], "gcs": []}

    def on_tick(ctx):
        sc, now, r = ctx.scenario, ctx.clock.now(), ctx.rec.record
        T_u = float(sc.flow["T_u_s"])
        snap = r.last_snapshot
        if snap is not None and (not s["snaps"] or s["snaps"][-1][0] != snap.t_s):
            s["snaps"].append((snap.t_s, snap.D_m2s))
        gcs = r.statuses.get("gcs")
        if gcs is not None and (not s["gcs"] or s["gcs"][-1][0] != gcs.t_s):
            s["gcs"].append((gcs.t_s, gcs.counters.get("flows", 0), gcs.detail.get("D_m2s")))
        ok = [f for f in r.flows if f.status == "ok"]
        if "stop" not in s and len(ok) >= 2 and now >= sc.clock_to_unix("10:40") + 30.0:
            c = ctx.sup.child("flow-fit")
            s["pid"] = c.pid
            s["stop"] = now
            s["last_fit"] = ok[-1].t_valid_s
            os.killpg(c.pid, signal.SIGSTOP)
        elif "stop" in s and "cont" not in s and now >= s["stop"] + 2 * T_u + 60.0:
            os.killpg(s["pid"], signal.SIGCONT)
            s["cont"] = now

    def on_end(ctx):
        if "cont" not in s and "pid" in s:
            os.killpg(s["pid"], signal.SIGCONT)
        s["flows"] = list(ctx.rec.record.flows)

    metrics = run_mission(short_mission(run, search_minutes=3, on_tick=on_tick, on_end=on_end))
    assert "cont" in s, s.keys()
    assert metrics["restarts"]["flow-fit"] == 0 and metrics["restarts"]["gcs"] == 0
    T_u = 600.0
    stop, cont = s["stop"], s["cont"]
    # no new field reached the GCS while the workstation was away (two windows missed)
    during = [x for x in s["gcs"] if stop + 60 <= x[0] <= cont]
    assert len(during) >= 3, s["gcs"]
    assert len({n for _, n, _ in during}) == 1, during
    assert not [f for f in s["flows"] if f.status == "ok" and stop < f.t_valid_s < cont - 1.0]
    # ... and D grew on the last field: D(t) = D_fit * max(1, (t - t_valid) / T_u)
    snaps = [x for x in s["snaps"] if stop <= x[0] <= cont]
    assert len(snaps) >= 3, s["snaps"]
    D_first, D_last = snaps[0][1], snaps[-1][1]
    age_first, age_last = snaps[0][0] - s["last_fit"], snaps[-1][0] - s["last_fit"]
    assert age_last > 2 * T_u
    assert D_last > 1.8 * D_first, snaps
    assert D_last == pytest.approx(D_first * age_last / max(T_u, age_first), rel=0.1), snaps
    assert all(b[1] >= a[1] - 1e-12 for a, b in zip(snaps, snaps[1:])), snaps   # never shrinks meanwhile
    # fits resumed once it was back: a new ok field, taken by the GCS
    resumed = [f for f in s["flows"] if f.status == "ok" and f.t_valid_s > cont - T_u]
    assert resumed, [(f.t_valid_s - cont, f.status) for f in s["flows"]]
    after = [x for x in s["gcs"] if x[0] > resumed[0].t_valid_s]
    assert after and after[-1][1] > during[-1][1], (during[-1], after[-1:])
    assert metrics["search_wall_s"] is not None and not metrics["interrupted"]

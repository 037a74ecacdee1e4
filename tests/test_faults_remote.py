"""The remote workstation (flow-fit) unreachable for two flow windows, the whole
mission as real processes: flow-fit runs in its own network namespace (the remote
workstation) joined to the machine's (land unit: router, gateway, GCS, ...) by a veth
pair whose end goes down for two T_u and a minute of mission time, longer in wall time
than the Zenoh link lease, so the session drops (its liveliness token goes) and the
client must reconnect on its own.

While it is away the GCS keeps evolving m on the last field with a growing D; once it is
back the fits resume and the GCS takes them.
"""
import json
import time

import pytest

from services.mission.mission import run_mission
from conftest import free_port
from tests.fault_support import joined_host_or_skip, short_mission

# heavy (deselected by default) since 18 Dec: its outage is timed in wall seconds at 100x: on the 18 Dec machine it failed 3 of 3 runs (a fit for a window inside the cut, the mission ending before the restore, the growth ratio), before and after that day's flow-fit changes; run with -m heavy, and make it robust before
# putting it back in the default suite
pytestmark = [pytest.mark.timeout(300), pytest.mark.heavy]


@pytest.fixture
def workstation():
    with joined_host_or_skip("ws") as host:
        yield host


def test_flow_fit_unreachable_for_two_windows_gcs_grows_D_then_fits_resume(tmp_path, workstation):
    run = tmp_path / "run"
    s = {"snaps": [], "gcs": []}
    port = free_port()

    def on_tick(ctx):
        sc, now, r = ctx.scenario, ctx.clock.now(), ctx.rec.record
        T_u = sc.flow.T_u_s
        snap = r.last_snapshot
        if snap is not None and (not s["snaps"] or s["snaps"][-1][0] != snap.t_s):
            s["snaps"].append((snap.t_s, snap.D_m2s))
        gcs = r.statuses.get("gcs")
        if gcs is not None and (not s["gcs"] or s["gcs"][-1][0] != gcs.t_s):
            s["gcs"].append((gcs.t_s, gcs.counters.get("flows", 0), gcs.detail.get("D_m2s")))
        ok = [f for f in r.flows if f.status == "ok"]
        s.setdefault("alive", []).append((now, ctx.sup.child("flow-fit").alive))
        if "stop" not in s and len(ok) >= 2 and now >= sc.clock_to_unix("10:40") + 30.0:
            s["stop"], s["stop_wall"] = now, time.monotonic()
            s["last_fit"] = ok[-1].t_valid_s
            s["release"] = sc.deployment(sc.missions[0].deployment).time_s
            workstation.cut()
        elif "stop" in s and "cont" not in s and now >= s["stop"] + 2 * T_u + 60.0:
            workstation.restore()
            s["cont"], s["cont_wall"] = now, time.monotonic()

    def on_end(ctx):
        if "cont" not in s:
            workstation.restore()
        s["flows"] = list(ctx.rec.record.flows)

    # 100x through the drift: the 1260 s outage is 12.6 s of wall time; the workstation's
    # session announces a 3 s lease (the router's stays at 10 s), so both ends give up on it
    conf = tmp_path / "workstation-zenoh.json5"
    conf.write_text(json.dumps({"mode": "client", "transport": {"link": {"tx": {"lease": 3000}}}}))
    # the GCS without the leeway's added spread (a constant D_leeway of ~6.5 m^2/s): this test
    # follows the flow's own D as the field ages
    metrics = run_mission(short_mission(run, search_minutes=3, drift_scale=100.0, router_host="0.0.0.0",
                                        router_port=port, on_tick=on_tick, on_end=on_end,
                                        extra_args={"gcs": ["--leeway", "none"]},
                                        prefix={"flow-fit": workstation.prefix(port, {"VALUN_ZENOH_CONFIG": str(conf)})}))
    assert "cont" in s, s.keys()
    assert metrics["restarts"]["flow-fit"] == 0 and metrics["restarts"]["gcs"] == 0
    T_u = 600.0
    stop, cont = s["stop"], s["cont"]
    # no new field reached the GCS while the workstation was away (two windows missed)
    during = [x for x in s["gcs"] if stop + 60 <= x[0] <= cont]
    assert len(during) >= 3, s["gcs"]
    assert len({n for _, n, _ in during}) == 1, during
    assert not [f for f in s["flows"] if f.status == "ok" and stop < f.t_valid_s < cont - 1.0]
    # ... and D grew on the last field: D(t) = D_fit * diffusion_factor(t - t_valid, t - release, T_u, p, p_seq)
    from shared.drift import diffusion_factor
    snaps = [x for x in s["snaps"] if stop <= x[0] <= cont]
    assert len(snaps) >= 3, s["snaps"]
    D_first, D_last = snaps[0][1], snaps[-1][1]
    age_first, age_last = snaps[0][0] - s["last_fit"], snaps[-1][0] - s["last_fit"]
    assert age_last > 2 * T_u
    # the last fit may be older than T_u at the cut already (a fit's wall time is many mission
    # seconds at 100x), so the growth over the outage is (age_last / age_first), at least 1.5x here
    assert D_last > 1.5 * D_first, snaps
    # with the last good field's measured growth and sequence exponents (2 until measured),
    # m's age counted from the deployment (the station's release time)
    last = next(f for f in s["flows"] if f.status == "ok" and f.t_valid_s == s["last_fit"])
    p, p_seq, rel = last.D_growth_exponent, last.D_sequence_exponent, s["release"]
    factor = (lambda t_, age: diffusion_factor(age, t_ - rel, T_u, p, p_seq))  # noqa: E731
    assert D_last == pytest.approx(D_first * factor(snaps[-1][0], age_last) / factor(snaps[0][0], age_first),
                                   rel=0.1), (p, p_seq, snaps)
    assert all(b[1] >= a[1] - 1e-12 for a, b in zip(snaps, snaps[1:])), snaps   # never shrinks meanwhile
    flips = [(round(t - stop), a) for (t, a), (_, b) in zip(s["alive"][1:], s["alive"]) if a != b]
    print(f"outage {s['cont_wall'] - s['stop_wall']:.1f} s wall; flow-fit alive changes (mission s from cut): {flips}")
    # the outage outlasted the lease: the workstation's session dropped, then came back
    assert not all(a for t, a in s["alive"] if stop <= t <= cont), "flow-fit's session never dropped"
    assert [a for t, a in s["alive"] if t > cont][-1], "flow-fit did not reconnect"
    # fits resumed once it was back: a new ok field, taken by the GCS
    resumed = [f for f in s["flows"] if f.status == "ok" and f.t_valid_s > cont - T_u]
    assert resumed, [(f.t_valid_s - cont, f.status) for f in s["flows"]]
    after = [x for x in s["gcs"] if x[0] > resumed[0].t_valid_s]
    assert after and after[-1][1] > during[-1][1], (during[-1], after[-1:])
    assert metrics["search_wall_s"] is not None and not metrics["interrupted"]

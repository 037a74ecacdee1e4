"""``valun flow-fit`` as a real process over a real Zenoh router.

1. sea simulator -> AIS over UDP -> gateway -> DrifterFix -> flow-fit -> FlowField: the
   fitted fields' error against the simulator's truth current is reported, and the
   second window carries the drift error S of the first window's field and its D.
2. Fixes fed from the test over the bus: bad windows (too few fitting drifters, NaN and
   on-land fixes) keep the last good field published with the window's status, the
   service keeps running, and a restart re-publishes the checkpointed field.
"""
import math
import re
import socket
import threading
import time

import numpy as np
import pytest

from conftest import free_port
from shared.clock import MissionClock
from shared.keys import Keys
from shared.messages import DrifterFix, FlowField, ServiceStatus, decode
from shared.scenario import load_scenario

pytestmark = pytest.mark.integration

SCENARIO = load_scenario("valun_bay")
KEYS = Keys(SCENARIO.name)
T_U = 300.0   # mission seconds between windows in these tests


class Collector:
    def __init__(self):
        self.items, self.lock = [], threading.Lock()

    def __call__(self, key, msg):
        with self.lock:
            self.items.append(msg)

    def wait(self, pred, timeout_s):
        t_end = time.time() + timeout_s
        while time.time() < t_end:
            with self.lock:
                hit = [m for m in self.items if pred(m)]
            if hit:
                return hit[0]
            time.sleep(0.1)
        return None


def truth_current(bus, timeout_s=5.0):
    for reply in bus.session.get(KEYS.sim_current, timeout=timeout_s):
        ok = getattr(reply, "ok", None)
        if ok is not None:
            return decode(ok.payload.to_bytes(), FlowField)
    return None


def test_sea_sim_gateway_flow_fit_fields_scored_against_truth(services, bus, tmp_path):
    t0 = SCENARIO.drifter_deployments[0].time_s + 30.0
    clock = MissionClock(t0, 20.0)
    services.env["VALUN_CLOCK"] = clock.to_env()
    udp = free_port(socket.SOCK_DGRAM)
    fields, fixes = Collector(), Collector()
    bus.subscribe(KEYS.flow_field, fields, FlowField)
    bus.subscribe(KEYS.drifter_fix("*"), fixes, DrifterFix)
    ff = services.start("flow-fit", "--scenario", "valun_bay", "--state-dir", str(tmp_path / "ff"),
                        "--t-u-s", str(T_U), "--budget-s", "10", "--status-interval", "0.5")
    gw = services.start("gateway", "--scenario", "valun_bay", "--udp", f"127.0.0.1:{udp}",
                        "--log-dir", str(tmp_path / "nmea"))
    ff.wait_for("valun flow-fit ready", 60)
    gw.wait_for("valun gateway ready", 30)
    sim = services.start("sea-sim", "--scenario", "valun_bay", "--ais-udp", f"127.0.0.1:{udp}")
    sim.wait_for("valun sea-sim ready", 60)
    first = fields.wait(lambda m: m.status == "ok", 150)
    assert first is not None, ff.output()[-3000:]
    assert first.grid.nx == SCENARIO.grid.nx and first.u_mps.shape == SCENARIO.grid.shape
    assert first.n_fit >= 3 and math.isfinite(first.E_d_mps) and first.evaluations >= 1
    second = fields.wait(lambda m: m.status == "ok" and m.window > first.window and math.isfinite(m.S_m), 150)
    assert second is not None, ff.output()[-3000:]
    # S: the first field's drift error over T_u; D from it within the configured limits
    assert 0 < second.S_m < 500 and SCENARIO.flow.D_min_m2s <= second.D_m2s <= SCENARIO.flow.D_max_m2s
    assert math.isfinite(second.validation_error_mps) and second.n_validation == 3
    truth = truth_current(bus)
    assert truth is not None
    # what the feature promises: near the drifters the field is the measured current (well
    # inside the zero-current error), its spread grows away from them, and m gets a
    # per-cell D from it
    g = SCENARIO.grid
    with fixes.lock:
        last = {}
        for f in fixes.items:
            if f.t_s <= second.t_valid_s and f.role == "fit":
                last[f.drifter_id] = f
    xy = np.array([[f.x_m, f.y_m] for f in last.values()])
    assert len(xy) >= 3
    X, Y = g.meshgrid()
    dmin = np.min(np.hypot(X[..., None] - xy[:, 0], Y[..., None] - xy[:, 1]), axis=-1)
    near, far = g.sea & (dmin < 400.0), g.sea & (dmin > 2000.0)
    err = float(np.sqrt(np.mean((second.u_mps - truth.u_mps)[near] ** 2 + (second.v_mps - truth.v_mps)[near] ** 2)))
    ref = float(np.sqrt(np.mean(truth.u_mps[near] ** 2 + truth.v_mps[near] ** 2)))
    print(f"\nflow-fit window {second.window}: E_d {second.E_d_mps:.4f} m/s, validation "
          f"{second.validation_error_mps:.4f} m/s, S {second.S_m:.1f} m (validation {second.S_validation_m:.1f} m), "
          f"D {second.D_m2s:.3f} m2/s; field RMS error vs truth within 400 m of the fitting drifters {err:.4f} m/s "
          f"(zero current: {ref:.4f})")
    assert err < 0.6 * ref     # measured 0.39; a zero field scores 1
    assert second.u_std_mps.shape == g.shape and second.D_field_m2s.shape == g.shape
    # no field flow.growth_lag_s (60 min) old yet: D grows ballistically past T_u, nothing measured
    assert second.D_growth_exponent == 2.0 and math.isnan(second.S_lag_s) and math.isnan(second.S_lag_rms_m)
    sd = np.hypot(second.u_std_mps, second.v_std_mps)
    assert np.median(sd[far]) > 1.5 * np.median(sd[near])
    D = second.D_field_m2s[g.sea]
    # the second window has drift errors: its per-cell D is the measured dispersion plus the
    # spread's, capped, with no floor (services/flow_fit/uncertainty.py diffusion_field)
    assert 0.0 < D.min() and D.max() <= SCENARIO.flow.D_max_m2s + 1e-6
    late = bus.get_latest(KEYS.flow_field, FlowField)     # late joiners get the field
    assert late and late[0].window >= second.window


def fixes_at(t, drifters, frame, ve=0.05, vn=0.02, n=4, bad=None):
    out = []
    for d in drifters:
        x, y = frame.to_enu(d.lat, d.lon)
        for k in range(n):
            tk = t - 20.0 * k
            v = (math.nan, math.nan) if bad == "nan" else (ve, vn)
            out.append(DrifterFix(d.id, d.mmsi, tk, d.lat, d.lon, x + ve * (tk - t), y + vn * (tk - t),
                                  0.05, 70.0, v[0], v[1], role=d.role))
    return out


def test_bad_windows_keep_the_last_good_field_and_restart_restores(services, bus, tmp_path):
    t0 = SCENARIO.drifter_deployments[0].time_s + 60.0
    clock = MissionClock(t0, 20.0)
    services.env["VALUN_CLOCK"] = clock.to_env()
    fields, statuses = Collector(), Collector()
    bus.subscribe(KEYS.flow_field, fields, FlowField)
    bus.subscribe(KEYS.status("flow-fit"), statuses, ServiceStatus)
    state = tmp_path / "ff"
    args = ("flow-fit", "--scenario", "valun_bay", "--state-dir", str(state), "--t-u-s", str(T_U),
            "--budget-s", "8", "--status-interval", "0.3")
    ff = services.start(*args)
    ff.wait_for("valun flow-fit ready", 60)
    drifters = SCENARIO.drifter_deployments[0].drifters
    stop = threading.Event()
    mode = {"m": "good"}

    def feeder():
        sent_until = clock.now() - 150.0
        while not stop.is_set():
            now = clock.now()
            if now - sent_until >= 20.0:
                if mode["m"] == "good":
                    batch = fixes_at(now, drifters, SCENARIO.frame, n=1)
                else:   # two fitting drifters left, one with NaN velocity, one on land
                    batch = fixes_at(now, drifters[:2], SCENARIO.frame, n=1)
                    batch += fixes_at(now, drifters[2:3], SCENARIO.frame, n=1, bad="nan")
                    lat, lon = SCENARIO.frame.to_latlon(3000.0, 3000.0)
                    batch.append(DrifterFix(4, 1, now, lat, lon, 3000.0, 3000.0, 0.1, 0.0, 0.05, 0.0, role="fit"))
                for f in batch:
                    bus.publish(KEYS.drifter_fix(f.drifter_id), f)
                sent_until = now
            time.sleep(0.05)

    th = threading.Thread(target=feeder, daemon=True)
    th.start()
    try:
        good = fields.wait(lambda m: m.status == "ok", 120)
        assert good is not None, ff.output()[-3000:]
        mode["m"] = "bad"
        bad = fields.wait(lambda m: m.status == "insufficient_drifters", 120)
        assert bad is not None, ff.output()[-3000:]
        # the last good field stays published, with the bad window's status and detail
        with fields.lock:
            prev_ok = max((m for m in fields.items if m.status == "ok" and m.window < bad.window),
                          key=lambda m: m.window)
        assert np.array_equal(bad.u_mps, prev_ok.u_mps) and bad.t_valid_s == prev_ok.t_valid_s
        assert "need 3" in bad.detail and "on land" in bad.detail
        st = statuses.wait(lambda s: s.counters.get("windows_insufficient_drifters", 0) >= 1, 10)
        assert st is not None and st.state == "degraded"
        assert st.detail["last_window"]["status"] == "insufficient_drifters"
        assert ff.p.poll() is None      # still running
    finally:
        stop.set()
        th.join(2)
    last_ok = max((m for m in fields.items if m.status == "ok"), key=lambda m: m.window)
    assert ff.stop() == 0
    assert (state / "flow_fit_checkpoint.npz").exists()
    ff2 = services.start(*args, name="flow-fit-restarted")
    ff2.wait_for("valun flow-fit ready", 60)
    restored = bus.get_latest(KEYS.flow_field, FlowField, timeout_s=5)
    assert restored and restored[0].detail == "restored from checkpoint", ff2.output()[-3000:]
    assert restored[0].window == last_ok.window and np.array_equal(restored[0].u_mps, last_ok.u_mps)
    # with the fixes it kept and the fields it published (S and D's growth go on from them)
    m = re.search(r"restored (\d+) fixes and (\d+) published fields", ff2.output())
    assert m and int(m.group(1)) > 0 and int(m.group(2)) >= 1, ff2.output()[-3000:]

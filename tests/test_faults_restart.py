"""Killing the flow-fit (during the drift period) and the GCS (during the search) with
SIGKILL, the whole mission as real processes: the supervisor restarts both, they resume
from their checkpoints (the GCS's m, applied captures and journal; the flow-fit's last
fit and window count) and the mission completes."""
import os
import signal

import pytest

from services.mission.mission import run_mission
from tests.fault_support import short_mission

# heavy (deselected by default) since 20 Dec: a whole mission (115 s here, more on CI); with it the default suite took 1285 s on
# CI (over the 20-minute budget). The same faults are covered in the default suite at service level:
# tests/test_uav_safety.py, test_uav_flight.py (link and router outages), test_gcs_service.py and
# test_flowfit_service.py (restart from checkpoints). Run with -m heavy.
pytestmark = [pytest.mark.timeout(300), pytest.mark.heavy]


def test_gcs_and_flow_fit_killed_mid_mission_resume_from_their_checkpoints(tmp_path):
    run = tmp_path / "run"
    s = {"snaps": [], "flows": [], "killed": {}}

    def kill(ctx, name):
        c = ctx.sup.child(name)
        assert c is not None and c.state == "ready", (name, c and c.state)
        s["killed"][name] = (ctx.clock.now(), c.pid)
        s[f"commands_at_{name}_kill"] = ctx.rec.record.commands[1]
        os.killpg(c.pid, signal.SIGKILL)

    def on_tick(ctx):
        sc, now, r = ctx.scenario, ctx.clock.now(), ctx.rec.record
        snap = r.last_snapshot
        if snap is not None and (not s["snaps"] or s["snaps"][-1][0] != snap.t_s):
            s["snaps"].append((snap.t_s, snap.captures_applied, snap.eta))
        ok = [f for f in r.flows if f.status == "ok"]
        if "flow-fit" not in s["killed"] and len(ok) >= 2 and now >= sc.clock_to_unix("10:45"):
            s["flow_window_before"] = ok[-1].window
            s["flow_t_valid_before"] = ok[-1].t_valid_s
            kill(ctx, "flow-fit")
        if ("gcs" not in s["killed"] and now >= sc.mission(1).start_s + 75.0
                and s["snaps"] and s["snaps"][-1][1] >= 3):
            s["gcs_before"] = s["snaps"][-1]
            kill(ctx, "gcs")

    def on_end(ctx):
        s["statuses"] = dict(ctx.rec.record.statuses)
        s["flows"] = list(ctx.rec.record.flows)
        s["commands_end"] = ctx.rec.record.commands[1]

    metrics = run_mission(short_mission(run, search_minutes=9, detector=True, search_scale=8.0, drain_wall_s=60.0,
                                        on_tick=on_tick, on_end=on_end))
    assert set(s["killed"]) == {"flow-fit", "gcs"}, s["killed"]
    assert metrics["restarts"]["gcs"] == 1 and metrics["restarts"]["flow-fit"] == 1, metrics["restarts"]
    assert not metrics["interrupted"]

    # flow-fit: the restarted process re-published its checkpointed fit and went on
    # numbering windows from it (not from 1), fitting again from the next window
    log_ff = (run / "state" / "logs" / "flow-fit.log").read_text()
    assert log_ff.count("start 2:") == 1 and "restored the window-" in log_ff.split("start 2:")[1]
    ff = s["statuses"]["flow-fit"]
    assert ff.counters.get("restored") == 1 and ff.counters.get("fits_ok", 0) >= 1, ff.counters
    t_kill_ff = s["killed"]["flow-fit"][0]
    after = [f for f in s["flows"] if f.status == "ok" and f.t_valid_s > t_kill_ff]
    assert after, "no fit after the flow-fit restart"
    assert after[0].window > s["flow_window_before"], (after[0].window, s["flow_window_before"])

    # GCS: it came back with m and its applied captures, never from scratch
    t_kill, applied_before, eta_before = s["gcs_before"]
    restarted = [x for x in s["snaps"] if x[0] > s["killed"]["gcs"][0]]
    assert restarted, "no GCS snapshot after its restart"
    first = restarted[0]
    assert first[1] >= applied_before, (first, s["gcs_before"])
    assert first[2] >= eta_before - 0.01, (first, s["gcs_before"])
    gcs = s["statuses"]["gcs"]
    assert gcs.counters.get("restored", 0) >= 1, gcs.counters
    log_gcs = (run / "state" / "logs" / "gcs.log").read_text().split("start 2:")[1]
    assert "Traceback" not in log_gcs
    assert "restored checkpoint" in log_gcs
    # on the mission clock as it is now (the search's scale), not the first start's
    end_s = ctx_end(run)
    assert all(t <= end_s + 120.0 for t, _, _ in restarted), [t - end_s for t, _, _ in restarted]
    # the mission completed: the restarted GCS commanded the UAV again, the search went
    # on to its end and m kept being sensed
    assert s["commands_end"] >= s["commands_at_gcs_kill"] + 10, s
    assert restarted[-1][1] > first[1] and restarted[-1][2] > first[2] + 0.01, (first, restarted[-1])
    assert restarted[-1][0] >= end_s - 30.0
    assert metrics["eta_final"] > eta_before
    # ... and it found what it was looking for
    assert metrics["targets_detected"] >= 1, (metrics["targets_detected"], metrics.get("first_detection_s"))
    gcs_kill_after_start_s = s["killed"]["gcs"][0] - ctx_start(run)
    assert any(v is not None and v > gcs_kill_after_start_s for v in metrics["first_detection_s"].values()), \
        (metrics["first_detection_s"], gcs_kill_after_start_s)
    print(f"targets {metrics['targets_detected']}/{metrics['targets_total']}, "
          f"first detections {metrics.get('first_detection_s')}, eta {metrics['eta_final']:.3f}")


def ctx_start(run):
    from shared.scenario import load_scenario

    return load_scenario(run / "scenario.toml").mission(1).start_s


def ctx_end(run):
    from shared.scenario import load_scenario

    return load_scenario(run / "scenario.toml").mission(1).end_s

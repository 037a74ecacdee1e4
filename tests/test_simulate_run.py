"""`valun simulate`: deterministic seeded runs of the GCS station against the sea truth.

The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import io
import json
import math
from contextlib import redirect_stdout

import numpy as np
import pytest

from services.gcs.baselines import datum_drift, expanding_square, parallel_track, plan_pattern
from shared.domain import SeaGrid
from shared.scenario import load_scenario
from simulators.mission import run as sim


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("simcache")


@pytest.fixture(scope="module")
def prep(cache):
    sc = load_scenario()
    return sim.prepare(sc, 1, "truth", "estimate", None, cache, need_potential=True)


def test_presearch_is_the_station_run_to_the_start_and_cached(prep, cache):
    st, lw = sim.station_at_start(prep, "hedac")
    assert st.field.t_s == pytest.approx(prep.mission.start_s)
    assert st.field.eta == pytest.approx(0.0, abs=1e-9)
    assert prep.flow_label == "truth_sampled"
    assert list(cache.glob("presearch-*.pkl"))
    T_u = prep.scenario.flow.T_u_s
    assert all(b.t_valid_s - a.t_valid_s == pytest.approx(T_u) for a, b in zip(prep.windows, prep.windows[1:]))
    assert all(prep.scenario.flow.D_min_m2s <= w.D_m2s <= prep.scenario.flow.D_max_m2s for w in prep.windows)
    # the GCS's leeway came from the weather station's wind through the declared category,
    # never from the truth windage; it is in force and adds its uncertainty to D
    assert lw is not None and lw.last is not None
    le, ln = st.leeway_now(prep.mission.start_s)
    assert math.hypot(le, ln) > 0.005
    truth_lw = prep.truth.leeway_mps()
    assert (le, ln) != pytest.approx(truth_lw)
    assert st.timeline.leeway_at(st.timeline.k).D_add_m2s > 0
    # the mass moved with the flow + leeway from the deployment circle
    g = prep.scenario.grid
    X, _ = g.meshgrid()
    f = st.field
    dep = prep.scenario.deployment(prep.mission.deployment)
    cx0, _ = prep.scenario.frame.to_enu(dep.center.lat, dep.center.lon)
    assert abs((f.m * X).sum() / f.total - cx0) > 20.0
    # a second prepare is the memo; the disk cache gives the same start
    sim._MEMO.clear()
    again = sim.prepare(prep.scenario, 1, "truth", "estimate", None, cache)
    assert np.array_equal(again.start["field"].m, prep.start["field"].m)


def test_hedac_run_is_deterministic_and_detects(prep):
    a = sim.run_seed(prep, "hedac", 3, duration_s=240.0)
    b = sim.run_seed(prep, "hedac", 3, duration_s=240.0)
    for k in ("targets_detected", "eta_final", "first_detection_s", "timeline"):
        assert a[k] == b[k]
    assert a["eta_final"] > 0.05
    assert a["targets_total"] == 4
    assert len(a["uavs"]) == 2
    for u in a["uavs"]:
        assert u["search_s"] + u["transit_s"] == pytest.approx(240.0)
        assert u["images"] == 80
    assert a["min_uav_separation_m"] >= prep.scenario.hedac.min_clearance_m
    c = sim.run_seed(prep, "hedac", 4, duration_s=240.0)
    assert c["eta_final"] == pytest.approx(a["eta_final"])   # m does not depend on the targets
    assert a["counters"]["captures_applied"] == 160


@pytest.mark.parametrize("strategy", ["lawnmower", "expanding_square", "adaptive"])
def test_baselines_fly_through_the_same_station(prep, strategy):
    r = sim.run_seed(prep, strategy, 1, duration_s=300.0)
    assert r["eta_final"] > 0.02
    assert all(u["images"] == 100 for u in r["uavs"])
    assert r["pattern_layouts"] >= 1


def test_true_detection_probability_differs_from_the_modelled_r(cache):
    # the camera never detects (true p = 0) while m assumes r: m still drains, nothing is found
    sc = sim.variant(load_scenario(), detection_prob=0.0)
    p = sim.prepare(sc, 1, "truth", "estimate", None, cache)
    r = sim.run_seed(p, "hedac", 3, duration_s=240.0)
    assert r["detection_prob_true"] == 0.0 and r["recall_modelled"] > 0.5
    assert r["targets_detected"] == 0 and r["eta_final"] > 0.05


def test_cli_json_monte_carlo(cache):
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = sim.main(["--scenario", "valun_bay", "--mission", "1", "--strategy", "hedac", "--seeds", "1..2",
                       "--flow", "truth", "--duration-s", "60", "--json", "--no-tracks", "--cache-dir", str(cache)])
    assert rc == 0
    out = json.loads(buf.getvalue())
    for key in ("targets_total", "targets_detected", "eta_final", "strategy", "per_seed"):
        assert key in out
    assert out["strategy"] == "hedac" and out["seeds"] == [1, 2]
    assert out["targets_detected"] == pytest.approx(np.mean([r["targets_detected"] for r in out["per_seed"]]))
    assert "track" not in out["per_seed"][0]["uavs"][0]


def test_cli_rejects_bad_seeds():
    assert sim.main(["--seeds", "5..2"]) == 2


def test_pattern_geometry():
    g = SeaGrid(0.0, 0.0, 20.0, 100, 100, np.ones((100, 100), bool))
    X, Y = g.meshgrid()
    m = np.where((np.abs(X - 1000) < 400) & (np.abs(Y - 1000) < 200), 1.0, 0.0)
    m /= m.sum()
    pats = parallel_track(m, g, [np.array([0.0, 0.0]), np.array([2000.0, 2000.0])], [1, 2], 95.0, 0.0)
    legs = np.concatenate([p.waypoints for p in pats])
    # legs along the long (east-west) axis, 95 m apart across it, all inside the area
    ys = np.unique(np.round(legs[:, 1], 3))
    assert np.allclose(np.diff(ys), 95.0)
    assert legs[:, 0].min() == pytest.approx(600.0, abs=1.0) and legs[:, 0].max() == pytest.approx(1400.0, abs=1.0)
    assert ys.min() >= 800 and ys.max() <= 1200
    assert len(ys) == math.ceil(400 / 95.0)
    # UAV 1 (south-west) flies the southern strip, starting at its end nearer to it
    p1 = next(p for p in pats if p.uav_id == 1)
    assert p1.waypoints[:, 1].max() <= 1000
    assert np.hypot(*(p1.waypoints[0] - [0, 0])) < np.hypot(*(p1.waypoints[1] - [0, 0]))
    sq = expanding_square(m, g, [1, 2], 95.0, 0.0)
    w = sq[0].waypoints
    seg = np.hypot(*np.diff(w, axis=0).T)
    assert seg[:4] == pytest.approx([95.0, 95.0, 190.0, 190.0])
    assert w[0] == pytest.approx([1000.0, 1000.0], abs=15.0)
    # the second UAV's square is turned by 45 degrees
    d = sq[1].waypoints[1] - sq[1].waypoints[0]
    assert math.degrees(math.atan2(d[0], d[1])) == pytest.approx(45.0)


def test_parallel_track_starts_at_the_highest_probability_end():
    g = SeaGrid(0.0, 0.0, 20.0, 100, 100, np.ones((100, 100), bool))
    X, Y = g.meshgrid()
    box = (np.abs(X - 1000) < 400) & (np.abs(Y - 1000) < 200)
    m = np.where(box, 1.0 + (Y > 1000) * 3.0, 0.0)     # the northern half holds 3/4 of m
    m /= m.sum()
    (p,) = parallel_track(m, g, [np.array([0.0, 0.0])], [1], 95.0, 0.0, area_fraction=1.0)
    assert p.waypoints[0][1] > 1100 and p.waypoints[-1][1] < 900


def test_plan_pattern_is_drift_compensated_and_timed():
    g = SeaGrid(0.0, 0.0, 20.0, 100, 100, np.ones((100, 100), bool))
    X, Y = g.meshgrid()
    m = np.where((np.abs(X - 1000) < 400) & (np.abs(Y - 1000) < 200), 1.0, 0.0)
    m /= m.sum()
    u, v = np.full(g.shape, 0.1), np.full(g.shape, -0.05)
    assert datum_drift(m, g, u, v) == pytest.approx((0.1, -0.05))
    still = plan_pattern("lawnmower", g, m, None, None, [(1, 0.0, 0.0, 8.0)], 100.0, 95.0)[1]
    moving = plan_pattern("lawnmower", g, m, u, v, [(1, 0.0, 0.0, 8.0)], 100.0, 95.0)[1]
    assert len(still) == len(moving) and still[0][0] > 100.0
    times = np.array([w[0] for w in moving])
    assert np.all(np.diff(times) > 0)
    for (t, x, y), (_, xs, ys) in zip(moving, still):
        # each waypoint drifted with the datum to the time it is reached
        assert x - xs == pytest.approx(0.1 * (t - 100.0), abs=1.0)
        assert y - ys == pytest.approx(-0.05 * (t - 100.0), abs=1.0)
    sq = plan_pattern("expanding_square", g, m, u, v, [(1, 0.0, 0.0, 8.0), (2, 50.0, 0.0, 8.0)], 100.0, 95.0)
    assert set(sq) == {1, 2}


def test_failed_captures_change_nothing(prep):
    # the paper's mission 1: one camera failing; here UAV 2 never captures
    r = sim.run_seed(prep, "lawnmower", 1, capture_success={2: 0.0}, duration_s=300.0)
    u1, u2 = r["uavs"]
    assert u2["images_failed"] == u2["images"] == 100 and u1["images_failed"] == 0
    alone = sim.run_seed(prep, "lawnmower", 1, duration_s=300.0)
    assert r["eta_final"] < alone["eta_final"]
    assert sim._parse_capture_success("2:0.1,1:1") == {2: 0.1, 1: 1.0}


def test_adaptive_pattern_covers_for_a_failing_camera(prep):
    r = sim.run_seed(prep, "adaptive", 1, capture_success={2: 0.0}, duration_s=300.0)
    # laid at the start, and again once UAV 2's camera was found failing
    assert r["pattern_layouts"] >= 2


def test_detector_in_the_loop_renders_and_detects():
    from shared.messages import ImageCapture
    from simulators.mission.detect_loop import DetectorInLoop

    sc = load_scenario()
    det = DetectorInLoop(sc, 1)
    xy = sc.target_positions_m("A")
    lat, lon = sc.frame.to_latlon(*(xy[0] + [4.0, -3.0]))
    hits = det(ImageCapture(1, "1-1", 1, 0.0, lat, lon, 75.0, np.zeros(0), 30.0, True), xy)
    assert hits.tolist() == [True, False, False, False] and det.rendered == 1
    lat, lon = sc.frame.to_latlon(*(xy.mean(axis=0) + [0.0, 2000.0]))     # no target in view: not rendered
    assert not det(ImageCapture(1, "1-2", 2, 3.0, lat, lon, 75.0, np.zeros(0), 30.0, True), xy).any()
    assert det.rendered == 1


def test_hedac_sends_a_failing_camera_home(prep):
    r = sim.run_seed(prep, "hedac", 1, capture_success={2: 0.0}, duration_s=300.0)
    assert r["counters"]["camera_failed_sent_home"] == 1
    u1, u2 = r["uavs"]
    assert u2["final_mode"] in ("return", "landed") and u1["final_mode"] == "search"
    assert u2["search_s"] < 200.0


def test_fit_windows_are_the_flow_fit_services_windows_on_simulated_fixes():
    """``--flow fit`` runs the service's windows core (services.flow_fit.windows) at whole
    multiples of T_u on noisy simulated fixes: S is the previous field's drift error at
    the drifters' measured fixes, with the per-cell D and D's growth exponent."""
    from simulators.sea.truth import SeaTruthModel

    sc = load_scenario()
    truth = SeaTruthModel(sc)
    T_u = float(sc.flow.T_u_s)
    t0 = sc.deployment("A").time_s
    windows, label = sim.build_flow_windows(sc, truth, t0, t0 + 2 * T_u + 1.0, "fit", fit_budget_s=20.0)
    assert label == "fit" and len(windows) == 2
    assert all(w.t_valid_s % T_u == 0 and w.t_valid_s > t0 for w in windows)
    assert [w.window for w in windows] == [1, 2] and all(w.status == "ok" for w in windows)
    first, second = windows
    assert math.isnan(first.S_m) and math.isfinite(second.S_m) and second.S_m > 0
    assert second.D_field_m2s.shape == sc.grid.shape and np.all(second.D_field_m2s[sc.grid.sea] > 0)
    assert second.D_growth_exponent == 2.0            # no field an hour old yet: ballistic
    assert second.n_fit >= sc.flow.min_fit_drifters and second.validation_error_mps > 0

"""`valun simulate`: deterministic seeded runs of the GCS cores against the sea truth."""
from __future__ import annotations

import io
import json
import math
from contextlib import redirect_stdout

import numpy as np
import pytest

from services.gcs.baselines import expanding_square, parallel_track
from services.gcs.field import ProbabilityField
from shared.domain import SeaGrid
from shared.scenario import load_scenario
from simulators.mission import run as sim


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("simcache")


@pytest.fixture(scope="module")
def prep(cache):
    sc = load_scenario()
    return sim.prepare(sc, 1, "truth", True, "tvd", cache, need_potential=True)


def test_presearch_is_evolved_and_cached(prep, cache):
    assert prep.field_at_start.t_s == pytest.approx(prep.mission.start_s)
    assert prep.field_at_start.eta == pytest.approx(0.0, abs=1e-9)
    assert prep.flow_label == "truth_sampled"
    assert list(cache.glob("presearch-*.npz"))
    T_u = prep.scenario.flow.T_u_s
    assert all(b.t_start_s - a.t_start_s == pytest.approx(T_u) for a, b in zip(prep.windows, prep.windows[1:]))
    assert all(prep.scenario.flow.D_min_m2s <= w.D_m2s <= prep.scenario.flow.D_max_m2s for w in prep.windows)
    # the mass moved with the flow + leeway from the deployment circle
    g = prep.scenario.grid
    X, Y = g.meshgrid()
    f = prep.field_at_start
    cx = (f.m * X).sum() / f.total
    d0 = prep.m0
    assert abs(cx - (d0 * X).sum()) > 20.0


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
    assert a["compute_ms_per_step"]["step"]["median"] > 0


@pytest.mark.parametrize("strategy", ["lawnmower", "expanding_square"])
def test_baselines_fly_through_the_same_sensing(prep, strategy):
    r = sim.run_seed(prep, strategy, 1, duration_s=300.0)
    assert r["eta_final"] > 0.02
    assert all(u["images"] == 100 for u in r["uavs"])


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
    # each UAV starts at the corner of its strip nearest to it
    assert np.hypot(*(pats[0].waypoints[0] - [0, 0])) < np.hypot(*(pats[0].waypoints[-1] - [0, 0]))
    sq = expanding_square(m, g, [1, 2], 95.0, 0.0)
    w = sq[0].waypoints
    seg = np.hypot(*np.diff(w, axis=0).T)
    assert seg[:4] == pytest.approx([95.0, 95.0, 190.0, 190.0])
    assert w[0] == pytest.approx([1000.0, 1000.0], abs=15.0)
    # the second UAV's square is turned by 45 degrees
    d = sq[1].waypoints[1] - sq[1].waypoints[0]
    assert math.degrees(math.atan2(d[0], d[1])) == pytest.approx(45.0)


def test_evolve_swaps_flow_windows():
    g = SeaGrid(0.0, 0.0, 20.0, 60, 20, np.ones((20, 60), bool))
    X, Y = g.meshgrid()
    m = np.exp(-((X - 300) ** 2 + (Y - 200) ** 2) / (2 * 40.0 ** 2))
    f = ProbabilityField(g, m / m.sum())
    w = [sim.FlowWindow(0.0, np.full(g.shape, 0.2, np.float32), np.zeros(g.shape, np.float32), 0.0, 0.0),
         sim.FlowWindow(1000.0, np.full(g.shape, -0.1, np.float32), np.zeros(g.shape, np.float32), 0.0, 0.0)]
    sim.evolve(f, w, 2000.0)
    cx = (f.m * X).sum() / f.total
    assert cx == pytest.approx(300 + 200 - 100, abs=2.0)


def test_failed_captures_change_nothing(prep):
    # the paper's mission 1: one camera failing; here UAV 2 never captures
    r = sim.run_seed(prep, "lawnmower", 1, capture_success={2: 0.0}, duration_s=300.0)
    u1, u2 = r["uavs"]
    assert u2["images_failed"] == u2["images"] == 100 and u1["images_failed"] == 0
    alone = sim.run_seed(prep, "lawnmower", 1, duration_s=300.0)
    assert r["eta_final"] < alone["eta_final"]
    assert sim._parse_capture_success("2:0.1,1:1") == {2: 0.1, 1: 1.0}

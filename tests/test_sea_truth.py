"""Sea truth core: zero flow on land and through the coast, sensible speeds, RK4
advection (converged, stranding, leeway), deterministic."""
import numpy as np
import pytest

from shared.scenario import load_scenario
from simulators.sea.truth import Drift, SeaTruthModel


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("valun_bay")


@pytest.fixture(scope="module")
def model(scenario):
    return SeaTruthModel(scenario)


def t0(scenario):
    return scenario.drifter_deployments[0].time_s


def test_speeds_and_land(model, scenario):
    g = scenario.grid
    u, v = model.velocity_on_grid(t0(scenario))
    assert u.shape == g.shape and v.shape == g.shape
    speed = np.hypot(u, v)
    assert np.all(speed[~g.sea] == 0.0)
    sea_speed = speed[g.sea]
    assert 0.02 < sea_speed.mean() < 0.15
    assert sea_speed.max() < 0.5
    assert np.all(np.isfinite(sea_speed))


def test_no_flow_through_coast(model, scenario):
    """Sample just seaward of the coast: the normal (into-land) component is a small
    fraction of the along-coast one."""
    g = scenario.grid
    d = g.distance_to_coast_m
    j, i = np.nonzero((d > 0) & (d <= g.cell_m * 1.01))  # sea cells touching land
    X, Y = g.meshgrid()
    dx, dy = np.gradient(d, g.cell_m)[1], np.gradient(d, g.cell_m)[0]
    n = np.hypot(dx, dy)[j, i]
    ok = n > 0.5
    nx_, ny_ = dx[j, i][ok] / n[ok], dy[j, i][ok] / n[ok]
    for t in (t0(scenario), t0(scenario) + 7000.0):
        u, v = model.velocity(X[j, i][ok], Y[j, i][ok], t)
        normal = u * nx_ + v * ny_
        tangential = -u * ny_ + v * nx_
        assert np.sqrt(np.mean(normal ** 2)) < 0.25 * np.sqrt(np.mean(tangential ** 2)) + 1e-3


def test_divergence_small_away_from_coast(model, scenario):
    """The stream-function parts are divergence-free; only the tide (tapered at the
    coast) diverges, and only near the coast."""
    g = scenario.grid
    u, v = model.velocity_on_grid(t0(scenario) + 1234.0)
    div = np.gradient(u, g.cell_m, axis=1) + np.gradient(v, g.cell_m, axis=0)
    far = g.distance_to_coast_m > 1500
    speed_scale = 0.05 / g.cell_m
    assert np.sqrt(np.mean(div[far] ** 2)) < 0.05 * speed_scale


def test_time_varying_and_deterministic(scenario, model):
    x, y = np.array([-500.0, 1600.0]), np.array([1300.0, -1400.0])
    a = np.stack(model.velocity(x, y, t0(scenario)))
    b = np.stack(model.velocity(x, y, t0(scenario) + 3 * 3600))
    assert np.abs(a - b).max() > 1e-3
    again = SeaTruthModel(scenario)
    np.testing.assert_array_equal(a, np.stack(again.velocity(x, y, t0(scenario))))
    other = SeaTruthModel(scenario, seed=123)
    assert np.abs(a - np.stack(other.velocity(x, y, t0(scenario)))).max() > 1e-4


def test_broadcast(model, scenario):
    u, v = model.velocity(np.zeros((3, 1)), np.linspace(-1000, 1000, 4)[None, :], t0(scenario))
    assert u.shape == (3, 4) and v.shape == (3, 4)
    u, v = model.velocity(100.0, 200.0, t0(scenario) + np.arange(5) * 600.0)
    assert u.shape == (5,)


def test_rk4_converged(model, scenario):
    ids, xy0, t_dep = model.drifter_start("A")
    a = model.advect(xy0, t_dep, 1800.0)  # default step
    b = model.advect(xy0, t_dep, 1800.0, step_s=5.0)
    assert np.abs(a - b).max() < 0.5  # metres
    moved = np.hypot(*(a - xy0).T)
    assert moved.max() > 20.0


def test_stranded_stay_and_leeway(model, scenario):
    g = scenario.grid
    X, Y = g.meshgrid()
    land = np.argwhere(~g.sea & (X > -3000) & (X < 3000) & (Y > -3500) & (Y < 3500))[0]
    p_land = np.array([[X[tuple(land)], Y[tuple(land)]]])
    out = model.advect(p_land, t0(scenario), 3600.0, windage=True)
    np.testing.assert_array_equal(out, p_land)
    # a target with leeway drifts apart from a drifter released at the same point
    _, txy, tdep = model.target_start("A")
    drifter = model.advect(txy, tdep, 3600.0, windage=False)
    target = model.advect(txy, tdep, 3600.0, windage=True)
    lu, lv = model.leeway_mps()
    sep = target - drifter
    assert np.all(np.hypot(*sep.T) > 0.5 * 3600 * np.hypot(lu, lv))
    # a target pushed onto the coast by a strong wind strands and stays
    windy = SeaTruthModel(scenario)
    object.__setattr__(windy, "params", windy.params.__class__(**{**windy.params.__dict__, "windage": 1.0}))
    out = windy.advect(txy, tdep, 3 * 3600.0, windage=True)
    assert windy.on_land(out[:, 0], out[:, 1]).all()
    later = windy.advect(out, tdep + 3 * 3600.0, 3600.0, windage=True)
    np.testing.assert_array_equal(later, out)


def test_tracks_and_drift_agree(model, scenario):
    ids, xy0, t_dep = model.drifter_start("A")
    times = t_dep + np.array([0.0, 600.0, 1200.0])
    ids2, tracks = model.drifter_tracks("A", times)
    assert list(ids2) == list(ids) and tracks.shape == (3, len(ids), 2)
    np.testing.assert_allclose(tracks[0], xy0)
    drift = Drift(model, ids, xy0, t_dep)
    drift.at(t_dep + 600.0)
    np.testing.assert_allclose(drift.at(t_dep + 1200.0), tracks[2], atol=1e-6)
    _, ppos = model.drifter_positions("A", t_dep + 1200.0)
    np.testing.assert_allclose(ppos, tracks[2])


@pytest.mark.parametrize("part, zeroed, lo", [("noise_velocity_on_grid", "noise_speed_mps", 0.5),
                                               ("tide_velocity_on_grid", "tidal_amp_mps", 0.0)])
def test_a_part_alone_is_what_a_truth_without_it_lacks(model, scenario, part, zeroed, lo):
    """noise_velocity_on_grid is exactly the random small-scale current, tide_velocity_on_grid
    the tidal current: the same truth with that part's speed 0 (same seed, so the same eddy,
    noise and tide phases) is the difference."""
    import dataclasses
    other = SeaTruthModel(dataclasses.replace(scenario, truth=dataclasses.replace(scenario.truth, **{zeroed: 0.0})))
    t = t0(scenario) + 777.0
    u, v = model.velocity_on_grid(t)
    pu, pv = getattr(model, part)(t)
    ou, ov = other.velocity_on_grid(t)
    np.testing.assert_allclose(u - pu, ou, atol=1e-12)
    np.testing.assert_allclose(v - pv, ov, atol=1e-12)
    assert np.all(pu[~scenario.grid.sea] == 0.0) and np.all(pv[~scenario.grid.sea] == 0.0)
    rms = float(np.sqrt(np.mean(pu[scenario.grid.sea] ** 2 + pv[scenario.grid.sea] ** 2)))
    assert lo * getattr(scenario.truth, zeroed) < rms < 2.0 * getattr(scenario.truth, zeroed)


def test_the_tide_oscillates_with_its_period(model, scenario):
    t = t0(scenario) + 777.0
    tu, tv = model.tide_velocity_on_grid(t)
    hu, hv = model.tide_velocity_on_grid(t + model.params.tidal_period_s / 2)
    np.testing.assert_allclose(hu, -tu, atol=1e-12)
    np.testing.assert_allclose(hv, -tv, atol=1e-12)
    assert 0.0 < float(np.max(np.hypot(tu, tv))) <= scenario.truth.tidal_amp_mps + 1e-12


def test_the_components_sum_to_the_truth_and_the_eddy_is_the_eddy(model, scenario):
    import dataclasses
    t = t0(scenario) + 777.0
    parts = model.components_on_grid(t)
    assert set(parts) == {"circulation", "eddy", "random", "tide"}
    u, v = model.velocity_on_grid(t)
    np.testing.assert_allclose(sum(p[0] for p in parts.values()), u, atol=1e-12)
    np.testing.assert_allclose(sum(p[1] for p in parts.values()), v, atol=1e-12)
    sea = scenario.grid.sea
    assert float(np.sqrt(np.mean(parts["eddy"][0][sea] ** 2 + parts["eddy"][1][sea] ** 2))) > 0.1 * scenario.truth.eddy_speed_mps
    calm = SeaTruthModel(dataclasses.replace(scenario, truth=dataclasses.replace(scenario.truth, eddy_speed_mps=0.0)))
    eu, ev = calm.components_on_grid(t)["eddy"]
    assert float(np.max(np.abs(eu))) < 1e-12 and float(np.max(np.abs(ev))) < 1e-12

"""IDW of the drifters' velocities (services/flow_fit/interpolate.py) and its blend with the
surrogate in the default estimate."""
import numpy as np
import pytest

from shared.scenario import load_scenario
from services.flow_fit.interpolate import (coast_consistent, idw_field, idw_points, idw_power_cv,
                                           loo_choice)


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("valun_bay")


def test_idw_is_exact_at_the_drifters_and_a_convex_combination_between():
    xs, ys = np.array([0.0, 500.0, 0.0]), np.array([0.0, 0.0, 800.0])
    us, vs = np.array([0.1, -0.05, 0.02]), np.array([0.0, 0.03, -0.08])
    u, v = idw_points(xs, ys, us, vs, 2.0, xs, ys)
    np.testing.assert_allclose(u, us, atol=1e-6)
    np.testing.assert_allclose(v, vs, atol=1e-6)
    X, Y = np.meshgrid(np.linspace(-2000, 2000, 41), np.linspace(-2000, 2000, 41))
    u, v = idw_points(xs, ys, us, vs, 1.5, X, Y)
    assert u.shape == X.shape
    assert us.min() - 1e-12 <= u.min() and u.max() <= us.max() + 1e-12
    assert vs.min() - 1e-12 <= v.min() and v.max() <= vs.max() + 1e-12
    # far away every drifter weighs about the same: the mean
    u_far, _ = idw_points(xs, ys, us, vs, 1.0, np.array([1e7]), np.array([1e7]))
    assert u_far[0] == pytest.approx(us.mean(), abs=1e-4)


def test_power_is_chosen_by_leave_one_drifter_out():
    # a linear field sampled on a line: the held-out middle drifters are best predicted by
    # their nearest neighbours (high power), as the cross-validation's own score says
    xs = np.linspace(0.0, 4000.0, 9)
    ys = np.zeros(9)
    us, vs = 1e-5 * xs, np.zeros(9)
    p, score = idw_power_cv(xs, ys, us, vs)
    scores = {q: loo_choice(xs, ys, us, vs, idw_points, (q,))[1] for q in (1.0, 1.5, 2.0, 3.0, 4.0)}
    assert score == pytest.approx(min(scores.values()))
    assert scores[p] == pytest.approx(score)
    assert p == 4.0


def test_idw_on_the_grid_has_no_flow_through_the_coast_and_none_on_land(scenario):
    g = scenario.grid
    X, Y = g.meshgrid()
    # a uniform current pointing everywhere: the coast-normal part goes at the coast
    u0, v0 = np.full(g.shape, 0.1), np.full(g.shape, 0.05)
    u, v = coast_consistent(g, u0, v0)
    assert np.all(u[~g.sea] == 0) and np.all(v[~g.sea] == 0)
    d = g.distance_to_coast_m
    dy, dx = np.gradient(d, g.cell_m)
    nrm = np.hypot(dx, dy)
    coastal = g.sea & (d < 30.0) & (nrm > 0.5)
    assert coastal.sum() > 50
    nx, ny = dx / np.where(nrm > 0, nrm, 1), dy / np.where(nrm > 0, nrm, 1)
    normal_before = np.abs(u0 * nx + v0 * ny)[coastal]
    normal_after = np.abs(u * nx + v * ny)[coastal]
    assert np.median(normal_after) < 0.35 * np.median(normal_before)
    # far from the coast the field is untouched
    open_sea = g.sea & (d > 800.0)
    np.testing.assert_allclose(u[open_sea], 0.1, atol=1e-3)
    # the grid field and the point evaluation agree (the fitted values match the field)
    xs, ys = np.array([0.0, 600.0, -400.0]), np.array([0.0, 300.0, 900.0])
    assert all(g.is_sea(x, y) for x, y in zip(xs, ys))
    us, vs = np.array([0.1, 0.0, -0.05]), np.array([0.02, 0.06, 0.0])
    gu, gv = idw_field(g, xs, ys, us, vs, 2.0)
    j, i = g.cell_index(X[200, 180], Y[200, 180])
    pu, pv = idw_field(g, xs, ys, us, vs, 2.0, np.array([X[200, 180]]), np.array([Y[200, 180]]))
    if g.sea[j, i]:
        assert pu[0] == pytest.approx(gu[200, 180], abs=1e-9) and pv[0] == pytest.approx(gv[200, 180], abs=1e-9)


def test_idw_held_out_errors_are_the_leave_one_out_residuals():
    from services.flow_fit.interpolate import idw_held_out_errors, idw_points

    rng = np.random.default_rng(2)
    xs, ys = rng.uniform(0, 2000, 7), rng.uniform(0, 2000, 7)
    us, vs = rng.normal(0, 0.1, 7), rng.normal(0, 0.1, 7)
    e = idw_held_out_errors(xs, ys, us, vs, 2.0)
    k = np.arange(7) != 3
    pu, pv = idw_points(xs[k], ys[k], us[k], vs[k], 2.0, xs[3:4], ys[3:4])
    assert np.allclose(e[3], (us[3] - pu[0], vs[3] - pv[0]))


def test_blend_weight_cv_follows_the_held_out_errors_and_shrinks_to_the_prior():
    from services.flow_fit.interpolate import blend_weight_cv

    rng = np.random.default_rng(5)
    n = 9
    small, big = rng.normal(0, 0.002, (n, 2)), rng.normal(0, 0.05, (n, 2))
    assert blend_weight_cv(small, big, 0.5)[0] == 0.0        # the model far better: no IDW
    assert blend_weight_cv(big, small, 0.5)[0] == 1.0        # IDW far better: IDW alone
    # errors of one size and independent: the mean is best, the prior among the near-best
    a, b = rng.normal(0, 0.02, (n, 2)), rng.normal(0, 0.02, (n, 2))
    w, scores = blend_weight_cv(a, b, 0.5)
    assert w == 0.5 and set(scores) == {0.0, 0.25, 0.5, 0.75, 1.0}
    assert blend_weight_cv(a[:2], b[:2], 0.25)[0] == 0.25    # too few drifters to choose: the prior

"""The current below the surrogate's scale: the two-scale correction prior (residual.SumGP
with fit.small_scale_prior), and the bench's bound that
kriges the truth's random current under its own law (bench.kriged_random_bound)."""
import dataclasses

import numpy as np
import pytest

from shared.scenario import load_scenario
from services.flow_fit.fit import small_scale_prior
from services.flow_fit.residual import StreamGP, SumGP


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("valun_bay")


XS, YS = np.array([0.0, 600.0, -500.0, 200.0, 900.0]), np.array([0.0, 400.0, 800.0, -900.0, -300.0])


def test_sum_prior_is_the_sum_of_its_parts_and_conditions_like_one_prior(scenario):
    g = scenario.grid
    assert np.all(g.is_sea(XS, YS))
    big, small = StreamGP(g, 1200.0, 0.03), StreamGP(g, 350.0, 0.012)
    both = SumGP(big, small)
    assert both.kind == "stream+stream"
    np.testing.assert_allclose(both.cov(XS, YS, XS[:2], YS[:2]),
                               big.cov(XS, YS, XS[:2], YS[:2]) + small.cov(XS, YS, XS[:2], YS[:2]))
    pu, pv = both.prior_var(XS, YS)
    np.testing.assert_allclose(pu, big.prior_var(XS, YS)[0] + small.prior_var(XS, YS)[0])
    ru, rv = np.array([0.03, -0.01, 0.02, 0.0, 0.01]), np.array([0.0, 0.02, -0.015, 0.01, -0.01])
    post = both.condition(XS, YS, ru, rv, 1e-6)
    mu, mv = post.mean(XS, YS)
    assert np.abs(mu - ru).max() < 2e-3 and np.abs(mv - rv).max() < 2e-3     # exact-ish at the drifters
    vu, vv = post.var(XS + 1500.0, YS)
    assert np.all(vu <= pu + 1e-12)


def test_small_scale_prior_is_off_at_zero_spread_and_shapes_the_correction_between_drifters(scenario):
    g = scenario.grid
    fl = scenario.flow
    assert small_scale_prior(g, dataclasses.replace(fl, fit_small_scale_sigma_mps=0.0)) is None
    prior = small_scale_prior(g, dataclasses.replace(fl, fit_small_scale_sigma_mps=0.012,
                                                     fit_small_scale_length_m=400.0))
    assert isinstance(prior, StreamGP) and prior.L == 400.0 and prior.sigma == 0.012
    # a residual seen at one drifter: the long-scale prior alone carries it far, the sum of the
    # two keeps the part the short scale explains near that drifter
    big = StreamGP(g, 1200.0, 0.01)
    ru, rv = np.array([0.03, 0.0, 0.0, 0.0, 0.0]), np.zeros(5)
    one = big.condition(XS, YS, ru, rv, 1e-6)
    two = SumGP(big, prior).condition(XS, YS, ru, rv, 1e-6)
    near = one.mean(XS[:1] + 100.0, YS[:1])[0][0], two.mean(XS[:1] + 100.0, YS[:1])[0][0]
    assert near[0] > 0.01 and near[1] > 0.01                                   # both follow it near it
    far_x, far_y = np.array([300.0]), np.array([-400.0])                    # between the drifters
    assert abs(two.mean(far_x, far_y)[0][0]) < abs(one.mean(far_x, far_y)[0][0])


def test_kriged_bound_knows_the_smooth_truth_and_interpolates_the_random_current(scenario):
    from simulators.sea.truth import SeaTruthModel
    from services.flow_fit.bench import kriged_random_bound

    g = scenario.grid
    truth = SeaTruthModel(scenario)
    t = scenario.missions[0].start_s
    tu, tv = truth.velocity_on_grid(t)
    nu, nv = truth.noise_velocity_on_grid(t)
    us, vs = g.bilinear(tu, XS, YS), g.bilinear(tv, XS, YS)            # exact samples of the truth
    ku, kv = kriged_random_bound(truth, g, t, XS, YS, us, vs, np.zeros(len(XS)))
    assert np.all(ku[~g.sea] == 0) and np.all(kv[~g.sea] == 0)
    np.testing.assert_allclose(g.bilinear(ku, XS, YS), us, atol=2e-3)    # exact-ish at the samples
    np.testing.assert_allclose(g.bilinear(kv, XS, YS), vs, atol=2e-3)
    # no samples: the truth without its random current
    ou, ov = kriged_random_bound(truth, g, t, [], [], [], [], [])
    np.testing.assert_allclose(ou, np.where(g.sea, tu - nu, 0.0))
    # near the samples the kriged estimate is closer to the truth than the smooth truth alone
    X, Y = g.meshgrid()
    d = np.min(np.hypot(X[..., None] - XS, Y[..., None] - YS), axis=-1)
    near = g.sea & (d < 150.0)
    err_k = np.mean((ku - tu)[near] ** 2 + (kv - tv)[near] ** 2)
    err_s = np.mean((ou - tu)[near] ** 2 + (ov - tv)[near] ** 2)
    assert err_k < 0.5 * err_s


def test_bench_bounds_only_runs_no_fit_and_flow_set_changes_a_setting(tmp_path, capsys):
    import json

    from services.flow_fit.bench import main, with_flow_settings

    sc = with_flow_settings(load_scenario("valun_bay"), ["fit_small_scale_sigma_mps=0.02", "fit_time_trend=false",
                                                         "ensemble_members=4"])
    assert sc.flow.fit_small_scale_sigma_mps == 0.02 and sc.flow.fit_time_trend is False
    assert sc.flow.ensemble_members == 4 and isinstance(sc.flow.ensemble_members, int)
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        with_flow_settings(sc, ["no_such_setting=1"])
    out = tmp_path / "b.json"
    assert main(["--bounds-only", "--truths", "1", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    methods = doc["per_truth"][0]["methods"]
    assert "default" not in methods and "paper" not in methods and "default_sequence" not in methods
    for m in ("idw", "zero", "rbf", "idw_sequence", "bound_truth_without_random_kriged", "bound_truth_kriged_sequence"):
        assert m in methods
    assert "goals" not in doc and "bound_truth_without_random_kriged" in doc["goals_on_bounds"]
    # the random current, kriged from the drifters, helps the bound at 10 minutes on this truth
    assert (methods["bound_truth_without_random_kriged"]["position_error_10min_m"]
            < methods["bound_truth_without_random"]["position_error_10min_m"])
    capsys.readouterr()

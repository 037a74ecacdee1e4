"""The default estimate's parts: time-trend samples, the cross-validated choice, the
divergence-free coast-consistent residual correction, the bootstrap spread, the per-cell
D and the m field that takes it, and the calibration measure."""
import math

import numpy as np
import pytest

from shared.messages import DrifterFix, FlowField, decode, encode
from shared.scenario import load_scenario
from services.flow_fit.fit import (DrifterSamples, cv_choose, fit_flow, grid_spec, sample_drifters)
from services.flow_fit.residual import StreamGP
from services.flow_fit.uncertainty import diffusion_field, diffusion_for_fit, drift_particles, region_rank


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("valun_bay")


def _samples(xs, ys, ve, vn):
    n = len(xs)
    return DrifterSamples(np.arange(1, n + 1), np.array(["fit"] * n), np.asarray(xs, float), np.asarray(ys, float),
                          np.asarray(ve, float), np.asarray(vn, float), np.zeros(n), {}, np.full(n, 0.002))


def test_time_trend_sample_is_the_velocity_at_the_last_fix(scenario):
    x0, y0 = 0.0, 0.0
    assert scenario.grid.is_sea(x0, y0)
    fixes = []
    for k in range(61):                       # 600 s of fixes, the current turning steadily
        t = 1000.0 + 10.0 * k
        ve, vn = 0.05 + 1e-4 * (t - 1000.0), -0.02
        lat, lon = scenario.frame.to_latlon(x0, y0)
        fixes.append(DrifterFix(1, 1, t, lat, lon, x0, y0, 0.0, 0.0, ve, vn))
    s = sample_drifters(scenario, fixes)
    assert s.ve_mps[0] == pytest.approx(0.05 + 0.06, abs=1e-9)       # at t = 1600, not the mean 0.08
    assert s.dve_dt_mps2[0] == pytest.approx(1e-4, abs=1e-12) and s.dvn_dt_mps2[0] == pytest.approx(0.0, abs=1e-12)
    avg = sample_drifters(scenario, fixes, trend=False)                # the paper: the last 120 s averaged
    assert avg.ve_mps[0] == pytest.approx(0.05 + 1e-4 * 540, abs=1e-9)
    assert avg.dve_dt_mps2[0] == 0.0 and len(avg.select(np.array([True])).dve_dt_mps2) == 1


def test_residual_correction_interpolates_is_divergence_free_and_zero_on_land(scenario):
    g = scenario.grid
    xs, ys = np.array([0.0, 600.0, -500.0, 200.0]), np.array([0.0, 400.0, 800.0, -900.0])
    assert np.all(g.is_sea(xs, ys))
    ru, rv = np.array([0.03, -0.01, 0.02, 0.0]), np.array([0.0, 0.02, -0.015, 0.01])
    post = StreamGP(g, 600.0, 0.03).condition(xs, ys, ru, rv, 1e-6)
    mu, mv = post.mean(xs, ys)
    assert np.abs(mu - ru).max() < 2e-3 and np.abs(mv - rv).max() < 2e-3      # exact-ish at the drifters
    U, V = post.grid_mean(g)
    assert np.all(U[~g.sea] == 0) and np.all(V[~g.sea] == 0)
    # a stream function's velocity: the discrete divergence is small against |grad w|
    h = g.cell_m
    div = (U[1:-1, 2:] - U[1:-1, :-2]) / (2 * h) + (V[2:, 1:-1] - V[:-2, 1:-1]) / (2 * h)
    grad = np.abs(U[1:-1, 2:] - U[1:-1, :-2]) / (2 * h) + np.abs(V[2:, 1:-1] - V[:-2, 1:-1]) / (2 * h)
    inner = g.sea[1:-1, 1:-1] & (g.distance_to_coast_m[1:-1, 1:-1] > 3 * h)
    assert np.abs(div[inner]).mean() < 0.05 * grad[inner].mean()
    # the spread: small at the drifters, the prior far away
    X, Y = g.meshgrid()
    far = g.sea & (g.distance_to_coast_m > 1500) & (np.min(np.hypot(X[..., None] - xs, Y[..., None] - ys), -1) > 3000)
    assert far.any()
    vu, vv = post.var(np.array([xs[0], X[far][0]]), np.array([ys[0], Y[far][0]]))
    assert math.sqrt(vu[0]) < 0.003 and math.sqrt(vu[1]) > 0.02


def test_cross_validation_prefers_weak_forcing_unless_the_data_need_it(scenario):
    rng = np.random.default_rng(3)
    g = scenario.grid
    xs, ys = rng.uniform(-1500, 1500, 9), rng.uniform(-1500, 1500, 9)
    xs, ys = xs[g.is_sea(xs, ys)], ys[g.is_sea(xs, ys)]
    n = len(xs)
    G = rng.normal(0, 0.05, (2 * n, 6))         # a linear "surrogate" of 6 values
    z_true = np.array([0.8, -0.6, 0.5, 0.0, 0.3, -0.4])
    w = G @ z_true + rng.normal(0, 0.001, 2 * n)
    s = _samples(xs, ys, w[:n], w[n:])
    # w - w_meas = G z + r0 with r0 = -w_meas
    explained = cv_choose(g, G, -np.concatenate([s.ve_mps, s.vn_mps]), s)
    assert explained.lam_mps <= 0.01, explained.table
    # data the surrogate cannot explain (noise unrelated to G): the smallest forcing wins
    w2 = rng.normal(0, 0.03, 2 * n)
    s2 = _samples(xs, ys, w2[:n], w2[n:])
    unexplained = cv_choose(g, G, -w2, s2)
    assert unexplained.lam_mps > explained.lam_mps and unexplained.lam_mps >= 0.08


def test_cross_validation_shrinks_a_wrong_surrogate_toward_the_interpolant(scenario):
    """A surrogate whose structure is wrong (strong random responses) against a current an
    interpolant explains: the held-out drifters pick a small surrogate weight, and the
    one-factorisation leave-one-out score equals conditioning without each drifter."""
    from services.flow_fit.fit import SHRINK_WEIGHTS, make_gp, noise_var

    rng = np.random.default_rng(3)
    g = scenario.grid
    xs, ys = rng.uniform(-1500, 1500, 9), rng.uniform(-1500, 1500, 9)
    xs, ys = xs[g.is_sea(xs, ys)], ys[g.is_sea(xs, ys)]
    n = len(xs)
    w = np.concatenate([0.06 + 1e-5 * ys, -0.02 + 0 * xs]) + rng.normal(0, 0.002, 2 * n)
    s = _samples(xs, ys, w[:n], w[n:])
    G = rng.normal(0, 0.3, (2 * n, 6))
    assert cv_choose(g, G, -w, s).weight == 1.0          # the default keeps the surrogate whole
    c = cv_choose(g, G, -w, s, weights=SHRINK_WEIGHTS)
    assert c.weight < 1.0, c.table
    by_w = {a: min(t[2] for t in c.table if t[4] == a) for a in (0.0, 1.0)}
    assert c.score_mps <= by_w[1.0] and by_w[0.0] < 0.5 * by_w[1.0], by_w
    # the alpha = 0 candidate's score, by explicit conditioning on the other drifters
    lam, L, score, kind, _ = next(t for t in c.table if t[4] == 0.0)
    sigma = max(float(np.sqrt(np.mean(w ** 2))), 0.005)
    gp, nv, err = make_gp(g, kind, L, sigma), noise_var(s), []
    for i in range(n):
        k = np.arange(n) != i
        pu, pv = gp.condition(xs[k], ys[k], w[:n][k], w[n:][k], nv[k]).mean(xs[i:i + 1], ys[i:i + 1])
        err.append((w[i] - pu[0]) ** 2 + (w[n + i] - pv[0]) ** 2)
    assert score == pytest.approx(math.sqrt(np.mean(err)), rel=1e-6)


@pytest.fixture(scope="module")
def fitted(scenario):
    from simulators.sea.truth import SeaTruthModel
    from services.flow_fit.synthetic import truth_fixes

    t = scenario.missions[0].start_s
    truth = SeaTruthModel(scenario)
    fixes, _ = truth_fixes(scenario, truth, "A", t - 620.0, t, interval_s=20.0, seed=5)
    res = fit_flow(scenario, fixes, budget_s=10, ensemble_members=16)
    return truth, t, res


def test_default_estimate_blends_the_model_with_idw_of_the_fitting_drifters(scenario, fitted):
    from services.flow_fit.interpolate import idw_field

    truth, t, res = fitted
    g = scenario.grid
    w = scenario.flow.fit_idw_weight
    assert 0.0 < w < 1.0 and res.idw_weight == w and res.u_model_mps is not None
    s = res.samples
    fit = s.roles == "fit"
    iu, iv = idw_field(g, s.x_m[fit], s.y_m[fit], s.ve_mps[fit], s.vn_mps[fit], res.idw_power)
    np.testing.assert_allclose(res.u_mps, np.where(g.sea, (1 - w) * res.u_model_mps + w * iu, 0.0), atol=1e-12)
    np.testing.assert_allclose(res.v_mps, np.where(g.sea, (1 - w) * res.v_model_mps + w * iv, 0.0), atol=1e-12)
    assert np.all(res.u_mps[~g.sea] == 0)
    # the fitted values are the blend's at the samples, and E_d is theirs
    su, sv = idw_field(g, s.x_m[fit], s.y_m[fit], s.ve_mps[fit], s.vn_mps[fit], res.idw_power, s.x_m, s.y_m)
    du = res.fitted_ve_mps[fit] - s.ve_mps[fit]
    dv = res.fitted_vn_mps[fit] - s.vn_mps[fit]
    assert res.E_d_mps == pytest.approx(np.sqrt(np.mean(np.concatenate([du, dv]) ** 2) * 2))
    # IDW reproduces each fitting drifter (up to the coast-normal part removed near the coast)
    assert res.E_d_mps < 0.5 * res.E_d_surrogate_mps and np.all(np.abs(su[fit] - s.ve_mps[fit]) < 5e-3)
    # the published field is the blend
    msg = res.to_message(t, grid_spec(scenario))
    np.testing.assert_allclose(msg.u_mps, res.u_mps.astype(np.float32))


def test_default_fit_has_a_spread_that_grows_away_from_the_drifters(scenario, fitted):
    truth, t, res = fitted
    g = scenario.grid
    s = res.samples
    fit = s.roles == "fit"
    assert res.cv is not None and res.cv.lam_mps > 0 and res.method == "tr-lsq"
    # the correction makes the estimate close to the fitting drifters' velocities
    assert res.E_d_mps < 0.5 * res.E_d_surrogate_mps
    X, Y = g.meshgrid()
    dmin = np.min(np.hypot(X[..., None] - s.x_m[fit], Y[..., None] - s.y_m[fit]), axis=-1)
    sd = np.hypot(res.u_std_mps, res.v_std_mps)
    near, far = g.sea & (dmin < 150), g.sea & (dmin > 2000)
    assert near.any() and far.any()
    assert np.median(sd[far]) > 2 * np.median(sd[near]), (np.median(sd[far]), np.median(sd[near]))
    assert np.all(res.u_std_mps[~g.sea] == 0)
    D, D_res = diffusion_field(g, res.u_std_mps, res.v_std_mps, 600.0, np.array([10.0, 20.0]),
                               np.array([1e-6, 1e-6]), 0.05, 20.0)
    assert D_res == pytest.approx((250.0 - 600.0 ** 2 * 1e-6) / 2400.0)
    assert np.median(D[far]) > np.median(D[near]) >= D_res
    # the floor stands in for the drift errors: it applies without them (or when asked)
    D0, _ = diffusion_field(g, 0 * res.u_std_mps, 0 * res.v_std_mps, 600.0, None, None, 0.05, 20.0)
    assert np.allclose(D0[g.sea], 0.05)
    D1, _ = diffusion_field(g, 0 * res.u_std_mps, 0 * res.v_std_mps, 600.0, np.array([1.0]), np.array([0.0]), 0.05, 20.0)
    D2, _ = diffusion_field(g, 0 * res.u_std_mps, 0 * res.v_std_mps, 600.0, np.array([1.0]), np.array([0.0]), 0.05, 20.0,
                            floor_always=True)
    assert np.allclose(D1[g.sea], 1.0 / 2400.0) and np.allclose(D2[g.sea], 0.05)
    # the option: the cross-validated held-out error floors the velocity variance where the spread is
    # smaller (between the drifters) and leaves it where the spread is larger (far away)
    s_cv = float(res.cv.score_mps)
    assert 0.0 < s_cv < 0.2
    st = np.array([[s.x_m[0], s.y_m[0]]] * 2)
    Dh, Rh = diffusion_for_fit(g, res, 600.0, np.array([10.0, 20.0]), st, 0.0, 20.0, held_out=True)
    Ds, Rs = diffusion_for_fit(g, res, 600.0, np.array([10.0, 20.0]), st, 0.0, 20.0)
    var = res.u_std_mps ** 2 + res.v_std_mps ** 2
    low, high = g.sea & (var < s_cv ** 2), g.sea & (var > s_cv ** 2)
    assert low.any() and high.any()
    # the remainder D_res counts only what the drift errors show beyond the floored
    # variance at the start points (no double counting): smaller with the floor
    v0 = max(float(g.bilinear(var, st[:, 0], st[:, 1]).mean()), 0.0)
    v0h = float(np.maximum(g.bilinear(var, st[:, 0], st[:, 1]), s_cv ** 2).mean())
    assert Rs == pytest.approx(max(0.0, 250.0 - 600.0 ** 2 * v0) / 2400.0)
    assert Rh == pytest.approx(max(0.0, 250.0 - 600.0 ** 2 * v0h) / 2400.0) and Rh <= Rs
    np.testing.assert_allclose(Dh[high] - Rh, Ds[high] - Rs, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose((Dh[low] - Rh) - (Ds[low] - Rs), (s_cv ** 2 - var[low]) * 600.0 / 4.0,
                               rtol=1e-9, atol=1e-12)
    msg = res.to_message(t, grid_spec(scenario), D_m2s=0.1, D_field_m2s=D)
    back = decode(encode(msg), FlowField)
    assert back.u_std_mps.shape == g.shape and back.D_field_m2s.dtype == np.float32
    assert np.allclose(back.D_field_m2s, D, rtol=1e-6)


def test_per_cell_D_spreads_m_only_where_it_is_large(scenario):
    from services.gcs.field import ProbabilityField, resample_cells
    from services.gcs.timeline import FlowEpoch

    g = scenario.grid
    X, Y = g.meshgrid()
    m = np.zeros(g.shape)
    for cx in (-800.0, 800.0):                  # two point masses in open water
        j, i = g.cell_index(cx, 0.0)
        assert g.sea[j, i]
        m[j, i] = 0.5
    D = np.where(X > 0, 5.0, 0.05)
    f = ProbabilityField(g, m.copy())
    f.set_diffusion(D)
    assert f.D_m2s == 5.0 and f.D_cells_m2s is D
    f.step(600.0)
    assert f.total == pytest.approx(1.0, abs=1e-12)
    def spread(mask):
        w = f.m * mask
        cx = (w * X).sum() / w.sum()
        return math.sqrt((w * ((X - cx) ** 2 + Y ** 2)).sum() / w.sum())
    left, right = spread(X < 0), spread(X > 0)
    assert right > 4 * left, (left, right)
    assert right == pytest.approx(math.sqrt(4 * 5.0 * 600.0), rel=0.25)   # 2D: <r^2> = 4 D t
    back = ProbabilityField.from_state(g, f.state())
    assert np.array_equal(back.D_cells_m2s, D)
    with pytest.raises(ValueError):
        f.set_diffusion(np.full((3, 3), 1.0))
    # another grid's D, interpolated; the timeline's growth with age works per cell
    fg = scenario.flow_grid
    Dc = resample_cells(g, fg.x0_m, fg.y0_m, fg.cell_m, np.full(fg.shape, 2.0))
    assert np.allclose(Dc[g.sea], 2.0)
    ep = FlowEpoch(0, 0.0, 1, D, np.zeros((g.ny, g.nx + 1)), np.zeros((g.ny + 1, g.nx)))
    assert np.array_equal(ep.D_at(1800.0, 600.0, 10.0), np.minimum(10.0, 6 * D))   # 2 D (t - t_valid) / T_u


def test_diffusion_grows_ballistically_past_the_update_period(scenario):
    """D(t) = D within T_u, then 2 D t / T_u: the particles' <r^2> = 4 D T_u (t / T_u)^2."""
    from shared.drift import diffusion_growth

    assert diffusion_growth(0.0, 600.0) == diffusion_growth(600.0, 600.0) == 1.0
    assert diffusion_growth(1800.0, 600.0) == pytest.approx(6.0)
    g = scenario.grid
    clouds = drift_particles(g, np.zeros(g.shape), np.zeros(g.shape), 0.5, np.array([[0.0, 0.0]]), (600.0, 1800.0),
                             600.0, 1000, np.random.default_rng(1))
    r2 = {h: float(np.mean(np.sum((c[0] - c[0].mean(0)) ** 2, axis=1))) for h, c in clouds.items()}
    assert r2[600.0] == pytest.approx(4 * 0.5 * 600.0, rel=0.15)
    assert r2[1800.0] == pytest.approx(4 * 0.5 * 600.0 * 9.0, rel=0.15)


def test_region_rank_is_calibrated_for_the_cloud_itself(scenario):
    g = scenario.grid
    rng = np.random.default_rng(0)
    u, v = np.where(g.sea, 0.05, 0.0), np.zeros(g.shape)
    start = np.array([[0.0, 0.0]])
    clouds = drift_particles(g, u, v, 1.0, start, (600.0,), 600.0, 400, rng)
    c = clouds[600.0][0]
    assert c[:, 0].mean() == pytest.approx(30.0, abs=5.0)
    assert np.sqrt(np.mean(np.sum((c - c.mean(0)) ** 2, axis=1))) == pytest.approx(math.sqrt(4 * 600.0), rel=0.15)
    # points drawn from the same law land inside the 50 % / 90 % regions that often
    truth = drift_particles(g, u, v, 1.0, np.repeat(start, 200, axis=0), (600.0,), 600.0, 1, rng)[600.0][:, 0]
    ranks = np.array([region_rank(c, p) for p in truth])
    assert np.mean(ranks <= 0.5) == pytest.approx(0.5, abs=0.1)
    assert np.mean(ranks <= 0.9) == pytest.approx(0.9, abs=0.07)


def test_fixes_csv_ids_may_be_any_text(tmp_path, scenario):
    from services.mission.fixes import read_fixes

    p = tmp_path / "f.csv"
    p.write_text("time,id,lat,lon,ve,vn,role\n"
                 "2025-06-04T08:10:00Z,Vela 1,44.9,14.3,0.1,0,fit\n"
                 "2025-06-04T08:10:10Z,972000005,44.9,14.3,0.1,0,validation\n"
                 "2025-06-04T08:10:20Z,7,44.9,14.3,nan,nan,\n"
                 "2025-06-04T08:10:30Z,Vela 1,44.9,14.3,0.1,0,fit\n"
                 "2025-06-04T08:10:40Z,,44.9,14.3,0.1,0,fit\n"
                 "2025-06-04T08:10:50Z,8,95.0,14.3,0.1,0,fit\n"
                 "2025-06-04T08:11:00Z,9,44.9,14.3,0.1,0,drifting\n")
    got = read_fixes(p, scenario.frame)
    assert len(got.fixes) == 4 and len(got.errors) == 3
    assert [e.split(":")[0] for e in got.errors] == ["line 6", "line 7", "line 8"]
    ids = [f.drifter_id for f in got.fixes]
    assert ids[1] == 972000005 and ids[2] == 7 and ids[0] == ids[3] > 972000005
    assert got.labels[ids[0]] == "Vela 1" and got.labels[7] == "7"
    assert got.fixes[2].role == "unknown" and math.isnan(got.fixes[2].sog_mps)
    assert math.isfinite(got.fixes[0].x_m)


def test_station_takes_the_per_cell_D_of_a_flow_field_and_restores_it(tmp_path, scenario):
    from services.gcs.checkpoint import resume, save_checkpoint
    from services.gcs.hedac import HedacPotential
    from services.gcs.station import Station, StationConfig
    from shared.messages import GridSpec

    potential = HedacPotential(scenario.grid, float(scenario.hedac.alpha), float(scenario.hedac.beta))
    st = Station(scenario, StationConfig(1, "hedac"), potential)
    fg = scenario.flow_grid
    X, _ = fg.meshgrid()
    D = np.where(X > 0, 2.0, 0.1).astype(np.float32)       # on the flow grid: interpolated to the m grid
    t0 = st.deployment.time_s
    msg = FlowField(t0, GridSpec(fg.x0_m, fg.y0_m, fg.cell_m, fg.nx, fg.ny), np.zeros(fg.shape, np.float32),
                    np.zeros(fg.shape, np.float32), D_m2s=0.3, D_field_m2s=D, D_growth_exponent=2.5)
    assert st.on_flow(msg)
    g = scenario.grid
    Dm = st.effective_D(t0 + 60.0)
    assert np.shape(Dm) == g.shape
    j, i = g.cell_index(np.array([-1500.0, 1500.0]), np.array([0.0, 0.0]))
    assert Dm[j[0], i[0]] == pytest.approx(0.1, abs=1e-6) and Dm[j[1], i[1]] == pytest.approx(2.0, abs=1e-6)
    # the measured growth exponent p = 2.5: D p (t / T_u)^(p - 1) at 30 min (2 would give 6 D)
    grow = 2.5 * 3 ** 1.5
    assert np.allclose(st.effective_D(t0 + 1800.0)[g.sea], np.minimum(grow * Dm, scenario.flow.D_max_m2s)[g.sea])
    st.advance(t0 + 120.0)
    save_checkpoint(tmp_path, *st.checkpoint_parts())
    st2 = Station(scenario, StationConfig(1, "hedac"), potential)
    resume(st2, tmp_path)
    assert np.array_equal(st2.effective_D(t0 + 60.0), Dm)
    assert np.array_equal(st2.effective_D(t0 + 1800.0), st.effective_D(t0 + 1800.0))
    st.advance(t0 + 240.0)
    st2.advance(t0 + 240.0)
    assert np.allclose(st2.field.m, st.field.m, atol=1e-15)
    # an impossible growth exponent is logged, counted and replaced by the ballistic 2
    assert st.on_flow(FlowField(t0 + 300.0, msg.grid, msg.u_mps, msg.v_mps, D_m2s=0.3, window=5,
                                D_growth_exponent=float("nan")))
    assert st.counters["flow_bad_growth_exponent"] == 1 and st.latest_flow.growth_exponent == 2.0
    # a scalar-only message still gives the scalar D
    assert st.on_flow(FlowField(t0 + 600.0, msg.grid, msg.u_mps, msg.v_mps, D_m2s=0.3, window=2))
    assert st.effective_D(t0 + 700.0) == pytest.approx(0.3)


def test_growth_past_the_update_period_follows_the_measured_exponent(scenario):
    """D(t) = D p (t / T_u)^(p - 1) past T_u: <r^2> = 4 D T_u (t / T_u)^p; p from two drift errors."""
    from shared.drift import BALLISTIC_EXPONENT, diffusion_growth, growth_exponent

    assert diffusion_growth(1800.0, 600.0, 2.0) == diffusion_growth(1800.0, 600.0) == pytest.approx(6.0)
    assert diffusion_growth(1800.0, 600.0, 1.0) == pytest.approx(1.0)            # diffusive: D constant
    assert diffusion_growth(300.0, 600.0, 3.0) == 1.0
    # a persisting velocity error: S grows linearly with the lag, p = 2
    assert growth_exponent(6.0, 36.0, 600.0, 3600.0) == pytest.approx(2.0)
    # an error that grows faster (the flow changing after the fit): S ~ lag^1.25, p = 2.5
    assert growth_exponent(6.0, 6.0 * 6 ** 1.25, 600.0, 3600.0) == pytest.approx(2.5)
    assert growth_exponent(6.0, 6.0 * 6 ** 3, 600.0, 3600.0) == 4.0              # clipped
    assert growth_exponent(6.0, 1.0, 600.0, 3600.0) == 1.0
    for bad in ((math.nan, 30.0), (6.0, math.nan), (0.0, 30.0)):
        assert growth_exponent(*bad, 600.0, 3600.0) == BALLISTIC_EXPONENT
    g = scenario.grid
    clouds = drift_particles(g, np.zeros(g.shape), np.zeros(g.shape), 0.5, np.array([[0.0, 0.0]]), (600.0, 1800.0),
                             600.0, 1000, np.random.default_rng(1), growth_exponent=2.5)
    r2 = {h: float(np.mean(np.sum((c[0] - c[0].mean(0)) ** 2, axis=1))) for h, c in clouds.items()}
    assert r2[1800.0] == pytest.approx(4 * 0.5 * 600.0 * 3 ** 2.5, rel=0.15)
    from services.gcs.timeline import FlowEpoch

    ep = FlowEpoch(0, 0.0, 1, 0.5, np.zeros((g.ny, g.nx + 1)), np.zeros((g.ny + 1, g.nx)), growth_exponent=2.5)
    assert ep.D_at(1800.0, 600.0, 100.0) == pytest.approx(0.5 * 2.5 * 3 ** 1.5)


def test_D_grows_with_ms_age_by_the_sequence_exponent_when_fields_keep_coming(scenario):
    """diffusion_factor: the larger of the field's own age law and the same law in the time
    since release with p_seq; a fresh field (age <= T_u) for m released an hour ago."""
    from services.gcs.timeline import FlowEpoch
    from shared.drift import diffusion_factor, diffusion_growth

    assert diffusion_factor(300.0, None, 600.0, 2.5, 1.7) == 1.0                      # no release time: the field's law
    assert diffusion_factor(300.0, 3600.0, 600.0, 2.5, 1.0) == 1.0                    # independent errors: no growth
    assert diffusion_factor(300.0, 3600.0, 600.0, 2.5, 1.6) == pytest.approx(1.6 * 6 ** 0.6)
    assert diffusion_factor(3600.0, 3900.0, 600.0, 2.5, 1.2) == pytest.approx(diffusion_growth(3600.0, 600.0, 2.5))
    g = scenario.grid
    ep = FlowEpoch(0, 3300.0, 7, 0.5, np.zeros((g.ny, g.nx + 1)), np.zeros((g.ny + 1, g.nx)), growth_exponent=2.5,
                   sequence_exponent=1.6)
    assert ep.D_at(3600.0, 600.0, 100.0) == 0.5                                       # no release time given
    assert ep.D_at(3600.0, 600.0, 100.0, release_s=0.0) == pytest.approx(0.5 * 1.6 * 6 ** 0.6)
    assert ep.D_at(3600.0, 600.0, 1.0, release_s=0.0) == 1.0                          # capped at D_max
    # particles: <r^2> after K windows of fresh fields = 4 D T_u K^p_seq (released at 0)
    cloud = np.zeros((1000, 2))
    rng = np.random.default_rng(2)
    for k in range(6):
        cloud = drift_particles(g, np.zeros(g.shape), np.zeros(g.shape), 0.05, cloud, (600.0,), 600.0, 1, rng,
                                release_age_s=k * 600.0, sequence_exponent=1.6)[600.0].reshape(-1, 2)
    r2 = float(np.mean(np.sum((cloud - cloud.mean(0)) ** 2, axis=1)))
    assert r2 == pytest.approx(4 * 0.05 * 600.0 * 6 ** 1.6, rel=0.15)


def test_flow_fit_service_measures_the_growth_exponent_from_its_own_published_fields(tmp_path, scenario):
    """The service's lagged drift error: fields it published T_u and growth_lag_s ago
    (here zero current) against drifters that moved at 5 cm/s: S grows with the lag, p = 2."""
    from services.flow_fit.windows import FlowWindows

    svc = FlowWindows(scenario)
    T_u, lag = svc.T_u, svc.growth_lag_s
    assert lag == 3600.0 and svc.history_s >= lag + T_u
    t = scenario.missions[0].start_s
    x0, y0 = 0.0, 0.0
    snap = {}
    for k, (dx, dy) in enumerate(((0, 0), (120, 0), (0, 150))):
        fl = []
        for j in range(0, int(lag) + 1, 10):
            tt = t - lag + j
            x, y = x0 + dx + 0.05 * j, y0 + dy
            lat, lon = scenario.frame.to_latlon(x, y)
            fl.append(DrifterFix(k + 1, k + 1, tt, lat, lon, x, y, 0.05, 90.0, 0.05, 0.0, role="fit"))
        snap[k + 1] = fl
    for x, y in [(f.x_m, f.y_m) for fl in snap.values() for f in fl]:
        assert scenario.grid.is_sea(x, y)
    hist = {k: [(f.t_s, f.x_m, f.y_m) for f in fl] for k, fl in snap.items()}
    roles = {k: fl[-1].role for k, fl in snap.items()}
    # no field that old yet: ballistic, nothing measured
    p, lag_used, S_lag = svc._growth(hist, roles, t, np.full(3, 0.05 * T_u))
    assert p == 2.0 and math.isnan(S_lag) and math.isnan(lag_used)
    zero = np.zeros(scenario.grid.shape)
    # only a field 45 min old (a slow fit skipped windows): measured at its own age
    svc.published.extend([(t - 2700.0, zero, zero), (t - T_u, zero, zero)])
    p, lag_used, S_lag = svc._growth(hist, roles, t, np.full(3, 0.05 * T_u))
    assert lag_used == 2700.0 and S_lag == pytest.approx(0.05 * 2700.0, rel=1e-6) and p == pytest.approx(2.0, abs=1e-6)
    # the one nearest the growth lag wins
    svc.published.appendleft((t - lag, zero, zero))
    p, lag_used, S_lag = svc._growth(hist, roles, t, np.full(3, 0.05 * T_u))
    assert lag_used == lag and S_lag == pytest.approx(0.05 * lag, rel=1e-6) and p == pytest.approx(2.0, abs=1e-6)
    # with errors at T_u twice what a persisting error would give, S grows slower: p < 2
    p, _, _ = svc._growth(hist, roles, t, np.full(3, 0.10 * T_u))
    assert p == pytest.approx(2 * math.log(0.05 * lag / (0.10 * T_u)) / math.log(lag / T_u))


def test_the_windows_history_survives_a_checkpoint(scenario):
    """history_arrays -> restore_history: a restarted service has the fields it published
    and the fixes it kept, so its next window measures S and p as the uninterrupted one."""
    from services.flow_fit.windows import FIX_FIELDS, FlowWindows

    a = FlowWindows(scenario)
    T_u, lag = a.T_u, a.growth_lag_s
    t = scenario.missions[0].start_s
    for k, (dx, dy) in enumerate(((0, 0), (120, 0), (0, 150))):
        for j in range(0, int(lag) + 1, 10):
            x, y = dx + 0.05 * j, float(dy)
            lat, lon = scenario.frame.to_latlon(x, y)
            a.add_fix(DrifterFix(k + 1, 900 + k, t - lag + j, lat, lon, x, y, 0.05, 90.0, 0.05, 0.0,
                                 role="fit" if k < 2 else "validation"))
    zero = np.zeros(scenario.grid.shape, np.float32)
    a.published.extend([(t - lag, zero, zero + 0.01), (t - T_u, zero, zero)])
    arrays = a.history_arrays()
    assert arrays["fix_values"].shape[1] == len(FIX_FIELDS) and arrays["pub_u_mps"].shape[0] == 2
    b = FlowWindows(scenario)
    assert b.restore_history(arrays) == sum(len(q) for q in a.fixes.values())
    assert repr(b.snapshot()) == repr(a.snapshot())          # every field of every fix (NaN too), roles included
    assert [e[0] for e in b.published] == [e[0] for e in a.published]
    assert np.array_equal(b.published[0][2], a.published[0][2])
    snap = a.snapshot()
    hist = {k: [(f.t_s, f.x_m, f.y_m) for f in fl] for k, fl in snap.items()}
    roles = {k: fl[-1].role for k, fl in snap.items()}
    errs = np.full(2, 0.05 * T_u)
    assert b._growth(hist, roles, t, errs) == a._growth(hist, roles, t, errs)
    assert not math.isnan(b._growth(hist, roles, t, errs)[2])
    # the held-out errors of the published fields come back too: the same sequence exponent
    K = int(round(lag / T_u))
    a.held_out.extend((t - lag + k * T_u, {1: np.array([0.01, 0.0]), 2: np.array([0.0, -0.01 * (k % 2)])})
                      for k in range(K))
    arrays = a.history_arrays()
    b2 = FlowWindows(scenario)
    b2.restore_history(arrays)
    assert b2._sequence_growth(t) == a._sequence_growth(t) and 1.0 < a._sequence_growth(t)[0] < 2.0
    with pytest.raises(ValueError):
        FlowWindows(scenario).restore_history({**arrays, "ho_values": arrays["ho_values"][:, :3]})
    # malformed history: refused whole, nothing half-restored; a non-finite fix is skipped and counted
    c = FlowWindows(scenario)
    with pytest.raises(ValueError):
        c.restore_history({**arrays, "pub_u_mps": arrays["pub_u_mps"][:, :5]})
    with pytest.raises(ValueError):
        c.restore_history({**arrays, "fix_roles": arrays["fix_roles"][:3]})
    assert not c.fixes and not c.published
    bad = arrays["fix_values"].copy()
    bad[0, FIX_FIELDS.index("t_s")] = math.nan
    assert c.restore_history({**arrays, "fix_values": bad}) == len(bad) - 1 and c.counters["fixes_bad"] == 1


def test_multiplicative_inflation_scales_the_spread_by_what_the_drift_errors_show(scenario):
    g = scenario.grid
    T_u = 600.0
    std = np.where(g.sea, 0.01, 0.0)
    std[: g.ny // 2] *= 3.0                                    # the flow less known in the south
    var_starts = np.full(4, 0.01 ** 2 * 2)                     # drifters where the spread is small
    errs = np.full(4, 2.0 * T_u * 0.01 * math.sqrt(2))         # drift errors twice what it predicts
    D, k = diffusion_field(g, std, std, T_u, errs, var_starts, inflation="multiplicative")
    assert k == pytest.approx(4.0)
    base = (2 * std ** 2) * T_u / 4.0
    np.testing.assert_allclose(D[g.sea], 4.0 * base[g.sea])  # the structure kept, scaled
    Da, D_res = diffusion_field(g, std, std, T_u, errs, var_starts)
    np.testing.assert_allclose(Da[g.sea], D_res + base[g.sea])   # additive: the same remainder everywhere
    sea_s, sea_n = g.sea.copy(), g.sea.copy()
    sea_s[g.ny // 2:] = False
    sea_n[: g.ny // 2] = False
    assert D[sea_s].mean() / D[sea_n].mean() == pytest.approx(9.0)
    assert Da[sea_s].mean() / Da[sea_n].mean() < 9.0
    # errors smaller than the spread predicts: never deflated below the spread
    _, k1 = diffusion_field(g, std, std, T_u, errs / 10, var_starts, inflation="multiplicative")
    assert k1 == 1.0
    with pytest.raises(ValueError):
        diffusion_field(g, std, std, T_u, errs, var_starts, inflation="both")


def test_a_local_remainder_follows_the_drifters_whose_errors_outgrew_their_spread(scenario):
    g = scenario.grid
    T_u = 600.0
    std = np.where(g.sea, 0.005, 0.0)
    X, Y = g.meshgrid()
    sea = np.argwhere(g.sea)
    a, b = sea[len(sea) // 4], sea[3 * len(sea) // 4]          # two sea cells far apart
    starts = np.array([[X[tuple(a)], Y[tuple(a)]], [X[tuple(b)], Y[tuple(b)]]])
    var0 = np.full(2, 2 * 0.005 ** 2)
    errs = np.array([30.0, 3.0])                                 # the first drifter's error outgrew its spread
    D, mean_r = diffusion_field(g, std, std, T_u, errs, var0, inflation="local", starts_xy_m=starts)
    r = np.maximum(0.0, errs ** 2 - T_u ** 2 * var0) / (4 * T_u)
    assert mean_r == pytest.approx(r.mean())
    flow = 2 * 0.005 ** 2 * T_u / 4
    assert D[tuple(a)] == pytest.approx(r[0] + flow, rel=1e-3) and D[tuple(b)] == pytest.approx(r[1] + flow, rel=1e-3)
    Du, D_res = diffusion_field(g, std, std, T_u, errs, var0)     # uniform: the same remainder at both
    assert Du[tuple(a)] == pytest.approx(Du[tuple(b)]) and D[tuple(a)] > Du[tuple(a)] > D[tuple(b)]
    with pytest.raises(ValueError):
        diffusion_field(g, std, std, T_u, errs, var0, inflation="local", starts_xy_m=starts[:1])


def test_the_sequence_error_of_persisting_held_out_errors_grows_ballistically_of_independent_ones_diffusively():
    from services.flow_fit.drift import held_out_sequence_error
    from shared.drift import growth_exponent
    T_u, K = 600.0, 6
    same = [{1: np.array([0.01, 0.0]), 2: np.array([0.0, 0.02])} for _ in range(K)]
    S1, SK, n = held_out_sequence_error(same, T_u)
    assert n == 2 and SK == pytest.approx(K * S1) and growth_exponent(S1, SK, T_u, K * T_u) == pytest.approx(2.0)
    rng = np.random.default_rng(0)
    indep = [{i: rng.normal(0, 0.01, 2) for i in range(400)} for _ in range(K)]
    S1, SK, n = held_out_sequence_error(indep, T_u)
    assert n == 400 and growth_exponent(S1, SK, T_u, K * T_u) == pytest.approx(1.0, abs=0.1)
    # a drifter missing from one window is left out of the K-window error, kept in the one-window one
    gap = [dict(w) for w in same]
    del gap[3][2]
    assert held_out_sequence_error(gap, T_u)[2] == 1
    assert held_out_sequence_error([], T_u)[2] == 0


def test_the_sequence_exponent_pooled_per_drifter_gives_each_drifter_one_vote():
    """flow.sequence_pooling: RMS pooling is decided by the drifter with the largest held-out
    error (an edge drifter's extrapolation); per_drifter is the mean of each one's exponent."""
    from services.flow_fit.drift import held_out_sequence_error, held_out_sequence_exponent
    from shared.drift import growth_exponent
    T_u, K = 600.0, 6
    # drifter 1: a large error that persists (p = 2); drifter 2: a small one that alternates
    # in sign, so that it nearly cancels along the path (p clipped to 1, independent errors' value)
    wins = [{1: np.array([0.08, 0.0]), 2: np.array([0.0, 0.001 + 0.01 * (-1) ** k])} for k in range(K)]
    S1, SK, n = held_out_sequence_error(wins, T_u)
    p_rms, SK_rms, n_rms = held_out_sequence_exponent(wins, T_u, pooling="rms")
    assert (SK_rms, n_rms) == (SK, n) and p_rms == pytest.approx(growth_exponent(S1, SK, T_u, K * T_u))
    assert p_rms > 1.95
    p_pd, SK_pd, n_pd = held_out_sequence_exponent(wins, T_u, pooling="per_drifter")
    assert (SK_pd, n_pd) == (SK, 2) and p_pd == pytest.approx(0.5 * (2.0 + 1.0))
    # durations weight the path's sum the same way for both poolings
    durs = [T_u] * (K - 2) + [2 * T_u, T_u]
    assert held_out_sequence_exponent(wins, T_u, durs, "per_drifter")[1] == pytest.approx(
        held_out_sequence_error(wins, T_u, durs)[1])
    assert math.isnan(held_out_sequence_exponent([], T_u, pooling="per_drifter")[0])
    exact = [{1: np.array([0.08, 0.0]), 2: np.array([0.0, 0.01 * (-1) ** k])} for k in range(K)]
    assert held_out_sequence_exponent(exact, T_u, pooling="per_drifter")[0] == pytest.approx(1.5)
    with pytest.raises(ValueError):
        held_out_sequence_exponent(wins, T_u, pooling="median")


def test_the_windows_pool_the_sequence_exponent_as_flow_sequence_pooling_says(scenario):
    import dataclasses
    from services.flow_fit.windows import FlowWindows
    t = scenario.missions[0].start_s
    ps = {}
    for pooling in ("rms", "per_drifter"):
        sc = dataclasses.replace(scenario, flow=dataclasses.replace(scenario.flow, sequence_pooling=pooling))
        w = FlowWindows(sc)
        K = int(round(w.growth_lag_s / w.T_u))
        w.held_out.extend((t - (K - k) * w.T_u, {1: np.array([0.08, 0.0]),
                                                  2: np.array([0.0, 0.001 + 0.01 * (-1) ** k])})
                          for k in range(K))
        ps[pooling] = w._sequence_growth(t)[0]
    assert ps["rms"] > 1.95 and ps["per_drifter"] == pytest.approx(1.5)


def test_windows_measure_the_sequence_exponent_from_the_last_lag_of_held_out_errors(scenario):
    from services.flow_fit.windows import FlowWindows
    w = FlowWindows(scenario)
    T_u, lag = w.T_u, w.growth_lag_s
    t = scenario.missions[0].start_s
    K = int(round(lag / T_u))
    p, S = w._sequence_growth(t)
    assert p == 2.0 and math.isnan(S)                      # no fields yet: ballistic
    w.held_out.extend((t - (K - k) * T_u, {1: np.array([0.01, 0.0])}) for k in range(2, K - 1))
    assert w._sequence_growth(t)[0] == 2.0 and math.isnan(w._sequence_growth(t)[1])  # not back to the lag yet
    w.held_out.appendleft((t - K * T_u, {1: np.array([0.01, 0.0])}))
    w.held_out.append((t - T_u, {1: np.array([-0.01, 0.0])}))
    # the window at t - (K - 1) T_u was skipped: the field before stayed in force for 2 T_u
    p, S = w._sequence_growth(t)
    assert S == pytest.approx(4 * 0.01 * T_u)              # 5 T_u of +0.01, one of -0.01
    assert p == pytest.approx(2 * math.log(4 / 1) / math.log(K))


def test_the_windows_widen_D_as_flow_D_inflation_says(scenario):
    """The service's per-cell D follows [flow] D_inflation: the same two windows of fixes
    from the sea simulator, additive (a uniform remainder over the spread's D) against
    multiplicative (k x the spread's D: the ratio of the two D fields then varies over the
    sea, since the spread does)."""
    import dataclasses

    from simulators.sea.truth import SeaTruthModel
    from services.flow_fit.bench import with_flow_settings
    from services.flow_fit.synthetic import truth_fixes
    from services.flow_fit.windows import FlowWindows

    with pytest.raises(SystemExit, match="choices|one of"):
        with_flow_settings(scenario, ["D_inflation=inflated"])
    mult = with_flow_settings(scenario, ["D_inflation=multiplicative"])
    assert mult.flow.D_inflation == "multiplicative" and scenario.flow.D_inflation == "additive"
    sc = dataclasses.replace(scenario, flow=dataclasses.replace(scenario.flow, ensemble_members=8))
    t = sc.missions[0].start_s
    T_u = float(sc.flow.T_u_s)
    fixes, _ = truth_fixes(sc, SeaTruthModel(sc), "A", t - 2 * T_u - 60.0, t, seed=3)
    D = {}
    for name in ("additive", "multiplicative"):
        s = dataclasses.replace(sc, flow=dataclasses.replace(sc.flow, D_inflation=name))
        w = FlowWindows(s)
        for f in fixes:
            w.add_fix(f)
        w.run(t - T_u)
        out = w.run(t)
        assert out.message is not None and np.size(out.message.D_field_m2s)
        D[name] = np.asarray(out.message.D_field_m2s, float)[sc.grid.sea]
    ratio = D["multiplicative"] / np.maximum(D["additive"], 1e-12)
    assert np.ptp(ratio) > 0.1 and np.all(D["multiplicative"] > 0) and np.all(D["additive"] > 0)

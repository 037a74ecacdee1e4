"""The fit: recovering known boundary values from a field the model itself produced,
bad-input handling, and the FlowField message."""
import math

import numpy as np
import pytest

from shared.messages import DrifterFix, FlowField, decode, encode
from shared.scenario import load_scenario
from services.flow_fit.fit import FlowFitError, fit_flow, flow_model, grid_spec, sample_drifters


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("valun_bay")


def fixes_from_field(scenario, fm, sols, pts, t=1000.0, roles=None, n_per=3):
    """Fixes whose velocity is the model's own fused velocity at each point."""
    out = []
    for k, (x, y) in enumerate(pts):
        w = [sum(P[0] @ s.x for P, s in zip(fm.point_operators(np.array([x]), np.array([y])), sols))[0],
             sum(P[1] @ s.x for P, s in zip(fm.point_operators(np.array([x]), np.array([y])), sols))[0]]
        lat, lon = scenario.frame.to_latlon(x, y)
        role = roles[k] if roles else "fit"
        for j in range(n_per):
            out.append(DrifterFix(k + 1, 972000000 + k, t - 10.0 * j, lat, lon, x, y, math.hypot(*w), 0.0,
                                  float(w[0]), float(w[1]), role=role))
    return out


def outward_velocity(m, sol):
    """Outward normal velocity (m/s) through the boundary face next to each OPEN cell."""
    d = m.dom
    uf, vf = m.ns.face_fluxes(sol.x)
    J, I = d.open_cells
    NY, NX = d.types.shape
    out = np.zeros(len(J))
    for n, (j, i) in enumerate(zip(J, I)):
        vals = []
        if i > 0 and d.types[j, i - 1] == 0:
            vals.append(-uf[j, i - 1])
        if i < NX - 1 and d.types[j, i + 1] == 0:
            vals.append(uf[j, i])
        if j > 0 and d.types[j - 1, i] == 0:
            vals.append(-vf[j - 1, i])
        if j < NY - 1 and d.types[j + 1, i] == 0:
            vals.append(vf[j, i])
        out[n] = np.mean(vals) if vals else 0.0
    return out


def sea_points(scenario, n, seed):
    rng = np.random.default_rng(seed)
    g = scenario.flow_grid
    pts = []
    while len(pts) < n:
        x = rng.uniform(-2500, 2500)
        y = rng.uniform(-3000, 3500)
        if scenario.domain.distance_to_coast_m(x, y) > 300 and scenario.domain.is_sea_point(x, y):
            pts.append((x, y))
    return np.array(pts)


# heavy since 21 Dec (CI time: up to its 80 s budget on a slow machine); the fit itself stays covered by test_flowfit_offline / _uncertainty / _service
@pytest.mark.heavy
def test_fit_recovers_a_field_the_model_produced(scenario):
    fm = flow_model(scenario)
    rng = np.random.default_rng(11)
    b_true = 0.15 * rng.uniform(fm.lo, fm.hi)
    sols_true = fm.solve(b_true)
    u_true, v_true = fm.grid_field(sols_true)
    # 40 fitting drifters (80 velocity components for 32 control values) and 6
    # validation drifters among them
    pts = sea_points(scenario, 46, seed=2)
    roles = ["fit"] * 40 + ["validation"] * 6
    fixes = fixes_from_field(scenario, fm, sols_true, pts, roles=roles)
    # the optimiser alone: the paper's objective (no regularisation), no correction, no spread
    res = fit_flow(scenario, fixes, budget_s=80, rel_tol=0.05, regularization_mps=0.0, residual=False,
                   ensemble_members=0, idw_weight=0.0)
    speed = np.sqrt(np.mean(u_true[scenario.grid.sea] ** 2 + v_true[scenario.grid.sea] ** 2))
    assert res.n_fit == 40 and res.n_validation == 6
    print("E_d", res.E_d_mps, "validation", res.validation_error_mps, "speed", speed, "evaluations", res.evaluations,
          res.history)
    # measured: E_d ~0.2 %, validation and field ~2-3 % of the speed; the margins allow
    # for a different path of the stochastic search (the budget, not the tolerance, may
    # end it on a loaded machine)
    assert res.E_d_mps < 0.05 * speed, (res.E_d_mps, speed)
    assert res.validation_error_mps < 0.15 * speed
    # the recovered boundary values reproduce the field (b itself is defined up to the
    # pressure level of each model: compare what b determines, the flow)
    X, Y = scenario.grid.meshgrid()
    sea = scenario.grid.sea & (np.abs(X) < 2500) & (Y > -3000) & (Y < 3500)   # where the drifters are
    err = np.sqrt(np.mean((res.u_mps - u_true)[sea] ** 2 + (res.v_mps - v_true)[sea] ** 2))
    print("field error near the drifters", err)
    assert err < 0.15 * speed, (err, speed)
    # the boundary values themselves: the open model's (all round the drifters) are
    # recovered -- total pressure up to its constant level, and the tangential velocity
    # where the flow enters (at outlets w_t has no effect: zero-gradient there); the
    # bounded model's far edges, kilometres from any drifter, are only weakly seen
    m = fm.open
    k = 1
    wt_t, p_t = m.boundary_profile(fm.split(b_true)[k])
    wt_f, p_f = m.boundary_profile(fm.split(res.b)[k])
    inlet = outward_velocity(m, sols_true[k]) < -0.002
    assert inlet.sum() > 20
    assert np.corrcoef(p_f, p_t)[0, 1] > 0.9
    assert np.corrcoef(wt_f[inlet], wt_t[inlet])[0, 1] > 0.6
    # the reported field is a true Navier-Stokes solution of the returned b: the
    # discrete equations hold for it (residual at round-off against their magnitude)
    for m, bm, x in zip(fm.models, fm.split(res.b), (res.x_bounded, res.x_open)):
        F = m.ns.residual(x, m.q_of(bm))
        assert np.abs(F).max() < 1e-5 * m.ns.residual_scale(fm.u_ref)
    msg = res.to_message(2000.0, grid_spec(scenario), S_m=12.0, D_m2s=0.06, window=3)
    back = decode(encode(msg), FlowField)
    assert back.u_mps.dtype == np.float32 and back.u_mps.shape == scenario.grid.shape
    assert back.window == 3 and back.E_d_mps == pytest.approx(res.E_d_mps) and back.b.size == fm.n_b


def test_bad_drifters_are_rejected_with_reasons(scenario):
    frame = scenario.frame
    def fix(did, x, y, ve, vn, t=100.0):
        lat, lon = frame.to_latlon(x, y)
        return DrifterFix(did, 1, t, lat, lon, x, y, 0.1, 0.0, ve, vn)
    land_x, land_y = 3000.0, 3000.0          # north-east of the box is Cres island
    assert not scenario.grid.is_sea(land_x, land_y)
    fixes = [fix(1, 0.0, 0.0, 0.05, 0.0), fix(2, 500.0, 500.0, math.nan, math.nan),
             fix(3, land_x, land_y, 0.05, 0.0), fix(4, 50_000.0, 0.0, 0.05, 0.0),
             fix(5, -500.0, 0.0, 25.0, 0.0), fix(6, -800.0, 1000.0, 0.02, 0.01)]
    s = sample_drifters(scenario, fixes)
    assert sorted(s.ids.tolist()) == [1, 6]
    assert s.rejected[2].startswith("no valid velocity") and s.rejected[5].startswith("no valid velocity")
    assert s.rejected[3] == "on land" and s.rejected[4] == "outside the domain"
    with pytest.raises(FlowFitError) as ei:
        fit_flow(scenario, fixes, budget_s=5)
    assert ei.value.status == "insufficient_drifters" and "drifter 3: on land" in ei.value.detail

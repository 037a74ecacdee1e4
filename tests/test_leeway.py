"""shared.leeway: the published table, OpenDrift's leeway convention, and the estimate the
GCS's m takes (mean, covariance, branches, D_leeway = var * tau)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from services.gcs.station import Station, StationConfig
from shared.leeway import (CATEGORIES, LeewayFromWind, category, leeway_cms, leeway_estimate, leeway_for_wind,
                           leeway_tau_s)
from shared.messages import WindEstimate
from shared.scenario import load_scenario
from shared.wind import wind_enu

SC = load_scenario()


def test_table_rows_as_published():
    # Allen and Plourde 1999 via OpenDrift OBJECTPROP.DAT (also in shared/notes/method.md)
    assert len(CATEGORIES) >= 80
    fv = category("FV-DEBRIS")
    assert (fv.dw_slope_pct, fv.dw_offset_cms, fv.dw_std_cms) == (1.97, 0.0, 8.3)
    assert (fv.cwr_slope_pct, fv.cwr_std_cms, fv.cwl_slope_pct, fv.cwl_std_cms) == (0.36, 6.7, -0.36, 6.7)
    piw = category("PIW-1")
    assert (piw.dw_slope_pct, piw.dw_std_cms, piw.cwr_slope_pct, piw.cwl_slope_pct) == (0.96, 12.0, 0.54, -0.54)
    surf = category("PERSON-POWERED-VESSEL-2")
    assert (surf.dw_slope_pct, surf.cwr_slope_pct) == (1.93, 0.51)
    assert all(v == 0 for k, v in vars(category("SLDMB")).items() if k.endswith(("pct", "cms")))
    with pytest.raises(ValueError, match="unknown leeway category 'BOARD'"):
        category("BOARD")


def test_opendrift_convention():
    # L = (a + eps/20) W + b + eps/2, cm/s
    assert leeway_cms(1.97, 0.0, 10.0) == pytest.approx(19.7)
    assert leeway_cms(1.0, 2.0, 10.0, eps_cms=4.0) == pytest.approx((1.0 + 0.2) * 10.0 + 2.0 + 2.0)


def test_no_windage_object_has_no_leeway_and_no_spread():
    est = leeway_estimate("SLDMB", -2.0, -3.0, 1.0, tau_s=2000.0)
    assert (est.east_mps, est.north_mps, est.D_add_m2s) == (0.0, 0.0, 0.0)


def test_mean_and_spread_match_the_regressions():
    W = 5.0
    est = leeway_estimate("FV-DEBRIS", 0.0, W, 0.0, tau_s=1000.0)   # wind towards north
    fv = category("FV-DEBRIS")
    # downwind = north; the branches' crosswind +-0.36 % cancel in the mean
    assert est.north_mps == pytest.approx(fv.dw_slope_pct * W / 100, abs=0.003)
    assert est.east_mps == pytest.approx(0.0, abs=0.003)
    sd_dw = fv.dw_std_cms * (W / 20 + 0.5) / 100
    sd_cw = math.sqrt((fv.cwr_std_cms * (W / 20 + 0.5) / 100) ** 2 + (fv.cwr_slope_pct * W / 100) ** 2)
    assert math.sqrt(est.cov_m2s2[1][1]) == pytest.approx(sd_dw, rel=0.05)
    assert math.sqrt(est.cov_m2s2[0][0]) == pytest.approx(sd_cw, rel=0.05)
    assert est.D_add_m2s == pytest.approx(0.5 * (est.cov_m2s2[0][0] + est.cov_m2s2[1][1]) * 1000.0)
    # crosswind-right of a northward wind is east
    right, left = est.branches
    assert right.east_mps == pytest.approx(fv.cwr_slope_pct * W / 100, abs=0.003)
    assert left.east_mps == pytest.approx(fv.cwl_slope_pct * W / 100, abs=0.003)
    assert right.weight == left.weight == 0.5


def test_wind_error_widens_the_spread_and_the_estimate_is_deterministic():
    a = leeway_estimate("FV-DEBRIS", -2.0, -3.0, 0.0, 2000.0)
    b = leeway_estimate("FV-DEBRIS", -2.0, -3.0, 2.0, 2000.0)
    assert b.D_add_m2s > a.D_add_m2s
    assert leeway_estimate("FV-DEBRIS", -2.0, -3.0, 2.0, 2000.0) == b


def test_rotation_with_the_wind():
    e1 = leeway_estimate("PIW-1", 4.0, 0.0, 0.0, 0.0)
    e2 = leeway_estimate("PIW-1", 0.0, 4.0, 0.0, 0.0)
    assert np.hypot(e1.east_mps, e1.north_mps) == pytest.approx(np.hypot(e2.east_mps, e2.north_mps), rel=0.05)
    assert e1.east_mps > 0 and e2.north_mps > 0


def test_scenario_wind_gives_the_demo_leeway_and_tau_from_the_mission():
    mis = SC.mission(1)
    tau = leeway_tau_s(SC, mis)
    dep = SC.deployment("A")
    assert tau == pytest.approx(0.5 * (0.5 * (mis.start_s + mis.end_s) - dep.time_s))
    w = WindEstimate(mis.start_s, "station", 3.6, 33.7)
    est = leeway_for_wind(SC, mis, w)
    e, n = wind_enu(3.6, 33.7)
    # FV-DEBRIS is about 2 % of the wind, downwind (the simulator's true windage is 2 %)
    assert est.east_mps == pytest.approx(0.0197 * e, abs=0.004) and est.north_mps == pytest.approx(0.0197 * n, abs=0.004)
    assert est.category == "FV-DEBRIS" and est.D_add_m2s > 0


def test_leeway_from_wind_sources_precedence_and_cadence():
    mis = SC.mission(1)
    dep = SC.deployment(mis.deployment)
    lw = LeewayFromWind(SC, mis, "FV-DEBRIS")
    st = Station(SC, StationConfig(1, "hedac"))
    t0 = dep.time_s + 300

    def newest():
        return max((e for e in st.timeline.leeways if e.t_valid_s is not None), key=lambda e: e.t_valid_s)

    assert not lw.step(st, t0)                       # no wind yet: nothing
    lw.add(WindEstimate(t0, "station", 3.6, 33.7))
    assert lw.step(st, t0) and newest().t_valid_s == dep.time_s   # the first from the deployment
    assert newest().D_add_m2s == pytest.approx(lw.last.D_add_m2s)
    lw.add(WindEstimate(t0 + 60, "station", 3.6, 33.7))
    assert not lw.step(st, t0 + 60)                  # not due before leeway_update_s
    lw.add(WindEstimate(t0 + 90, "operator", 8.0, 90.0))      # the operator's entry wins at once
    assert lw.step(st, t0 + 90) and lw.source_in_use == "operator"
    assert newest().t_valid_s == t0 + 90 and newest().east_mps < -0.1   # wind from the east: drift west
    lw.set_category("PIW-1")
    assert lw.step(st, t0 + 93) and lw.last.category == "PIW-1"
    with pytest.raises(ValueError):
        lw.set_category("NOPE")
    assert not lw.add(WindEstimate(t0, "rumour", 3.0, 0.0))


def test_m_waits_for_the_first_leeway_and_drifts_once():
    """A GCS whose clock starts long after the loss, before the first wind estimate: its
    steps hold m at the deployment (the first leeway is in force from there, a drift
    before it would be replayed), then m drifts once, to the m of a leeway on time."""
    from services.gcs.inputs import apply_input

    mis = SC.mission(1)
    dep = SC.deployment(mis.deployment)
    t_start = dep.time_s + 1800                      # the clock starts 30 min after the loss
    st, lw = Station(SC, StationConfig(1, "hedac")), LeewayFromWind(SC, mis, "FV-DEBRIS")
    assert lw.holds_drift(st, t_start)
    for t in (t_start, t_start + 3, t_start + 6):    # no wind yet: m waits at the deployment
        assert apply_input(st, "step", None, t, lw) == []
    assert st.timeline.k == 0 and st.counters["steps_awaiting_leeway"] == 3
    apply_input(st, "wind", WindEstimate(t_start + 8, "station", 3.6, 33.7), t_start + 8, lw)
    apply_input(st, "step", None, t_start + 9, lw)
    assert not lw.holds_drift(st, t_start + 9) and st.counters["replays"] == 0
    assert st.timeline.k == st.timeline.index_at(t_start + 9)
    on_time = Station(SC, StationConfig(1, "hedac"))
    on_time.on_leeway(*lw.last_given)
    on_time.advance(t_start + 9)
    assert np.array_equal(st.field.m, on_time.field.m)
    # without any wind the hold ends at the search start
    bare, lw2 = Station(SC, StationConfig(1, "hedac")), LeewayFromWind(SC, mis, "FV-DEBRIS")
    assert lw2.holds_drift(bare, mis.start_s - 3) and not lw2.holds_drift(bare, mis.start_s)


def test_leeways_are_journalled_and_taken_again_after_a_restart(tmp_path):
    from services.gcs.checkpoint import LeewayJournal, resume, save_checkpoint

    mis = SC.mission(1)
    dep = SC.deployment(mis.deployment)
    st = Station(SC, StationConfig(1, "hedac"))
    lw = LeewayFromWind(SC, mis, "FV-DEBRIS")
    jr = LeewayJournal(tmp_path)
    t = dep.time_s + 300
    lw.add(WindEstimate(t, "station", 3.6, 33.7))
    assert lw.step(st, t)
    jr.append(*lw.last_given)
    st.advance(t + 30)
    save_checkpoint(tmp_path, *st.checkpoint_parts())
    lw.add(WindEstimate(t + 60, "operator", 6.0, 90.0))      # given after the checkpoint
    assert lw.step(st, t + 60)
    jr.append(*lw.last_given)
    jr.close()
    assert [x[0] for x in LeewayJournal.read(tmp_path)] == [dep.time_s, t + 60]
    again = Station(SC, StationConfig(1, "hedac"))
    out = resume(again, tmp_path)
    assert out.get("leeways_retaken") == 1
    got = sorted((e.t_valid_s, round(e.east_mps, 9)) for e in again.timeline.leeways if e.t_valid_s is not None)
    want = sorted((e.t_valid_s, round(e.east_mps, 9)) for e in st.timeline.leeways if e.t_valid_s is not None)
    assert got == want

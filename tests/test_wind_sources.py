"""Wind for the GCS: NMEA 0183 MWV/MWD (gateway codec and core), conventions, averaging,
CF NetCDF forecasts, and the sea simulator's weather station (truth wind with its error)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from services.drifter_gateway.core import GatewayCore
from services.drifter_gateway.wind import (WindSentenceError, checksum, mwd_sentence, mwv_sentence, parse_wind)
from shared.geo import KNOT_MPS
from shared.messages import WindEstimate, decode, encode
from shared.scenario import load_scenario
from shared.wind import WindAverager, WindForecast, wind_enu, wind_from, write_cf_wind
from simulators.sea.wind import WindReporter

SC = load_scenario()


def _frame(body: str) -> str:
    return f"${body}*{checksum(body)}"


def test_conventions():
    # a wind FROM the north blows towards the south
    assert wind_enu(5.0, 0.0) == pytest.approx((0.0, -5.0))
    assert wind_enu(5.0, 90.0) == pytest.approx((-5.0, 0.0))
    s, d = wind_from(-2.0, -3.0)        # the scenario's NE breeze
    assert s == pytest.approx(math.hypot(2, 3)) and d == pytest.approx(33.69, abs=0.01)
    assert wind_enu(*wind_from(1.3, -0.4)) == pytest.approx((1.3, -0.4))


def test_parse_mwv_mwd_units_and_round_trip():
    r = parse_wind(_frame("WIMWV,214.8,R,12.0,N,A"))
    assert (r.sentence, r.talker, r.from_deg) == ("MWV", "WI", 214.8) and r.speed_mps == pytest.approx(12 * KNOT_MPS)
    assert parse_wind(_frame("IIMWV,10.0,T,36.0,K,A")).speed_mps == pytest.approx(10.0)
    assert parse_wind(_frame("WIMWD,270.0,T,265.0,M,7.8,N,4.0,M")).speed_mps == 4.0
    assert parse_wind(_frame("WIMWD,270.0,T,,M,10.0,N,,M")).speed_mps == pytest.approx(10 * KNOT_MPS)
    for s in (mwv_sentence(33.7, 3.6), mwd_sentence(33.7, 3.6)):
        r = parse_wind(s)
        assert r.from_deg == pytest.approx(33.7) and r.speed_mps == pytest.approx(3.6)


@pytest.mark.parametrize("line,reason", [
    ("$WIMWV,214.8,R,12.0,N,A*00", "wind_checksum"),
    (_frame("WIMWV,214.8,R,12.0,N,V"), "wind_void"),
    (_frame("WIMWV,214.8,X,12.0,N,A"), "wind_malformed"),
    (_frame("WIMWV,abc,R,12.0,N,A"), "wind_malformed"),
    (_frame("WIMWV,214.8,R,12.0,Q,A"), "wind_malformed"),
    (_frame("WIMWV,214.8,R,12.0,N"), "wind_malformed"),
    (_frame("WIMWV,400.0,R,12.0,N,A"), "wind_range"),
    (_frame("WIMWV,10.0,R,99.0,M,A"), "wind_range"),
    (_frame("WIMWV,10.0,R,nan,M,A"), "wind_malformed"),
    (_frame("WIMWD,270.0,M,,M,,N,,M"), "wind_malformed"),
    ("$WIMWV,214.8,R,12.0,N,A", "wind_malformed"),
])
def test_bad_sentences_have_reasons(line, reason):
    with pytest.raises(WindSentenceError) as e:
        parse_wind(line)
    assert e.value.reason == reason


def test_gateway_core_publishes_wind_and_counts_every_line():
    core = GatewayCore(SC)
    t = SC.mission(1).start_s
    good = [mwv_sentence(33.7, 3.6), mwd_sentence(40.0, 4.0), "\r\n" + mwv_sentence(30.0, 3.0) + "\r\n"]
    bad = ["$WIMWV,214.8,R,12.0,N,A*00", _frame("WIMWV,214.8,R,12.0,N,V"), _frame("WIMWV,1,R,500,M,A")]
    winds = []
    for i, line in enumerate(good + bad + ["$GPGGA,1,2,3*00"]):
        res = core.process(line.encode(), t + i)
        winds += res.winds
    assert [w.source for w in winds] == ["station"] * 3
    assert winds[0].t_s == t and winds[0].speed_mps == pytest.approx(3.6) and math.isnan(winds[0].sigma_mps)
    c = core.counters()
    assert c["wind_accepted"] == 3 and c["rejected_wind_checksum"] == 1 and c["rejected_wind_void"] == 1
    assert c["rejected_wind_range"] == 1 and c["ignored_not_ais"] == 1
    assert c["lines"] == c["accepted_lines"] + c["rejected"] + c["ignored"] + c["pending_lines"]
    assert encode(decode(encode(winds[0]))) == encode(winds[0])


def test_averager_mean_and_error():
    avg = WindAverager(window_s=600.0, default_sigma_mps=1.0)
    assert avg.mean(0.0) is None
    for k, (s, d) in enumerate([(4.0, 0.0), (4.0, 90.0)]):
        avg.add(WindEstimate(100.0 * k, "station", s, d))
    m = avg.mean(150.0)
    e, n = wind_enu(m.speed_mps, m.from_deg)
    assert (e, n) == pytest.approx((-2.0, -2.0))
    assert m.sigma_mps == pytest.approx(math.sqrt(1.0 + 0.5 * (4.0 + 4.0)))   # sigma^2 + scatter
    avg.add(WindEstimate(2000.0, "station", 3.0, 180.0, sigma_mps=0.2))
    m = avg.mean(2000.0)                      # the old ones left the window
    assert m.speed_mps == pytest.approx(3.0) and m.sigma_mps == pytest.approx(0.2)


@pytest.mark.parametrize("names", [("eastward_wind", "northward_wind"), ("x_wind", "y_wind")])
def test_cf_netcdf_forecast(tmp_path, names):
    t0 = SC.mission(1).start_s
    ts = np.array([t0 - 3600, t0, t0 + 3600])
    lat, lon = np.array([44.90, 44.95]), np.array([14.35, 14.40])
    e = np.zeros((3, 2, 2)) + np.array([-1.0, -2.0, -3.0])[:, None, None]
    n = np.zeros((3, 2, 2)) - 3.0
    n[:, 1, 1] = 5.0
    p = tmp_path / "wind.nc"
    write_cf_wind(p, ts, lat, lon, e, n)
    if names != ("eastward_wind", "northward_wind"):
        import netCDF4
        with netCDF4.Dataset(p, "a") as ds:
            ds["u10"].standard_name, ds["v10"].standard_name = names
    fc = WindForecast.from_netcdf(p)
    assert fc.at(t0 + 1800, 44.91, 14.36) == pytest.approx((-2.5, -3.0))     # linear in time
    assert fc.at(t0, 44.96, 14.41) == pytest.approx((-2.0, 5.0))             # nearest point
    assert fc.at(t0 + 99999, 44.91, 14.36) == pytest.approx((-3.0, -3.0))    # held past the end
    w = fc.estimate(t0, 44.91, 14.36, 0.8)
    assert w.source == "forecast" and w.sigma_mps == 0.8 and wind_enu(w.speed_mps, w.from_deg) == pytest.approx((-2, -3))


def test_forecast_without_wind_is_refused(tmp_path):
    import netCDF4
    p = tmp_path / "empty.nc"
    with netCDF4.Dataset(p, "w") as ds:
        ds.createDimension("time", 1)
        v = ds.createVariable("time", "f8", ("time",))
        v.units, v.standard_name = "seconds since 1970-01-01", "time"
    with pytest.raises(ValueError, match="no eastward_wind"):
        WindForecast.from_netcdf(p)


def test_sim_station_reports_truth_with_the_declared_error():
    t0 = SC.mission(1).start_s
    exact = dataclasses.replace(SC, sim_wind=dataclasses.replace(SC.sim_wind, bias_speed_mps=0.0, bias_dir_deg=0.0,
                                                                 noise_mps=0.0))
    r = WindReporter(exact)
    s, d = r.reported(t0)
    assert (s, d) == pytest.approx(wind_from(*SC.truth.wind_mps))
    # with the scenario's bias and noise: the mean over many reports is the biased wind
    rep = WindReporter(SC)
    ts = rep.report_times(t0, t0 + 3600 * 20)
    assert len(ts) == 1200 and np.all(np.diff(ts) == SC.sim_wind.interval_s)
    vec = np.array([wind_enu(*rep.reported(t)) for t in ts])
    want = wind_enu(math.hypot(*SC.truth.wind_mps) + SC.sim_wind.bias_speed_mps,
                    wind_from(*SC.truth.wind_mps)[1] + SC.sim_wind.bias_dir_deg)
    assert vec.mean(axis=0) == pytest.approx(want, abs=0.05)
    assert vec.std(axis=0) == pytest.approx([SC.sim_wind.noise_mps] * 2, rel=0.1)
    # deterministic per report time, and the estimate is its MWV sentence as the gateway parses it
    assert rep.reported(t0 + 60) == rep.reported(t0 + 60)
    core = GatewayCore(SC)
    via_gateway = core.process(rep.sentences(t0 + 60)[0], t0 + 60).winds[0]
    assert encode(rep.estimate(t0 + 60)) == encode(via_gateway)
    # the truth windage is nowhere in what the station sends
    assert all("windage" not in s for s in rep.sentences(t0))

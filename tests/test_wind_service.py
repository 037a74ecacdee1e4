"""Wind over real processes and a real router: the sea simulator's weather station sends
MWV/MWD to the gateway, the gateway publishes WindEstimate, the GCS turns it into the
search object's leeway; the operator's `valun wind set` and category change take over."""
from __future__ import annotations

import math
import socket
import time

import pytest

from services.drifter_gateway.wind import checksum
from shared.clock import MissionClock
from shared.keys import Keys
from shared.messages import ActionAck, OperatorAction, ServiceStatus, WindEstimate
from shared.scenario import load_scenario
from shared.wind import wind_enu, wind_from
from tests.conftest import eventually, free_port

pytestmark = [pytest.mark.integration, pytest.mark.slow]
SCALE = 20.0


def test_wind_from_station_to_gcs_leeway(services, bus, tmp_path):
    sc = load_scenario()
    k = Keys(sc.name)
    mis = sc.mission(1)
    dep = sc.deployment(mis.deployment)
    clock = MissionClock(dep.time_s + 600.0, SCALE)          # during the drift, before the search
    env = {"VALUN_CLOCK": clock.to_env()}
    winds: list[WindEstimate] = []
    gcs_status: list[ServiceStatus] = []
    gw_status: list[ServiceStatus] = []
    acks: list[ActionAck] = []
    bus.subscribe(k.wind("*"), lambda key, m: winds.append(m), expect=WindEstimate)
    bus.subscribe(k.status("gcs"), lambda key, m: gcs_status.append(m), expect=ServiceStatus)
    bus.subscribe(k.status("gateway"), lambda key, m: gw_status.append(m), expect=ServiceStatus)
    bus.subscribe(k.action_ack, lambda key, m: acks.append(m), expect=ActionAck)

    udp = free_port(socket.SOCK_DGRAM)
    gw = services.start("gateway", "--udp", f"127.0.0.1:{udp}", "--log-dir", str(tmp_path / "nmea"),
                        "--status-interval", "0.3", env=env)
    gw.wait_for("valun gateway ready", 30)
    gcs = services.start("gcs", "--mission-id", "1", "--state-dir", str(tmp_path / "gcs"), "--status-interval",
                         "0.3", env=env)
    gcs.wait_for("valun gcs ready", 60)
    sim = services.start("sea-sim", "--ais-udp", f"127.0.0.1:{udp}", "--status-interval", "0.5", env=env)
    sim.wait_for("valun sea-sim ready", 60)
    # a corrupted and a void sentence from a bad station: counted, logged, not published
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(b"$WIMWV,214.8,R,12.0,N,A*00\r\n", ("127.0.0.1", udp))
        body = "WIMWV,214.8,R,12.0,N,V"
        s.sendto(f"${body}*{checksum(body)}\r\n".encode(), ("127.0.0.1", udp))

    # the station's reports reach the bus as WindEstimate ...
    assert eventually(lambda: any(w.source == "station" for w in winds), 60), gw.output()[-2000:]
    w = next(w for w in winds if w.source == "station")
    truth_speed, truth_from = wind_from(*sc.truth.wind_mps)
    assert abs(w.speed_mps - truth_speed) < 2.5 and abs((w.from_deg - truth_from + 180) % 360 - 180) < 40
    assert eventually(lambda: gw_status and gw_status[-1].counters.get("rejected_wind_checksum", 0) >= 1
                      and gw_status[-1].counters.get("rejected_wind_void", 0) >= 1
                      and gw_status[-1].counters.get("wind_accepted", 0) >= 1, 30)

    # ... and the GCS drifts m with the declared category's leeway in that wind
    def gcs_detail(pred):
        return eventually(lambda: gcs_status and pred(gcs_status[-1].detail), 60)

    assert gcs_detail(lambda d: d.get("wind_source") == "station"), gcs.output()[-3000:]
    d = gcs_status[-1].detail
    assert d["leeway_category"] == "FV-DEBRIS" and "FV-DEBRIS" in d["leeway"]
    e, n = wind_enu(w.speed_mps, w.from_deg)
    assert math.hypot(d["leeway_east_mps"] - 0.0197 * e, d["leeway_north_mps"] - 0.0197 * n) < 0.02
    assert d["leeway_D_add_m2s"] > 0.5            # the leeway's uncertainty enters m as spread
    assert gcs_status[-1].counters.get("wind_estimates", 0) >= 1

    # the operator's constant takes precedence over the station
    ws = services.start("wind", "set", "--from-deg", "90", "--speed-mps", "6", "--sigma-mps", "0.5", env=env)
    assert ws.p.wait(60) == 0, ws.output()
    assert gcs_detail(lambda d: d.get("wind_source") == "operator"), gcs.output()[-3000:]
    d = gcs_status[-1].detail
    assert d["leeway_east_mps"] < -0.08 and abs(d["leeway_north_mps"]) < 0.03   # from the east: drift west

    # and the operator can change the search object's category
    bus.publish(k.operator_action("gcs"), OperatorAction("a1", "set_leeway_category", "PIW-1", clock.now(), "test"))
    bus.publish(k.operator_action("gcs"), OperatorAction("a2", "set_leeway_category", "BOARD", clock.now(), "test"))
    assert eventually(lambda: {a.action_id for a in acks} >= {"a1", "a2"}, 30)
    by_id = {a.action_id: a for a in acks}
    assert by_id["a1"].ok and not by_id["a2"].ok and "unknown leeway category" in by_id["a2"].detail
    assert gcs_detail(lambda d: d.get("leeway_category") == "PIW-1" and "PIW-1" in d.get("leeway", ""))
    # nothing the GCS logged names the simulator's true windage
    assert "windage" not in gcs.output()
    time.sleep(0.2)


def test_wind_forecast_publishes_the_file_at_the_search_area(services, bus, tmp_path):
    import numpy as np

    from shared.wind import write_cf_wind

    sc = load_scenario()
    k = Keys(sc.name)
    t0 = sc.mission(1).start_s
    clock = MissionClock(t0, 10.0)
    ts = np.array([t0 - 3600.0, t0 + 3600.0])
    lat, lon = np.array([44.90, 44.95]), np.array([14.35, 14.40])
    e = np.stack([np.full((2, 2), -4.0), np.full((2, 2), 0.0)])      # east wind fading out
    n = np.full((2, 2, 2), -1.0)
    p = tmp_path / "forecast.nc"
    write_cf_wind(p, ts, lat, lon, e, n)
    got: list[WindEstimate] = []
    bus.subscribe(k.wind("forecast"), lambda key, m: got.append(m), expect=WindEstimate)
    fc = services.start("wind", "forecast", str(p), "--every-s", "60", "--sigma-mps", "1.5",
                        env={"VALUN_CLOCK": clock.to_env()})
    fc.wait_for("valun wind forecast ready", 30)
    assert eventually(lambda: len(got) >= 2, 30), fc.output()
    for w in got[:2]:
        we, wn = wind_enu(w.speed_mps, w.from_deg)
        frac = (w.t_s - ts[0]) / (ts[1] - ts[0])
        assert (we, wn) == pytest.approx((-4.0 * (1 - frac), -1.0), abs=1e-3)
        assert w.source == "forecast" and w.sigma_mps == 1.5
    assert got[1].t_s - got[0].t_s == pytest.approx(60.0)
    bad = services.start("wind", "forecast", str(tmp_path / "missing.nc"))
    assert bad.p.wait(30) == 2 and "valun wind:" in bad.output()

"""Gateway core: AIS decoding (checksum, multi-sentence, tag blocks, ignored types),
validation by reason, fix timestamps from the UTC second, velocities, accounting."""
import math

import numpy as np
import pytest

from services.drifter_gateway.core import GatewayCore
from services.drifter_gateway.validate import ValidationConfig, report_time
from shared.scenario import load_scenario
from simulators.sea.ais import corrupt_sentence, encode_position, encode_static, nmea_sentence, split_payload
from pyais import encode_dict


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("valun_bay")


T0 = 1749024600.0  # 10:10 local, a whole minute


def pos(scenario, x, y, t, mmsi=972000005, sog=0.1, cog=90.0, msg_type=18):
    lat, lon = scenario.frame.to_latlon(x, y)
    return encode_position(mmsi, lat, lon, sog, cog, t, msg_type)[0]


def check_invariant(core):
    c = core.counters()
    assert c["lines"] == c["accepted_lines"] + c["rejected"] + c["ignored"] + c["pending_lines"]


def test_report_time_from_second():
    assert report_time(17, T0 + 17.4) == T0 + 17
    assert report_time(59, T0 + 61.0) == T0 + 59          # a report 2 s old from the previous minute
    assert report_time(3, T0 + 1.0) == T0 + 3             # 2 s in the future: clock skew allowed
    assert report_time(20, T0 + 10.0) == T0 + 20 - 60     # 50 s old
    assert report_time(None, T0 + 12.5) == T0 + 12.5


def test_accepts_position_types_and_ignores_others(scenario):
    core = GatewayCore(scenario)
    x, y = 1600.0, -1400.0
    for k, typ in enumerate((1, 2, 3, 18)):
        lat, lon = scenario.frame.to_latlon(x + 2 * k, y)
        d = {"type": typ, "msg_type": typ, "mmsi": 972000005, "lat": lat, "lon": lon, "speed": 0.2, "course": 90.0,
             "second": (10 * k) % 60, "heading": 511}
        res = core.process(encode_dict(d, talker_id="AI", sentence_type="VDM")[0], T0 + 10 * k + 0.3)
        assert len(res.fixes) == 1, (typ, res.rejections)
        assert res.fixes[0].msg_type == typ
    lat, lon = scenario.frame.to_latlon(x + 10, y)
    t19 = encode_dict({"type": 19, "msg_type": 19, "mmsi": 972000005, "lat": lat, "lon": lon, "speed": 0.2, "course": 90.0,
                       "second": 40, "shipname": "X"}, talker_id="AI", sentence_type="VDM")
    res = [core.process(s, T0 + 40.5) for s in t19]
    assert sum(len(r.fixes) for r in res) == 1
    # other AIS types, other NMEA sentences: ignored, counted, no fix
    five = encode_dict({"type": 5, "mmsi": 972000005, "shipname": "DRIFTER 5"}, talker_id="AI", sentence_type="VDM")
    assert len(five) == 2
    for s in five + encode_static(972000005, "DRIFTER 5") + ["$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A"]:
        assert not core.process(s, T0 + 41).fixes
    c = core.counters()
    assert c["accepted"] == 5 and c["ignored_type_5"] == 2 and c["ignored_type_24"] == 1 and c["ignored_not_ais"] == 1
    check_invariant(core)


def test_fix_fields(scenario):
    core = GatewayCore(scenario)
    fix = core.process(pos(scenario, 1600.0, -1400.0, T0 + 7, sog=0.3, cog=90.0), T0 + 7.8).fixes[0]
    assert fix.drifter_id == 5 and fix.role == "fit" and fix.mmsi == 972000005 and fix.t_s == T0 + 7
    assert fix.x_m == pytest.approx(1600.0, abs=0.3) and fix.y_m == pytest.approx(-1400.0, abs=0.3)
    assert fix.sog_mps == pytest.approx(0.3, abs=0.03) and fix.cog_deg == pytest.approx(90.0, abs=0.1)
    assert fix.ve_mps == pytest.approx(fix.sog_mps, abs=1e-3) and abs(fix.vn_mps) < 1e-3
    assert math.isnan(fix.ve_track_mps)
    # validation drifter, unknown MMSI
    f10 = core.process(pos(scenario, 1900.0, -1200.0, T0 + 8, mmsi=972000010), T0 + 8.1).fixes[0]
    assert f10.drifter_id == 10 and f10.role == "validation"
    unk = core.process(pos(scenario, 1900.0, -1200.0, T0 + 8, mmsi=123456789), T0 + 8.1).fixes[0]
    assert unk.role == "unknown" and unk.drifter_id == 123456789


def test_track_velocity_over_baseline(scenario):
    core = GatewayCore(scenario, ValidationConfig(track_baseline_s=60.0))
    ve, vn = 0.12, -0.05
    fixes = []
    for k in range(13):
        t = T0 + 10 * k
        fixes += core.process(pos(scenario, 1000 + ve * 10 * k, -1000 + vn * 10 * k, t), t + 0.2).fixes
    assert len(fixes) == 13
    assert fixes[1].ve_track_mps == pytest.approx(ve, abs=0.02)  # only the previous fix exists
    last = fixes[-1]
    assert last.ve_track_mps == pytest.approx(ve, abs=0.005) and last.vn_track_mps == pytest.approx(vn, abs=0.005)


def test_multi_sentence_assembly(scenario):
    core = GatewayCore(scenario)
    line = pos(scenario, 1600.0, -1400.0, T0 + 1, msg_type=1)
    a, b, c = split_payload(line, 3, seq_id=2)
    assert not core.process(a, T0 + 1.1).fixes and core.pending_lines == 1
    assert not core.process(b, T0 + 1.2).fixes
    (fix,) = core.process(c, T0 + 1.3).fixes
    assert fix.msg_type == 1 and core.counters()["accepted_lines"] == 3
    # interleaved groups on different sequence ids
    l1 = pos(scenario, 1602.0, -1400.0, T0 + 11, msg_type=1)
    l2 = pos(scenario, 1900.0, -1200.0, T0 + 11, mmsi=972000010, msg_type=1)
    p1, p2 = split_payload(l1, 2, seq_id=3), split_payload(l2, 2, seq_id=4)
    got = [core.process(s, T0 + 11.2).fixes for s in (p1[0], p2[0], p2[1], p1[1])]
    assert [len(g) for g in got] == [0, 0, 1, 1]
    # missing middle fragment -> incomplete, out of order fragments -> incomplete
    l3 = pos(scenario, 1604.0, -1400.0, T0 + 21, msg_type=1)
    q = split_payload(l3, 3, seq_id=5)
    core.process(q[0], T0 + 21.1)
    core.process(q[2], T0 + 21.2)
    assert core.counters()["rejected_incomplete"] == 2
    core.process(q[1], T0 + 21.3)
    assert core.counters()["rejected_incomplete"] == 3
    # a group that never completes times out
    r = split_payload(pos(scenario, 1606.0, -1400.0, T0 + 31, msg_type=1), 2, seq_id=6)
    core.process(r[0], T0 + 31.1)
    assert core.pending_lines == 1
    core.flush(T0 + 31.1 + core.config.fragment_timeout_s + 1)
    assert core.pending_lines == 0 and core.counters()["rejected_incomplete"] == 4
    check_invariant(core)


def test_tag_block_and_vdo(scenario):
    core = GatewayCore(scenario)
    line = pos(scenario, 1600.0, -1400.0, T0 + 3)
    tag = "s:rx1,c:1749024603"
    tagged = f"\\{tag}*{_xor(tag):02X}\\{line}"
    assert len(core.process(tagged, T0 + 3.2).fixes) == 1
    vdo = line.replace("!AIVDM", "!AIVDO")
    body = vdo[1:vdo.index("*")]
    assert len(core.process(nmea_sentence(body), T0 + 13.2).fixes) == 0  # same payload: a duplicate
    assert core.counters()["rejected_duplicate"] == 1


def _xor(s):
    v = 0
    for ch in s.encode():
        v ^= ch
    return v


def test_rejections_by_reason(scenario):
    cfg = ValidationConfig(margin_m=500.0, max_speed_mps=2.0, max_jump_m=1000.0, stale_s=30.0)
    core = GatewayCore(scenario, cfg)
    x0, y0, x1, y1 = scenario.domain.box_m.bounds
    good = pos(scenario, 1600.0, -1400.0, T0 + 0)
    assert core.process(good, T0 + 0.5).fixes
    cases = [
        (corrupt_sentence(good, np.random.default_rng(1)), T0 + 1, "checksum"),
        (good[:20], T0 + 1, "malformed"),
        ("hello world", T0 + 1, "malformed"),
        (b"\x00\xff\x13!AIVDM", T0 + 1, "malformed"),
        (good, T0 + 2, "duplicate"),
        (pos(scenario, x1 + 800.0, 0.0, T0 + 12), T0 + 12.2, "outside_domain"),
        (pos(scenario, 1600.0, -1400.0, T0 + 13, sog=12.0), T0 + 13.5, "implausible_speed"),
        (pos(scenario, 1600.0 + 1500.0, -1400.0, T0 + 14), T0 + 14.5, "implausible_jump"),
        (pos(scenario, 1600.0 + 200.0, -1400.0, T0 + 15), T0 + 15.5, "implausible_speed"),
        (pos(scenario, 1601.0, -1400.0, T0 + 20), T0 + 20 + 40, "stale"),
        (pos(scenario, 1601.0, -1400.0, T0 + 0, cog=91.0), T0 + 5, "out_of_order"),
        (encode_dict({"type": 18, "mmsi": 972000005, "lat": 91, "lon": 181, "second": 30}, talker_id="AI",
                     sentence_type="VDM")[0], T0 + 30.5, "no_position"),
    ]
    for line, t_rx, reason in cases:
        res = core.process(line, t_rx)
        assert not res.fixes, reason
        assert [r.reason for r in res.rejections] == [reason], (reason, res.rejections)
    # the drifter keeps going after all that
    assert core.process(pos(scenario, 1602.0, -1400.0, T0 + 70), T0 + 70.3).fixes
    c = core.counters()
    assert c["accepted"] == 2 and c["rejected"] == len(cases)
    check_invariant(core)


def test_wild_first_fix_recovers(scenario):
    """A wrong first position must not lock the drifter out: two consistent rejected
    positions start a new track."""
    core = GatewayCore(scenario)
    assert core.process(pos(scenario, 3000.0, 3000.0, T0), T0 + 0.1).fixes  # wild first fix
    assert not core.process(pos(scenario, 1600.0, -1400.0, T0 + 10), T0 + 10.1).fixes
    assert core.process(pos(scenario, 1601.0, -1400.0, T0 + 20), T0 + 20.1).fixes
    assert core.process(pos(scenario, 1602.0, -1400.0, T0 + 30), T0 + 30.1).fixes

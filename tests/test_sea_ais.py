"""The simulator's AIS encoding (pyais round trip) and its fault injector."""
import math
from collections import Counter

import numpy as np
import pytest
from pyais import decode
from pyais.messages import NMEAMessage

from shared.geo import KNOT_MPS
from simulators.sea.ais import (AisFaults, FaultInjector, corrupt_sentence, encode_position, encode_static,
                                garbage_line, split_payload)


@pytest.mark.parametrize("msg_type", [18, 1])
def test_position_round_trip(msg_type):
    t = 1749024600.0 + 37.6
    lines = encode_position(972000005, 44.92345, 14.38765, 0.21, 123.45, t, msg_type)
    assert len(lines) == 1 and lines[0].startswith("!AIVDM,1,1,")
    assert NMEAMessage(lines[0].encode()).is_valid
    m = decode(lines[0]).asdict()
    assert m["msg_type"] == msg_type and m["mmsi"] == 972000005
    assert m["lat"] == pytest.approx(44.92345, abs=2e-6) and m["lon"] == pytest.approx(14.38765, abs=2e-6)
    assert m["speed"] == pytest.approx(0.21 / KNOT_MPS, abs=0.051)
    assert m["course"] == pytest.approx(123.45, abs=0.051)
    assert m["second"] == int(t) % 60
    if msg_type == 1:
        assert int(m["status"]) == 14


def test_not_available_fields():
    m = decode(encode_position(972000001, 44.9, 14.3, math.nan, math.nan, 0.0)[0]).asdict()
    assert m["speed"] == pytest.approx(102.3) and m["course"] == pytest.approx(360.0)


def test_static_split_and_corrupt():
    st = encode_static(972000003, "DRIFTER 3")
    assert decode(st[0]).msg_type == 24
    line = encode_position(972000003, 44.93, 14.36, 0.1, 10.0, 5.0)[0]
    parts = split_payload(line, 3, seq_id=7)
    assert len(parts) == 3 and all(NMEAMessage(p.encode()).is_valid for p in parts)
    assert decode(*[p.encode() for p in parts]).asdict()["mmsi"] == 972000003
    rng = np.random.default_rng(0)
    for _ in range(50):
        bad = corrupt_sentence(line, rng)
        assert bad != line and not NMEAMessage(bad.encode()).is_valid
        junk = garbage_line(rng)
        assert junk[0] not in "!$\\"


def test_fault_fates_are_seeded_and_proportional():
    faults = AisFaults.from_dict({"drop": 0.1, "corrupt": 0.1, "duplicate": 0.1, "delay": 0.1, "stale": 0.05,
                                  "jump": 0.05, "garbage": 0.1, "seed": 3})

    def run():
        inj = FaultInjector(faults)
        fates = Counter()
        offsets = []

        def encode_at(dx, dy):
            offsets.append((dx, dy))
            return [encode_position(972000001, 44.93, 14.36, 0.1, 10.0, 0.0)[0]]

        for k in range(4000):
            out = inj.report(k % 12, 972000000 + k % 12, 1000.0 + k, encode_at)
            for o in out:
                fates[o.fate] += 1
                if o.fate == "delay":
                    assert 0 <= o.due_s - o.t_report_s <= faults.delay_max_s
                if o.fate == "stale":
                    assert o.due_s - o.t_report_s == faults.stale_delay_s
                if o.fate == "jump":
                    dx, dy = offsets[-1]
                    assert math.hypot(dx, dy) == pytest.approx(faults.jump_m, abs=1)
        return fates

    a, b = run(), run()
    assert a == b
    n = 4000
    for fate, p in [("drop", 0.1), ("corrupt", 0.1), ("duplicate", 0.1), ("delay", 0.1), ("garbage", 0.1)]:
        assert abs(a[fate] / n - p) < 0.03, (fate, a[fate])
    # a duplicated report is one good line plus one duplicate line
    assert a["good"] > 0.4 * n


def test_fault_settings_validated():
    with pytest.raises(ValueError):
        AisFaults.from_dict({"dorp": 0.1})
    with pytest.raises(ValueError):
        AisFaults.from_dict({"drop": 0.7, "corrupt": 0.6})
    f = AisFaults.from_dict({"silent": [[3, 60, 120]]})
    assert f.is_silent(3, 60) and f.is_silent(3, 119) and not f.is_silent(3, 120) and not f.is_silent(4, 90)

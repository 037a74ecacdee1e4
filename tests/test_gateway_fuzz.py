"""Property-based fuzzing of the gateway core: arbitrary bytes, truncated and bit-flipped
sentences never raise, every line is accounted once, and no damaged line is accepted."""
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pyais.messages import NMEAMessage

from services.drifter_gateway.core import GatewayCore
from shared.scenario import load_scenario
from simulators.sea.ais import encode_position, encode_static, split_payload

SCENARIO = load_scenario("valun_bay")
T0 = 1749024600.0


def _good_lines():
    out = []
    for k in range(12):
        x, y = 1500.0 + 5 * k, -1400.0 + 3 * k
        lat, lon = SCENARIO.frame.to_latlon(x, y)
        line = encode_position(972000001 + k, lat, lon, 0.1 * k, 30.0 * k, T0 + k, 1 if k % 2 else 18)[0]
        out.append(line)
    out.append(split_payload(out[0], 2, seq_id=1))
    out.append(encode_static(972000002, "DRIFTER 2")[0])
    return out


GOOD = [g for g in _good_lines() if isinstance(g, str)]
SPLIT = [g for g in _good_lines() if isinstance(g, list)][0]


def check_accounting(core):
    c = core.counters()
    assert c["lines"] == c["accepted_lines"] + c["rejected"] + c["ignored"] + c["pending_lines"]


@st.composite
def damaged(draw):
    """A valid sentence truncated, bit-flipped, spliced or extended."""
    line = draw(st.sampled_from(GOOD)).encode()
    how = draw(st.sampled_from(["truncate", "flip", "splice", "extend", "insert"]))
    if how == "truncate":
        n = draw(st.integers(0, len(line) - 1))
        return line[:n]
    if how == "flip":
        i = draw(st.integers(0, len(line) - 1))
        bit = draw(st.integers(0, 7))
        b = bytearray(line)
        b[i] ^= 1 << bit
        return bytes(b)
    if how == "splice":
        other = draw(st.sampled_from(GOOD)).encode()
        i, j = draw(st.integers(0, len(line))), draw(st.integers(0, len(other)))
        return line[:i] + other[j:]
    if how == "insert":
        i = draw(st.integers(0, len(line)))
        return line[:i] + draw(st.binary(min_size=1, max_size=8)) + line[i:]
    return line + draw(st.binary(min_size=1, max_size=20))


lines_strategy = st.lists(st.one_of(st.binary(max_size=120), damaged(), st.sampled_from(GOOD).map(str.encode),
                                    st.text(max_size=80).map(lambda s: s.encode("utf-8", "replace"))),
                          min_size=1, max_size=30)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(lines_strategy)
def test_fuzz_never_raises_and_counts_everything(lines):
    core = GatewayCore(SCENARIO)
    accepted_raw = []
    for k, raw in enumerate(lines):
        res = core.process(raw, T0 + 0.5 + 0.01 * k)
        if res.fixes:
            accepted_raw.append(raw)
        check_accounting(core)
    core.flush(T0 + 1000.0)
    check_accounting(core)
    assert core.pending_lines == 0
    # an accepted single line must be a checksum-valid sentence
    for raw in accepted_raw:
        text = raw.decode("ascii").strip("\r\n\t \x00")
        start = text.rfind("\\") + 1
        assert NMEAMessage(text[start:].encode()).is_valid


@settings(max_examples=200, deadline=None)
@given(st.lists(damaged(), min_size=1, max_size=20))
def test_damaged_sentences_rejected_or_harmless(lines):
    """Damaged copies of good sentences: every one is counted; when accepted it decodes
    to a checksum-valid sentence (a flip that left the checksum right is a different,
    valid sentence)."""
    core = GatewayCore(SCENARIO)
    n_bad = 0
    for k, raw in enumerate(lines):
        res = core.process(raw, T0 + 0.5 + 0.01 * k)
        n_bad += len(res.rejections)
        for f in res.fixes:
            assert np.isfinite(f.x_m) and np.isfinite(f.y_m)
    core.flush(T0 + 1000.0)
    c = core.counters()
    assert c["lines"] == len(lines)
    assert c["rejected"] + c["ignored"] + c["accepted_lines"] == len(lines)


def test_fragments_then_garbage_then_rest():
    core = GatewayCore(SCENARIO)
    core.process(SPLIT[0], T0 + 0.5)
    core.process(b"\xde\xad\xbe\xef", T0 + 0.6)
    res = core.process(SPLIT[1], T0 + 0.7)
    assert len(res.fixes) == 1
    check_accounting(core)

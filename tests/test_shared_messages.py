"""shared.messages: the msgpack codec round-trips every message type (arrays as raw
little-endian bytes with shape and dtype), and anything else raises DecodeError: corrupt,
truncated, unknown, wrong-typed payloads, and a hypothesis fuzz of arbitrary bytes,
bit flips and well-formed envelopes with random values."""
import dataclasses
import enum
import json
import math
import typing

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shared.messages import (CODEC_VERSION, MESSAGE_TYPES, ClockState, DecodeError, Detection, DrifterFix,
                             FieldSnapshot, FlowField, GridSpec, ImageCapture, SeaTruth, ServiceStatus, decode,
                             encode, to_jsonable)

GRID = GridSpec(-3550.0, -4000.0, 20.0, 4, 3)


def sample(cls: type) -> typing.Any:
    """An instance of any message type, every field set to a non-default value (so a
    new message type is covered without editing this test)."""
    hints = typing.get_type_hints(cls)
    values = {}
    for i, f in enumerate(dataclasses.fields(cls)):
        h = hints[f.name]
        if h is float:
            values[f.name] = 1.25 + i
        elif h is int:
            values[f.name] = 7 + i
        elif h is bool:
            values[f.name] = True
        elif h is str:
            values[f.name] = f"{f.name}-é"
        elif isinstance(h, type) and issubclass(h, enum.StrEnum):
            values[f.name] = list(h)[-1].value
        elif h is np.ndarray:
            values[f.name] = np.arange(6, dtype=np.float32).reshape(2, 3) + i
        elif h is GridSpec:
            values[f.name] = GRID
        elif typing.get_origin(h) is dict:
            values[f.name] = {"a": 1, "b": 2}
        else:
            raise AssertionError(f"{cls.__name__}.{f.name}: no sample for {h}")
    return cls(**values)


def assert_same(a, b):
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y, equal_nan=True), f.name
        elif isinstance(x, float) and math.isnan(x):
            assert math.isnan(y), f.name
        elif dataclasses.is_dataclass(x):
            assert_same(x, y)
        else:
            assert x == y and type(x) is type(y), f.name


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_round_trip_every_type(name):
    msg = sample(MESSAGE_TYPES[name])
    out = decode(encode(msg))
    assert_same(msg, out)
    assert decode(encode(msg), MESSAGE_TYPES[name]) is not None
    json.dumps(to_jsonable(out), allow_nan=False)  # listen's view is valid JSON


def realistic():
    fix = DrifterFix(3, 972000003, 1749024610.0, 44.94, 14.345, -1500.2, 444.1, 0.12, 250.0, -0.11, -0.04)
    flow = FlowField(1749025200.0, GRID, np.full((3, 4), 0.1, np.float32), np.zeros((3, 4), np.float32),
                     E_d_mps=0.021, b=np.linspace(-0.3, 0.3, 16))
    snap = FieldSnapshot(1.0, GRID, np.random.default_rng(0).random((3, 4)).astype(np.float32), 0.25, 0.01, 0.7, 5.0)
    cap = ImageCapture(1, "1-17", 17, 2.0, 44.92, 14.38, 75.0, np.array([0.5, 0.5, -0.5, 0.5]), 90.0, True,
                       footprint_latlon=np.array([[44.9, 14.3], [44.9, 14.31], [44.89, 14.31], [44.89, 14.3]]))
    det = Detection("1-17", 1, 2.0, "target", 0.91, np.array([10, 20, 40, 50], np.float32))
    truth = SeaTruth(3.0, np.arange(12, dtype=np.int32), np.zeros((12, 2)), np.arange(4, dtype=np.int32),
                     np.ones((4, 2)), "A")
    status = ServiceStatus("gateway", "lu", 4.0, "running", {"accepted": 10, "bad_checksum": 2},
                           {"last_fix": {"3": [44.9, 14.3]}, "note": None})
    return [fix, flow, snap, cap, det, truth, status, ClockState(1.0, 2.0, 60.0)]


@pytest.mark.parametrize("msg", realistic(), ids=lambda m: type(m).__name__)
def test_round_trip_realistic(msg):
    assert_same(msg, decode(encode(msg)))


def test_arrays_travel_as_raw_little_endian_bytes():
    big = np.arange(12, dtype=">f8").reshape(3, 4)
    env = msgpack.unpackb(encode(FlowField(0.0, GRID, big, big[:, ::-1], b=np.array(5.0))), raw=False)
    u = env["data"]["u_mps"]
    assert u == {"__nd__": 1, "dtype": "<f8", "shape": [3, 4], "data": big.astype("<f8").tobytes()}
    out = decode(encode(FlowField(0.0, GRID, big, big[:, ::-1], b=np.array(5.0))))
    assert out.u_mps.dtype == np.dtype("<f8") and np.array_equal(out.u_mps, big)
    assert np.array_equal(out.v_mps, big[:, ::-1])          # non-contiguous input
    assert out.b.shape == () and float(out.b) == 5.0         # 0-d
    assert out.u_mps.flags.writeable                         # decoded arrays are owned copies
    empty = decode(encode(SeaTruth(0.0, np.zeros(0, np.int32), np.zeros((0, 2)), np.zeros(0, np.int32), np.zeros((0, 2)))))
    assert empty.drifter_xy_m.shape == (0, 2) and empty.drifter_ids.dtype == np.int32
    bools = decode(encode(FieldSnapshot(0.0, GRID, np.array([[True, False]]), 0.0, 0.0, 0.0, 0.0)))
    assert bools.m.dtype == np.bool_


def test_numpy_scalars_are_plain_on_the_wire():
    fix = DrifterFix(np.int64(3), 1, np.float32(2.5), 44.9, 14.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    out = decode(encode(fix))
    assert out.drifter_id == 3 and type(out.drifter_id) is int and out.t_s == 2.5 and type(out.t_s) is float
    with pytest.raises(TypeError):
        encode({"not": "a message"})


def _env(type_name, data, v=CODEC_VERSION):
    return msgpack.packb({"v": v, "type": type_name, "data": data}, use_bin_type=True)


def _fix_data(**over):
    data = msgpack.unpackb(encode(realistic()[0]), raw=False)["data"]
    data.update(over)
    return data


@pytest.mark.parametrize("payload,reason", [
    (b"", "not msgpack"),
    (b"\xc1", "not msgpack"),                                   # reserved byte
    (b"hello world", "not msgpack"),                            # msgpack int 104, then junk
    (msgpack.packb("hello"), "envelope"),
    (msgpack.packb([1, 2, 3]), "envelope"),
    (msgpack.packb({"v": 1, "type": "DrifterFix"}), "envelope"),
    (_env("DrifterFix", _fix_data(), v=2), "version"),
    (_env("Nope", {}), "unknown message type"),
    (_env(5, {}), "unknown message type"),
    (_env("DrifterFix", [1, 2]), "not a map"),
    (_env("DrifterFix", {"drifter_id": 1}), "DrifterFix"),     # missing fields
    (_env("DrifterFix", _fix_data(extra=1)), "unknown fields"),
    (_env("DrifterFix", _fix_data(lat="44.9")), "lat: expected float"),
    (_env("DrifterFix", _fix_data(drifter_id=3.0)), "drifter_id: expected int"),
    (_env("DrifterFix", _fix_data(drifter_id=True)), "drifter_id: expected int"),
    (_env("DrifterFix", _fix_data(t_s=False)), "t_s: expected float"),
    (_env("DrifterFix", _fix_data(role=b"fit")), "role: expected str"),
    (_env("ImageCapture", {**msgpack.unpackb(encode(realistic()[3]), raw=False)["data"], "success": 1}),
     "success: expected bool"),
    (_env("FlowField", {**msgpack.unpackb(encode(realistic()[1]), raw=False)["data"], "u_mps": [[0.1]]}),
     "u_mps: expected ndarray"),
    (_env("FlowField", {**msgpack.unpackb(encode(realistic()[1]), raw=False)["data"], "grid": {"x0_m": 0}}),
     "grid: expected GridSpec"),
    (_env("FlowField", {**msgpack.unpackb(encode(realistic()[1]), raw=False)["data"],
                        "u_mps": {"__nd__": 1, "dtype": "<f4", "shape": [3, 4], "data": b"\0" * 47}}), "bad array"),
    (_env("FlowField", {**msgpack.unpackb(encode(realistic()[1]), raw=False)["data"],
                        "u_mps": {"__nd__": 1, "dtype": "|O", "shape": [1], "data": b"\0" * 8}}), "object arrays"),
    (_env("FlowField", {**msgpack.unpackb(encode(realistic()[1]), raw=False)["data"],
                        "u_mps": {"__nd__": 1, "dtype": "float99", "shape": [1], "data": b"\0" * 4}}), "bad array"),
    (_env("FlowField", {**msgpack.unpackb(encode(realistic()[1]), raw=False)["data"],
                        "u_mps": {"__nd__": 1, "dtype": "<f4", "shape": "ab", "data": b"\0" * 4}}), "bad array"),
])
def test_invalid_payloads_raise_decode_error(payload, reason):
    with pytest.raises(DecodeError, match=reason):
        decode(payload)


def test_expected_type_mismatch():
    with pytest.raises(DecodeError, match="expected FlowField, got DrifterFix"):
        decode(encode(realistic()[0]), FlowField)


def test_every_truncation_of_every_type_is_a_decode_error():
    for name, cls in MESSAGE_TYPES.items():
        payload = encode(sample(cls))
        for n in range(len(payload)):
            with pytest.raises(DecodeError):
                decode(payload[:n])


def _decodes_or_decode_error(payload: bytes) -> None:
    try:
        msg = decode(payload)
    except DecodeError:
        return
    assert type(msg).__name__ in MESSAGE_TYPES
    encode(msg)  # whatever decodes is a well-formed message again


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=400))
def test_fuzz_arbitrary_bytes(payload):
    _decodes_or_decode_error(payload)


ENCODED = [encode(sample(cls)) for cls in MESSAGE_TYPES.values()] + [encode(m) for m in realistic()]


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(ENCODED), st.data())
def test_fuzz_bit_flips_and_splices(payload, data):
    buf = bytearray(payload)
    for _ in range(data.draw(st.integers(1, 4))):
        pos = data.draw(st.integers(0, len(buf) - 1))
        buf[pos] ^= 1 << data.draw(st.integers(0, 7))
    _decodes_or_decode_error(bytes(buf))
    cut = data.draw(st.integers(0, len(buf)))
    _decodes_or_decode_error(bytes(buf[:cut]) + data.draw(st.binary(max_size=16)))


values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=8) | st.binary(max_size=16),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    | st.fixed_dictionaries({"__nd__": st.just(1), "dtype": st.sampled_from(["<f4", "<i8", "|b1", "O", "x"]),
                             "shape": st.lists(st.integers(-1, 4), max_size=3), "data": st.binary(max_size=32)})
    | st.fixed_dictionaries({"__msg__": st.sampled_from(sorted(MESSAGE_TYPES) + ["Nope"]), "data": inner}),
    max_leaves=12)


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(sorted(MESSAGE_TYPES)), st.data())
def test_fuzz_well_formed_envelopes_with_random_fields(name, data):
    cls = MESSAGE_TYPES[name]
    fields = msgpack.unpackb(encode(sample(cls)), raw=False)["data"]
    for f in data.draw(st.lists(st.sampled_from(sorted(fields)), max_size=3)):
        fields[f] = data.draw(values)
    if data.draw(st.booleans()):
        fields.pop(data.draw(st.sampled_from(sorted(fields))))
    _decodes_or_decode_error(_env(name, fields))


def test_to_jsonable_summarises_large_arrays_and_nans():
    snap = FieldSnapshot(1.0, GRID, np.full((100, 100), 0.5, np.float32), math.nan, 0.0, 0.0, 1.0)
    j = to_jsonable(snap)
    assert j["type"] == "FieldSnapshot" and j["eta"] is None
    assert j["m"] == {"shape": [100, 100], "dtype": "<f4", "min": 0.5, "max": 0.5}
    small = to_jsonable(np.array([1.0, math.nan], np.float32))
    assert small == [1.0, None]
    assert to_jsonable(np.int32(3)) == 3 and to_jsonable((1, 2.0)) == [1, 2.0]

"""The string enumerations of shared/messages.py: the wire carries the plain string, old
payloads decode to strings equal to the members, an unlisted string still decodes, a
non-string is a DecodeError, and docs/messages.md lists every allowed value."""
import dataclasses
import typing

import msgpack
import pytest

from services import messages_doc
from shared.messages import (ENUMS, MESSAGE_TYPES, DecodeError, DetectionClass, FlightMode, FlowStatus, UavAction,
                             UavCommand, UavTelemetry, decode, encode)


def _payload(type_name: str, data: dict) -> bytes:
    return msgpack.packb({"v": 1, "type": type_name, "data": data}, use_bin_type=True)


def test_the_wire_carries_the_string():
    body = msgpack.unpackb(encode(UavCommand(1, 10.0, 3, UavAction.RETURN)))["data"]
    assert body["action"] == "return" and type(body["action"]) is str


def test_old_payloads_decode_and_compare_equal_to_the_members():
    old = _payload("UavCommand", {"uav_id": 1, "t_s": 10.0, "seq": 3, "action": "search"})
    cmd = decode(old)
    assert cmd.action == UavAction.SEARCH and cmd.action in (UavAction.SEARCH, UavAction.RESUME)
    assert cmd.action != UavAction.HOLD and f"{UavAction.SEARCH}" == "search"
    assert encode(cmd) == encode(UavCommand(1, 10.0, 3, UavAction.SEARCH)) == encode(UavCommand(1, 10.0, 3, "search"))


def test_unknown_values_stay_strings_and_non_strings_are_refused():
    tel = dict(uav_id=1, t_s=0.0, lat=45.0, lon=14.3, alt_m=75.0, heading_deg=0.0, speed_mps=8.0,
               battery_frac=0.5, battery_remaining_s=600.0, mode="STABILIZE", armed=True)
    got = decode(_payload("UavTelemetry", tel))
    assert got.mode == "STABILIZE" and got.mode not in list(FlightMode)
    assert decode(_payload("UavTelemetry", {**tel, "mode": "RTL"})).mode == FlightMode.RTL
    with pytest.raises(DecodeError, match="mode: expected str"):
        decode(_payload("UavTelemetry", {**tel, "mode": 3}))
    assert decode(encode(UavTelemetry(**{**tel, "mode": FlightMode.GUIDED}))).mode == "GUIDED"


def test_every_enum_is_a_field_type_and_documented():
    used = {h for cls in MESSAGE_TYPES.values() for h in typing.get_type_hints(cls).values()}
    text = messages_doc.DOC_PATH.read_text()
    for e in ENUMS:
        for m in e:
            assert f"`{m.value}`" in text, (e.__name__, m)
    field_enums = {e for e in ENUMS if e in used}
    assert {FlowStatus, UavAction, DetectionClass, FlightMode} <= field_enums
    defaults = [f.default for cls in MESSAGE_TYPES.values() for f in dataclasses.fields(cls)]
    assert FlowStatus.OK in defaults and all(type(d) is not FlowStatus for d in defaults)  # plain str defaults

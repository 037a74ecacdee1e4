"""docs/messages.md documents every key of shared/keys.py and every message of
shared/messages.py with fields and units, and is up to date with the code."""
import dataclasses

from services import messages_doc
from shared.keys import Keys
from shared.messages import MESSAGE_TYPES


def test_every_key_is_described():
    builders = messages_doc.key_builders()
    assert "drifter_fix" in builders and "everything" in builders
    missing = [b for b in builders if b not in messages_doc.KEY_TABLE]
    assert not missing, f"add {missing} to services/messages_doc.py KEY_TABLE"
    stale = [b for b in messages_doc.KEY_TABLE if b not in builders]
    assert not stale, f"{stale} are no longer keys"
    for name, (msg, *_rest) in messages_doc.KEY_TABLE.items():
        assert msg in MESSAGE_TYPES or msg.startswith("(") or " " in msg, (name, msg)


def test_doc_is_up_to_date_and_complete():
    text = messages_doc.DOC_PATH.read_text()
    assert text == messages_doc.render(), "docs/messages.md is stale: run python -m services.messages_doc"
    k = Keys("<scenario>")
    assert f"`{k.drifter_fix('<drifter_id>')}`" in text and "valun/<scenario>/drifters/<drifter_id>/fix" in text
    for name, cls in MESSAGE_TYPES.items():
        assert f"### {name}" in text
        for f in dataclasses.fields(cls):
            assert f"| `{f.name}` |" in text


def test_units_from_names():
    u = messages_doc.unit_of
    assert u("t_s") == "s, mission time (UTC Unix)" and u("received_wall_s") == "s, wall clock"
    assert u("ve_mps") == "m/s" and u("x_m") == "m, mission ENU" and u("alt_m") == "m"
    assert u("cog_deg").startswith("deg") and u("D_m2s") == "m^2/s" and u("battery_frac") == "0..1"
    assert u("lat") == "deg WGS84" and u("role") == ""

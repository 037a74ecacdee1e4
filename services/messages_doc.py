"""docs/messages.md from the code: every key of shared/keys.py with its message and who
publishes and reads it (deploy/manifest.py), and
every message of shared/messages.py with its fields, types and units (units from the
field-name suffixes, descriptions from the source comments). tests/test_docs_messages.py
fails when the file is out of date or a key is not described here.

    python -m services.messages_doc          # rewrite docs/messages.md
    python -m services.messages_doc --check  # exit 1 when it is out of date
"""
from __future__ import annotations

import dataclasses
import enum
import inspect
import re
import sys
import typing
from pathlib import Path

import numpy as np

from deploy import manifest
from shared import messages
from shared.keys import Keys

DOC_PATH = Path(__file__).resolve().parent.parent / "docs" / "messages.md"

# key builder -> (message, kind). kind: "state" = publish_state (late joiners `get` the
# latest value), "stream", "query", "liveliness". Who publishes and reads each key comes
# from the deployment manifest (deploy/manifest.py), see publishers() and readers().
KEY_TABLE: dict[str, tuple[str, str]] = {
    "drifter_fix": ("DrifterFix", "stream: one per accepted AIS report"),
    "flow_field": ("FlowField", "state: one per T_u window"),
    "field_snapshot": ("FieldSnapshot", "state: at most 1 Hz wall"),
    "uav_command": ("UavCommand", "stream: every control step (3 s mission time)"),
    "uav_telemetry": ("UavTelemetry", "stream: congestion DROP (newest wins)"),
    "uav_capture": ("ImageCapture", "stream: one per CAMERA_IMAGE_CAPTURED"),
    "detection": ("Detection", "stream"),
    "status": ("ServiceStatus", "state: periodic counters"),
    "alive": ("(liveliness token, no payload)", "liveliness: appears/disappears with the process"),
    "clock": ("ClockState", "state (also in every child's VALUN_CLOCK)"),
    "sim_truth": ("SeaTruth", "stream (simulation only)"),
    "sim_current": ("GridSpec query -> FlowField reply", "query: truth current on the asked grid (simulation only)"),
    "operator_action": ("OperatorAction", "stream: to the owner named in the key (gcs, supervisor, uav-N)"),
    "action_ack": ("ActionAck", "stream"),
    "wind": ("WindEstimate", "state: per source (station = the land unit's weather station, operator, forecast)"),
    "everything": ("(wildcard)", "key expression for the whole key space"),
}

# keys of every service: its status and liveliness token (manifest.Service.token); what
# everyone may read: manifest.EVERYONE_READS and the liveliness tokens
_EVERY_SERVICE = {"status", "alive"}
_EVERYONE_READS = {k.builder for k in manifest.EVERYONE_READS} | {"alive"}


def _label(svc: manifest.Service) -> str:
    name = svc.service if svc.per_uav else svc.name
    return f"{name} (`valun {svc.command[0]}`)" if svc.command[0] != name else name


def publishers(builder: str) -> str:
    """Who publishes on the keys of ``builder``, from deploy/manifest.py."""
    if builder in _EVERY_SERVICE:
        return "every service, its own (" + ", ".join(_label(s) for s in manifest.SERVICES if s.token) + ")"
    who = [f"{_label(s)} ({s.where})" for s in manifest.SERVICES if any(k.builder == builder for k in s.writes)]
    return ", ".join(who) or "-"


def readers(builder: str) -> str:
    """Who subscribes to or queries the keys of ``builder``, from deploy/manifest.py."""
    if builder in _EVERYONE_READS:
        return "every service"
    direct = [_label(s) for s in manifest.SERVICES if any(k.builder == builder for k in s.reads)]
    if builder == "everything":
        return ", ".join(direct)
    every = [_label(s) for s in manifest.SERVICES if any(k.builder == "everything" for k in s.reads)]
    return "; ".join(p for p in (", ".join(direct), "all keys: " + ", ".join(every) if every else "") if p) or "-"


_SUFFIX_UNITS = [  # (pattern on the field name, unit); first match wins
    (r"^(t|t0_mission|t_valid)_s$", "s, mission time (UTC Unix)"),
    (r"(^|_)wall_s$", "s, wall clock"),
    (r"_s$", "s"),
    (r"_m2s$", "m^2/s"),
    (r"_mps$", "m/s"),
    (r"^(x|y|x0|y0)_m$", "m, mission ENU"),
    (r"_m$", "m"),
    (r"_deg$", "deg, clockwise from true north"),
    (r"_px$", "px"),
    (r"_frac$", "0..1"),
    (r"^lat$", "deg WGS84"),
    (r"^lon$", "deg WGS84"),
    (r"_latlon$", "deg WGS84 (lat, lon)"),
    (r"^q_wxyz$", "unit quaternion"),
]
# meanings of fields whose source line has no comment (the source comment wins)
FIELD_NOTES: dict[str, str] = {
    "drifter_id": "drifter id in the scenario", "mmsi": "AIS MMSI of the beacon", "uav_id": "UAV id in the scenario",
    "lat": "latitude", "lon": "longitude", "y_m": "ENU north", "x_m": "ENU east", "vn_mps": "north velocity",
    "ve_mps": "east velocity", "msg_type": "AIS message type (1, 2, 3, 18, 19)",
    "received_wall_s": "when the gateway received it", "seq": "sequence number per sender",
    "grid": "the grid of the arrays", "nx": "cells east", "ny": "cells north", "cell_m": "cell size",
    "x0_m": "west edge of the grid", "y0_m": "south edge of the grid", "service": "service name",
    "instance": "instance of the service (host, id)", "counters": "counts by name (accepted, rejected by reason, ...)",
    "detail": "service-specific state", "action_id": "unique id of the action", "ok": "accepted by the owner",
    "by": "the owner that answered", "score": "detector confidence 0..1", "t0_wall_s": "wall time of the anchor",
    "capture_id": "unique per mission: <uav>-<image_index>", "image_index": "camera image counter",
    "success": "False: the capture failed and changes nothing", "file_url": "where the image is stored",
    "alt_m": "altitude", "speed_mps": "ground speed", "heading_deg": "heading", "t_s": "mission time",
    "mode": "flight mode", "armed": "motors armed", "m": "undetected-target probability per cell",
}
_FIELD_RE = re.compile(r"^\s+(\w+):\s*[^#]*?(?:#\s*(.*))?$")


def unit_of(name: str) -> str:
    for pat, unit in _SUFFIX_UNITS:
        if re.search(pat, name):
            return unit
    return ""


def _comments(cls: type) -> dict[str, str]:
    out = {}
    for line in inspect.getsource(cls).splitlines():
        m = _FIELD_RE.match(line)
        if m and m.group(2):
            out[m.group(1)] = m.group(2).strip()
    return out


def _type_name(h: typing.Any) -> str:
    if h is np.ndarray:
        return "ndarray"
    if isinstance(h, type) and issubclass(h, enum.StrEnum):
        return f"str, {h.__name__}: " + " / ".join(f"`{m.value}`" for m in h)
    if isinstance(h, type):
        return h.__name__
    return str(h).replace("typing.", "")


def _default(f: dataclasses.Field) -> str:
    if isinstance(f.default, enum.Enum):
        return repr(f.default.value)
    if f.default is not dataclasses.MISSING:
        return repr(f.default)
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        v = f.default_factory()  # type: ignore[misc]
        return f"empty {type(v).__name__}" if not isinstance(v, np.ndarray) else f"empty array {list(v.shape)}"
    return "required"


def key_builders() -> list[str]:
    """Public key builders of shared.keys.Keys (methods and properties)."""
    names = []
    for name, member in vars(Keys).items():
        if name.startswith("_"):
            continue
        if isinstance(member, property) or inspect.isfunction(member):
            names.append(name)
    return names


def _key_pattern(k: Keys, name: str) -> str:
    member = getattr(k, name)
    if callable(member):
        params = list(inspect.signature(member).parameters)
        return member(*[f"<{p}>" for p in params])
    return member


def render() -> str:
    k = Keys("<scenario>")
    lines = [
        "# Valun messages and keys",
        "",
        "Generated by `python -m services.messages_doc` from shared/keys.py and shared/messages.py;",
        "tests/test_docs_messages.py keeps it in sync. `<scenario>` is the scenario name (`valun_bay`);",
        "who publishes and reads each key comes from the deployment manifest (deploy/manifest.py).",
        "",
        "Wire format (codec version %d): a msgpack map `{\"v\": %d, \"type\": <message name>, \"data\": {field: value}}`;"
        % (messages.CODEC_VERSION, messages.CODEC_VERSION),
        "numpy arrays travel as `{\"__nd__\": 1, \"dtype\", \"shape\", \"data\": raw little-endian bytes}`, nested",
        "messages (GridSpec) as `{\"__msg__\": name, \"data\": {...}}`. A payload that is not a valid message raises",
        "`DecodeError`; services log it (rate-limited) and count it. `valun listen <key>` prints messages as JSON.",
        "",
        "Frames and units: ENU metres around the scenario origin (`x_m` east, `y_m` north, shared/geo.py);",
        "grids are indexed `[j, i]`, row 0 the southern row (shared/domain.py); headings and courses are",
        "degrees clockwise from true north; mission time is UTC Unix seconds (shared/clock.py).",
        "",
        "## Keys",
        "",
        "| key | message | published by | used by | kind |",
        "|---|---|---|---|---|",
    ]
    for name in key_builders():
        msg, kind = KEY_TABLE[name]
        shown = msg if msg.startswith("(") or " " in msg else f"[{msg}](#{msg.lower()})"
        lines.append(f"| `{_key_pattern(k, name)}` | {shown} | {publishers(name)} | {readers(name)} | {kind} |")
    lines += ["", "Keys are built only by `shared.keys.Keys(scenario)`; `*` in an id position subscribes to all.", ""]
    lines += ["## Enumerations", "",
              "String fields with a fixed set of values (shared/messages.py, `StrEnum`: the wire carries the string).",
              "", "| enumeration | values | meaning |", "|---|---|---|"]
    for e in messages.ENUMS:
        doc = " ".join((inspect.getdoc(e) or "").split())
        lines.append(f"| {e.__name__} | " + " / ".join(f"`{m.value}`" for m in e) + f" | {doc} |")
    lines += ["", "## Messages", ""]
    for name, cls in messages.MESSAGE_TYPES.items():
        hints = typing.get_type_hints(cls)
        notes = _comments(cls)
        doc = inspect.getdoc(cls) or ""
        auto = doc.startswith(f"{name}(")  # dataclass's generated docstring
        lines += [f"### {name}", ""]
        if doc and not auto:
            lines += [" ".join(doc.split()), ""]
        lines += ["| field | type | unit | default | meaning |", "|---|---|---|---|---|"]
        for f in dataclasses.fields(cls):
            lines.append(f"| `{f.name}` | {_type_name(hints[f.name])} | {unit_of(f.name)} | {_default(f)} | "
                         f"{notes.get(f.name, FIELD_NOTES.get(f.name, '')).replace('|', '/')} |")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    text = render()
    if "--check" in argv:
        ok = DOC_PATH.exists() and DOC_PATH.read_text() == text
        print("docs/messages.md is up to date" if ok else "docs/messages.md is out of date: "
              "run python -m services.messages_doc")
        return 0 if ok else 1
    DOC_PATH.parent.mkdir(parents=True, exist_ok=True)
    DOC_PATH.write_text(text)
    print(f"wrote {DOC_PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The GCS's inputs in order: one mapping from an input to the station, and a recording.

``apply_input`` is what the live service's drain and control loop do with each input
(services.gcs.service) and what ``valun simulate`` (simulators.mission.run) does with its
in-process ones: FlowField -> Station.on_flow, UavTelemetry -> on_telemetry,
ImageCapture -> on_capture, (uav_id, alive) -> on_alive, OperatorAction -> on_action,
WindEstimate -> the leeway updater (shared.leeway.LeewayFromWind.add), and ``step`` -> the
leeway update then Station.control_step (its commands returned; before the search, while no
leeway has been given, the step waits for it: LeewayFromWind.holds_drift). The same
inputs in the same order give the same commands (tests/test_gcs_replay.py replays a live
service's recording).

``InputRecorder``: a JSON line per input as the service applied it: kind, the mission
time it was applied at, the message (shared.messages msgpack in base64; ``alive`` as
[uav_id, alive]); ``read_inputs`` reads it back.
"""
from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any

from shared.messages import MESSAGE_TYPES, UavCommand, decode, encode


def control_step(station, t_s: float, leeway=None) -> list[UavCommand]:
    """The station's control step at t_s, unless m waits for its first leeway
    (``LeewayFromWind.holds_drift``: counted ``steps_awaiting_leeway``, no commands)."""
    if leeway is not None and leeway.holds_drift(station, t_s):
        station.counters["steps_awaiting_leeway"] += 1
        return []
    return station.control_step(t_s)


def apply_input(station, kind: str, msg: Any, t_s: float, leeway=None) -> list[UavCommand]:
    """Give the station one input (``leeway``: the LeewayFromWind of the wind inputs)."""
    if kind == "step":
        if leeway is not None:
            leeway.step(station, t_s)
        return control_step(station, t_s, leeway)
    if kind == "flow":
        station.on_flow(msg)
    elif kind == "leeway":         # a leeway given directly: (t_valid_s, east, north, D_add, detail)
        station.on_leeway(*msg)
    elif kind == "wind":
        if leeway is None or not leeway.add(msg):
            station.counters["wind_ignored"] += 1
        else:
            station.counters["wind_estimates"] += 1
    elif kind == "telemetry":
        station.on_telemetry(msg)
    elif kind == "capture":
        station.on_capture(msg)
    elif kind == "alive":
        station.on_alive(*msg)
    elif kind == "action":
        station.on_action(msg, t_s)
    else:
        raise ValueError(f"unknown station input {kind!r}")
    return []


def replay(station, events: list[tuple[str, float, Any]], leeway=None) -> list[UavCommand]:
    """Feed (kind, t_s, msg) inputs in order; the commands of every step."""
    out: list[UavCommand] = []
    for kind, t_s, msg in events:
        out += apply_input(station, kind, msg, t_s, leeway)
    return out


class InputRecorder:
    """Appends every input (and each control step) to a JSON-lines file."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._f = open(path, "a", encoding="ascii")

    def append(self, kind: str, t_s: float, msg: Any) -> None:
        if msg is None or kind == "alive":
            body: Any = None if msg is None else [int(msg[0]), bool(msg[1])]
        else:
            body = {"type": type(msg).__name__, "b64": base64.b64encode(encode(msg)).decode()}
        self._f.write(json.dumps({"kind": kind, "t_s": float(t_s), "msg": body}) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def read_inputs(path: Path) -> list[tuple[str, float, Any]]:
    """The recorded (kind, t_s, msg) in order (a torn last line is skipped)."""
    out = []
    for line in Path(path).read_text(encoding="ascii").splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        body = rec["msg"]
        if body is None:
            msg = None
        elif rec["kind"] == "alive":
            msg = (int(body[0]), bool(body[1]))
        else:
            msg = decode(base64.b64decode(body["b64"]), MESSAGE_TYPES[body["type"]])
        out.append((rec["kind"], float(rec["t_s"]), msg))
    return out

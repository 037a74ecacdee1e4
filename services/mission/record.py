"""What a mission produced, as received on the bus: the input of the mission report
(services.mission.report) and of the drifter outputs (services.mission.drifters); the one
recorder of ``valun demo``.

``MissionRecord`` is pure data plus ``add(key, msg)``; ``BusRecorder`` is the thin adapter
that subscribes to a mission's whole key space and feeds it. Large state streams are
thinned on the way in: m snapshots keep their (t, eta) series and only the first and
the latest full fields; flow fields are all kept (one per T_u).
"""
from __future__ import annotations

import re
import threading
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Any

from shared.messages import (Detection, DrifterFix, FieldSnapshot, FlowField, ImageCapture, SeaTruth,
                             ServiceStatus, UavCommand, UavTelemetry, DecodeError, decode)


_INSTANCE = re.compile(r"^(.*-)\d+$")


def key_class(key: str) -> str:
    """A key's class: the key below ``valun/<scenario>/`` with ids folded to ``*``
    (``uav/*/telemetry``, ``drifters/*/fix``, ``status/uav-agent-*``)."""
    out = []
    for p in key.split("/")[2:]:
        if p.isdigit():
            p = "*"
        else:
            m = _INSTANCE.match(p)
            if m:
                p = m.group(1) + "*"
        out.append(p)
    return "/".join(out)


@dataclass(frozen=True)
class BusMark:
    """The recorder's counters at one moment (wall and mission time): the start or end
    of a measurement window (services.mission.busload)."""

    wall_s: float
    mission_s: float
    bytes_by_key: dict[str, int]
    msgs_by_key: dict[str, int]


@dataclass
class MissionRecord:
    fixes: list[DrifterFix] = field(default_factory=list)
    flows: list[FlowField] = field(default_factory=list)
    eta_series: list[tuple[float, float, float]] = field(default_factory=list)  # (t_s, eta, expected_found)
    first_snapshot: FieldSnapshot | None = None
    last_snapshot: FieldSnapshot | None = None
    snapshot_at_search_start: FieldSnapshot | None = None
    telemetry: dict[int, list[UavTelemetry]] = field(default_factory=lambda: defaultdict(list))
    captures: dict[str, ImageCapture] = field(default_factory=dict)
    detections: list[Detection] = field(default_factory=list)
    truth: list[SeaTruth] = field(default_factory=list)
    statuses: dict[str, ServiceStatus] = field(default_factory=dict)             # the latest per service
    status_by_instance: dict[str, ServiceStatus] = field(default_factory=dict)   # ... per "<service>/<instance>"
    commands: Counter = field(default_factory=Counter)
    command_times: dict[int, list[float]] = field(default_factory=lambda: defaultdict(list))  # UavCommand.t_s
    message_counts: Counter = field(default_factory=Counter)
    bytes_by_key: Counter = field(default_factory=Counter)   # payload bytes per key class (key_class)
    msgs_by_key: Counter = field(default_factory=Counter)    # messages per key class
    marks: dict[str, BusMark] = field(default_factory=dict)
    search_start_s: float | None = None
    # the leeway the GCS believed, from its status (t_s, east m/s, north m/s) when it changed
    gcs_leeways: list[tuple[float, float, float]] = field(default_factory=list)

    def mark(self, name: str, wall_s: float, mission_s: float) -> BusMark:
        """Remember the counters now as ``name`` (a window's start or end)."""
        m = BusMark(wall_s, mission_s, dict(self.bytes_by_key), dict(self.msgs_by_key))
        self.marks[name] = m
        return m

    def add(self, key: str, msg: Any, nbytes: int = 0) -> None:
        self.message_counts[type(msg).__name__] += 1
        # per link class: the key with ids folded, e.g. valun/x/uav/*/telemetry
        folded = key_class(key)
        self.bytes_by_key[folded] += nbytes
        self.msgs_by_key[folded] += 1
        if isinstance(msg, DrifterFix):
            self.fixes.append(msg)
        elif isinstance(msg, FlowField):
            if not self.flows or self.flows[-1].t_valid_s != msg.t_valid_s or self.flows[-1].status != msg.status:
                self.flows.append(msg)
        elif isinstance(msg, FieldSnapshot):
            self.eta_series.append((msg.t_s, msg.eta, msg.expected_found))
            if self.first_snapshot is None:
                self.first_snapshot = msg
            if (self.snapshot_at_search_start is None and self.search_start_s is not None
                    and msg.t_s >= self.search_start_s):
                self.snapshot_at_search_start = msg
            self.last_snapshot = msg
        elif isinstance(msg, UavTelemetry):
            self.telemetry[msg.uav_id].append(msg)
        elif isinstance(msg, ImageCapture):
            self.captures[msg.capture_id] = msg
        elif isinstance(msg, Detection):
            self.detections.append(msg)
        elif isinstance(msg, SeaTruth):
            if not self.truth or msg.t_s > self.truth[-1].t_s:
                self.truth.append(msg)
        elif isinstance(msg, ServiceStatus):
            self.statuses[msg.service] = msg
            self.status_by_instance[f"{msg.service}/{msg.instance}"] = msg
            d = msg.detail or {}
            e, n = d.get("leeway_east_mps"), d.get("leeway_north_mps")
            if msg.service == "gcs" and isinstance(e, (int, float)) and isinstance(n, (int, float)) and \
                    (not self.gcs_leeways or self.gcs_leeways[-1][1:] != (float(e), float(n))):
                self.gcs_leeways.append((float(msg.t_s), float(e), float(n)))
        elif isinstance(msg, UavCommand):
            self.commands[msg.uav_id] += 1
            self.command_times[msg.uav_id].append(msg.t_s)


class BusRecorder:
    """Subscribes to ``keys.everything`` and records into a MissionRecord (thread-safe)."""

    def __init__(self, bus, keys, record: MissionRecord | None = None) -> None:
        self.record = record or MissionRecord()
        self._lock = threading.Lock()
        self.decode_errors = 0
        self._sub = bus.subscribe(keys.everything, self._on, maxsize=200_000, raw=True)

    def _on(self, key: str, payload: bytes) -> None:
        try:
            msg = decode(payload)
        except DecodeError:
            self.decode_errors += 1
            return
        with self._lock:
            self.record.add(key, msg, len(payload))

    def snapshot(self):
        with self._lock:
            return self.record

    def mark(self, name: str, wall_s: float, mission_s: float) -> BusMark:
        with self._lock:
            return self.record.mark(name, wall_s, mission_s)

    def close(self) -> None:
        self._sub.close()

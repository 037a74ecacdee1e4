"""The bus load of a mission over one window of its record (``valun bench mission``):
payload bytes and messages per second on each key class, per UAV for the classes each
UAV adds, the GCS's command cadence and the agents' telemetry rate against what they are
meant to be. Pure: it reads a MissionRecord and two of its marks (services.mission.record).

Rates are given per wall second (what the router and the loopback carried while the
run's clock went ``scale`` times real time) and per mission second (what one real-time
mission would put on a link: the streams are scheduled in mission time, the telemetry
capped in wall time, see ``TELEMETRY_RATE``).
"""
from __future__ import annotations

import math
from typing import Iterable

import numpy as np

from deploy import manifest
from services.mission.record import BusMark, MissionRecord
from services.uav_agent.service import TELEMETRY_RATE
from shared.mavlink import Rate

#: status classes of the per-UAV services (status/uav-agent-*, status/sim-uav-*)
PER_UAV_STATUS = tuple(f"status/{s.name.format(uav='*')}" for s in manifest.SERVICES if s.per_uav)


def per_uav_class(cls: str) -> bool:
    """True for a key class with one stream per UAV (its telemetry, captures, commands,
    detections, the statuses of its agent and simulator)."""
    return cls.startswith(("uav/*/", "detections/*")) or cls in PER_UAV_STATUS


def _stats(a: Iterable[float]) -> dict | None:
    x = np.asarray(list(a), float)
    if not x.size:
        return None
    return {"median": round(float(np.median(x)), 3), "p90": round(float(np.percentile(x, 90)), 3),
            "p95": round(float(np.percentile(x, 95)), 3),
            "max": round(float(x.max()), 3), "min": round(float(x.min()), 3), "n": int(x.size)}


def telemetry_hz_expected(scale: float) -> float:
    """The agents' UavTelemetry rate in mission Hz at clock ``scale``."""
    return 1.0 / Rate(*TELEMETRY_RATE).period_s(scale)


def bus_load(record: MissionRecord, start: BusMark, end: BusMark, uav_ids: Iterable[int],
             control_dt_s: float) -> dict:
    """The load between the marks ``start`` and ``end`` (see the module docstring)."""
    uavs = sorted(int(u) for u in uav_ids)
    n = max(len(uavs), 1)
    wall = max(end.wall_s - start.wall_s, 1e-9)
    mission = max(end.mission_s - start.mission_s, 1e-9)
    scale = mission / wall
    classes = {}
    per = {"bytes": 0.0, "msgs": 0.0}
    total = {"bytes": 0.0, "msgs": 0.0}
    for cls in sorted(set(end.bytes_by_key) | set(end.msgs_by_key)):
        b = end.bytes_by_key.get(cls, 0) - start.bytes_by_key.get(cls, 0)
        m = end.msgs_by_key.get(cls, 0) - start.msgs_by_key.get(cls, 0)
        if b == 0 and m == 0:
            continue
        row = {"bytes_per_s": round(b / wall, 1), "msgs_per_s": round(m / wall, 2),
               "bytes_per_mission_s": round(b / mission, 1), "msgs_per_mission_s": round(m / mission, 3)}
        total["bytes"] += b
        total["msgs"] += m
        if per_uav_class(cls):
            row.update(per_uav=True, bytes_per_s_per_uav=round(b / wall / n, 1),
                       msgs_per_s_per_uav=round(m / wall / n, 3),
                       bytes_per_mission_s_per_uav=round(b / mission / n, 1),
                       msgs_per_mission_s_per_uav=round(m / mission / n, 3))
            per["bytes"] += b
            per["msgs"] += m
        classes[cls] = row
    t0, t1 = start.mission_s, end.mission_s
    # the GCS's commands: one per UAV every control_dt_s of mission time
    intervals, counts = [], {}
    for u in uavs:
        ts = sorted(t for t in record.command_times.get(u, []) if t0 <= t <= t1)
        counts[str(u)] = len(ts)
        intervals += list(np.diff(ts))
    expected_cmds = (t1 - t0) / control_dt_s
    # the agents' telemetry: TELEMETRY_RATE in mission time
    hz, gaps = {}, []
    for u in uavs:
        ts = sorted(m.t_s for m in record.telemetry.get(u, []) if t0 <= m.t_s <= t1)
        hz[str(u)] = round(len(ts) / mission, 3)
        gaps += list(np.diff(ts))
    hz_exp = telemetry_hz_expected(scale)
    hz_values = list(hz.values())
    return {
        "window": {"wall_s": round(wall, 1), "mission_s": round(mission, 1), "scale": round(scale, 3)},
        "uavs": len(uavs),
        "key_classes": classes,
        "per_uav": {"bytes_per_s": round(per["bytes"] / wall / n, 1), "msgs_per_s": round(per["msgs"] / wall / n, 2),
                    "bytes_per_mission_s": round(per["bytes"] / mission / n, 1),
                    "msgs_per_mission_s": round(per["msgs"] / mission / n, 3)},
        "total": {"bytes_per_s": round(total["bytes"] / wall, 1), "msgs_per_s": round(total["msgs"] / wall, 2),
                  "bytes_per_mission_s": round(total["bytes"] / mission, 1),
                  "msgs_per_mission_s": round(total["msgs"] / mission, 3)},
        "commands": {"period_expected_s": control_dt_s, "interval_mission_s": _stats(intervals),
                     "expected_per_uav": round(expected_cmds, 1), "per_uav": counts,
                     "fraction_of_expected_min": round(min(counts.values(), default=0) / expected_cmds, 3)
                     if expected_cmds > 0 else None},
        "telemetry": {"hz_expected": round(hz_exp, 3), "hz_mission_per_uav": hz,
                      "hz_min": min(hz_values, default=0.0),
                      "hz_median": round(float(np.median(hz_values)), 3) if hz_values else 0.0,
                      "gap_mission_s": _stats(gaps),
                      "fraction_of_expected_min": round(min(hz_values, default=0.0) / hz_exp, 3)
                      if hz_exp > 0 and not math.isinf(hz_exp) else None},
    }

"""``valun bench web``: cost of the operator picture under a full mission's traffic.

Feeds services.web.state.OperatorPicture (in process, no network) with the messages of
a whole 25-minute Valun Bay mission at its real rates: telemetry of 2 UAVs at 4 Hz,
captures every 3 s, 12 drifters every 10 s, an m snapshot at 1 Hz on the 20 m grid, a
flow field every T_u and a few detections; then measures what one push tick costs the
server (build + JSON for a client that has seen everything but the last second) and the
size of what a browser receives. m is a smooth blob around the mission's deployment (as
the GCS's field is); the grid is the full 20 m grid. Prints one JSON document.
"""
from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from services.web.server import Client, WebService, _json, _update_for
from shared.camera import footprint_enu, nadir_quaternion
from shared.messages import (Detection, DrifterFix, FieldSnapshot, FlowField, GridSpec, ImageCapture, UavCommand,
                             UavTelemetry)
from shared.scenario import load_scenario


class _NullWs:
    pass


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="valun bench web", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--minutes", type=float, default=25.0, help="mission length fed in")
    ap.add_argument("--clients", type=int, default=5)
    args = ap.parse_args(argv)
    import tempfile
    from pathlib import Path

    sc = load_scenario(args.scenario)
    ms = sc.missions[0]
    with tempfile.TemporaryDirectory() as tmp:
        svc = WebService(sc, ms.id, Path(tmp), "bench")
    pic = svc.picture
    g = sc.grid
    grid = GridSpec(g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny)
    # m as the GCS has it: a drifted, diffused blob around the mission's deployment
    dep = sc.deployment(ms.deployment)
    cx, cy = sc.frame.to_enu(dep.center.lat, dep.center.lon)
    X, Y = g.meshgrid()
    m = (np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * (1.5 * dep.radius_m) ** 2)) * g.sea).astype(np.float32)
    m /= m.sum()
    u = np.where(g.sea, 0.08, 0.0).astype(np.float32)
    cam = sc.camera
    t0 = ms.start_s
    n_s = int(args.minutes * 60)
    timings: dict[str, list[float]] = {}

    def timed(kind: str, fn, *a) -> None:
        t = time.perf_counter()
        fn(*a)
        timings.setdefault(kind, []).append(time.perf_counter() - t)

    wall = 0.0
    for s in range(n_s):
        t = t0 + s
        wall = 1e9 + s
        for k in range(4):   # 4 Hz telemetry, 2 UAVs flying circles
            for uid in (1, 2):
                a = (t + k / 4) * 8.0 / 400.0 + uid
                x, y = -1500 + 400 * math.cos(a), -1200 + 400 * math.sin(a)
                lat, lon = sc.frame.to_latlon(x, y)
                timed("telemetry", pic.on_telemetry, UavTelemetry(uid, t + k / 4, lat, lon, 75.0,
                                                                  math.degrees(a) % 360, 8.0, 0.9, 900.0, "GUIDED",
                                                                  True, 1.0, "MISSION", s * 4 + k), wall)
        if s % 3 == 0:
            for uid in (1, 2):
                timed("command", pic.on_command, UavCommand(uid, t, s, "search"), wall)
                lat, lon = pic.uavs[uid]["lat"], pic.uavs[uid]["lon"]
                q = nadir_quaternion(0.0)
                fp = footprint_enu(cam, pic.uavs[uid]["x"], pic.uavs[uid]["y"], 75.0, q)
                fla, flo = sc.frame.to_latlon(fp[:, 0], fp[:, 1])
                cap = ImageCapture(uid, f"{uid}-{s}", s, t, lat, lon, 75.0, q, 0.0, s % 30 != 0,
                                   footprint_latlon=np.stack([fla, flo], axis=1))
                timed("capture", pic.on_capture, cap, wall)
                if s % 120 == 0:
                    timed("detection", pic.on_detection, Detection(cap.capture_id, uid, t, "target", 0.8,
                                                                   np.array([10, 10, 40, 40], np.float32), lat, lon),
                          wall)
        if s % 10 == 0:
            for d in range(1, 13):
                x, y = -2000 + 300 * d + 0.1 * s, -1000 - 0.05 * s
                lat, lon = sc.frame.to_latlon(x, y)
                timed("fix", pic.on_fix, DrifterFix(d, 972000000 + d, t, lat, lon, x, y, 0.1, 120, 0.08, -0.05),
                      wall)
        timed("snapshot", svc._on_snapshot, "", FieldSnapshot(t, grid, m, s / n_s, 0.0, 4 * s / n_s, 1.0, s))
        if s % int(pic.T_u_s) == 0:
            timed("flow", pic.on_flow, FlowField(t, grid, u, u * 0.5, E_d_mps=0.02), wall)

    # one push tick: clients that have everything up to the last second
    clients = [Client(_NullWs()) for _ in range(args.clients)]
    alerts = pic.alerts(t0 + n_s, wall)
    for c in clients:
        _update_for(svc, c, {}, alerts, _json(alerts), wall, full=True)
    full_bytes = len(_json(_update_for(svc, Client(_NullWs()), {}, alerts, _json(alerts), wall, full=True)))
    for uid in (1, 2):
        pic.on_telemetry(UavTelemetry(uid, t0 + n_s, pic.uavs[uid]["lat"], pic.uavs[uid]["lon"], 75.0, 0.0, 8.0,
                                      0.9, 900.0, "GUIDED", True), wall + 1)
    svc._on_snapshot("", FieldSnapshot(t0 + n_s, grid, m, 0.9, 0.0, 3.6, 1.0, n_s))
    t = time.perf_counter()
    cache: dict = {}
    sizes = []
    for c in clients:
        msg = _update_for(svc, c, cache, alerts, _json(alerts), wall + 1.0, full=False)
        sizes.append(len(_json(msg)) if msg else 0)
    tick_s = time.perf_counter() - t

    def ms_stats(v: list[float]) -> dict[str, float]:
        a = np.array(v) * 1e3
        return {"n": int(a.size), "mean_ms": round(float(a.mean()), 4), "p99_ms": round(float(np.percentile(a, 99)), 4)}

    print(json.dumps({
        "bench": "web",
        "scenario": sc.name,
        "mission_minutes": args.minutes,
        "intake": {k: ms_stats(v) for k, v in timings.items()},
        "captures_kept": len(pic.captures),
        "full_state_bytes": full_bytes,
        "field_png_bytes": len(svc.field_png),
        "push_tick_ms": round(tick_s * 1e3, 3),
        "clients": args.clients,
        "update_bytes_per_client": int(np.mean(sizes)),
    }, indent=2))
    return 0

"""``valun bench field``: time one GCS control step on the Valun Bay domain (20 m cells).

A control step = advection-diffusion sub-steps over control_dt_s + sensing of one image
per UAV + the potential's back-substitution + guidance of every UAV. The field is the
simulator's m at the search start (the presearch evolution, cached like `valun
simulate`), the flow the truth current then (plus leeway), two UAVs fly HEDAC with their
captures applied. Prints one JSON document: ``step_ms`` (median over ``--steps`` >= 100)
and its parts, and the same field step with the active window switched off.

``timeline``: the same field on services.gcs.timeline (what the GCS runs): a lattice step
with its kept state, the roll-back and replay when a 60 s radio outage's captures all
arrive at once, and when a flow field arrives 30 min after its time, and the memory of
the kept states after two hours.

A bench entry point, one of the declared exceptions to the layering (tests/test_layers.py):
it takes its inputs from the mission simulator (simulators.mission.run); the GCS service
itself never imports a simulator.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="valun bench field")
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--mission", type=int, default=1)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--no-cache", action="store_true")
    args = ap.parse_args(argv)
    steps = max(100, args.steps)

    from services.gcs.hedac import GuidanceConfig, HedacController, HedacPotential, UavState, advance_dubins, m_centroid
    from services.gcs.sensing import Sensor, capture_footprint
    from shared.scenario import load_scenario
    from simulators.mission.run import default_cache_dir, prepare, station_at_start

    sc = load_scenario(args.scenario)
    g = sc.grid
    t0 = time.perf_counter()
    prep = prepare(sc, args.mission, "auto", "estimate", None, None if args.no_cache else default_cache_dir(),
                   need_potential=False)
    prep_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    pot = HedacPotential(g, float(sc.hedac.alpha), float(sc.hedac.beta), solver=sc.hedac.potential_solver, coarsen=sc.hedac.potential_coarsen)
    factor_s = time.perf_counter() - t0
    cfg = GuidanceConfig.from_scenario(sc)
    ctl = HedacController(pot, cfg)
    station, _ = station_at_start(prep, "hedac")
    field_at_start = station.field.copy()      # m at the search start, its flow + leeway faces installed
    sensor = Sensor(g, station.recall)
    fld = field_at_start.copy()
    cen = m_centroid(fld.m, g)
    uavs = []
    for k, uid in enumerate(prep.mission.uavs):
        spec = sc.uav(uid)
        uavs.append(UavState(uid, cen[0] - 400 + 200 * k, cen[1] - 300, 0.0, spec.speed_mps, spec.altitude_m,
                             cen[0], cen[1] - 2000, spec.endurance_s * 10, spec.reserve_s))
    parts = {"advect_ms": [], "sensing_ms": [], "solve_ms": [], "guidance_ms": [], "step_ms": []}
    substeps = []
    dt = cfg.control_dt_s
    for _ in range(steps):
        ta = time.perf_counter()
        substeps.append(fld.step(dt))
        tb = time.perf_counter()
        for uav in uavs:
            corners = capture_footprint(sc.camera, uav.x_m, uav.y_m, uav.altitude_m, uav.heading_deg)
            sensor.apply(fld, uav.uav_id, corners)
        tc = time.perf_counter()
        u = pot.solve(fld.density())
        td = time.perf_counter()
        cmds = {c.uav_id: c for c in ctl.commands(uavs, u, m_centroid(fld.m, g))}
        for uav in uavs:
            c = cmds[uav.uav_id]
            uav.x_m, uav.y_m, uav.heading_deg = advance_dubins(uav.x_m, uav.y_m, uav.heading_deg, c.turn_deg,
                                                              uav.speed_mps, dt)
        te = time.perf_counter()
        for k, v in (("advect_ms", tb - ta), ("sensing_ms", tc - tb), ("solve_ms", td - tc),
                     ("guidance_ms", te - td), ("step_ms", te - ta)):
            parts[k].append(v * 1e3)
    full = field_at_start.copy()
    full.window_tol = 0.0
    full_ms = []
    for _ in range(20):
        ta = time.perf_counter()
        full.step(dt)
        full_ms.append((time.perf_counter() - ta) * 1e3)
    timeline = _bench_timeline(sc, field_at_start, sensor, uavs, dt)
    out = {
        "bench": "field",
        "scenario": sc.name,
        "cell_m": g.cell_m,
        "grid": [g.ny, g.nx],
        "sea_cells": int(g.sea.sum()),
        "uavs": len(uavs),
        "control_dt_s": dt,
        "steps": steps,
        "step_ms": float(np.median(parts["step_ms"])),
        "parts_ms": {k.replace("_ms", ""): float(np.median(v)) for k, v in parts.items() if k != "step_ms"},
        "step_ms_p90": float(np.percentile(parts["step_ms"], 90)),
        "substeps_per_step": float(np.mean(substeps)),
        "D_m2s": fld.D_m2s,
        "advect_full_grid_ms": float(np.median(full_ms)),
        "factorise_s": factor_s,
        "prepare_s": prep_s,
        "flow_source": prep.flow_label,
        "target_step_ms": 50.0,
        "cpu_count": os.cpu_count(),
        "eta_after": fld.eta,
        "timeline": timeline,
    }
    print(json.dumps(out))
    return 0


def _bench_timeline(sc, field_at_start, sensor, uavs, dt: float) -> dict:
    from services.gcs.sensing import capture_footprint
    from services.gcs.timeline import FieldTimeline, FlowEpoch

    fld = field_at_start.copy()
    uf, vf = fld.faces()
    T_u = float(sc.flow.T_u_s)
    tl = FieldTimeline(fld, sensor, fld.t_s, dt, FlowEpoch(0, fld.t_s, 0, fld.D_m2s, uf, vf, "bench"),
                       T_u_s=T_u, D_max_m2s=float(sc.flow.D_max_m2s))
    step_ms, n = [], 0

    def captures(t_from: float, t_to: float) -> None:
        nonlocal n
        t = t_from
        while t < t_to:
            for uav in uavs:
                corners = capture_footprint(sc.camera, uav.x_m + 8.0 * (t - t_from), uav.y_m, uav.altitude_m, 90.0)
                tl.add_capture(t, f"{uav.uav_id}-{n}", uav.uav_id, corners)
                n += 1
            t += 2.0

    for _ in range(100):                   # on time: one lattice step with its captures
        t = tl.t_at(tl.k)
        captures(t + 0.1, t + dt)
        ta = time.perf_counter()
        tl.advance(t + dt)
        step_ms.append((time.perf_counter() - ta) * 1e3)
    t_now = tl.t_at(tl.k)
    captures(t_now - 60.0, t_now)          # a 60 s outage's captures, all at once
    ta = time.perf_counter()
    tl.sync()
    outage_ms = (time.perf_counter() - ta) * 1e3
    tl.advance(t_now + 1800.0)
    t_now = tl.t_at(tl.k)
    ta = time.perf_counter()
    tl.add_flow(t_now - 1800.0, 1, fld.D_m2s, uf * 0.8, vf * 1.2, "late")
    tl.sync()
    late_flow_ms = (time.perf_counter() - ta) * 1e3
    tl.advance(t_now + 5400.0)
    kept_bytes = sum(k.m_box.nbytes for k in tl.kept.values())
    return {"step_ms": float(np.median(step_ms)), "outage_60s_replay_ms": outage_ms,
            "late_flow_1800s_replay_ms": late_flow_ms, "kept_states": len(tl.kept),
            "kept_mb_after_2h": kept_bytes / 1e6, "replayed_steps": int(tl.counters["replayed_steps"])}

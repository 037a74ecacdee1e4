"""``valun bench field``: time one GCS control step on the Valun Bay domain (20 m cells).

A control step = advection-diffusion sub-steps over control_dt_s + sensing of one image
per UAV + the potential's back-substitution + guidance of every UAV. The field is the
simulator's m at the search start (the presearch evolution, cached like `valun
simulate`), the flow the truth current then (plus leeway), two UAVs fly HEDAC with their
captures applied. Prints one JSON document: ``step_ms`` (median over ``--steps`` >= 100)
and its parts, and the same field step with the active window switched off.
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
    from simulators.mission.run import default_cache_dir, prepare

    sc = load_scenario(args.scenario)
    g = sc.grid
    t0 = time.perf_counter()
    prep = prepare(sc, args.mission, "auto", True, "tvd", None if args.no_cache else default_cache_dir(),
                   need_potential=False)
    prep_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    pot = HedacPotential(g, float(sc.hedac.get("alpha", 5000.0)), float(sc.hedac.get("beta", 0.1)))
    factor_s = time.perf_counter() - t0
    cfg = GuidanceConfig.from_scenario(sc)
    ctl = HedacController(pot, cfg)
    sensor = Sensor(g, sc.detector_recall)
    fld = prep.field_at_start.copy()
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
    full = prep.field_at_start.copy()
    full.window_tol = 0.0
    full_ms = []
    for _ in range(20):
        ta = time.perf_counter()
        full.step(dt)
        full_ms.append((time.perf_counter() - ta) * 1e3)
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
    }
    print(json.dumps(out))
    return 0

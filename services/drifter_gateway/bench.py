"""``valun bench gateway``: throughput of the gateway core and raw log, and the cost of
the sea truth (field evaluation, drift). Prints one JSON document.

A bench entry point, one of the declared exceptions to the layering (tests/test_layers.py):
its AIS input comes from the sea simulator (simulators.sea.ais, simulators.sea.truth); the
gateway service itself never imports a simulator.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="valun bench gateway")
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--lines", type=int, default=6000)
    args = ap.parse_args(argv)

    from services.drifter_gateway.core import GatewayCore
    from services.drifter_gateway.rawlog import LogRecord, RawLog
    from shared.scenario import load_scenario
    from simulators.sea.ais import corrupt_sentence, encode_position
    from simulators.sea.truth import SeaTruthModel

    sc = load_scenario(args.scenario)
    dep = sc.drifter_deployments[0]
    t0 = dep.time_s
    rng = np.random.default_rng(0)
    good = []
    for k in range(args.lines):
        d = dep.drifters[k % len(dep.drifters)]
        step = k // len(dep.drifters)
        good.append(encode_position(d.mmsi, d.lat + 1e-6 * step, d.lon, 0.1, 90.0, t0 + 10 * step)[0])
    bad = [corrupt_sentence(s, rng) for s in good[:2000]]
    out: dict = {"scenario": sc.name, "lines": len(good)}

    core = GatewayCore(sc)
    t = time.perf_counter()
    for k, s in enumerate(good):
        core.process(s, t0 + 10 * (k // len(dep.drifters)) + 0.5)
    dt = time.perf_counter() - t
    out["core_valid_lines_per_s"] = round(len(good) / dt)
    out["core_accepted"] = core.accepted
    t = time.perf_counter()
    for s in bad:
        core.process(s, t0 + 0.5)
    out["core_bad_lines_per_s"] = round(len(bad) / (time.perf_counter() - t))

    recs = [LogRecord(t0 + k, time.time(), "bench", s.encode()) for k, s in enumerate(good[:1000])]
    for name, interval in (("rawlog_lines_per_s_fsync_each", 0.0), ("rawlog_lines_per_s_fsync_0.2s", 0.2)):
        os.makedirs("runs", exist_ok=True)
        with tempfile.TemporaryDirectory(dir="runs") as tmp:  # the working disk, not a tmpfs
            log = RawLog(tmp, fsync=True, fsync_interval_s=interval)
            t = time.perf_counter()
            for r in recs:
                log.append([r])
            log.close()
            out[name] = round(len(recs) / (time.perf_counter() - t))

    t = time.perf_counter()
    model = SeaTruthModel(sc)
    out["truth_init_s"] = round(time.perf_counter() - t, 3)
    t = time.perf_counter()
    for _ in range(5):
        model.velocity_on_grid(t0)
    out["truth_grid_eval_ms"] = round((time.perf_counter() - t) / 5 * 1000, 2)
    out["grid_cells"] = sc.grid.nx * sc.grid.ny
    ids, xy0, _ = model.drifter_start(dep.name)
    t = time.perf_counter()
    model.advect(xy0, t0, 3600.0)
    out["truth_drift_1h_12_drifters_s"] = round(time.perf_counter() - t, 3)
    print(json.dumps(out, indent=2))
    return 0

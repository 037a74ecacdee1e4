"""``valun bench scale``: how the GCS control step grows with the sea cells and the UAVs.

For Valun Bay (the scenario's own grid) and synthetic open-water boxes of 20 m cells with
islands (``--cells``, default 250 k, 500 k, 1 M and 2 M sea cells) it times, on one
thread of this machine:

- the potential solve of every solver in services/gcs/potential.py (``direct``: the
  factorised reference; ``coarse``: the 4x coarser lattice; ``amg``: warm-started
  AMG-preconditioned CG) with its set-up (factorisation) time, and the difference of the
  UAVs' desired headings (grad u directions) against ``direct`` at points where HEDAC
  steers by the gradient (u above the controller's far fraction of its maximum);
- the m field step over one control period (advection-diffusion of the active window)
  and the sensing of one image per UAV;
- the guidance of 2 to 16 UAVs (``--uavs``).

The m of the synthetic boxes is a wide search's: a Gaussian of standard deviation a
sixth of the box side (kilometres), drifting in a uniform 0.15 m/s current with D = 5
m^2/s. ``direct`` is skipped above ``--direct-max`` sea cells (its factor needs
gigabytes). Prints one JSON document; ``--plot FILE`` writes the log-log plot (PNG).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np

from shared.domain import SeaGrid

FAR_FRACTION = 0.02   # services.gcs.hedac.GuidanceConfig.far_fraction: below it HEDAC flies to the centroid


def synthetic_grid(sea_cells: int, cell_m: float = 20.0, seed: int = 0) -> SeaGrid:
    """A square box of about ``sea_cells`` sea cells with random round islands (~12 % land)."""
    side = int(math.ceil(math.sqrt(sea_cells / 0.88)))
    rng = np.random.default_rng(seed)
    jj, ii = np.ogrid[:side, :side]
    land = np.zeros((side, side), bool)
    while land.mean() < 0.12:
        r = rng.uniform(0.01, 0.05) * side
        cj, ci = rng.uniform(0.1 * side, 0.9 * side, 2)
        land |= (jj - cj) ** 2 + (ii - ci) ** 2 <= r * r
    half = side * cell_m / 2
    return SeaGrid(-half, -half, cell_m, side, side, ~land)


def _median_ms(fn, n: int) -> float:
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    return float(np.median(ts))


def _heading_diff_deg(pot, u, u_ref, pts) -> dict:
    gx0, gy0 = pot.gradient(u_ref, pts[:, 0], pts[:, 1])
    gx, gy = pot.gradient(u, pts[:, 0], pts[:, 1])
    ok = (np.hypot(gx0, gy0) > 0) & (np.hypot(gx, gy) > 0)
    d = np.degrees(np.abs(np.angle((gx[ok] + 1j * gy[ok]) / (gx0[ok] + 1j * gy0[ok]))))
    if d.size == 0:
        return {"points": 0}
    g0 = np.hypot(gx0[ok], gy0[ok])
    strong = g0 > 0.1 * np.percentile(g0, 99)      # where the gradient clearly points somewhere

    def stats(x: np.ndarray) -> dict:
        return {"points": int(x.size), "median": float(np.median(x)), "p95": float(np.percentile(x, 95)),
                "max": float(x.max())} if x.size else {"points": 0}
    return {"all": stats(d), "strong_gradient": stats(d[strong])}


def bench_grid(name: str, g: SeaGrid, m0: np.ndarray, uv: tuple[np.ndarray, np.ndarray], D_m2s: float,
               camera, uav_counts: list[int], solvers: list[str], direct_max: int, repeats: int,
               alpha: float, beta: float, coarsen: int) -> dict:
    from services.gcs.field import ProbabilityField
    from services.gcs.hedac import GuidanceConfig, HedacController, HedacPotential, UavState, m_centroid
    from services.gcs.sensing import Sensor, capture_footprint

    sea_cells = int(g.sea.sum())
    fld = ProbabilityField(g, m0.copy(), D_m2s=D_m2s)
    fld.set_flow(*uv)
    cfg = GuidanceConfig()
    dt = cfg.control_dt_s
    out: dict = {"case": name, "grid": [g.ny, g.nx], "sea_cells": sea_cells, "cell_m": g.cell_m}
    rho = fld.density()
    # the field step and the sensing, independent of the solver
    work = fld.copy()
    out["field_step_ms"] = _median_ms(lambda: work.step(dt), repeats)
    X, Y = g.meshgrid()
    cen = m_centroid(fld.m, g)
    sensor = Sensor(g, 0.68)
    rng = np.random.default_rng(1)
    out["sensing_ms_per_image"] = _median_ms(
        lambda: sensor.apply(work, 1, capture_footprint(camera, cen[0] + rng.normal(0, 300), cen[1] + rng.normal(0, 300),
                                                        75.0, float(rng.uniform(0, 360)))), repeats)
    solved: dict[str, np.ndarray] = {}
    out["solvers"] = {}
    for s in solvers:
        if s == "direct" and sea_cells > direct_max:
            out["solvers"][s] = {"skipped": f"more than --direct-max {direct_max} sea cells"}
            continue
        t = time.perf_counter()
        pot = HedacPotential(g, alpha, beta, solver=s, coarsen=coarsen)
        setup_s = time.perf_counter() - t
        u = pot.solve(rho)                                    # warm start for amg, caches
        k = [0]

        def step() -> None:
            k[0] += 1
            pot.solve(rho * (1.0 + 1e-3 * k[0]))
        rec = {"setup_s": setup_s, "solve_ms": _median_ms(step, repeats)}
        if s == "amg":
            rec["cg_iterations_median"] = float(np.median(pot.iterations[1:])) if len(pot.iterations) > 1 else None
        solved[s] = u
        out["solvers"][s] = rec
        pot_for_guidance = pot
    ref = solved.get("direct")
    if ref is not None:
        u_max = float(ref.max())
        steer = g.sea & (ref > FAR_FRACTION * u_max)
        pick = np.flatnonzero(steer.ravel())
        pick = rng.choice(pick, size=min(4000, pick.size), replace=False) if pick.size else pick
        pts = np.column_stack([X.ravel()[pick], Y.ravel()[pick]])
        for s, u in solved.items():
            if s != "direct":
                out["solvers"][s]["heading_diff_deg_vs_direct"] = _heading_diff_deg(pot_for_guidance, u, ref, pts)
    # guidance of N UAVs (any solver's u: the cost does not depend on it)
    u_any = next(iter(solved.values()))
    ctl = HedacController(pot_for_guidance, cfg)
    out["guidance_ms"] = {}
    for n in uav_counts:
        ang = np.linspace(0, 2 * math.pi, n, endpoint=False)
        uavs = [UavState(k + 1, cen[0] + 400 * math.cos(a), cen[1] + 400 * math.sin(a), math.degrees(a) % 360, 8.0,
                         75.0, cen[0], cen[1], 1e6, 120.0) for k, a in enumerate(ang)]
        out["guidance_ms"][str(n)] = _median_ms(lambda: ctl.commands(uavs, u_any, cen), repeats)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="valun bench scale")
    ap.add_argument("--scenario", default="valun_bay", help="the real-coast case (its own grid)")
    ap.add_argument("--cells", default="250000,500000,1000000,2000000", help="synthetic boxes' sea cells")
    ap.add_argument("--uavs", default="2,4,8,16")
    ap.add_argument("--solvers", default="direct,coarse,amg")
    ap.add_argument("--coarsen", type=int, default=4)
    ap.add_argument("--direct-max", type=int, default=1_200_000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--plot", default=None, help="write the log-log plot here (PNG)")
    args = ap.parse_args(argv)
    from shared.scenario import load_scenario

    sc = load_scenario(args.scenario)
    alpha, beta = float(sc.hedac.alpha), float(sc.hedac.beta)
    uav_counts = [int(x) for x in args.uavs.split(",") if x]
    solvers = [x for x in args.solvers.split(",") if x]
    cases = []
    # the real coast: m a 1 km-wide blob at the first deployment, the current 0.15 m/s east
    g = sc.grid
    X, Y = g.meshgrid()
    dep = sc.deployments[0]
    cx, cy = sc.frame.to_enu(dep.center.lat, dep.center.lon)
    cases.append((sc.name, g, cx, cy, 1000.0))
    for n in [int(x) for x in args.cells.split(",") if x]:
        gs = synthetic_grid(n, g.cell_m)
        side = gs.nx * gs.cell_m
        cases.append((f"synthetic_{n // 1000}k", gs, 0.0, 0.0, side / 6))
    results = []
    for name, gg, cx, cy, sigma in cases:
        X, Y = gg.meshgrid()
        m0 = np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * sigma ** 2)) * gg.sea
        m0 /= m0.sum()
        uv = (np.full(gg.shape, 0.15), np.zeros(gg.shape))
        del X, Y
        results.append(bench_grid(name, gg, m0, uv, 5.0, sc.camera, uav_counts, solvers, args.direct_max,
                                  args.repeats, alpha, beta, args.coarsen))
        print(json.dumps({"done": name, "sea_cells": results[-1]["sea_cells"]}), file=__import__("sys").stderr)
    for r in results:
        best = min((v["solve_ms"], s) for s, v in r["solvers"].items() if "solve_ms" in v)
        r["step_ms_16_uavs"] = {s: r["field_step_ms"] + 16 * r["sensing_ms_per_image"] + v["solve_ms"]
                                + r["guidance_ms"].get("16", float("nan"))
                                for s, v in r["solvers"].items() if "solve_ms" in v}
        r["fastest_solver"] = best[1]
    doc = {"bench": "scale", "cpu_count": os.cpu_count(), "threads": os.environ.get("OMP_NUM_THREADS"),
           "coarsen": args.coarsen, "target_step_ms_1M_16uavs": 50.0, "target_step_ms_valun_bay": 10.0,
           "cases": results}
    if args.plot:
        _plot(doc, args.plot)
    print(json.dumps(doc))
    return 0


def _plot(doc: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = doc["cases"]
    n = [c["sea_cells"] for c in cases]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    for s in ("direct", "coarse", "amg"):
        pts = [(c["sea_cells"], c["solvers"][s]["solve_ms"]) for c in cases if "solve_ms" in c["solvers"].get(s, {})]
        if pts:
            a.loglog(*zip(*pts), "o-", label=f"potential: {s}")
    a.loglog(n, [c["field_step_ms"] for c in cases], "s--", label="m field step (3 s)")
    a.loglog(n, [16 * c["sensing_ms_per_image"] for c in cases], "^--", label="sensing, 16 images")
    a.loglog(n, [c["guidance_ms"].get("16", np.nan) for c in cases], "v--", label="guidance, 16 UAVs")
    a.axhline(50, color="k", lw=0.8, ls=":")
    a.set_xlabel("sea cells")
    a.set_ylabel("ms per control step")
    a.legend(fontsize=7)
    a.grid(True, which="both", alpha=0.3)
    for c in cases:
        ks = sorted(int(k) for k in c["guidance_ms"])
        b.loglog(ks, [c["guidance_ms"][str(k)] for k in ks], "o-", label=c["case"])
    b.set_xlabel("UAVs")
    b.set_ylabel("guidance ms per control step")
    b.legend(fontsize=7)
    b.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)

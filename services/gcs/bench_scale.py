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
- the guidance of 2 to 16 UAVs (``--uavs``);
- with ``--drift-hours H``, a mission's drift period on each synthetic box (``bench_drift``).

The m of the synthetic boxes is a wide search's: a Gaussian of standard deviation a
sixth of the box side (kilometres), drifting in a uniform 0.15 m/s current with D = 5
m^2/s. ``direct`` is skipped above ``--direct-max`` sea cells (its factor needs
gigabytes). Prints one JSON document; ``--plot FILE`` writes the log-log plot (PNG);
``--clock cpu`` times by this process's CPU time instead of the wall clock (a shared machine).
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


_CLOCK = {"wall": time.perf_counter, "cpu": time.process_time}
_clock = time.perf_counter


def _median_ms(fn, n: int) -> float:
    """Median ms of ``fn`` over ``n`` calls on the chosen clock (``--clock``: wall, or this
    process's CPU time, which a loaded machine inflates far less)."""
    ts = []
    for _ in range(n):
        t = _clock()
        fn()
        ts.append((_clock() - t) * 1e3)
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
    work.step(dt)                                          # the first call loads the compiled kernel
    j0, j1, i0, i1 = work._window(1)
    out["field_window_cells"] = (j1 - j0) * (i1 - i0)
    out["field_step_ms"] = _median_ms(lambda: work.step(dt), repeats)
    X, Y = g.meshgrid()
    cen = m_centroid(fld.m, g)
    sensor = Sensor(g, 0.68)
    rng = np.random.default_rng(1)
    out["sensing_ms_per_image"] = _median_ms(
        lambda: sensor.apply(work, 1, capture_footprint(camera, cen[0] + rng.normal(0, 300), cen[1] + rng.normal(0, 300),
                                                        75.0, float(rng.uniform(0, 360)))), repeats)
    out.update(_persistence(g, work, uv))
    solved: dict[str, np.ndarray] = {}
    out["solvers"] = {}
    for s in solvers:
        if s == "direct" and sea_cells > direct_max:
            out["solvers"][s] = {"skipped": f"more than --direct-max {direct_max} sea cells"}
            continue
        t = _clock()
        pot = HedacPotential(g, alpha, beta, solver=s, coarsen=coarsen)
        setup_s = _clock() - t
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


def _persistence(g: SeaGrid, fld, uv: tuple[np.ndarray, np.ndarray]) -> dict:
    """What the GCS writes and sends besides the step: its checkpoint (services.gcs.checkpoint,
    as ``Station.checkpoint_parts`` fills it: m and its field state, the newest flow's
    cell velocities and one further flow epoch's face velocities) and one m snapshot
    (``station.snapshot_blocks``, encoded as the bus carries it, at most 1 per wall second)."""
    import tempfile
    from pathlib import Path

    from services.gcs.checkpoint import save_checkpoint
    from services.gcs.field import face_velocities
    from services.gcs.station import StationConfig, snapshot_blocks
    from shared.messages import FieldSnapshot, encode

    uf, vf = face_velocities(g, *uv)
    arrays = {"flow_cells_u": uv[0], "flow_cells_v": uv[1], "flow1_uf": uf, "flow1_vf": vf}
    with tempfile.TemporaryDirectory() as d:
        t = _clock()
        path = save_checkpoint(Path(d), fld, {"bench": True}, arrays)
        save_ms = (_clock() - t) * 1e3
        size = path.stat().st_size
    cfg = StationConfig()
    spec, blocks = snapshot_blocks(fld.m, g, cfg.snapshot_factor, cfg.snapshot_max_cells)
    snap = encode(FieldSnapshot(0.0, spec, blocks, 0.5, 0.0, 0.5, 1.0, 0))
    return {"checkpoint_mb": size / 1e6, "checkpoint_save_ms": save_ms,
            "snapshot_kb": len(snap) / 1e3, "snapshot_blocks": [spec.ny, spec.nx],
            "snapshot_block_m": spec.cell_m}


def bench_drift(g: SeaGrid, hours: float, full_check: bool, repeats: int) -> dict:
    """A mission's drift period on ``g``: a 300 m deployment disc near the box centre
    drifting ``hours`` in a 0.15-0.2 m/s meandering current with a per-cell D of 8-12 m^2/s,
    3 s lattice steps. Reports the time of the whole drift (what preparing a mission
    costs besides the potential's set-up), the active window at its end and a step then;
    with ``full_check`` the same drift with the window off (window_tol 0) and the
    difference of the two m (what the window's closed edges held back)."""
    from services.gcs.field import ProbabilityField, initial_uniform_disc

    X, Y = g.meshgrid()
    sea_xy = np.column_stack([X[g.sea], Y[g.sea]])
    cx, cy = sea_xy[np.argmin(np.hypot(sea_xy[:, 0] - (X.min() + X.max()) / 2, sea_xy[:, 1] - (Y.min() + Y.max()) / 2))]
    m0 = initial_uniform_disc(g, float(cx), float(cy), 300.0)
    ii, jj = np.arange(g.nx)[None, :], np.arange(g.ny)[:, None]
    u = 0.15 + 0.05 * np.sin(ii / 40.0) * np.ones((g.ny, 1))
    v = 0.05 * np.cos(jj / 55.0) * np.ones((1, g.nx))
    D = np.where(g.sea, 8.0 * (1 + 0.5 * np.random.default_rng(0).random(g.shape)), 0.0)
    n_steps = int(round(hours * 3600 / 3.0))
    out: dict = {"hours": hours, "steps": n_steps}
    runs = [("window", 1e-12)] + ([("full", 0.0)] if full_check else [])
    fields = {}
    for tag, tol in runs:
        f = ProbabilityField(g, m0.copy(), window_tol=tol)
        f.set_flow(u, v)
        f.set_diffusion(D)
        t = _clock()
        for _ in range(n_steps):
            f.step(3.0)
        out[f"{tag}_drift_s"] = _clock() - t
        j0, j1, i0, i1 = f._window(1)
        out[f"{tag}_window_cells_at_end"] = (j1 - j0) * (i1 - i0)
        out[f"{tag}_step_ms_at_end"] = _median_ms(lambda: f.step(3.0), repeats)
        fields[tag] = f
    if full_check:
        a, b = fields["window"], fields["full"]
        out["window_vs_full_max_diff_rel_peak"] = float(np.abs(a.m - b.m).max() / b.m.max())
        out["window_vs_full_mass_diff"] = float(abs(a.total - b.total))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="valun bench scale")
    ap.add_argument("--scenario", default="valun_bay", help="the real-coast case (its own grid)")
    ap.add_argument("--cells", default="250000,500000,1000000,2000000", help="synthetic boxes' sea cells")
    ap.add_argument("--uavs", default="2,4,8,16")
    ap.add_argument("--solvers", default="direct,coarse,amg")
    ap.add_argument("--coarsen", type=int, default=0, help="lattice factor of coarse/auto (0: potential.auto_coarsen)")
    ap.add_argument("--direct-max", type=int, default=1_200_000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--plot", default=None, help="write the log-log plot here (PNG)")
    ap.add_argument("--clock", choices=sorted(_CLOCK), default="wall",
                    help="time parts by wall clock or by this process's CPU time (a shared, loaded machine)")
    ap.add_argument("--drift-hours", type=float, default=0.0,
                    help="also time a mission's drift period of this many hours on each synthetic box (0: no)")
    ap.add_argument("--drift-full-check", action="store_true",
                    help="with --drift-hours: the same drift on the full grid, and the two m compared")
    args = ap.parse_args(argv)
    global _clock
    _clock = _CLOCK[args.clock]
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
        if args.drift_hours > 0 and name.startswith("synthetic"):
            results[-1]["drift"] = bench_drift(gg, args.drift_hours, args.drift_full_check, args.repeats)
        print(json.dumps({"done": name, "sea_cells": results[-1]["sea_cells"]}), file=__import__("sys").stderr)
    for r in results:
        best = min((v["solve_ms"], s) for s, v in r["solvers"].items() if "solve_ms" in v)
        r["step_ms_16_uavs"] = {s: r["field_step_ms"] + 16 * r["sensing_ms_per_image"] + v["solve_ms"]
                                + r["guidance_ms"].get("16", float("nan"))
                                for s, v in r["solvers"].items() if "solve_ms" in v}
        r["fastest_solver"] = best[1]
    doc = {"bench": "scale", "cpu_count": os.cpu_count(), "threads": os.environ.get("OMP_NUM_THREADS"),
           "load_average_1_5_15_min": list(os.getloadavg()), "clock": args.clock,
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

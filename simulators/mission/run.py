"""``valun simulate``: an in-process, deterministic, seeded search mission (no network).

The same cores as the live system: the sea truth (simulators.sea.truth.SeaTruthModel)
drifts the targets (current + leeway); the GCS's m field (services.gcs.field) is evolved
from the target deployment with the *flow estimate*; UAVs fly Dubins kinematics at
constant speed under HEDAC (services.gcs.hedac) or an IAMSAR pattern
(services.gcs.baselines); every image (camera interval) applies the sensing model
(services.gcs.sensing) to m and draws detections on the same geometry: a target inside a
successful footprint's effective polygon is detected with probability r.

Flow estimate (``--flow``):
- ``fit``: services.flow_fit.fit.fit_flow on simulated AIS fixes of the scenario's fit
  drifters (truth tracks + GPS noise), one fit per T_u window;
- ``truth``: the truth current sampled on the grid at the start of each T_u window and
  held for the window (the documented error: the flow's change within a window, i.e.
  what a perfect fit that is refreshed every T_u still misses);
- ``auto`` (default): ``fit`` when services/flow_fit/fit.py is importable, else ``truth``.
Diffusion D per window: the paper's estimator D = S^2 / (4 T_u) (or the scenario's
``flow.D_estimator``) with S the mean distance, after one window, between the fit
drifters advected by the truth and by the estimate; clamped to [D_min, D_max]. The m
flow adds the targets' leeway (windage x wind, the SAR leeway model) unless
``--no-leeway``.

Targets (``--targets``): ``uniform`` (default) draws each seed's targets from m0 (uniform
in the deployment circle, on sea), so eta is an unbiased prediction of the detected
fraction; ``plus`` uses the scenario's fixed plus pattern.

The evolution from the deployment to the search start does not depend on the seed: it is
computed once per flow estimate and cached (in memory and in ``--cache-dir``).
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.gcs.baselines import WaypointFollower, expanding_square, parallel_track
from services.gcs.field import ProbabilityField, initial_uniform_disc
from services.gcs.hedac import (GuidanceConfig, HedacController, HedacPotential, UavState, advance_dubins,
                                limited_turn, m_centroid, needs_return, probability_area, wrap_deg)
from services.gcs.sensing import Sensor, capture_footprint
from shared.drift import advect_rk4, diffusion_from_scenario
from shared.geo import enu_to_course_speed
from shared.scenario import Scenario, load_scenario
from shared.messages import UavMode

log = logging.getLogger("valun.simulate")

CACHE_VERSION = 3
STRATEGIES = ("hedac", "lawnmower", "expanding_square")


# --------------------------------------------------------------------------------------
# Flow estimate windows
# --------------------------------------------------------------------------------------

@dataclass
class FlowWindow:
    t_start_s: float
    u_mps: np.ndarray   # [ny, nx] on scenario.grid, leeway included when asked
    v_mps: np.ndarray
    D_m2s: float
    S_m: float


def _advect_gridded(grid, u, v, xy, dt_total, step=10.0):
    """RK4 of points in a frozen gridded flow (ENU m, m/s), not stranded at the coast."""
    return advect_rk4(grid, u, v, xy, dt_total, max_step_s=step, strand=False)


def _fit_drifters(truth, scenario: Scenario, t_s: float):
    dep = scenario.drifters_at(t_s)
    if dep is None:
        return None, None
    ids, xy = truth.drifter_positions(dep.name, t_s)
    roles = {d.id: d.role for d in dep.drifters}
    fit = np.array([roles.get(int(i)) == "fit" for i in ids])
    return dep, xy[fit] if fit.any() else xy


def _simulated_fixes(truth, scenario: Scenario, t_end_s: float, rng: np.random.Generator):
    """AIS fixes of the deployed drifters over the averaging window ending at t_end_s."""
    from shared.messages import DrifterFix

    dep = scenario.drifters_at(t_end_s - float(scenario.flow.get("averaging_window_s", 120.0)))
    if dep is None:
        return []
    win = float(scenario.flow.get("averaging_window_s", 120.0))
    dt_ais = float(scenario.ais.get("interval_s", 10.0))
    times = np.arange(t_end_s - win, t_end_s + 1e-6, dt_ais)
    times = times[times >= dep.time_s]
    if len(times) == 0:
        return []
    ids, tracks = truth.drifter_tracks(dep.name, times)
    by_id = {d.id: d for d in dep.drifters}
    noise = float(truth.params.gps_noise_m)
    fixes = []
    for k, t in enumerate(times):
        u, v = truth.velocity(tracks[k, :, 0], tracks[k, :, 1], t)
        for n, did in enumerate(ids):
            spec = by_id[int(did)]
            x = float(tracks[k, n, 0] + rng.normal(0, noise))
            y = float(tracks[k, n, 1] + rng.normal(0, noise))
            lat, lon = scenario.frame.to_latlon(x, y)
            ve, vn = float(u[n]), float(v[n])
            cog, sog = enu_to_course_speed(ve, vn)
            fixes.append(DrifterFix(int(did), spec.mmsi, float(t), lat, lon, x, y, sog, cog, ve, vn,
                                    role=spec.role))
    return fixes


def build_flow_windows(scenario: Scenario, truth, t0_s: float, t1_s: float, source: str,
                       leeway: bool, fit_budget_s: float | None = None) -> tuple[list[FlowWindow], str]:
    """Flow-estimate windows every T_u from t0_s (target deployment) to t1_s."""
    g = scenario.grid
    T_u = float(scenario.flow.get("T_u_s", 600.0))
    starts = np.arange(t0_s, t1_s, T_u)
    lu, lv = truth.leeway_mps() if leeway else (0.0, 0.0)
    fit_fn = None
    label = "truth_sampled"
    if source in ("auto", "fit"):
        try:
            from services.flow_fit.fit import fit_flow as fit_fn  # type: ignore
            label = "fit"
        except Exception as exc:  # not written yet, or broken: say so and fall back
            if source == "fit":
                raise RuntimeError(f"--flow fit: services.flow_fit.fit unavailable: {exc}") from exc
            label = f"truth_sampled (flow fit unavailable: {type(exc).__name__})"
    rng = np.random.default_rng(12345)
    windows: list[FlowWindow] = []
    previous = None
    for t in starts:
        t = float(t)
        u = v = None
        if fit_fn is not None:
            try:
                fixes = _simulated_fixes(truth, scenario, t, rng)
                budget = float(scenario.flow.get("fit_budget_s", 30.0) if fit_budget_s is None else fit_budget_s)
                res = fit_fn(scenario, fixes, previous=previous, budget_s=budget)
                previous = res
                u, v = np.asarray(res.u_mps, float), np.asarray(res.v_mps, float)
                if u.shape != g.shape:
                    raise ValueError(f"fit returned shape {u.shape}, grid is {g.shape}")
            except Exception as exc:
                log.warning("flow fit failed at %s (%s): using the sampled truth", scenario.unix_to_clock(t), exc)
                label = f"fit with truth_sampled fallback ({type(exc).__name__})"
                u = v = None
        if u is None:
            u, v = truth.velocity_on_grid(t)
        # drift error of this estimate over its window, at the fit drifters
        _, dxy = _fit_drifters(truth, scenario, t)
        if dxy is not None and len(dxy):
            est = _advect_gridded(g, u, v, dxy, T_u)
            tru = truth.advect(dxy, t, T_u, windage=False)
            S = float(np.mean(np.hypot(*(est - tru).T)))
        else:
            S = 0.0
        uu = np.where(g.sea, u + lu, 0.0)
        vv = np.where(g.sea, v + lv, 0.0)
        windows.append(FlowWindow(t, uu.astype(np.float32), vv.astype(np.float32), 0.0, S))
    # D of a window comes from the error measured over the previous one (the first: its own)
    for k, w in enumerate(windows):
        w.D_m2s = diffusion_from_scenario(scenario, windows[max(k - 1, 0)].S_m, T_u)
    return windows, label


def window_at(windows: list[FlowWindow], t_s: float) -> int:
    k = 0
    for n, w in enumerate(windows):
        if w.t_start_s <= t_s + 1e-6:
            k = n
    return k


# --------------------------------------------------------------------------------------
# Preparation (seed independent, cached)
# --------------------------------------------------------------------------------------

@dataclass
class Prepared:
    scenario: Scenario
    truth: object
    mission: object
    windows: list[FlowWindow]
    flow_label: str
    field_at_start: ProbabilityField
    m0: np.ndarray
    potential: HedacPotential | None
    prep_s: float


_MEMO: dict[str, Prepared] = {}


def _cache_key(scenario: Scenario, mission_id: int, flow: str, leeway: bool, scheme: str,
               fit_budget_s: float | None = None) -> str:
    h = hashlib.sha256()
    h.update(scenario.path.read_bytes())
    key = [CACHE_VERSION, mission_id, flow, leeway, scheme] + ([] if fit_budget_s is None else [fit_budget_s])
    h.update(json.dumps(key).encode())
    for mod in ("services/gcs/field.py", "simulators/sea/truth.py", "services/flow_fit/fit.py"):
        p = Path(__file__).resolve().parents[2] / mod
        if p.exists():
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


def prepare(scenario: Scenario, mission_id: int, flow: str = "auto", leeway: bool = True,
            scheme: str = "tvd", cache_dir: Path | None = None, need_potential: bool = True,
            fit_budget_s: float | None = None) -> Prepared:
    from simulators.sea.truth import SeaTruthModel

    key = _cache_key(scenario, mission_id, flow, leeway, scheme, fit_budget_s)
    if key in _MEMO:
        p = _MEMO[key]
        if need_potential and p.potential is None:
            p.potential = HedacPotential(scenario.grid, float(scenario.hedac.get("alpha", 5000.0)),
                                         float(scenario.hedac.get("beta", 0.1)))
        return p
    t0 = time.perf_counter()
    mission = scenario.mission(mission_id)
    dep = scenario.deployment(mission.deployment)
    truth = SeaTruthModel(scenario)
    g = scenario.grid
    cx, cy = scenario.frame.to_enu(dep.center.lat, dep.center.lon)
    m0 = initial_uniform_disc(g, cx, cy, dep.radius_m)
    path = (cache_dir / f"presearch-{key}.npz") if cache_dir else None
    fld = None
    if path is not None and path.exists():
        try:
            z = np.load(path, allow_pickle=False)
            nw = int(z["n_windows"])
            windows = [FlowWindow(float(z["w_t"][k]), z["w_u"][k], z["w_v"][k], float(z["w_D"][k]), float(z["w_S"][k]))
                       for k in range(nw)]
            label = str(z["label"])
            fld = ProbabilityField(g, z["m"], t_s=float(z["t_s"]), scheme=scheme, mass_out=float(z["mass_out"]))
            k = window_at(windows, mission.start_s)
            fld.set_flow(windows[k].u_mps, windows[k].v_mps)
            fld.set_diffusion(windows[k].D_m2s)
            fld.substeps_done = int(z["substeps"])
        except Exception as exc:
            log.warning("ignoring unreadable cache %s: %s", path, exc)
            fld = None
    if fld is None:
        windows, label = build_flow_windows(scenario, truth, dep.time_s, mission.end_s + 1.0, flow, leeway,
                                            fit_budget_s)
        fld = ProbabilityField(g, m0, t_s=dep.time_s, scheme=scheme)
        evolve(fld, windows, mission.start_s)
        if path is not None:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
                np.savez(tmp, m=fld.m, t_s=fld.t_s, mass_out=fld.mass_out, substeps=fld.substeps_done,
                         n_windows=len(windows), w_t=np.array([w.t_start_s for w in windows]),
                         w_u=np.stack([w.u_mps for w in windows]), w_v=np.stack([w.v_mps for w in windows]),
                         w_D=np.array([w.D_m2s for w in windows]), w_S=np.array([w.S_m for w in windows]),
                         label=label)
                os.replace(tmp, path)
            except OSError as exc:  # a read-only home: run without the disk cache
                log.warning("presearch cache not written to %s: %s", path, exc)
    pot = None
    if need_potential:
        pot = HedacPotential(g, float(scenario.hedac.get("alpha", 5000.0)), float(scenario.hedac.get("beta", 0.1)))
    p = Prepared(scenario, truth, mission, windows, label, fld, m0, pot, time.perf_counter() - t0)
    _MEMO[key] = p
    return p


def evolve(fld: ProbabilityField, windows: list[FlowWindow], t_end_s: float) -> None:
    """Advance a field to t_end_s, swapping the flow at window boundaries."""
    while fld.t_s < t_end_s - 1e-6:
        k = window_at(windows, fld.t_s)
        w = windows[k]
        fld.set_flow(w.u_mps, w.v_mps)
        fld.set_diffusion(w.D_m2s)
        t_next = windows[k + 1].t_start_s if k + 1 < len(windows) else math.inf
        fld.step(min(t_end_s, t_next) - fld.t_s)


# --------------------------------------------------------------------------------------
# One seeded run
# --------------------------------------------------------------------------------------

def _draw_targets(scenario: Scenario, deployment: str, mode: str, rng: np.random.Generator) -> np.ndarray:
    dep = scenario.deployment(deployment)
    if mode == "plus":
        return scenario.target_positions_m(deployment)
    if mode != "uniform":
        raise ValueError(f"unknown targets mode {mode!r}")
    cx, cy = scenario.frame.to_enu(dep.center.lat, dep.center.lon)
    g = scenario.grid
    out = []
    while len(out) < dep.n_targets:
        r = dep.radius_m * math.sqrt(rng.random())
        a = rng.random() * 2 * math.pi
        x, y = cx + r * math.cos(a), cy + r * math.sin(a)
        if g.is_sea(x, y):
            out.append((x, y))
    return np.array(out)


def run_seed(prep: Prepared, strategy: str, seed: int, targets_mode: str = "uniform", sensing_model: str | None = None,
             capture_success: float | dict[int, float] = 1.0, timeline_dt_s: float = 30.0, drift_compensation: bool = True,
             duration_s: float | None = None) -> dict:
    """One deterministic mission run; returns its JSON-able record."""
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}")
    t_wall0 = time.perf_counter()
    sc, truth, mission = prep.scenario, prep.truth, prep.mission
    g = sc.grid
    rng = np.random.default_rng(seed)
    dep = sc.deployment(mission.deployment)
    cfg = GuidanceConfig.from_scenario(sc)
    dt = cfg.control_dt_s
    fld = prep.field_at_start.copy()
    sensor = Sensor(g, sc.detector_recall, sensing_model or str(sc.hedac.get("sensing", "per_image")))
    tgt = truth.advect(_draw_targets(sc, mission.deployment, targets_mode, rng), dep.time_s,
                       mission.start_s - dep.time_s, windage=True)
    n_targets = len(tgt)
    detected_at = [None] * n_targets
    n_detections = 0
    uavs = []
    cen = m_centroid(fld.m, g)
    for uid in mission.uavs:
        spec = sc.uav(uid)
        hx, hy = sc.frame.to_enu(spec.launch.lat, spec.launch.lon)
        head = math.degrees(math.atan2(cen[0] - hx, cen[1] - hy)) % 360 if cen else 0.0
        uavs.append(UavState(uid, hx, hy, head, spec.speed_mps, spec.altitude_m, hx, hy, spec.endurance_s,
                             spec.reserve_s))
    images = {u.uav_id: 0 for u in uavs}
    images_failed = {u.uav_id: 0 for u in uavs}
    # the area for search/transit accounting: the 95 % area at start, grown for drift
    from scipy import ndimage
    area0 = probability_area(fld.m, 0.95)
    area = ndimage.binary_dilation(area0, iterations=max(1, int(300.0 / g.cell_m)))

    controller = HedacController(prep.potential, cfg) if strategy == "hedac" else None
    follower = None
    if strategy != "hedac":
        w = prep.windows[window_at(prep.windows, mission.start_s)]
        drift = (0.0, 0.0)
        if drift_compensation:
            mask = probability_area(fld.m, 0.95)
            wts = fld.m[mask]
            drift = (float((w.u_mps[mask] * wts).sum() / wts.sum()), float((w.v_mps[mask] * wts).sum() / wts.sum()))
        spacing = sc.camera.footprint_w_m
        ids = [u.uav_id for u in uavs]
        if strategy == "lawnmower":
            pats = parallel_track(fld.m, g, [u.xy for u in uavs], ids, spacing, mission.start_s, drift)
        else:
            pats = expanding_square(fld.m, g, ids, spacing, mission.start_s, drift)
        follower = WaypointFollower({p.uav_id: p for p in pats})

    duration = mission.duration_s if duration_s is None else duration_s
    n_steps = int(round(duration / dt))
    t = mission.start_s
    last_capture = {u.uav_id: -math.inf for u in uavs}
    timeline = {"t_rel_s": [0.0], "eta": [fld.eta], "detected": [0], "expected_found": [fld.eta * n_targets]}
    parts = {"advect_ms": [], "sensing_ms": [], "solve_ms": [], "guidance_ms": [], "step_ms": []}
    wi = window_at(prep.windows, t)
    tracks = {u.uav_id: [(0.0, u.x_m, u.y_m)] for u in uavs}
    min_sep = math.inf
    for step in range(n_steps):
        ts0 = time.perf_counter()
        # --- guidance --------------------------------------------------------------
        t_solve = 0.0
        tg0 = time.perf_counter()
        if controller is not None:
            ta = time.perf_counter()
            u = prep.potential.solve(fld.density())
            t_solve = time.perf_counter() - ta
            cmds = {c.uav_id: c for c in controller.commands(uavs, u, m_centroid(fld.m, g))}
            turns = {k: c.turn_deg for k, c in cmds.items()}
        else:
            turns = {}
            for uav in uavs:
                if uav.mode == UavMode.SEARCH and needs_return(uav, margin_s=dt):
                    uav.mode = "return"
                if uav.mode == UavMode.RETURN and uav.home_distance_m() <= cfg.home_radius_m:
                    uav.mode = "landed"
                if uav.mode == UavMode.LANDED:
                    continue
                if uav.mode == UavMode.RETURN:
                    want = math.degrees(math.atan2(uav.home_x_m - uav.x_m, uav.home_y_m - uav.y_m)) % 360
                else:
                    want = follower.course(uav, t)
                max_turn = math.degrees(uav.speed_mps / cfg.min_turn_radius_m * dt)
                turns[uav.uav_id] = wrap_deg(limited_turn(uav.heading_deg, want, max_turn) - uav.heading_deg)
        t_guid = time.perf_counter() - tg0 - t_solve
        # --- fly ----------------------------------------------------------------------
        for uav in uavs:
            if uav.mode == UavMode.LANDED or uav.uav_id not in turns:
                continue
            uav.x_m, uav.y_m, uav.heading_deg = advance_dubins(uav.x_m, uav.y_m, uav.heading_deg,
                                                              turns[uav.uav_id], uav.speed_mps, dt)
            uav.endurance_left_s -= dt
            j, i = g.cell_index(uav.x_m, uav.y_m)
            if uav.mode == UavMode.SEARCH and (uav.entered_area or area[j, i]):
                uav.entered_area = True
                uav.search_s += dt
            else:
                uav.transit_s += dt
        t += dt
        # clearance is measured while searching: the launch points themselves are closer
        flying = [u for u in uavs if u.mode == UavMode.SEARCH and u.entered_area]
        for a in range(len(flying)):
            for b in range(a + 1, len(flying)):
                min_sep = min(min_sep, math.hypot(flying[a].x_m - flying[b].x_m, flying[a].y_m - flying[b].y_m))
        # --- the sea moves --------------------------------------------------------------
        ta = time.perf_counter()
        k = window_at(prep.windows, t - dt)
        if k != wi:
            wi = k
            fld.set_flow(prep.windows[k].u_mps, prep.windows[k].v_mps)
            fld.set_diffusion(prep.windows[k].D_m2s)
        fld.step(dt)
        t_adv = time.perf_counter() - ta
        tgt = truth.advect(tgt, t - dt, dt, windage=True, step_s=dt)
        # --- images -------------------------------------------------------------------
        ta = time.perf_counter()
        for uav in uavs:
            if uav.mode == UavMode.LANDED or t - last_capture[uav.uav_id] < sc.camera.interval_s - 1e-6:
                continue
            last_capture[uav.uav_id] = t
            images[uav.uav_id] += 1
            p_ok = capture_success.get(uav.uav_id, 1.0) if isinstance(capture_success, dict) else capture_success
            ok = p_ok >= 1.0 or rng.random() < p_ok
            if not ok:
                images_failed[uav.uav_id] += 1
                continue
            corners = capture_footprint(sc.camera, uav.x_m, uav.y_m, uav.altitude_m, uav.heading_deg)
            poly = sensor.effective_polygon(uav.uav_id, corners)
            sensor.apply(fld, uav.uav_id, corners, True, polygon=poly)
            chance = sensor.detection_chance(poly, tgt)
            hits = rng.random(n_targets) < chance
            n_detections += int(hits.sum())
            for n in np.flatnonzero(hits):
                if detected_at[n] is None:
                    detected_at[n] = t - mission.start_s
        t_sense = time.perf_counter() - ta
        parts["advect_ms"].append(t_adv * 1e3)
        parts["sensing_ms"].append(t_sense * 1e3)
        parts["solve_ms"].append(t_solve * 1e3)
        parts["guidance_ms"].append(t_guid * 1e3)
        parts["step_ms"].append((time.perf_counter() - ts0) * 1e3)
        t_rel = t - mission.start_s
        if t_rel + 1e-6 >= timeline["t_rel_s"][-1] + timeline_dt_s or step == n_steps - 1:
            nd = sum(d is not None for d in detected_at)
            timeline["t_rel_s"].append(round(t_rel, 3))
            timeline["eta"].append(round(fld.eta, 5))
            timeline["detected"].append(nd)
            timeline["expected_found"].append(round(fld.eta * n_targets, 5))
            for uav in uavs:
                tracks[uav.uav_id].append((round(t_rel, 1), round(uav.x_m, 1), round(uav.y_m, 1)))
    nd = sum(d is not None for d in detected_at)
    return {
        "seed": seed,
        "targets_total": n_targets,
        "targets_detected": nd,
        "detected_fraction": nd / n_targets if n_targets else 0.0,
        "detections": n_detections,
        "first_detection_s": detected_at,
        "eta_final": fld.eta,
        "expected_found": fld.eta * n_targets,
        "mass_out": fld.mass_out,
        "min_uav_separation_m": None if math.isinf(min_sep) else round(min_sep, 1),
        "uavs": [{"id": u.uav_id, "search_s": u.search_s, "transit_s": u.transit_s,
                  "final_mode": u.mode, "images": images[u.uav_id], "images_failed": images_failed[u.uav_id],
                  "endurance_left_s": u.endurance_left_s, "track": tracks[u.uav_id]} for u in uavs],
        "timeline": timeline,
        "compute_ms_per_step": {k.replace("_ms", ""): {"median": float(np.median(v)), "mean": float(np.mean(v))}
                                for k, v in parts.items() if v},
        "wall_s": time.perf_counter() - t_wall0,
    }


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------

def _parse_capture_success(text: str) -> float | dict[int, float]:
    if ":" not in text:
        p = float(text)
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"--capture-success {text!r} outside 0..1")
        return p
    out = {}
    for part in text.split(","):
        uid, _, p = part.partition(":")
        out[int(uid)] = float(p)
        if not 0.0 <= out[int(uid)] <= 1.0:
            raise ValueError(f"--capture-success {part!r} outside 0..1")
    return out


def _parse_seeds(args) -> list[int]:
    if args.seeds:
        a, _, b = args.seeds.partition("..")
        lo, hi = int(a), int(b or a)
        if hi < lo:
            raise ValueError(f"bad --seeds {args.seeds!r}")
        return list(range(lo, hi + 1))
    return [args.seed]


def summarize(strategy: str, runs: list[dict], prep: Prepared, extra: dict) -> dict:
    det = np.array([r["targets_detected"] for r in runs], float)
    frac = np.array([r["detected_fraction"] for r in runs], float)
    eta = np.array([r["eta_final"] for r in runs], float)
    # eta(t) against the detected fraction(t), both averaged over seeds
    tl = [r["timeline"] for r in runs]
    n = min(len(x["t_rel_s"]) for x in tl)
    eta_t = np.mean([x["eta"][:n] for x in tl], axis=0)
    frac_t = np.mean([np.array(x["detected"][:n]) / max(r["targets_total"], 1) for x, r in zip(tl, runs)], axis=0)
    uav_search = np.mean([sum(u["search_s"] for u in r["uavs"]) for r in runs])
    uav_transit = np.mean([sum(u["transit_s"] for u in r["uavs"]) for r in runs])
    step = np.array([r["compute_ms_per_step"]["step"]["median"] for r in runs])
    return {
        "strategy": strategy,
        "scenario": prep.scenario.name,
        "mission": prep.mission.id,
        "seeds": [r["seed"] for r in runs],
        "n_seeds": len(runs),
        "targets_total": runs[0]["targets_total"] if runs else 0,
        "targets_detected": float(det.mean()) if len(det) else 0.0,
        "targets_detected_std": float(det.std()) if len(det) else 0.0,
        "detected_fraction": float(frac.mean()) if len(frac) else 0.0,
        "eta_final": float(eta.mean()) if len(eta) else 0.0,
        "eta_minus_detected_fraction": float(eta.mean() - frac.mean()) if len(eta) else 0.0,
        "eta_tracking_max_abs_error": float(np.max(np.abs(eta_t - frac_t))) if n else 0.0,
        "timeline_mean": {"t_rel_s": tl[0]["t_rel_s"][:n] if tl else [], "eta": eta_t.round(5).tolist(),
                          "detected_fraction": frac_t.round(5).tolist()},
        "search_s_total_per_run": float(uav_search),
        "transit_s_total_per_run": float(uav_transit),
        "compute_ms_per_step_median": float(np.median(step)) if len(step) else 0.0,
        "flow_source": prep.flow_label,
        "detector_recall": prep.scenario.detector_recall,
        "prepare_s": prep.prep_s,
        **extra,
        "per_seed": runs,
    }


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "valun" / "simulate"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="valun simulate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--mission", type=int, default=1)
    ap.add_argument("--strategy", choices=STRATEGIES, default="hedac")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", help="a range A..B (inclusive) for a Monte Carlo")
    ap.add_argument("--flow", choices=("auto", "fit", "truth"), default="auto")
    ap.add_argument("--targets", choices=("uniform", "plus"), default="uniform")
    ap.add_argument("--sensing", choices=("per_image", "per_pass"), default=None)
    ap.add_argument("--capture-success", default="1.0",
                    help="probability an image capture succeeds: P for every UAV, or UAV:P,UAV:P "
                         "(the paper's mission 1: 2:0.1)")
    ap.add_argument("--no-leeway", action="store_true", help="m drifts with the current only")
    ap.add_argument("--no-drift-compensation", action="store_true", help="baseline patterns fixed on the map")
    ap.add_argument("--scheme", choices=("tvd", "upwind"), default="tvd")
    ap.add_argument("--fit-budget-s", type=float, default=None,
                    help="flow-fit wall budget per window (default: the scenario's flow.fit_budget_s)")
    ap.add_argument("--duration-s", type=float, default=None, help="shorter search than the mission's")
    ap.add_argument("--timeline-dt", type=float, default=30.0)
    ap.add_argument("--cache-dir", type=Path, default=None, help=f"presearch cache (default {default_cache_dir()})")
    ap.add_argument("--no-cache", action="store_true")
    ap.add_argument("--json", action="store_true", help="print the JSON result on stdout")
    ap.add_argument("--out", type=Path, help="also write the JSON result here")
    ap.add_argument("--no-tracks", action="store_true", help="leave UAV tracks out of the JSON")
    args = ap.parse_args(argv)
    try:
        seeds = _parse_seeds(args)
        capture_success = _parse_capture_success(args.capture_success)
        sc = load_scenario(args.scenario)
        sc.mission(args.mission)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        print(f"valun simulate: {exc}", file=sys.stderr)
        return 2
    cache = None if args.no_cache else (args.cache_dir or default_cache_dir())
    prep = prepare(sc, args.mission, args.flow, not args.no_leeway, args.scheme, cache,
                   need_potential=args.strategy == "hedac", fit_budget_s=args.fit_budget_s)
    runs = []
    for s in seeds:
        r = run_seed(prep, args.strategy, s, args.targets, args.sensing, capture_success, args.timeline_dt,
                     not args.no_drift_compensation, args.duration_s)
        if args.no_tracks:
            for u in r["uavs"]:
                u.pop("track", None)
        runs.append(r)
        if not args.json:
            ups = ", ".join(f"uav {u['id']}: search {u['search_s']:.0f} s transit {u['transit_s']:.0f} s"
                            for u in r["uavs"])
            print(f"seed {s}: detected {r['targets_detected']}/{r['targets_total']} eta {r['eta_final']:.3f} "
                  f"({ups}) step {r['compute_ms_per_step']['step']['median']:.1f} ms wall {r['wall_s']:.1f} s",
                  flush=True)
    out = summarize(args.strategy, runs, prep, {"targets": args.targets, "leeway": not args.no_leeway,
                                                 "sensing": args.sensing or sc.hedac.get("sensing", "per_image"),
                                                 "capture_success": args.capture_success,
                                                 "drift_compensation": not args.no_drift_compensation})
    text = json.dumps(out, default=lambda o: o.item() if hasattr(o, "item") else str(o))
    if args.out:
        args.out.write_text(text)
    if args.json:
        print(text)
    else:
        tl = out["timeline_mean"]
        every = max(1, len(tl["t_rel_s"]) // 10)
        for t_rel, e, f in list(zip(tl["t_rel_s"], tl["eta"], tl["detected_fraction"]))[::every]:
            print(f"  t+{t_rel:6.0f} s  eta {e:.3f}  detected fraction {f:.3f}")
        print(f"{args.strategy}: mean detected {out['targets_detected']:.2f}/{out['targets_total']} "
              f"eta_final {out['eta_final']:.3f} detected fraction {out['detected_fraction']:.3f} "
              f"flow {out['flow_source']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

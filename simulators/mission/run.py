"""``valun simulate``: an in-process, deterministic, seeded search mission (no network).

One code path with the live system: the GCS is services.gcs.station.Station (its m
timeline, sensing, HEDAC and the IAMSAR pattern controllers) fed the messages the live
service would get from the bus (FlowField, the leeway from the wind estimate,
UavTelemetry, ImageCapture), in order, and asked for its commands every control period
(``apply_input``: the same mapping as services.gcs.service's drain). What is simulated
around it: the sea truth (simulators.sea.truth.SeaTruthModel) drifts the targets (current
+ their TRUE leeway, which the GCS is never told); the UAVs fly the commanded course at
constant speed with the Dubins turn limit; the camera takes an image every interval,
which succeeds with ``capture_success``; a target inside a successful image's effective
footprint is detected with the TRUE detection probability (``truth.detection_prob``, by
default the r the GCS's sensing model assumes), drawn on the same geometry.

Flow estimate (``--flow``):
- ``fit``: the flow-fit service's own windows core (services.flow_fit.windows.FlowWindows:
  the fit, the drift error S, the per-cell D and D's growth exponent, as the live service
  publishes them) on simulated AIS fixes of the drifters in the water (truth tracks + GPS
  and velocity noise, services.flow_fit.synthetic.truth_fixes), one window at each whole
  multiple of T_u of mission time, as the live service runs them;
- ``truth``: the truth current sampled on the grid at the deployment + k T_u and held for
  the window (the documented error: the flow's change within a window, i.e. what a
  perfect fit that is refreshed every T_u still misses), with D = the paper's estimator
  of the drift error S (mean distance, after one window, between the fit drifters
  advected by the truth and by the held field) of the previous window: a declared
  stand-in that reads the truth (the strategy benchmarks use it, so that every strategy
  gets the same flow);
- ``auto`` (default): ``fit`` when services/flow_fit is importable, else ``truth``.
Each window is a FlowField valid from its t_valid_s, given to the station at that time.

Leeway (``--leeway``): ``estimate`` (default): the sea simulator's weather station
(simulators.sea.wind.WindReporter: the truth wind with the ``[sim_wind]`` bias and noise)
reports every ``sim_wind.interval_s``; each report becomes the station's leeway input
through shared.leeway.leeway_for_wind (the scenario's declared ``search.category``), as
the live GCS does; ``none``: m drifts with the current only.

Targets (``--targets``): ``uniform`` (default) draws each seed's targets from m0 (uniform
in the deployment circle, on sea), so eta is an unbiased prediction of the detected
fraction; ``plus`` uses the scenario's fixed plus pattern.

The evolution from the deployment to the search start does not depend on the seed: the
station is run once to the search start per case and its checkpoint
(Station.checkpoint_parts, what a restarted live GCS restores) is cached in memory and in
``--cache-dir``; each seed restores it.
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import json
import logging
import math
import os
import pickle
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.gcs.inputs import apply_input, replay  # noqa: F401  (replay: the recorded-inputs path)
from services.gcs.hedac import (HedacPotential, advance_dubins, course_to, limited_turn, m_centroid, probability_area,
                                wrap_deg)
from services.gcs.sensing import Sensor, capture_footprint
from services.gcs.station import STRATEGIES, Station, StationConfig
from shared.drift import advect_rk4, diffusion_from_scenario
from shared.messages import FlowField, GridSpec, ImageCapture, UavCommand, UavTelemetry
from shared.scenario import Scenario, load_scenario
from shared.messages import UavMode

log = logging.getLogger("valun.simulate")

CACHE_VERSION = 6


# --------------------------------------------------------------------------------------
# Flow estimate windows
# --------------------------------------------------------------------------------------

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


def _truth_windows(scenario: Scenario, truth, t0_s: float, t1_s: float) -> list[FlowField]:
    """``--flow truth``: the truth current at t0 + k T_u held for the window, with the
    drift error S it makes over the window at the fit drifters (truth-advected against
    held-field-advected) and the paper's D from the previous window's S. A declared stand-in
    for a perfect fit: it reads the simulator's truth."""
    g = scenario.grid
    T_u = float(scenario.flow.T_u_s)
    spec = GridSpec(g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny)
    out: list[FlowField] = []
    S_prev = None
    for k, t in enumerate(np.arange(t0_s, t1_s, T_u)):
        t = float(t)
        u, v = truth.velocity_on_grid(t)
        _, dxy = _fit_drifters(truth, scenario, t)
        S = 0.0
        if dxy is not None and len(dxy):
            est = _advect_gridded(g, u, v, dxy, T_u)
            S = float(np.mean(np.hypot(*(est - truth.advect(dxy, t, T_u, windage=False)).T)))
        D = diffusion_from_scenario(scenario, S if S_prev is None else S_prev, T_u)
        out.append(FlowField(t, spec, np.where(g.sea, u, 0.0).astype(np.float32),
                             np.where(g.sea, v, 0.0).astype(np.float32), "ok", "truth_sampled", S_m=S, D_m2s=D,
                             window=k))
        S_prev = S
    return out


def _fit_windows(scenario: Scenario, truth, t0_s: float, t1_s: float, budget_s: float | None,
                 seed: int = 12345) -> list[FlowField]:
    """``--flow fit``: the flow-fit service's windows core (services.flow_fit.windows:
    the same fit, drift error S, per-cell D and growth exponent of D) fed the AIS fixes of
    the drifters in the water (services.flow_fit.synthetic.truth_fixes: their truth tracks
    with GPS and velocity noise, every ``ais.interval_s``), one window at each whole
    multiple of T_u of mission time in (t0, t1), as the live service runs them; the
    fields it publishes (a bad window re-publishes the last good one with its status)."""
    from services.flow_fit.synthetic import truth_fixes
    from services.flow_fit.windows import FlowWindows

    core = FlowWindows(scenario, budget_s=budget_s)
    T_u = core.T_u
    ends = [k * T_u for k in range(int(math.floor(t0_s / T_u)) + 1, int(math.ceil(t1_s / T_u)))]
    if not ends:
        return []
    fixes = []
    deps = sorted(scenario.drifter_deployments, key=lambda d: d.time_s)
    for i, dep in enumerate(deps):
        lo = max(dep.time_s, ends[0] - core.history_s)
        hi = min(ends[-1], deps[i + 1].time_s - 1e-6 if i + 1 < len(deps) else ends[-1])
        if hi < lo:
            continue
        got, _ = truth_fixes(scenario, truth, dep.name, lo, hi, interval_s=float(scenario.ais.interval_s),
                             seed=seed + i)
        fixes += got
    fixes.sort(key=lambda f: f.t_s)
    out: list[FlowField] = []
    j = 0
    for t in ends:
        while j < len(fixes) and fixes[j].t_s <= t + 1e-6:
            core.add_fix(fixes[j])
            j += 1
        res = core.run(t)
        if res.message is not None:
            out.append(res.message)
    return out


def build_flow_windows(scenario: Scenario, truth, t0_s: float, t1_s: float, source: str,
                       fit_budget_s: float | None = None) -> tuple[list[FlowField], str]:
    """The FlowFields the GCS is given from t0_s (the targets' deployment) to t1_s, each
    valid from its t_valid_s, and a label of where they came from (module docstring)."""
    if source in ("auto", "fit"):
        try:
            import services.flow_fit.windows  # noqa: F401
        except Exception as exc:  # broken: say so and fall back
            if source == "fit":
                raise RuntimeError(f"--flow fit: services.flow_fit unavailable: {exc}") from exc
            return _truth_windows(scenario, truth, t0_s, t1_s), f"truth_sampled (flow fit unavailable: {type(exc).__name__})"
        budget = float(scenario.flow.fit_budget_s if fit_budget_s is None else fit_budget_s)
        windows = _fit_windows(scenario, truth, t0_s, t1_s, budget)
        bad = sum(1 for w in windows if w.status != "ok")
        return windows, "fit" if not bad else f"fit ({bad} of {len(windows)} windows re-published the last good field)"
    return _truth_windows(scenario, truth, t0_s, t1_s), "truth_sampled"


# --------------------------------------------------------------------------------------
# Wind inputs: the simulated weather station, through the live GCS's leeway updater
# --------------------------------------------------------------------------------------

def wind_inputs(scenario: Scenario, t0_s: float, t1_s: float, mode: str = "estimate") -> list[tuple]:
    """The weather station's reports from t0_s to t1_s as the GCS gets them
    (simulators.sea.wind.WindReporter: the truth wind + ``[sim_wind]`` bias and noise,
    through its MWV sentence): [(t_s, "wind", WindEstimate)]. The GCS turns them into its
    leeway with shared.leeway.LeewayFromWind, as the live service does."""
    if mode == "none":
        return []
    if mode != "estimate":
        raise ValueError(f"unknown leeway mode {mode!r}: estimate | none")
    from simulators.sea.wind import WindReporter

    rep = WindReporter(scenario)
    return [(float(t), "wind", rep.estimate(float(t))) for t in rep.report_times(t0_s, t1_s)]


def _leeway_updater(scenario: Scenario, mission, mode: str):
    if mode != "estimate":
        return None
    from shared.leeway import LeewayFromWind

    return LeewayFromWind(scenario, mission, scenario.search.category)


def _leeway_state(lw) -> dict | None:
    return None if lw is None else {"avg": lw.avg, "next_s": lw.next_s, "source_in_use": lw.source_in_use,
                                    "last": lw.last, "category": lw.category}


# --------------------------------------------------------------------------------------
# Cases (scenario variants) and preparation (seed independent, cached)
# --------------------------------------------------------------------------------------

def variant(sc: Scenario, *, radius_m: float | None = None, n_targets: int | None = None,
            uavs: tuple[int, ...] | None = None, detection_prob: float | None = None,
            recall_override: float | None = None, wind_error: tuple[float, float, float] | None = None,
            mission_id: int = 1) -> Scenario:
    """The scenario with one mission's deployment / UAVs / truth / wind error changed
    (the benchmark's cases); the coastline grid is shared, not rebuilt."""
    mission = sc.mission(mission_id)
    deps = tuple(dataclasses.replace(d, radius_m=radius_m if radius_m is not None else d.radius_m,
                                     n_targets=n_targets if n_targets is not None else d.n_targets)
                 if d.name == mission.deployment else d for d in sc.deployments)
    miss = tuple(dataclasses.replace(m, uavs=tuple(uavs)) if (m.id == mission_id and uavs) else m for m in sc.missions)
    truth = dataclasses.replace(sc.truth, detection_prob=detection_prob) if detection_prob is not None else sc.truth
    det = dataclasses.replace(sc.detector, recall_override=recall_override) if recall_override is not None \
        else sc.detector
    wind = sc.sim_wind
    if wind_error is not None:
        wind = dataclasses.replace(wind, bias_speed_mps=wind_error[0], bias_dir_deg=wind_error[1],
                                   noise_mps=wind_error[2])
    out = dataclasses.replace(sc, deployments=deps, missions=miss, truth=truth, detector=det, sim_wind=wind)
    for name in ("frame", "domain", "grid", "flow_grid"):
        if name in sc.__dict__:
            out.__dict__[name] = sc.__dict__[name]
    return out


@dataclass
class Prepared:
    scenario: Scenario
    truth: object
    mission: object
    windows: list[FlowField]         # the flow estimates the GCS is given, in time order
    flow_label: str
    winds: list[tuple]
    start: dict             # Station.checkpoint_parts() at the search start, and the leeway updater's state
    potential: HedacPotential | None
    prep_s: float
    key: str
    leeway_mode: str
    sensing_model: str


_MEMO: dict[str, Prepared] = {}
_POTENTIALS: dict[tuple, HedacPotential] = {}


def _potential(sc: Scenario) -> HedacPotential:
    key = (str(sc.path), sc.cell_m, float(sc.hedac.alpha), float(sc.hedac.beta), sc.hedac.potential_solver,
           sc.hedac.potential_coarsen)
    if key not in _POTENTIALS:
        _POTENTIALS[key] = HedacPotential(sc.grid, float(sc.hedac.alpha), float(sc.hedac.beta),
                                          solver=sc.hedac.potential_solver, coarsen=sc.hedac.potential_coarsen)
    return _POTENTIALS[key]


def _cache_key(scenario: Scenario, mission_id: int, flow: str, leeway: str, sensing: str,
               fit_budget_s: float | None = None) -> str:
    h = hashlib.sha256()
    h.update(scenario.path.read_bytes())
    sections = (scenario.deployments, scenario.missions, scenario.truth, scenario.sim_wind, scenario.search,
                scenario.detector, scenario.flow, scenario.hedac)
    h.update(repr(sections).encode())
    key = [CACHE_VERSION, mission_id, flow, leeway, sensing] + ([] if fit_budget_s is None else [fit_budget_s])
    h.update(json.dumps(key).encode())
    h.update(_code_hash().encode())
    return h.hexdigest()[:16]


@functools.lru_cache(maxsize=1)
def _code_hash() -> str:
    """The code the presearch depends on, read once per process (a benchmark's workers
    keep the parent's, whatever is edited while they run)."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parents[2]
    for mod in ("services/gcs/field.py", "services/gcs/timeline.py", "services/gcs/station.py",
                "services/gcs/sensing.py", "simulators/sea/truth.py", "services/flow_fit/fit.py",
                "services/flow_fit/interpolate.py", "services/flow_fit/residual.py", "services/flow_fit/windows.py",
                "shared/leeway.py", "shared/wind.py", "simulators/sea/wind.py", "simulators/mission/run.py"):
        p = root / mod
        if p.exists():
            h.update(p.read_bytes())
    return h.hexdigest()


def prepare(scenario: Scenario, mission_id: int, flow: str = "auto", leeway: str = "estimate",
            sensing: str | None = None, cache_dir: Path | None = None, need_potential: bool = True,
            fit_budget_s: float | None = None) -> Prepared:
    """The flow windows, leeway inputs and the station evolved to the search start."""
    from simulators.sea.truth import SeaTruthModel

    sensing = sensing or str(scenario.hedac.sensing)
    key = _cache_key(scenario, mission_id, flow, leeway, sensing, fit_budget_s)
    if key in _MEMO:
        p = _MEMO[key]
        if need_potential and p.potential is None:
            p.potential = _potential(scenario)
        if cache_dir and not (cache_dir / f"presearch-{key}.pkl").exists():   # asked for on disk too
            _write_cache(cache_dir / f"presearch-{key}.pkl",
                         {"windows": p.windows, "label": p.flow_label, "winds": p.winds, "start": p.start})
        return p
    t0 = time.perf_counter()
    mission = scenario.mission(mission_id)
    dep = scenario.deployment(mission.deployment)
    truth = SeaTruthModel(scenario)
    pot = _potential(scenario)
    path = (cache_dir / f"presearch-{key}.pkl") if cache_dir else None
    got = None
    if path is not None and path.exists():
        try:
            with open(path, "rb") as f:
                got = pickle.load(f)
        except Exception as exc:
            log.warning("ignoring unreadable cache %s: %s", path, exc)
    if got is None:
        windows, label = build_flow_windows(scenario, truth, dep.time_s, mission.end_s + 1.0, flow, fit_budget_s)
        winds = wind_inputs(scenario, dep.time_s, mission.end_s + 1.0, leeway)
        st = Station(scenario, StationConfig(mission_id, "hedac", (0.0, 0.0), sensing_model=sensing), potential=pot)
        lw = _leeway_updater(scenario, mission, leeway)
        # the drift period as the live GCS runs it: the inputs of each control period, the
        # leeway update; m advanced once at the end (the timeline places every input at
        # its own lattice time, so this is the state of a step-by-step run)
        pending = _timed_inputs(scenario, windows, label, winds, dep.time_s, mission.start_s + 1e-6)
        dt = float(scenario.hedac.control_dt_s)
        for k in range(int(math.floor((mission.start_s - dep.time_s) / dt + 1e-9)) + 1):
            t = dep.time_s + k * dt
            while pending and pending[0][0] <= t + 1e-6:
                tt, kind, msg = pending.pop(0)
                apply_input(st, kind, msg, tt, lw)
            if lw is not None:
                lw.step(st, t)
        st.advance(mission.start_s)
        fld, meta, arrays = st.checkpoint_parts()
        got = {"windows": windows, "label": label, "winds": winds,
               "start": {"field": fld, "meta": meta, "arrays": arrays, "leeway": _leeway_state(lw)}}
        if path is not None:
            _write_cache(path, got)
    p = Prepared(scenario, truth, mission, got["windows"], got["label"], got["winds"], got["start"],
                 pot if need_potential else None, time.perf_counter() - t0, key, leeway, sensing)
    _MEMO[key] = p
    return p


def _write_cache(path: Path, got: dict) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            pickle.dump(got, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, path)
    except OSError as exc:  # a read-only home: run without the disk cache
        log.warning("presearch cache not written to %s: %s", path, exc)


def _timed_inputs(scenario: Scenario, windows: list[FlowField], label: str, winds: list[tuple],
                  t0_s: float, t1_s: float) -> list[tuple[float, str, object]]:
    """The flow and wind inputs with t0_s <= t < t1_s, in time order (flow first)."""
    ev = [(w.t_valid_s, 0, "flow", w) for w in windows]
    ev += [(t, 1, kind, msg) for t, kind, msg in winds]
    ev = [e for e in ev if t0_s - 1e-6 <= e[0] < t1_s]
    ev.sort(key=lambda e: (e[0], e[1]))
    return [(t, kind, msg) for t, _, kind, msg in ev]


def station_at_start(prep: Prepared, strategy: str) -> tuple[Station, object]:
    """A fresh station (the live GCS restarted from the search-start checkpoint) and its
    leeway updater (None with ``--leeway none``)."""
    import copy

    sc = prep.scenario
    st = Station(sc, StationConfig(prep.mission.id, strategy, (0.0, 0.0), sensing_model=prep.sensing_model),
                 potential=prep.potential or _potential(sc))
    s0 = prep.start
    st.restore(s0["field"].copy(), json.loads(json.dumps(s0["meta"])), {k: np.array(v) for k, v in s0["arrays"].items()})
    lw = _leeway_updater(sc, prep.mission, prep.leeway_mode)
    if lw is not None and s0["leeway"] is not None:
        saved = copy.deepcopy(s0["leeway"])
        lw.avg, lw.next_s, lw.source_in_use, lw.last = saved["avg"], saved["next_s"], saved["source_in_use"], saved["last"]
        lw.category = saved["category"]
    return st, lw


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
    out = np.zeros((0, 2))
    while len(out) < dep.n_targets:
        n = 2 * (dep.n_targets - len(out)) + 8
        r = dep.radius_m * np.sqrt(rng.random(n))
        a = rng.random(n) * 2 * math.pi
        xy = np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1)
        out = np.concatenate([out, xy[g.is_sea(xy[:, 0], xy[:, 1])]])
    return out[:dep.n_targets]


@dataclass
class SimUav:
    """The simulated aircraft (truth pose), flying the GCS's commands."""

    uav_id: int
    x_m: float
    y_m: float
    heading_deg: float
    speed_mps: float
    altitude_m: float
    endurance_left_s: float
    endurance_s: float
    state: str = "SEARCH"       # SEARCH | RETURN | LANDED
    search_s: float = 0.0
    transit_s: float = 0.0
    entered_area: bool = False


def _telemetry(sc: Scenario, u: SimUav, t_s: float, seq: int) -> UavTelemetry:
    lat, lon = sc.frame.to_latlon(u.x_m, u.y_m)
    mode = {"SEARCH": "GUIDED", "RETURN": "RTL", "LANDED": "LAND"}[u.state]
    return UavTelemetry(u.uav_id, t_s, float(lat), float(lon), u.altitude_m, u.heading_deg,
                        0.0 if u.state == "LANDED" else u.speed_mps, max(u.endurance_left_s, 0.0) / u.endurance_s,
                        max(u.endurance_left_s, 0.0), mode, u.state != "LANDED", state=u.state, seq=seq)


def run_seed(prep: Prepared, strategy: str, seed: int, targets_mode: str = "uniform",
             capture_success: float | dict[int, float] = 1.0, timeline_dt_s: float = 30.0,
             duration_s: float | None = None, record: list | None = None, detector=None) -> dict:
    """One deterministic mission run through the GCS station; returns its JSON-able record.
    ``record``: a list that gets every station input (kind, t_s, msg) in order.
    ``detector``: a callable (ImageCapture, target positions [n, 2]) -> bool [n] that
    decides the detections instead of the draw (detector in the loop)."""
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}")
    t_wall0 = time.perf_counter()
    sc, truth, mission = prep.scenario, prep.truth, prep.mission
    g = sc.grid
    rng = np.random.default_rng(seed)
    dep = sc.deployment(mission.deployment)
    station, leeway = station_at_start(prep, strategy)
    cfg = station.guidance
    dt = cfg.control_dt_s
    p_true = sc.truth.detection_prob
    p_true = station.recall if p_true is None else float(p_true)
    truth_sensor = Sensor(g, p_true, prep.sensing_model)
    tgt = truth.advect(_draw_targets(sc, mission.deployment, targets_mode, rng), dep.time_s,
                       mission.start_s - dep.time_s, windage=True)
    n_targets = len(tgt)
    detected_at = [None] * n_targets
    # an upper bound on any strategy: the first time a UAV flying straight from its launch
    # point at its speed could have the target inside its footprint's circumscribed circle
    reach_at = np.full(n_targets, np.nan)
    n_detections = 0
    uavs: list[SimUav] = []
    cen = m_centroid(station.field.m, g)
    for uid in mission.uavs:
        spec = sc.uav(uid)
        hx, hy = sc.frame.to_enu(spec.launch.lat, spec.launch.lon)
        head = course_to(cen[0] - hx, cen[1] - hy) if cen else 0.0   # on the ground, facing the datum
        uavs.append(SimUav(uid, hx, hy, head, spec.speed_mps, spec.altitude_m, spec.endurance_s, spec.endurance_s))
    home = {u.uav_id: sc.frame.to_enu(sc.uav(u.uav_id).launch.lat, sc.uav(u.uav_id).launch.lon) for u in uavs}
    fp_reach_m = {u.uav_id: float(np.max(np.hypot(*(np.asarray(capture_footprint(sc.camera, 0.0, 0.0, u.altitude_m,
                                                                                0.0), float).T))))
                  for u in uavs}
    images = {u.uav_id: 0 for u in uavs}
    images_failed = {u.uav_id: 0 for u in uavs}
    # the area for search/transit accounting: the 95 % area at start, grown for drift
    from scipy import ndimage
    fld = station.field
    area = ndimage.binary_dilation(probability_area(fld.m, 0.95), iterations=max(1, int(300.0 / g.cell_m)))
    # the flow and leeway inputs of the search, at their own times
    pending = _timed_inputs(sc, prep.windows, prep.flow_label, prep.winds, mission.start_s + 1e-6, mission.end_s + 1)
    duration = mission.duration_s if duration_s is None else duration_s
    n_steps = int(round(duration / dt))
    t = mission.start_s
    last_capture = {u.uav_id: -math.inf for u in uavs}
    timeline = {"t_rel_s": [0.0], "eta": [fld.eta], "detected": [0], "expected_found": [fld.eta * n_targets]}
    step_ms: list[float] = []
    tracks = {u.uav_id: [(0.0, round(u.x_m, 1), round(u.y_m, 1))] for u in uavs}
    min_sep = math.inf
    seq = 0

    def give(kind: str, t_s: float, msg) -> list[UavCommand]:
        if record is not None:
            record.append((kind, t_s, msg))
        return apply_input(station, kind, msg, t_s, leeway)

    caps: list[ImageCapture] = []
    for step in range(n_steps):
        ts0 = time.perf_counter()
        # --- what reached the GCS by t, then its control step ---------------------------
        while pending and pending[0][0] <= t + 1e-6:
            tt, kind, msg = pending.pop(0)
            give(kind, tt, msg)
        for u in uavs:
            seq += 1
            give("telemetry", t, _telemetry(sc, u, t, seq))
        for cap in caps:
            give("capture", cap.t_s, cap)
        caps = []
        cmds = {c.uav_id: c for c in give("step", t, None)}
        # --- the aircraft fly the commands ----------------------------------------------
        for u in uavs:
            if u.state == "LANDED":
                continue
            c = cmds.get(u.uav_id)
            hx, hy = home[u.uav_id]
            max_turn = math.degrees(u.speed_mps / cfg.min_turn_radius_m * dt)
            if c is None:          # no command (before the GCS knows it): hold the course
                want = u.heading_deg
            elif c.action == "land":
                u.state = "LANDED"
                continue
            elif c.action == "return":
                u.state = "RETURN"
                want = course_to(hx - u.x_m, hy - u.y_m)
            elif c.action == "hold":
                want = (u.heading_deg + max_turn) % 360
            else:
                want = c.course_deg
            turn = wrap_deg(limited_turn(u.heading_deg, want, max_turn) - u.heading_deg)
            u.x_m, u.y_m, u.heading_deg = advance_dubins(u.x_m, u.y_m, u.heading_deg, turn, u.speed_mps, dt)
            u.endurance_left_s -= dt
            j, i = g.cell_index(u.x_m, u.y_m)
            if u.state == "SEARCH" and (u.entered_area or area[j, i]):
                u.entered_area = True
                u.search_s += dt
            else:
                u.transit_s += dt
            if u.state == "RETURN" and math.hypot(hx - u.x_m, hy - u.y_m) <= cfg.home_radius_m:
                u.state = "LANDED"
        t += dt
        flying = [u for u in uavs if u.state == "SEARCH" and u.entered_area]
        for a in range(len(flying)):
            for b in range(a + 1, len(flying)):
                min_sep = min(min_sep, math.hypot(flying[a].x_m - flying[b].x_m, flying[a].y_m - flying[b].y_m))
        # --- the sea moves (truth) ---------------------------------------------------------
        tgt = truth.advect(tgt, t - dt, dt, windage=True, step_s=dt)
        open_ = np.isnan(reach_at)
        if open_.any():
            flown = t - mission.start_s
            near = np.zeros(n_targets, bool)
            for u in uavs:
                hx, hy = home[u.uav_id]
                near |= np.hypot(tgt[:, 0] - hx, tgt[:, 1] - hy) - fp_reach_m[u.uav_id] <= u.speed_mps * flown
            reach_at[open_ & near] = flown
        # --- images (the GCS gets them with the next step's inputs) ----------------------
        for u in uavs:
            if u.state == "LANDED" or t - last_capture[u.uav_id] < sc.camera.interval_s - 1e-6:
                continue
            last_capture[u.uav_id] = t
            images[u.uav_id] += 1
            p_ok = capture_success.get(u.uav_id, 1.0) if isinstance(capture_success, dict) else capture_success
            ok = p_ok >= 1.0 or rng.random() < p_ok
            lat, lon = sc.frame.to_latlon(u.x_m, u.y_m)
            cap = ImageCapture(u.uav_id, f"{u.uav_id}-{images[u.uav_id]}", images[u.uav_id], t, float(lat),
                               float(lon), u.altitude_m, np.zeros(0), u.heading_deg, bool(ok))
            caps.append(cap)
            if not ok:
                images_failed[u.uav_id] += 1
                continue
            corners = capture_footprint(sc.camera, u.x_m, u.y_m, u.altitude_m, u.heading_deg)
            poly = truth_sensor.effective_polygon(u.uav_id, corners)
            if detector is not None:
                hits = np.asarray(detector(cap, tgt), bool)
            else:
                hits = rng.random(n_targets) < truth_sensor.detection_chance(poly, tgt)
            n_detections += int(hits.sum())
            for n in np.flatnonzero(hits):
                if detected_at[n] is None:
                    detected_at[n] = t - mission.start_s
        step_ms.append((time.perf_counter() - ts0) * 1e3)
        t_rel = t - mission.start_s
        if t_rel + 1e-6 >= timeline["t_rel_s"][-1] + timeline_dt_s or step == n_steps - 1:
            for cap in caps:            # m with the images up to now, for eta
                give("capture", cap.t_s, cap)
            caps = []
            station.advance(t)
            nd = sum(d is not None for d in detected_at)
            timeline["t_rel_s"].append(round(t_rel, 3))
            timeline["eta"].append(round(station.field.eta, 5))
            timeline["detected"].append(nd)
            timeline["expected_found"].append(round(station.field.eta * n_targets, 5))
            for u in uavs:
                tracks[u.uav_id].append((round(t_rel, 1), round(u.x_m, 1), round(u.y_m, 1)))
    fld = station.field
    nd = sum(d is not None for d in detected_at)
    return {
        "seed": seed,
        "strategy": strategy,
        "targets_total": n_targets,
        "targets_detected": nd,
        "detected_fraction": nd / n_targets if n_targets else 0.0,
        "detections": n_detections,
        "first_detection_s": detected_at,
        "reachable_s": [None if math.isnan(x) else float(x) for x in reach_at],
        "eta_final": fld.eta,
        "expected_found": fld.eta * n_targets,
        "mass_out": fld.mass_out,
        "recall_modelled": station.recall,
        "detection_prob_true": p_true,
        "min_uav_separation_m": None if math.isinf(min_sep) else round(min_sep, 1),
        "uavs": [{"id": u.uav_id, "search_s": u.search_s, "transit_s": u.transit_s,
                  "final_mode": u.state.lower(), "images": images[u.uav_id], "images_failed": images_failed[u.uav_id],
                  "endurance_left_s": u.endurance_left_s, "track": tracks[u.uav_id]} for u in uavs],
        "timeline": timeline,
        "pattern_layouts": station.pattern.layouts if station.pattern is not None else 0,
        "counters": {k: v for k, v in station.counters.items() if not k.startswith("telemetry")},
        "compute_ms_per_step": {"step": {"median": float(np.median(step_ms)), "mean": float(np.mean(step_ms))}},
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
        "recall_modelled": runs[0]["recall_modelled"] if runs else None,
        "detection_prob_true": runs[0]["detection_prob_true"] if runs else None,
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
    ap.add_argument("--leeway", choices=("estimate", "none"), default="estimate",
                    help="estimate: category x the simulated weather station's wind; none: current only")
    ap.add_argument("--detection-prob", type=float, default=None,
                    help="TRUE detection probability of a target in an image (default: truth.detection_prob, "
                         "else the modelled r)")
    ap.add_argument("--recall", type=float, default=None, help="the r the GCS's sensing model assumes")
    ap.add_argument("--radius-m", type=float, default=None, help="last-known-position circle radius (m0 and targets)")
    ap.add_argument("--n-targets", type=int, default=None)
    ap.add_argument("--uavs", default=None, help="UAV ids flying, e.g. 1 or 1,2")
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
        uavs = tuple(int(x) for x in args.uavs.split(",")) if args.uavs else None
        if any(v is not None for v in (args.detection_prob, args.recall, args.radius_m, args.n_targets, uavs)):
            sc = variant(sc, radius_m=args.radius_m, n_targets=args.n_targets, uavs=uavs,
                         detection_prob=args.detection_prob, recall_override=args.recall, mission_id=args.mission)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        print(f"valun simulate: {exc}", file=sys.stderr)
        return 2
    cache = None if args.no_cache else (args.cache_dir or default_cache_dir())
    prep = prepare(sc, args.mission, args.flow, args.leeway, args.sensing, cache,
                   need_potential=args.strategy == "hedac", fit_budget_s=args.fit_budget_s)
    runs = []
    for s in seeds:
        r = run_seed(prep, args.strategy, s, args.targets, capture_success, args.timeline_dt, args.duration_s)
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
    out = summarize(args.strategy, runs, prep, {"targets": args.targets, "leeway": args.leeway,
                                                 "sensing": prep.sensing_model,
                                                 "capture_success": args.capture_success})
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

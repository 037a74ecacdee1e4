"""Mission outputs from a MissionRecord: metrics.json, report.html (self-contained, the
paper's figures for the run, truth beside the estimate), detections.geojson,
tracks.geojson, tracks.kml and the fitted flows as CF NetCDF.

Belief against truth (``belief_vs_truth``, figure ``figure_belief``): the m the GCS
believed (its FieldSnapshot at the search start and at the end) beside where the targets
really were then (the sea simulator's SeaTruth): for each true target, the smallest
probability area of the believed m that holds it (the densest cells holding that fraction
of m: 0.3 = inside the densest 30 %, 1.0 = where m saw nothing), and the distance from the
m centroid to the targets' centroid. A target outside the believed 95 % area says the
estimate (flow, leeway, D) was off there.

Pure functions of (scenario, mission, record) plus the file writers at the end.
"""
from __future__ import annotations

import base64
import html
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from services.detector.objects import LeewaySchedule, ObjectFuser, detection_id, flow_drift, fusion_config
from services.detector.recall import load_metrics, sensing_recall
from services.mission.record import MissionRecord
from shared.domain import SeaGrid
from shared.drift import gridded_velocity, rk4_step
from shared.messages import FlowField, GridSpec
from shared.scenario import MissionSpec, Scenario

MATCH_RADIUS_M = 20.0  # a detection within this distance of a true target counts for it


# ---------------------------------------------------------------------------------------
# Scoring
# ---------------------------------------------------------------------------------------

def _truth_at(record: MissionRecord, t_s: float):
    if not record.truth:
        return None
    ts = np.array([tr.t_s for tr in record.truth])
    return record.truth[int(np.argmin(np.abs(ts - t_s)))]


def score_detections(scenario: Scenario, mission: MissionSpec, record: MissionRecord,
                     match_radius_m: float = MATCH_RADIUS_M) -> dict[str, Any]:
    """Match georeferenced 'target' detections to the simulator's true target positions."""
    n_targets = scenario.deployment(mission.deployment).n_targets
    first: dict[int, float] = {}
    matched = 0
    errors = []
    for det in sorted(record.detections, key=lambda d: d.t_s):
        if det.cls != "target" or not (math.isfinite(det.lat) and math.isfinite(det.lon)):
            continue
        tr = _truth_at(record, det.t_s)
        if tr is None or len(tr.target_ids) == 0:
            continue
        x, y = scenario.frame.to_enu(det.lat, det.lon)
        d = np.hypot(tr.target_xy_m[:, 0] - x, tr.target_xy_m[:, 1] - y)
        k = int(np.argmin(d))
        if d[k] <= match_radius_m:
            matched += 1
            errors.append(float(d[k]))
            tid = int(tr.target_ids[k])
            first.setdefault(tid, det.t_s - mission.start_s)
    return {
        "targets_total": n_targets,
        "targets_detected": len(first),
        "first_detection_s": {str(k): round(v, 1) for k, v in sorted(first.items())},
        "detections_total": len(record.detections),
        "target_detections_matched": matched,
        "georef_error_m_median": float(np.median(errors)) if errors else None,
    }


_TRANSIT_STATES = {"takeoff", "transit", "return", "returning", "rtl", "landing", "land", "climb"}


TRANSIT_DISTANCE_M = 900.0  # farther than this from the centre of m, HEDAC flies straight at it


def _m_centroid_m(snap) -> tuple[float, float] | None:
    if snap is None or snap.m.sum() <= 0:
        return None
    g = grid_of(snap.grid)
    X, Y = g.meshgrid()
    w = snap.m / snap.m.sum()
    return float((X * w).sum()), float((Y * w).sum())


def uav_times(record: MissionRecord, frame=None) -> dict[str, dict[str, float]]:
    """search_s / transit_s per UAV: the GCS's own accounting when it reports one,
    else from telemetry: armed time flying GUIDED at altitude within
    TRANSIT_DISTANCE_M of the centre of m (at the search start) is search; the way out,
    the way back and take-off and landing are transit."""
    gcs = record.statuses.get("gcs")
    if gcs is not None and isinstance(gcs.detail.get("uavs"), dict):
        out = {}
        for uid, d in gcs.detail["uavs"].items():
            if isinstance(d, dict) and "search_s" in d:
                out[str(uid)] = {"search_s": float(d.get("search_s", 0.0)), "transit_s": float(d.get("transit_s", 0.0))}
        if out:
            return out
    centre = _m_centroid_m(record.snapshot_at_search_start or record.last_snapshot)
    out = {}
    for uid, tel in record.telemetry.items():
        search = transit = 0.0
        for a, b in zip(tel, tel[1:]):
            dt = max(0.0, min(b.t_s - a.t_s, 30.0))
            if not a.armed:
                continue
            returning = a.mode in ("RTL", "LAND") or a.state.lower() in _TRANSIT_STATES
            far = False
            if centre is not None and frame is not None:
                x, y = frame.to_enu(a.lat, a.lon)
                far = math.hypot(x - centre[0], y - centre[1]) > TRANSIT_DISTANCE_M
            if a.mode == "GUIDED" and a.alt_m > 50 and not returning and not far:
                search += dt
            else:
                transit += dt
        out[str(uid)] = {"search_s": round(search, 1), "transit_s": round(transit, 1)}
    return out


def flow_windows(record: MissionRecord) -> list[dict[str, Any]]:
    def num(v):
        return None if v is None or not math.isfinite(v) else round(float(v), 5)
    return [{"window": f.window, "t_valid_s": f.t_valid_s, "status": f.status, "E_d_mps": num(f.E_d_mps),
             "validation_error_mps": num(f.validation_error_mps), "S_m": num(f.S_m),
             "S_validation_m": num(f.S_validation_m), "D_m2s": num(f.D_m2s),
             "D_growth_exponent": num(f.D_growth_exponent), "S_lag_s": num(f.S_lag_s), "S_lag_rms_m": num(f.S_lag_rms_m),
             "D_sequence_exponent": num(f.D_sequence_exponent), "S_sequence_rms_m": num(f.S_sequence_rms_m),
             "fit_wall_s": num(f.wall_s),
             "evaluations": f.evaluations, "n_fit": f.n_fit, "n_validation": f.n_validation}
            for f in record.flows]


def mission_metrics(scenario: Scenario, mission: MissionSpec, record: MissionRecord,
                    extra: dict[str, Any] | None = None) -> dict[str, Any]:
    m = {"scenario": scenario.name, "mission": mission.id}
    m.update(score_detections(scenario, mission, record))
    snap = record.last_snapshot
    m["eta_final"] = None if snap is None else round(float(snap.eta), 5)
    m["expected_found_final"] = None if snap is None else round(float(snap.expected_found), 4)
    m["uavs"] = uav_times(record, scenario.frame)
    m["search_s"] = {k: v["search_s"] for k, v in m["uavs"].items()}
    m["transit_s"] = {k: v["transit_s"] for k, v in m["uavs"].items()}
    m["flow_windows"] = flow_windows(record)
    caps = list(record.captures.values())
    m["captures"] = {"total": len(caps), "successful": sum(c.success for c in caps),
                     "late": sum(c.late for c in caps)}
    m["message_counts"] = dict(record.message_counts)
    m["belief_vs_truth"] = {}
    for name, snap in (("search_start", record.snapshot_at_search_start), ("end", record.last_snapshot)):
        tr = _truth_at(record, snap.t_s) if snap is not None else None
        if tr is not None and len(tr.target_ids):
            m["belief_vs_truth"][name] = belief_vs_truth(snap, np.asarray(tr.target_xy_m, float))
    if extra:
        m.update(extra)
    return m


def area_fraction_at(m: np.ndarray, j: np.ndarray, i: np.ndarray) -> np.ndarray:
    """For cells (j, i): the smallest probability area of m holding each, as the fraction
    of m's mass in cells at least as dense (1.0 for a cell m gives nothing)."""
    flat = np.asarray(m, float).ravel()
    tot = float(flat.sum())
    out = np.ones(len(j))
    if tot <= 0:
        return out
    order = np.sort(flat)[::-1]
    csum = np.cumsum(order) / tot
    for n, (jj, ii) in enumerate(zip(j, i)):
        v = float(m[jj, ii])
        if v > 0:
            k = int(np.searchsorted(-order, -v, side="right")) - 1   # last cell as dense as this one
            out[n] = float(csum[max(k, 0)])
    return out


def belief_vs_truth(snap, targets_xy_m: np.ndarray) -> dict[str, Any]:
    """How the believed m (a FieldSnapshot) sat on the true targets (ENU m [k, 2])."""
    g = grid_of(snap.grid)
    xy = np.atleast_2d(targets_xy_m)
    i = np.clip(np.floor((xy[:, 0] - g.x0_m) / g.cell_m).astype(int), 0, g.nx - 1)
    j = np.clip(np.floor((xy[:, 1] - g.y0_m) / g.cell_m).astype(int), 0, g.ny - 1)
    frac = area_fraction_at(snap.m, j, i)
    c = _m_centroid_m(snap)
    dist = None if c is None else float(np.hypot(*(xy.mean(axis=0) - np.asarray(c))))
    return {"t_s": float(snap.t_s), "target_area_fraction": [round(float(f), 4) for f in frac],
            "inside_50pct_area": int((frac <= 0.5).sum()), "inside_95pct_area": int((frac <= 0.95).sum()),
            "targets": int(len(frac)), "m_centroid_to_targets_centroid_m": None if dist is None else round(dist, 1)}


def figure_belief(scenario: Scenario, mission: MissionSpec, record: MissionRecord, snap, title: str) -> str:
    """The believed m (50 % and 95 % probability areas) beside the true targets then."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    g = grid_of(snap.grid)
    tr = _truth_at(record, snap.t_s)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2))
    x0, x1, y0, y1 = g.extent_m
    dens = snap.m / g.cell_area_m2
    frac_map = np.ones(snap.m.shape)
    flat = np.asarray(snap.m, float).ravel()
    if flat.sum() > 0:
        order = np.argsort(flat)[::-1]
        cum = np.cumsum(flat[order]) / flat.sum()
        frac_map.ravel()[order] = cum
        frac_map[snap.m <= 0] = 1.0
    xy = None if tr is None else np.asarray(tr.target_xy_m, float)
    for ax, panel in zip(axes, ("believed m", "believed probability areas and the true targets")):
        if panel == "believed m":
            mm = np.ma.masked_less_equal(dens, 1e-3 * float(dens.max()) if dens.size and dens.max() > 0 else 0.0)
            ax.imshow(mm, origin="lower", extent=(x0 / 1000, x1 / 1000, y0 / 1000, y1 / 1000), cmap="magma_r",
                      interpolation="nearest", zorder=2)
        else:
            X = (g.x0_m + (np.arange(g.nx) + 0.5) * g.cell_m) / 1000
            Y = (g.y0_m + (np.arange(g.ny) + 0.5) * g.cell_m) / 1000
            ax.contourf(X, Y, frac_map, levels=[0, 0.5, 0.95, 1.0], colors=["#d95f02", "#fdb863", "none"], zorder=2)
            ax.contour(X, Y, frac_map, levels=[0.5, 0.95], colors=["#b35806", "#e08214"], linewidths=0.8, zorder=3)
        _base_map(scenario, ax)
        if xy is not None and len(xy):
            ax.plot(xy[:, 0] / 1000, xy[:, 1] / 1000, "s", color="yellow", mec="k", ms=6, zorder=9,
                    label="true targets")
        pts = xy if xy is not None and len(xy) else None
        c = _m_centroid_m(snap)
        if c is not None:
            ax.plot(c[0] / 1000, c[1] / 1000, "+", color="blue", ms=12, mew=2, zorder=9, label="m centroid")
            allp = np.vstack([pts, [c]]) if pts is not None else np.array([c])
            mid = allp.mean(axis=0)
            half = max(1200.0, float(np.abs(allp - mid).max()) * 1.4)
            ax.set_xlim((mid[0] - half) / 1000, (mid[0] + half) / 1000)
            ax.set_ylim((mid[1] - half) / 1000, (mid[1] + half) / 1000)
        ax.set_title(panel, fontsize=9)
        ax.legend(loc="lower left", fontsize=8)
    fig.suptitle(f"{title} {scenario.unix_to_clock(snap.t_s)}: the GCS's belief against the truth (orange: the "
                 f"densest 50 %, light: 95 % of m)", fontsize=9)
    return _fig_png(fig)


# ---------------------------------------------------------------------------------------
# Estimated target paths: Lagrangian advection through the fitted flows
# ---------------------------------------------------------------------------------------

def grid_of(spec: GridSpec) -> SeaGrid:
    return SeaGrid(spec.x0_m, spec.y0_m, spec.cell_m, spec.nx, spec.ny, np.ones((spec.ny, spec.nx), bool))


def estimated_paths(scenario: Scenario, flows: list[FlowField], start_xy_m: np.ndarray, t0_s: float,
                    t1_s: float, dt_s: float = 30.0) -> np.ndarray:
    """[steps, n, 2] ENU positions of particles advected (RK4) through the piecewise-steady
    fitted flows (each valid from its t_valid_s) from t0 to t1."""
    ok = sorted((f for f in flows if f.status == "ok"), key=lambda f: f.t_valid_s)
    xy = np.array(start_xy_m, dtype=float)
    out = [xy.copy()]
    if not ok:
        return np.array(out)
    velocity = [gridded_velocity(grid_of(f.grid), f.u_mps, f.v_mps) for f in ok]
    times = np.array([f.t_valid_s for f in ok])

    t = t0_s
    while t < t1_s - 1e-6:
        # each step stays inside one steady window (steps end at the next field's start)
        k = max(0, int(np.searchsorted(times, t, side="right")) - 1)
        h = min(dt_s, t1_s - t)
        if k + 1 < len(times) and times[k + 1] > t:
            h = min(h, times[k + 1] - t)
        xy = rk4_step(velocity[k], xy, h)
        t += h
        out.append(xy.copy())
    return np.array(out)


# ---------------------------------------------------------------------------------------
# Figures (matplotlib, embedded as PNG)
# ---------------------------------------------------------------------------------------

def _fig_png(fig) -> str:
    import matplotlib.pyplot as plt
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _base_map(scenario: Scenario, ax) -> None:
    from shapely.geometry import MultiPolygon, Polygon
    land = scenario.domain.land_m
    polys = land.geoms if isinstance(land, MultiPolygon) else [land] if isinstance(land, Polygon) else getattr(land, "geoms", [])
    for p in polys:
        x, y = p.exterior.xy
        ax.fill(np.array(x) / 1000, np.array(y) / 1000, color="#d9c9a3", ec="#7a6a4a", lw=0.5, zorder=3)
    x0, x1, y0, y1 = scenario.grid.extent_m
    ax.set_xlim(x0 / 1000, x1 / 1000)
    ax.set_ylim(y0 / 1000, y1 / 1000)
    ax.set_aspect("equal")
    ax.set_xlabel("east (km)")
    ax.set_ylabel("north (km)")


def _deployment_circle(scenario: Scenario, mission: MissionSpec, ax) -> None:
    import matplotlib.patches as mp
    d = scenario.deployment(mission.deployment)
    cx, cy = scenario.frame.to_enu(d.center.lat, d.center.lon)
    ax.add_patch(mp.Circle((cx / 1000, cy / 1000), d.radius_m / 1000, fill=False, ls="--", ec="k", lw=1, zorder=5))


def _drifter_tracks(scenario: Scenario, record: MissionRecord, ax, t_max: float | None = None) -> None:
    by_id: dict[int, list] = {}
    for f in record.fixes:
        if t_max is None or f.t_s <= t_max:
            by_id.setdefault(f.drifter_id, []).append((f.t_s, f.x_m, f.y_m, f.role))
    for tr in by_id.values():
        tr.sort()
        a = np.array([(x, y) for _, x, y, _ in tr])
        color = "tab:blue" if tr[-1][3] == "fit" else "tab:cyan"
        ax.plot(a[:, 0] / 1000, a[:, 1] / 1000, "-", color=color, lw=1, zorder=6)
        ax.plot(a[-1, 0] / 1000, a[-1, 1] / 1000, "o", color=color, ms=4, zorder=7)


def figure_flow(scenario: Scenario, record: MissionRecord, flow: FlowField) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 7))
    g = grid_of(flow.grid)
    X, Y = g.meshgrid()
    step = max(1, int(round(250.0 / g.cell_m)))
    sl = (slice(step // 2, None, step), slice(step // 2, None, step))
    speed = np.hypot(flow.u_mps, flow.v_mps)
    q = ax.quiver(X[sl] / 1000, Y[sl] / 1000, flow.u_mps[sl], flow.v_mps[sl], speed[sl], cmap="viridis",
                  scale=3.0, width=0.003, zorder=4)
    fig.colorbar(q, ax=ax, shrink=0.7, label="fitted speed (m/s)")
    _base_map(scenario, ax)
    # measured vs fitted at the drifters: latest fix per drifter before the field's time
    latest: dict[int, Any] = {}
    for f in record.fixes:
        if f.t_s <= flow.t_valid_s + 1 and math.isfinite(f.ve_mps):
            latest[f.drifter_id] = f
    if latest:
        xs = np.array([f.x_m for f in latest.values()])
        ys = np.array([f.y_m for f in latest.values()])
        ve = np.array([f.ve_mps for f in latest.values()])
        vn = np.array([f.vn_mps for f in latest.values()])
        ax.quiver(xs / 1000, ys / 1000, ve, vn, color="red", scale=3.0, width=0.005, zorder=8, label="measured")
        ax.quiver(xs / 1000, ys / 1000, g.bilinear(flow.u_mps, xs, ys), g.bilinear(flow.v_mps, xs, ys),
                  color="blue", scale=3.0, width=0.005, zorder=8, label="fitted")
        ax.legend(loc="lower left")
    ax.set_title(f"fitted flow {scenario.unix_to_clock(flow.t_valid_s)}  E_d={flow.E_d_mps:.3f} m/s  "
                 f"S={flow.S_m:.0f} m  D={flow.D_m2s:.2f} m²/s", fontsize=9)
    return _fig_png(fig)


def figure_m(scenario: Scenario, mission: MissionSpec, record: MissionRecord, snap, title: str,
             est_paths: np.ndarray | None, true_paths: np.ndarray | None, with_uavs: bool) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 7))
    g = grid_of(snap.grid)
    x0, x1, y0, y1 = g.extent_m
    dens = snap.m / g.cell_area_m2
    # below a thousandth of the peak is numerical dust of the active window, not belief
    m = np.ma.masked_less_equal(dens, 1e-3 * float(dens.max()) if dens.size and dens.max() > 0 else 0.0)
    im = ax.imshow(m, origin="lower", extent=(x0 / 1000, x1 / 1000, y0 / 1000, y1 / 1000), cmap="magma_r",
                   zorder=2, interpolation="nearest")
    fig.colorbar(im, ax=ax, shrink=0.7, label="m (probability / m²)")
    _base_map(scenario, ax)
    _deployment_circle(scenario, mission, ax)
    _drifter_tracks(scenario, record, ax, t_max=snap.t_s)
    if est_paths is not None and len(est_paths):
        for k in range(est_paths.shape[1]):
            ax.plot(est_paths[:, k, 0] / 1000, est_paths[:, k, 1] / 1000, "--", color="gold", lw=1.2, zorder=8)
    if true_paths is not None and len(true_paths):
        for k in range(true_paths.shape[1]):
            ax.plot(true_paths[:, k, 0] / 1000, true_paths[:, k, 1] / 1000, "-", color="k", lw=0.8, zorder=8)
        ax.plot(true_paths[-1, :, 0] / 1000, true_paths[-1, :, 1] / 1000, "s", color="yellow", mec="k", ms=6, zorder=9)
    if with_uavs:
        for uid, tel in record.telemetry.items():
            if not tel:
                continue
            xy = np.array([scenario.frame.to_enu(t.lat, t.lon) for t in tel if t.t_s <= snap.t_s + 1])
            if len(xy):
                ax.plot(xy[:, 0] / 1000, xy[:, 1] / 1000, "-", lw=0.8, zorder=7, label=f"UAV {uid}")
        dets = [d for d in record.detections if d.cls == "target" and math.isfinite(d.lat) and d.t_s <= snap.t_s + 1]
        if dets:
            dxy = np.array([scenario.frame.to_enu(d.lat, d.lon) for d in dets])
            ax.plot(dxy[:, 0] / 1000, dxy[:, 1] / 1000, "x", color="red", ms=5, mew=1.5, zorder=10,
                    label="target detections")
        ax.legend(loc="lower left", fontsize=8)
    ax.set_title(f"{title} {scenario.unix_to_clock(snap.t_s)}  eta={max(snap.eta, 0.0):.3f}", fontsize=9)
    return _fig_png(fig)


def figure_zoom(scenario: Scenario, mission: MissionSpec, record: MissionRecord, true_paths) -> str:
    """UAV tracks, detections and true target positions around the search area."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 7))
    _base_map(scenario, ax)
    _deployment_circle(scenario, mission, ax)
    pts = []
    for uid, tel in record.telemetry.items():
        xy = np.array([scenario.frame.to_enu(t.lat, t.lon) for t in tel if t.t_s >= mission.start_s])
        if len(xy):
            ax.plot(xy[:, 0] / 1000, xy[:, 1] / 1000, "-", lw=0.8, label=f"UAV {uid} track")
            pts.append(xy)
    if true_paths is not None and len(true_paths):
        for k in range(true_paths.shape[1]):
            ax.plot(true_paths[:, k, 0] / 1000, true_paths[:, k, 1] / 1000, "-", color="k", lw=1)
        ax.plot(true_paths[-1, :, 0] / 1000, true_paths[-1, :, 1] / 1000, "s", color="yellow", mec="k", ms=7,
                label="true targets (end)")
        pts.append(true_paths.reshape(-1, 2))
    dets = [d for d in record.detections if math.isfinite(d.lat)]
    for cls, mk, col in (("target", "x", "red"), ("drifter", "+", "blue"), ("boat", "^", "green")):
        sel = [d for d in dets if d.cls == cls]
        if sel:
            dxy = np.array([scenario.frame.to_enu(d.lat, d.lon) for d in sel])
            ax.plot(dxy[:, 0] / 1000, dxy[:, 1] / 1000, mk, color=col, ms=8, mew=2, label=f"detected {cls}")
    if pts:
        allp = np.concatenate(pts)
        c = np.median(allp, axis=0)
        half = max(600.0, float(np.percentile(np.abs(allp - c), 95)) * 1.2)
        ax.set_xlim((c[0] - half) / 1000, (c[0] + half) / 1000)
        ax.set_ylim((c[1] - half) / 1000, (c[1] + half) / 1000)
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title("UAV tracks, detections and true target positions", fontsize=9)
    return _fig_png(fig)


def figure_eta(scenario: Scenario, mission: MissionSpec, record: MissionRecord, score: dict) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 3.5))
    if record.eta_series:
        a = np.array(sorted(record.eta_series))
        sel = a[:, 0] >= mission.start_s - 60
        a = a[sel] if sel.any() else a
        ax.plot((a[:, 0] - mission.start_s) / 60, a[:, 1], label="eta (survey accomplishment)")
    n = score["targets_total"]
    firsts = sorted(score["first_detection_s"].values())
    if firsts:
        ax.step([0] + [f / 60 for f in firsts] + [mission.duration_s / 60],
                [0] + [(i + 1) / n for i in range(len(firsts))] + [len(firsts) / n],
                where="post", label="fraction of targets detected")
    dets = sorted(d.t_s for d in record.detections if d.cls == "target")
    if dets:
        ax2 = ax.twinx()
        ax2.plot([(t - mission.start_s) / 60 for t in dets], np.arange(1, len(dets) + 1), ":", color="gray")
        ax2.set_ylabel("target detections (count)")
    ax.set_xlabel("minutes since search start")
    ax.set_ylim(0, 1.02)
    ax.legend(loc="upper left", fontsize=8)
    return _fig_png(fig)


def true_target_paths(record: MissionRecord, t0: float | None = None, t1: float | None = None):
    trs = [tr for tr in record.truth if len(tr.target_ids) and (t0 is None or tr.t_s >= t0)
           and (t1 is None or tr.t_s <= t1)]
    if not trs:
        return None
    n = min(len(tr.target_ids) for tr in trs)
    return np.array([tr.target_xy_m[:n] for tr in trs])


def build_html(scenario: Scenario, mission: MissionSpec, record: MissionRecord, metrics: dict) -> str:
    figs: list[tuple[str, str]] = []
    ok_flows = [f for f in record.flows if f.status == "ok"]
    if ok_flows:
        during = [f for f in ok_flows if f.t_valid_s <= mission.start_s + 60] or ok_flows
        figs.append(("Fitted surrogate flow at the search start, measured (red) and fitted (blue) drifter velocities",
                     figure_flow(scenario, record, during[-1])))
    dep = scenario.deployment(mission.deployment)
    est = None
    if ok_flows:
        est_full = estimated_paths(scenario, record.flows, scenario.target_positions_m(mission.deployment),
                                   dep.time_s, mission.end_s)
        est = est_full
    truth_all = true_target_paths(record)
    start_snap = record.snapshot_at_search_start or record.first_snapshot
    if start_snap is not None:
        est_s = None if est is None else est[: max(1, int((start_snap.t_s - dep.time_s) / 30.0) + 1)]
        tr_s = true_target_paths(record, t1=start_snap.t_s)
        figs.append(("Undetected-target probability m at the start of the search: deployment circle (dashed), drifter "
                     "tracks (blue; validation cyan), estimated target paths from the fitted flow (gold dashed), true "
                     "target paths (black) and positions (yellow squares)",
                     figure_m(scenario, mission, record, start_snap, "m at search start", est_s, tr_s, False)))
    if record.last_snapshot is not None:
        figs.append(("m at the end of the search with UAV tracks and target detections (red crosses)",
                     figure_m(scenario, mission, record, record.last_snapshot, "m at end", est, truth_all, True)))
    for snap, when in ((start_snap, "at the search start"), (record.last_snapshot, "at the end")):
        if snap is not None and _truth_at(record, snap.t_s) is not None:
            figs.append((f"Belief against truth {when}: the m the GCS believed (left) and its 50 % / 95 % probability "
                         "areas with the true target positions then (right); a target outside the 95 % area means the "
                         "flow, leeway or diffusion the GCS assumed was off",
                         figure_belief(scenario, mission, record, snap, f"m {when}")))
    figs.append(("UAV tracks, detections against the true target positions",
                 figure_zoom(scenario, mission, record, true_target_paths(record, t0=mission.start_s))))
    figs.append(("Survey accomplishment eta(t) and detections over time", figure_eta(scenario, mission, record, metrics)))

    rows = "".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(json.dumps(v))}</td></tr>"
                   for k, v in metrics.items() if k not in ("flow_windows", "message_counts", "uavs"))
    fw = "".join("<tr>" + "".join(f"<td>{html.escape(str(w.get(c)))}</td>" for c in
                                  ("window", "status", "E_d_mps", "validation_error_mps", "S_m", "D_m2s",
                                   "D_growth_exponent", "D_sequence_exponent", "fit_wall_s"))
                 + "</tr>" for w in metrics.get("flow_windows", []))
    body = "".join(f"<figure><img src='data:image/png;base64,{b64}'/><figcaption>{html.escape(cap)}</figcaption></figure>"
                   for cap, b64 in figs)
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>Valun mission report</title>
<style>body{{font-family:sans-serif;max-width:1000px;margin:auto;padding:1em}} img{{max-width:100%}}
table{{border-collapse:collapse}} td,th{{border:1px solid #ccc;padding:2px 6px;font-size:13px}}
figure{{margin:1.5em 0}} figcaption{{font-size:13px;color:#333}}</style></head><body>
<h1>Valun search report: {html.escape(scenario.name)} mission {mission.id}</h1>
<p>Search {scenario.unix_to_clock(mission.start_s)}–{scenario.unix_to_clock(mission.end_s)} local,
deployment {html.escape(mission.deployment)} at {scenario.unix_to_clock(dep.time_s)}. Truth comes from the sea simulator;
the estimate is what the system computed from the drifters, captures and detections.</p>
<h2>Metrics</h2><table>{rows}</table>
<h2>Flow windows</h2><table><tr><th>window</th><th>status</th><th>E_d (m/s)</th><th>validation (m/s)</th>
<th>S (m)</th><th>D (m²/s)</th><th>D growth exponent</th><th>D sequence exponent</th><th>fit wall (s)</th></tr>{fw}</table>
{body}
</body></html>"""


# ---------------------------------------------------------------------------------------
# GIS exports
# ---------------------------------------------------------------------------------------

def fuse_objects(scenario: Scenario, record: MissionRecord, recall: float | None = None):
    """The mission's detections fused into objects (services/detector/objects.py), every
    successful image's footprint counted as a chance to see them, carried by the flow in
    force at each time (the fits the GCS had); the boards also with the leeway the GCS
    believed (its status: from the wind estimate, not the simulator's wind); scored with
    the detector's measured recall and score likelihoods (its metrics.json)."""
    cfg = fusion_config(load_metrics(scenario), float(recall) if recall else None)
    lw = LeewaySchedule()
    for t, e, n in sorted(record.gcs_leeways):
        lw = lw.with_entry(t, e, n)
    fuser = ObjectFuser(cfg, drift=flow_drift(record.flows), leeway=lw)
    fr = scenario.frame
    for c in record.captures.values():
        fp = np.asarray(c.footprint_latlon, float)
        if c.success and fp.shape == (4, 2):
            xs, ys = fr.to_enu(fp[:, 0], fp[:, 1])
            fuser.add_capture(c.capture_id, c.t_s, np.stack([xs, ys], axis=1))
    for d in sorted(record.detections, key=lambda d: (d.t_s, d.capture_id)):
        if math.isfinite(d.lat) and math.isfinite(d.lon):
            x, y = fr.to_enu(d.lat, d.lon)
            fuser.add_detection(detection_id(d.capture_id, d.cls, d.box_px), d.capture_id, d.uav_id, d.t_s, d.cls,
                                float(d.score), float(x), float(y), np.asarray(d.box_px, float).ravel()[:4])
    return fuser


def score_objects(scenario: Scenario, mission: MissionSpec, record: MissionRecord, fuser,
                  match_radius_m: float = MATCH_RADIUS_M) -> dict[str, Any]:
    """Per-image and per-object figures side by side (simulation: scored against the truth).

    A target-class detection or object is true when a true target was within
    ``match_radius_m`` of it at its time; every other target-class one is a false alarm."""
    n_images = sum(1 for c in record.captures.values() if c.success)
    per_image_true = per_image_false = 0
    for d in record.detections:
        if d.cls != "target" or not math.isfinite(d.lat):
            continue
        tr = _truth_at(record, d.t_s)
        x, y = scenario.frame.to_enu(d.lat, d.lon)
        hit = tr is not None and len(tr.target_ids) and np.hypot(*(tr.target_xy_m - [x, y]).T).min() <= match_radius_m
        per_image_true += bool(hit)
        per_image_false += not hit
    found: set[int] = set()
    true_obj = false_obj = false_suspicious = 0
    for o in fuser.scored():
        if o.cls != "target":
            continue
        tr = _truth_at(record, o.t_s)
        hit = None
        if tr is not None and len(tr.target_ids):
            d = np.hypot(tr.target_xy_m[:, 0] - o.x_m, tr.target_xy_m[:, 1] - o.y_m)
            if d.min() <= match_radius_m:
                hit = int(tr.target_ids[int(np.argmin(d))])
        if hit is None:
            false_obj += 1
            false_suspicious += o.state == "suspicious"
        else:
            true_obj += 1
            found.add(hit)
    n_targets = scenario.deployment(mission.deployment).n_targets
    per100 = (lambda n: round(100.0 * n / n_images, 2)) if n_images else (lambda n: None)
    return {
        "images": n_images,
        "per_image": {"target_detections": per_image_true + per_image_false, "true": per_image_true,
                      "false": per_image_false, "false_per_100_images": per100(per_image_false),
                      "precision": round(per_image_true / max(per_image_true + per_image_false, 1), 3)},
        "per_object": {"target_objects": true_obj + false_obj, "true": true_obj, "false": false_obj,
                       "false_not_suspicious": false_obj - false_suspicious,
                       "false_per_100_images": per100(false_obj),
                       "false_not_suspicious_per_100_images": per100(false_obj - false_suspicious),
                       "precision": round(true_obj / max(true_obj + false_obj, 1), 3),
                       "targets_found": len(found), "targets_total": n_targets},
    }


def detections_geojson(record: MissionRecord, scenario: Scenario | None = None, fuser=None) -> dict:
    """One feature per fused object (its fused position) with its views; without a fuser,
    one per raw detection."""
    feats = []
    if fuser is not None and scenario is not None:
        dets = {detection_id(d.capture_id, d.cls, d.box_px): d for d in record.detections}
        for o in fuser.scored():
            lat, lon = scenario.frame.to_latlon(o.x_m, o.y_m)
            views = [{"capture_id": v.capture_id, "uav": v.uav_id, "t_s": v.t_s, "score": round(v.score, 4),
                      "image": dets[v.det_id].image if v.det_id in dets else ""} for v in o.views]
            feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [float(lon), float(lat)]},
                          "properties": {"object_id": o.object_id, "class": o.cls, "state": o.state,
                                         "p_real": round(o.p_real, 4), "seen": o.seen, "covering": o.covering,
                                         "score": round(o.best.score, 4), "best_capture_id": o.best.capture_id,
                                         "t_s": o.t_s, "views": views}})
        return {"type": "FeatureCollection", "features": feats}
    for d in record.detections:
        if not (math.isfinite(d.lat) and math.isfinite(d.lon)):
            continue
        feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [d.lon, d.lat]},
                      "properties": {"class": d.cls, "score": round(float(d.score), 4), "uav": d.uav_id,
                                     "capture_id": d.capture_id, "t_s": d.t_s, "image": d.image}})
    return {"type": "FeatureCollection", "features": feats}


def tracks_geojson(scenario: Scenario, record: MissionRecord) -> dict:
    feats = []
    for uid, tel in record.telemetry.items():
        if len(tel) >= 2:
            feats.append({"type": "Feature", "geometry": {"type": "LineString",
                                                          "coordinates": [[t.lon, t.lat] for t in tel]},
                          "properties": {"kind": "uav", "id": uid, "t0_s": tel[0].t_s, "t1_s": tel[-1].t_s}})
    by_id: dict[int, list] = {}
    for f in record.fixes:
        by_id.setdefault(f.drifter_id, []).append(f)
    for did, fs in by_id.items():
        fs.sort(key=lambda f: f.t_s)
        if len(fs) >= 2:
            feats.append({"type": "Feature", "geometry": {"type": "LineString",
                                                          "coordinates": [[f.lon, f.lat] for f in fs]},
                          "properties": {"kind": "drifter", "id": did, "role": fs[-1].role}})
    tp = true_target_paths(record)
    if tp is not None:
        for k in range(tp.shape[1]):
            lat, lon = scenario.frame.to_latlon(tp[:, k, 0], tp[:, k, 1])
            feats.append({"type": "Feature", "geometry": {"type": "LineString",
                                                          "coordinates": np.stack([lon, lat], 1).round(7).tolist()},
                          "properties": {"kind": "true_target", "id": k}})
    return {"type": "FeatureCollection", "features": feats}


def kml(detections: dict, tracks: dict, name: str) -> str:
    def coords(c):
        return " ".join(f"{lon:.7f},{lat:.7f},0" for lon, lat in c)
    pm = []
    for f in tracks["features"]:
        p = f["properties"]
        pm.append(f"<Placemark><name>{html.escape(p['kind'])} {p['id']}</name><styleUrl>#{p['kind']}</styleUrl>"
                  f"<LineString><tessellate>1</tessellate><coordinates>{coords(f['geometry']['coordinates'])}"
                  "</coordinates></LineString></Placemark>")
    for f in detections["features"]:
        p = f["properties"]
        lon, lat = f["geometry"]["coordinates"]
        label = f"{p['class']} {p['state']}" if "state" in p else p["class"]
        pm.append(f"<Placemark><name>{html.escape(label)} {p['score']:.2f}</name>"
                  f"<Point><coordinates>{lon:.7f},{lat:.7f},0</coordinates></Point></Placemark>")
    styles = ("<Style id='uav'><LineStyle><color>ff0000ff</color><width>2</width></LineStyle></Style>"
              "<Style id='drifter'><LineStyle><color>ffff0000</color><width>2</width></LineStyle></Style>"
              "<Style id='true_target'><LineStyle><color>ff00ffff</color><width>2</width></LineStyle></Style>")
    return ("<?xml version='1.0' encoding='UTF-8'?><kml xmlns='http://www.opengis.net/kml/2.2'><Document>"
            f"<name>{html.escape(name)}</name>{styles}{''.join(pm)}</Document></kml>")


def write_outputs(out_dir: Path, scenario: Scenario, mission: MissionSpec, record: MissionRecord,
                  extra_metrics: dict | None = None) -> dict:
    """Write every mission output into ``out_dir``; returns the metrics."""
    from services.flow_fit.cf import write_flows_netcdf

    out_dir.mkdir(parents=True, exist_ok=True)
    metrics = mission_metrics(scenario, mission, record, extra_metrics)
    fuser = fuse_objects(scenario, record, sensing_recall(scenario).r)
    metrics["detections"] = score_objects(scenario, mission, record, fuser)
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    dets = detections_geojson(record, scenario, fuser)
    tracks = tracks_geojson(scenario, record)
    (out_dir / "detections.geojson").write_text(json.dumps(dets))
    (out_dir / "tracks.geojson").write_text(json.dumps(tracks))
    (out_dir / "tracks.kml").write_text(kml(dets, tracks, f"Valun {scenario.name} mission {mission.id}"))
    ok = [f for f in record.flows if f.status == "ok"]
    if ok:
        write_flows_netcdf(out_dir / "flows.nc", scenario, ok)
    (out_dir / "report.html").write_text(build_html(scenario, mission, record, metrics))
    return metrics

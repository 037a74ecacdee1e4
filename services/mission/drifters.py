"""The drifter pipeline's outputs of a run (``valun demo --drifters-only``), from the one
mission recorder (services.mission.record.MissionRecord):

- ``fixes.csv`` (``time,id,lat,lon,ve,vn,role``, the format ``valun flowfit --drifters``
  reads) and ``fixes.geojson``;
- ``drifters.png``: the tracks on the real coastline;
- ``truth.csv`` and the fix error against the simulator's truth;
- ``status.json`` (the last status of every service instance).
"""
from __future__ import annotations

import bisect
import csv
import json
import math
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from services.mission import fixes as fixes_io
from services.mission.record import MissionRecord
from shared.messages import DrifterFix, DrifterRole, SeaTruth, to_jsonable
from shared.scenario import Scenario


def fixes_in_window(fixes: list[DrifterFix], t_start_s: float, t_end_s: float) -> list[DrifterFix]:
    """Fixes inside the run's mission-time window, each (drifter, time) once (a late
    joiner's latest-value reply may repeat the last fix), in time order."""
    seen, out = set(), []
    for f in fixes:
        k = (f.drifter_id, f.t_s)
        if t_start_s <= f.t_s <= t_end_s and k not in seen:
            seen.add(k)
            out.append(f)
    return sorted(out, key=lambda f: (f.t_s, f.drifter_id))


def truth_tracks(samples: list[SeaTruth]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """drifter id -> (t_s [n], xy_m [n, 2]) in time order."""
    by_id: dict[int, list[tuple[float, float, float]]] = defaultdict(list)
    for s in sorted(samples, key=lambda s: s.t_s):
        for did, (x, y) in zip(s.drifter_ids.tolist(), s.drifter_xy_m.tolist()):
            by_id[int(did)].append((s.t_s, x, y))
    return {d: (np.array([r[0] for r in rows]), np.array([r[1:] for r in rows])) for d, rows in by_id.items()}


def write_outputs(run_dir: Path, scenario: Scenario, record: MissionRecord, t_start_s: float,
                  t_end_s: float) -> dict[str, Any]:
    """Write the drifter outputs into ``run_dir``; returns the summary entries (with
    ``outputs``, the files written)."""
    fixes = fixes_in_window(record.fixes, t_start_s, t_end_s)
    n = fixes_io.write_csv(run_dir / "fixes.csv", fixes)
    fixes_io.write_geojson(run_dir / "fixes.geojson", fixes)
    per = Counter(f.drifter_id for f in fixes)
    dep = scenario.drifters_at(t_start_s)
    interval_s = float(scenario.ais.interval_s)
    expected = len(dep.drifters) * int((t_end_s - t_start_s) // interval_s) if dep else 0
    out: dict[str, Any] = {"fixes": n, "fixes_expected": expected, "drifters_heard": len(per),
                           "fixes_per_drifter": dict(sorted(per.items())), "truth_samples": len(record.truth)}

    tracks = truth_tracks(record.truth)
    with open(run_dir / "truth.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["time", "id", "x_m", "y_m", "lat", "lon"])
        for did, (t, xy) in sorted(tracks.items()):
            lat, lon = scenario.frame.to_latlon(xy[:, 0], xy[:, 1])
            for k in range(len(t)):
                w.writerow([f"{t[k]:.3f}", did, f"{xy[k, 0]:.2f}", f"{xy[k, 1]:.2f}", f"{lat[k]:.7f}", f"{lon[k]:.7f}"])
    errors = fix_errors_m(fixes, tracks)
    if errors.size:
        out["fix_error_m"] = {"median": float(np.median(errors)), "p95": float(np.percentile(errors, 95)),
                              "max": float(errors.max()), "n": int(errors.size),
                              "gps_noise_m": float(scenario.truth.gps_noise_m)}

    doc = {k: to_jsonable(v) for k, v in sorted(record.status_by_instance.items())}
    (run_dir / "status.json").write_text(json.dumps(doc, indent=1, default=str))
    gw = next((v for k, v in doc.items() if k.startswith("gateway/")), None)
    out["gateway_counters"] = gw["counters"] if gw else {}

    plot_tracks(scenario, fixes, run_dir / "drifters.png", truth=tracks, t_range=(t_start_s, t_end_s))
    out["outputs"] = ["fixes.csv", "fixes.geojson", "truth.csv", "status.json", "drifters.png"]
    return out


def fix_errors_m(fixes: list[DrifterFix], truth: dict[int, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Distance (m) from each fix to its drifter's true position at the fix time
    (linear interpolation between truth samples; fixes outside the truth's time span
    are left out)."""
    out = []
    for f in fixes:
        tr = truth.get(f.drifter_id)
        if tr is None or len(tr[0]) == 0 or not (tr[0][0] <= f.t_s <= tr[0][-1]):
            continue
        t, xy = tr
        k = min(max(bisect.bisect_left(t.tolist(), f.t_s), 1), len(t) - 1) if len(t) > 1 else 0
        if len(t) == 1:
            p = xy[0]
        else:
            a = (f.t_s - t[k - 1]) / (t[k] - t[k - 1]) if t[k] > t[k - 1] else 0.0
            p = xy[k - 1] + a * (xy[k] - xy[k - 1])
        out.append(math.hypot(f.x_m - p[0], f.y_m - p[1]))
    return np.asarray(out)


def plot_tracks(scenario: Scenario, fixes: list[DrifterFix], path: Path,
                truth: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
                t_range: tuple[float, float] | None = None) -> None:
    """PNG map: the coastline (land filled), each drifter's received track (fit solid,
    validation dashed) with start and end marks, the true tracks thin, the land unit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from shapely.geometry import MultiPolygon, Polygon

    lon_min, lat_min, lon_max, lat_max = scenario.bbox_lonlat
    fig, ax = plt.subplots(figsize=(8.5, 9.0), dpi=110)
    ax.set_facecolor("#dcecf7")
    land = scenario.domain.land_lonlat
    polys = land.geoms if isinstance(land, MultiPolygon) else [land] if isinstance(land, Polygon) else \
        [g for g in getattr(land, "geoms", []) if isinstance(g, Polygon)]
    for p in polys:
        x, y = p.exterior.xy
        ax.fill(x, y, color="#e8dcc0", ec="#8a7a5a", lw=0.6, zorder=1)
    if truth:
        for did, (t, xy) in truth.items():
            if len(t) < 2:
                continue
            lat, lon = scenario.frame.to_latlon(xy[:, 0], xy[:, 1])
            ax.plot(lon, lat, color="0.35", lw=0.6, alpha=0.7, zorder=2)
    by_id: dict[int, list[DrifterFix]] = defaultdict(list)
    for f in sorted(fixes, key=lambda f: f.t_s):
        by_id[f.drifter_id].append(f)
    cmap = plt.get_cmap("tab20")
    for n, (did, fs) in enumerate(sorted(by_id.items())):
        lon = [f.lon for f in fs]
        lat = [f.lat for f in fs]
        style = "--" if fs[0].role == DrifterRole.VALIDATION else "-"
        c = cmap(n % 20)
        ax.plot(lon, lat, style, color=c, lw=1.4, zorder=3, label=f"{did} ({fs[0].role}, {len(fs)})")
        ax.plot(lon[0], lat[0], "o", color=c, ms=4, zorder=4)
        ax.plot(lon[-1], lat[-1], "^", color=c, ms=6, mec="k", mew=0.5, zorder=4)
    lu = scenario.land_unit
    ax.plot(lu.lon, lu.lat, "*", color="crimson", ms=13, mec="k", zorder=5, label="land unit")
    for d in deployments_in(scenario, t_range):
        ring = np.linspace(0, 2 * np.pi, 73)
        cx, cy = scenario.frame.to_enu(d.center.lat, d.center.lon)
        lat, lon = scenario.frame.to_latlon(cx + d.radius_m * np.cos(ring), cy + d.radius_m * np.sin(ring))
        ax.plot(lon, lat, ":", color="k", lw=0.8, zorder=2)
        ax.annotate(f"targets {d.name}", (d.center.lon, d.center.lat), fontsize=7, ha="center", va="center")
    ax.set_xlim(lon_min, lon_max)
    ax.set_ylim(lat_min, lat_max)
    ax.set_aspect(1.0 / math.cos(math.radians(scenario.origin.lat)))
    ax.set_xlabel("longitude (deg E)")
    ax.set_ylabel("latitude (deg N)")
    when = ""
    if t_range:
        when = f" {scenario.unix_to_clock(t_range[0])[:5]}-{scenario.unix_to_clock(t_range[1])[:5]} local"
    ax.set_title(f"{scenario.name}: received drifter tracks{when}, {len(fixes)} fixes\n"
                 "solid fit, dashed validation, o start, ^ end, grey truth", fontsize=9)
    ax.legend(fontsize=6.5, loc="upper right", ncol=2, framealpha=0.85)
    ax.text(0.01, 0.005, "coastline: GSHHG (LGPL-3.0-or-later)", transform=ax.transAxes, fontsize=6, color="0.3")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def deployments_in(scenario: Scenario, t_range: tuple[float, float] | None):
    """Target deployments in the water during ``t_range`` (all when no range)."""
    deps = sorted(scenario.deployments, key=lambda d: d.time_s)
    if t_range is None:
        return deps
    out = []
    for k, d in enumerate(deps):
        replaced_at = deps[k + 1].time_s if k + 1 < len(deps) else math.inf
        if d.time_s <= t_range[1] and replaced_at > t_range[0]:
            out.append(d)
    return out

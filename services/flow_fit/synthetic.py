"""Synthetic drifter fixes from the sea simulator's truth (benchmarks and tests).

Drifters of a scenario deployment are advected by simulators.sea.truth.SeaTruthModel;
each fix reports the truth current at the fix (as an AIS SOG/COG-derived velocity would)
plus Gaussian velocity noise, and the position plus GPS noise. Pure numerics.
"""
from __future__ import annotations

import numpy as np

from shared.geo import enu_to_course_speed
from shared.messages import DrifterFix


def truth_fixes(scenario, truth, deployment: str, t_start_s: float, t_end_s: float, interval_s: float = 10.0,
                velocity_noise_mps: float = 0.01, gps_noise_m: float | None = None,
                seed: int = 0) -> tuple[list[DrifterFix], dict[int, np.ndarray]]:
    """Fixes of every drifter of ``deployment`` every ``interval_s`` in [t_start, t_end];
    also returns the true track {drifter id: [n_times, 3] (t, x, y)}."""
    rng = np.random.default_rng(seed)
    gps = float(scenario.truth.gps_noise_m if gps_noise_m is None else gps_noise_m)
    dep = next(d for d in scenario.drifter_deployments if d.name == deployment)
    times = t_start_s + np.arange(0.0, (t_end_s - t_start_s) + 1e-6, interval_s)
    ids, tracks = truth.drifter_tracks(deployment, times)
    specs = {d.id: d for d in dep.drifters}
    fixes: list[DrifterFix] = []
    true_tracks: dict[int, np.ndarray] = {}
    for k, did in enumerate(ids):
        xy = tracks[:, k, :]
        true_tracks[int(did)] = np.column_stack([times, xy])
        u, v = truth.velocity(xy[:, 0], xy[:, 1], times)
        ve = u + rng.normal(0, velocity_noise_mps, len(times))
        vn = v + rng.normal(0, velocity_noise_mps, len(times))
        px = xy[:, 0] + rng.normal(0, gps, len(times))
        py = xy[:, 1] + rng.normal(0, gps, len(times))
        lat, lon = scenario.frame.to_latlon(px, py)
        spec = specs[int(did)]
        for j, t in enumerate(times):
            cog, sog = enu_to_course_speed(ve[j], vn[j])
            fixes.append(DrifterFix(int(did), spec.mmsi, float(t), float(lat[j]), float(lon[j]), float(px[j]),
                                    float(py[j]), sog, cog, float(ve[j]), float(vn[j]), role=spec.role))
    fixes.sort(key=lambda f: f.t_s)
    return fixes, true_tracks

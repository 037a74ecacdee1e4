"""``valun plan``: the IAMSAR pattern the GCS would fly, as a mission a team can fly
without Valun's agent: a QGroundControl ``.plan`` and a MAVLink waypoint file (QGC WPL
110, which Mission Planner and MAVProxy ``wp load`` read), with the camera triggers.

    valun plan --scenario valun_bay --mission 1 --strategy lawnmower --uav 1 --out plans/
    [--flows runs/<run>/flows.nc] [--flow auto|fit|truth] [--camera interval|distance]

The probability field m at the search start is the GCS's: with ``--flows`` (a flows.nc
of the flow fit, e.g. a run's or ``valun flowfit``'s) the GCS's own station core
(services.gcs.station) drifts m from the target deployment through those windows with
the leeway given by ``--leeway``; without it (valun/plan.py), ``valun simulate``'s
preparation (simulators.mission.run.prepare and station_at_start, ``--flow`` as there;
truth-sampled flows are a declared stand-in, not an estimate) gives the station. The
pattern is laid over m's probability area by services.gcs.baselines.lay_patterns (the
geometry the live GCS and ``valun simulate`` fly) for all UAVs of the mission, from their
launch points, drift-compensated by the datum's drift (the latest flow plus the leeway
over the probability area, baselines.datum_drift), and UAV K's is written: take-off to its altitude, its
cruise speed, camera on, the pattern's waypoints, flown forward and back again while the
search time and the battery (way home and reserve) allow, camera off, RTL.

Each waypoint is the pattern's point at its planned arrival time (``Pattern.waypoint_at``:
a drifting pattern frame is baked into the positions).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.uav_agent import mission_files as mf
from shared.scenario import Scenario, load_scenario

log = logging.getLogger("valun.plan")

CLIMB_MPS = 3.0         # the take-off climb rate of the aircraft (sim-uav: WPNAV_SPEED_UP)
RETURN_SPEED_MPS = 10.0  # RTL speed (the agent's battery rule uses the same)
DESCENT_MPS = 1.5


@dataclass
class PlannedMission:
    uav_id: int
    strategy: str
    items: list[mf.WaypointItem]
    waypoints_enu: np.ndarray        # [n, 2] the flown waypoints, ENU m
    arrival_s: np.ndarray            # [n] planned mission time at each
    length_m: float
    duration_s: float                # launch to landed at home


def lay_patterns(strategy: str, m: np.ndarray, scenario: Scenario, uav_ids: list[int], t_start_s: float,
                 drift_mps: tuple[float, float] = (0.0, 0.0)):
    """The GCS's patterns for the mission's UAVs: services.gcs.baselines.lay_patterns, the
    one geometry the live GCS and ``valun simulate`` lay (PatternController.lay), from the
    launch points, drift-compensated by the datum's drift (baselines.datum_drift)."""
    from services.gcs.baselines import lay_patterns as gcs_lay_patterns

    starts = [(i, *scenario.frame.to_enu(scenario.uav(i).launch.lat, scenario.uav(i).launch.lon)) for i in uav_ids]
    return gcs_lay_patterns(strategy, scenario.grid, m, [(i, float(x), float(y)) for i, x, y in starts], t_start_s,
                            scenario.camera.footprint_w_m, drift_mps)


def plan_uav(scenario: Scenario, mission_id: int, strategy: str, uav_id: int, m: np.ndarray,
             camera: str = "interval", drift_mps: tuple[float, float] = (0.0, 0.0)) -> PlannedMission:
    """UAV ``uav_id``'s mission items for the pattern over m (pure)."""
    mission = scenario.mission(mission_id)
    if uav_id not in mission.uavs:
        raise ValueError(f"UAV {uav_id} does not fly mission {mission_id} (UAVs {list(mission.uavs)})")
    spec = scenario.uav(uav_id)
    pats = {p.uav_id: p for p in lay_patterns(strategy, m, scenario, sorted(mission.uavs), mission.start_s, drift_mps)}
    pat = pats[uav_id]
    home = np.array(scenario.frame.to_enu(spec.launch.lat, spec.launch.lon))
    v, alt = spec.speed_mps, spec.altitude_m
    budget = min(mission.duration_s, spec.endurance_s - spec.reserve_s)
    t = mission.start_s + alt / CLIMB_MPS
    pos = home.copy()
    order = list(range(len(pat.waypoints)))
    wps, times = [], []
    length = 0.0
    forward, done = True, False
    while not done:
        legs = order if forward else order[::-1]
        if wps:
            legs = legs[1:]          # the turn point is where the last pass ended
        if not legs:
            break
        for k in legs:
            # the arrival time, then the point where the (drifting) pattern frame has it
            d = float(np.hypot(*(pat.waypoint_at(k, t) - pos)))
            p = pat.waypoint_at(k, t + d / v)
            d = float(np.hypot(*(p - pos)))
            back = float(np.hypot(*(p - home))) / RETURN_SPEED_MPS + alt / DESCENT_MPS
            if t + d / v - mission.start_s + back > budget:
                done = True
                break
            t += d / v
            wps.append(p)
            times.append(t)
            length += d
            pos = p
        forward = not forward
    if not wps:
        raise ValueError("the pattern's first waypoint is out of reach within the search time and battery")
    t_land = t + float(np.hypot(*(pos - home))) / RETURN_SPEED_MPS + alt / DESCENT_MPS
    if camera == "interval":
        cam_on, cam_off = mf.camera_interval(scenario.camera.interval_s), mf.camera_stop()
    elif camera == "distance":
        cam_on, cam_off = mf.camera_distance(v * scenario.camera.interval_s), mf.camera_distance(0.0, False)
    else:
        raise ValueError(f"unknown camera trigger {camera!r}: interval | distance")
    items = [mf.takeoff(alt, spec.launch.lat, spec.launch.lon), mf.change_speed(v), cam_on]
    for p in wps:
        lat, lon = scenario.frame.to_latlon(float(p[0]), float(p[1]))
        items.append(mf.waypoint(float(lat), float(lon), alt))
    items += [cam_off, mf.return_to_launch()]
    return PlannedMission(uav_id, strategy, items, np.array(wps), np.array(times), length, t_land - mission.start_s)


def station_from_flows(scenario: Scenario, mission_id: int, flows_nc: Path, leeway_mps: tuple[float, float]):
    """The GCS's station core drifted from the target deployment to the search start
    through the windows of a flows.nc (the flow fit's), with a fixed leeway (ENU m/s)."""
    from services.flow_fit.cf import read_flows_netcdf
    from services.gcs.station import Station, StationConfig

    mission = scenario.mission(mission_id)
    flows = read_flows_netcdf(flows_nc, scenario)
    st = Station(scenario, StationConfig(mission_id, "lawnmower", leeway_mps))
    used = sum(bool(st.on_flow(f)) for f in flows if f.t_valid_s <= mission.start_s)
    if not used:
        raise ValueError(f"{flows_nc}: no usable flow window before the search start")
    st.advance(mission.start_s)
    return st, f"GCS station on {used} windows of {flows_nc}"


def m_and_drift(station, t_s: float) -> tuple[np.ndarray, tuple[float, float]]:
    """m of a station at t_s and its datum's drift (the latest flow plus the leeway over
    m's probability area: what the GCS's drift compensation uses)."""
    from services.gcs.baselines import datum_drift

    m = np.asarray(station.field.m)
    return m, datum_drift(m, station.grid, *station.drift_cells(t_s))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="valun plan", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--mission", type=int, default=1)
    ap.add_argument("--strategy", choices=("lawnmower", "expanding_square"), default="lawnmower")
    ap.add_argument("--uav", type=int, default=1)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--flows", type=Path, default=None, help="flows.nc of the flow fit (CF, services/flow_fit/cf.py)")
    ap.add_argument("--leeway", default="none", help="with --flows: the search object's leeway the GCS uses, 'E,N' "
                                                      "m/s (valun gcs logs it), or none")
    ap.add_argument("--flow", choices=("auto", "fit", "truth"), default="auto",
                    help="without --flows: valun simulate's flow estimate")
    ap.add_argument("--camera", choices=("interval", "distance"), default="interval",
                    help="IMAGE_START_CAPTURE every camera.interval_s, or DO_SET_CAM_TRIGG_DIST every speed x interval")
    ap.add_argument("--cache-dir", type=Path, default=None, help="valun simulate's presearch cache")
    return ap


def main(argv: list[str], simulated_station=None) -> int:
    """``valun plan``. ``simulated_station(scenario, mission_id, flow, cache_dir)`` gives the
    station at the search start without --flows (valun/plan.py passes ``valun simulate``'s
    preparation: a simulation, so it lives above the services)."""
    from services.gcs.service import parse_leeway

    args = build_parser().parse_args(argv)
    scenario = load_scenario(args.scenario)
    try:
        if args.flows is not None:
            st, source = station_from_flows(scenario, args.mission, args.flows, parse_leeway(args.leeway) or (0.0, 0.0))
        elif simulated_station is not None:
            st, source = simulated_station(scenario, args.mission, args.flow, args.cache_dir)
        else:
            raise ValueError("give --flows FILE (the flow fit's flows.nc)")
        m, drift = m_and_drift(st, scenario.mission(args.mission).start_s)
        pm = plan_uav(scenario, args.mission, args.strategy, args.uav, m, args.camera, drift)
    except (KeyError, ValueError, OSError) as exc:
        print(f"valun plan: {exc}", file=sys.stderr)
        return 2
    spec = scenario.uav(args.uav)
    home = spec.launch
    args.out.mkdir(parents=True, exist_ok=True)
    stem = f"{scenario.name}-m{args.mission}-uav{args.uav}-{args.strategy}"
    plan = mf.to_qgc_plan(home.lat, home.lon, 0.0, pm.items, spec.speed_mps, spec.speed_mps)
    (args.out / f"{stem}.plan").write_text(json.dumps(plan, indent=2) + "\n")
    (args.out / f"{stem}.waypoints").write_text(mf.to_qgc_wpl(home.lat, home.lon, 0.0, pm.items))
    summary = {"plan": str(args.out / f"{stem}.plan"), "waypoints": str(args.out / f"{stem}.waypoints"),
               "items": len(pm.items), "pattern_waypoints": len(pm.waypoints_enu), "length_m": round(pm.length_m, 1),
               "duration_s": round(pm.duration_s, 1), "m_from": source,
               "drift_mps": [round(drift[0], 4), round(drift[1], 4)]}
    log.info("%s", summary)
    print(json.dumps(summary))
    return 0

"""``valun plan`` (services/uav_agent/plan.py) with ``valun simulate``'s preparation as
the m without --flows: a simulation, so this entry point sits in the top layer."""
from __future__ import annotations


def _simulated_station(scenario, mission_id: int, flow: str, cache_dir):
    from simulators.mission.run import default_cache_dir, prepare, station_at_start

    prep = prepare(scenario, mission_id, flow=flow, need_potential=False, cache_dir=cache_dir or default_cache_dir())
    st, _ = station_at_start(prep, "lawnmower")
    return st, f"valun simulate preparation (flow {prep.flow_label})"


def main(argv: list[str]) -> int:
    from services.uav_agent import plan
    return plan.main(argv, simulated_station=_simulated_station)

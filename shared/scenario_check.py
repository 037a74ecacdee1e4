"""Checks that a scenario's places make sense on its coast (core, no I/O).

A search area is usable when its box holds sea, every UAV launch point and the land unit
stand on land or at the shore (a launch from a vessel is declared by putting it at sea
within ``shore_m``), and every target and drifter deployment is at sea inside the box.
Each problem is one line naming the item, its place and what is wrong.
"""
from __future__ import annotations

from dataclasses import dataclass

SHORE_M = 150.0          # a launch point may stand this far out from the coastline (a quay, a beach)
MIN_SEA_FRACTION = 0.05  # below this the box is essentially land


@dataclass(frozen=True)
class Problem:
    item: str
    message: str

    def __str__(self) -> str:
        return f"{self.item}: {self.message}"


def check_places(sc, shore_m: float = SHORE_M) -> list[Problem]:
    """Problems with ``sc`` (a shared.scenario.Scenario): empty list when all is well."""
    out: list[Problem] = []
    dom, g = sc.domain, sc.grid
    sea_frac = float(g.sea.mean())
    if sea_frac < MIN_SEA_FRACTION:
        out.append(Problem("domain", f"the box {sc.bbox_lonlat} is {100 * (1 - sea_frac):.0f} % land: no sea to search"))

    def where(lat: float, lon: float) -> tuple[float, float, bool, bool, float]:
        x, y = sc.frame.to_enu(lat, lon)
        x, y = float(x), float(y)
        inside = bool(dom.box_m.contains(__import__("shapely").points(x, y)))
        sea = dom.is_sea_point(x, y)
        return x, y, inside, sea, float(dom.distance_to_coast_m(x, y))

    def launch(item: str, lat: float, lon: float) -> None:
        _, _, inside, sea, d = where(lat, lon)
        if not inside:
            out.append(Problem(item, f"({lat:.5f}, {lon:.5f}) is outside the box"))
        elif sea and d > shore_m:
            out.append(Problem(item, f"({lat:.5f}, {lon:.5f}) is at sea {d:.0f} m from the coast "
                                     f"(a launch point stands on land or within {shore_m:.0f} m of the shore)"))

    launch("land_unit", sc.land_unit.lat, sc.land_unit.lon)
    for u in sc.uavs:
        launch(f"uav {u.id} launch", u.launch.lat, u.launch.lon)
    for d in sc.deployments:
        _, _, inside, sea, _ = where(d.center.lat, d.center.lon)
        if not inside or not sea:
            out.append(Problem(f"deployment {d.name}", f"centre ({d.center.lat:.5f}, {d.center.lon:.5f}) is "
                                                        f"{'outside the box' if not inside else 'on land'}"))
    for grp in sc.drifter_deployments:
        for dr in grp.drifters:
            _, _, inside, sea, _ = where(dr.lat, dr.lon)
            if not inside or not sea:
                out.append(Problem(f"drifter {dr.id} ({grp.name})",
                                   f"({dr.lat:.5f}, {dr.lon:.5f}) is {'outside the box' if not inside else 'on land'}"))
    names = {d.name for d in sc.deployments}
    ids = {u.id for u in sc.uavs}
    for m in sc.missions:
        if m.deployment not in names:
            out.append(Problem(f"mission {m.id}", f"deployment {m.deployment!r} is not declared"))
        for u in m.uavs:
            if u not in ids:
                out.append(Problem(f"mission {m.id}", f"UAV {u} is not declared"))
    return out

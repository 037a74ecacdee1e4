"""Mission report core: detections scored against the simulator's truth, search and
transit time, estimated target paths through the fitted flows, GIS exports."""
import json
import math

import numpy as np

from services.mission.record import MissionRecord
from services.mission.report import detections_geojson, estimated_paths, kml, mission_metrics, tracks_geojson
from shared.messages import Detection, FlowField, GridSpec, SeaTruth, UavTelemetry
from shared.scenario import load_scenario

SC = load_scenario()
MISSION = SC.mission(1)


def test_detections_match_true_targets_within_the_radius():
    rec = MissionRecord()
    xy = SC.target_positions_m("A")
    rec.add("valun/valun_bay/sim/truth", SeaTruth(MISSION.start_s, np.array([1], np.int32), np.zeros((1, 2)),
                                                   np.arange(4, dtype=np.int32), xy))
    lat, lon = SC.frame.to_latlon(xy[2, 0] + 5.0, xy[2, 1])          # 5 m off target 2
    far_lat, far_lon = SC.frame.to_latlon(xy[0, 0] + 200.0, xy[0, 1])  # a false alarm
    for t, la, lo in ((MISSION.start_s + 60, lat, lon), (MISSION.start_s + 90, lat, lon),
                      (MISSION.start_s + 30, far_lat, far_lon)):
        rec.add("valun/valun_bay/detections/1", Detection("1-1", 1, t, "target", 0.9,
                                                          np.zeros(4, np.float32), la, lo))
    m = mission_metrics(SC, MISSION, rec)
    assert m["targets_total"] == 4 and m["targets_detected"] == 1
    assert m["first_detection_s"] == {"2": 60.0}
    assert m["target_detections_matched"] == 2
    assert abs(m["georef_error_m_median"] - 5.0) < 0.1
    gj = detections_geojson(rec)
    assert len(gj["features"]) == 3 and gj["features"][0]["properties"]["class"] == "target"
    assert "<Point>" in kml(gj, tracks_geojson(SC, rec), "t")


def test_search_and_transit_time_from_telemetry():
    rec = MissionRecord()
    hx, hy = SC.frame.to_enu(SC.land_unit.lat, SC.land_unit.lon)
    cx, cy = SC.target_positions_m("A").mean(axis=0)
    # 100 s on the way out (far from m: no snapshot, so only mode/state count), then search
    for k in range(0, 200, 10):
        x, y = (hx, hy) if k < 100 else (cx, cy)
        lat, lon = SC.frame.to_latlon(x, y)
        state = "TAKEOFF" if k < 100 else "MISSION"
        rec.add("valun/valun_bay/uav/1/telemetry", UavTelemetry(1, MISSION.start_s + k, lat, lon, 75.0, 0.0, 8.0,
                                                                0.9, 1000.0, "GUIDED", True, state=state))
    m = mission_metrics(SC, MISSION, rec)
    assert m["transit_s"]["1"] == 100.0 and m["search_s"]["1"] == 90.0
    tracks = tracks_geojson(SC, rec)
    assert tracks["features"][0]["properties"]["kind"] == "uav"
    json.dumps(m)  # metrics are JSON


def test_estimated_paths_follow_the_piecewise_steady_flows():
    g = SC.grid
    spec = GridSpec(g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny)
    east = FlowField(MISSION.start_s, spec, np.full(g.shape, 0.1, np.float32), np.zeros(g.shape, np.float32))
    north = FlowField(MISSION.start_s + 600, spec, np.zeros(g.shape, np.float32), np.full(g.shape, 0.2, np.float32))
    paths = estimated_paths(SC, [east, north], np.array([[0.0, 0.0]]), MISSION.start_s, MISSION.start_s + 1200)
    end = paths[-1, 0]
    assert math.isclose(end[0], 60.0, abs_tol=1e-3) and math.isclose(end[1], 120.0, abs_tol=1e-3)  # float32 fields

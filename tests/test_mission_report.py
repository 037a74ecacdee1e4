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


def test_objects_fused_with_their_views_and_scored_per_image_and_per_object():
    """A board seen in both images of a pass is one true object; a glint seen once is a
    false object marked suspicious; the figures are given per image and per object."""
    from services.mission.report import fuse_objects, score_objects
    from shared.camera import footprint_enu, nadir_quaternion
    from shared.messages import ImageCapture

    rec = MissionRecord()
    xy = SC.target_positions_m("A")
    rec.add("valun/valun_bay/sim/truth", SeaTruth(MISSION.start_s, np.array([1], np.int32), np.zeros((1, 2)),
                                                   np.arange(4, dtype=np.int32), xy))
    tx, ty = xy[1]
    q = nadir_quaternion(90.0)
    t0 = MISSION.start_s + 100
    for k in range(8):                                      # an eastward pass over target 1 and beyond
        x = tx - 84.0 + 24.0 * k
        fp = footprint_enu(SC.camera, x, ty, 75.0, q)
        la, lo = SC.frame.to_latlon(fp[:, 0], fp[:, 1])
        lat, lon = SC.frame.to_latlon(x, ty)
        rec.add("valun/valun_bay/uav/1/capture", ImageCapture(1, f"1-{k}", k, t0 + 3 * k, lat, lon, 75.0, q, 90.0,
                                                               True, footprint_latlon=np.stack([la, lo], axis=1)))
    covering = [k for k in range(8) if abs(tx - 84.0 + 24.0 * k - tx) < 53.4 / 2 - 3]
    for n, k in enumerate(covering):
        la, lo = SC.frame.to_latlon(tx + (-1) ** n * 1.5, ty + 1.0)
        rec.add("valun/valun_bay/detections/1", Detection(f"1-{k}", 1, t0 + 3 * k, "target", 0.9,
                                                          np.array([10, 10, 30, 30], np.float32) + n, la, lo))
    gl_la, gl_lo = SC.frame.to_latlon(tx + 60.0, ty + 5.0)   # a glint ahead, seen once, covered twice
    rec.add("valun/valun_bay/detections/1", Detection("1-5", 1, t0 + 15, "target", 0.5,
                                                      np.array([50, 50, 60, 60], np.float32), gl_la, gl_lo))
    fuser = fuse_objects(SC, rec, recall=0.9)
    s = score_objects(SC, MISSION, rec, fuser)
    assert s["images"] == 8
    assert s["per_image"] == {"target_detections": len(covering) + 1, "true": len(covering), "false": 1,
                              "false_per_100_images": 12.5, "precision": round(len(covering) / (len(covering) + 1), 3)}
    po = s["per_object"]
    assert (po["true"], po["false"], po["false_not_suspicious"], po["targets_found"]) == (1, 1, 0, 1)
    gj = detections_geojson(rec, SC, fuser)
    assert len(gj["features"]) == 2
    board = next(f["properties"] for f in gj["features"] if len(f["properties"]["views"]) > 1)
    # both images of the pass: the second view is r / q = 3 on the prior 0.5 (P(real) 0.75)
    assert board["seen"] == board["covering"] == len(covering) == 2 and board["state"] == "candidate"
    assert "<Point>" in kml(gj, tracks_geojson(SC, rec), "t")

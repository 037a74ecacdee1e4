"""The report's belief against truth: where the true targets sat in the m the GCS believed."""
import base64

import numpy as np

from services.mission.record import MissionRecord
from services.mission.report import area_fraction_at, belief_vs_truth, build_html, mission_metrics
from shared.messages import FieldSnapshot, GridSpec, SeaTruth
from shared.scenario import load_scenario

SC = load_scenario()
MISSION = SC.mission(1)


def _snapshot(t_s, centre_xy, sigma_m=150.0):
    g = SC.grid
    k = 4
    spec = GridSpec(g.x0_m, g.y0_m, g.cell_m * k, -(-g.nx // k), -(-g.ny // k))
    X = spec.x0_m + (np.arange(spec.nx) + 0.5) * spec.cell_m
    Y = spec.y0_m + (np.arange(spec.ny) + 0.5) * spec.cell_m
    XX, YY = np.meshgrid(X, Y)
    m = np.exp(-((XX - centre_xy[0]) ** 2 + (YY - centre_xy[1]) ** 2) / (2 * sigma_m ** 2))
    m = (m / m.sum()).astype(np.float32)
    return FieldSnapshot(t_s, spec, m, 0.0, 0.0, 0.0, 1.0, 0)


def test_area_fraction_orders_cells_by_density():
    m = np.array([[0.5, 0.3], [0.2, 0.0]])
    f = area_fraction_at(m, np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1]))
    assert f.tolist() == [0.5, 0.8, 1.0, 1.0]


def test_belief_against_truth_in_metrics_and_report():
    xy = SC.target_positions_m("A")
    c = xy.mean(axis=0)
    rec = MissionRecord()
    # at the start the belief sits on the targets; at the end it is 1.5 km off them
    rec.snapshot_at_search_start = _snapshot(MISSION.start_s, c)
    rec.last_snapshot = _snapshot(MISSION.end_s, c + np.array([1500.0, 0.0]))
    for t in (MISSION.start_s, MISSION.end_s):
        rec.add("valun/valun_bay/sim/truth", SeaTruth(t, np.array([1], np.int32), np.zeros((1, 2)),
                                                       np.arange(4, dtype=np.int32), xy))
    b = belief_vs_truth(rec.snapshot_at_search_start, xy)
    assert b["inside_95pct_area"] == 4 and b["m_centroid_to_targets_centroid_m"] < 50
    m = mission_metrics(SC, MISSION, rec)
    assert m["belief_vs_truth"]["search_start"]["inside_95pct_area"] == 4
    end = m["belief_vs_truth"]["end"]
    assert end["inside_95pct_area"] == 0 and abs(end["m_centroid_to_targets_centroid_m"] - 1500) < 50
    page = build_html(SC, MISSION, rec, m)
    assert page.count("Belief against truth") == 2
    png = page.split("Belief against truth")[0].rsplit("base64,", 1)[-1].split("'")[0]
    assert base64.b64decode(png)[:4] == b"\x89PNG"

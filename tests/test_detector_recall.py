"""services.detector.recall: r for the camera in use, from the figures shipped with the
weights (Wilson lower bound of the row), with the operator's override for real imagery."""
from __future__ import annotations

import dataclasses
import json

import pytest

from services.detector.recall import choose_recall, sensing_recall
from services.detector.tiling import METRICS_PATH
from shared.scenario import load_scenario, wilson_lower

SC = load_scenario()

TABLE = {"recall_conditions": {"rows": [
    {"width_px": 1320, "altitude_m": 75.0, "sea_state": "mixed", "tp": 80, "n_gt": 100, "recall": 0.8},
    {"width_px": 1320, "altitude_m": 75.0, "sea_state": "rough", "tp": 60, "n_gt": 100, "recall": 0.6},
    {"width_px": 1320, "altitude_m": 100.0, "sea_state": "mixed", "tp": 70, "n_gt": 100, "recall": 0.7},
    {"width_px": 5280, "altitude_m": 75.0, "sea_state": "mixed", "tp": 99, "n_gt": 100, "recall": 0.99},
]}}


def test_row_by_width_altitude_and_sea():
    assert choose_recall(TABLE, 1320, 75.0).r == pytest.approx(wilson_lower(80, 100))
    assert choose_recall(TABLE, 1320, 75.0, "rough").r == pytest.approx(wilson_lower(60, 100))
    assert choose_recall(TABLE, 1320, 75.0, "calm").measured == 0.8          # no calm row: mixed
    assert choose_recall(TABLE, 1320, 95.0).altitude_m == 100.0              # nearest altitude
    assert choose_recall(TABLE, 4000, 75.0).width_px == 5280                 # nearest width
    assert choose_recall(TABLE, 1400, 75.0).width_px == 1320
    c = choose_recall({}, 1320, 75.0, fallback=0.68)
    assert c.r == 0.68 and "configured" in c.source
    # an older metrics file without the table: boards (full width) / boards_sim
    old = {"boards": {"tp": 48, "n_gt": 48, "recall": 1.0}, "full_res": {"width_px": 5280},
           "boards_sim": {"tp": 124, "n_gt": 133, "recall": 0.93, "width_px": 1320}}
    assert choose_recall(old, 1320, 75.0).r == pytest.approx(wilson_lower(124, 133))
    assert choose_recall(old, 5280, 75.0).r == pytest.approx(wilson_lower(48, 48))


def test_rows_of_a_declared_glint_or_clutter_serve_only_when_asked_for():
    t = {"recall_conditions": {"rows": TABLE["recall_conditions"]["rows"] + [
        {"width_px": 1320, "altitude_m": 75.0, "sea_state": "mixed", "glint": "strong", "clutter": "mixed",
         "tp": 50, "n_gt": 100, "recall": 0.5}]}}
    assert choose_recall(t, 1320, 75.0).measured == 0.8
    assert choose_recall(t, 1320, 75.0, glint="strong").measured == 0.5
    assert choose_recall(t, 1320, 75.0, clutter="hard").measured == 0.8     # none measured: the plain rows


def test_scenario_and_operator_overrides():
    assert sensing_recall(SC, override=0.5).r == 0.5
    sc = dataclasses.replace(SC, detector=dataclasses.replace(SC.detector, recall_override=0.68))
    assert sensing_recall(sc).r == 0.68 and "recall_override" in sensing_recall(sc).source
    assert sensing_recall(sc, override=0.4).r == 0.4         # the command line wins


def test_shipped_metrics_give_r_for_the_simulators_width_and_full_resolution():
    m = json.loads(METRICS_PATH.read_text())
    sim = sensing_recall(SC, mission_id=1, metrics=m)        # image_w_px 0 -> camera.render_w_px
    full = sensing_recall(SC, mission_id=1, image_w_px=SC.camera.image_w_px, metrics=m)
    assert sim.width_px == SC.camera.render_w_px == 1320 and full.width_px == 5280
    # both widths measured on the same passes (12 scenes): after the hard-negative fine-tune
    # the two per-image recalls are within one board (143/146 at 1320 px, 142/146 at 5280 px),
    # so their order is sampling noise, not a property to assert
    assert 0.5 < sim.r < 1.0 and 0.5 < full.r < 1.0
    assert sim.n_gt >= 90 and full.n_gt >= 90
    assert sim.altitude_m == 75.0 and sim.n_gt >= 90


def test_a_new_measurement_keeps_the_condition_table_only_at_its_threshold():
    """eval --write-metrics (evaluate.measure) carries recall_conditions over while the
    target threshold it was measured at stands, and drops it, saying why, when it moved."""
    from services.detector.evaluate import carry_recall_conditions

    table = {"rows": [{"width_px": 1320, "recall_wilson_lower": 0.967}], "threshold": 0.4574}
    kept = {"thresholds": {"target": 0.45738}}
    assert carry_recall_conditions({"recall_conditions": table}, kept) == ""
    assert kept["recall_conditions"] is table
    moved = {"thresholds": {"target": 0.33}}
    why = carry_recall_conditions({"recall_conditions": table}, moved)
    assert "0.4574 -> 0.3300" in why and "recall_conditions" not in moved
    for prev in ({}, {"recall_conditions": None}, {"recall_conditions": {"rows": []}}, []):
        m = {"thresholds": {"target": 0.5}}
        assert carry_recall_conditions(prev, m) == "" and "recall_conditions" not in m

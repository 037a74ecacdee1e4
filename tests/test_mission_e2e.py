"""A shortened Valun Bay mission over the distributed system: every service its own
process over a real Zenoh router (sea-sim, gateway, flow-fit, GCS, detector, two UAV
simulators with their agents). Targets are found, every message type flows, and the
run folder holds the report and the GIS/NetCDF outputs."""
import json

import pytest
import xarray as xr

from services.mission.mission import MissionOptions, run_mission

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_shortened_mission_end_to_end(tmp_path):
    opts = MissionOptions(search_minutes=7.0, drift_scale=120.0, search_scale=8.0, web=False,
                          run_dir=tmp_path / "run", drain_wall_s=90.0, progress_s=30.0)
    m = run_mission(opts)
    out = tmp_path / "run"
    assert not m["interrupted"]
    assert all(n == 0 for n in m["restarts"].values()), m["restarts"]
    counts = m["message_counts"]
    for kind in ("DrifterFix", "FlowField", "FieldSnapshot", "UavTelemetry", "UavCommand", "ImageCapture",
                 "Detection", "ServiceStatus", "SeaTruth", "ClockState", "WindEstimate"):
        assert counts.get(kind, 0) > 0, f"no {kind} on the bus: {counts}"
    assert m["targets_detected"] >= 1, m
    assert 0.0 < m["eta_final"] <= 1.0
    assert set(m["search_s"]) == {"1", "2"} and all(v > 0 for v in m["search_s"].values())
    assert any(w["status"] == "ok" and w["E_d_mps"] is not None for w in m["flow_windows"])
    assert m["captures"]["successful"] > 0
    for name in ("report.html", "metrics.json", "detections.geojson", "tracks.geojson", "tracks.kml", "flows.nc"):
        assert (out / name).stat().st_size > 0, name
    assert json.loads((out / "metrics.json").read_text())["targets_total"] == 4
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 4
    ds = xr.open_dataset(out / "flows.nc")
    assert ds["u"].attrs["standard_name"] == "eastward_sea_water_velocity"
    ds.close()

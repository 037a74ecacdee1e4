"""A shortened Valun Bay mission over the distributed system: every service its own
process over a real Zenoh router (sea-sim, gateway, flow-fit, GCS, detector, two UAV
simulators with their agents). Targets are found, every message type flows, and the
run folder holds the report and the GIS/NetCDF outputs.

What the pipeline promises, checked against the simulator's truth: a target the
cameras imaged is detected and georeferenced onto its true position, and nothing is
"detected" that no image showed. How many of the four targets a 7-minute search images
depends on the load of the machine (the GCS and the renderer fall behind in mission
time; three runs on the loaded shared 2-core machine imaged 2, 1 and 1 targets, eta
0.72, 0.51 and 0.54, and detected exactly those), so the count itself is only required
to be >= 1; the full-length search finds all four (README, `make demo`).
"""
import json
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np
import pytest
import shapely
import xarray as xr

from conftest import REPO
from services.gcs.checkpoint import CaptureJournal
from services.mission.mission import MissionOptions, run_mission
from shared.scenario import load_scenario
from simulators.sea.truth import SeaTruthModel

# heavy (deselected by default) since 20 Dec: 117 s on an idle 2-core machine and about twice that
# on CI, where it pushed the default suite towards its 20-minute budget; under load it can image
# too few targets to check. The distributed pipeline stays covered in the default suite piece by
# piece (test_gcs_service, test_flowfit_service, test_uav_flight, test_detector_service,
# test_up_supervisor) and in-process by test_demo. Run with -m heavy.
pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.heavy]

# a target imaged k times and not detected has likelihood (1 - r)^k under the detector's
# measured recall r at the simulator's resolution; below this the miss is a failure
MISS_LIKELIHOOD_MIN = 1e-3
EDGE_M = 3.0   # inside the footprint by this much: the board is wholly in the image


def imaged_targets(run_dir: Path, buffer_m: float) -> tuple[dict[int, int], int]:
    """{target id: number of successful captures with an image whose footprint, grown by
    ``buffer_m`` (negative: shrunk), holds the target's true position}, and the number of
    such captures. Captures are the GCS's journal of every ImageCapture it received."""
    sc = load_scenario(run_dir / "scenario.toml")
    caps = sorted((c for c in CaptureJournal.read(run_dir / "state" / "gcs")
                   if c.success and c.file_url and Path(unquote(urlparse(c.file_url).path)).exists()),
                  key=lambda c: c.t_s)
    if not caps:
        return {}, 0
    ids, tracks = SeaTruthModel(sc).target_tracks(sc.mission(1).deployment, [c.t_s for c in caps])
    seen: dict[int, int] = {}
    for k, c in enumerate(caps):
        fx, fy = sc.frame.to_enu(c.footprint_latlon[:, 0], c.footprint_latlon[:, 1])
        foot = shapely.Polygon(np.stack([fx, fy], axis=1)).buffer(buffer_m)
        for i, tid in enumerate(ids):
            if foot.contains(shapely.Point(*tracks[k, i])):
                seen[int(tid)] = seen.get(int(tid), 0) + 1
    return seen, len(caps)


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
    # every target the cameras showed clearly was found, and only those
    recall = json.loads((REPO / "services/detector/weights/metrics.json").read_text())["boards_sim"]["recall"]
    inside, n_images = imaged_targets(out, -EDGE_M)
    near, _ = imaged_targets(out, 10.0)
    detected = {int(k) for k in m["first_detection_s"]}
    missed = {t: k for t, k in inside.items() if t not in detected and (1 - recall) ** k < MISS_LIKELIHOOD_MIN}
    assert not missed, f"imaged but not detected {missed} (imaged {inside}, detected {sorted(detected)}, {n_images} images)"
    assert detected <= set(near), f"detected {sorted(detected)} but imaged only {near}"
    assert m["georef_error_m_median"] is not None and m["georef_error_m_median"] < 5.0, m["georef_error_m_median"]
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

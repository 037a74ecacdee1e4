"""``valun demo --drifters-only``: the one mission runner with router, sea simulator and
gateway as real processes under the supervisor; the run folder holds the fixes (CSV in
the flowfit format, GeoJSON), the track map and the fix error against the truth."""
import json
import math

import numpy as np
import pytest

from services.mission import fixes as fixes_io
from services.mission import demo
from services.mission.drifters import deployments_in, fix_errors_m
from services.mission.mission import DRIFTER_SERVICES, MissionOptions, build_plan, run_mission
from services.supervisor.plan import Network
from shared.messages import DrifterFix
from shared.scenario import load_scenario

SC = load_scenario("valun_bay")


def test_demo_short_run_writes_the_run_folder(tmp_path):
    s = run_mission(MissionOptions(drifters_only=True, duration_s=300.0, drift_scale=100.0, run_dir=tmp_path / "run",
                                   lead_s=5.0))
    run = tmp_path / "run"
    for name in ("fixes.csv", "fixes.geojson", "drifters.png", "truth.csv", "status.json", "summary.json"):
        assert (run / name).stat().st_size > 0, name
    assert (run / "drifters.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert s["restarts"] == {"router": 0, "gateway": 0, "sea-sim": 0} and not s["interrupted"]
    # every drifter reports every 10 s: 30 per drifter in 300 s (a report at each end may fall in)
    assert s["drifters_heard"] == 12 and s["fixes_expected"] == 12 * 30
    assert all(28 <= n <= 31 for n in s["fixes_per_drifter"].values()), s["fixes_per_drifter"]
    assert s["fix_error_m"]["median"] < 3 * s["fix_error_m"]["gps_noise_m"]
    header = (run / "fixes.csv").read_text().splitlines()[0]
    assert header == "time,id,lat,lon,ve,vn,role"
    back = fixes_io.read_csv(run / "fixes.csv", SC.frame)
    assert len(back) == s["fixes"]
    # the consumer of the format reads it without a complaint
    from services.flow_fit.offline import read_fixes_csv

    theirs, errors = read_fixes_csv(run / "fixes.csv", SC)
    assert errors == [] and len(theirs) == len(back)
    assert [f.t_s for f in theirs] == [f.t_s for f in back]
    assert {f.role for f in back} == {"fit", "validation"}
    assert all(s["t_start_s"] <= f.t_s <= s["t_end_s"] for f in back)
    gj = json.loads((run / "fixes.geojson").read_text())
    kinds = [f["properties"]["kind"] for f in gj["features"]]
    assert kinds.count("fix") == s["fixes"] and kinds.count("track") == 12
    status = json.loads((run / "status.json").read_text())
    assert any(k.startswith("gateway/") for k in status) and any(k.startswith("sea-sim/") for k in status)
    assert json.loads((run / "summary.json").read_text())["fixes"] == s["fixes"]
    assert list((run / "state" / "logs").glob("*.log"))


def test_drifters_only_runs_the_drifter_pipeline_of_the_plan(tmp_path):
    assert DRIFTER_SERVICES == ["gateway", "sea-sim"]
    plan = build_plan(SC, "valun_bay", MissionOptions(drifters_only=True), tmp_path, Network.local(10110))
    assert [s.name for s in plan] == ["router", "gateway", "sea-sim"]
    full = build_plan(SC, "valun_bay", MissionOptions(), tmp_path, Network.local(10110))
    assert {"flow-fit", "gcs", "detector", "uav-agent-1", "sim-uav-2"} <= {s.name for s in full}


def test_demo_cli_bad_options_fail_cleanly(tmp_path, capsys):
    # the one runner behind both modes refuses a bad start before anything runs
    assert demo.main(["--drifters-only", "--start", "tomorrow", "--run-dir", str(tmp_path / "r")]) == 1
    assert "bad --start" in capsys.readouterr().out


def _fix(did, t, x, y, role="fit"):
    lat, lon = SC.frame.to_latlon(x, y)
    return DrifterFix(did, 972000000 + did, t, lat, lon, x, y, 0.1, 90.0, 0.1, 0.0, role=role)


def test_fix_errors_interpolate_the_truth():
    truth = {1: (np.array([0.0, 10.0]), np.array([[0.0, 0.0], [10.0, 0.0]]))}
    errs = fix_errors_m([_fix(1, 5.0, 5.0, 3.0), _fix(1, 10.0, 10.0, 0.0), _fix(1, 11.0, 0.0, 0.0),
                         _fix(2, 5.0, 0.0, 0.0)], truth)
    assert errs == pytest.approx([3.0, 0.0])  # outside the truth's span / unknown drifter: left out


def test_fixes_csv_round_trip_and_errors(tmp_path):
    fixes = [_fix(2, 20.0, 100.0, -50.0, "validation"), _fix(1, 10.0, 0.0, 0.0)]
    p = tmp_path / "f.csv"
    assert fixes_io.write_csv(p, fixes) == 2
    back = fixes_io.read_csv(p, SC.frame)
    assert [f.drifter_id for f in back] == [1, 2]  # time order
    assert back[1].role == "validation" and back[1].x_m == pytest.approx(100.0, abs=0.01)
    assert back[0].ve_mps == pytest.approx(0.1) and back[0].cog_deg == pytest.approx(90.0)
    assert p.read_text().splitlines()[1].startswith("1970-01-01T00:00:10Z,1,")
    assert fixes_io.iso_utc(SC.clock_to_unix("10:10") + 0.25) == "2025-06-04T08:10:00.250Z"
    p.write_text("time,id,lat,lon,ve,vn,role\n2025-06-04T08:10:00Z,3,44.9,14.3,0,0,fit\n"
                 "1749024601.5,3,44.9,14.3,0,0,fit\n2025-06-04T08:10:02,3,44.9,14.3,0,0,\n")
    got = fixes_io.read_csv(p)
    assert [f.t_s - SC.clock_to_unix("10:10") for f in got] == [0.0, 1.5, 2.0]
    assert math.isnan(got[0].x_m) and got[2].role == "unknown"
    p.write_text("time,id,lat,lon,ve,vn,role\n1.0,3,north,14.3,0,0,fit\n")
    with pytest.raises(ValueError, match=":2: bad row"):
        fixes_io.read_csv(p)
    p.write_text("time,id,lat\n")
    with pytest.raises(ValueError, match="missing columns"):
        fixes_io.read_csv(p)


def test_map_shows_the_deployments_in_the_water():
    a, b = SC.deployments
    assert deployments_in(SC, (SC.clock_to_unix("10:10"), SC.clock_to_unix("11:10"))) == [a]
    assert deployments_in(SC, (SC.clock_to_unix("14:30"), SC.clock_to_unix("15:00"))) == [b]
    assert deployments_in(SC, (SC.clock_to_unix("08:00"), SC.clock_to_unix("09:00"))) == []


def test_demo_clock_scales_come_from_the_scenario_and_keep_the_renderers_fed():
    """``valun demo`` without --drift-scale/--search-scale: the scenario's [demo] scales,
    the search clock lowered so the UAVs ask for at most [demo] images_per_wall_s images
    per wall second (Valun Bay's 2 UAVs keep 6x; kvarner's 6 get 2x, its 16 0.75x)."""
    from services.mission.mission import demo_scales

    vb, kv = load_scenario("valun_bay"), load_scenario("kvarner")
    assert demo_scales(vb, vb.mission(1)) == (60.0, 6.0, "[demo] search_scale")
    drift, search, why = demo_scales(kv, kv.mission(1))
    assert (drift, search) == (60.0, 2.0) and "images_per_wall_s" in why
    assert demo_scales(kv, kv.mission(2))[1] == 0.75
    assert len(kv.mission(1).uavs) * search / kv.camera.interval_s == kv.demo.images_per_wall_s
    assert demo_scales(kv, kv.mission(2), 10.0, 5.0) == (10.0, 5.0, "given")   # the command line wins

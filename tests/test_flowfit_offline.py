"""``valun flowfit``: CSV of fixes in, CF-1.8 NetCDF + fit.json + flow.png out."""
import csv
import datetime as dt
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from shared.scenario import load_scenario

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def outputs(tmp_path_factory):
    from simulators.sea.truth import SeaTruthModel
    from services.flow_fit.synthetic import truth_fixes

    sc = load_scenario("valun_bay")
    t = sc.missions[0].start_s
    fixes, _ = truth_fixes(sc, SeaTruthModel(sc), "A", t - 720.0, t, interval_s=30.0, seed=4)
    d = tmp_path_factory.mktemp("flowfit")
    path = d / "fixes.csv"
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["time", "id", "lat", "lon", "ve", "vn", "role"])
        for k, f in enumerate(fixes):
            # half the rows with ISO times, half with Unix seconds; role column optional
            ts = (dt.datetime.fromtimestamp(f.t_s, dt.timezone.utc).isoformat().replace("+00:00", "Z")
                  if k % 2 else f"{f.t_s:.1f}")
            # ids as a field team writes them: a name, an MMSI, plain numbers
            did = {1: "buoy north", 2: "972000002"}.get(f.drifter_id, f.drifter_id)
            w.writerow([ts, did, f"{f.lat:.7f}", f"{f.lon:.7f}", f"{f.ve_mps:.4f}", f"{f.vn_mps:.4f}",
                        "" if f.role == "fit" and k % 3 == 0 else f.role])
        w.writerow(["garbage", "x", "1", "2", "3", "4", "fit"])      # a bad row: skipped, logged
    out = d / "out"
    p = subprocess.run([sys.executable, "-m", "valun", "flowfit", "--drifters", str(path), "--scenario",
                        "valun_bay", "--out", str(out), "--budget-s", "15"], cwd=REPO, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "bad rows skipped" in p.stderr
    return sc, out, json.loads(p.stdout.strip().splitlines()[-1])


def test_fit_json(outputs):
    sc, out, printed = outputs
    fit = json.loads((out / "fit.json").read_text())
    for k in ("E_d_mps", "validation_error_mps", "S_m", "S_validation_m", "D_m2s", "evaluations", "wall_s", "b"):
        assert k in fit
    assert fit["n_fit"] == 9 and fit["n_validation"] == 3
    ids = {d["id"] for d in fit["drifters"]}
    assert {"buoy north", "972000002", "3"} <= ids and len(ids) == 12
    assert len(fit["b"]) == 2 * (sc.flow.n_cp_bounded + sc.flow.n_cp_open)
    assert 0 < fit["E_d_mps"] < 0.2 and fit["S_m"] > 0
    assert sc.flow.D_min_m2s <= fit["D_m2s"] <= sc.flow.D_max_m2s
    assert printed["E_d_mps"] == pytest.approx(fit["E_d_mps"])
    assert (out / "flow.png").stat().st_size > 10_000


def test_cf_netcdf_read_by_xarray(outputs):
    xr = pytest.importorskip("xarray")
    sc, out, _ = outputs
    ds = xr.open_dataset(out / "flow.nc")
    try:
        assert ds.attrs["Conventions"] == "CF-1.8"
        assert ds["u"].attrs["standard_name"] == "eastward_sea_water_velocity"
        assert ds["v"].attrs["standard_name"] == "northward_sea_water_velocity"
        assert ds["u"].attrs["units"] == "m s-1"
        assert ds["lat"].attrs["standard_name"] == "latitude" and ds["lon"].attrs["standard_name"] == "longitude"
        assert "lat" in ds["u"].coords and "lon" in ds["u"].coords
        assert ds["u"].shape == (3, sc.grid.ny, sc.grid.nx)   # the window's start, middle and end of validity
        assert ds["crs"].attrs["grid_mapping_name"] == "transverse_mercator"
        assert np.datetime64(ds["time"].values[0], "s").astype(int) == int(sc.missions[0].start_s)
        # land is missing, sea has the field; lat/lon match the scenario frame
        u = ds["u"].values[0]
        assert np.all(np.isnan(u[~sc.grid.sea])) and np.all(np.isfinite(u[sc.grid.sea]))
        lat0, lon0 = sc.frame.to_latlon(sc.grid.x_centers_m[10], sc.grid.y_centers_m[20])
        assert float(ds["lat"].values[20, 10]) == pytest.approx(lat0, abs=1e-9)
        assert float(ds["lon"].values[20, 10]) == pytest.approx(lon0, abs=1e-9)
    finally:
        ds.close()


def test_several_windows_in_one_cf_file(tmp_path):
    xr = pytest.importorskip("xarray")
    from services.flow_fit.cf import write_flows_netcdf
    from services.flow_fit.fit import grid_spec
    from shared.messages import FlowField

    sc = load_scenario("valun_bay")
    g = sc.grid
    flows = [FlowField(t, grid_spec(sc), np.full(g.shape, 0.1 * k, np.float32), np.zeros(g.shape, np.float32),
                       E_d_mps=0.01 * k, D_m2s=0.5) for k, t in ((2, 1200.0), (1, 600.0))]
    write_flows_netcdf(tmp_path / "flows.nc", sc, flows)
    with xr.open_dataset(tmp_path / "flows.nc") as ds:
        assert ds["u"].shape == (6, g.ny, g.nx)   # each window at its start, middle and end of validity
        # sorted by validity time
        assert np.nanmax(ds["u"].values[0]) == pytest.approx(0.1) and np.nanmax(ds["u"].values[3]) == pytest.approx(0.2)
        assert list(ds["E_d"].values) == pytest.approx([0.01] * 3 + [0.02] * 3)
        assert ds["v"].attrs["standard_name"] == "northward_sea_water_velocity"

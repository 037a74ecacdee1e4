"""shared.config: every scenario key declared once (type, default, unit, range); a bad value
is an error naming the file, the section and the key; `valun scenario show` prints units."""
from __future__ import annotations

import dataclasses
import shutil

import pytest

from shared.config import SECTIONS, ConfigError, FlowConfig, parse_section
from shared.scenario import load_scenario, main, resolve_scenario_path

SRC = resolve_scenario_path("valun_bay")


def _variant(tmp_path, old: str, new: str):
    (tmp_path / "data").mkdir(exist_ok=True)
    shutil.copy(SRC.parent / "data" / "cres_coastline_gshhg_f.geojson", tmp_path / "data")
    text = SRC.read_text()
    assert old in text
    p = tmp_path / "bad.toml"
    p.write_text(text.replace(old, new, 1))
    return p


def test_every_option_is_declared_with_a_meaning_and_the_defaults_are_valid():
    for name, (cls, _) in SECTIONS.items():
        for f in dataclasses.fields(cls):
            assert f.metadata.get("doc"), f"[{name}] {f.name} has no one-line meaning"
        if all(f.default is not dataclasses.MISSING for f in dataclasses.fields(cls)):
            parse_section(cls, {}, f"[{name}]")   # the declared defaults pass their own checks


def test_typed_frozen_and_defaults_filled():
    sc = load_scenario("valun_bay")
    assert isinstance(sc.flow, FlowConfig) and sc.flow.T_u_s == 600.0 and sc.flow.min_fit_drifters == 3
    assert sc.hedac.replay_horizon_s == 7200.0      # not in the file: the declared default
    assert sc.truth.wind_mps == (-2.0, -3.0) and sc.truth.detection_prob is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.flow.T_u_s = 1.0  # type: ignore[misc]
    assert not hasattr(sc.flow, "get")              # no dict reads with a default of their own


@pytest.mark.parametrize("old,new,match", [
    ("T_u_s = 600.0", 'T_u_s = "ten minutes"', r"bad\.toml \[flow\] T_u_s: expected a number"),
    ("T_u_s = 600.0", "T_u_s = -5.0", r"\[flow\] T_u_s: -5.0 s is below the valid range \(>= 10.0 s\)"),
    ("n_cp_open = 8", "n_cp_open = 8.5", r"\[flow\] n_cp_open: expected an integer"),
    ("n_cp_open = 8", "n_cp_open = 8\nn_cp_typo = 3", r"\[flow\]: unknown key n_cp_typo"),
    ('D_estimator = "paper"', 'D_estimator = "magic"', r"\[flow\] D_estimator: 'magic' is not one of"),
    ('sensing = "per_image"', "sensing = 3", r"\[hedac\] sensing: expected a string"),
    ("speed_mps = 8.0", "speed_mps = 0.0", r"\[\[uavs\]\]\[0\] speed_mps: 0.0 m/s is below"),
    ("interval_s = 10.0", "interval_s = 10.0\n\n[wether]\nx = 1", r"unknown section wether"),
    ('category = "FV-DEBRIS"', 'category = "BOARD"', r"\[search\] category: unknown leeway category 'BOARD'"),
    ('time = "10:15"', 'time = "ten"', r"\[\[deployments\]\]\[0\] time: bad clock time"),
    ("wind_mps = [ -2.0, -3.0 ]", "wind_mps = [ -2.0 ]", r"\[truth\] wind_mps: expected 2 values"),
])
def test_bad_values_name_the_file_section_and_key(tmp_path, old, new, match):
    with pytest.raises(ConfigError, match=match):
        load_scenario(_variant(tmp_path, old, new))


def test_missing_required_key(tmp_path):
    with pytest.raises(ConfigError, match=r"\[camera\] footprint_w_m: required key is missing"):
        load_scenario(_variant(tmp_path, "footprint_w_m = 95.0", ""))


def test_scenario_show_prints_units_and_ranges(capsys):
    assert main(["show", "valun_bay"]) == 0
    out = capsys.readouterr().out
    for section in ("[flow]", "[hedac]", "[search]", "[detector]", "[[uavs]] #1", "[truth]"):
        assert section in out
    line = next(x for x in out.splitlines() if x.strip().startswith("T_u_s"))
    assert "600.0" in line and " s " in line and "flow update period" in line and ">=10" in line
    assert "replay_horizon_s" in out         # defaults are shown too


def test_scenario_show_reports_a_bad_file(tmp_path, capsys):
    p = _variant(tmp_path, "alpha = 5000.0", "alpha = -1.0")
    assert main(["show", str(p)]) == 2
    assert "[hedac] alpha" in capsys.readouterr().err

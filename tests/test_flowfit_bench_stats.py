"""The flow-fit bench's summary statistics: the Wilson interval of a coverage fraction
and the paired bootstrap interval of a ratio of means over truths."""
import numpy as np
import pytest

from services.flow_fit.bench import _paired_ratio_ci
from shared.scenario import wilson_interval, wilson_lower


def test_wilson_interval_matches_the_textbook_value():
    lo, hi = wilson_interval(8, 10)           # Wilson (1927); e.g. Newcombe 1998, table I: 0.490-0.943
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    assert wilson_lower(8, 10) == lo
    lo0, hi0 = wilson_interval(0, 24)
    assert lo0 == pytest.approx(0.0, abs=1e-12) and 0.13 < hi0 < 0.15
    with pytest.raises(ValueError):
        wilson_interval(1, 0)


def test_paired_ratio_interval_is_exact_for_proportional_methods_and_brackets_the_ratio():
    rng = np.random.default_rng(3)
    b = rng.uniform(5, 50, 16)
    assert _paired_ratio_ci(list(2 * b), list(b)) == pytest.approx([2.0, 2.0])   # pairing removes the truths' spread
    a = b * rng.uniform(0.7, 1.3, 16)
    lo, hi = _paired_ratio_ci(list(a), list(b))
    assert lo < a.mean() / b.mean() < hi
    assert _paired_ratio_ci([None, 1.0, 2.0], [1.0, 1.0, 1.0]) is not None          # a missing value is left out
    assert _paired_ratio_ci([1.0], [1.0]) is None


def test_accuracy_goals_read_the_ratio_of_means_and_the_worst_truth():
    from services.flow_fit.bench import accuracy_goals

    def ratio(mean, worst):
        return {"ratio_of_means": mean, "max": worst}

    ok = accuracy_goals({"position_error_10min_m": ratio(0.8, 1.2), "position_error_60min_m": ratio(0.7, 1.1),
                         "far_field_rmse_mps": ratio(0.5, 0.9)})
    assert all(ok.values())
    miss = accuracy_goals({"position_error_10min_m": ratio(0.79, 1.21), "position_error_60min_m": ratio(0.81, 1.0),
                           "far_field_rmse_mps": ratio(0.51, 0.6)})
    assert miss == {"position_10min_mean_ratio_le_0.8": True, "position_60min_mean_ratio_le_0.8": False,
                    "position_10min_worst_ratio_le_1.2": False, "position_60min_worst_ratio_le_1.2": True,
                    "far_field_ratio_le_0.5": False}


def _truth(scale: float, ranks10, ranks60, extra: bool = False) -> dict:
    def m(f):
        return {"validation_velocity_rmse_mps": 0.01 * f, "position_error_10min_m": 8.0 * f,
                "position_error_60min_m": 50.0 * f, "far_field_rmse_mps": 0.05 * f, "wall_s": 5.0}
    methods = {"idw": m(scale), "default": m(0.9 * scale), "bound_truth_steady": m(0.5 * scale)}
    if extra:
        methods["paper"] = m(2.0)
    return {"methods": methods, "uncertainty": {"default_field_D_field": {"ranks_10min": ranks10,
                                                                          "ranks_60min": ranks60}}}


def test_summarize_pools_truths_of_several_files_over_the_methods_they_share(tmp_path):
    import json

    from services.flow_fit.bench import _summarize_files, summarize

    a = {"bench": "flowfit", "first_truth": 0, "per_truth": [_truth(1.0, [0.1, 0.6], [0.3, 0.95], extra=True)]}
    b = {"bench": "flowfit", "first_truth": 32, "per_truth": [_truth(2.0, [0.4, 0.8], [0.55, 0.2])]}
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps(a))
    pb.write_text(json.dumps(b))
    out = tmp_path / "pooled.json"
    assert _summarize_files([str(pa), str(pb)], str(out)) == 0
    doc = json.loads(out.read_text())
    assert doc["truths"] == 2 and [s["first_truth"] for s in doc["summarized_from"]] == [0, 32]
    assert "paper" not in doc["summary"]                       # only in one file: not summarised
    r = doc["ratio_to_idw"]["default"]["position_error_60min_m"]
    assert r["ratio_of_means"] == pytest.approx(0.9) and r["max"] == pytest.approx(0.9)
    c = doc["calibration"]["default_field_D_field"]
    assert c["samples"] == 4 and c["inside_50_10min"] == pytest.approx(0.5) and c["inside_90_60min"] == 0.75
    assert doc["goals_on_bounds"]["bound_truth_steady"]["position_60min_mean_ratio_le_0.8"] is True
    assert doc["goals"]["position_60min_mean_ratio_le_0.8"] is False
    assert summarize(a["per_truth"] + b["per_truth"])["goals"] == doc["goals"]
    assert doc["summarized_from"][0]["paper_budget_s"] is None   # the run's conditions kept per source
    # runs that gave the paper's PSO different budgets are not one "paper" row
    a60 = {**a, "paper_budget_s": 60.0}
    a600 = {**a, "paper_budget_s": 600.0, "first_truth": 8}
    pa.write_text(json.dumps(a60))
    pb.write_text(json.dumps(a600))
    with pytest.raises(SystemExit, match="budgets"):
        _summarize_files([str(pa), str(pb)], None)
    # a pooled file pooled again keeps its sources' conditions
    pb.write_text(json.dumps({**a600, "first_truth": 16}))
    pooled_again = tmp_path / "pooled600.json"
    assert _summarize_files([str(pb)], str(pooled_again)) == 0
    with pytest.raises(SystemExit, match="budgets"):
        _summarize_files([str(pa), str(pooled_again)], None)
    doc2 = json.loads(pooled_again.read_text())
    assert doc2["summarized_from"][0]["paper_budget_s"] == 600.0
    # runs with different [flow] settings (--flow-set) are not one "default" row
    pa.write_text(json.dumps({**a, "flow_set": ["fit_small_scale_sigma_mps=0.01"]}))
    pb.write_text(json.dumps(b))
    with pytest.raises(SystemExit, match="settings"):
        _summarize_files([str(pa), str(pb)], None)
    pa.write_text(json.dumps({**a, "flow": {"fit_idw_weight": 0.5}}))     # a changed default: the resolved [flow]
    pb.write_text(json.dumps({**b, "flow": {"fit_idw_weight": 0.25}}))
    with pytest.raises(SystemExit, match="settings"):
        _summarize_files([str(pa), str(pb)], None)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"bench": "strategies"}))
    with pytest.raises(SystemExit):
        _summarize_files([str(bad)], None)


def test_velocity_correlation_of_a_wave_is_the_cosine_of_the_lag():
    from types import SimpleNamespace

    from services.flow_fit.bench import velocity_correlation
    n, cell = 400, 20.0
    x = (np.arange(n) + 0.5) * cell
    X, Y = np.meshgrid(x, x)
    lam = 1600.0
    u = np.cos(2 * np.pi * X / lam) * np.cos(2 * np.pi * Y / lam)    # correlated the same way along both axes
    grid = SimpleNamespace(sea=np.ones((n, n), bool), cell_m=cell)
    c = velocity_correlation(grid, u, u.copy(), lags_m=(0.0, 200.0, 400.0, 800.0))
    assert c["0"] == pytest.approx(1.0)
    for lag in (200.0, 400.0, 800.0):
        assert c[f"{lag:g}"] == pytest.approx(np.cos(2 * np.pi * lag / lam), abs=0.05)   # a finite overlap


def test_truth_parts_of_the_scenario_truth_add_up(tmp_path):
    from services.flow_fit.bench import truth_parts_main
    from shared.scenario import load_scenario

    sc = load_scenario("valun_bay")
    d = truth_parts_main(sc, 0, 1, "A", sc.missions[0].start_s)
    far = d["far_field_mean_rms_mps"]
    assert set(far) == {"total", "circulation", "eddy", "random", "tide"}
    assert 0.0 < far["random"] < far["total"] and far["circulation"] > 0.0
    corr = d["random_velocity_correlation_mean"]
    assert 0.7 < corr["100"] <= 1.0 and abs(corr["500"]) < 0.2      # the 250 m random current decorrelates


def test_markdown_writes_the_docs_tables_from_a_summary_and_bolds_a_missed_goal(tmp_path):
    import json

    from services.flow_fit.bench import _summarize_files, markdown, summarize

    per = [_truth(1.0, [0.1, 0.6], [0.3, 0.95], extra=True), _truth(2.0, [0.4, 0.8], [0.55, 0.2], extra=True)]
    per[0]["truth"] = {"seed": 7}
    for p in per:
        p["validation_nearest_fit_m"] = [300.0, 700.0]
    doc = {"per_truth": per, "first_truth": 0, "truths": 2, "flow": {"fit_idw_weight": 0.5}, **summarize(per)}
    text = markdown(doc, paper_budget_s=60.0)
    rows = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines() if line.startswith("| ")}
    assert "2 truths" in text and "fit_idw_weight 0.5" in text
    assert "0.0135 ± 0.0064" in rows["**default (surrogate + correction, blended with IDW by `fit_idw_weight`)**"]
    assert "(PSO on full solves, 60 s)" in text                            # the paper row names its budget
    assert "0.90 (0.90..0.90)" in rows["**default (surrogate + correction, blended with IDW by `fit_idw_weight`)**"]
    # the goals: the default's ratio 0.9 misses the 0.8 mean goal (bold), the bound's 0.5 meets it
    assert rows["10 min, mean <= 0.8"].split(" | ")[1:] == ["**0.90**", "0.50 |"]
    # the calibration goal: the largest deviation of the four cells (here the 60-min 90 % region, 0.75)
    assert rows["calibration, largest deviation from nominal <= 0.1"].split(" | ")[1:] == ["**0.150**", "- |"]
    # by validation drifter: the first (ranks 0.1, 0.4 at 10 min; 0.3, 0.55 at 60) and the second
    assert rows["one field held, drifter 1 (300 m)"].split(" | ")[1:] == ["1.00", "1.00", "0.50", "1.00 |"]
    assert rows["one field held, drifter 2 (700 m)"].split(" | ")[1:] == ["0.00", "1.00", "0.50", "0.50 |"]
    assert rows["seed 7"].startswith("| seed 7 | 7.2 / - / 8.0 |")            # per truth, missing values as "-"
    # the same tables from --summarize's --markdown
    p, md = tmp_path / "a.json", tmp_path / "a.md"
    p.write_text(json.dumps({"bench": "flowfit", "first_truth": 0, "paper_budget_s": 60.0, "per_truth": per}))
    assert _summarize_files([str(p)], None, str(md)) == 0
    assert md.read_text().split("\n", 2)[2] == text.split("\n", 2)[2]    # the same but the sources lines

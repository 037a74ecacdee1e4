"""``valun bench strategies``: HEDAC against the IAMSAR patterns on ``valun simulate``
(the live GCS station in-process), over paired seeds and a set of cases.

Paired: for a seed, every strategy searches for the same targets (drawn from the seed),
in the same truth flow and weather, with the same flow estimates, wind estimates and
leeway; only the controller differs (the capture-success and detection draws come from
the same seeded stream, consumed in flight order, so they are paired in distribution,
not draw by draw). Cases (``CASES``): the paper's mission 1 (plus pattern, 300 m); its
failing camera (UAV 2 at 10 % image success); targets drawn from the uncertainty (an
800 m last-known-position circle, 10 targets uniform in it); the true detection
probability below the modelled r (0.5 for 0.68) on that circle; a wind estimate with a
realistic error (speed bias +1 m/s, direction bias 30 deg, 0.5 m/s noise per report); one
UAV; and 1000 targets drawn from the paper's initial distribution (the RA-L study's
measure, no ceiling at four).

Per case and strategy: detected fraction at 5, 10, 15, 25 min of search; the area under
the detected-fraction curve over the search (AUC, normalised by its duration: the mean
detected fraction over time, 1 = every target found at once); the times to 50 % and 90 %
of the targets (seeds that never reach it count as the search duration: censored, and
their share is reported); eta at the end against the detected fraction; and for HEDAC
minus each baseline the paired difference of every metric with a 95 % paired t-interval
and a 95 % paired-bootstrap percentile interval (10 000 resamples of the seeds), plus the
ratio of mean AUCs with its bootstrap interval. ``auc_reach_bound``: the AUC if every
target were found the moment a UAV flying straight from its launch point at its speed
could first have it inside the footprint's circumscribed circle (truth positions; an
upper bound no strategy can pass), and its ratio to the best baseline: the largest
HEDAC/baseline ratio the case allows.

Runs go to a JSON-lines file as they finish (``--runs``; ``--resume`` skips what is
there), the summary to ``--out`` and the plot (detected fraction against search time,
mean and 95 % t-band over seeds, one panel per case) to ``--plot``. ``--workers`` (at most
2 here) processes, each running whole (case, seed) jobs; the per-case presearch (flow
windows, leeway, the station evolved to the search start) is computed once and cached
under ``--cache-dir``.

``--detector``: detector in the loop: every successful image is rendered
(shared.render) and the shipped detector (services.detector) decides which
targets are found, instead of a draw with the true detection probability.

The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

CASES: dict[str, dict] = {
    "mission1": {"targets": "plus"},
    "failing_camera": {"targets": "plus", "capture_success": {2: 0.1}},
    "uncertainty": {"targets": "uniform", "radius_m": 800.0, "n_targets": 10},
    "recall_below_model": {"targets": "uniform", "radius_m": 800.0, "n_targets": 10, "detection_prob": 0.5,
                           "recall": 0.68},
    "wind_error": {"targets": "uniform", "radius_m": 800.0, "n_targets": 10, "wind_error": (1.0, 30.0, 0.5)},
    "one_uav": {"targets": "uniform", "radius_m": 800.0, "n_targets": 10, "uavs": (1,)},
    "many_targets": {"targets": "uniform", "n_targets": 1000},
}
STRATEGY_ORDER = ("hedac", "lawnmower", "expanding_square", "adaptive")
AT_MIN = (5, 10, 15, 25)


def case_scenario(sc, case: dict, mission_id: int = 1):
    from simulators.mission.run import variant

    return variant(sc, radius_m=case.get("radius_m"), n_targets=case.get("n_targets"), uavs=case.get("uavs"),
                   detection_prob=case.get("detection_prob"), recall_override=case.get("recall"),
                   wind_error=case.get("wind_error"), mission_id=mission_id)


# --------------------------------------------------------------------------------------
# metrics of one run
# --------------------------------------------------------------------------------------

def run_metrics(r: dict, duration_s: float) -> dict:
    """The per-run figures from first-detection times (s after the search start)."""
    n = r["targets_total"]
    t = np.array([math.inf if d is None else float(d) for d in r["first_detection_s"]])
    frac_at = {f"found_{m}min": float(np.mean(t <= 60.0 * m)) for m in AT_MIN}
    auc = float(np.mean(np.clip(duration_s - t, 0.0, duration_s)) / duration_s) if n else 0.0
    srt = np.sort(t)
    out = {**frac_at, "auc": auc, "detected_fraction": r["detected_fraction"], "eta_final": r["eta_final"],
           "eta_minus_detected": r["eta_final"] - r["detected_fraction"]}
    for q in (50, 90):
        k = max(0, int(math.ceil(q / 100.0 * n)) - 1)
        tq = float(srt[k]) if n and math.isfinite(srt[k]) else math.inf
        out[f"t{q}_s"] = min(tq, duration_s)
        out[f"t{q}_reached"] = bool(math.isfinite(tq))
    return out


def curve(r: dict, t_grid: np.ndarray) -> np.ndarray:
    t = np.array([math.inf if d is None else float(d) for d in r["first_detection_s"]])
    return (t[None, :] <= t_grid[:, None]).mean(axis=1) if len(t) else np.zeros(len(t_grid))


# --------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------

def t_interval(d: np.ndarray) -> tuple[float, float]:
    from scipy import stats

    n = len(d)
    if n < 2:
        return (math.nan, math.nan)
    se = float(np.std(d, ddof=1)) / math.sqrt(n)
    h = float(stats.t.ppf(0.975, n - 1)) * se
    m = float(np.mean(d))
    return (m - h, m + h)


def bootstrap(a: np.ndarray, b: np.ndarray, n_boot: int = 10000, seed: int = 0) -> dict:
    """Paired bootstrap over seeds: percentile 95 % intervals of mean(a - b) and mean(a)/mean(b)."""
    rng = np.random.default_rng(seed)
    n = len(a)
    idx = rng.integers(0, n, size=(n_boot, n))
    ma, mb = a[idx].mean(axis=1), b[idx].mean(axis=1)
    diff = ma - mb
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(mb > 0, ma / mb, np.nan)
    ratio = ratio[np.isfinite(ratio)]
    return {"diff_ci95_bootstrap": [float(np.percentile(diff, 2.5)), float(np.percentile(diff, 97.5))],
            "ratio_ci95_bootstrap": ([float(np.percentile(ratio, 2.5)), float(np.percentile(ratio, 97.5))]
                                     if len(ratio) else [math.nan, math.nan])}


def summarize_case(runs: dict[str, dict[int, dict]], duration_s: float) -> dict:
    """runs[strategy][seed] = run record; only seeds every strategy has are paired."""
    strategies = [s for s in STRATEGY_ORDER if s in runs]
    seeds = sorted(set.intersection(*(set(runs[s]) for s in strategies))) if strategies else []
    out: dict = {"n_seeds_paired": len(seeds), "seeds": seeds, "strategies": {}, "hedac_minus": {}}
    if not seeds:
        return out
    met = {s: [run_metrics(runs[s][k], duration_s) for k in seeds] for s in strategies}
    keys = [k for k in met[strategies[0]][0] if not k.endswith("_reached")]
    for s in strategies:
        rows = met[s]
        d = {k: float(np.mean([x[k] for x in rows])) for k in keys}
        d.update({f"{k}_ci95_t": list(t_interval(np.array([x[k] for x in rows]))) for k in ("auc", "detected_fraction")})
        for q in (50, 90):
            d[f"t{q}_reached_fraction"] = float(np.mean([x[f"t{q}_reached"] for x in rows]))
        d["targets_total"] = runs[s][seeds[0]]["targets_total"]
        d["targets_detected_mean"] = float(np.mean([runs[s][k]["targets_detected"] for k in seeds]))
        d["step_ms_median"] = float(np.median([runs[s][k]["compute_ms_per_step"]["step"]["median"] for k in seeds]))
        d["search_s_total_per_run"] = float(np.mean([sum(u["search_s"] for u in runs[s][k]["uavs"]) for k in seeds]))
        out["strategies"][s] = d
    if "hedac" in met:
        for b in strategies:
            if b == "hedac":
                continue
            cmp_: dict = {}
            for k in keys:
                a = np.array([x[k] for x in met["hedac"]])
                c = np.array([x[k] for x in met[b]])
                bs = bootstrap(a, c, seed=len(seeds))
                cmp_[k] = {"mean_diff": float(np.mean(a - c)), "diff_ci95_t": list(t_interval(a - c)),
                           "diff_ci95_bootstrap": bs["diff_ci95_bootstrap"]}
                if k == "auc":
                    cmp_[k]["ratio"] = float(a.mean() / c.mean()) if c.mean() > 0 else None
                    cmp_[k]["ratio_ci95_bootstrap"] = bs["ratio_ci95_bootstrap"]
            out["hedac_minus"][b] = cmp_
        base = {b: out["strategies"][b]["auc"] for b in strategies if b != "hedac"}
        if base:
            best = max(base, key=base.get)
            out["best_baseline"] = best
            out["hedac_auc_over_best_baseline"] = (out["strategies"]["hedac"]["auc"] / base[best]
                                                   if base[best] > 0 else None)
    reach = [runs[strategies[0]][k].get("reachable_s") for k in seeds]
    if all(r is not None for r in reach):
        # the reach bound: every target found the moment a UAV flying straight from launch
        # could first image it; no strategy's AUC can exceed it
        bound = float(np.mean([run_metrics({**runs[strategies[0]][k], "first_detection_s": reach[i]},
                                           duration_s)["auc"] for i, k in enumerate(seeds)]))
        out["auc_reach_bound"] = bound
        if out.get("best_baseline"):
            b = out["strategies"][out["best_baseline"]]["auc"]
            out["auc_reach_bound_over_best_baseline"] = bound / b if b > 0 else None
    return out


# --------------------------------------------------------------------------------------
# running
# --------------------------------------------------------------------------------------

_SC = {}


def _job(args: tuple) -> list[dict]:
    """One (case, seed): every strategy; returns compact run records."""
    case_name, seed, strategies, flow, cache_dir, duration_s, scenario_name, detector = args
    from shared.scenario import load_scenario
    from simulators.mission.run import prepare, run_seed

    if scenario_name not in _SC:
        _SC[scenario_name] = load_scenario(scenario_name)
    case = CASES[case_name]
    sc = case_scenario(_SC[scenario_name], case)
    prep = prepare(sc, 1, flow, "estimate", None, Path(cache_dir) if cache_dir else None, need_potential=True)
    det = None
    if detector:
        from simulators.mission.detect_loop import DetectorInLoop

        det = DetectorInLoop(sc, seed)
    out = []
    for s in strategies:
        r = run_seed(prep, s, seed, case.get("targets", "uniform"), case.get("capture_success", 1.0), 60.0,
                     duration_s, detector=det)
        for u in r["uavs"]:
            u.pop("track", None)
        r.pop("timeline", None)
        r["case"] = case_name
        r["flow_source"] = prep.flow_label
        out.append(r)
    return out


def _read_runs(path: Path) -> list[dict]:
    out = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                pass
    return out


def plot(summary: dict, runs: list[dict], path: Path, duration_s: float) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = [c for c in summary["cases"] if summary["cases"][c]["n_seeds_paired"]]
    if not cases:
        return
    ncol = min(4, len(cases))
    nrow = int(math.ceil(len(cases) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.4 * nrow), squeeze=False)
    t_grid = np.linspace(0.0, duration_s, 101)
    colors = {"hedac": "C3", "lawnmower": "C0", "expanding_square": "C2", "adaptive": "C1"}
    for ax, c in zip(axes.ravel(), cases):
        seeds = set(summary["cases"][c]["seeds"])
        for s in STRATEGY_ORDER:
            rs = [r for r in runs if r["case"] == c and r["strategy"] == s and r["seed"] in seeds]
            if not rs:
                continue
            Y = np.array([curve(r, t_grid) for r in rs])
            m = Y.mean(axis=0)
            if len(rs) > 1:
                from scipy import stats
                h = stats.t.ppf(0.975, len(rs) - 1) * Y.std(axis=0, ddof=1) / math.sqrt(len(rs))
            else:
                h = np.zeros_like(m)
            auc = summary["cases"][c]["strategies"][s]["auc"]
            ax.plot(t_grid / 60.0, m, color=colors[s], label=f"{s} (AUC {auc:.2f})")
            ax.fill_between(t_grid / 60.0, np.clip(m - h, 0, 1), np.clip(m + h, 0, 1), color=colors[s], alpha=0.2)
        ax.set_title(f"{c} (n={len(seeds)})", fontsize=9)
        ax.set_xlabel("search time (min)")
        ax.set_ylabel("detected fraction")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    for ax in axes.ravel()[len(cases):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(summary: dict) -> str:
    """The summary as markdown tables (docs/gcs.md): one row per case and strategy, and the
    HEDAC-minus-baseline AUC differences with their intervals."""
    rows = ["| case | seeds | strategy | found 5 / 10 / 15 / 25 min | AUC (95 % t-CI) | t50 / t90 (s; reached) | "
            "eta end - found |", "|---|---|---|---|---|---|---|"]
    diffs = ["| case | HEDAC - baseline | AUC difference (95 % t-CI; bootstrap) | AUC ratio (bootstrap 95 %) |",
             "|---|---|---|---|"]
    for c, v in summary["cases"].items():
        if not v.get("n_seeds_paired"):
            continue
        for s, d in v["strategies"].items():
            lo, hi = d["auc_ci95_t"]
            rows.append(f"| {c} | {v['n_seeds_paired']} | {s} | "
                        + " / ".join(f"{d[f'found_{m}min']:.2f}" for m in AT_MIN)
                        + f" | {d['auc']:.3f} ({lo:.3f}..{hi:.3f}) | {d['t50_s']:.0f} ({d['t50_reached_fraction']:.0%}) / "
                        f"{d['t90_s']:.0f} ({d['t90_reached_fraction']:.0%}) | {d['eta_minus_detected']:+.3f} |")
        for b, cm in v.get("hedac_minus", {}).items():
            a = cm["auc"]
            t, bs, rb = a["diff_ci95_t"], a["diff_ci95_bootstrap"], a.get("ratio_ci95_bootstrap") or [math.nan] * 2
            ratio = a.get("ratio")
            diffs.append(f"| {c} | {b} | {a['mean_diff']:+.3f} ({t[0]:+.3f}..{t[1]:+.3f}; {bs[0]:+.3f}..{bs[1]:+.3f}) | "
                         + ("n/a" if ratio is None else f"{ratio:.2f}x ({rb[0]:.2f}..{rb[1]:.2f})") + " |")
    bounds = ["| case | best baseline | HEDAC / best (AUC) | reach bound / best (the most any strategy could get) |",
              "|---|---|---|---|"]
    for c, v in summary["cases"].items():
        if v.get("best_baseline") and v.get("auc_reach_bound_over_best_baseline"):
            bounds.append(f"| {c} | {v['best_baseline']} | {v['hedac_auc_over_best_baseline']:.2f}x | "
                          f"{v['auc_reach_bound_over_best_baseline']:.2f}x |")
    return "\n".join(rows) + "\n\n" + "\n".join(diffs) + "\n\n" + "\n".join(bounds) + "\n"


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="valun bench strategies", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma list of {', '.join(CASES)}")
    ap.add_argument("--strategies", default=",".join(STRATEGY_ORDER))
    ap.add_argument("--seeds", default="1..40", help="A..B inclusive")
    ap.add_argument("--flow", choices=("auto", "fit", "truth"), default="truth",
                    help="flow estimate (default truth: the truth current sampled per T_u window, shared by "
                         "all seeds; fit: the default flow fit per window, cached per case)")
    ap.add_argument("--duration-s", type=float, default=None, help="search duration (default: the mission's)")
    ap.add_argument("--workers", type=int, default=1, help="processes (at most 2 on a shared machine)")
    ap.add_argument("--cache-dir", default=None, help="presearch cache (default: valun simulate's)")
    ap.add_argument("--runs", type=Path, default=None, help="JSON lines of every run (default: beside --out)")
    ap.add_argument("--resume", action="store_true", help="skip the (case, seed) already in --runs")
    ap.add_argument("--out", type=Path, default=None, help="summary JSON (default: stdout)")
    ap.add_argument("--plot", type=Path, default=None, help="PNG of detected fraction against search time")
    ap.add_argument("--detector", action="store_true", help="detector in the loop (render + detect every image)")
    ap.add_argument("--summarize-only", action="store_true", help="only summarise --runs")
    ap.add_argument("--markdown", type=Path, default=None, help="also write the summary as markdown tables")
    args = ap.parse_args(argv)
    from simulators.mission.run import default_cache_dir

    a, _, b = args.seeds.partition("..")
    seeds = list(range(int(a), int(b or a) + 1))
    cases = [c for c in args.cases.split(",") if c]
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        print(f"valun bench strategies: unknown case(s) {unknown}", file=sys.stderr)
        return 2
    strategies = [s for s in args.strategies.split(",") if s]
    runs_path = args.runs or (args.out.with_suffix(".runs.jsonl") if args.out else Path("/tmp/valun_bench_runs.jsonl"))
    cache = args.cache_dir or str(default_cache_dir())
    from shared.scenario import load_scenario

    sc = load_scenario(args.scenario)
    duration = args.duration_s or sc.mission(1).duration_s
    done = {(r["case"], r["seed"]) for r in _read_runs(runs_path)} if args.resume else set()
    if not args.resume and not args.summarize_only and runs_path.exists():
        runs_path.unlink()
    jobs = [(c, s, strategies, args.flow, cache, args.duration_s, args.scenario, args.detector)
            for s in seeds for c in cases if (c, s) not in done]
    t0 = time.perf_counter()
    if jobs and not args.summarize_only:
        # prepare every case once in this process first (the workers then read the cache)
        from simulators.mission.run import prepare
        for c in cases:
            prepare(case_scenario(sc, CASES[c]), 1, args.flow, "estimate", None, Path(cache), need_potential=True)
        workers = max(1, min(int(args.workers), 2))
        with open(runs_path, "a") as f:
            if workers == 1:
                it = map(_job, jobs)
                pool = None
            else:
                pool = mp.get_context("fork").Pool(workers)
                it = pool.imap_unordered(_job, jobs)
            for n, recs in enumerate(it, 1):
                for r in recs:
                    f.write(json.dumps(r, default=lambda o: o.item() if hasattr(o, "item") else str(o)) + "\n")
                f.flush()
                print(f"[{n}/{len(jobs)}] {recs[0]['case']} seed {recs[0]['seed']}: "
                      + " ".join(f"{r['strategy']} {r['targets_detected']}/{r['targets_total']}" for r in recs)
                      + f" ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
            if pool is not None:
                pool.close()
                pool.join()
    runs = [r for r in _read_runs(runs_path) if r["case"] in cases]
    summary = {"scenario": sc.name, "mission": 1, "flow": args.flow, "detector_in_loop": args.detector,
               "seeds_requested": f"{seeds[0]}..{seeds[-1]}", "duration_s": duration,
               "ci_method": "paired t-interval (95 %) and paired bootstrap percentile (95 %, 10000 resamples of seeds)",
               "auc_definition": "mean over the search of the detected fraction (integral / duration)",
               "command": "valun bench strategies " + " ".join(argv),
               "cases_definition": {c: {k: (v if not isinstance(v, dict) else {str(a): b for a, b in v.items()})
                                        for k, v in CASES[c].items()} for c in cases},
               "wall_s": time.perf_counter() - t0, "cases": {}}
    for c in cases:
        by: dict[str, dict[int, dict]] = {}
        for r in runs:
            if r["case"] == c:
                by.setdefault(r["strategy"], {})[r["seed"]] = r
        summary["cases"][c] = summarize_case(by, duration)
        if by:
            any_run = next(iter(next(iter(by.values())).values()))
            summary["cases"][c].update(recall_modelled=any_run["recall_modelled"],
                                       detection_prob_true=any_run["detection_prob_true"],
                                       flow_source=any_run.get("flow_source"))
    text = json.dumps(summary, indent=1, default=lambda o: o.item() if hasattr(o, "item") else str(o))
    if args.out:
        args.out.write_text(text)
    else:
        print(text)
    if args.plot:
        plot(summary, runs, args.plot, duration)
    if args.markdown:
        args.markdown.write_text(markdown(summary))
    return 0

"""The recall r the GCS's sensing model uses, chosen for the camera in use.

The shipped detector's measured figures travel with its weights
(services/detector/weights/metrics.json, written by ``valun detector eval``):
``recall_conditions`` is a table of board recall per flight condition (render width px,
altitude m, sea state; rows measured under a declared glint or clutter, shared.render.named_conditions,
are chosen only when asked for: ``choose_recall(..., glint=, clutter=)``), ``boards`` (full resolution) and ``boards_sim`` (the simulator's
width) the test split at 75 m. ``choose_recall`` (pure) picks the row for the images the
detector is given and returns the lower end of its 95 % Wilson score interval (E. B. Wilson, J. Am. Stat.
Assoc. 22, 1927, 209-212), so a small set
that found every board does not make one image certain (r = 1 would zero m under every
footprint). ``sensing_recall`` is the adapter: it reads the file once (the GCS service
and ``valun simulate`` call it at start) and applies the configured or command-line
override (``[detector] recall_override``, ``valun gcs --recall``): for real imagery use
the recall measured on your own labelled set (``valun detector eval --yolo DIR``); the
paper's YOLOv8 measured 0.68 on its field images.

Row choice: the rows of the nearest image width (relative difference), then the nearest
altitude (the ground sampling distance scales with altitude / width, so the two are
compared as that ratio), then the sea state asked for, else ``mixed``. With no table:
``boards`` / ``boards_sim`` by width; with no file: ``[detector] recall``.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shared.scenario import REPO_ROOT, Scenario, wilson_lower


@dataclass(frozen=True)
class RecallChoice:
    r: float                 # the sensing model's recall (Wilson lower bound of the row)
    source: str              # where it came from, for logs and the run's metrics
    measured: float = math.nan   # the row's raw recall
    tp: int = 0
    n_gt: int = 0
    width_px: int = 0
    altitude_m: float = math.nan
    sea_state: str = ""


def _rows(metrics: dict[str, Any]) -> list[dict]:
    rows = list((metrics.get("recall_conditions") or {}).get("rows") or [])
    if rows:
        return [r for r in rows if r.get("n_gt")]
    out = []
    for key in ("boards", "boards_sim"):
        b = metrics.get(key)
        if not b:
            continue
        w = b.get("width_px") or (metrics.get("full_res") or {}).get("width_px")
        if w and b.get("n_gt"):
            out.append({"width_px": int(w), "altitude_m": 75.0, "sea_state": "mixed", "tp": int(b["tp"]),
                        "n_gt": int(b["n_gt"]), "recall": b.get("recall")})
    return out


def choose_recall(metrics: dict[str, Any], width_px: int, altitude_m: float, sea_state: str = "mixed",
                  fallback: float = 0.68, glint: str = "mixed", clutter: str = "mixed") -> RecallChoice:
    """The recall row for images ``width_px`` wide taken from ``altitude_m`` in ``sea_state``
    (see the module doc); ``fallback`` when the metrics hold no usable row. Rows measured
    under a declared glint or clutter (shared.render.named_conditions) serve only when
    asked for (``glint``, ``clutter``; rows without the field are ``mixed``). Pure."""
    rows = _rows(metrics)
    if not rows:
        return RecallChoice(float(fallback), "configured [detector] recall (no measured table)")
    look = [r for r in rows if r.get("glint", "mixed") == glint and r.get("clutter", "mixed") == clutter]
    rows = look or [r for r in rows if r.get("glint", "mixed") == "mixed" and r.get("clutter", "mixed") == "mixed"] \
        or rows
    dw = {id(r): abs(math.log(r["width_px"] / width_px)) for r in rows}
    best_w = min(dw.values())
    rows = [r for r in rows if dw[id(r)] <= best_w + 1e-9]
    gsd = lambda r: float(r["altitude_m"]) / float(r["width_px"])  # noqa: E731  (m per px, up to a constant)
    target = altitude_m / width_px
    da = {id(r): abs(math.log(gsd(r) / target)) for r in rows}
    best_a = min(da.values())
    rows = [r for r in rows if da[id(r)] <= best_a + 1e-9]
    row = next((r for r in rows if r["sea_state"] == sea_state), None) or \
        next((r for r in rows if r["sea_state"] == "mixed"), rows[0])
    tp, n = int(row["tp"]), int(row["n_gt"])
    return RecallChoice(wilson_lower(tp, n),
                        f"measured {tp}/{n} boards at {row['width_px']} px, {row['altitude_m']:g} m, "
                        f"{row['sea_state']} sea (95 % Wilson lower bound)",
                        float(row["recall"]) if row.get("recall") is not None else tp / n, tp, n,
                        int(row["width_px"]), float(row["altitude_m"]), str(row["sea_state"]))


def load_metrics(scenario: Scenario) -> dict[str, Any]:
    """The shipped model's metrics (``[detector] recall_source``); {} when absent or unreadable."""
    p = Path(scenario.detector.recall_source)
    p = p if p.is_absolute() else REPO_ROOT / p
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return {}


def flown_altitude_m(scenario: Scenario, mission_id: int | None = None) -> float:
    """The search altitude of the mission's UAVs (the lowest when they differ: its recall
    is chosen, the least favourable for the rows measured above 75 m is still the table's)."""
    ids = scenario.mission(mission_id).uavs if mission_id is not None else tuple(u.id for u in scenario.uavs)
    alts = [scenario.uav(i).altitude_m for i in ids] or [scenario.camera.nominal_altitude_m]
    return float(min(alts))


def sensing_recall(scenario: Scenario, mission_id: int | None = None, image_w_px: int | None = None,
                   override: float | None = None, metrics: dict[str, Any] | None = None) -> RecallChoice:
    """r for the camera in use: ``override`` (the GCS --recall option), else
    ``[detector] recall_override``, else the measured row for the images the detector is
    given (``image_w_px``, default ``[detector] image_w_px`` or ``camera.render_w_px``)."""
    det = scenario.detector
    if override is not None:
        return RecallChoice(float(override), "operator override (--recall)")
    if det.recall_override is not None:
        return RecallChoice(det.recall_override, "scenario [detector] recall_override")
    w = int(image_w_px or det.image_w_px or scenario.camera.render_w_px)
    m = load_metrics(scenario) if metrics is None else metrics
    return choose_recall(m, w, flown_altitude_m(scenario, mission_id), det.sea_state, det.recall,
                         glint=det.glint, clutter=det.clutter)

"""``valun flow-fit``: the remote workstation's flow-fit service.

    valun flow-fit --scenario S --state-dir DIR [--budget-s S] [--t-u-s S] [--min-fit N]
                   [--method tr-lsq|paper]

- Subscribes to every drifter's fixes (``keys.drifter_fix('*')``, DrifterFix) and keeps
  each drifter's recent history.
- Every T_u (flow.T_u_s) of mission time, at whole multiples of T_u, the windows core
  (services/flow_fit/windows.py, also run in-process by ``valun simulate``) estimates the
  flow (services.flow_fit.fit.estimate_flow, ``--method``: the default trust-region
  least squares with correction and spread, or the paper's PSO) on the fixes of the
  sample window (``sample_window_s``), warm-started from the previous window, measures
  the drift error S of the previous field (drifters integrated from their positions at
  t - T_u), the paper's scalar D and the per-cell D field (services.flow_fit
  .uncertainty.diffusion_for_fit, from the spread and the drift errors), the growth
  exponent of D past T_u (the field it published flow.growth_lag_s ago, its fitting
  drifters advected from then to t, against the previous field's over T_u:
  shared.drift.growth_exponent; ballistic 2 until it has published a field that old),
  and publishes the FlowField (with u_std_mps / v_std_mps / D_field_m2s /
  D_growth_exponent) on ``keys.flow_field`` on scenario.grid with ``publish_state``
  (late joiners get it).
- Bad windows (too few usable fitting drifters, drifters on land/outside, NaN or absurd
  velocities, a fit that fails) are reported: the last good field is re-published with
  the window's status and detail in FlowField.status/detail, and in the ServiceStatus;
  before any good field exists only the ServiceStatus tells.
- The last good fit (b, field, Newton solutions, figures) is checkpointed in
  ``--state-dir`` with the fields published within the growth lag and the fixes kept
  (``FlowWindows.history_arrays``); a restarted service re-publishes the fit, warm-starts
  from it and measures S and D's growth exponent at its next window from the history.
- ServiceStatus on ``keys.status('flow-fit')`` every ``--status-interval`` wall seconds.
Mission time comes from VALUN_CLOCK (MissionClock.from_env).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import threading
from pathlib import Path

import numpy as np

from shared.bus import Bus
from shared.clock import MissionClock, follow_clock
from shared.keys import Keys
from shared.messages import DrifterFix, FlowField, FlowStatus, ServiceState, ServiceStatus
from shared.scenario import load_scenario

from services.flow_fit.fit import METHODS, FitResult, flow_model
from services.flow_fit.windows import FitState, FlowWindows

log = logging.getLogger("valun.flow-fit")
SERVICE = "flow-fit"
CHECKPOINT = "flow_fit_checkpoint.npz"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="valun flow-fit", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="valun_bay")
    ap.add_argument("--state-dir", default="runs/flow-fit", help="checkpoint directory")
    ap.add_argument("--instance", default="1")
    ap.add_argument("--budget-s", type=float, default=None, help="fit wall budget (default flow.fit_budget_s)")
    ap.add_argument("--t-u-s", type=float, default=None, help="update period T_u (default flow.T_u_s)")
    ap.add_argument("--averaging-window-s", type=float, default=None)
    ap.add_argument("--min-fit", type=int, default=None, help="fewest fitting drifters (default flow.min_fit_drifters or 3)")
    ap.add_argument("--status-interval", type=float, default=2.0, help="wall seconds between ServiceStatus")
    ap.add_argument("--method", choices=METHODS, default="tr-lsq",
                    help="tr-lsq: trust-region least squares + correction + spread (default); paper: PSO on full solves")
    return ap


class FlowFitService:
    """The adapter: fixes from the bus into the windows core (services/flow_fit/windows.py),
    each window's field onto the bus, the last good fit into the checkpoint."""

    def __init__(self, args: argparse.Namespace, scenario, bus: Bus, clock: MissionClock) -> None:
        self.args, self.scenario, self.bus, self.clock = args, scenario, bus, clock
        self.keys = Keys(scenario.name)
        self.core = FlowWindows(scenario, getattr(args, "method", "tr-lsq"), args.t_u_s, args.averaging_window_s,
                                args.budget_s, args.min_fit)
        self.T_u = self.core.T_u
        self.grid_spec = self.core.grid_spec
        self.counters = self.core.counters
        self.lock = threading.Lock()
        self.state_dir = Path(args.state_dir)
        self.state_dir.mkdir(parents=True, exist_ok=True)

    @property
    def last_good(self) -> FitState | None:
        return self.core.last_good

    @property
    def last_window(self) -> dict:
        return self.core.last_window

    # --- input ----------------------------------------------------------------------------
    def on_fix(self, key: str, fix: DrifterFix) -> None:
        with self.lock:
            why = self.core.add_fix(fix)
        if why == "bad":
            self.bus.rlog.warning("badfix", "drifter %s: fix with non-finite time/position dropped", fix.drifter_id)

    # --- one window -------------------------------------------------------------------------
    def run_window(self, t: float) -> FlowField | None:
        """Fit the window ending at mission time t; publish; return the published field."""
        with self.lock:
            snap = self.core.snapshot()
        out = self.core.run(t, snap)
        if out.message is not None:
            self.bus.publish_state(self.keys.flow_field, out.message)
        if out.new_fit:
            self._checkpoint()
        return out.message

    # --- checkpoint -------------------------------------------------------------------------
    def _checkpoint(self) -> None:
        st = self.last_good
        if st is None:
            return
        r, m = st.result, st.message
        meta = {k: getattr(m, k) for k in ("t_valid_s", "E_d_mps", "validation_error_mps", "S_m", "S_validation_m",
                                            "D_m2s", "evaluations", "wall_s", "n_fit", "n_validation", "window",
                                            "detail", "D_growth_exponent", "S_lag_s", "S_lag_rms_m",
                                            "D_sequence_exponent", "S_sequence_rms_m")}
        tmp = self.state_dir / (CHECKPOINT + ".tmp.npz")
        with self.lock:
            hist = self.core.history_arrays()
        try:
            np.savez(tmp, b=r.b, u=m.u_mps, v=m.v_mps, x_bounded=r.x_bounded, x_open=r.x_open,
                     u_std=m.u_std_mps, v_std=m.v_std_mps, D_field=m.D_field_m2s,
                     meta=json.dumps(meta, default=float), **{"hist_" + k: a for k, a in hist.items()})
            os.replace(tmp, self.state_dir / CHECKPOINT)
        except OSError as exc:
            self.counters["checkpoint_errors"] += 1
            log.error("cannot write checkpoint: %s", exc)

    def restore(self) -> bool:
        path = self.state_dir / CHECKPOINT
        if not path.exists():
            return False
        try:
            with np.load(path) as z:
                meta = json.loads(str(z["meta"]))
                u, v = z["u"], z["v"]
                extra = {k: z[f].astype(np.float32) for k, f in (("u_std_mps", "u_std"), ("v_std_mps", "v_std"),
                                                                  ("D_field_m2s", "D_field")) if f in z.files}
                if u.shape != (self.grid_spec.ny, self.grid_spec.nx):
                    raise ValueError(f"checkpoint grid {u.shape} is not this scenario's")
                res = FitResult(u.astype(float), v.astype(float), meta["E_d_mps"], meta["validation_error_mps"],
                                z["b"], int(meta["evaluations"]), meta["wall_s"], x_bounded=z["x_bounded"],
                                x_open=z["x_open"])
                hist = {k[5:]: z[k] for k in z.files if k.startswith("hist_")}
        except Exception as exc:
            self.counters["checkpoint_errors"] += 1
            log.error("cannot read checkpoint %s: %s", path, exc)
            return False
        window = int(meta.get("window", 0))
        msg = FlowField(float(meta["t_valid_s"]), self.grid_spec, u.astype(np.float32), v.astype(np.float32),
                        "ok", "restored from checkpoint", float(meta["E_d_mps"]), float(meta["validation_error_mps"]),
                        float(meta["S_m"]), float(meta["S_validation_m"]), float(meta["D_m2s"]),
                        int(meta["evaluations"]), float(meta["wall_s"]), int(meta["n_fit"]),
                        int(meta["n_validation"]), np.asarray(res.b, float), window, **extra,
                        **{k: float(meta[k]) for k in ("D_growth_exponent", "S_lag_s", "S_lag_rms_m",
                                                       "D_sequence_exponent", "S_sequence_rms_m") if k in meta})
        self.core.restore(res, msg)
        if hist:
            # the fields published and the fixes kept before the stop: S and D's growth
            # exponent are measured at the next window as if the service had not stopped
            try:
                with self.lock:
                    n = self.core.restore_history(hist)
                log.info("restored %d fixes and %d published fields", n, len(self.core.published))
            except (KeyError, ValueError, TypeError) as exc:
                self.counters["checkpoint_errors"] += 1
                log.error("checkpoint history unusable (%s): the field is restored without it", exc)
        self.bus.publish_state(self.keys.flow_field, msg)
        self.counters["restored"] += 1
        log.info("restored the window-%d field (t_valid %s) from %s", window,
                 self.scenario.unix_to_clock(msg.t_valid_s), path)
        return True

    # --- status / loop ----------------------------------------------------------------------
    def status(self, state: str) -> ServiceStatus:
        detail = {"last_window": self.last_window, "T_u_s": self.T_u,
                  "drifters": sorted(self.core.fixes), "has_field": self.last_good is not None}
        return ServiceStatus(SERVICE, self.args.instance, self.clock.now(), state, dict(self.counters),
                             json.loads(json.dumps(detail, default=lambda o: o.item() if hasattr(o, "item") else str(o))))

    def state_name(self) -> str:
        st = self.last_window.get("status", "ok")
        return ServiceState.RUNNING if st == FlowStatus.OK else ServiceState.DEGRADED

    def loop(self, stop: threading.Event) -> None:
        next_t = (math.floor(self.clock.now() / self.T_u) + 1) * self.T_u
        while not stop.is_set():
            if not self.clock.sleep_until(next_t, stop):
                return
            try:
                self.run_window(next_t)
            except Exception:  # keep the service alive whatever a window does
                self.counters["window_errors"] += 1
                log.exception("window at %s failed", next_t)
            # skip windows already past (a fit longer than T_u at a fast clock)
            next_t = max(next_t + self.T_u, (math.floor(self.clock.now() / self.T_u) + 1) * self.T_u)


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    scenario = load_scenario(args.scenario)
    clock = MissionClock.from_env()
    flow_model(scenario)  # build the base models before declaring ready
    bus = Bus()
    svc = FlowFitService(args, scenario, bus, clock)
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    status_key = svc.keys.status(SERVICE)
    try:
        follow_clock(clock, bus, svc.keys)
        bus.subscribe(svc.keys.drifter_fix("*"), svc.on_fix, expect=DrifterFix)
        bus.alive(svc.keys.alive(SERVICE, args.instance))
        svc.restore()
        bus.publish_state(status_key, svc.status("running"))
        worker = threading.Thread(target=svc.loop, args=(stop,), name="windows", daemon=True)
        worker.start()
        print(f"valun {SERVICE} ready", flush=True)
        while not stop.wait(args.status_interval):
            bus.publish_state(status_key, svc.status(svc.state_name()))
            if not worker.is_alive():
                log.error("window loop ended unexpectedly")
                break
        bus.publish_state(status_key, svc.status("stopping"))
        worker.join(timeout=2.0)   # a fit in progress is abandoned (daemon thread)
    finally:
        bus.close()
    return 0

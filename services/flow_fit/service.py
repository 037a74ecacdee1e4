"""``valun flow-fit``: the remote workstation's flow-fit service.

    valun flow-fit --scenario S --state-dir DIR [--budget-s S] [--t-u-s S] [--min-fit N]
                   [--method tr-lsq|paper]

- Subscribes to every drifter's fixes (``keys.drifter_fix('*')``, DrifterFix) and keeps
  each drifter's recent history.
- Every T_u (flow.T_u_s) of mission time, at whole multiples of T_u, it estimates the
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
  ``--state-dir``; a restarted service re-publishes it and warm-starts from it.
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
import time
from collections import Counter, deque
from pathlib import Path

import numpy as np

from shared.bus import Bus
from shared.clock import MissionClock, follow_clock
from shared.drift import BALLISTIC_EXPONENT, diffusion_from_scenario, growth_exponent
from shared.keys import Keys
from shared.messages import DrifterFix, FlowField, FlowStatus, ServiceState, ServiceStatus
from shared.scenario import load_scenario

from services.flow_fit.drift import lagged_drift_error
from services.flow_fit.fit import (METHODS, FitResult, FlowFitError, estimate_flow, flow_model, grid_spec,
                                   sample_window_s)
from services.flow_fit.uncertainty import diffusion_for_fit

log = logging.getLogger("valun.flow-fit")
SERVICE = "flow-fit"
CHECKPOINT = "flow_fit_checkpoint.npz"
MAX_FIELD_SPEED_MPS = 3.0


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
    def __init__(self, args: argparse.Namespace, scenario, bus: Bus, clock: MissionClock) -> None:
        self.args, self.scenario, self.bus, self.clock = args, scenario, bus, clock
        self.keys = Keys(scenario.name)
        fl = scenario.flow
        self.T_u = float(args.t_u_s or fl.T_u_s)
        self.method = getattr(args, "method", "tr-lsq")
        self.window_s = float(args.averaging_window_s or sample_window_s(scenario, False if self.method == "paper"
                                                                          else None))
        self.grid_spec = grid_spec(scenario)
        self.counters: Counter[str] = Counter()
        self.lock = threading.Lock()
        self.fixes: dict[int, deque[DrifterFix]] = {}
        # the lag of the second drift error (how D grows past T_u), 0: none
        self.growth_lag_s = float(fl.growth_lag_s)
        # history long enough for the drift errors over T_u and the growth lag, and the averaging window
        self._keep_s = max(self.T_u, self.growth_lag_s) + self.window_s + 120.0
        # good fields published (t_valid, u, v float32), as old as the growth lag
        self.published: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        # a drift error's end points: fixes within this of t - lag and of t
        self._tol_s = max(60.0, float(fl.averaging_window_s))
        self._maxlen = 10_000
        self.last_good: FitState | None = None
        self.last_window: dict = {}
        self.window = 0
        self.state_dir = Path(args.state_dir)
        self.state_dir.mkdir(parents=True, exist_ok=True)

    # --- input ----------------------------------------------------------------------------
    def on_fix(self, key: str, fix: DrifterFix) -> None:
        self.counters["fixes_received"] += 1
        if not (math.isfinite(fix.t_s) and math.isfinite(fix.x_m) and math.isfinite(fix.y_m)):
            self.counters["fixes_bad"] += 1
            self.bus.rlog.warning("badfix", "drifter %s: fix with non-finite time/position dropped", fix.drifter_id)
            return
        with self.lock:
            dq = self.fixes.setdefault(int(fix.drifter_id), deque(maxlen=self._maxlen))
            if dq and fix.t_s <= dq[-1].t_s:
                if any(abs(f.t_s - fix.t_s) < 1e-6 for f in dq):
                    self.counters["fixes_duplicate"] += 1
                    return
                dq.append(fix)
                items = sorted(dq, key=lambda f: f.t_s)
                dq.clear()
                dq.extend(items)
            else:
                dq.append(fix)
            while dq and dq[-1].t_s - dq[0].t_s > self._keep_s:
                dq.popleft()

    def _snapshot(self) -> dict[int, list[DrifterFix]]:
        with self.lock:
            return {k: list(v) for k, v in self.fixes.items()}

    # --- one window -------------------------------------------------------------------------
    def run_window(self, t: float) -> FlowField | None:
        """Fit the window ending at mission time t; publish; return the published field."""
        self.window += 1
        snap = self._snapshot()
        fixes = [f for fl in snap.values() for f in fl if t - self.window_s <= f.t_s <= t]
        hist = {k: [(f.t_s, f.x_m, f.y_m) for f in v] for k, v in snap.items()}
        roles = {k: (v[-1].role if v else "fit") for k, v in snap.items()}
        S_all, S_val, errs, starts = self._drift_error(hist, roles, t)
        D = diffusion_from_scenario(self.scenario, S_all, self.T_u)
        p, lag, S_lag = self._growth(hist, roles, t, errs)
        prev = self.last_good.result if self.last_good else None
        status, detail = "ok", ""
        res: FitResult | None = None
        try:
            res = estimate_flow(self.scenario, fixes, self.method, previous=prev, budget_s=self.args.budget_s,
                                min_fit=self.args.min_fit)
            speed = float(np.nanmax(np.hypot(res.u_mps, res.v_mps))) if res.u_mps.size else 0.0
            if not (math.isfinite(res.E_d_mps) and math.isfinite(speed)) or speed > MAX_FIELD_SPEED_MPS:
                status, detail = "failed", f"fit produced an unusable field (E_d {res.E_d_mps}, max speed {speed})"
            elif res.status != FlowStatus.OK:
                status, detail = res.status, res.detail
            rej = res.samples.rejected if res.samples else {}
            if rej and status == FlowStatus.OK:
                detail = "rejected: " + "; ".join(f"drifter {k}: {v}" for k, v in sorted(rej.items()))
        except FlowFitError as exc:
            status, detail = exc.status, exc.detail
        except Exception as exc:  # a solver failure must not stop the service
            log.exception("window %d: fit failed", self.window)
            status, detail = "failed", f"{type(exc).__name__}: {exc}"
        self.counters["windows"] += 1
        self.last_window = {"window": self.window, "t_s": t, "status": status, "detail": detail,
                            "n_fixes": len(fixes), "S_m": S_all, "S_validation_m": S_val, "D_m2s": D,
                            "D_growth_exponent": p, "S_lag_s": lag, "S_lag_rms_m": S_lag}
        if status == FlowStatus.OK and res is not None:
            self.counters["fits_ok"] += 1
            fl = self.scenario.flow
            D_field, _ = diffusion_for_fit(self.scenario.grid, res, self.T_u, errs, starts, float(fl.D_min_m2s),
                                           float(fl.D_max_m2s))
            msg = res.to_message(t, self.grid_spec, S_all, S_val, D, self.window, detail=detail,
                                 D_field_m2s=D_field, D_growth_exponent=p, S_lag_s=lag, S_lag_rms_m=S_lag)
            self.last_good = FitState(res, msg)
            self.published.append((t, msg.u_mps, msg.v_mps))
            while self.published and self.published[0][0] < t - self.growth_lag_s - self.T_u:
                self.published.popleft()
            self.last_window.update(E_d_mps=res.E_d_mps, validation_error_mps=res.validation_error_mps,
                                    evaluations=res.evaluations, wall_s=res.wall_s)
            log.info("window %d t=%s: E_d %.4f m/s, validation %.4f m/s, S %.1f m (validation %.1f m), D %.3f m2/s, "
                     "growth exponent %.2f (S over %.0f s %.1f m RMS), %d evaluations, %.1f s", self.window,
                     self.scenario.unix_to_clock(t), res.E_d_mps, res.validation_error_mps, S_all, S_val, D, p,
                     lag, S_lag, res.evaluations, res.wall_s)
            self.bus.publish_state(self.keys.flow_field, msg)
            self._checkpoint()
            return msg
        self.counters[f"windows_{status}"] += 1
        log.warning("window %d t=%s: %s: %s", self.window, self.scenario.unix_to_clock(t), status, detail)
        if self.last_good is None:
            return None
        old = self.last_good.message
        msg = FlowField(**{**old.__dict__, "status": status, "detail": detail, "window": self.window,
                           "S_m": S_all, "S_validation_m": S_val, "D_m2s": D})
        self.bus.publish_state(self.keys.flow_field, msg)
        return msg

    def _drift_error(self, hist: dict[int, list[tuple[float, float, float]]], roles: dict[int, str], t: float
                     ) -> tuple[float, float, np.ndarray, np.ndarray]:
        """S (all, validation) of the previous good field over [t - T_u, t], and the
        fitting drifters' errors (m) with their start points [n, 2] (for the D field).
        ``hist`` {id: [(t, x, y)]}, ``roles`` {id: role}: the drifters' fixes."""
        none = (math.nan, math.nan, np.zeros(0), np.zeros((0, 2)))
        if self.last_good is None:
            return none
        msg = self.last_good.message
        de = lagged_drift_error(self.scenario.grid, msg.u_mps.astype(float), msg.v_mps.astype(float), hist, roles,
                                t, self.T_u, tol_s=self._tol_s)
        if de is None:
            return none
        fit_k = de.roles != "validation"
        return de.S(), de.S("validation"), de.error_m[fit_k], de.start_xy_m[fit_k]

    def _growth(self, hist: dict[int, list[tuple[float, float, float]]], roles: dict[int, str], t: float,
                errs_short: np.ndarray) -> tuple[float, float, float]:
        """(growth exponent p, its lag s, RMS drift error at that lag m): of the fields it
        published between half of flow.growth_lag_s (at least 2 T_u) and growth_lag_s +
        T_u / 2 before t, the one nearest growth_lag_s, its fitting drifters advected from
        their positions then to t, against the previous field's over T_u
        (shared.drift.growth_exponent, with the field's actual age as the lag: windows a
        slow fit skipped do not stop the measurement); (2, NaN, NaN) until such a field
        exists."""
        none = (BALLISTIC_EXPONENT, math.nan, math.nan)
        if self.growth_lag_s <= self.T_u or not len(errs_short):
            return none
        lo, hi = max(2.0 * self.T_u, 0.5 * self.growth_lag_s), self.growth_lag_s + 0.5 * self.T_u
        old = [e for e in self.published if lo <= t - e[0] <= hi]
        if not old:
            return none
        t_old, u, v = min(old, key=lambda e: abs(t - e[0] - self.growth_lag_s))
        lag = t - t_old
        de = lagged_drift_error(self.scenario.grid, np.asarray(u, float), np.asarray(v, float), hist, roles, t, lag,
                                tol_s=self._tol_s)
        if de is None or not math.isfinite(de.rms("fit")):
            return none
        S_lag = de.rms("fit")
        S_short = float(np.sqrt(np.mean(np.asarray(errs_short, float) ** 2)))
        return growth_exponent(S_short, S_lag, self.T_u, lag), lag, S_lag

    # --- checkpoint -------------------------------------------------------------------------
    def _checkpoint(self) -> None:
        st = self.last_good
        if st is None:
            return
        r, m = st.result, st.message
        meta = {k: getattr(m, k) for k in ("t_valid_s", "E_d_mps", "validation_error_mps", "S_m", "S_validation_m",
                                            "D_m2s", "evaluations", "wall_s", "n_fit", "n_validation", "window",
                                            "detail", "D_growth_exponent", "S_lag_s", "S_lag_rms_m")}
        tmp = self.state_dir / (CHECKPOINT + ".tmp.npz")
        try:
            np.savez(tmp, b=r.b, u=m.u_mps, v=m.v_mps, x_bounded=r.x_bounded, x_open=r.x_open,
                     u_std=m.u_std_mps, v_std=m.v_std_mps, D_field=m.D_field_m2s,
                     meta=json.dumps(meta, default=float))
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
        except Exception as exc:
            self.counters["checkpoint_errors"] += 1
            log.error("cannot read checkpoint %s: %s", path, exc)
            return False
        self.window = int(meta.get("window", 0))
        msg = FlowField(float(meta["t_valid_s"]), self.grid_spec, u.astype(np.float32), v.astype(np.float32),
                        "ok", "restored from checkpoint", float(meta["E_d_mps"]), float(meta["validation_error_mps"]),
                        float(meta["S_m"]), float(meta["S_validation_m"]), float(meta["D_m2s"]),
                        int(meta["evaluations"]), float(meta["wall_s"]), int(meta["n_fit"]),
                        int(meta["n_validation"]), np.asarray(res.b, float), self.window, **extra,
                        **{k: float(meta[k]) for k in ("D_growth_exponent", "S_lag_s", "S_lag_rms_m") if k in meta})
        self.last_good = FitState(res, msg)
        self.bus.publish_state(self.keys.flow_field, msg)
        self.counters["restored"] += 1
        log.info("restored the window-%d field (t_valid %s) from %s", self.window,
                 self.scenario.unix_to_clock(msg.t_valid_s), path)
        return True

    # --- status / loop ----------------------------------------------------------------------
    def status(self, state: str) -> ServiceStatus:
        detail = {"last_window": self.last_window, "T_u_s": self.T_u,
                  "drifters": sorted(self.fixes), "has_field": self.last_good is not None}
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


class FitState:
    """The last good fit and the message published for it."""

    def __init__(self, result: FitResult, message: FlowField) -> None:
        self.result, self.message = result, message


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

"""One flow-estimate window after another (core, no I/O).

The logic of the flow-fit service (services/flow_fit/service.py, its thin adapter: the
bus, the clock and the checkpoint) and of the in-process ``valun simulate --flow fit``
(simulators/mission/run.py): one code path for both. It keeps each drifter's recent
fixes and, for the window ending at mission time t (s):

- fits the flow (``estimate_flow``, ``method``) on the fixes of the sample window
  (``sample_window_s``), warm-started from the previous good fit;
- measures the drift error S of the previous good field over [t - T_u, t] (the paper's
  S: every drifter advected from its fix T_u ago, ``lagged_drift_error``), the paper's
  scalar D = S^2 / (4 T_u) (``diffusion_from_scenario``) and the per-cell D field
  (``diffusion_for_scenario_fit``: the fit's spread and the fitting drifters' drift errors);
- measures the growth exponent p of D past T_u from the fields it published about
  ``flow.growth_lag_s`` ago (``growth_exponent``; ballistic 2 until one that old exists),
  and the sequence exponent p_seq from the leave-one-drifter-out errors of the fields it
  published over that lag, carried along the drifters' paths (``held_out_sequence_exponent``:
  how m's error grows with its age while a new field arrives every T_u,
  shared.drift.diffusion_factor);
- returns the FlowField to publish: the new field, or after a bad window (too few
  usable drifters, a fit that fails or gives an absurd field) the last good field with
  the window's status and detail (None before any good field).

Positions ENU metres in the scenario frame, times mission seconds, velocities m/s.
"""
from __future__ import annotations

import logging
import math
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from shared.drift import BALLISTIC_EXPONENT, diffusion_from_scenario, growth_exponent
from shared.messages import DrifterFix, FlowField, FlowStatus

from services.flow_fit.drift import held_out_sequence_exponent, lagged_drift_error
from services.flow_fit.fit import FitResult, FlowFitError, estimate_flow, grid_spec, sample_window_s
from services.flow_fit.uncertainty import diffusion_for_scenario_fit

log = logging.getLogger("valun.flow-fit")
MAX_FIELD_SPEED_MPS = 3.0
# the numeric DrifterFix fields a checkpoint keeps (``FlowWindows.history_arrays``; role beside them)
FIX_FIELDS = ("drifter_id", "mmsi", "t_s", "lat", "lon", "x_m", "y_m", "sog_mps", "cog_deg", "ve_mps", "vn_mps",
              "ve_track_mps", "vn_track_mps", "msg_type", "received_wall_s")


@dataclass
class FitState:
    """The last good fit and the message published for it."""

    result: FitResult
    message: FlowField


@dataclass
class WindowOutcome:
    message: FlowField | None      # what to publish (None: nothing yet)
    new_fit: bool                  # a new good field (checkpoint it)
    summary: dict                  # the window's figures (the service's status detail)


class FlowWindows:
    """The flow-fit windows over a stream of drifter fixes (module docstring)."""

    def __init__(self, scenario, method: str = "tr-lsq", T_u_s: float | None = None,
                 averaging_window_s: float | None = None, budget_s: float | None = None,
                 min_fit: int | None = None) -> None:
        self.scenario = scenario
        fl = scenario.flow
        self.T_u = float(T_u_s or fl.T_u_s)
        self.method = method
        self.budget_s, self.min_fit = budget_s, min_fit
        self.window_s = float(averaging_window_s or sample_window_s(scenario, False if method == "paper" else None))
        self.grid_spec = grid_spec(scenario)
        self.counters: Counter[str] = Counter()
        self.fixes: dict[int, deque[DrifterFix]] = {}
        # the lag of the second drift error (how D grows past T_u), 0: none
        self.growth_lag_s = float(fl.growth_lag_s)
        # history long enough for the drift errors over T_u and the growth lag, and the averaging window
        self.history_s = max(self.T_u, self.growth_lag_s) + self.window_s + 120.0
        # good fields published (t_valid, u, v float32), as old as the growth lag
        self.published: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        # their leave-one-drifter-out errors (t_valid, {drifter id: (E, N) m/s}): the sequence exponent
        self.held_out: deque[tuple[float, dict[int, np.ndarray]]] = deque()
        # a drift error's end points: fixes within this of t - lag and of t
        self._tol_s = max(60.0, float(fl.averaging_window_s))
        self._maxlen = 10_000
        self.last_good: FitState | None = None
        self.last_window: dict = {}
        self.window = 0

    # --- input ----------------------------------------------------------------------------
    def add_fix(self, fix: DrifterFix) -> str | None:
        """Keep a fix; the reason it was dropped ("bad": non-finite time or position,
        "duplicate": a fix of that drifter at that time already kept), else None."""
        self.counters["fixes_received"] += 1
        why = self._keep(fix)
        if why:
            self.counters[f"fixes_{why}"] += 1
        return why

    def _keep(self, fix: DrifterFix) -> str | None:
        """Insert a fix in its drifter's time-ordered history (trimmed to ``history_s``);
        "bad" or "duplicate" when it was not kept (add_fix and restore_history count them)."""
        if not (math.isfinite(fix.t_s) and math.isfinite(fix.x_m) and math.isfinite(fix.y_m)):
            return "bad"
        dq = self.fixes.setdefault(int(fix.drifter_id), deque(maxlen=self._maxlen))
        if dq and fix.t_s <= dq[-1].t_s:
            if any(abs(f.t_s - fix.t_s) < 1e-6 for f in dq):
                return "duplicate"
            dq.append(fix)
            items = sorted(dq, key=lambda f: f.t_s)
            dq.clear()
            dq.extend(items)
        else:
            dq.append(fix)
        while dq and dq[-1].t_s - dq[0].t_s > self.history_s:
            dq.popleft()
        return None

    def snapshot(self) -> dict[int, list[DrifterFix]]:
        return {k: list(v) for k, v in self.fixes.items()}

    # --- one window -------------------------------------------------------------------------
    def run(self, t: float, snap: dict[int, list[DrifterFix]] | None = None) -> WindowOutcome:
        """The window ending at mission time t (``snap``: the fixes to use, default all kept)."""
        self.window += 1
        snap = self.snapshot() if snap is None else snap
        fixes = [f for fl in snap.values() for f in fl if t - self.window_s <= f.t_s <= t]
        hist = {k: [(f.t_s, f.x_m, f.y_m) for f in v] for k, v in snap.items()}
        roles = {k: (v[-1].role if v else "fit") for k, v in snap.items()}
        S_all, S_val, errs, starts = self._drift_error(hist, roles, t)
        D = diffusion_from_scenario(self.scenario, S_all, self.T_u)
        p, lag, S_lag = self._growth(hist, roles, t, errs)
        p_seq, S_seq = self._sequence_growth(t)
        prev = self.last_good.result if self.last_good else None
        status, detail = "ok", ""
        res: FitResult | None = None
        try:
            res = estimate_flow(self.scenario, fixes, self.method, previous=prev, budget_s=self.budget_s,
                                min_fit=self.min_fit)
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
        except Exception as exc:  # a solver failure must not stop the windows
            log.exception("window %d: fit failed", self.window)
            status, detail = "failed", f"{type(exc).__name__}: {exc}"
        self.counters["windows"] += 1
        self.last_window = {"window": self.window, "t_s": t, "status": status, "detail": detail,
                            "n_fixes": len(fixes), "S_m": S_all, "S_validation_m": S_val, "D_m2s": D,
                            "D_growth_exponent": p, "S_lag_s": lag, "S_lag_rms_m": S_lag,
                            "D_sequence_exponent": p_seq, "S_sequence_rms_m": S_seq}
        if status == FlowStatus.OK and res is not None:
            self.counters["fits_ok"] += 1
            D_field, _ = diffusion_for_scenario_fit(self.scenario, res, self.T_u, errs, starts)
            msg = res.to_message(t, self.grid_spec, S_all, S_val, D, self.window, detail=detail,
                                 D_field_m2s=D_field, D_growth_exponent=p, S_lag_s=lag, S_lag_rms_m=S_lag,
                                 D_sequence_exponent=p_seq, S_sequence_rms_m=S_seq)
            self.last_good = FitState(res, msg)
            self.published.append((t, msg.u_mps, msg.v_mps))
            while self.published and self.published[0][0] < t - self.growth_lag_s - self.T_u:
                self.published.popleft()
            if res.held_out_err_mps is not None and res.held_out_ids is not None:
                self.held_out.append((t, {int(i): np.asarray(e, float) for i, e in
                                          zip(res.held_out_ids, res.held_out_err_mps)}))
            while self.held_out and self.held_out[0][0] < t - self.growth_lag_s - self.T_u:
                self.held_out.popleft()
            self.last_window.update(E_d_mps=res.E_d_mps, validation_error_mps=res.validation_error_mps,
                                    evaluations=res.evaluations, wall_s=res.wall_s)
            log.info("window %d t=%s: E_d %.4f m/s, validation %.4f m/s, S %.1f m (validation %.1f m), D %.3f m2/s, "
                     "growth exponent %.2f (S over %.0f s %.1f m RMS), sequence exponent %.2f (%.1f m RMS), "
                     "%d evaluations, %.1f s", self.window,
                     self.scenario.unix_to_clock(t), res.E_d_mps, res.validation_error_mps, S_all, S_val, D, p,
                     lag, S_lag, p_seq, S_seq, res.evaluations, res.wall_s)
            return WindowOutcome(msg, True, self.last_window)
        self.counters[f"windows_{status}"] += 1
        log.warning("window %d t=%s: %s: %s", self.window, self.scenario.unix_to_clock(t), status, detail)
        if self.last_good is None:
            return WindowOutcome(None, False, self.last_window)
        old = self.last_good.message
        msg = FlowField(**{**old.__dict__, "status": status, "detail": detail, "window": self.window,
                           "S_m": S_all, "S_validation_m": S_val, "D_m2s": D})
        return WindowOutcome(msg, False, self.last_window)

    def restore(self, result: FitResult, message: FlowField) -> None:
        """Continue from a fit published before (a restarted service's checkpoint)."""
        self.window = int(message.window)
        self.last_good = FitState(result, message)

    # --- history for a checkpoint ---------------------------------------------------------------
    def history_arrays(self) -> dict[str, np.ndarray]:
        """What the drift errors and the growth exponent need, as arrays (for a checkpoint):
        the fields published within the growth lag (``pub_t_s`` [k], ``pub_u_mps`` /
        ``pub_v_mps`` [k, ny, nx] float32) and every kept fix (``fix_values`` [n, len(
        FIX_FIELDS)], ``fix_roles`` [n]), and those fields' held-out errors (``ho_values`` [m,
        4]: t_valid, drifter id, E, N m/s). A service restarted from them measures S, p and
        p_seq at its next window as if it had not stopped (``restore_history``)."""
        g = self.grid_spec
        pub = list(self.published)
        ho = [(tv, i, *e) for tv, d in self.held_out for i, e in d.items()]
        fixes = [f for dq in self.fixes.values() for f in dq]
        empty = np.zeros((0, g.ny, g.nx), np.float32)
        return {"pub_t_s": np.array([e[0] for e in pub], float),
                "pub_u_mps": np.stack([np.asarray(e[1], np.float32) for e in pub]) if pub else empty,
                "pub_v_mps": np.stack([np.asarray(e[2], np.float32) for e in pub]) if pub else empty,
                "fix_values": np.array([[float(getattr(f, k)) for k in FIX_FIELDS] for f in fixes],
                                       float).reshape(-1, len(FIX_FIELDS)),
                "fix_roles": np.array([str(f.role) for f in fixes], dtype=str),
                "ho_values": np.array(ho, float).reshape(-1, 4)}

    def restore_history(self, arrays) -> int:
        """Put back ``history_arrays``' fields and fixes (a mapping of those names); the
        number of fixes restored. Malformed arrays raise ValueError (nothing restored);
        non-finite fixes are skipped and counted (``fixes_bad``)."""
        g = self.grid_spec
        t_pub = np.asarray(arrays["pub_t_s"], float).reshape(-1)
        pu, pv = np.asarray(arrays["pub_u_mps"]), np.asarray(arrays["pub_v_mps"])
        vals = np.asarray(arrays["fix_values"], float)
        roles = np.asarray(arrays["fix_roles"]).reshape(-1)
        if pu.shape != (len(t_pub), g.ny, g.nx) or pv.shape != pu.shape:
            raise ValueError(f"published fields {pu.shape} / {pv.shape} do not match {len(t_pub)} x {(g.ny, g.nx)}")
        if vals.ndim != 2 or vals.shape[1] != len(FIX_FIELDS) or len(roles) != len(vals):
            raise ValueError(f"fixes {vals.shape} with {len(roles)} roles: expected [n, {len(FIX_FIELDS)}]")
        pub = sorted(((float(t), pu[k].astype(np.float32), pv[k].astype(np.float32))
                      for k, t in enumerate(t_pub) if math.isfinite(t)), key=lambda e: e[0])
        ho = np.asarray(arrays["ho_values"], float) if "ho_values" in arrays else np.zeros((0, 4))
        if ho.ndim != 2 or ho.shape[1] != 4:
            raise ValueError(f"held-out errors {ho.shape}: expected [m, 4]")
        self.published = deque(pub)
        by_t: dict[float, dict[int, np.ndarray]] = {}
        for tv, i, e, n_ in ho:
            if all(math.isfinite(x) for x in (tv, i, e, n_)):
                by_t.setdefault(float(tv), {})[int(i)] = np.array([e, n_], float)
        self.held_out = deque(sorted(by_t.items()))
        n = 0
        for row, role in zip(vals, roles):
            kw = {k: float(x) for k, x in zip(FIX_FIELDS, row)}
            why = "bad"
            if all(math.isfinite(kw[k]) for k in ("drifter_id", "mmsi", "msg_type")):
                for k in ("drifter_id", "mmsi", "msg_type"):
                    kw[k] = int(kw[k])
                why = self._keep(DrifterFix(**kw, role=str(role)))
            if why == "bad":
                self.counters["fixes_bad"] += 1
            n += why is None                      # a duplicate: that fix arrived live already
        self.counters["fixes_restored"] += n
        return n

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

    def _sequence_growth(self, t: float) -> tuple[float, float]:
        """(sequence exponent p_seq, RMS error m after the lag): from the leave-one-drifter-out
        errors of the fields in force over the last flow.growth_lag_s (each for as long as
        it was: a window a slow fit skipped leaves the one before in force), carried along
        the drifters' paths (``held_out_sequence_exponent``, pooled over the drifters as
        flow.sequence_pooling says); (2, NaN) until the fields kept reach back to
        the lag (the oldest in force then is at most T_u / 2 younger) with at least two of
        them and a drifter in all: ballistic, the cautious choice."""
        none = (BALLISTIC_EXPONENT, math.nan)
        lag = self.growth_lag_s
        if lag < 2 * self.T_u:
            return none
        t0 = t - lag
        kept = [e for e in self.held_out if e[0] < t]           # time-ordered (appended, restored sorted)
        wins, durs = [], []
        for k, (tv, errs) in enumerate(kept):
            end = kept[k + 1][0] if k + 1 < len(kept) else t
            d = end - max(tv, t0)
            if d > 0:
                wins.append((tv, errs))
                durs.append(d)
        if len(wins) < 2 or wins[0][0] > t0 + 0.5 * self.T_u:
            return none
        p, SK, n = held_out_sequence_exponent([e[1] for e in wins], self.T_u, durs,
                                              self.scenario.flow.sequence_pooling)
        if n == 0 or not (math.isfinite(p) and math.isfinite(SK)):
            return none
        return p, SK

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

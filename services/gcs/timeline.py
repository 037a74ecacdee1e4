"""m as a function of its inputs, not of when they arrived (core, no I/O).

A capture re-delivered after a radio outage, or a flow field that took the remote
workstation a minute to fit, belongs to the mission time it was taken for, not to the
time it reached the GCS. ``FieldTimeline`` keeps the m field on a fixed lattice of
mission times ``t_k = t0_s + k * step_s`` (UTC Unix s; step = the control period) and
defines each state from the previous one:

    S_k = captures with t_s in (t_{k-1}, t_k], applied in (t_s, capture_id) order, to
          S_{k-1} advected and diffused over step_s by the flow epoch in force at t_{k-1}
          with the diffusion D(t_k) of that epoch.

A flow fitted for ``t_valid_s`` is in force from the first lattice time at or after it
(the newest ``(t_valid_s, window)`` among those already started wins). The leeway (the
search object's drift relative to the water, from its declared category and the wind
estimate) is a timed input of its own (``LeewayEpoch``): from its lattice time on, m moves
with the flow epoch's current plus the leeway in force, and D is the flow's D plus the
leeway's ``D_add_m2s`` (capped at D_max). When an input
belongs before the current state, the timeline goes back to the newest kept state before
it and replays the steps since; the result is bit-for-bit the state it would have had
with the input on time, so after a link outage m equals the m of a run without it.

Kept states (m inside the bounding box of its non-zero cells, the mass accounts, the
sensor's pass memory): every step for the last ``dense_s``, every ``mid_every``-th step
for ``mid_s``, every ``far_every``-th step up to ``horizon_s``. An input older than the
oldest kept state cannot be placed exactly: it is applied at the oldest kept time and
counted (``captures_beyond_replay`` / ``flows_beyond_replay``).
"""
from __future__ import annotations

import bisect
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from shared.drift import BALLISTIC_EXPONENT, DIFFUSIVE_EXPONENT, diffusion_factor
from services.gcs.field import ProbabilityField
from services.gcs.sensing import Sensor


@dataclass(frozen=True)
class FlowEpoch:
    """One flow estimate as m uses it: face velocities (ProbabilityField convention, m/s,
    leeway included) and the base diffusion; D grows with the estimate's age beyond T_u."""

    k_from: int                      # first lattice index whose step it drives
    t_valid_s: float | None          # None: the no-flow start (D_base constant)
    window: int
    D_base_m2s: float | np.ndarray   # scalar, or per cell [ny, nx] (ProbabilityField.set_diffusion)
    uf_mps: np.ndarray = field(repr=False)
    vf_mps: np.ndarray = field(repr=False)
    detail: str = ""
    growth_exponent: float = BALLISTIC_EXPONENT   # p of D's growth past T_u (FlowField.D_growth_exponent)
    sequence_exponent: float = DIFFUSIVE_EXPONENT  # p_seq of D's growth with m's age (FlowField.D_sequence_exponent)

    @property
    def identity(self) -> tuple[float, int]:
        return (-math.inf if self.t_valid_s is None else self.t_valid_s, self.window)

    @property
    def order(self) -> tuple[int, float, int]:
        return (self.k_from, *self.identity)

    def D_at(self, t_s: float, T_u_s: float, D_max_m2s: float, release_s: float | None = None
             ) -> float | np.ndarray:
        """D(t) = D_base * shared.drift.diffusion_factor(t - t_valid, t - release, T_u, p, p_seq):
        the field's own age law (1 within T_u, p ((t - t_valid) / T_u)^(p - 1) beyond: p = 2
        is the ballistic growth of a steady field's error, the flow fit measures p per window)
        or, if larger, the same law in m's age since ``release_s`` with p_seq (successive
        fields share their error, so m's error grows with its age, not the field's); capped
        at D_max (m^2/s), per cell when D_base is."""
        if self.t_valid_s is None:
            return self.D_base_m2s
        since = None if release_s is None else t_s - release_s
        D = np.minimum(D_max_m2s, self.D_base_m2s * diffusion_factor(t_s - self.t_valid_s, since, T_u_s,
                                                                     self.growth_exponent, self.sequence_exponent))
        return float(D) if np.ndim(D) == 0 else D

    def same_as(self, other: "FlowEpoch") -> bool:
        return (self.identity == other.identity and np.array_equal(self.D_base_m2s, other.D_base_m2s)
                and self.growth_exponent == other.growth_exponent
                and self.sequence_exponent == other.sequence_exponent
                and np.array_equal(self.uf_mps, other.uf_mps) and np.array_equal(self.vf_mps, other.vf_mps))


@dataclass(frozen=True)
class LeewayEpoch:
    """The leeway m moves with (ENU m/s, relative to the water) from lattice index k_from,
    its face velocities, and the diffusion its uncertainty adds (m^2/s)."""

    k_from: int
    t_valid_s: float | None          # None: the start value (StationConfig.leeway_mps)
    east_mps: float
    north_mps: float
    D_add_m2s: float
    uf_mps: np.ndarray = field(repr=False)
    vf_mps: np.ndarray = field(repr=False)
    detail: str = ""

    @property
    def identity(self) -> float:
        return -math.inf if self.t_valid_s is None else self.t_valid_s

    @property
    def order(self) -> tuple[int, float]:
        return (self.k_from, self.identity)

    def same_as(self, other: "LeewayEpoch") -> bool:
        return (self.identity == other.identity and
                (self.east_mps, self.north_mps, self.D_add_m2s) == (other.east_mps, other.north_mps, other.D_add_m2s))


@dataclass(frozen=True)
class CaptureEvent:
    """A successful capture's footprint (ENU m corners [4, 2]) at its lattice index."""

    k: int
    t_s: float
    capture_id: str
    uav_id: int
    corners_m: np.ndarray = field(repr=False)

    @property
    def order(self) -> tuple[float, str]:
        return (self.t_s, self.capture_id)


@dataclass
class _Kept:
    box: tuple[int, int, int, int]   # j0, j1, i0, i1 of the non-zero cells
    m_box: np.ndarray
    mass_out: float
    mass_sensed: float
    substeps_done: int
    D_m2s: float
    recent: dict[int, list]          # Sensor pass memory (per_pass model)


class FieldTimeline:
    """The m field on the mission-time lattice, with roll-back and replay (module doc)."""

    def __init__(self, fld: ProbabilityField, sensor: Sensor, t0_s: float, step_s: float, start: FlowEpoch, *,
                 T_u_s: float, D_max_m2s: float, dense_s: float = 60.0, mid_s: float = 900.0, mid_every: int = 10,
                 horizon_s: float = 7200.0, far_every: int = 100,
                 counters: Counter[str] | None = None, leeway: LeewayEpoch | None = None,
                 release_s: float | None = None) -> None:
        if not (step_s > 0 and math.isfinite(step_s)):
            raise ValueError(f"bad lattice step {step_s!r}")
        self.t0_s, self.step_s = float(t0_s), float(step_s)
        # when m's probability was released (its last known position's time): D grows with
        # the time since (FlowEpoch.D_at); None: with the flow estimate's own age only
        self.release_s = None if release_s is None else float(release_s)
        self.T_u_s, self.D_max_m2s = float(T_u_s), float(D_max_m2s)
        self.dense_s, self.mid_s, self.mid_every = dense_s, mid_s, max(1, int(mid_every))
        self.horizon_s, self.far_every = horizon_s, max(1, int(far_every))
        self._field, self.sensor = fld, sensor
        self.k = self.index_at(fld.t_s, "nearest")
        fld.t_s = self.t_at(self.k)
        self.flows: list[FlowEpoch] = [FlowEpoch(self.k, start.t_valid_s, start.window, start.D_base_m2s,
                                                 start.uf_mps, start.vf_mps, start.detail, start.growth_exponent,
                                                 start.sequence_exponent)]
        self.captures: dict[int, list[CaptureEvent]] = {}
        self.kept: dict[int, _Kept] = {}
        self._kept_order: list[int] = []
        self.dirty_from: int | None = None   # the first state that must be recomputed
        self._flow_in_field: tuple | None = None
        self._faces_sum: tuple | None = None
        self.counters: Counter[str] = Counter() if counters is None else counters
        if leeway is None:   # the flow faces as given (leeway already in them, or none)
            z = (np.zeros_like(start.uf_mps), np.zeros_like(start.vf_mps))
            leeway = LeewayEpoch(self.k, None, 0.0, 0.0, 0.0, *z, "none")
        self.leeways: list[LeewayEpoch] = [LeewayEpoch(self.k, leeway.t_valid_s, leeway.east_mps, leeway.north_mps,
                                                       leeway.D_add_m2s, leeway.uf_mps, leeway.vf_mps, leeway.detail)]
        self._install_flow(self.flows[0], self.leeways[0])
        self._keep()

    # --- lattice ------------------------------------------------------------------------
    def t_at(self, k: int) -> float:
        return self.t0_s + k * self.step_s

    def index_at(self, t_s: float, how: str = "floor") -> int:
        x = (t_s - self.t0_s) / self.step_s
        if how == "floor":
            return math.floor(x + 1e-9)
        if how == "ceil":
            return math.ceil(x - 1e-9)
        return round(x)

    @property
    def oldest_kept(self) -> int:
        return self._kept_order[0]

    # --- inputs -------------------------------------------------------------------------
    def add_flow(self, t_valid_s: float, window: int, D_base_m2s: float, uf_mps: np.ndarray, vf_mps: np.ndarray,
                 detail: str = "", growth_exponent: float = BALLISTIC_EXPONENT,
                 sequence_exponent: float = DIFFUSIVE_EXPONENT) -> int:
        """Put a flow epoch in force from the lattice time at or after t_valid_s; returns
        the lattice index it starts at."""
        natural = max(self.index_at(t_valid_s, "ceil"), 0)
        k_from = max(natural, self.oldest_kept)
        if k_from > natural:
            self.counters["flows_beyond_replay"] += 1
        D = float(D_base_m2s) if np.ndim(D_base_m2s) == 0 else np.asarray(D_base_m2s, float)
        new = FlowEpoch(k_from, float(t_valid_s), int(window), D, uf_mps, vf_mps, detail, float(growth_exponent),
                        float(sequence_exponent))
        old = next((e for e in self.flows if e.identity == new.identity), None)
        if old is not None:
            if old.same_as(new):
                self.counters["flows_repeated"] += 1
                return old.k_from
            self._mark_dirty(old.k_from + 1)   # a refit of the same window replaces the old one
        if k_from < self.k:
            self.counters["flows_replayed"] += 1
        self.insert_flow(new)
        return k_from

    def add_leeway(self, t_valid_s: float, east_mps: float, north_mps: float, D_add_m2s: float,
                   uf_mps: np.ndarray, vf_mps: np.ndarray, detail: str = "") -> int:
        """Put a leeway in force from the lattice time at or after t_valid_s (the faces:
        the leeway's face velocities on the m grid); returns that lattice index."""
        natural = max(self.index_at(t_valid_s, "ceil"), 0)
        k_from = max(natural, self.oldest_kept)
        if k_from > natural:
            self.counters["leeways_beyond_replay"] += 1
        new = LeewayEpoch(k_from, float(t_valid_s), float(east_mps), float(north_mps), float(D_add_m2s),
                          uf_mps, vf_mps, detail)
        old = next((e for e in self.leeways if e.identity == new.identity), None)
        if old is not None:
            if old.same_as(new):
                self.counters["leeways_repeated"] += 1
                return old.k_from
            self._mark_dirty(old.k_from + 1)
        if k_from < self.k:
            self.counters["leeways_replayed"] += 1
        self.insert_leeway(new)
        return k_from

    def insert_leeway(self, e: LeewayEpoch) -> None:
        """Put a leeway epoch in at its own k_from (replacing one of the same identity)."""
        self.leeways = [x for x in self.leeways if x.identity != e.identity]
        bisect.insort(self.leeways, e, key=lambda x: x.order)
        self._mark_dirty(e.k_from + 1)

    def add_capture(self, t_s: float, capture_id: str, uav_id: int, corners_m: np.ndarray) -> int:
        """Apply a capture's footprint at the lattice time at or after t_s; returns it."""
        natural = self.index_at(t_s, "ceil")
        k = max(natural, self.oldest_kept + 1)
        if k > natural:
            self.counters["captures_beyond_replay"] += 1
        ev = CaptureEvent(k, float(t_s), str(capture_id), int(uav_id), np.asarray(corners_m, float))
        bisect.insort(self.captures.setdefault(k, []), ev, key=lambda e: e.order)
        if k <= self.k:
            self.counters["captures_replayed"] += 1
        self._mark_dirty(k)
        return k

    def pending_captures(self) -> list[CaptureEvent]:
        """Captures accepted for lattice times after the current state (not yet in m)."""
        return [ev for k in sorted(self.captures) if k > self.k for ev in self.captures[k]]

    def insert_flow(self, e: FlowEpoch) -> None:
        """Put an epoch in at its own k_from (replacing one of the same identity), e.g.
        one taken back from a checkpoint."""
        self.flows = [f for f in self.flows if f.identity != e.identity]
        bisect.insort(self.flows, e, key=lambda x: x.order)
        self._mark_dirty(e.k_from + 1)

    def insert_capture(self, ev: CaptureEvent) -> None:
        """Put back a capture event as it was (its own lattice index)."""
        bisect.insort(self.captures.setdefault(ev.k, []), ev, key=lambda e: e.order)
        self._mark_dirty(ev.k)

    # --- checkpoints --------------------------------------------------------------------
    def checkpoint_base(self, lag_s: float) -> int:
        """The newest kept state at least ``lag_s`` old (else the oldest): a checkpoint of
        it plus the inputs since lets a restart still place inputs up to lag_s late."""
        self.sync()
        old = [k for k in self._kept_order if (self.k - k) * self.step_s >= lag_s]
        return old[-1] if old else self._kept_order[0]

    def state_at(self, k: int) -> tuple[ProbabilityField, dict[int, list]]:
        """A copy of kept state k (its flow's faces installed) and the sensor's pass memory."""
        s, cur = self.kept[k], self._field
        m = np.zeros(cur.grid.shape)
        j0, j1, i0, i1 = s.box
        m[j0:j1, i0:i1] = s.m_box
        fld = ProbabilityField(cur.grid, m, t_s=self.t_at(k), D_m2s=s.D_m2s, scheme=cur.scheme, cfl=cur.cfl,
                               window_tol=cur.window_tol, mass_out=s.mass_out, mass_sensed=s.mass_sensed,
                               m0_total=cur.m0_total, substeps_done=s.substeps_done)
        e = self.epoch_at(k)
        fld.set_face_velocities(e.uf_mps, e.vf_mps)   # the flow alone: the leeway is its own input
        return fld, {u: list(v) for u, v in s.recent.items()}

    def inputs_after(self, k: int) -> tuple[list[FlowEpoch], list[CaptureEvent]]:
        """The flow epochs that drive the steps from k on, and the captures after k."""
        flows = [e for e in self.flows if e.k_from > k]
        return [self.epoch_at(k)] + flows, [ev for kk in sorted(self.captures) if kk > k for ev in self.captures[kk]]

    def leeways_after(self, k: int) -> list[LeewayEpoch]:
        """The leeway epochs in force from k on (the one at k first)."""
        return [self.leeway_at(k)] + [e for e in self.leeways if e.k_from > k]

    # --- state --------------------------------------------------------------------------
    @property
    def field(self) -> ProbabilityField:
        """The current state, with every input received so far in place."""
        self.sync()
        return self._field

    def epoch_at(self, k: int) -> FlowEpoch:
        """The flow epoch driving the step k -> k+1."""
        best = self.flows[0]
        for e in self.flows:
            if e.k_from <= k:
                best = e
            else:
                break
        return best

    def leeway_at(self, k: int) -> LeewayEpoch:
        """The leeway epoch in force for the step k -> k+1."""
        best = self.leeways[0]
        for e in self.leeways:
            if e.k_from <= k:
                best = e
            else:
                break
        return best

    def D_at(self, t_s: float) -> float | np.ndarray:
        k = self.index_at(t_s)
        return self._D(self.epoch_at(k), self.leeway_at(k), t_s)

    def _D(self, flow: FlowEpoch, leeway: LeewayEpoch, t_s: float) -> float | np.ndarray:
        """The flow's D(t) (scalar or per cell) plus the leeway's uncertainty term, capped at D_max."""
        D = flow.D_at(t_s, self.T_u_s, self.D_max_m2s, self.release_s)
        if not leeway.D_add_m2s:
            return D
        if np.ndim(D):
            return np.minimum(self.D_max_m2s, D + leeway.D_add_m2s)
        return float(min(self.D_max_m2s, D + leeway.D_add_m2s))

    def advance(self, t_s: float) -> int:
        """Evolve to the last lattice time <= t_s (never backwards); returns sub-steps."""
        self.sync()
        target = self.index_at(t_s)
        n = 0
        while self.k < target:
            n += self._step()
        return n

    def sync(self) -> None:
        """Roll back and replay to the current lattice time if an input landed in the past."""
        if self.dirty_from is None:
            return
        first, self.dirty_from = self.dirty_from, None
        if first > self.k:
            return
        base = max(k for k in self._kept_order if k < first)
        target = self.k
        self._restore(base)
        self.counters["replays"] += 1
        self.counters["replayed_steps"] += target - base
        while self.k < target:
            self._step()

    # --- internals ----------------------------------------------------------------------
    def _mark_dirty(self, k: int) -> None:
        k = max(k, self.oldest_kept + 1)   # nothing before the oldest kept state can change
        self.dirty_from = k if self.dirty_from is None else min(self.dirty_from, k)

    def _install_flow(self, e: FlowEpoch, lw: LeewayEpoch) -> None:
        cur = self._flow_in_field
        if cur is None or cur[0] is not e or cur[1] is not lw:
            key = (e, lw)
            if lw.east_mps == 0.0 and lw.north_mps == 0.0:
                self._field.set_face_velocities(e.uf_mps, e.vf_mps)
            else:
                fs = self._faces_sum
                if fs is None or fs[0][0] is not e or fs[0][1] is not lw:
                    self._faces_sum = fs = (key, e.uf_mps + lw.uf_mps, e.vf_mps + lw.vf_mps)
                self._field.set_face_velocities(fs[1], fs[2])
            self._flow_in_field = key

    def _step(self) -> int:
        fld, k = self._field, self.k + 1
        epoch, lw = self.epoch_at(self.k), self.leeway_at(self.k)
        self._install_flow(epoch, lw)
        t = self.t_at(k)
        fld.set_diffusion(self._D(epoch, lw, t))
        n = fld.step(self.step_s)
        fld.t_s = t                       # the lattice time exactly, no accumulated round-off
        for ev in self.captures.get(k, ()):
            self.sensor.apply(fld, ev.uav_id, ev.corners_m, True)
        self.k = k
        self._keep()
        return n

    def _keep(self) -> None:
        fld, k = self._field, self.k
        m = fld.m
        rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
        box = (int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1) if rows.size else (0, 0, 0, 0)
        j0, j1, i0, i1 = box
        self.kept[k] = _Kept(box, m[j0:j1, i0:i1].copy(), fld.mass_out, fld.mass_sensed, fld.substeps_done,
                             fld.D_m2s, self.sensor.pass_memory_state())
        if k not in self._kept_order:
            bisect.insort(self._kept_order, k)
        self._prune()

    def _prune(self) -> None:
        k_now = self.k
        h = self.step_s
        keep = []
        for k in self._kept_order:
            age = (k_now - k) * h
            if k >= k_now or (age <= self.dense_s and age <= self.horizon_s):
                keep.append(k)
            elif age > self.horizon_s:
                continue
            elif age <= self.mid_s:
                if k % self.mid_every == 0:
                    keep.append(k)
            elif k % self.far_every == 0:
                keep.append(k)
        if not keep:
            keep = [k_now]
        for k in set(self._kept_order) - set(keep):
            del self.kept[k]
        self._kept_order = keep
        oldest = keep[0]
        # inputs baked into the oldest kept state are never replayed again
        for k in [k for k in self.captures if k <= oldest]:
            del self.captures[k]
        while len(self.flows) > 1 and self.flows[1].k_from <= oldest:
            self.flows.pop(0)
        while len(self.leeways) > 1 and self.leeways[1].k_from <= oldest:
            self.leeways.pop(0)

    def _restore(self, k: int) -> None:
        s, fld = self.kept[k], self._field
        m = np.zeros(fld.grid.shape)
        j0, j1, i0, i1 = s.box
        m[j0:j1, i0:i1] = s.m_box
        fld.m = m
        fld.mass_out, fld.mass_sensed, fld.substeps_done = s.mass_out, s.mass_sensed, s.substeps_done
        fld.D_m2s, fld.t_s = s.D_m2s, self.t_at(k)
        self.sensor.restore_pass_memory(s.recent)
        self.k = k

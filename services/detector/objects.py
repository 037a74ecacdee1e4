"""Georeferenced detections fused across images into objects (core, no I/O).

A board seen from a UAV appears in two or three overlapping images of a pass, and again
on later passes; the operator should decide once per object, not per box. Positions are
ENU metres in the mission frame, times mission seconds.

Association (greedy, in time order). A detection first joins an object of the same class
that already has a view from the same image within ``same_image_merge_m`` (1 m, two sides
of a 0.5 m board) of it: one thing boxed twice (a second box on a board's edge), since two
boxes of one image share its pose and differ by the boxes' error only; the object counts
that image once, and its position is the mean over images of each image's mean view.
Otherwise it joins the nearest object of the same class that has no view from the same
image, when its distance to the object's predicted position is within ``gate_sigmas``
standard deviations of

    sigma^2 = geo_sigma_m^2 (1 + 1/n) + (drift_sigma_mps * dt)^2,

where n is the object's number of views, dt the time since its last view and
``geo_sigma_m`` the georeferencing error of one view (telemetry position and heading
errors: about 1 m per degree of heading at the image corners from 75 m, plus GPS).
The predicted position is the views' mean carried by the water: each view is moved from
its time to the asked time by ``drift(x, y, t0, t1)`` (the flow estimate; identity when
none), and ``drift_sigma_mps`` is how fast that prediction loses accuracy. Objects of the
search-object classes (``leeway_classes``: the boards, ``target``) also move with the
leeway, the wind's drift relative to the water: the ``LeewaySchedule`` the GCS believes
(from the wind estimate it is given, shared/leeway.py; never the simulator's truth),
integrated with the current in one RK4 (``flow_drift``). Drifters follow the water and
boats their own way, so they get the current only.

Evidence from the overlap. Every successful image whose footprint contained the object's
predicted position (at least ``edge_margin_m`` inside) had a chance to see it. With the
detector's per-image recall r and the probability q that a false alarm recurs at the
same place in another image (glint and foam move; a persistent clutter object does
not), the likelihood ratio of "real" against "false alarm" after k detections in N
covering images is that of the images beyond the first detection, the one that made the
object:

    LR = (r / q)^(k - 1) * ((1 - r) / (1 - q))^(N - k),

and the posterior P(real) = pi LR / (pi LR + 1 - pi), with pi = P(real | one detection),
the detector's per-image precision (the demo measured about 0.5): the first view's own
evidence is in pi already, and counting its r / q again would count it twice (Bayes'
rule, sequential updating: each covering image enters once). A pass covers a point about
2.2 times (53.4 m along track, 24 m between images): seen once when the other image of the
pass saw nothing gives LR = 0.14 for r = 0.9, q = 0.3, once in two passes (four covering
images) 0.003; seen once and covered by no other image LR = 1 (P(real) = pi); seen in both
images of a pass LR = 3, P(real) = 0.75; in three covering images, all three, LR = 9,
P(real) = 0.9 ("strong"). ``state`` is "strong" when P(real) >= ``strong``, "suspicious"
when LR < ``suspicious_lr`` (the other images and the score speak against it 2:1), else
"candidate". The per-image recall and precision are the detector's
measured figures (services/detector/weights/metrics.json) or the paper's.

Evidence from the score (``FusionConfig.score_likelihood``, when the detector's metrics
carry one): a false alarm scores lower than a board (on the validation split 9 of the
14 false boards above the threshold scored below 0.55, 10 of the 169 true ones). The
likelihood ratio of the views' mean score s (each image's best view once), g(s) =
f_real(s) / f_false(s) of the detections above the operating threshold, multiplies LR
once per object: the views of
one object (the same thing under the same light) score alike, so they are one piece of
evidence, not k. ``ScoreLikelihood``: a logistic fit of P(real | s) on the validation
split, log g(s) = a + b s - log(n_real / n_false) (posterior odds over prior odds), clipped
to [1 / G_MAX, G_MAX] against the fit's extrapolation from a few dozen false alarms.
Without one (no metrics, an older file, or too few false alarms on the validation split to
fit: the shipped weights' second-stage verifier, services.detector.verify, leaves 2 false
boards there, so their "target" has none) scores do not enter: the overlap alone.
By default a score can only lower LR (g capped at 1, ``score_raises`` False): the
validation split's false alarms are the renderer's mixed look, and the false alarms that
score like boards (fenders, pot buoys, a hull end-on: clutter the detector has seen too
little of) are exactly what it does not measure; letting high scores raise LR turned
those into alerts (services/detector/README.md, "Measured").
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from shared.drift import gridded_velocity, rk4_step
from shared.domain import SeaGrid
from shared.messages import FlowField

log = logging.getLogger("valun.detector.objects")

Drift = Callable[..., tuple[float, float]]   # (x_m, y_m, t0_s, t1_s[, leeway=LeewaySchedule]) -> (x_m, y_m)


@dataclass(frozen=True)
class LeewaySchedule:
    """The leeway (ENU m/s, relative to the water) believed over time: piecewise constant,
    entry k in force from ``t_from_s[k]`` (mission s); before the first entry the first
    one (the GCS puts its first leeway in force from the target deployment). Pure."""

    t_from_s: tuple[float, ...] = ()
    east_mps: tuple[float, ...] = ()
    north_mps: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        n = len(self.t_from_s)
        if len(self.east_mps) != n or len(self.north_mps) != n:
            raise ValueError("LeewaySchedule: t_from_s, east_mps and north_mps must have one length")
        if any(b < a for a, b in zip(self.t_from_s, self.t_from_s[1:])):
            raise ValueError("LeewaySchedule: t_from_s must be non-decreasing")

    def with_entry(self, t_s: float, east_mps: float, north_mps: float) -> "LeewaySchedule":
        """The schedule with a leeway in force from t_s (kept only when it changes the value;
        an entry older than the last replaces the ones after it)."""
        if not (math.isfinite(t_s) and math.isfinite(east_mps) and math.isfinite(north_mps)):
            return self
        keep = [k for k, t in enumerate(self.t_from_s) if t < t_s]
        same = bool(keep) and (self.east_mps[keep[-1]], self.north_mps[keep[-1]]) == (float(east_mps), float(north_mps))
        if same and len(keep) == len(self.t_from_s):
            return self
        add = () if same else (float(t_s),)
        return LeewaySchedule(tuple(self.t_from_s[k] for k in keep) + add,
                              tuple(self.east_mps[k] for k in keep) + ((float(east_mps),) if add else ()),
                              tuple(self.north_mps[k] for k in keep) + ((float(north_mps),) if add else ()))

    def at(self, t_s: float) -> tuple[float, float]:
        """The leeway in force at t_s (m/s ENU); (0, 0) for an empty schedule."""
        if not self.t_from_s:
            return 0.0, 0.0
        k = max(0, int(np.searchsorted(self.t_from_s, t_s, side="right")) - 1)
        return self.east_mps[k], self.north_mps[k]

    def displacement(self, t0_s: float, t1_s: float) -> tuple[float, float]:
        """The integral of the leeway from t0_s to t1_s (m; negative time reverses it)."""
        if not self.t_from_s or t0_s == t1_s:
            return 0.0, 0.0
        sign, a, b = (1.0, t0_s, t1_s) if t1_s > t0_s else (-1.0, t1_s, t0_s)
        edges = [a] + [t for t in self.t_from_s if a < t < b] + [b]
        dx = dy = 0.0
        for lo, hi in zip(edges, edges[1:]):
            e, n = self.at(0.5 * (lo + hi))
            dx += e * (hi - lo)
            dy += n * (hi - lo)
        return sign * dx, sign * dy


def flow_drift(flows: list[FlowField], max_step_s: float = 60.0) -> Drift:
    """The drift of a point by the fitted flows, each steady from its t_valid_s (RK4 steps
    of at most ``max_step_s``, forward or backward in time); identity before the first.
    ``leeway`` (a LeewaySchedule) adds the object's leeway to the current inside the RK4
    (ENU m/s); before the first flow the point moves with the leeway alone."""
    ok = sorted((f for f in flows if f.status == "ok"), key=lambda f: f.t_valid_s)
    t_valid = np.array([f.t_valid_s for f in ok])
    vel = [gridded_velocity(SeaGrid(f.grid.x0_m, f.grid.y0_m, f.grid.cell_m, f.grid.nx, f.grid.ny,
                                    np.ones((f.grid.ny, f.grid.nx), bool)),
                            np.nan_to_num(np.asarray(f.u_mps, float)), np.nan_to_num(np.asarray(f.v_mps, float)))
           for f in ok]

    def drift(x: float, y: float, t0: float, t1: float, leeway: LeewaySchedule | None = None) -> tuple[float, float]:
        if t0 == t1:
            return x, y
        k = int(np.searchsorted(t_valid, min(t0, t1), side="right")) - 1
        if k < 0:
            if leeway is None:
                return x, y
            dx, dy = leeway.displacement(t0, t1)
            return x + dx, y + dy
        cur = vel[k]
        if leeway is None:
            fn = cur
        else:
            def fn(p: np.ndarray, t_s: float) -> np.ndarray:
                return cur(p) + np.asarray(leeway.at(float(t_s)), float)
        n = max(1, int(math.ceil(abs(t1 - t0) / max_step_s)))
        h = (t1 - t0) / n
        xy = np.array([[x, y]], float)
        for i in range(n):
            xy = rk4_step(fn, xy, h, t0 + i * h)
        return float(xy[0, 0]), float(xy[0, 1])
    drift.takes_leeway = True   # type: ignore[attr-defined]
    return drift


def detection_id(capture_id: str, cls: str, box_px) -> str:
    """Stable id of a detection: its image, class and box (so a re-delivery is the same)."""
    b = np.asarray(box_px, float).ravel()
    box = "-".join(str(int(round(v))) for v in b[:4]) if b.size >= 4 else "nobox"
    return f"{capture_id}_{cls}_{box}"


@dataclass(frozen=True)
class ScoreLikelihood:
    """g(s) = f_real(s) / f_false(s) of one class's detection scores above ``threshold``
    (module docstring): log g = a + b s - log(n_real / n_false), clipped. Pure."""

    a: float
    b: float
    n_real: int
    n_false: int
    threshold: float

    G_MAX = 20.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.a) and math.isfinite(self.b)) or self.n_real < 1 or self.n_false < 1:
            raise ValueError(f"ScoreLikelihood: finite a, b and n_real, n_false >= 1 required, got {self!r}")

    def ratio(self, score: float) -> float:
        """g(score); 1 (no evidence) for a non-finite score."""
        if not math.isfinite(score):
            return 1.0
        log_g = self.a + self.b * score - math.log(self.n_real / self.n_false)
        return math.exp(min(max(log_g, -math.log(self.G_MAX)), math.log(self.G_MAX)))

    def to_dict(self) -> dict:
        return {"a": self.a, "b": self.b, "n_real": self.n_real, "n_false": self.n_false, "threshold": self.threshold}

    @classmethod
    def from_dict(cls, d: dict) -> "ScoreLikelihood":
        return cls(float(d["a"]), float(d["b"]), int(d["n_real"]), int(d["n_false"]), float(d["threshold"]))


@dataclass(frozen=True)
class FusionConfig:
    geo_sigma_m: float = 4.0          # one view's georeferencing error (1 sigma, metres)
    drift_sigma_mps: float = 0.05     # growth of the position error between views (m/s)
    gate_sigmas: float = 3.0
    recall: float = 0.68              # per image: P(detected | the object is in the footprint)
    recur_false: float = 0.3          # q: P(a false alarm recurs at the same place in a covering image)
    prior_real: float = 0.5           # pi: P(a new detection is a real object) ~ per-image precision
    strong: float = 0.85              # P(real) at or above: "strong"
    suspicious_lr: float = 0.5        # likelihood ratio below (the misses outweigh the views): "suspicious"
    edge_margin_m: float = 3.0        # a position this close to a footprint edge does not count as covered
    same_image_merge_m: float = 1.0   # a second box of one image this close to a view of an object joins it (0: never)
    # per class: the score's likelihood ratio (module docstring); empty: scores not used
    score_likelihood: tuple[tuple[str, ScoreLikelihood], ...] = ()
    score_raises: bool = False        # let a high score raise LR (g > 1); default: it can only lower it

    def __post_init__(self) -> None:
        for k in ("recall", "recur_false", "prior_real"):
            v = getattr(self, k)
            if not (0.0 < v < 1.0):
                raise ValueError(f"FusionConfig.{k} must be in (0, 1), got {v!r}")
        if self.geo_sigma_m <= 0 or self.drift_sigma_mps < 0 or self.gate_sigmas <= 0 or not (
                self.same_image_merge_m >= 0):
            raise ValueError("FusionConfig: geo_sigma_m and gate_sigmas must be > 0, drift_sigma_mps and "
                             "same_image_merge_m >= 0")

    def score_ratio(self, cls: str, score: float) -> float:
        """g(score) of the class's ScoreLikelihood; 1 when it has none."""
        for c, lk in self.score_likelihood:
            if c == cls:
                return lk.ratio(score)
        return 1.0


def fusion_config(metrics: dict | None = None, recall: float | None = None, **kw) -> FusionConfig:
    """The FusionConfig of the detector in use: its per-image ``recall`` (the GCS's r) and
    the score likelihoods its evaluation measured (``metrics["score_likelihood"]``, written
    by ``valun detector eval``; ``score_likelihood=()`` in ``kw``: none); a malformed entry
    is logged and left out; other FusionConfig fields from ``kw``. Pure but for the log."""
    lks = []
    table = (metrics or {}).get("score_likelihood") or {}
    if not isinstance(table, dict):
        log.warning("score_likelihood is a %s, not a table: scores not used", type(table).__name__)
        table = {}
    for cls, d in sorted(table.items()):
        try:
            lks.append((str(cls), ScoreLikelihood.from_dict(d)))
        except (KeyError, TypeError, ValueError) as exc:
            log.warning("score likelihood of %s unusable (%s): scores not used for it", cls, exc)
    if recall is not None and math.isfinite(recall):
        kw["recall"] = min(max(float(recall), 0.01), 0.99)
    kw.setdefault("score_likelihood", tuple(lks))
    return FusionConfig(**kw)


@dataclass(frozen=True)
class View:
    det_id: str
    capture_id: str
    uav_id: int
    t_s: float
    x_m: float
    y_m: float
    score: float
    box_px: tuple[float, float, float, float]


@dataclass
class FusedObject:
    object_id: str
    cls: str
    views: list[View] = field(default_factory=list)
    x_m: float = math.nan              # fused position at t_s (the last view's time)
    y_m: float = math.nan
    t_s: float = math.nan
    covering: int = 0                  # successful images that covered it
    seen: int = 0                      # of those, images with a view of it
    likelihood_ratio: float = 1.0
    p_real: float = math.nan
    state: str = "candidate"           # strong | candidate | suspicious

    @property
    def best(self) -> View:
        return max(self.views, key=lambda v: v.score)

    @property
    def confidence(self) -> float:
        """The combined confidence shown to the operator: P(real) from the overlap evidence."""
        return self.p_real


@dataclass(frozen=True)
class _Capture:
    capture_id: str
    t_s: float
    poly: np.ndarray                   # [4, 2] ENU metres
    bbox: tuple[float, float, float, float]


def _inside_convex(poly: np.ndarray, x: float, y: float, margin: float) -> bool:
    """Point at least ``margin`` inside a convex polygon (any orientation)."""
    n = len(poly)
    area2 = 0.0
    for k in range(n):
        x0, y0 = poly[k]
        x1, y1 = poly[(k + 1) % n]
        area2 += x0 * y1 - x1 * y0
    sgn = 1.0 if area2 >= 0 else -1.0
    for k in range(n):
        x0, y0 = poly[k]
        x1, y1 = poly[(k + 1) % n]
        ex, ey = x1 - x0, y1 - y0
        L = math.hypot(ex, ey)
        if L == 0:
            continue
        if sgn * (ex * (y - y0) - ey * (x - x0)) / L < margin:
            return False
    return True


class ObjectFuser:
    """Fuses detections into objects and scores them with the images that covered them."""

    def __init__(self, cfg: FusionConfig | None = None, drift: Drift | None = None,
                 leeway: LeewaySchedule | None = None, leeway_classes: tuple[str, ...] = ("target",)) -> None:
        self.cfg = cfg or FusionConfig()
        self.drift = drift                 # the current (flow estimate)
        self.leeway = leeway               # the leeway believed, for the classes in leeway_classes
        self.leeway_classes = tuple(leeway_classes)
        self.objects: dict[str, FusedObject] = {}
        self._captures: dict[str, _Capture] = {}
        self._det_object: dict[str, str] = {}
        self._arrays = None

    # -- inputs -------------------------------------------------------------------------
    def add_capture(self, capture_id: str, t_s: float, footprint_xy_m, success: bool = True) -> None:
        """A captured image and its footprint corners [4, 2] (ENU m); failed captures saw nothing."""
        fp = np.asarray(footprint_xy_m, float)
        if not success or fp.shape != (4, 2) or not np.all(np.isfinite(fp)):
            return
        self._captures[capture_id] = _Capture(capture_id, float(t_s), fp,
                                              (fp[:, 0].min(), fp[:, 1].min(), fp[:, 0].max(), fp[:, 1].max()))

    def add_detection(self, det_id: str, capture_id: str, uav_id: int, t_s: float, cls: str, score: float,
                      x_m: float, y_m: float, box_px=(math.nan,) * 4) -> str | None:
        """Add one georeferenced detection; returns its object's id (None without a position).
        A detection already added (same id) is not added twice."""
        if det_id in self._det_object:
            return self._det_object[det_id]
        if not (math.isfinite(x_m) and math.isfinite(y_m) and math.isfinite(t_s)):
            return None
        v = View(det_id, capture_id, int(uav_id), float(t_s), float(x_m), float(y_m), float(score),
                 tuple(float(b) for b in list(box_px)[:4]))
        best, best_d = None, math.inf
        c = self.cfg
        for o in self.objects.values():              # the same thing boxed twice in one image
            if o.cls != cls:
                continue
            for w in o.views:
                if w.capture_id == capture_id:
                    d = math.hypot(v.x_m - w.x_m, v.y_m - w.y_m)
                    if d <= c.same_image_merge_m and d < best_d:
                        best, best_d = o, d
        if best is None:                             # else the nearest object this image has not seen
            for o in self.objects.values():
                if o.cls != cls or any(w.capture_id == capture_id for w in o.views):
                    continue
                px, py = self.position_at(o, v.t_s)
                dt = abs(v.t_s - o.t_s)
                sigma = math.sqrt(c.geo_sigma_m ** 2 * (1 + 1 / len(o.views)) + (c.drift_sigma_mps * dt) ** 2)
                d = math.hypot(v.x_m - px, v.y_m - py)
                if d <= c.gate_sigmas * sigma and d < best_d:
                    best, best_d = o, d
        if best is None:                                  # a new object, named after its first view
            best = FusedObject(f"obj_{det_id}", cls)
            self.objects[best.object_id] = best
        best.views.append(v)
        best.views.sort(key=lambda w: (w.t_s, w.det_id))
        self._refit(best)
        self._det_object[det_id] = best.object_id
        return best.object_id

    # -- geometry -----------------------------------------------------------------------
    def _move(self, x: float, y: float, t0: float, t1: float, cls: str = "") -> tuple[float, float]:
        """(x, y) at t0 carried to t1 by the current, plus the leeway for the leeway classes."""
        if t0 == t1:
            return x, y
        lw = self.leeway if (self.leeway is not None and self.leeway.t_from_s and cls in self.leeway_classes) else None
        if self.drift is None:
            if lw is None:
                return x, y
            dx, dy = lw.displacement(t0, t1)
            return x + dx, y + dy
        if lw is None:
            return self.drift(x, y, t0, t1)
        if getattr(self.drift, "takes_leeway", False):
            return self.drift(x, y, t0, t1, leeway=lw)
        x1, y1 = self.drift(x, y, t0, t1)          # a plain current drift: the leeway added beside it
        dx, dy = lw.displacement(t0, t1)
        return x1 + dx, y1 + dy

    def _refit(self, o: FusedObject) -> None:
        """Position at the last view's time: the mean over images of each image's mean view
        (an image with two boxes of the object counts once)."""
        t = o.views[-1].t_s
        per_image: dict[str, list[View]] = {}
        for w in o.views:
            per_image.setdefault(w.capture_id, []).append(w)
        pts = np.array([self._move(float(np.mean([w.x_m for w in ws])), float(np.mean([w.y_m for w in ws])),
                                   ws[0].t_s, t, o.cls) for ws in per_image.values()])
        o.x_m, o.y_m, o.t_s = float(pts[:, 0].mean()), float(pts[:, 1].mean()), t

    def set_leeway(self, leeway: LeewaySchedule | None) -> None:
        """A new leeway belief: the fused positions of the leeway classes are recomputed."""
        self.leeway = leeway
        for o in self.objects.values():
            if o.cls in self.leeway_classes:
                self._refit(o)

    def position_at(self, o: FusedObject, t_s: float) -> tuple[float, float]:
        """The object's predicted position at t_s (ENU m)."""
        return self._move(o.x_m, o.y_m, o.t_s, t_s, o.cls)

    # -- evidence -----------------------------------------------------------------------
    def score(self, o: FusedObject) -> FusedObject:
        """Count the covering images and set the likelihood ratio, P(real) and state."""
        c = self.cfg
        seen_caps = {w.capture_id for w in o.views}
        covering = seen = 0
        caps = self._capture_arrays()
        if caps is not None:
            ids, t, bb, polys = caps
            # prefilter on the footprints' boxes around the object's position, grown by how
            # far the water could have carried it (0.5 m/s) between the object's time and each image
            grow = 0.5 * np.abs(t - o.t_s) + c.edge_margin_m
            near = ((bb[:, 0] - grow <= o.x_m) & (o.x_m <= bb[:, 2] + grow)
                    & (bb[:, 1] - grow <= o.y_m) & (o.y_m <= bb[:, 3] + grow))
            for k in np.flatnonzero(near):
                if ids[k] in seen_caps:
                    continue
                x, y = self.position_at(o, float(t[k]))
                if _inside_convex(polys[k], x, y, c.edge_margin_m):
                    covering += 1
            have = seen_caps & self._captures.keys()
            covering += len(have)
            seen += len(have)
        # views whose image footprint was never reported still count as seen
        missing = len(seen_caps - self._captures.keys())
        covering += missing
        seen += missing
        o.covering, o.seen = covering, seen
        # the first view made the object (its evidence is the prior pi): the others count
        log_lr = (max(seen - 1, 0) * math.log(c.recall / c.recur_false)
                  + (covering - seen) * math.log((1 - c.recall) / (1 - c.recur_false)))
        if c.score_likelihood and o.views:
            best: dict[str, float] = {}          # each image's best view: an image counts once
            for w in o.views:
                best[w.capture_id] = max(best.get(w.capture_id, -math.inf), w.score)
            g = c.score_ratio(o.cls, float(np.mean(list(best.values()))))
            log_lr += math.log(g if c.score_raises else min(g, 1.0))
        o.likelihood_ratio = math.exp(max(min(log_lr, 700.0), -700.0))
        prior_odds = c.prior_real / (1 - c.prior_real)
        odds = prior_odds * o.likelihood_ratio
        o.p_real = odds / (1.0 + odds)
        o.state = ("strong" if o.p_real >= c.strong else "suspicious" if o.likelihood_ratio < c.suspicious_lr
                   else "candidate")
        return o

    def _capture_arrays(self):
        if not self._captures:
            return None
        if self._arrays is None or self._arrays[0] != len(self._captures):
            caps = list(self._captures.values())
            self._arrays = (len(caps), [x.capture_id for x in caps], np.array([x.t_s for x in caps]),
                            np.array([x.bbox for x in caps]), np.stack([x.poly for x in caps]))
        return self._arrays[1:]

    def scored(self) -> list[FusedObject]:
        """Every object, scored, most recent first."""
        return sorted((self.score(o) for o in self.objects.values()), key=lambda o: o.t_s, reverse=True)

    def object_of(self, det_id: str) -> str | None:
        return self._det_object.get(det_id)

"""The sea simulator's ground-truth surface current, and drifters/targets advected by it.

Pure numerics, no I/O. Frame: the mission's ENU frame (shared.geo), metres; velocities
m/s east (u) / north (v); time t_s is mission time (UTC Unix seconds).

The truth is deliberately NOT the flow-fit service's surrogate model (a Navier-Stokes
solution driven by boundary control points): it is a sum of kinematic components, all
built so that no water flows through the coast:

- coast-following circulation: stream function psi_m(d) of the distance to coast d, so
  its streamlines are the iso-distance lines and the flow runs along the coast (land on
  the right: cyclonic), strongest near the coast and fading over ``mean_length_m``;
- a drifting Gaussian eddy whose centre moves slowly around the widest part of the bay;
- divergence-free small-scale noise: the curl of two smooth random stream functions,
  blended in time so the pattern evolves;
- a tidal oscillation along ``tidal_dir_deg`` (M2 by default).

The stream-function parts (circulation, eddy, noise) are multiplied by a taper c(d) that
is 0 on the coast, which makes the coast a streamline (psi = 0: zero normal flow) while
the flow stays divergence-free. The tide cannot be divergence-free in a closed bay (it
fills and empties it), so its velocity itself is tapered to 0 at the coast. Velocity is
0 on land cells. Outside the grid's box the water continues: the edge values are used.

Static fields live on ``scenario.grid`` (20 m) and are read by bilinear interpolation
(SeaGrid.bilinear), so point evaluation costs a few microseconds per point.

Parameters come from ``scenario.truth`` (see scenarios/valun_bay.toml): seed,
mean_speed_mps, eddy_speed_mps, eddy_radius_m, tidal_amp_mps, tidal_period_s,
noise_speed_mps, windage, wind_mps [east, north], gps_noise_m; optional: mean_length_m,
coast_taper_m, eddy_center {lat, lon}, eddy_path_radius_m, eddy_period_s, eddy_sign,
tidal_dir_deg, tidal_phase_deg, noise_length_m, noise_period_s.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from shared.domain import SeaGrid
from shared.drift import rk4_step

# Longest advection step (mission seconds): 30 s moves a drifter under 5 m, a quarter of
# the 20 m grid, so RK4 is converged (the tests check it) and a step can not jump over a
# coastal cell; catching up hours of drift stays quick.
DEFAULT_STEP_S = 30.0


@dataclass(frozen=True)
class TruthParams:
    seed: int = 7
    mean_speed_mps: float = 0.08
    mean_length_m: float = 700.0
    coast_taper_m: float = 60.0
    eddy_speed_mps: float = 0.10
    eddy_radius_m: float = 900.0
    eddy_path_radius_m: float = 500.0
    eddy_period_s: float = 6 * 3600.0
    eddy_sign: float = -1.0  # -1: anticyclonic (clockwise)
    tidal_amp_mps: float = 0.03
    tidal_period_s: float = 44712.0
    tidal_dir_deg: float = 0.0  # course of the flood current, clockwise from north
    tidal_phase_deg: float = 0.0
    tidal_taper_m: float = 300.0
    noise_speed_mps: float = 0.015
    noise_length_m: float = 250.0
    noise_period_s: float = 3 * 3600.0
    windage: float = 0.02
    wind_e_mps: float = 0.0
    wind_n_mps: float = 0.0
    gps_noise_m: float = 3.0

    @classmethod
    def from_dict(cls, d: dict, seed: int | None = None) -> "TruthParams":
        kw = {}
        for name in cls.__dataclass_fields__:
            if name in d:
                kw[name] = type(getattr(cls, name))(d[name])
        if "wind_mps" in d:
            kw["wind_e_mps"], kw["wind_n_mps"] = (float(v) for v in d["wind_mps"])
        if seed is not None:
            kw["seed"] = int(seed)
        return cls(**kw)


def _grad(field: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(d/dx, d/dy) of a cell-centred [ny, nx] field (rows northward)."""
    dy, dx = np.gradient(field, cell_m)
    return dx, dy


class SeaTruthModel:
    """Ground-truth current of a scenario (see module docstring)."""

    def __init__(self, scenario, seed: int | None = None) -> None:
        self.scenario = scenario
        self.grid: SeaGrid = scenario.grid
        self.params = p = TruthParams.from_dict(dataclasses.asdict(scenario.truth), seed)
        g = self.grid
        sea = g.sea
        self._land = ~sea
        d = g.distance_to_coast_m
        # Oscillations are phased from the scenario day's local midnight: deterministic.
        self.t_ref_s = scenario.clock_to_unix("00:00")
        rng = np.random.default_rng(p.seed)

        taper = np.where(sea, 1.0 - np.exp(-d / p.coast_taper_m), 0.0)
        # Smooth d a little so the circulation's streamlines do not carry the grid's
        # staircase coast; keep psi = 0 on land so the coast stays a streamline.
        d_s = ndimage.gaussian_filter(d, 80.0 / g.cell_m, mode="nearest")
        psi_mean = p.mean_speed_mps * p.mean_length_m * (1.0 - np.exp(-d_s / p.mean_length_m))
        psi_mean = np.where(sea, psi_mean * taper, 0.0)

        def noise_psi() -> np.ndarray:
            raw = ndimage.gaussian_filter(rng.standard_normal(g.shape), p.noise_length_m / g.cell_m, mode="wrap")
            raw = np.where(sea, raw * taper, 0.0)
            px, py = _grad(raw, g.cell_m)
            rms = float(np.sqrt(np.mean((px[sea] ** 2 + py[sea] ** 2)))) or 1.0
            return raw * (p.noise_speed_mps / rms)

        psi_n1, psi_n2 = noise_psi(), noise_psi()

        def vel(psi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            px, py = _grad(psi, g.cell_m)
            return np.where(sea, py, 0.0), np.where(sea, -px, 0.0)

        um, vm = vel(psi_mean)
        un1, vn1 = vel(psi_n1)
        un2, vn2 = vel(psi_n2)
        # The eddy is analytic (its centre moves): keep its taper and the taper's gradient.
        eddy_taper = np.where(sea, 1.0 - np.exp(-d_s / (0.5 * p.eddy_radius_m)), 0.0)
        ex, ey = _grad(eddy_taper, g.cell_m)
        tide_taper = np.where(sea, 1.0 - np.exp(-d / p.tidal_taper_m), 0.0)
        # Stacked [k, ny, nx] so one interpolation serves every field.
        self._fields = np.stack([um, vm, un1, vn1, un2, vn2, eddy_taper, ex, ey, tide_taper]).astype(np.float64)
        self.psi_mean = psi_mean

        # Eddy path: around the deepest-water point of the southern two thirds of the box
        # (the bay proper), unless the scenario fixes it.
        if scenario.truth.eddy_center is not None:
            c = dataclasses.asdict(scenario.truth.eddy_center)
            self.eddy_center0_m = scenario.frame.to_enu(float(c["lat"]), float(c["lon"]))
        else:
            dd = np.where(sea, d, 0.0).copy()
            dd[int(g.ny * 2 / 3):, :] = 0.0
            j, i = np.unravel_index(int(np.argmax(dd)), dd.shape)
            self.eddy_center0_m = (float(g.x_centers_m[i]), float(g.y_centers_m[j]))
        self._eddy_gamma = p.eddy_sign * p.eddy_speed_mps * p.eddy_radius_m * math.exp(0.5)
        self._eddy_phase0 = float(rng.uniform(0, 2 * math.pi))
        self._noise_phase0 = float(rng.uniform(0, 2 * math.pi))
        c = math.radians(p.tidal_dir_deg)
        self._tide_dir = (math.sin(c), math.cos(c))

    # --- fields ---------------------------------------------------------------------
    def _interp(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear interpolation of every static field: [k, *x.shape]."""
        g = self.grid
        fx = np.clip((x - g.x0_m) / g.cell_m - 0.5, 0.0, g.nx - 1.0)
        fy = np.clip((y - g.y0_m) / g.cell_m - 0.5, 0.0, g.ny - 1.0)
        i0 = np.minimum(fx.astype(int), g.nx - 2)
        j0 = np.minimum(fy.astype(int), g.ny - 2)
        tx, ty = fx - i0, fy - j0
        f = self._fields
        return ((1 - ty) * ((1 - tx) * f[:, j0, i0] + tx * f[:, j0, i0 + 1])
                + ty * ((1 - tx) * f[:, j0 + 1, i0] + tx * f[:, j0 + 1, i0 + 1]))

    def eddy_center_m(self, t_s):
        """Centre (x_m, y_m) of the drifting eddy at mission time t_s."""
        p = self.params
        a = self._eddy_phase0 + 2 * math.pi * (np.asarray(t_s, float) - self.t_ref_s) / p.eddy_period_s
        return (self.eddy_center0_m[0] + p.eddy_path_radius_m * np.cos(a),
                self.eddy_center0_m[1] + p.eddy_path_radius_m * np.sin(a))

    def on_land(self, x_m, y_m) -> np.ndarray:
        """True where a point is inside the grid's box on a land cell (outside the box
        the sea continues)."""
        g = self.grid
        x, y = np.asarray(x_m, float), np.asarray(y_m, float)
        j, i = g.cell_index(x, y)
        return g.inside(x, y) & self._land[j, i]

    def velocity(self, x_m, y_m, t_s) -> tuple[np.ndarray, np.ndarray]:
        """Truth current (u_mps east, v_mps north) at points and mission time t_s (all
        broadcast). 0 on land; no flow through the coast."""
        x, y, t = np.broadcast_arrays(np.asarray(x_m, float), np.asarray(y_m, float), np.asarray(t_s, float))
        u, v = self._compose(x, y, t, self._interp(x, y))
        land = self.on_land(x, y)
        return np.where(land, 0.0, u), np.where(land, 0.0, v)

    def _noise_phase(self, t) -> tuple[float, float]:
        """(cos, sin) of the random small-scale current's phase at t: its two static
        patterns rotate over ``noise_period_s``."""
        a = self._noise_phase0 + 2 * math.pi * (t - self.t_ref_s) / self.params.noise_period_s
        return np.cos(a), np.sin(a)

    def _tide_amplitude(self, t):
        """The tidal current's signed speed along ``tidal_dir_deg`` away from the coast (m/s)."""
        p = self.params
        return p.tidal_amp_mps * np.cos(2 * math.pi * (t - self.t_ref_s) / p.tidal_period_s
                                        + math.radians(p.tidal_phase_deg))

    def _compose(self, x: np.ndarray, y: np.ndarray, t, fields) -> tuple[np.ndarray, np.ndarray]:
        """Sum of the components from the static fields' values at the points."""
        p = self.params
        um, vm, un1, vn1, un2, vn2, ec, ecx, ecy, tc = fields
        ca, sa = self._noise_phase(t)
        u = um + ca * un1 + sa * un2  # new arrays: the fields are never written
        v = vm + ca * vn1 + sa * vn2
        # eddy: velocity of c * psi_e = c * grad-perp(psi_e) + psi_e * grad-perp(c)
        xc, yc = self.eddy_center_m(t)
        R2 = p.eddy_radius_m ** 2
        dx, dy = x - xc, y - yc
        psi_e = self._eddy_gamma * np.exp(-(dx * dx + dy * dy) / (2 * R2))
        u += ec * (-psi_e * dy / R2) + psi_e * ecy
        v += -(ec * (-psi_e * dx / R2) + psi_e * ecx)
        tide = self._tide_amplitude(t) * tc
        u = u + tide * self._tide_dir[0]
        v = v + tide * self._tide_dir[1]
        return u, v

    def velocity_on_grid(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Truth current at every cell centre of ``scenario.grid``: (u, v) [ny, nx]
        (the static fields are cell-centred: no interpolation needed)."""
        X, Y = self.grid.meshgrid()
        u, v = self._compose(X, Y, float(t_s), self._fields)
        return np.where(self._land, 0.0, u), np.where(self._land, 0.0, v)

    def noise_velocity_on_grid(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The random small-scale part of ``velocity_on_grid(t_s)`` alone (u, v) [ny, nx]
        (m/s): what no estimator from drifters a few hundred metres apart can resolve. The
        flow-fit bench subtracts it for its bound "truth without the random current"."""
        ca, sa = self._noise_phase(float(t_s))
        f = self._fields
        return np.where(self._land, 0.0, ca * f[2] + sa * f[4]), np.where(self._land, 0.0, ca * f[3] + sa * f[5])

    def tide_velocity_on_grid(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The tidal part of ``velocity_on_grid(t_s)`` alone (u, v) [ny, nx] (m/s): what a
        perfect tidal prediction would give. The flow-fit bench uses its change for the
        bound "the steady truth with its tide's change"."""
        a = float(self._tide_amplitude(float(t_s)))
        tc = np.where(self._land, 0.0, self._fields[9])
        return a * tc * self._tide_dir[0], a * tc * self._tide_dir[1]

    def components_on_grid(self, t_s: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """``velocity_on_grid(t_s)`` split into its parts (u, v) [ny, nx] (m/s), which sum to
        it: "circulation" (the steady coast-following current), "eddy" (the drifting eddy),
        "random" (``noise_velocity_on_grid``) and "tide" (``tide_velocity_on_grid``). The
        flow-fit bench reports how much of the flow far from the drifters each part carries."""
        u, v = self.velocity_on_grid(t_s)
        f = self._fields
        circ = (np.where(self._land, 0.0, f[0]), np.where(self._land, 0.0, f[1]))
        rnd, tide = self.noise_velocity_on_grid(t_s), self.tide_velocity_on_grid(t_s)
        eddy = (u - circ[0] - rnd[0] - tide[0], v - circ[1] - rnd[1] - tide[1])
        return {"circulation": circ, "eddy": eddy, "random": rnd, "tide": tide}

    def leeway_mps(self) -> tuple[float, float]:
        """Wind-driven drift of a floating target (windage x wind), m/s east/north."""
        p = self.params
        return p.windage * p.wind_e_mps, p.windage * p.wind_n_mps

    def drift_velocity(self, x_m, y_m, t_s, windage: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Velocity of a floating object: the current, plus leeway for targets; 0 on land
        (a stranded object stays)."""
        u, v = self.velocity(x_m, y_m, t_s)
        if windage:
            lu, lv = self.leeway_mps()
            land = self.on_land(x_m, y_m)
            u = np.where(land, 0.0, u + lu)
            v = np.where(land, 0.0, v + lv)
        return u, v

    # --- advection --------------------------------------------------------------------
    def step(self, xy_m: np.ndarray, t_s: float, dt_s: float, windage: bool = False) -> np.ndarray:
        """One RK4 step (shared.drift) of floating objects [n, 2] from t_s over dt_s.
        Objects on land do not move; one whose step ends on land strands at that point."""
        xy = np.asarray(xy_m, float)

        def f(p: np.ndarray, tt) -> np.ndarray:
            return np.stack(self.drift_velocity(p[:, 0], p[:, 1], tt, windage), axis=1)

        nxt = rk4_step(f, xy, dt_s, t_s)
        stuck = self.on_land(xy[:, 0], xy[:, 1])
        return np.where(stuck[:, None], xy, nxt)

    def advect(self, xy_m: np.ndarray, t0_s: float, dt_s: float, windage: bool = False,
               step_s: float = DEFAULT_STEP_S) -> np.ndarray:
        """Positions [n, 2] after drifting from t0_s for dt_s (>= 0) with RK4 steps of at
        most ``step_s``. ``windage`` adds the targets' leeway. Stranded items stay."""
        xy = np.array(xy_m, float).reshape(-1, 2)
        if dt_s < 0:
            raise ValueError("advect runs forward in time only")
        n = max(1, int(math.ceil(dt_s / step_s - 1e-9))) if dt_s > 0 else 0
        h = dt_s / n if n else 0.0
        t = float(t0_s)
        for _ in range(n):
            xy = self.step(xy, t, h, windage)
            t += h
        return xy

    # --- scenario helpers ---------------------------------------------------------------
    def drifter_start(self, deployment: str) -> tuple[np.ndarray, np.ndarray, float]:
        """(ids int32 [n], xy_m [n, 2], deployment time) of a drifter deployment."""
        for dep in self.scenario.drifter_deployments:
            if dep.name == deployment:
                ids = np.array([d.id for d in dep.drifters], np.int32)
                x, y = self.scenario.frame.to_enu(np.array([d.lat for d in dep.drifters]),
                                                  np.array([d.lon for d in dep.drifters]))
                return ids, np.stack([np.atleast_1d(x), np.atleast_1d(y)], axis=1), dep.time_s
        raise KeyError(f"scenario {self.scenario.name} has no drifter deployment {deployment}")

    def target_start(self, deployment: str) -> tuple[np.ndarray, np.ndarray, float]:
        """(ids int32 [k], xy_m [k, 2], deployment time) of a target deployment."""
        d = self.scenario.deployment(deployment)
        xy = self.scenario.target_positions_m(deployment)
        return np.arange(1, len(xy) + 1, dtype=np.int32), xy, d.time_s

    def drifter_tracks(self, deployment: str, times_s) -> tuple[np.ndarray, np.ndarray]:
        """Truth drifter positions at increasing mission times: (ids [n], xy [len(times), n, 2]).
        Times before the deployment give the deployment position."""
        ids, xy0, t0 = self.drifter_start(deployment)
        return ids, self._tracks(xy0, t0, times_s, windage=False)

    def target_tracks(self, deployment: str, times_s) -> tuple[np.ndarray, np.ndarray]:
        """Truth target positions (current + leeway) at increasing times: (ids [k], xy [len, k, 2])."""
        ids, xy0, t0 = self.target_start(deployment)
        return ids, self._tracks(xy0, t0, times_s, windage=True)

    def drifter_positions(self, deployment: str, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        ids, tr = self.drifter_tracks(deployment, [t_s])
        return ids, tr[0]

    def target_positions(self, deployment: str, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        ids, tr = self.target_tracks(deployment, [t_s])
        return ids, tr[0]

    def _tracks(self, xy0: np.ndarray, t0: float, times_s, windage: bool) -> np.ndarray:
        times = np.asarray(times_s, float).ravel()
        if np.any(np.diff(times) < 0):
            raise ValueError("times must be increasing")
        out = np.empty((len(times), len(xy0), 2))
        xy, t = np.array(xy0, float), float(t0)
        for k, tk in enumerate(times):
            if tk > t:
                xy = self.advect(xy, t, tk - t, windage)
                t = tk
            out[k] = xy
        return out


class Drift:
    """Floating objects advected forward in mission time, incrementally (the sea-sim's
    live state). Before ``t0_s`` they are not in the water (``active`` False)."""

    def __init__(self, model: SeaTruthModel, ids: np.ndarray, xy0_m: np.ndarray, t0_s: float,
                 windage: bool = False) -> None:
        self.model, self.ids, self.windage = model, np.asarray(ids, np.int32), windage
        self.xy0_m = np.array(xy0_m, float).reshape(-1, 2)
        self.t0_s = float(t0_s)
        self.xy_m = self.xy0_m.copy()
        self.t_s = self.t0_s

    def active(self, t_s: float) -> bool:
        return t_s >= self.t0_s

    def at(self, t_s: float) -> np.ndarray:
        """Positions [n, 2] at t_s (>= the last call's time: moves forward only; an
        earlier time restarts from the deployment)."""
        if t_s < self.t_s:
            self.xy_m, self.t_s = self.xy0_m.copy(), self.t0_s
        if t_s > self.t_s:
            self.xy_m = self.model.advect(self.xy_m, self.t_s, t_s - self.t_s, self.windage)
            self.t_s = float(t_s)
        return self.xy_m.copy()

"""Every scenario option, declared once: name, type, default, unit, valid range, meaning.

A scenario TOML (scenarios/*.toml) is parsed into the frozen dataclasses below when it
loads (shared.scenario.load_scenario); everything else reads the typed attributes
(``scenario.flow.T_u_s``), never the TOML table with a default of its own. A value of the
wrong type, out of its range, not among its choices, or a key (or section) that is not
declared is a ``ConfigError`` naming the file, the section and the key.

After OpenDrift's model configuration (each option with type, default, min/max, units and
a description; opendrift.models.basemodel ``_add_config``). ``valun scenario show S``
prints the resolved configuration with units (shared.scenario.main).

Declaring an option: a dataclass field ``name: T = opt(default, unit, doc, lo=, hi=,
choices=)``. Types: float (an integer is accepted), int, str, bool, ``X | None``
(absent in the file -> None), ``tuple[T, ...]`` / fixed ``tuple[T1, T2]`` (a TOML array),
a nested section dataclass (a TOML table), ``tuple[Section, ...]`` (an array of tables),
and ``dict`` (a free table whose keys the consuming module validates itself; said so in
its doc).

Sections read by the simulators only ([truth], [sim_wind]) describe the simulated world:
nothing under services/ or shared/ outside the scenario loader reads them
(tests/test_truth_boundary.py).
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any

_MISSING = dataclasses.MISSING


class ConfigError(ValueError):
    """A scenario value that does not match its declaration (names file, section, key)."""


def opt(default: Any = _MISSING, unit: str = "", doc: str = "", *, lo: float | None = None,
        hi: float | None = None, choices: tuple | None = None, lo_open: bool = False) -> Any:
    """Declare one option (see the module doc). ``lo``/``hi`` are inclusive bounds
    (``lo_open``: strictly greater than ``lo``); no default: the key is required."""
    meta = {"unit": unit, "doc": doc, "lo": lo, "hi": hi, "choices": choices, "lo_open": lo_open}
    if default is _MISSING:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


# ---------------------------------------------------------------------------------------
# Sections
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class LatLonConfig:
    lat: float = opt(unit="deg", doc="latitude, WGS84", lo=-90.0, hi=90.0)
    lon: float = opt(unit="deg", doc="longitude, WGS84", lo=-180.0, hi=180.0)


@dataclass(frozen=True, kw_only=True)
class MissionConfig:
    name: str = opt(doc="scenario name: the root of every key (valun/<name>/...)")
    date: str = opt(doc="local date of the mission, ISO YYYY-MM-DD")
    utc_offset_h: float = opt(0.0, "h", "local clock = UTC + this", lo=-14.0, hi=14.0)
    origin: LatLonConfig = opt(doc="origin of the mission's local ENU frame (shared.geo)")


@dataclass(frozen=True, kw_only=True)
class DomainConfig:
    coastline: str = opt(doc="coastline GeoJSON, relative to the scenario file")
    bbox: tuple[float, float, float, float] = opt(unit="deg", doc="lon_min, lat_min, lon_max, lat_max")
    cell_m: float = opt(20.0, "m", "m-field / HEDAC grid cell", lo=1.0, hi=1000.0)
    flow_cell_m: float = opt(100.0, "m", "Navier-Stokes surrogate grid cell", lo=5.0, hi=5000.0)


@dataclass(frozen=True, kw_only=True)
class LandUnitConfig:
    lat: float = opt(unit="deg", doc="land unit (AIS receiver, weather station) latitude", lo=-90.0, hi=90.0)
    lon: float = opt(unit="deg", doc="land unit longitude", lo=-180.0, hi=180.0)
    alt_m: float = opt(0.0, "m", "land unit height above the sea", lo=-100.0, hi=9000.0)
    ais_udp_port: int = opt(10110, "", "UDP port the gateway listens on for NMEA 0183 (AIS and the weather "
                                       "station's MWV/MWD wind sentences)", lo=1, hi=65535)


D_INFLATIONS = ("additive", "multiplicative", "local")   # flow.D_inflation (services/flow_fit/uncertainty.py)
SEQUENCE_POOLINGS = ("rms", "per_drifter")   # flow.sequence_pooling (services/flow_fit/drift.py)


@dataclass(frozen=True, kw_only=True)
class FlowConfig:
    T_u_s: float = opt(600.0, "s", "flow update period (paper: 10 min)", lo=10.0, hi=86400.0)
    averaging_window_s: float = opt(120.0, "s", "fixes averaged per drifter for the fit", lo=0.0, hi=3600.0)
    n_cp_bounded: int = opt(8, "", "spline control points on the bounded model's open edges", lo=2, hi=64)
    n_cp_open: int = opt(8, "", "spline control points around the open (circular) model", lo=2, hi=64)
    eddy_viscosity_m2s: float = opt(5.0, "m^2/s", "eddy viscosity of the surrogate Navier-Stokes", lo=0.0,
                                    hi=1000.0, lo_open=True)
    open_radius_m: float = opt(3000.0, "m", "radius of the open (circular) model", lo=100.0, hi=100000.0)
    open_centre_m: tuple[float, float] | None = opt(None, "m", "ENU centre of the open model (absent: the box "
                                                               "centre)")
    wt_bound_mps: float = opt(0.3, "m/s", "|w_t| bound at the control points", lo=0.0, hi=5.0, lo_open=True)
    p_bound_m2s2: float = opt(0.02, "m^2/s^2", "|p0 / rho| bound at the control points", lo=0.0, hi=10.0,
                              lo_open=True)
    fit_budget_s: float = opt(30.0, "s", "wall-time budget per window of the fit (trust region; PSO with "
                                         "--method paper)", lo=0.1, hi=3600.0)
    fit_regularization_mps: float | None = opt(None, "m/s", "Tikhonov weight on the control values (absent: chosen "
                                                            "per window by leave-one-drifter-out cross-validation)",
                                               lo=0.0, hi=10.0)
    fit_time_trend: bool = opt(True, "", "fit each drifter's velocity as a straight line in time over the window "
                                         "(false: the paper's average over averaging_window_s)")
    trend_window_s: float | None = opt(None, "s", "span of fixes of the time-trend sample (absent: T_u_s)",
                                       lo=10.0, hi=86400.0)
    fit_residual_correction: bool = opt(True, "", "add the divergence-free, coast-tapered interpolation of the "
                                                  "surrogate's residual at the drifters")
    fit_small_scale_length_m: float = opt(350.0, "m", "correlation length of the current below the surrogate's "
                                                      "scale, in the correction's prior (a declared assumption about "
                                                      "the bay; services/flow_fit/fit.py small_scale_prior)",
                                          lo=1.0, hi=1e5)
    fit_small_scale_sigma_mps: float = opt(0.015, "m/s", "spread per component of that current (0: none; a "
                                                         "declared assumption, chosen on tuning truths and confirmed "
                                                         "on fresh ones, docs/flowfit.md)",
                                           lo=0.0, hi=1.0)
    fit_idw_weight: float = opt(0.5, "", "weight w of inverse-distance weighting of the fitting drifters in the "
                                         "published estimate, (1 - w) (surrogate + correction) + w IDW "
                                         "(services/flow_fit/interpolate.py; chosen on tuning truths, "
                                         "docs/flowfit.md; 0: the surrogate + correction alone)", lo=0.0, hi=1.0)
    ensemble_members: int = opt(32, "", "bootstrap members of the flow's uncertainty (0: none)", lo=0, hi=1000)
    min_fit_drifters: int = opt(3, "", "fewest fitting drifters for a fit", lo=1, hi=1000)
    D_estimator: str = opt("paper", "", "diffusion from the drift error S: paper S^2/(4 T_u), rao S^2/(2 T_u), "
                                        "mean_distance S^2/(pi T_u)", choices=("paper", "rao", "mean_distance"))
    D_inflation: str = opt("additive", "", "how the fitting drifters' drift errors widen the spread's per-cell D "
                                           "(services/flow_fit/uncertainty.py): additive (a uniform remainder "
                                           "D_res), multiplicative (k x the spread's D), local (each drifter's own "
                                           "remainder, interpolated)", choices=D_INFLATIONS)
    D_min_m2s: float = opt(0.05, "m^2/s", "floor of the m-field diffusion (the scalar D always; the "
                                                 "per-cell D only before drift errors are measured)", lo=0.0, hi=1000.0)
    D_max_m2s: float = opt(20.0, "m^2/s", "cap of the m-field diffusion", lo=0.0, hi=10000.0)
    growth_lag_s: float = opt(3600.0, "s", "lag of the second drift error (the field published this long ago, "
                                           "advected to now) that measures how D grows with a field's age past "
                                           "T_u (shared.drift.growth_exponent); 0: ballistic growth always",
                              lo=0.0, hi=86400.0)
    sequence_pooling: str = opt("per_drifter", "", "how the sequence exponent p_seq pools the drifters' held-out "
                                                   "errors (services/flow_fit/drift.py): per_drifter (the mean of "
                                                   "each drifter's own exponent; chosen by a rule on tuning truths, "
                                                   "docs/flowfit.md) or rms (the RMS one-window and whole-lag errors "
                                                   "over the drifters, before 22 Dec)", choices=SEQUENCE_POOLINGS)


@dataclass(frozen=True, kw_only=True)
class TruthConfig:
    """The simulated sea (simulators/sea/truth.py). Simulators only."""

    seed: int = opt(7, "", "seed of the truth current's random parts", lo=0)
    mean_speed_mps: float = opt(0.08, "m/s", "coast-following circulation speed", lo=0.0, hi=5.0)
    mean_length_m: float = opt(700.0, "m", "offshore decay length of the circulation", lo=1.0, hi=1e5)
    coast_taper_m: float = opt(60.0, "m", "current taper length at the coast", lo=1.0, hi=1e4)
    eddy_speed_mps: float = opt(0.10, "m/s", "drifting eddy peak speed", lo=0.0, hi=5.0)
    eddy_radius_m: float = opt(900.0, "m", "drifting eddy radius", lo=1.0, hi=1e5)
    eddy_path_radius_m: float = opt(500.0, "m", "radius of the eddy centre's circular path", lo=0.0, hi=1e5)
    eddy_period_s: float = opt(6 * 3600.0, "s", "period of the eddy centre's path", lo=1.0)
    eddy_sign: float = opt(-1.0, "", "-1 anticyclonic (clockwise), +1 cyclonic", choices=(-1.0, 1.0))
    eddy_center: LatLonConfig | None = opt(None, "deg", "centre of the eddy path (absent: the deepest water of the bay)")
    tidal_amp_mps: float = opt(0.03, "m/s", "tidal current amplitude", lo=0.0, hi=5.0)
    tidal_period_s: float = opt(44712.0, "s", "tidal period (M2 12.42 h)", lo=1.0)
    tidal_dir_deg: float = opt(0.0, "deg", "course of the flood current, clockwise from north", lo=-360.0, hi=360.0)
    tidal_phase_deg: float = opt(0.0, "deg", "tidal phase at local midnight", lo=-360.0, hi=360.0)
    tidal_taper_m: float = opt(300.0, "m", "tidal current taper length at the coast", lo=1.0, hi=1e5)
    noise_speed_mps: float = opt(0.015, "m/s", "rms of the random current", lo=0.0, hi=5.0)
    noise_length_m: float = opt(250.0, "m", "correlation length of the random current", lo=1.0, hi=1e5)
    noise_period_s: float = opt(3 * 3600.0, "s", "period over which the random current changes", lo=1.0)
    windage: float = opt(0.02, "", "true leeway of the simulated targets: fraction of the wind speed, downwind",
                         lo=0.0, hi=0.5)
    wind_mps: tuple[float, float] = opt((0.0, 0.0), "m/s", "true 10 m wind (east, north) the wind blows TOWARDS")
    gps_noise_m: float = opt(3.0, "m", "drifter GPS error (standard deviation per axis)", lo=0.0, hi=1000.0)
    detection_prob: float | None = opt(None, "", "true probability that the simulated detection of a target in "
                                                 "a taken image succeeds (absent: the sensing model's r)",
                                       lo=0.0, hi=1.0)


@dataclass(frozen=True, kw_only=True)
class SimWindConfig:
    """The sea simulator's weather station: reports the truth wind with an error (simulators only)."""

    bias_speed_mps: float = opt(0.0, "m/s", "bias added to the reported wind speed", lo=-20.0, hi=20.0)
    bias_dir_deg: float = opt(0.0, "deg", "bias added to the reported wind direction (clockwise)", lo=-180.0,
                              hi=180.0)
    noise_mps: float = opt(0.0, "m/s", "white noise per wind component and report (standard deviation)",
                           lo=0.0, hi=20.0)
    interval_s: float = opt(60.0, "s", "mission seconds between MWV/MWD reports", lo=1.0, hi=86400.0)
    talker: str = opt("WI", "", "NMEA talker id of the weather station (WI: weather instruments)")
    seed: int = opt(11, "", "seed of the report noise", lo=0)


@dataclass(frozen=True, kw_only=True)
class SearchConfig:
    """What the GCS is told about the search object and how it treats the wind."""

    category: str = opt("FV-DEBRIS", "", "leeway category of the search object (shared.leeway.CATEGORIES)")
    wind_sigma_mps: float = opt(1.0, "m/s", "wind error per component assumed when a wind source gives none",
                                lo=0.0, hi=20.0)
    wind_window_s: float = opt(600.0, "s", "wind estimates averaged over this window of mission time", lo=0.0,
                               hi=86400.0)
    leeway_update_s: float = opt(600.0, "s", "mission seconds between leeway updates of m (new wind estimates in "
                                             "between are averaged)", lo=1.0, hi=86400.0)
    leeway_tau_s: float = opt(0.0, "s", "decorrelation time of the leeway error: D_leeway = var * tau (0: half "
                                        "the drift time from the deployment to mid-search)", lo=0.0, hi=1e6)


@dataclass(frozen=True, kw_only=True)
class AisConfig:
    interval_s: float = opt(10.0, "s", "mission seconds between a drifter's AIS position reports", lo=0.1,
                            hi=3600.0)
    static_interval_s: float = opt(360.0, "s", "mission seconds between static-data reports", lo=1.0, hi=86400.0)
    msg_type: int = opt(18, "", "AIS position report type the drifters send", choices=(1, 2, 3, 18))
    max_late_s: float = opt(30.0, "s", "a sea simulator this far behind skips the reports it is late for",
                            lo=0.0, hi=3600.0)
    faults: dict | None = opt(None, "", "radio link faults (simulators.sea.ais.AisFaults validates the keys)")


@dataclass(frozen=True, kw_only=True)
class GatewayConfig:
    """Validation of the AIS fixes (services/drifter_gateway/validate.py)."""

    margin_m: float = opt(500.0, "m", "fixes this far outside the domain box are accepted", lo=0.0, hi=1e5)
    max_speed_mps: float = opt(2.0, "m/s", "fastest plausible drifter", lo=0.0, hi=100.0, lo_open=True)
    max_jump_m: float = opt(1000.0, "m", "a position this far from the track is a jump", lo=0.0, hi=1e6)
    jump_tolerance_m: float = opt(30.0, "m", "GPS tolerance added to the speed test", lo=0.0, hi=1e4)
    stale_s: float = opt(30.0, "s", "reject fixes older than this (mission s)", lo=0.0, hi=86400.0)
    future_s: float = opt(5.0, "s", "a report's UTC second may be this far ahead of the receive time", lo=0.0,
                          hi=60.0)
    duplicate_window_s: float = opt(120.0, "s", "an identical payload within this is a duplicate", lo=0.0,
                                    hi=86400.0)
    track_baseline_s: float = opt(60.0, "s", "baseline of the track velocity", lo=0.0, hi=86400.0)
    fragment_timeout_s: float = opt(10.0, "s", "an incomplete multi-sentence group expires after this", lo=0.0,
                                    hi=3600.0)
    wind_min_mps: float = opt(0.0, "m/s", "weather station wind speeds below this are rejected", lo=0.0, hi=100.0)
    wind_max_mps: float = opt(60.0, "m/s", "weather station wind speeds above this are rejected", lo=0.0,
                              hi=200.0)


@dataclass(frozen=True, kw_only=True)
class DetectorConfig:
    recall: float = opt(0.68, "", "recall of the detector when no measured table applies (the paper's YOLOv8 "
                                  "on real imagery)", lo=0.0, hi=1.0, lo_open=True)
    recall_source: str = opt("services/detector/weights/metrics.json", "",
                             "the shipped model's measured figures (services.detector.recall reads them)")
    recall_override: float | None = opt(None, "", "recall the sensing model uses whatever was measured (real "
                                                  "imagery: the figure of your own labelled set)", lo=0.0, hi=1.0,
                                        lo_open=True)
    image_w_px: int = opt(0, "px", "width of the images the detector is given (0: camera.render_w_px, what the "
                                   "UAVs deliver here)", lo=0, hi=100000)
    sea_state: str = opt("mixed", "", "sea state the recall is chosen for: mixed (the renderer's draw), calm, "
                                      "rough", choices=("mixed", "calm", "rough"))
    glint: str = opt("mixed", "", "sun glint the recall is chosen for (shared.render.named_conditions): mixed, "
                                  "none (overcast), strong (a low sun)", choices=("mixed", "none", "strong"))
    clutter: str = opt("mixed", "", "floating clutter the recall is chosen for: mixed, hard (much debris and "
                                    "small craft of board size)", choices=("mixed", "hard"))
    precision: float = opt(0.861, "", "the paper's YOLOv8 precision (reported beside ours)", lo=0.0, hi=1.0)


@dataclass(frozen=True, kw_only=True)
class HedacConfig:
    alpha: float = opt(5000.0, "m^2", "HEDAC potential's diffusion (alpha of the Helmholtz operator)", lo=0.0,
                       lo_open=True)
    beta: float = opt(0.1, "", "HEDAC potential's cooling coefficient", lo=0.0)
    control_dt_s: float = opt(3.0, "s", "control period (and the m lattice step)", lo=0.1, hi=600.0)
    min_clearance_m: float = opt(50.0, "m", "least separation between UAVs", lo=0.0, hi=1e4)
    min_turn_radius_m: float = opt(40.0, "m", "least turn radius of a UAV", lo=0.0, hi=1e4)
    sensing: str = opt("per_image", "", "per_image (paper) | per_pass", choices=("per_image", "per_pass"))
    replay_horizon_s: float = opt(7200.0, "s", "late inputs up to this old are put back at their time", lo=0.0,
                                  hi=1e6)
    checkpoint_lag_s: float = opt(120.0, "s", "the GCS checkpoint holds m this far behind the head", lo=0.0,
                                  hi=1e5)
    potential_solver: str = opt("auto", "", "HEDAC potential solve (services/gcs/potential.py): direct (factorised, "
                                            "exact), coarse (a coarser lattice), amg (warm-started AMG-CG), auto "
                                            "(direct up to 150 k sea cells, coarse on the auto lattice above)",
                                choices=("auto", "direct", "coarse", "amg"))
    potential_coarsen: int = opt(0, "", "coarse/auto solver: m-grid cells per lattice cell side; 0: from "
                                        "sqrt(alpha/beta) and the sea cells (potential.auto_coarsen)", lo=0, hi=32)


@dataclass(frozen=True, kw_only=True)
class CameraConfig:
    image_w_px: int = opt(unit="px", doc="full image width", lo=1, hi=100000)
    image_h_px: int = opt(unit="px", doc="full image height", lo=1, hi=100000)
    footprint_w_m: float = opt(unit="m", doc="footprint across track at the UAVs' altitude", lo=0.0, lo_open=True)
    footprint_h_m: float = opt(unit="m", doc="footprint along track", lo=0.0, lo_open=True)
    interval_s: float = opt(unit="s", doc="seconds between images", lo=0.0, lo_open=True)
    render_w_px: int = opt(0, "px", "width the UAV simulator renders (0: image_w_px)", lo=0, hi=100000)


@dataclass(frozen=True, kw_only=True)
class UavConfig:
    id: int = opt(doc="UAV id (MAVLink system id)", lo=1, hi=255)
    speed_mps: float = opt(unit="m/s", doc="search speed", lo=0.0, hi=100.0, lo_open=True)
    altitude_m: float = opt(unit="m", doc="search altitude above the sea", lo=1.0, hi=1000.0)
    endurance_s: float = opt(unit="s", doc="battery endurance", lo=0.0, lo_open=True)
    reserve_s: float = opt(120.0, "s", "endurance kept for the way home", lo=0.0)
    launch: LatLonConfig = opt(doc="launch point")


@dataclass(frozen=True, kw_only=True)
class DeploymentConfig:
    name: str = opt(doc="target deployment name")
    time: str = opt(doc="local clock time HH:MM[:SS] of the deployment")
    center: LatLonConfig = opt(doc="centre of the deployment")
    radius_m: float = opt(unit="m", doc="radius of the initial uniform disc of m", lo=0.0, lo_open=True)
    pattern: str = opt("plus", "", "layout of the simulated targets", choices=("plus",))
    n_targets: int = opt(4, "", "number of targets", lo=1, hi=100000)


@dataclass(frozen=True, kw_only=True)
class MissionEntryConfig:
    id: int = opt(doc="mission id", lo=0)
    start: str = opt(doc="local clock time the search starts")
    end: str = opt(doc="local clock time the search ends")
    deployment: str = opt(doc="the target deployment searched")
    uavs: tuple[int, ...] = opt(doc="UAV ids flying")


@dataclass(frozen=True, kw_only=True)
class DrifterConfig:
    id: int = opt(doc="drifter id", lo=0)
    mmsi: int = opt(doc="AIS MMSI", lo=0, hi=999999999)
    role: str = opt("fit", "", "fit (in the flow fit) | validation (held out)", choices=("fit", "validation"))
    lat: float = opt(unit="deg", doc="deployment latitude", lo=-90.0, hi=90.0)
    lon: float = opt(unit="deg", doc="deployment longitude", lo=-180.0, hi=180.0)


@dataclass(frozen=True, kw_only=True)
class DrifterDeploymentConfig:
    name: str = opt(doc="drifter deployment name")
    time: str = opt(doc="local clock time of the deployment")
    drifters: tuple[DrifterConfig, ...] = opt(doc="the drifters deployed")


@dataclass(frozen=True, kw_only=True)
class DemoConfig:
    """How ``valun demo`` and ``valun bench mission`` run the scenario's mission clock when
    their --drift-scale / --search-scale are not given (services.mission.mission.demo_scales)."""

    drift_scale: float = opt(60.0, "x", "mission seconds per wall second before the search (the drift period)",
                             lo=0.0, hi=1e5, lo_open=True)
    search_scale: float = opt(6.0, "x", "mission seconds per wall second from a minute before the search, at "
                                        "most (images_per_wall_s may lower it)", lo=0.0, hi=1e4, lo_open=True)
    images_per_wall_s: float = opt(4.0, "1/s", "images the UAV simulators may render (and the detector read) per "
                                               "wall second in all: the search clock is at most this x "
                                               "camera.interval_s / the mission's UAVs (0: no limit)",
                                   lo=0.0, hi=1e4)


# the scenario file: section -> (declaration, required)
SECTIONS: dict[str, tuple[type, bool]] = {
    "mission": (MissionConfig, True),
    "domain": (DomainConfig, True),
    "land_unit": (LandUnitConfig, True),
    "flow": (FlowConfig, False),
    "truth": (TruthConfig, False),
    "sim_wind": (SimWindConfig, False),
    "search": (SearchConfig, False),
    "ais": (AisConfig, False),
    "gateway": (GatewayConfig, False),
    "detector": (DetectorConfig, False),
    "hedac": (HedacConfig, False),
    "demo": (DemoConfig, False),
    "camera": (CameraConfig, True),
    "uavs": (UavConfig, False),                    # arrays of tables
    "deployments": (DeploymentConfig, False),
    "missions": (MissionEntryConfig, False),
    "drifter_deployments": (DrifterDeploymentConfig, False),
}
ARRAY_SECTIONS = ("uavs", "deployments", "missions", "drifter_deployments")


# ---------------------------------------------------------------------------------------
# Parsing
# ---------------------------------------------------------------------------------------

def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _optional_inner(tp: Any) -> Any | None:
    """X for ``X | None`` / ``Optional[X]``, else None."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0]
    return None


def _type_name(tp: Any) -> str:
    inner = _optional_inner(tp)
    if inner is not None:
        return f"{_type_name(inner)} (optional)"
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"array of {_type_name(args[0])}"
        return f"array of {len(args)} {'/'.join(sorted({_type_name(a) for a in args}))}"
    if dataclasses.is_dataclass(tp):
        return "table"
    return getattr(tp, "__name__", str(tp))


def _convert(tp: Any, v: Any, where: str) -> Any:
    inner = _optional_inner(tp)
    if inner is not None:
        return None if v is None else _convert(inner, v, where)
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {type(v).__name__} {v!r}")
        if not math.isfinite(float(v)):
            raise ConfigError(f"{where}: expected a finite number, got {v!r}")
        return float(v)
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"{where}: expected an integer, got {type(v).__name__} {v!r}")
        return int(v)
    if tp is bool:
        if not isinstance(v, bool):
            raise ConfigError(f"{where}: expected true/false, got {type(v).__name__} {v!r}")
        return v
    if tp is str:
        if not isinstance(v, str):
            raise ConfigError(f"{where}: expected a string, got {type(v).__name__} {v!r}")
        return v
    if tp is dict:
        if not isinstance(v, dict):
            raise ConfigError(f"{where}: expected a table, got {type(v).__name__} {v!r}")
        return types.MappingProxyType(dict(v))
    if typing.get_origin(tp) is tuple:
        if not isinstance(v, (list, tuple)):
            raise ConfigError(f"{where}: expected an array, got {type(v).__name__} {v!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], x, f"{where}[{i}]") for i, x in enumerate(v))
        if len(v) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(v)}")
        return tuple(_convert(a, x, f"{where}[{i}]") for i, (a, x) in enumerate(zip(args, v)))
    if dataclasses.is_dataclass(tp):
        if not isinstance(v, dict):
            raise ConfigError(f"{where}: expected a table, got {type(v).__name__} {v!r}")
        return parse_section(tp, v, where)
    raise TypeError(f"{where}: undeclarable type {tp!r}")  # a bug in a declaration


def _check_range(f: dataclasses.Field, v: Any, where: str) -> None:
    if v is None:
        return
    m = f.metadata
    unit = f" {m['unit']}" if m.get("unit") else ""
    if m.get("choices") is not None and v not in m["choices"]:
        raise ConfigError(f"{where}: {v!r} is not one of {', '.join(repr(c) for c in m['choices'])}")
    vals = v if isinstance(v, tuple) else (v,)
    for x in vals:
        if not isinstance(x, (int, float)) or isinstance(x, bool):
            continue
        lo, hi = m.get("lo"), m.get("hi")
        if lo is not None and (x <= lo if m.get("lo_open") else x < lo):
            raise ConfigError(f"{where}: {x}{unit} is below the valid range "
                              f"({'>' if m.get('lo_open') else '>='} {lo}{unit})")
        if hi is not None and x > hi:
            raise ConfigError(f"{where}: {x}{unit} is above the valid range (<= {hi}{unit})")


def parse_section(cls: type, table: dict[str, Any] | None, where: str) -> Any:
    """A TOML table -> the frozen declaration ``cls``; ``where`` names the file and section
    in errors ("scenarios/x.toml [flow]")."""
    table = dict(table or {})
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} "
                          f"(declared: {', '.join(sorted(names))})")
    hints = _hints(cls)
    kw = {}
    for f in dataclasses.fields(cls):
        key = f"{where} {f.name}"
        if f.name in table:
            v = _convert(hints[f.name], table[f.name], key)
        elif f.default is not _MISSING:
            v = f.default
        else:
            raise ConfigError(f"{key}: required key is missing")
        _check_range(f, v, key)
        kw[f.name] = v
    return cls(**kw)


def parse_sections(raw: dict[str, Any], file: str) -> dict[str, Any]:
    """Every section of a scenario file -> its declaration (arrays -> tuples of them)."""
    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{file}: unknown section{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} "
                          f"(declared: {', '.join(SECTIONS)})")
    out: dict[str, Any] = {}
    for name, (cls, required) in SECTIONS.items():
        if name not in raw and required:
            raise ConfigError(f"{file}: required section [{name}] is missing")
        v = raw.get(name)
        if name in ARRAY_SECTIONS:
            if v is not None and not isinstance(v, list):
                raise ConfigError(f"{file} [[{name}]]: expected an array of tables")
            out[name] = tuple(parse_section(cls, t if isinstance(t, dict) else _not_table(file, name, i, t),
                                            f"{file} [[{name}]][{i}]") for i, t in enumerate(v or []))
        else:
            if v is not None and not isinstance(v, dict):
                raise ConfigError(f"{file} [{name}]: expected a table")
            out[name] = parse_section(cls, v, f"{file} [{name}]")
    return out


def _not_table(file: str, name: str, i: int, v: Any) -> dict:
    raise ConfigError(f"{file} [[{name}]][{i}]: expected a table, got {type(v).__name__}")


# ---------------------------------------------------------------------------------------
# Showing
# ---------------------------------------------------------------------------------------

def _fmt(v: Any) -> str:
    if isinstance(v, types.MappingProxyType):
        v = dict(v)
    if dataclasses.is_dataclass(v):
        return "{ " + ", ".join(f"{f.name} = {_fmt(getattr(v, f.name))}" for f in dataclasses.fields(v)) + " }"
    if isinstance(v, tuple):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if v is None:
        return "(unset)"
    return repr(v)


def describe_section(obj: Any) -> list[tuple[str, str, str, str]]:
    """(key, value, unit, meaning) rows of one parsed section."""
    rows = []
    for f in dataclasses.fields(obj):
        m = f.metadata
        rng = ""
        if m.get("choices") is not None:
            rng = " [" + " | ".join(str(c) for c in m["choices"]) + "]"
        elif m.get("lo") is not None or m.get("hi") is not None:
            lo = "" if m.get("lo") is None else f"{'>' if m.get('lo_open') else '>='}{m['lo']:g}"
            hi = "" if m.get("hi") is None else f"<={m['hi']:g}"
            rng = f" [{' '.join(x for x in (lo, hi) if x)}]"
        rows.append((f.name, _fmt(getattr(obj, f.name)), m.get("unit", ""), m.get("doc", "") + rng))
    return rows


def format_config(sections: dict[str, Any]) -> str:
    """The resolved configuration, one line per key: key = value  unit  # meaning [range]."""
    lines: list[str] = []

    def block(title: str, obj: Any) -> None:
        lines.append(title)
        rows = describe_section(obj)
        wk = max((len(r[0]) for r in rows), default=0)
        wv = max((len(r[1]) for r in rows if len(r[1]) <= 40), default=0)
        for k, v, u, d in rows:
            lines.append(f"  {k.ljust(wk)} = {v.ljust(wv)}  {u.ljust(7)} # {d}")
        lines.append("")

    for name, val in sections.items():
        if isinstance(val, tuple):
            for i, item in enumerate(val):
                block(f"[[{name}]] #{i}", item)
        else:
            block(f"[{name}]", val)
    return "\n".join(lines)

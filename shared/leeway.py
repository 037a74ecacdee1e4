"""Leeway of search objects: the declared categories and the drift they add to the current.

Leeway is the object's drift relative to the surface water caused by the wind (and the
waves it raises) on its exposed area. After the US Coast Guard field experiments as
compiled by Allen and Plourde (1999), "Review of leeway: field experiments and
implementation", USCG R&D Center report CG-D-08-99, and Allen (2005), "Leeway divergence",
CG-D-05-05; the table below is the one OpenDrift's Leeway model tabulates
(opendrift/models/OBJECTPROP.DAT, MET Norway, updated 2011-08-25 from the SAROPS list;
published coefficients, not OpenDrift code).

Each category: downwind leeway ``L_d = a_d W10 + b_d`` and crosswind leeway
``L_c = a_c W10 + b_c`` for the right (+) and the left (-) crosswind branch (objects
"jibe" between them), with the standard deviation of each regression. Slopes ``a`` in
per cent of the 10 m wind speed W10 (so ``a W10`` with W10 in m/s is in cm/s), offsets
``b`` and standard deviations in cm/s. OpenDrift's convention for one drawn object
(``leeway_cms``): ``L = (a + eps/20) W10 + b + eps/2`` cm/s, ``eps ~ N(0, std)``, one
``eps`` per direction, a branch drawn with equal probability.

Frames: wind vectors are ENU components of where the air moves TOWARDS (m/s); downwind is
along the wind, crosswind-right is 90 degrees clockwise from downwind.

``leeway_estimate`` (pure) turns a category and a wind estimate with its error into what
the GCS's m needs: the mean leeway (m/s, ENU), its covariance, the two branches, and the
diffusion the uncertainty adds, ``D_leeway = (var_e + var_n) / 2 * tau`` (m^2/s). Why a
spread and not a mixture, and why that tau: docs/gcs.md, "What the GCS knows".
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

log = logging.getLogger("valun.leeway")


@dataclass(frozen=True)
class LeewayCategory:
    """One row of the leeway table (slopes % of W10, offsets and std cm/s)."""

    name: str
    description: str
    dw_slope_pct: float
    dw_offset_cms: float
    dw_std_cms: float
    cwr_slope_pct: float     # right (+) crosswind branch
    cwr_offset_cms: float
    cwr_std_cms: float
    cwl_slope_pct: float     # left (-) crosswind branch
    cwl_offset_cms: float
    cwl_std_cms: float


_ROWS = (
    ("PIW-1", "Person-in-water (PIW), unknown state (mean values)",
     0.96, 0.00, 12.00, 0.54, 0.00, 9.40, -0.54, 0.00, 9.40),
    ("PIW-2", ">PIW, vertical PFD type III conscious",
     0.48, 0.00, 8.30, 0.15, 0.00, 6.70, -0.15, 0.00, 6.70),
    ("PIW-3", ">PIW, sitting, PFD type I or II",
     1.60, -3.98, 2.42, 0.13, 0.33, 2.11, -0.13, -0.33, 2.11),
    ("PIW-4", ">PIW, survival suit (face up)",
     1.71, 1.12, 3.93, 1.36, -3.30, 1.71, -0.13, -2.65, 1.62),
    ("PIW-5", ">PIW, scuba suit (face up)",
     0.63, 0.00, 5.30, 0.31, 0.00, 4.50, -0.31, 0.00, 4.50),
    ("PIW-6", ">PIW, deceased (face down)",
     1.117, 10.2, 3.04, 0.04, 3.90, 4.05, -0.04, -3.90, 4.05),
    ("LIFE-RAFT-DB-10", "Life raft, deep ballast (DB) system, general, unknown capacity and loading (mean values)",
     3.52, -2.50, 6.10, 0.62, -3.00, 3.50, -0.45, -0.20, 3.60),
    ("LIFE-RAFT-DB-11", ">4-14 person capacity, deep ballast system, canopy (average)",
     3.50, -1.80, 6.40, 0.78, -3.60, 3.60, -0.47, -0.10, 3.90),
    ("LIFE-RAFT-DB-12", ">>4-14 person capacity, deep ballast system, no drogue",
     3.75, -2.30, 4.40, 0.78, -3.60, 3.60, -0.47, -0.10, 3.90),
    ("LIFE-RAFT-DB-13", ">>>4-14 person capacity, deep ballast system, canopy, no drogue, light loading",
     3.75, -2.32, 4.51, 1.00, -5.31, 3.91, -0.47, -0.14, 3.91),
    ("LIFE-RAFT-DB-14", ">>>4-14 person capacity, deep ballast system, no drogue, heavy loading",
     3.59, -1.92, 2.56, 0.48, -0.16, 2.17, -0.48, 0.16, 2.17),
    ("LIFE-RAFT-DB-15", ">>4-14 person capacity, deep ballast system, canopy, with drogue (average)",
     1.91, 0.90, 1.60, 0.78, -3.60, 3.60, -0.47, -0.10, 3.90),
    ("LIFE-RAFT-DB-16", ">>>4-14 person capacity, deep ballast system, canopy, with drogue, light loading",
     1.95, -0.53, 3.59, 0.21, 1.29, 2.15, -0.21, -1.29, 2.15),
    ("LIFE-RAFT-DB-17", ">>>4-14 person capacity, deep ballast system, canopy, with drogue, heavy loading",
     2.19, -0.96, 1.01, 1.39, -7.90, 1.46, -1.39, 7.90, 1.46),
    ("LIFE-RAFT-DB-18", ">15-50 person capacity, deep ballast system, canopy, general (mean values)",
     3.68, -4.96, 5.37, 0.34, -1.85, 2.50, -0.49, 1.58, 2.63),
    ("LIFE-RAFT-DB-19", ">>15-50 person capacity, deep ballast system, canopy, no drogue, light loading",
     3.93, -3.30, 3.01, 0.38, -3.33, 2.16, -0.59, 1.59, 2.28),
    ("LIFE-RAFT-DB-20", ">>15-50 person capacity, deep ballast system, canopy, with drogue, heavy loading",
     3.15, -4.49, 3.35, 0.39, -1.80, 2.50, -0.38, 2.98, 1.64),
    ("LIFE-RAFT-DB-21", "Deep ballast system, general (mean values), capsized",
     0.88, 0.00, 2.50, 0.18, 0.00, 2.40, -0.18, 0.00, 2.40),
    ("LIFE-RAFT-DB-22", "Deep ballast system, general (mean values), swamped",
     0.99, 0.00, 2.40, 0.14, 0.00, 2.30, -0.14, 0.00, 2.30),
    ("LIFE-RAFT-SB-6", "Life-raft, shallow ballast (SB) system AND canopy, general (mean values)",
     2.68, 0.00, 12.00, 1.10, 0.00, 9.40, -1.10, 0.00, 9.40),
    ("LIFE-RAFT-SB-7", ">Life-raft, shallow ballast system, canopy, no drogue",
     2.96, 0.00, 1.50, 1.21, 0.00, 1.70, -1.21, 0.00, 1.70),
    ("LIFE-RAFT-SB-8", ">Life-raft, shallow ballast system AND canopy, with drogue",
     2.31, 0.00, 4.00, 0.95, 0.00, 3.50, -0.95, 0.00, 3.50),
    ("LIFE-RAFT-SB-9", "Life-raft, shallow ballast system AND canopy, capsized",
     1.68, 0.00, 2.40, 0.24, 0.00, 2.40, -0.24, 0.00, 2.40),
    ("LIFE-RAFT-SB-10", "Life Raft - Shallow ballast, canopy, Navy Sub Escape (SEIE) 1-man raft, NO drogue",
     3.30, -3.90, 4.20, 0.50, 7.0, 5.7, 0.1, -6.2, 3.6),
    ("LIFE-RAFT-SB-11", "Life Raft - Shallow ballast, canopy, Navy Sub Escape (SEIE) 1-man raft, with drogue",
     1.7, -3.90, 4.20, 0.00, 5.7, 3.3, 0.0, -3.4, 2.2),
    ("LIFE-RAFT-NB-1", "Life-raft, no ballast (NB) system, general (mean values)",
     3.70, 0.00, 12.00, 1.98, 0.00, 9.40, -1.98, 0.00, 9.40),
    ("LIFE-RAFT-NB-2", ">Life-raft, no ballast system, no canopy, no drogue",
     5.34, 9.91, 9.82, 2.26, 1.04, 9.08, -2.26, -1.04, 9.08),
    ("LIFE-RAFT-NB-3", ">Life-raft, no ballast system, no canopy, with drogue",
     3.15, -4.47, 4.00, 1.51, 0.00, 5.00, -1.51, 0.00, 5.00),
    ("LIFE-RAFT-NB-4", ">Life-raft, no ballast system, with canopy, no drogue",
     3.39, 0.00, 2.40, 1.49, 0.00, 2.40, -1.49, 0.00, 2.40),
    ("LIFE-RAFT-NB-5", ">Life-raft, no ballast system, with canopy, with drogue",
     1.21, 0.00, 12.00, 0.92, 0.00, 9.40, -0.92, 0.00, 9.40),
    ("USCG-RESCUE", "Survival Craft - USCG Sea Rescue Kit - 3 ballasted life rafts and 300 meter of line",
     2.48, 0.00, 3.80, 0.32, 0.00, 3.40, -0.32, 0.00, 3.40),
    ("AVIATION-1", "Life-raft, 4-6 person capacity, no ballast, with canopy, no drogue",
     3.39, 0.00, 2.40, 1.49, 0.00, 2.40, -1.49, 0.00, 2.40),
    ("AVIATION-2", "Evacuation slide with life-raft, 46 person capacity",
     2.71, 0.00, 3.80, 0.72, 0.00, 3.40, -0.72, 0.00, 3.40),
    ("LIFE-CAPSULE", "Survival Craft - SOLAS Hard Shell Life Capsule, 22 man",
     3.52, 0.00, 1.90, 1.44, 0.00, 2.00, -1.44, 0.00, 2.00),
    ("OVATEK-CRAFT-1", "Survival Craft - Ovatek Hard Shell Life Raft, 4 and 7-man, lightly loaded, no drogue (average)",
     3.51, 3.49, 5.66, 1.08, -1.24, 5.35, -1.721, 4.67, 6.24),
    ("OVATEK-CRAFT-2", ">Survival Craft - Ovatek Hard Shell Life Raft, 4 man, lightly loaded, no drogue",
     3.86, 0.01, 2.75, 0.32, 1.31, 2.62, -0.19, -2.67, 2.81),
    ("OVATEK-CRAFT-3", ">Survival Craft - Ovatek Hard Shell Life Raft, 7 man, lightly loaded, no drogue",
     3.26, 6.16, 6.65, 2.32, -7.33, 4.77, -2.10, 6.02, 5.35),
    ("OVATEK-CRAFT-4", "Survival Craft - Ovatek Hard Shell Life Raft, 4 and 7-man, fully loaded, drogued (average)",
     1.04, 2.99, 2.13, 0.034, 1.57, 1.30, -0.02, -0.96, 1.17),
    ("OVATEK-CRAFT-5", ">Survival Craft - Ovatek Hard Shell Life Raft, 4 man, fully loaded, drogued",
     1.09, 2.31, 1.59, 0.027, 0.95, 0.99, -0.07, -0.79, 1.31),
    ("OVATEK-CRAFT-6", ">Survival Craft - Ovatek Hard Shell Life Raft, 7 man, fully loaded, drogued",
     0.995, 3.46, 2.34, 0.023, -1.86, 1.32, -0.005, -0.95, 0.88),
    ("PERSON-POWERED-VESSEL-1", "Sea Kayak with person on aft deck",
     1.16, 11.12, 4.12, 0.41, 0.00, 4.39, -0.41, 0.00, 4.39),
    ("PERSON-POWERED-VESSEL-2", "Surf board with person",
     1.93, 0.00, 8.30, 0.51, 0.00, 6.70, -0.51, 0.00, 6.70),
    ("PERSON-POWERED-VESSEL-3", "Windsurfer with mast and sail in water",
     2.25, 5.03, 2.50, 0.69, -1.30, 2.96, -0.69, 1.30, 2.96),
    ("SKIFF-1", "Skiff - modified-v, cathedral-hull, runabout outboard powerboat",
     3.15, 0.00, 2.20, 1.29, 0.00, 2.20, -1.29, 0.00, 2.20),
    ("SKIFF-2", "Skiff, V-hull",
     2.87, 3.98, 3.33, 0.32, -2.93, 2.53, -0.62, 1.03, 3.05),
    ("SKIFF-3", "Skiffs, swamped and capsized",
     1.65, 0.00, 3.10, 0.39, 0.00, 2.90, -0.39, 0.00, 2.90),
    ("SKIFF-4", "Skiff - v-hull bow to stern (aluminum, Norway)",
     2.52, 13.37, 3.87, 1.07, -3.58, 5.82, -1.07, 3.58, 5.82),
    ("SPORT-BOAT", "Sport boat, no canvas (*1), modified V-hull",
     6.54, 0.00, 3.00, 2.19, 0.00, 2.80, -2.19, 0.00, 2.80),
    ("SPORT-FISHER", "Sport fisher, center console (*2), open cockpit",
     5.55, 0.00, 3.30, 2.27, 0.00, 3.00, -2.27, 0.00, 3.00),
    ("FISHING-VESSEL-1", "Fishing vessel, general (mean values)",
     2.47, 0.00, 12.00, 2.76, 0.00, 9.40, -2.76, 0.00, 9.40),
    ("FISHING-VESSEL-2", "Fishing vessel, Hawaiian Sampan (*3)",
     2.67, 0.00, 8.30, 2.98, 0.00, 6.70, -2.98, 0.00, 6.70),
    ("FISHING-VESSEL-3", ">Fishing vessel, Japanese side-stern trawler",
     2.80, 0.00, 8.30, 3.13, 0.00, 6.70, -3.13, 0.00, 6.70),
    ("FISHING-VESSEL-4", ">Fishing vessel, Japanese Longliner (*3)",
     2.47, 0.00, 8.30, 2.76, 0.00, 6.70, -2.76, 0.00, 6.70),
    ("FISHING-VESSEL-5", ">Fishing vessel, Korean fishing vessel (*4)",
     1.80, 0.00, 3.79, 2.01, 0.00, 3.30, -2.01, 0.00, 3.30),
    ("FISHING-VESSEL-6", ">Fishing vessel, Gill-netter with rear reel (*3)",
     3.72, -0.87, 3.33, 1.41, 2.00, 3.36, -1.41, -2.00, 3.36),
    ("COASTAL-FREIGHTER", "Coastal freighter. (*5)",
     1.87, 0.00, 8.30, 2.09, 0.00, 6.70, -2.09, 0.00, 6.70),
    ("SAILBOAT-1", "Sailboat Mono-hull (Average)",
     4.5, 0.0, 19.4, 4.95, 0.0, 18.42, -2.82, 0.0, 24.95),
    ("SAILBOAT-2", ">Sailboat Mono-hull (Dismasted, Average)",
     3.94, 0.0, 19.62, 3.98, 0.0, 12.6788, -0.79, 0.0, 2.13),
    ("SAILBOAT-3", ">>Sailboat Mono-hull (Dismasted - rudder amidships)",
     6.27, 0.0, 9.22, 4.01, 0.0, 12.34, -4.01, 0.0, 12.34),
    ("SAILBOAT-4", ">>Sailboat Mono-hull (Dismasted - rudder missing)",
     2.42, 0.0, 1.29, 0.79, 0.0, 2.17, -0.79, 0.0, 2.13),
    ("SAILBOAT-5", ">Sailboat Mono-hull (Bare-masted,  Average)",
     5.23, 0.0, 18.52, 5.89, 0.0, 18.87, -6.09, 0.0, 18.58),
    ("SAILBOAT-6", ">>Sailboat Mono-hull (Bare-masted, rudder amidships)",
     6.66, 0.0, 16.56, 7.36, 0.0, 15.15, -7.53, 0.0, 16.69),
    ("SAILBOAT-6b", ">>Sailboat Mono-hull (Bare-masted, rudder hove-to)",
     2.69, 0.0, 10.48, 2.81, 0.0, 11.14, -4.01, 0.0, 13.6608),
    ("SAILBOAT-7", "Sailboat Mono-hull, fin keel, shallow draft (was SAILBOAT-2)",
     2.67, 0.00, 8.30, 2.98, 0.00, 6.70, -2.98, 0.00, 6.70),
    ("SAILBOAT-8", "Sunfish sailing dingy  -  Bare-masted, rudder missing",
     1.79, 3.09, 4.04, 0.1, 3.53, 4.05, -0.1, -3.53, 4.05),
    ("FV-DEBRIS", "Fishing vessel debris",
     1.97, 0.00, 8.30, 0.36, 0.00, 6.70, -0.36, 0.00, 6.70),
    ("SLDMB", "Self-locating datum marker buoy - no windage",
     0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00),
    ("SEPIRB", "Navy Submarine EPIRB (SEPIRB)",
     0.4, -1.8, 6.0, 0.0, 6.1, 4.6, 0.0, -4.6, 4.6),
    ("BAIT-BOX-1", "Bait/wharf box, holds a cubic metre of ice, mean values (*6)",
     0.72, 15.18, 5.59, 1.86, -5.26, 4.20, -1.86, 5.26, 4.20),
    ("BAIT-BOX-2", "Bait/wharf box, holds a cubic metre of ice, lightly loaded",
     2.53, 9.01, 3.05, 1.09, -2.76, 4.14, -1.09, 2.76, 4.14),
    ("BAIT-BOX-3", ">Bait/wharf box, holds a cubic metre of ice, full loaded",
     1.15, 7.94, 3.17, 1.48, -0.32, 2.99, -1.48, 0.32, 2.99),
    ("OIL-DRUM", "55-gallon (220 l) Oil Drum",
     0.75, 2.66, 2.83, 0.48, 2.88, 3.92, -0.45, -1.46, 4.59),
    ("CONTAINER-1", "Scaled down (1:3) 40-ft Container (70% submerged)",
     1.78, 1.44, 2.99, 0.27, -2.44, 2.31, -0.27, 2.44, 2.31),
    ("CONTAINER-2", "20-ft Container (80% submerged)",
     1.25, 3.96, 2.81, 0.19, 1.14, 4.36, -0.19, -1.14, 4.36),
    ("MINE", "WWII L-MK2 mine",
     1.07, 4.47, 6.55, 0.41, 1.15, 4.13, -0.41, -1.15, 4.13),
    ("REFUGEE-RAFT-1", "Immigration vessel, Cuban refugee-raft, no sail (*7)",
     1.56, 8.30, 1.53, 0.078, 2.70, 1.52, -0.078, -2.70, 1.52),
    ("REFUGEE-RAFT-2", "Immigration vessel, Cuban refugee-raft, with sail (*7)",
     6.43, -3.47, 3.63, 2.22, 0.00, 7.12, -2.22, 0.00, 7.12),
    ("SEWAGE", "Sewage floatables, tampon applicator",
     1.79, 0.00, 3.10, 0.16, 0.00, 2.90, -0.16, 0.00, 2.90),
    ("MED-WASTE-1", "Medical waste (mean values)",
     2.75, 0.00, 12.00, 0.50, 0.00, 9.40, -0.50, 0.00, 9.40),
    ("MED-WASTE-2", ">Medical waste, vials",
     3.64, 0.00, 12.00, 0.67, 0.00, 9.40, -0.67, 0.00, 9.40),
    ("MED-WASTE-3", ">>Medical waste, vials, large",
     4.34, 0.00, 3.10, 0.74, 0.00, 2.90, -0.74, 0.00, 2.90),
    ("MED-WASTE-4", ">>Medical waste, vials, small",
     2.95, 0.00, 5.40, 0.54, 0.00, 4.50, -0.54, 0.00, 4.50),
    ("MED-WASTE-5", ">Medical waste, syringes",
     1.79, 0.00, 12.00, 0.16, 0.00, 9.40, -0.16, 0.00, 9.40),
    ("MED-WASTE-6", ">>Medical waste, syringes, large",
     1.79, 0.00, 3.10, 0.16, 0.00, 2.90, -0.16, 0.00, 2.90),
    ("MED-WASTE-7", ">>Medical waste, syringes, small",
     1.79, 0.00, 2.40, 0.16, 0.00, 2.30, -0.16, 0.00, 2.30),
)

# name -> category (the names are OpenDrift's / SAROPS's)
CATEGORIES: dict[str, LeewayCategory] = {r[0]: LeewayCategory(*r) for r in _ROWS}


def category(name: str) -> LeewayCategory:
    try:
        return CATEGORIES[name]
    except KeyError:
        close = [n for n in CATEGORIES if n.split("-")[0] == name.split("-")[0]] or list(CATEGORIES)[:8]
        raise ValueError(f"unknown leeway category {name!r} (e.g. {', '.join(close)}; "
                         f"{len(CATEGORIES)} in shared.leeway.CATEGORIES)") from None


def leeway_cms(slope_pct: float, offset_cms: float, wind_mps: float, eps_cms: float = 0.0) -> float:
    """OpenDrift's leeway of one drawn object: (a + eps/20) W + b + eps/2, cm/s."""
    return (slope_pct + eps_cms / 20.0) * wind_mps + offset_cms + eps_cms / 2.0


@dataclass(frozen=True)
class LeewayBranch:
    weight: float
    east_mps: float
    north_mps: float
    cov_m2s2: tuple[tuple[float, float], tuple[float, float]]


@dataclass(frozen=True)
class LeewayEstimate:
    """The leeway the GCS believes (ENU m/s, relative to the water) and its uncertainty."""

    east_mps: float
    north_mps: float
    cov_m2s2: tuple[tuple[float, float], tuple[float, float]]   # over branches, coefficients and wind error
    D_add_m2s: float          # (var_e + var_n) / 2 * tau
    tau_s: float
    branches: tuple[LeewayBranch, ...]
    category: str
    detail: str = ""


N_DRAWS = 4096   # Monte Carlo draws per estimate (fixed seed: the estimate is a pure function)


def _cov(x: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
    c = np.cov(x.T, bias=True)
    return ((float(c[0, 0]), float(c[0, 1])), (float(c[1, 0]), float(c[1, 1])))


def leeway_estimate(cat: LeewayCategory | str, wind_east_mps: float, wind_north_mps: float,
                    wind_sigma_mps: float, tau_s: float, seed: int = 0) -> LeewayEstimate:
    """Mean leeway, covariance, branches and added diffusion for a category in a wind
    estimate (ENU towards-components, m/s) whose error is ``wind_sigma_mps`` per component
    (isotropic Gaussian). Draws ``N_DRAWS`` objects as OpenDrift does (branch, eps per
    direction) in winds drawn around the estimate, with a fixed seed: deterministic."""
    c = category(cat) if isinstance(cat, str) else cat
    if not (math.isfinite(wind_east_mps) and math.isfinite(wind_north_mps) and math.isfinite(wind_sigma_mps)):
        raise ValueError("wind estimate must be finite")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x1EE5]))
    n = N_DRAWS
    we = wind_east_mps + wind_sigma_mps * rng.standard_normal(n)
    wn = wind_north_mps + wind_sigma_mps * rng.standard_normal(n)
    W = np.hypot(we, wn)
    with np.errstate(invalid="ignore", divide="ignore"):
        de, dn = np.where(W > 0, we / W, 0.0), np.where(W > 0, wn / W, 0.0)
    right = np.arange(n) % 2 == 0          # equal weights, exactly half each
    eps_d = c.dw_std_cms * rng.standard_normal(n)
    eps_c = rng.standard_normal(n) * np.where(right, c.cwr_std_cms, c.cwl_std_cms)
    L_d = leeway_cms(c.dw_slope_pct, c.dw_offset_cms, W, eps_d) / 100.0
    L_c = np.where(right, leeway_cms(c.cwr_slope_pct, c.cwr_offset_cms, W, eps_c),
                   leeway_cms(c.cwl_slope_pct, c.cwl_offset_cms, W, eps_c)) / 100.0
    # crosswind-right unit vector: downwind rotated 90 degrees clockwise = (dn, -de)
    L = np.stack([L_d * de + L_c * dn, L_d * dn - L_c * de], axis=1)
    mean = L.mean(axis=0)
    cov = _cov(L)
    branches = tuple(LeewayBranch(0.5, float(L[b].mean(axis=0)[0]), float(L[b].mean(axis=0)[1]), _cov(L[b]))
                     for b in (right, ~right))
    D_add = 0.5 * (cov[0][0] + cov[1][1]) * tau_s
    speed = math.hypot(wind_east_mps, wind_north_mps)
    detail = (f"{c.name} in {speed:.1f} m/s wind (+-{wind_sigma_mps:.1f}): leeway "
              f"({mean[0]:+.3f}, {mean[1]:+.3f}) m/s, sd {math.sqrt(0.5 * (cov[0][0] + cov[1][1])):.3f} m/s, "
              f"D_leeway {D_add:.2f} m^2/s")
    return LeewayEstimate(float(mean[0]), float(mean[1]), cov, float(D_add), float(tau_s), branches, c.name, detail)


def leeway_tau_s(scenario, mission) -> float:
    """tau of D_leeway = var * tau: ``[search] leeway_tau_s`` when set, else half the drift
    time from the target deployment to mid-search (docs/gcs.md: the diffusive spread
    2 D t then equals the ballistic spread var t^2 of a leeway error held that long)."""
    if scenario.search.leeway_tau_s > 0:
        return float(scenario.search.leeway_tau_s)
    dep = scenario.deployment(mission.deployment)
    return max(0.0, 0.5 * (0.5 * (mission.start_s + mission.end_s) - dep.time_s))


def leeway_for_wind(scenario, mission, wind, category_name: str | None = None) -> LeewayEstimate:
    """The GCS's leeway from a ``shared.messages.WindEstimate`` (live service and
    ``valun simulate`` alike): category ``category_name`` or ``[search] category``; the
    wind error is the message's ``sigma_mps`` when finite, else ``[search] wind_sigma_mps``."""
    from shared.wind import wind_enu

    e, n = wind_enu(wind.speed_mps, wind.from_deg)
    sigma = wind.sigma_mps if math.isfinite(wind.sigma_mps) else scenario.search.wind_sigma_mps
    return leeway_estimate(category_name or scenario.search.category, e, n, sigma, leeway_tau_s(scenario, mission))


# wind sources by precedence: what the operator entered, the land unit's station, a forecast
WIND_SOURCES = ("operator", "station", "forecast")


class LeewayFromWind:
    """The GCS's leeway input from the WindEstimate messages (see docs/gcs.md, "What the
    GCS knows"): the estimates of each source averaged over ``[search] wind_window_s``;
    every ``[search] leeway_update_s`` of mission time (and at once when the category or
    the source in use changes) the leeway of the category in the wind of the first source
    that has one (operator, station, forecast) goes to the station as a timed input. The
    first one is put in force from the target deployment (the best estimate of the wind
    before the first report is the first report). Until it comes, before the search, the
    GCS's steps leave m at its start (``holds_drift``), so m drifts from the deployment
    once, with the leeway, instead of once without it and again in the replay."""

    def __init__(self, scenario, mission, category_name: str) -> None:
        from shared.wind import WindAverager

        category(category_name)   # fails early on an unknown name
        self.scenario, self.mission, self.category = scenario, mission, category_name
        sc = scenario.search
        self.avg = {s: WindAverager(sc.wind_window_s, sc.wind_sigma_mps) for s in WIND_SOURCES}
        self.next_s = -math.inf
        self.source_in_use = ""
        self.last = None    # the last LeewayEstimate applied
        self.last_given: tuple | None = None   # ... and the station input it made (t_valid, e, n, D_add, detail)

    def add(self, msg) -> bool:
        if msg.source not in self.avg or not (math.isfinite(msg.speed_mps) and math.isfinite(msg.from_deg)) \
                or msg.speed_mps < 0:
            return False
        self.avg[msg.source].add(msg)
        if WIND_SOURCES.index(msg.source) < WIND_SOURCES.index(self.source_in_use or "forecast") or \
                not self.source_in_use:
            self.next_s = -math.inf   # a better source than the one in use: update now
        return True

    def set_category(self, name: str) -> None:
        category(name)
        self.category = name
        self.next_s = -math.inf

    def holds_drift(self, station, t_s: float) -> bool:
        """True while m should wait at its start for the first leeway: before the search,
        while the station has been given none. The first one is in force from the target
        deployment, so m drifted before it would be drifted again from there (a GCS whose
        clock starts hours after the loss would drift those hours twice); held, m drifts
        once, when the first wind estimate has come (or at the search start without one)."""
        return t_s < self.mission.start_s and not any(e.t_valid_s is not None for e in station.timeline.leeways)

    def step(self, station, t_s: float) -> bool:
        """Give the station a new leeway when due; True when one was given."""
        if t_s < self.next_s:
            return False
        for src in WIND_SOURCES:
            w = self.avg[src].mean(t_s, src)
            if w is not None:
                break
        else:
            return False
        est = leeway_for_wind(self.scenario, self.mission, w, self.category)
        first = not any(e.t_valid_s is not None for e in station.timeline.leeways)
        dep_t = self.scenario.deployment(self.mission.deployment).time_s
        t_valid = dep_t if first else max(dep_t, t_s)
        given = (t_valid, est.east_mps, est.north_mps, est.D_add_m2s, f"{src}: {est.detail}")
        ok = station.on_leeway(*given)
        if ok:
            self.source_in_use, self.last, self.last_given = src, est, given
            log.info("leeway from %s wind %.1f m/s from %.0f deg: %s", src, w.speed_mps, w.from_deg, est.detail)
        self.next_s = t_s + self.scenario.search.leeway_update_s
        return ok

"""The sea simulator's weather station: the truth wind reported with an error, as the
land unit's anemometer would send it (NMEA 0183 MWV and MWD to the gateway).

The error is declared in the scenario's ``[sim_wind]`` section (simulators only): a
bias on the speed (m/s) and on the direction (degrees clockwise), and white noise per ENU
component and report (m/s). The noise of the report at mission time t is drawn from
(seed, whole second of t), so the same report comes out wherever it is computed (the
live sea simulator and ``valun simulate``). ``estimate(t)`` is the WindEstimate the
gateway publishes for that report: it parses the report's own MWV sentence, rounding
included, so both paths give the GCS the same numbers.
"""
from __future__ import annotations

import math

import numpy as np

from shared.messages import WindEstimate
from shared.wind import wind_enu, wind_from

from services.drifter_gateway.wind import mwd_sentence, mwv_sentence, parse_wind


class WindReporter:
    def __init__(self, scenario, seed: int | None = None) -> None:
        self.cfg = scenario.sim_wind
        self.true_e_mps, self.true_n_mps = scenario.truth.wind_mps
        self.seed = self.cfg.seed if seed is None else int(seed)

    def reported(self, t_s: float) -> tuple[float, float]:
        """(speed m/s, FROM-direction deg) the station reports at t_s."""
        c = self.cfg
        speed, frm = wind_from(self.true_e_mps, self.true_n_mps)
        speed, frm = max(0.0, speed + c.bias_speed_mps), frm + c.bias_dir_deg
        e, n = wind_enu(speed, frm)
        if c.noise_mps > 0:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, int(math.floor(t_s))]))
            de, dn = rng.normal(0.0, c.noise_mps, 2)
            e, n = e + float(de), n + float(dn)
        return wind_from(e, n)

    def sentences(self, t_s: float) -> list[str]:
        speed, frm = self.reported(t_s)
        return [mwv_sentence(frm, speed, self.cfg.talker), mwd_sentence(frm, speed, self.cfg.talker)]

    def estimate(self, t_s: float) -> WindEstimate:
        """What the gateway publishes for the report at t_s (its MWV sentence, parsed)."""
        w = parse_wind(self.sentences(t_s)[0])
        return WindEstimate(float(t_s), "station", w.speed_mps, w.from_deg, detail=f"{w.talker}{w.sentence}")

    def report_times(self, t0_s: float, t1_s: float) -> np.ndarray:
        """Report times in [t0, t1): whole multiples of interval_s."""
        dt = self.cfg.interval_s
        k0 = math.ceil(t0_s / dt - 1e-9)
        k1 = math.ceil(t1_s / dt - 1e-9)
        return np.arange(k0, k1) * dt

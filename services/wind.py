"""``valun wind``: wind estimates for the GCS's leeway from the operator or a forecast.

    valun wind set --from-deg D --speed-mps S [--sigma-mps E]   # a constant the operator enters
    valun wind forecast FILE [--every-s 600] [--sigma-mps E]     # a CF NetCDF wind forecast

``set`` publishes one WindEstimate (source ``operator``) on ``keys.wind("operator")`` as a
state stream (the GCS gets it at start too) and exits; it takes precedence over the
weather station and the forecast until another is set. ``forecast`` reads the file
(shared.wind.WindForecast: eastward_wind/northward_wind or x_wind/y_wind) and publishes,
every ``--every-s`` mission seconds, the forecast wind at the search area (the target
deployment's centre of ``--mission-id``) on ``keys.wind("forecast")`` until stopped. The
land unit's weather station needs no tool: its MWV/MWD sentences go to the gateway.
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
import threading

from shared.bus import Bus
from shared.clock import MissionClock
from shared.keys import Keys
from shared.lifecycle import stop_on_signals
from shared.messages import ClockState, WindEstimate
from shared.scenario import load_scenario
from shared.wind import WindForecast

log = logging.getLogger("valun.wind")


def _set(a: argparse.Namespace) -> int:
    if not (0.0 <= a.speed_mps <= 60.0) or not math.isfinite(a.from_deg):
        print("valun wind set: speed must be 0..60 m/s and the direction finite", file=sys.stderr)
        return 2
    sc = load_scenario(a.scenario)
    k = Keys(sc.name)
    with Bus() as bus:
        clock = MissionClock.from_env()
        for st in bus.get_latest(k.clock, ClockState, timeout_s=0.5):
            clock.update(st)
        msg = WindEstimate(clock.now(), "operator", float(a.speed_mps), float(a.from_deg) % 360.0,
                           float(a.sigma_mps) if a.sigma_mps is not None else math.nan, a.detail)
        bus.publish_state(k.wind("operator"), msg)
        # stay a moment so late queriers (a GCS starting now) can still get it
        threading.Event().wait(a.linger_s)
    print(f"wind set: {msg.speed_mps:.1f} m/s from {msg.from_deg:.0f} deg")
    return 0


def _forecast(a: argparse.Namespace) -> int:
    sc = load_scenario(a.scenario)
    fc = WindForecast.from_netcdf(a.file)
    mis = sc.mission(a.mission_id)
    c = sc.deployment(mis.deployment).center
    k = Keys(sc.name)
    stop = threading.Event()
    stop_on_signals(stop)
    sigma = float(a.sigma_mps) if a.sigma_mps is not None else math.nan
    with Bus() as bus:
        clock = MissionClock.from_env()
        bus.subscribe(k.clock, lambda key, st: clock.update(st), expect=ClockState, maxsize=16)
        for st in bus.get_latest(k.clock, ClockState, timeout_s=0.5):
            clock.update(st)
        print("valun wind forecast ready", flush=True)
        t = clock.now()
        while not stop.is_set():
            msg = fc.estimate(t, c.lat, c.lon, sigma)
            bus.publish_state(k.wind("forecast"), msg)
            log.info("forecast wind %.1f m/s from %.0f deg at %s", msg.speed_mps, msg.from_deg, sc.unix_to_clock(t))
            t += a.every_s
            if not clock.sleep_until(t, stop):
                break
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="valun wind", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("set", help="publish a constant wind the operator enters")
    s.add_argument("--from-deg", type=float, required=True, help="direction the wind blows FROM, deg true")
    s.add_argument("--speed-mps", type=float, required=True)
    s.add_argument("--sigma-mps", type=float, default=None, help="its error per component (default [search])")
    s.add_argument("--detail", default="operator entry")
    s.add_argument("--linger-s", type=float, default=1.0, help="wall seconds to stay on the bus after publishing")
    f = sub.add_parser("forecast", help="publish a CF NetCDF wind forecast at the search area")
    f.add_argument("file")
    f.add_argument("--every-s", type=float, default=600.0, help="mission seconds between estimates")
    f.add_argument("--mission-id", type=int, default=1)
    f.add_argument("--sigma-mps", type=float, default=None, help="forecast error per component (default [search])")
    for p in (s, f):
        p.add_argument("--scenario", default="valun_bay")
    a = ap.parse_args(argv)
    try:
        return _set(a) if a.cmd == "set" else _forecast(a)
    except (ValueError, FileNotFoundError, OSError) as exc:
        print(f"valun wind: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

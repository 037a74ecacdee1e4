"""The ``valun`` command (``python -m valun``): one subcommand per service and tool.

Each subcommand lives in its own module and exposes ``main(argv: list[str]) -> int``;
modules are imported only when their subcommand runs, so ``valun --help`` stays fast and
a service never pays for another's imports (torch, for example).
"""
from __future__ import annotations

import importlib
import logging
import os
import sys

# name -> (module:function, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "router": ("services.router:main", "run a Zenoh router (the mission's message hub)"),
    "up": ("services.supervisor.cli:main", "start the router and a scenario's services as processes"),
    "listen": ("services.listen:main", "print every message on a key expression as JSON lines"),
    "sea-sim": ("simulators.sea.service:main", "sea simulator: truth currents, drifters with AIS, targets"),
    "gateway": ("services.drifter_gateway.service:main", "land unit AIS drifter gateway"),
    "flow-fit": ("services.flow_fit.service:main", "remote flow-fit service (surrogate Navier-Stokes + PSO)"),
    "flowfit": ("services.flow_fit.offline:main", "fit a flow offline from a CSV of drifter fixes"),
    "gcs": ("services.gcs.service:main", "ground control station: m field, sensing, HEDAC commands"),
    "simulate": ("simulators.mission.run:main", "in-process deterministic mission simulation (no network)"),
    "sim-uav": ("simulators.uav.service:main", "MAVLink 2 vehicle simulator with a camera"),
    "uav-agent": ("services.uav_agent.service:main", "per-UAV MAVLink edge agent"),
    "detector": ("services.detector.cli:main", "detector: train | eval | serve"),
    "detect": ("services.detector.offline:main", "offline detection over a folder of images"),
    "web": ("services.web.server:main", "live GCS map in the browser"),
    "demo": ("services.mission.demo:main", "run a scenario's search mission end to end (default Valun Bay)"),
    "scenario": ("services.scenario_tool:main", "scenario tools: show S (resolved configuration with units) | check S | new NAME"),
    "wind": ("services.wind:main", "wind estimates for the GCS: wind set --from-deg D --speed-mps S | forecast FILE"),
    "bench": ("valun.bench:main", "benchmarks printing JSON: flowfit | solver | field | scale | strategies | detector | mission"),
    "plan": ("valun.plan:main", "write the IAMSAR pattern as a QGroundControl .plan and a waypoint file"),
}


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: valun <command> [options]", "", "commands:"]
    lines += [f"  {n.ljust(width)}  {h}" for n, (_, h) in COMMANDS.items()]
    lines += ["", "valun <command> --help for a command's options"]
    return "\n".join(lines)


def load(name: str):
    target, _ = COMMANDS[name]
    mod, func = target.split(":")
    return getattr(importlib.import_module(mod), func)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"valun: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    logging.basicConfig(level=os.environ.get("VALUN_LOG", "INFO"),
                        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s")
    return int(load(name)(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())

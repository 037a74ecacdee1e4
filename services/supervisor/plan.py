"""The plan of ``valun up``: the services of a mission in start order, each with its
command line, where it runs and how it shows on the bus, made from the deployment
manifest (deploy/manifest.py) for one scenario, mission and network; the mission clock's
start; a child's environment.

The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import importlib.util
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

from deploy import manifest
from deploy.manifest import MAVLINK_BASE_PORT, ROUTER_PORT, WEB_PORT, mavlink_port  # noqa: F401  (the plan's names)
from valun import cli
from shared.clock import MissionClock
from shared.keys import Keys
from shared.scenario import Scenario

COMPOSE_DATA_DIR = "/data"
REMOTE = manifest.WHERE[manifest.WORKSTATION]  # ServiceSpec.where of the services the paper runs off the land unit


@dataclass(frozen=True)
class ServiceSpec:
    """One planned service instance (from an entry of deploy/manifest.py): how to start
    it and how to recognise it on the bus."""

    name: str                          # unique in the plan, e.g. "uav-agent-1"
    argv: tuple[str, ...]              # arguments of ``valun``: ("uav-agent", "--scenario", ...)
    where: str                         # land unit | remote workstation | simulator (manifest.WHERE)
    alive_service: str                 # liveliness: keys.alive(alive_service, alive_instance)
    alive_instance: str = "*"
    simulated: bool = False            # a simulator: left out of a real deployment
    ports: tuple[str, ...] = ()        # host:container ports a container publishes
    share_network_with: str | None = None  # container shares this service's network (loopback MAVLink)
    needs: tuple[str, ...] = ()        # started once these are ready (a receiver before its sender)
    prefix: tuple[str, ...] = ()       # process backend: argv before the python command (e.g. `ip netns exec NS`)
    zenoh_config: str | None = None    # secure deployment: its bundle's zenoh.json5 (VALUN_ZENOH_CONFIG)

    @property
    def command(self) -> str:
        return self.argv[0]

    @property
    def module(self) -> str:
        return cli.COMMANDS[self.command][0].split(":")[0]

    def implemented(self) -> bool:
        """True when the service's module exists in this checkout."""
        try:
            return importlib.util.find_spec(self.module) is not None
        except ModuleNotFoundError:
            return False


@dataclass(frozen=True)
class Network:
    """Where the services find each other: one process host, or a compose network."""

    router_listen: str = f"tcp/0.0.0.0:{ROUTER_PORT}"
    router_connect: str = f"tcp/127.0.0.1:{ROUTER_PORT}"
    ais_listen: str = "0.0.0.0:10110"   # the gateway's UDP socket (the land unit's AIS input)
    ais_target: str = "127.0.0.1:10110"  # where the sea simulator sends its NMEA
    web_port: int = WEB_PORT
    web_host: str | None = None          # None: the web server's default (loopback)

    @classmethod
    def local(cls, ais_port: int, router_port: int = ROUTER_PORT, router_host: str = "0.0.0.0",
              web_port: int = WEB_PORT) -> "Network":
        connect_host = "127.0.0.1" if router_host in ("0.0.0.0", "") else router_host
        return cls(f"tcp/{router_host}:{router_port}", f"tcp/{connect_host}:{router_port}",
                   f"0.0.0.0:{ais_port}", f"127.0.0.1:{ais_port}", web_port)

    @classmethod
    def compose(cls, ais_port: int) -> "Network":
        # service names are host names on the compose network
        return cls(f"tcp/0.0.0.0:{ROUTER_PORT}", f"tcp/router:{ROUTER_PORT}",
                   f"0.0.0.0:{ais_port}", f"gateway:{ais_port}", WEB_PORT, web_host="0.0.0.0")




def service_plan(scenario: Scenario, scenario_arg: str | None = None, mission_id: int = 1,
                 state_dir: str | Path = "state", network: Network | None = None,
                 simulate: bool = True) -> list[ServiceSpec]:
    """The services of a mission, in start order (router first).

    ``scenario_arg`` is what the services get as ``--scenario`` (default the scenario's
    name); directories are ``<state_dir>/<service>``. The command lines are the agreed
    ones (see README); a UAV's simulator and agent talk MAVLink over loopback, so in
    compose the simulator shares the agent's network namespace.
    """
    net = network or Network.local(scenario.ais_udp_port)
    mission = scenario.mission(mission_id)
    values = {"scenario": scenario_arg or scenario.name, "mission_id": mission_id, "strategy": "hedac",
              "state": str(Path(state_dir)), "router_listen": net.router_listen, "router_port": ROUTER_PORT,
              "ais_listen": net.ais_listen, "ais_target": net.ais_target, "ais_port": net.ais_listen.rsplit(":", 1)[1],
              "web_port": net.web_port, "web_host": net.web_host or "",
              # a UAV's vehicle (or its simulator) and its agent talk MAVLink over loopback
              "mavlink_listen": "127.0.0.1", "mavlink_agent": "127.0.0.1",
              "everything": Keys(scenario.name).everything}
    plan = []
    for svc in manifest.SERVICES:
        if not svc.planned or (svc.simulated and not simulate):
            continue
        for uav in svc.instances(mission.uavs):
            plan.append(ServiceSpec(
                svc.instance_name(uav), svc.argv(values, uav), svc.where, svc.service,
                "*" if uav is None else str(uav), simulated=svc.simulated, ports=svc.fill(svc.ports, values, uav),
                share_network_with=None if svc.share_network_with is None else
                svc.share_network_with.format(uav=uav), needs=svc.fill(svc.needs, values, uav)))
    return plan


def select(plan: list[ServiceSpec], only: list[str] | None) -> list[ServiceSpec]:
    """The plan restricted to ``only`` (names; the router is always kept)."""
    if not only:
        return list(plan)
    names = {p.name for p in plan}
    unknown = [n for n in only if n not in names]
    if unknown:
        raise ValueError(f"unknown service(s) {unknown}; the plan has {sorted(names)}")
    return [p for p in plan if p.name in only or p.name == "router"]


def mission_start(scenario: Scenario, mission_id: int, start: str) -> float:
    """Mission time (UTC Unix s) at which the clock starts.

    ``deployment``: when the drifters preceding the mission went into the water (the
    flow fit needs their history); ``mission``: the mission's start; ``now``: wall time
    (a real deployment); or a local clock time ``HH:MM[:SS]`` on the scenario date.
    """
    m = scenario.mission(mission_id)
    if start == "deployment":
        dep = scenario.drifters_at(m.start_s)
        return dep.time_s if dep is not None else m.start_s
    if start == "mission":
        return m.start_s
    if start == "now":
        return time.time()
    if re.fullmatch(r"\d{1,2}:\d{2}(:\d{2})?", start):
        return scenario.clock_to_unix(start)
    raise ValueError(f"bad --start {start!r}: deployment | mission | now | HH:MM[:SS]")


def child_env(clock: MissionClock, connect: str, base: dict[str, str] | None = None,
              zenoh_config: str | None = None) -> dict[str, str]:
    """A child's environment: the mission clock, and either the router's endpoint
    (``VALUN_ZENOH_CONNECT``) or, in a secure deployment, its own client configuration
    (``VALUN_ZENOH_CONFIG``) without ``VALUN_ZENOH_CONNECT``/``MODE``, which would
    replace the configuration's TLS endpoint."""
    env = dict(os.environ if base is None else base)
    env.update({"VALUN_CLOCK": clock.to_env(), "PYTHONUNBUFFERED": "1", "MAVLINK20": "1"})
    if zenoh_config:
        env.pop("VALUN_ZENOH_CONNECT", None)
        env.pop("VALUN_ZENOH_MODE", None)
        env["VALUN_ZENOH_CONFIG"] = zenoh_config
    else:
        env.pop("VALUN_ZENOH_CONFIG", None)  # one from the shell would not fit the plain router
        env.update({"VALUN_ZENOH_CONNECT": connect, "VALUN_ZENOH_MODE": "client"})
    return env

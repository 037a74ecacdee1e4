"""``valun up``: start the router and a scenario's services as separate OS processes
(or Docker containers), show which are alive, restart crashed ones, stop all cleanly.

The services and their command lines come from ONE function, :func:`service_plan`; the
process backend, the Docker backend and compose.yaml (checked by a test) all use it.

Process backend, per child:
- its own process group (``start_new_session``), so a stop reaches its helpers too;
  stop = SIGTERM to the group, SIGKILL after ``--stop-timeout-s``;
- stdout/stderr appended to ``<state-dir>/logs/<name>.log`` (one header line per start);
- ready when it prints ``valun <service> ready``; alive while its liveliness token
  ``keys.alive(<service>, <instance>)`` is on the bus;
- restarted when it exits non-zero or by a signal, after a backoff doubling from
  ``--restart-backoff-s`` up to 30 s (reset once it ran 30 s); a clean exit (0) stays down;
- its pid in ``<state-dir>/run/<name>.pid``: a later ``valun up`` on the same state dir
  stops leftovers of a supervisor that was SIGKILLed.

Every child gets ``VALUN_CLOCK`` (one mission clock anchor for all) and
``VALUN_ZENOH_CONNECT`` (the router). The supervisor publishes the clock on
``keys.clock`` and its own ServiceStatus (per-service state in ``detail``) on
``keys.status("supervisor")``, both as state streams, and writes the same status to
``<state-dir>/supervisor.json``.

Secure deployment (how the land unit runs): ``valun up --credentials DIR`` with DIR
the output (or install dir) of deploy/make_credentials.py. The router runs the
``land-router`` bundle's configuration (TLS listener, users, access control); each child
gets ``VALUN_ZENOH_CONFIG=DIR/<bundle>/zenoh.json5`` of its own user and no
``VALUN_ZENOH_CONNECT``/``MODE`` (they would replace the TLS endpoint); the supervisor's
own session uses the ``supervisor`` bundle. The bundle of a service is the one whose
MANIFEST.json service and instance (deploy/topology.py) are the service's liveliness
name. Clients of the remote workstation's router (flow-fit) get that router started
too (``workstation-router``, joining the land router over TLS as user ``workstation``,
as in the paper); ``--no-remote`` leaves them out where the workstation runs them. A
planned service without a bundle, a bundle of another mission or a port clash is an
error before anything starts. Process backend only.
"""
from __future__ import annotations

import argparse
import datetime as dt
import importlib.util
import json
import logging
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from valun import cli
from shared.clock import MissionClock
from shared.keys import Keys
from shared.scenario import Scenario, load_scenario

log = logging.getLogger("valun.up")

ROUTER_PORT = 7447
WEB_PORT = 8080
MAVLINK_BASE_PORT = 14550
COMPOSE_DATA_DIR = "/data"
READY_RE = re.compile(rb"valun [\w-]+ ready")
REMOTE = "remote workstation"  # ServiceSpec.where of the services the paper runs off the land unit


# ======================================================================================
# The plan
# ======================================================================================

@dataclass(frozen=True)
class ServiceSpec:
    """One service of a mission: how to start it and how to recognise it on the bus."""

    name: str                          # unique in the plan, e.g. "uav-agent-1"
    argv: tuple[str, ...]              # arguments of ``valun``: ("uav-agent", "--scenario", ...)
    where: str                         # land unit | remote workstation | onboard | simulator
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


def mavlink_port(uav_id: int) -> int:
    """UDP port of UAV ``uav_id``'s MAVLink link (vehicle -> agent on loopback)."""
    return MAVLINK_BASE_PORT + 10 * int(uav_id)


def service_plan(scenario: Scenario, scenario_arg: str | None = None, mission_id: int = 1,
                 state_dir: str | Path = "state", network: Network | None = None,
                 simulate: bool = True) -> list[ServiceSpec]:
    """The services of a mission, in start order (router first).

    ``scenario_arg`` is what the services get as ``--scenario`` (default the scenario's
    name); directories are ``<state_dir>/<service>``. The command lines are the agreed
    ones (see README); a UAV's simulator and agent talk MAVLink over loopback, so in
    compose the simulator shares the agent's network namespace.
    """
    s = scenario_arg or scenario.name
    net = network or Network.local(scenario.ais_udp_port)
    mission = scenario.mission(mission_id)
    d = lambda *parts: str(Path(state_dir, *parts))  # noqa: E731
    plan = [
        ServiceSpec("router", ("router", "--listen", net.router_listen), "land unit", "router",
                    ports=(f"{ROUTER_PORT}:{ROUTER_PORT}",)),
        ServiceSpec("gateway", ("gateway", "--scenario", s, "--udp", net.ais_listen, "--log-dir", d("gateway", "nmea")),
                    "land unit", "gateway", ports=(f"{net.ais_listen.rsplit(':', 1)[1]}:{net.ais_listen.rsplit(':', 1)[1]}/udp",)),
        ServiceSpec("flow-fit", ("flow-fit", "--scenario", s, "--state-dir", d("flow-fit")),
                    REMOTE, "flow-fit"),
        ServiceSpec("gcs", ("gcs", "--scenario", s, "--mission-id", str(mission_id), "--strategy", "hedac",
                            "--state-dir", d("gcs")), "land unit", "gcs"),
        ServiceSpec("detector", ("detector", "serve", "--scenario", s), "onboard", "detector"),
        ServiceSpec("web", ("web", "--scenario", s, "--mission-id", str(mission_id), "--port", str(net.web_port),
                            "--state-dir", d("web"))
                    + (("--host", net.web_host) if net.web_host else ()), "land unit", "web",
                    ports=(f"{net.web_port}:{net.web_port}",)),
    ]
    for uav in mission.uavs:
        port = mavlink_port(uav)
        plan.append(ServiceSpec(f"uav-agent-{uav}", ("uav-agent", "--scenario", s, "--id", str(uav), "--mavlink",
                                                     f"udpin:127.0.0.1:{port}", "--state-dir", d(f"uav-agent-{uav}")),
                                "land unit", "uav-agent", str(uav)))
    if simulate:
        plan.insert(2, ServiceSpec("sea-sim", ("sea-sim", "--scenario", s, "--ais-udp", net.ais_target),
                                   "simulator", "sea-sim", simulated=True, needs=("gateway",)))
        for uav in mission.uavs:
            plan.append(ServiceSpec(f"sim-uav-{uav}", ("sim-uav", "--scenario", s, "--id", str(uav), "--mavlink",
                                                       f"udpout:127.0.0.1:{mavlink_port(uav)}", "--image-dir",
                                                       d(f"sim-uav-{uav}", "images")),
                                    "simulator", "sim-uav", str(uav), simulated=True,
                                    share_network_with=f"uav-agent-{uav}", needs=(f"uav-agent-{uav}",)))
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


# ======================================================================================
# Secure deployment: the credentials bundles of deploy/make_credentials.py
# ======================================================================================

LAND_ROUTER_BUNDLE = "land-router"
WORKSTATION_ROUTER_BUNDLE = "workstation-router"
SUPERVISOR_BUNDLE = "supervisor"


class CredentialsError(ValueError):
    """The credentials folder does not fit the plan (found before anything starts)."""


@dataclass(frozen=True)
class Credentials:
    """The ``--out`` folder of deploy/make_credentials.py (or its install dir): one bundle
    per Zenoh user, and ``MANIFEST.json``, which names each bundle's service and instance
    as deploy/topology.py defines them. A planned service's bundle is the one with its
    liveliness service and instance: topology.py stays the one place mapping services to
    users."""

    root: Path
    manifest: dict

    @classmethod
    def load(cls, path: str | Path) -> "Credentials":
        root = Path(path).resolve()
        mf = root / "MANIFEST.json"
        try:
            manifest = json.loads(mf.read_text())
        except FileNotFoundError:
            raise CredentialsError(f"{mf} not found: --credentials takes the --out folder of "
                                   "deploy/make_credentials.py (or the --install-dir it was made for)") from None
        except (OSError, ValueError) as exc:
            raise CredentialsError(f"cannot read {mf}: {exc}") from exc
        if not isinstance(manifest, dict) or not isinstance(manifest.get("bundles"), dict) \
                or not manifest.get("land_router"):
            raise CredentialsError(f"{mf} is not a manifest of deploy/make_credentials.py (no bundles/land_router)")
        inst = Path(manifest.get("install_dir") or root)
        # the configurations name their certificates by absolute path under the install dir
        if inst.resolve() != root and not (inst / LAND_ROUTER_BUNDLE).is_dir():
            raise CredentialsError(f"the bundles in {root} were made for --install-dir {inst} and their "
                                   f"configurations name files there: copy them to {inst} and pass "
                                   f"--credentials {inst}")
        return cls(root, manifest)

    @property
    def bundles(self) -> dict[str, dict]:
        return self.manifest["bundles"]

    @property
    def land_router(self) -> str:
        """The endpoint the land unit's clients connect to (``tls/<land host>:<port>``)."""
        return self.manifest["land_router"]

    def config(self, bundle: str) -> str:
        """Path of ``bundle``'s zenoh.json5, checked to exist and be readable."""
        path = self.root / bundle / "zenoh.json5"
        if bundle not in self.bundles or not path.is_file():
            raise CredentialsError(f"no {bundle!r} bundle in {self.root} (bundles: {sorted(self.bundles)})")
        if not os.access(path, os.R_OK):
            raise CredentialsError(f"{path} is not readable by uid {os.getuid()}: bundles are mode 0600, "
                                   "for the account that runs the services")
        return str(path)

    def bundle_for(self, spec: ServiceSpec) -> str:
        """The bundle (user) of a planned service: the role with its service and instance."""
        instance = "" if spec.alive_instance == "*" else spec.alive_instance
        found = [name for name, b in self.bundles.items()
                 if b.get("service") == spec.alive_service and str(b.get("instance", "")) == instance]
        if len(found) != 1:
            what = f"{spec.alive_service}" + (f" {instance}" if instance else "")
            users = sorted(n for n, b in self.bundles.items() if "service" in b)
            raise CredentialsError(
                f"{'no' if not found else 'more than one'} bundle for {spec.name} ({what}) in {self.root} "
                f"(service users: {users}): regenerate with deploy/make_credentials.py (--uavs/--uav-id for the "
                "UAVs, --simulation for the simulators) or leave it out (--only, --no-sim, --no-remote)")
        return found[0]

    def workstation_router(self, land_listen: list[str]) -> ServiceSpec:
        """The remote workstation's router (paper topology: it joins the land router over
        TLS as one user; the workstation's services are its loopback clients)."""
        cfg = self.config(WORKSTATION_ROUTER_BUNDLE)
        ws_listen = self.bundles[WORKSTATION_ROUTER_BUNDLE].get("listen", [])
        for a in ws_listen:
            for b in land_listen:
                if _endpoints_clash(a, b):
                    raise CredentialsError(
                        f"the workstation router would listen on {a}, which the land router's {b} already "
                        "takes on this machine: regenerate the credentials with --workstation-port <other port>, "
                        "or leave flow-fit out (--no-remote, --only)")
        return ServiceSpec(WORKSTATION_ROUTER_BUNDLE, ("router", "--config", cfg), REMOTE,
                           alive_service="", zenoh_config=cfg)

    def secure_plan(self, plan: list[ServiceSpec], mission: str) -> list[ServiceSpec]:
        """``plan`` with every service on its bundle's configuration, the land router on
        the TLS/ACL configuration, and the workstation router before the services that
        are its clients. Raises :class:`CredentialsError` for anything missing."""
        if self.manifest.get("mission") != mission:
            # the ACL names the mission's keys: another mission's services would be denied everything
            raise CredentialsError(f"the credentials in {self.root} are for mission {self.manifest.get('mission')!r}, "
                                   f"not {mission!r}: make them with --mission {mission}")
        self.config(SUPERVISOR_BUNDLE)
        land_cfg = self.config(LAND_ROUTER_BUNDLE)
        land_listen = self.bundles[LAND_ROUTER_BUNDLE].get("listen", [])
        ws_endpoints = set(self.bundles.get(WORKSTATION_ROUTER_BUNDLE, {}).get("listen", []))
        out: list[ServiceSpec] = []
        for spec in plan:
            if spec.name == "router":
                out.append(replace(spec, argv=("router", "--config", land_cfg), zenoh_config=land_cfg))
                continue
            bundle = self.bundle_for(spec)
            if self.bundles[bundle].get("connect") in ws_endpoints:  # a client of the workstation router
                if not any(s.name == WORKSTATION_ROUTER_BUNDLE for s in out):
                    out.append(self.workstation_router(land_listen))
                spec = replace(spec, needs=spec.needs + (WORKSTATION_ROUTER_BUNDLE,))
            out.append(replace(spec, zenoh_config=self.config(bundle)))
        return out


def _endpoints_clash(a: str, b: str) -> bool:
    """True when two listen endpoints (``proto/host:port``) cannot both bind on one host."""
    try:
        ha, pa = a.split("/", 1)[1].split("#")[0].rsplit(":", 1)
        hb, pb = b.split("/", 1)[1].split("#")[0].rsplit(":", 1)
    except (IndexError, ValueError):
        return False
    wildcard = ("0.0.0.0", "[::]", "::", "")
    return pa == pb and (ha == hb or ha in wildcard or hb in wildcard)


# ======================================================================================
# Liveliness watcher (shared by both backends)
# ======================================================================================

class AliveWatch:
    """Liveliness tokens under ``keys.alive()`` seen through a bus client."""

    def __init__(self, keys: Keys, connect: str, zenoh_config: str | None = None) -> None:
        from shared.bus import Bus  # zenoh only when a supervisor runs

        self.keys = keys
        # with a configuration (the supervisor's bundle) its endpoints count, never the environment's
        self.bus = Bus(mode="client", connect=[], config_file=zenoh_config) if zenoh_config else \
            Bus(mode="client", connect=[connect])
        self._tokens: set[tuple[str, str]] = set()
        self._lock = threading.Lock()
        self.bus.watch_alive(keys.alive("*", "*"), self._on_change)

    def _on_change(self, key: str, alive: bool) -> None:  # zenoh thread: set update only
        parts = key.split("/")
        tok = (parts[-2], parts[-1])
        with self._lock:
            (self._tokens.add if alive else self._tokens.discard)(tok)

    def is_alive(self, spec: ServiceSpec) -> bool | None:
        """Whether ``spec`` is on the bus; None when it shows nowhere on it (the
        workstation router: the land router's clients cannot see it)."""
        if not spec.alive_service:
            return None
        if spec.alive_service == "router":  # the router has no token: alive while our session reaches it
            try:
                return bool(self.bus.session.info.routers_zid())
            except Exception:
                return False
        with self._lock:
            return any(s == spec.alive_service and (spec.alive_instance in ("*", i)) for s, i in self._tokens)

    def close(self) -> None:
        self.bus.close()


# ======================================================================================
# Process backend
# ======================================================================================

@dataclass
class Child:
    spec: ServiceSpec
    log_path: Path
    state: str = "pending"            # pending | running | ready | backoff | exited | failed | missing | stopped
    proc: subprocess.Popen | None = None
    pid: int | None = None
    starts: int = 0
    restarts: int = 0
    failures_in_row: int = 0
    last_rc: int | None = None
    started_mono: float = 0.0
    restart_at_mono: float = 0.0
    alive: bool = False
    log_offset: int = 0
    _log_file: Any = field(default=None, repr=False)

    def row(self) -> dict[str, Any]:
        return {"name": self.spec.name, "state": self.state, "pid": self.pid, "alive": self.alive,
                "restarts": self.restarts, "last_rc": self.last_rc, "where": self.spec.where,
                "log": str(self.log_path)}


class ProcessSupervisor:
    """Runs a plan as OS processes. ``start()`` then ``run(stop_event)`` (blocking), or
    ``start()`` + ``poll()`` from the caller's loop, then ``stop()``."""

    def __init__(self, plan: list[ServiceSpec], keys: Keys, clock: MissionClock, connect: str,
                 state_dir: str | Path, restart_backoff_s: float = 1.0, max_backoff_s: float = 30.0,
                 stable_after_s: float = 30.0, max_restarts: int = -1, stop_timeout_s: float = 10.0,
                 status_interval_s: float = 10.0, python: str = sys.executable,
                 on_status: Callable[[list[dict[str, Any]]], None] | None = None,
                 zenoh_config: str | None = None) -> None:
        """``connect``: the router's endpoint (for the children without a bundle, and
        shown in the status); ``zenoh_config``: the supervisor's own client configuration
        (a secure deployment's ``supervisor`` bundle), else it connects to ``connect``."""
        self.plan, self.keys, self.clock, self.connect = plan, keys, clock, connect
        self.zenoh_config = zenoh_config
        self.state_dir = Path(state_dir).resolve()
        self.log_dir = self.state_dir / "logs"
        self.run_dir = self.state_dir / "run"
        self.restart_backoff_s, self.max_backoff_s = restart_backoff_s, max_backoff_s
        self.stable_after_s, self.max_restarts = stable_after_s, max_restarts
        self.stop_timeout_s, self.status_interval_s = stop_timeout_s, status_interval_s
        self.python = python
        self.on_status = on_status
        self.children = [Child(s, self.log_dir / f"{s.name}.log") for s in plan]
        self.watch: AliveWatch | None = None
        self.status_bus = None
        self._lock = threading.Lock()
        self._last_print = 0.0
        self._dirty = True
        self._t_start = time.monotonic()
        self.needs_timeout_s = 30.0

    # --- lifecycle -------------------------------------------------------------------
    def start(self, router_timeout_s: float = 30.0) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._t_start = time.monotonic()
        self._stop_leftovers()
        for c in self.children:
            if not c.spec.implemented():
                c.state = "missing"
                log.warning("%s: module %s is not in this checkout; not started", c.spec.name, c.spec.module)
        router = self.child("router")
        if router is not None:
            self._spawn(router)
            t_end = time.monotonic() + router_timeout_s
            while router.state != "ready":
                self._check(router)
                if router.state in ("backoff", "exited", "failed"):
                    raise RuntimeError(f"router did not start:\n{self.tail(router)}")
                if time.monotonic() > t_end:
                    raise TimeoutError(f"router not ready within {router_timeout_s}s:\n{self.tail(router)}")
                time.sleep(0.05)
        self.watch = AliveWatch(self.keys, self.connect, self.zenoh_config)
        self.status_bus = self.watch.bus
        self.status_bus.publish_state(self.keys.clock, self.clock.state)
        self.status_bus.alive(self.keys.alive("supervisor", socket.gethostname()))
        self._start_pending()
        self._publish_status(force=True)

    def _start_pending(self) -> None:
        """Start pending children whose ``needs`` are ready (or never will be)."""
        for c in self.children:
            if c.state != "pending":
                continue
            waiting = [n for n in c.spec.needs if (d := self.child(n)) is not None
                       and d.state in ("pending", "running", "backoff")]
            if waiting and time.monotonic() - self._t_start < self.needs_timeout_s:
                continue
            if waiting:
                log.warning("%s: starting although %s not ready after %.0f s", c.spec.name, waiting,
                            self.needs_timeout_s)
            self._spawn(c)

    def run(self, stop: threading.Event) -> None:
        """Supervise until ``stop`` is set, then stop everything."""
        try:
            while not stop.wait(0.1):
                self.poll()
        finally:
            self.stop()

    def poll(self) -> None:
        now = time.monotonic()
        self._start_pending()
        for c in self.children:
            try:
                if c.state == "backoff" and now >= c.restart_at_mono:
                    c.restarts += 1
                    log.info("%s: restarting (restart %d)", c.spec.name, c.restarts)
                    self._spawn(c)
                else:
                    self._check(c)
            except Exception:  # one child's trouble must not stop the supervision of the others
                log.exception("%s: supervision error", c.spec.name)
        try:
            self._publish_status()
        except OSError as exc:
            log.warning("cannot write status: %s", exc)

    def stop(self) -> None:
        """SIGTERM every child's process group (router last), SIGKILL after the timeout."""
        others = [c for c in self.children if c.spec.name != "router"]
        router = [c for c in self.children if c.spec.name == "router"]
        for group in (others, router):
            self._stop_group(group)
        if self.watch is not None:
            try:
                self._publish_status(force=True, state="stopping")
            except Exception:
                pass
            self.watch.close()
            self.watch = None
        self._write_status()
        log.info("all services stopped")

    # --- helpers ----------------------------------------------------------------------
    def child(self, name: str) -> Child | None:
        return next((c for c in self.children if c.spec.name == name), None)

    def tail(self, c: Child, n: int = 3000) -> str:
        try:
            return c.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def _spawn(self, c: Child) -> None:
        if c._log_file is None:
            c._log_file = open(c.log_path, "ab", buffering=0)
        c.log_offset = c.log_path.stat().st_size
        stamp = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
        argv = [*c.spec.prefix, self.python, "-m", "valun", *c.spec.argv]
        c._log_file.write(f"=== {stamp} start {c.starts + 1}: valun {shlex.join(c.spec.argv)}\n".encode())
        c.log_offset = c.log_path.stat().st_size
        try:
            # the clock as it is now: a child restarted after a change of time scale
            # must not start from the anchor of the first start (it would run ahead)
            env = child_env(self.clock, self.connect, zenoh_config=c.spec.zenoh_config)
            c.proc = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, stdout=c._log_file,
                                      stderr=subprocess.STDOUT, start_new_session=True)
        except OSError as exc:
            c.proc, c.state, c.restart_at_mono = None, "backoff", time.monotonic() + self.max_backoff_s
            c.starts += 1
            log.error("%s: cannot start: %s; retry in %.0f s", c.spec.name, exc, self.max_backoff_s)
            return
        c.pid, c.starts, c.started_mono, c.state, c.alive = c.proc.pid, c.starts + 1, time.monotonic(), "running", False
        (self.run_dir / f"{c.spec.name}.pid").write_text(f"{c.pid}\n")
        self._dirty = True
        log.info("%s: started pid %d", c.spec.name, c.pid)

    def _check(self, c: Child) -> None:
        if c.proc is None or c.state not in ("running", "ready"):
            return
        if c.state == "running" and self._saw_ready(c):
            c.state, self._dirty = "ready", True
            log.info("%s: ready", c.spec.name)
        alive = self.watch.is_alive(c.spec) if self.watch is not None else False
        if alive is None:  # nothing to watch on the bus: alive while the process is up and ready
            alive = c.state == "ready" and c.proc.poll() is None
        if alive != c.alive:
            c.alive, self._dirty = alive, True
        rc = c.proc.poll()
        if rc is None:
            return
        c.last_rc, c.alive, self._dirty = rc, False, True
        _signal_group(c.pid, signal.SIGKILL)  # helpers its leader left behind
        (self.run_dir / f"{c.spec.name}.pid").unlink(missing_ok=True)
        ran_s = time.monotonic() - c.started_mono
        if rc == 0:
            c.state = "exited"
            log.info("%s: exited cleanly; not restarted", c.spec.name)
            return
        c.failures_in_row = 1 if ran_s >= self.stable_after_s else c.failures_in_row + 1
        if 0 <= self.max_restarts <= c.restarts:
            c.state = "failed"
            log.error("%s: exited rc=%s after %d restarts; giving up\n%s", c.spec.name, rc, c.restarts,
                      self.tail(c, 1500))
            return
        delay = min(self.max_backoff_s, self.restart_backoff_s * 2 ** (c.failures_in_row - 1))
        c.state, c.restart_at_mono = "backoff", time.monotonic() + delay
        log.warning("%s: exited rc=%s after %.1f s; restart in %.1f s", c.spec.name, rc, ran_s, delay)

    def _saw_ready(self, c: Child) -> bool:
        """Scan the log written since the last look (with a little overlap, so a line
        split between two looks is still found)."""
        try:
            with open(c.log_path, "rb") as f:
                f.seek(c.log_offset)
                chunk = f.read(1 << 20)
        except OSError:
            return False
        if READY_RE.search(chunk):
            return True
        c.log_offset += max(0, len(chunk) - 64)
        return False

    def _stop_group(self, group: list[Child]) -> None:
        live = [c for c in group if c.proc is not None and c.proc.poll() is None]
        for c in live:
            _signal_group(c.pid, signal.SIGTERM)
        deadline = time.monotonic() + self.stop_timeout_s
        for c in live:
            try:
                c.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s: no exit %.0f s after SIGTERM; SIGKILL", c.spec.name, self.stop_timeout_s)
                _signal_group(c.pid, signal.SIGKILL)
                c.proc.wait(5)
        for c in live:
            _signal_group(c.pid, signal.SIGKILL)  # helpers that outlived their leader
        for c in group:
            if c.proc is not None:
                c.last_rc = c.proc.returncode
            if c.state not in ("missing",):
                c.state = "stopped"
            c.alive = False
            (self.run_dir / f"{c.spec.name}.pid").unlink(missing_ok=True)
            if c._log_file is not None:
                c._log_file.close()
                c._log_file = None

    def _stop_leftovers(self) -> None:
        """Stop process groups a previous (killed) supervisor left in this state dir."""
        for pidfile in self.run_dir.glob("*.pid"):
            try:
                pid = int(pidfile.read_text().strip())
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
            except (OSError, ValueError):
                pidfile.unlink(missing_ok=True)
                continue
            if b"-m\0valun\0" in cmdline:
                log.warning("stopping leftover %s (pid %d) from an earlier run", pidfile.stem, pid)
                _signal_group(pid, signal.SIGTERM)
                for _ in range(50):
                    if not _running(pid):
                        break
                    time.sleep(0.1)
                _signal_group(pid, signal.SIGKILL)
            pidfile.unlink(missing_ok=True)

    # --- status ----------------------------------------------------------------------
    def rows(self) -> list[dict[str, Any]]:
        return [c.row() for c in self.children]

    def _publish_status(self, force: bool = False, state: str = "running") -> None:
        now = time.monotonic()
        periodic = now - self._last_print >= self.status_interval_s
        if not (force or self._dirty or periodic):
            return
        rows = self.rows()
        if self._dirty or force or periodic:
            self._write_status(rows)
        if periodic or force:
            print(format_table(rows), flush=True)
            self._last_print = now
        if self.status_bus is not None:
            from shared.messages import ServiceStatus

            counters = {"restarts": sum(c.restarts for c in self.children),
                        "alive": sum(c.alive for c in self.children),
                        "running": sum(c.state in ("running", "ready") for c in self.children)}
            msg = ServiceStatus("supervisor", socket.gethostname(), self.clock.now(), state, counters,
                                {"services": {r["name"]: {k: v for k, v in r.items() if k != "name"} for r in rows}})
            try:
                self.status_bus.publish_state(self.keys.status("supervisor"), msg)
            except Exception as exc:  # the router may be restarting
                log.debug("status publish failed: %s", exc)
        if self.on_status is not None:
            self.on_status(rows)
        self._dirty = False

    def _write_status(self, rows: list[dict[str, Any]] | None = None) -> None:
        doc = {"t_wall_s": time.time(), "t_mission_s": self.clock.now(), "clock": asdict(self.clock.state),
               "connect": self.connect, "services": rows if rows is not None else self.rows()}
        tmp = self.state_dir / "supervisor.json.tmp"
        tmp.write_text(json.dumps(doc, indent=1))
        tmp.replace(self.state_dir / "supervisor.json")


def _running(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _signal_group(pid: int | None, sig: int) -> None:
    if pid is None:
        return
    try:
        os.killpg(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def format_table(rows: list[dict[str, Any]]) -> str:
    w = max([14] + [len(r["name"]) for r in rows])
    head = f"{'service':<{w}} {'state':<8} {'alive':<5} {'pid':>7} {'restarts':>8}  where"
    lines = [head]
    for r in rows:
        lines.append(f"{r['name']:<{w}} {r['state']:<8} {'yes' if r['alive'] else 'no':<5} "
                     f"{r['pid'] or '-':>7} {r['restarts']:>8}  {r['where']}")
    return "\n".join(lines)


# ======================================================================================
# Docker backend
# ======================================================================================

class BackendUnavailable(RuntimeError):
    pass


class DockerSupervisor:
    """Runs the same plan as containers of one image through the Docker SDK: a network
    where service names resolve, one data volume at /data, restart policy on-failure."""

    def __init__(self, plan: list[ServiceSpec], keys: Keys, clock: MissionClock, image: str, project: str,
                 host_connect: str, max_restarts: int = -1, stop_timeout_s: float = 10.0,
                 status_interval_s: float = 10.0, build: bool = False) -> None:
        self.plan, self.keys, self.clock, self.image, self.project = plan, keys, clock, image, project
        self.host_connect, self.max_restarts = host_connect, max_restarts
        self.stop_timeout_s, self.status_interval_s, self.build = stop_timeout_s, status_interval_s, build
        self.client = None
        self.containers: dict[str, Any] = {}
        self.watch: AliveWatch | None = None

    def connect_engine(self) -> None:
        try:
            import docker

            self.client = docker.from_env(timeout=10)
            self.client.ping()
        except Exception as exc:
            raise BackendUnavailable(
                f"no Docker engine reachable ({type(exc).__name__}: {exc}); start one or set DOCKER_HOST, "
                "or use --backend process") from exc

    def start(self) -> None:
        import docker
        from docker.types import EndpointConfig

        self.connect_engine()
        c = self.client
        try:
            c.images.get(self.image)
        except docker.errors.ImageNotFound:
            if not self.build:
                raise BackendUnavailable(f"image {self.image} not found: pass --build or run "
                                         f"`docker build -f deploy/Dockerfile -t {self.image} .`")
            log.info("building %s from deploy/Dockerfile", self.image)
            c.images.build(path=str(Path(__file__).resolve().parent.parent), dockerfile="deploy/Dockerfile",
                           tag=self.image, rm=True)
        netname, volname = f"{self.project}_default", f"{self.project}_valun-data"  # as compose names them
        nets = c.networks.list(names=[netname])
        net = nets[0] if nets else c.networks.create(netname, driver="bridge")
        if not c.volumes.list(filters={"name": volname}):
            c.volumes.create(volname)
        env = child_env(self.clock, Network.compose(0).router_connect, base={})
        policy = {"Name": "on-failure", "MaximumRetryCount": max(self.max_restarts, 0)}
        for spec in self.plan:
            name = f"{self.project}-{spec.name}"
            for old in c.containers.list(all=True, filters={"name": f"^{name}$"}):
                old.remove(force=True)
            kw: dict[str, Any] = dict(image=self.image, command=["valun", *spec.argv], name=name, environment=env,
                                      volumes={volname: {"bind": COMPOSE_DATA_DIR, "mode": "rw"}},
                                      restart_policy=policy, detach=True, init=True,
                                      labels={"valun.service": spec.name})
            if spec.share_network_with:
                kw["network_mode"] = f"container:{self.project}-{spec.share_network_with}"
            else:
                # the service name is its host name on the network, as in compose
                kw["network"] = net.name
                kw["networking_config"] = {net.name: EndpointConfig(c.api._version, aliases=[spec.name])}
                kw["ports"] = {p.split(":", 1)[1]: int(p.split(":", 1)[0]) for p in spec.ports}
            ctr = c.containers.create(**kw)
            ctr.start()
            self.containers[spec.name] = ctr
            log.info("%s: container %s started", spec.name, name)
            if spec.name == "router":
                time.sleep(1.0)
                self.watch = AliveWatch(self.keys, self.host_connect)
                self.watch.bus.publish_state(self.keys.clock, self.clock.state)

    def rows(self) -> list[dict[str, Any]]:
        out = []
        for spec in self.plan:
            ctr = self.containers.get(spec.name)
            state, restarts, pid = "pending", 0, None
            if ctr is not None:
                try:
                    ctr.reload()
                    state = ctr.status
                    restarts = int(ctr.attrs.get("RestartCount", 0))
                    pid = ctr.attrs.get("State", {}).get("Pid") or None
                except Exception:
                    state = "gone"
            out.append({"name": spec.name, "state": state, "pid": pid, "restarts": restarts, "where": spec.where,
                        "alive": bool(self.watch and self.watch.is_alive(spec)), "last_rc": None, "log": ""})
        return out

    def run(self, stop: threading.Event) -> None:
        try:
            while not stop.wait(self.status_interval_s):
                print(format_table(self.rows()), flush=True)
        finally:
            self.stop()

    def stop(self) -> None:
        for spec in reversed(self.plan):
            ctr = self.containers.pop(spec.name, None)
            if ctr is None:
                continue
            try:
                ctr.stop(timeout=int(self.stop_timeout_s))  # SIGTERM, SIGKILL after the timeout
                ctr.remove()
            except Exception as exc:
                log.warning("%s: stop failed: %s", spec.name, exc)
        if self.watch is not None:
            self.watch.close()
            self.watch = None


# ======================================================================================
# CLI
# ======================================================================================

def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="valun up", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="valun_bay", help="scenario name or .toml path")
    ap.add_argument("--mission-id", type=int, default=1)
    ap.add_argument("--backend", choices=("process", "docker"), default="process")
    ap.add_argument("--only", default=None, help="comma-separated services to run (the router always runs)")
    ap.add_argument("--no-sim", action="store_true", help="leave out the simulators (a real deployment)")
    ap.add_argument("--no-remote", action="store_true",
                    help="leave out the remote workstation's services (flow-fit): the land unit of a real "
                         "deployment, where the workstation runs them")
    ap.add_argument("--time-scale", type=float, default=1.0, help="mission seconds per wall second")
    ap.add_argument("--start", default="deployment",
                    help="mission time at start: deployment | mission | now | HH:MM[:SS] (default deployment)")
    ap.add_argument("--state-dir", default="state", help="logs, pids, service state (default ./state)")
    ap.add_argument("--router-port", type=int, default=None, help=f"router port (default {ROUTER_PORT})")
    ap.add_argument("--router-host", default=None, help="address the router listens on (default 0.0.0.0)")
    ap.add_argument("--credentials", default=None, metavar="DIR",
                    help="secure deployment: the --out folder of deploy/make_credentials.py (or its install "
                         "dir); the router runs its land-router bundle (TLS, users, ACL), each service and "
                         "this supervisor their own bundle's zenoh.json5")
    ap.add_argument("--ais-port", type=int, default=None, help="gateway UDP port (default: the scenario's)")
    ap.add_argument("--web-port", type=int, default=WEB_PORT)
    ap.add_argument("--restart-backoff-s", type=float, default=1.0, help="first restart delay (doubles, max 30 s)")
    ap.add_argument("--max-restarts", type=int, default=-1, help="give up on a service after N restarts (-1: never)")
    ap.add_argument("--stop-timeout-s", type=float, default=10.0, help="SIGTERM -> SIGKILL delay")
    ap.add_argument("--status-interval-s", type=float, default=10.0, help="print the service table this often")
    ap.add_argument("--image", default="valun:latest", help="docker backend: image")
    ap.add_argument("--project", default="valun", help="docker backend: container name prefix")
    ap.add_argument("--build", action="store_true", help="docker backend: build the image if missing")
    ap.add_argument("--list", action="store_true", help="print the plan (name, where, command) and exit")
    ap.add_argument("--print-env", action="store_true",
                    help="print VALUN_CLOCK for `docker compose` (e.g. > .env) and exit; with --credentials "
                         "also each service's VALUN_ZENOH_CONFIG")
    return ap


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    scenario = load_scenario(args.scenario)
    ais_port = args.ais_port or scenario.ais_udp_port
    docker_backend = args.backend == "docker"
    if args.credentials and docker_backend:
        # the host's supervisor and the containers would need different endpoint names
        # in the router certificate, and the 0600 bundles the containers' uid: not done
        print("valun up: --credentials runs with the process backend only; for containers see "
              "deploy/README.md (6. Local simulation: the secure setup in compose)", file=sys.stderr)
        return 2
    if args.credentials and (args.router_port is not None or args.router_host is not None):
        print("valun up: with --credentials the router listens where its land-router configuration says "
              "(deploy/make_credentials.py --port/--listen-address); drop --router-port/--router-host",
              file=sys.stderr)
        return 2
    state_dir = COMPOSE_DATA_DIR if docker_backend else str(Path(args.state_dir).resolve())
    network = Network.compose(ais_port) if docker_backend else Network.local(
        ais_port, args.router_port or ROUTER_PORT, args.router_host or "0.0.0.0", args.web_port)
    creds: Credentials | None = None
    try:
        plan = select(service_plan(scenario, args.scenario, args.mission_id, state_dir, network, not args.no_sim),
                      args.only.split(",") if args.only else None)
        if args.no_remote:
            plan = [s for s in plan if s.where != REMOTE]
        if args.credentials:
            creds = Credentials.load(args.credentials)
            plan = creds.secure_plan(plan, scenario.name)
        clock = MissionClock(mission_start(scenario, args.mission_id, args.start), args.time_scale)
    except (ValueError, KeyError) as exc:  # CredentialsError included
        print(f"valun up: {exc}", file=sys.stderr)
        return 2
    sup_config = creds.config(SUPERVISOR_BUNDLE) if creds else None
    connect = creds.land_router if creds else network.router_connect
    if args.list:
        for s in plan:
            env = f"VALUN_ZENOH_CONFIG={shlex.quote(s.zenoh_config)} " if s.zenoh_config and s.command != "router" else ""
            print(f"{s.name:<18} {s.where:<19} {env}valun {shlex.join(s.argv)}")
        if sup_config:
            print(f"{'supervisor':<18} {'land unit':<19} VALUN_ZENOH_CONFIG={shlex.quote(sup_config)} (valun up itself)")
        return 0
    if args.print_env:
        clients = [s for s in plan if s.zenoh_config and s.command != "router"]
        if len(clients) == 1:
            # `--only <one>`: its environment on one line, for `eval "export $(valun up ... --print-env)"`
            print(f"VALUN_CLOCK='{clock.to_env()}' VALUN_ZENOH_CONFIG={shlex.quote(clients[0].zenoh_config)}")
            return 0
        print(f"VALUN_CLOCK='{clock.to_env()}'")
        for s in clients:  # one configuration per service: comments, harmless to .env files and `eval`
            print(f"# {s.name}: VALUN_ZENOH_CONFIG={shlex.quote(s.zenoh_config)}")
        return 0
    if args.only and not docker_backend:
        missing = [s.name for s in plan if not s.implemented()]
        if missing:
            print(f"valun up: not in this checkout: {missing}", file=sys.stderr)
            return 2

    keys = Keys(scenario.name)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    log.info("mission clock starts at %s, scale %g", scenario.unix_to_clock(clock.now()), clock.scale)
    if docker_backend:
        sup: Any = DockerSupervisor(plan, keys, clock, args.image, args.project,
                                    f"tcp/127.0.0.1:{ROUTER_PORT}", args.max_restarts, args.stop_timeout_s,
                                    args.status_interval_s, args.build)
        try:
            sup.start()
        except BackendUnavailable as exc:
            print(f"valun up: {exc}", file=sys.stderr)
            return 2
        except Exception as exc:  # an engine error half way: take down what started
            print(f"valun up: docker: {type(exc).__name__}: {exc}", file=sys.stderr)
            sup.stop()
            return 1
    else:
        sup = ProcessSupervisor(plan, keys, clock, connect, state_dir,
                                restart_backoff_s=args.restart_backoff_s, max_restarts=args.max_restarts,
                                stop_timeout_s=args.stop_timeout_s, status_interval_s=args.status_interval_s,
                                zenoh_config=sup_config)
        try:
            sup.start()
        except (RuntimeError, TimeoutError) as exc:
            print(f"valun up: {exc}", file=sys.stderr)
            sup.stop()
            return 1
    print("valun up ready", flush=True)
    sup.run(stop)
    return 0

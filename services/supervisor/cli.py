"""``valun up``: the command line of the supervisor (see services/supervisor/__init__.py)."""
from __future__ import annotations

import argparse
import logging
import shlex
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from deploy import manifest
from services.supervisor import __doc__ as PACKAGE_DOC
from services.supervisor.backend_docker import BackendUnavailable, DockerSupervisor
from services.supervisor.backend_process import ProcessSupervisor
from services.supervisor.credentials import SUPERVISOR_BUNDLE, Credentials
from services.supervisor.plan import (COMPOSE_DATA_DIR, REMOTE, ROUTER_PORT, WEB_PORT, Network, mission_start, select,
                                      service_plan)
from shared.clock import MissionClock
from shared.keys import Keys
from shared.scenario import load_scenario

log = logging.getLogger("valun.up")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="valun up", description=PACKAGE_DOC.split("\n\n")[0],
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
            where = manifest.service(SUPERVISOR_BUNDLE).where
            print(f"{'supervisor':<18} {where:<19} VALUN_ZENOH_CONFIG={shlex.quote(sup_config)} (valun up itself)")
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

"""``valun up``: start the router and a scenario's services as separate OS processes
(or Docker containers), show which are alive, restart crashed ones, stop all cleanly.

The services and their command lines come from the deployment manifest
(deploy/manifest.py) through ONE function, :func:`plan.service_plan`; the process
backend, the Docker backend and compose.yaml (generated from it) all use it.

Modules: ``plan`` (the plan, the network, the mission clock's start, a child's
environment), ``credentials`` (the secure deployment's bundles), ``liveliness`` (who is
on the bus), ``backend_process``, ``backend_docker``, ``compose`` (compose.yaml from the
plan) and ``cli`` (``valun up``).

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
as in the field trials of Ivic et al., "UAV-Supported Maritime Search System:
Experience from Valun Bay Field Trials"); ``--no-remote`` leaves them out where the workstation runs them. A
planned service without a bundle, a bundle of another mission or a port clash is an
error before anything starts. Process backend only.
"""
from __future__ import annotations

# the package's public names, for callers that import them from the package
from services.supervisor.backend_docker import BackendUnavailable, DockerSupervisor  # noqa: F401
from services.supervisor.backend_process import Child, ProcessSupervisor, format_table  # noqa: F401
from services.supervisor.credentials import Credentials, CredentialsError  # noqa: F401
from services.supervisor.liveliness import AliveWatch  # noqa: F401
from services.supervisor.plan import (COMPOSE_DATA_DIR, REMOTE, ROUTER_PORT, WEB_PORT, Network,  # noqa: F401
                                      ServiceSpec, child_env, mavlink_port, mission_start, select, service_plan)
from services.supervisor.cli import main  # noqa: F401,E402

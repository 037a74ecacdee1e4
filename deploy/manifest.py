"""The deployment manifest of a Valun mission: every service, where it runs, its command
line, and the keys it publishes and reads. The ONE declaration of the topology, read by

- ``valun up`` (services/supervisor/plan.py ``service_plan``: the plan it starts),
- compose.yaml (generated from that plan: ``python -m services.supervisor.compose``),
- the land router's access control and the client configurations (deploy/topology.py,
  used by deploy/make_credentials.py),
- the "published by" and "used by" columns of docs/messages.md (services/messages_doc.py).

tests/test_manifest.py checks that each of them agrees with this table.

Standard library plus ``shared.keys``: deploy/make_credentials.py imports it (through
topology.py) on a bare admin machine. It imports no service.

Where things run is the field trial's topology (Ivic et al., "UAV-Supported Maritime
Search System: Experience from Valun Bay Field Trials", section "Maritime search
framework"): the land unit receives the drifters' AIS and runs the GCS and the UAV
links; the remote workstation fits the flow. The detector runs on the land unit: in the
trial "after the search is concluded, the captured images are processed using the YOLO
detection model" and "at the end of each mission, all recorded images are checked with
YOLO detection system, and detected target locations are georeferenced using the UAV
telemetry log" (section "Results") -- on the ground, from the recorded images and the
telemetry, not on the aircraft. Valun's detector does the same live: it reads each
capture the agents publish on the land unit and the image the capture names.

Command lines are templates filled by ``str.format`` with the values of one deployment
(``Service.argv``): ``{scenario}``, ``{mission_id}``, ``{strategy}``, ``{state}`` (the
state folder), ``{router_listen}``, ``{ais_listen}``/``{ais_target}`` (the gateway's AIS
socket and where the sea simulator sends), ``{web_port}``, ``{web_host}``,
``{everything}`` (the mission's whole key space), and for a per-UAV service ``{uav}``,
``{mavlink_port}``, ``{mavlink_listen}``/``{mavlink_agent}`` (the agent's MAVLink
address as it listens / as the vehicle sends to it). A tuple inside ``command`` is
optional: left out when one of its values is empty.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

try:
    from shared.keys import Keys
except ImportError:  # run from a checkout without the package installed
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from shared.keys import Keys

# hosts (the ``host`` of MANIFEST.json bundles) and how the plan names them
LAND, WORKSTATION, SIM = "land", "workstation", "sim"
WHERE: dict[str, str] = {LAND: "land unit", WORKSTATION: "remote workstation", SIM: "simulator"}

ROUTER_PORT = 7447
WEB_PORT = 8080
MAVLINK_BASE_PORT = 14550


def mavlink_port(uav_id: int) -> int:
    """UDP port of UAV ``uav_id``'s MAVLink link (vehicle -> agent)."""
    return MAVLINK_BASE_PORT + 10 * int(uav_id)


@dataclass(frozen=True)
class KeyUse:
    """A key expression a service writes or reads: a builder of ``shared.keys.Keys`` and
    its argument (``"{uav}"``: the service's UAV id; ``"*"``: every id; None: a
    property, or the builder's default)."""

    builder: str
    arg: str | None = None

    def expr(self, keys: Keys, uav: int | None = None) -> str:
        member = getattr(keys, self.builder)
        if not callable(member):
            return member
        return member() if self.arg is None else member(self.arg.format(uav=uav))


@dataclass(frozen=True)
class Service:
    """One service of the deployment (per UAV when ``per_uav``: one instance per UAV id,
    names and arguments formatted with ``{uav}``)."""

    name: str                              # plan name and Zenoh user, e.g. "gcs", "uav-agent-{uav}"
    service: str                           # status/<service>, alive/<service>/<instance>
    host: str                              # LAND | WORKSTATION | SIM
    command: tuple                         # `valun` argv template (see the module docstring)
    writes: tuple[KeyUse, ...] = ()        # besides its status and liveliness token
    reads: tuple[KeyUse, ...] = ()         # besides the clock, the statuses and liveliness
    per_uav: bool = False
    planned: bool = True                   # started by `valun up` (False: valun up itself, tools)
    user: bool = True                      # a Zenoh user of the land router (False: the router)
    token: bool = True                     # declares a liveliness token and publishes its status
    ports: tuple[str, ...] = ()            # host:container ports a container publishes (templates)
    needs: tuple[str, ...] = ()            # started once these are ready (a receiver before its sender)
    share_network_with: str | None = None  # container shares this service's network (loopback MAVLink)

    @property
    def simulated(self) -> bool:
        return self.host == SIM

    @property
    def where(self) -> str:
        return WHERE[self.host]

    def instances(self, uav_ids) -> list[int | None]:
        return [int(u) for u in uav_ids] if self.per_uav else [None]

    def instance_name(self, uav: int | None) -> str:
        return self.name.format(uav=uav)

    def argv(self, values: Mapping[str, object], uav: int | None = None) -> tuple[str, ...]:
        """The command line of one instance with ``values`` filled in."""
        v = dict(values)
        if uav is not None:
            v.setdefault("uav", uav)
            v.setdefault("mavlink_port", mavlink_port(uav))
        out: list[str] = []
        for part in self.command:
            if isinstance(part, tuple):
                filled = [p.format(**v) for p in part]
                if all(filled):
                    out += filled
            else:
                out.append(part.format(**v))
        return tuple(out)

    def fill(self, items: tuple[str, ...], values: Mapping[str, object], uav: int | None = None) -> tuple[str, ...]:
        return tuple(i.format(**{**values, "uav": uav}) for i in items)


def _k(builder: str, arg: str | None = None) -> KeyUse:
    return KeyUse(builder, arg)


ALL = "*"

#: what every Zenoh user may read besides its own ``reads`` (and every one may watch all
#: liveliness tokens: failsafes need to know who is up)
EVERYONE_READS: tuple[KeyUse, ...] = (KeyUse("clock"), KeyUse("status", "**"))

# In start order: the router first, a receiver before its sender.
SERVICES: tuple[Service, ...] = (
    Service("router", "router", LAND, ("router", "--listen", "{router_listen}"),
            user=False, token=False, ports=("{router_port}:{router_port}",)),
    Service("gateway", "gateway", LAND,
            ("gateway", "--scenario", "{scenario}", "--udp", "{ais_listen}", "--log-dir", "{state}/gateway/nmea"),
            writes=(_k("drifter_fix", ALL), _k("wind", "station")),
            ports=("{ais_port}:{ais_port}/udp",)),
    Service("sea-sim", "sea-sim", SIM, ("sea-sim", "--scenario", "{scenario}", "--ais-udp", "{ais_target}"),
            writes=(_k("sim_truth"), _k("sim_current")), needs=("gateway",)),
    Service("flow-fit", "flow-fit", WORKSTATION,
            ("flow-fit", "--scenario", "{scenario}", "--state-dir", "{state}/flow-fit"),
            writes=(_k("flow_field"),), reads=(_k("drifter_fix", ALL),)),
    Service("gcs", "gcs", LAND,
            ("gcs", "--scenario", "{scenario}", "--mission-id", "{mission_id}", "--strategy", "{strategy}",
             "--state-dir", "{state}/gcs"),
            writes=(_k("uav_command", ALL), _k("field_snapshot"), _k("action_ack")),
            reads=(_k("flow_field"), _k("uav_telemetry", ALL), _k("uav_capture", ALL), _k("detection", ALL),
                   _k("drifter_fix", ALL), _k("operator_action", "gcs"), _k("wind", ALL))),
    Service("detector", "detector", LAND, ("detector", "serve", "--scenario", "{scenario}"),
            writes=(_k("detection", ALL),), reads=(_k("uav_capture", ALL),)),
    # the operator console: sees everything, may only ask for actions
    Service("web", "web", LAND,
            ("web", "--scenario", "{scenario}", "--mission-id", "{mission_id}", "--port", "{web_port}",
             "--state-dir", "{state}/web", ("--host", "{web_host}")),
            writes=(_k("operator_action", ALL), _k("action_ack"), _k("wind", "operator"), _k("wind", "forecast")),
            reads=(_k("everything"),),
            ports=("{web_port}:{web_port}",)),
    # `valun up` itself: the mission clock, its status, the operator's supervisor actions
    Service("supervisor", "supervisor", LAND, ("up", "--scenario", "{scenario}"),
            writes=(_k("clock"), _k("action_ack")), reads=(_k("operator_action", "supervisor"),), planned=False),
    # read-only tools: valun listen, the mission recorder
    Service("observer", "listen", LAND, ("listen", "{everything}"), reads=(_k("everything"),),
            planned=False, token=False),
    Service("uav-agent-{uav}", "uav-agent", LAND,
            ("uav-agent", "--scenario", "{scenario}", "--id", "{uav}",
             "--mavlink", "udpin:{mavlink_listen}:{mavlink_port}",
             "--state-dir", "{state}/uav-agent-{uav}"),
            writes=(_k("uav_telemetry", "{uav}"), _k("uav_capture", "{uav}"), _k("action_ack")),
            reads=(_k("uav_command", "{uav}"), _k("operator_action", "uav-{uav}")), per_uav=True),
    Service("sim-uav-{uav}", "sim-uav", SIM,
            ("sim-uav", "--scenario", "{scenario}", "--id", "{uav}",
             "--mavlink", "udpout:{mavlink_agent}:{mavlink_port}",
             "--image-dir", "{state}/sim-uav-{uav}/images"),
            reads=(_k("sim_truth"), _k("sim_current")), per_uav=True,
            needs=("uav-agent-{uav}",), share_network_with="uav-agent-{uav}"),
)


def service(name: str) -> Service:
    """The manifest entry called ``name`` (its template name, e.g. ``uav-agent-{uav}``)."""
    for s in SERVICES:
        if s.name == name:
            return s
    raise KeyError(name)

"""The deployment topology of a Valun mission: which service runs where, under which
Zenoh user, and which keys it may write and read. The single source of truth for the
router access-control list and the client configurations (deploy/make_credentials.py).

Built from ``shared.keys`` so the ACL follows the key space. Standard library only (no
zenoh, no numpy): the credentials script must run on a bare admin machine.

Hosts (the paper's topology, section "maritime search framework"):
- ``land``: the land unit. Its router is the hub every other machine connects to over
  TLS; it runs the drifter gateway, GCS, detector, supervisor (mission clock), operator
  console and the UAV agents (one per radio link; they may also run on the UAVs'
  companion computers, see deploy/README.md).
- ``workstation``: the remote workstation running flow-fit. Its own router joins the
  land router over the internet as the single user ``workstation``; local services
  reach it on loopback.
- ``sim``: simulators (sea truth, vehicle simulators), only in a simulated deployment.

The Zenoh ACL works on message kinds seen by the router, per face:
``ingress`` = what a client sends to the router, ``egress`` = what the router forwards
to it. A writer needs put/delete (and declare_queryable/reply for its latest-value
queryable) on ingress; a reader needs declare_subscriber/query on ingress and
put/delete/reply/declare_queryable on egress. With ``default_permission: deny`` every
declaration must be allowed too: a publisher that never hears of a subscriber
(declare_subscriber egress) sends nothing, so the "interest" kinds are forwarded to
everybody on the mission's keys; that only tells a client who listens, never data.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parent.parent)
if _ROOT not in sys.path:  # run as a script: this checkout's shared/, not an installed copy
    sys.path.insert(0, _ROOT)
from shared.keys import Keys  # noqa: E402

LAND, WORKSTATION, SIM = "land", "workstation", "sim"

#: the Zenoh user under which the remote workstation's router joins the land router
WORKSTATION_USER = "workstation"

WRITE_KINDS = ["put", "delete", "declare_queryable", "reply"]
READ_DECLARE_KINDS = ["declare_subscriber", "query"]
RECEIVE_KINDS = ["put", "delete", "reply", "declare_queryable"]
TOKEN_KINDS = ["liveliness_token"]
WATCH_KINDS = ["declare_liveliness_subscriber", "liveliness_query"]
INTEREST_KINDS = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]


@dataclass(frozen=True)
class Role:
    """One service instance as the router sees it.

    ``writes``: key expressions it may publish on (put/delete) and serve latest values
    for; ``reads``: key expressions it may subscribe to and query; ``tokens``: the
    liveliness tokens it may declare. Every role may also read the mission clock and
    the statuses, and watch all liveliness tokens (failsafes need to know who is up).
    """

    user: str
    service: str
    host: str
    writes: tuple[str, ...]
    reads: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()
    instance: str = ""
    command: str = ""          # the `valun ...` command line it runs (for the README/manifest)


def _status(keys: Keys, service: str, instance: str = "") -> tuple[str, ...]:
    """Status keys a service may write: its own name, and per instance when it has one."""
    if not instance:
        return (keys.status(service), keys.status(service) + "/**")
    return (keys.status(service), keys.status(f"{service}-{instance}"), keys.status(service) + f"/{instance}")


def _alive_all(keys: Keys) -> str:
    return keys.alive("*", "*").rsplit("/", 2)[0] + "/**"


def _alive(keys: Keys, service: str, instance: str = "") -> tuple[str, ...]:
    return (keys.alive(service, instance or "*"),)


def roles(mission: str, uav_ids: list[int] | tuple[int, ...] = (1, 2), simulation: bool = False) -> list[Role]:
    """Every service of a deployment of ``mission`` with ``uav_ids`` UAVs."""
    k = Keys(mission)
    out = [
        Role("gateway", "gateway", LAND,
             writes=(k.drifter_fix("*"), k.wind("station")) + _status(k, "gateway"),
             tokens=_alive(k, "gateway"),
             command=f"valun gateway --scenario {mission} --udp 0.0.0.0:10110 --log-dir DIR"),
        Role("flow-fit", "flow-fit", WORKSTATION,
             writes=(k.flow_field,) + _status(k, "flow-fit"),
             reads=(k.drifter_fix("*"),),
             tokens=_alive(k, "flow-fit"),
             command=f"valun flow-fit --scenario {mission} --state-dir DIR"),
        Role("gcs", "gcs", LAND,
             writes=(k.uav_command("*"), k.field_snapshot, k.action_ack) + _status(k, "gcs"),
             reads=(k.flow_field, k.uav_telemetry("*"), k.uav_capture("*"), k.detection("*"),
                    k.drifter_fix("*"), k.operator_action("gcs"), k.wind("*")),
             tokens=_alive(k, "gcs"),
             command=f"valun gcs --scenario {mission} --mission-id 1 --strategy hedac --state-dir DIR"),
        Role("detector", "detector", LAND,
             writes=(k.detection("*"),) + _status(k, "detector"),
             reads=(k.uav_capture("*"),),
             tokens=_alive(k, "detector"),
             command=f"valun detector serve --scenario {mission}"),
        Role("supervisor", "supervisor", LAND,
             writes=(k.clock, k.action_ack) + _status(k, "supervisor"),
             reads=(k.operator_action("supervisor"),),
             tokens=_alive(k, "supervisor"),
             command=f"valun up --scenario {mission}"),
        # the operator console: sees everything, may only ask for actions
        Role("web", "web", LAND,
             writes=(k.operator_action("*"), k.action_ack, k.wind("operator"), k.wind("forecast")) + _status(k, "web"),
             reads=(k.everything,),
             tokens=_alive(k, "web"),
             command=f"valun web --scenario {mission} --port 8080"),
        # read-only tools: valun listen, the mission recorder/report
        Role("observer", "listen", LAND, writes=(), reads=(k.everything,),
             command=f"valun listen {k.everything}"),
    ]
    for n in uav_ids:
        out.append(Role(
            f"uav-agent-{n}", "uav-agent", LAND, instance=str(n),
            writes=(k.uav_telemetry(n), k.uav_capture(n), k.action_ack) + _status(k, "uav-agent", str(n)),
            reads=(k.uav_command(n), k.operator_action(f"uav-{n}")),
            tokens=_alive(k, "uav-agent", str(n)),
            command=f"valun uav-agent --scenario {mission} --id {n} --mavlink udpin:0.0.0.0:{14550 + 10 * n} "
                    f"--state-dir DIR"))
    if simulation:
        out.append(Role("sea-sim", "sea-sim", SIM,
                        writes=(k.sim_truth, k.sim_current) + _status(k, "sea-sim"),
                        tokens=_alive(k, "sea-sim"),
                        command=f"valun sea-sim --scenario {mission} --ais-udp LAND_HOST:10110"))
        for n in uav_ids:
            out.append(Role(f"sim-uav-{n}", "sim-uav", SIM, instance=str(n),
                            writes=_status(k, "sim-uav", str(n)),
                            reads=(k.sim_truth, k.sim_current),
                            tokens=_alive(k, "sim-uav", str(n)),
                            command=f"valun sim-uav --scenario {mission} --id {n} "
                                    f"--mavlink udpout:AGENT_HOST:{14550 + 10 * n} --image-dir DIR"))
    return out


@dataclass
class Identity:
    """A Zenoh user as the land router sees it: one service, or the workstation router
    carrying all the workstation's services."""

    user: str
    roles: list[Role] = field(default_factory=list)

    def writes(self) -> list[str]:
        return _unique(k for r in self.roles for k in r.writes)

    def tokens(self) -> list[str]:
        return _unique(k for r in self.roles for k in r.tokens)

    def reads(self, keys: Keys) -> list[str]:
        # own writes too: a restarted service reads back its own latest state
        common = [keys.clock, keys.status("**")]
        return _unique([k for r in self.roles for k in r.reads] + common + self.writes())


def identities(all_roles: list[Role]) -> list[Identity]:
    """Users of the land router: each land/sim service by itself, the workstation's
    services together under ``WORKSTATION_USER``."""
    out: list[Identity] = []
    ws = Identity(WORKSTATION_USER)
    for r in all_roles:
        if r.host == WORKSTATION:
            ws.roles.append(r)
        else:
            out.append(Identity(r.user, [r]))
    if ws.roles:
        out.append(ws)
    return out


def _unique(items) -> list[str]:
    seen: dict[str, None] = {}
    for i in items:
        seen.setdefault(i, None)
    return list(seen)


def access_control(mission: str, all_roles: list[Role]) -> dict:
    """The land router's ``access_control`` section: default deny, one subject per user."""
    keys = Keys(mission)
    rules: list[dict] = [
        # the router forwards declarations and queries to whoever may answer: a
        # publisher that never hears of a subscriber would send nothing
        {"id": "interest-out", "permission": "allow", "flows": ["egress"],
         "messages": INTEREST_KINDS, "key_exprs": [keys.everything]},
        {"id": "alive-out", "permission": "allow", "flows": ["egress"],
         "messages": TOKEN_KINDS, "key_exprs": [_alive_all(keys)]},
        {"id": "alive-watch", "permission": "allow", "flows": ["ingress"],
         "messages": WATCH_KINDS, "key_exprs": [_alive_all(keys)]},
    ]
    subjects: list[dict] = []
    policies: list[dict] = []
    for ident in identities(all_roles):
        u = ident.user
        own: list[str] = []
        if ident.writes():
            rules.append({"id": f"{u}:write", "permission": "allow", "flows": ["ingress"],
                          "messages": WRITE_KINDS, "key_exprs": ident.writes()})
            own.append(f"{u}:write")
        if ident.tokens():
            rules.append({"id": f"{u}:token", "permission": "allow", "flows": ["ingress"],
                          "messages": TOKEN_KINDS, "key_exprs": ident.tokens()})
            own.append(f"{u}:token")
        reads = ident.reads(keys)
        rules.append({"id": f"{u}:read", "permission": "allow", "flows": ["ingress"],
                      "messages": READ_DECLARE_KINDS, "key_exprs": reads})
        rules.append({"id": f"{u}:receive", "permission": "allow", "flows": ["egress"],
                      "messages": RECEIVE_KINDS, "key_exprs": reads})
        own += [f"{u}:read", f"{u}:receive"]
        subjects.append({"id": f"user:{u}", "usernames": [u]})
        policies.append({"id": f"policy:{u}", "subjects": [f"user:{u}"],
                         "rules": own + ["interest-out", "alive-out", "alive-watch"]})
    return {"enabled": True, "default_permission": "deny",
            "rules": rules, "subjects": subjects, "policies": policies}


def may_write(mission: str, all_roles: list[Role], user: str, key: str) -> bool:
    """Whether the ACL lets ``user`` publish on the concrete ``key`` (for docs and tests;
    wildcards in the allowed expressions are single-chunk ``*`` and trailing ``**``)."""
    for ident in identities(all_roles):
        if ident.user == user:
            return any(_matches(pattern, key) for pattern in ident.writes())
    return False


def _matches(pattern: str, key: str) -> bool:
    p, k = pattern.split("/"), key.split("/")
    for i, chunk in enumerate(p):
        if chunk == "**":
            return True
        if i >= len(k) or (chunk != "*" and chunk != k[i]):
            return False
    return len(p) == len(k)


def markdown_table(mission: str = "valun_bay", uav_ids: tuple[int, ...] = (1, 2), simulation: bool = True) -> str:
    """Who writes and reads what, as a Markdown table (for deploy/README.md)."""
    base = Keys(mission).base + "/"
    def short(ks):
        return ", ".join(f"`{k[len(base):] if k.startswith(base) else k}`" for k in ks if "/status/" not in k)
    lines = ["| user | service | host | writes (besides its status) | reads (besides clock, statuses, liveliness) |",
             "| --- | --- | --- | --- | --- |"]
    for r in roles(mission, uav_ids, simulation):
        user = f"{r.user} (as `{WORKSTATION_USER}`)" if r.host == WORKSTATION else r.user
        lines.append(f"| {user} | {r.service} | {r.host} | {short(r.writes) or '-'} | {short(r.reads) or '-'} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(markdown_table())

"""The router's view of a Valun deployment: which Zenoh user each service is, and which
keys it may write and read. Builds the land router's access-control list and the users
of the client configurations (deploy/make_credentials.py).

Who runs where, with which command, writing and reading which keys is declared once, in
deploy/manifest.py; this module turns that table into :class:`Role` entries and the ACL.
Standard library plus shared.keys (no zenoh, no numpy): the credentials script must run
on a bare admin machine.

Hosts (deploy/manifest.py):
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

import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path

try:
    from deploy import manifest
    from shared.keys import Keys
except ImportError:  # run from a checkout without the package installed (python3 deploy/...)
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from deploy import manifest
    from shared.keys import Keys

LAND, WORKSTATION, SIM = manifest.LAND, manifest.WORKSTATION, manifest.SIM

#: the Zenoh user under which the remote workstation's router joins the land router
WORKSTATION_USER = "workstation"

WRITE_KINDS = ["put", "delete", "declare_queryable", "reply"]
READ_DECLARE_KINDS = ["declare_subscriber", "query"]
RECEIVE_KINDS = ["put", "delete", "reply", "declare_queryable"]
TOKEN_KINDS = ["liveliness_token"]
WATCH_KINDS = ["declare_liveliness_subscriber", "liveliness_query"]
INTEREST_KINDS = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]

#: the values of the command lines shown in MANIFEST.json and the client configurations
#: (a real deployment: DIR is the service's state folder, LAND_HOST the land unit's address)
COMMAND_VALUES = {"mission_id": 1, "strategy": "hedac", "state": "DIR",
                  "router_listen": f"tcp/0.0.0.0:{manifest.ROUTER_PORT}",
                  "ais_listen": "0.0.0.0:10110", "ais_target": "LAND_HOST:10110", "web_port": manifest.WEB_PORT,
                  "web_host": "", "mavlink_listen": "0.0.0.0", "mavlink_agent": "AGENT_HOST"}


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
    command: str = ""          # the `valun ...` command line it runs (for MANIFEST.json)


def _status(keys: Keys, service: str, instance: str = "") -> tuple[str, ...]:
    """Status keys a service may write: its own name, and per instance when it has one."""
    if not instance:
        return (keys.status(service), keys.status(service) + "/**")
    return (keys.status(service), keys.status(f"{service}-{instance}"), keys.status(service) + f"/{instance}")


def _alive_all(keys: Keys) -> str:
    return keys.alive("*", "*").rsplit("/", 2)[0] + "/**"


def _alive(keys: Keys, service: str, instance: str = "") -> tuple[str, ...]:
    return (keys.alive(service, instance or "*"),)


def role(keys: Keys, svc: manifest.Service, uav: int | None = None) -> Role:
    """The role of one instance of a manifest entry."""
    inst = "" if uav is None else str(uav)
    values = {**COMMAND_VALUES, "scenario": keys.scenario, "everything": keys.everything}
    return Role(svc.instance_name(uav), svc.service, svc.host,
                writes=tuple(k.expr(keys, uav) for k in svc.writes)
                + (_status(keys, svc.service, inst) if svc.token else ()),
                reads=tuple(k.expr(keys, uav) for k in svc.reads),
                tokens=_alive(keys, svc.service, inst) if svc.token else (),
                instance=inst, command="valun " + shlex.join(svc.argv(values, uav)))


def roles(scenario: str, uav_ids: list[int] | tuple[int, ...] = (1, 2), simulation: bool = False) -> list[Role]:
    """Every Zenoh user of a deployment of ``scenario`` (the key root) with ``uav_ids``
    UAVs, from deploy/manifest.py; the simulators only with ``simulation``."""
    k = Keys(scenario)
    return [role(k, svc, uav) for svc in manifest.SERVICES if svc.user and (simulation or not svc.simulated)
            for uav in svc.instances(uav_ids)]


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
        common = [k.expr(keys) for k in manifest.EVERYONE_READS]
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


def access_control(scenario: str, all_roles: list[Role]) -> dict:
    """The land router's ``access_control`` section: default deny, one subject per user."""
    keys = Keys(scenario)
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


def may_write(scenario: str, all_roles: list[Role], user: str, key: str) -> bool:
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


def markdown_table(scenario: str = "valun_bay", uav_ids: tuple[int, ...] = (1, 2), simulation: bool = True) -> str:
    """Who writes and reads what, as a Markdown table (for deploy/README.md)."""
    base = Keys(scenario).base + "/"
    def short(ks):
        return ", ".join(f"`{k[len(base):] if k.startswith(base) else k}`" for k in ks if "/status/" not in k)
    lines = ["| user | service | host | writes (besides its status) | reads (besides clock, statuses, liveliness) |",
             "| --- | --- | --- | --- | --- |"]
    for r in roles(scenario, uav_ids, simulation):
        user = f"{r.user} (as `{WORKSTATION_USER}`)" if r.host == WORKSTATION else r.user
        lines.append(f"| {user} | {r.service} | {r.host} | {short(r.writes) or '-'} | {short(r.reads) or '-'} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(markdown_table())

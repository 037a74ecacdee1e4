"""The deployment manifest (deploy/manifest.py) is the one declaration of the topology:
the plan of ``valun up``, compose.yaml, the router's ACL and docs/messages.md each agree
with it."""
import re

import pytest
from ruamel.yaml import YAML

from conftest import REPO
from deploy import manifest, topology
from services import messages_doc
from services.supervisor.plan import COMPOSE_DATA_DIR, Network, service_plan
from valun import cli
from shared.keys import Keys
from shared.scenario import load_scenario

SC = load_scenario("valun_bay")
K = Keys(SC.name)
UAVS = SC.mission(1).uavs


def _instances(planned_only=False, simulation=True):
    for svc in manifest.SERVICES:
        if (planned_only and not svc.planned) or (svc.simulated and not simulation):
            continue
        for uav in svc.instances(UAVS):
            yield svc, uav


def test_every_command_is_a_valun_subcommand_and_names_are_unique():
    names = [svc.instance_name(uav) for svc, uav in _instances()]
    assert len(names) == len(set(names))
    for svc in manifest.SERVICES:
        assert svc.command[0] in cli.COMMANDS, svc.name
        assert svc.host in manifest.WHERE
        for k in svc.writes + svc.reads:
            assert hasattr(Keys, k.builder), (svc.name, k)


def test_the_detector_runs_on_the_land_unit():
    # the field trial checked the recorded images with YOLO on the ground (see deploy/manifest.py)
    assert manifest.service("detector").host == manifest.LAND
    assert next(s for s in service_plan(SC) if s.name == "detector").where == "land unit"


@pytest.mark.parametrize("simulate", [True, False])
def test_the_plan_is_the_manifest(simulate):
    plan = service_plan(SC, mission_id=1, state_dir="/st", network=Network.local(10110), simulate=simulate)
    want = list(_instances(planned_only=True, simulation=simulate))
    assert [s.name for s in plan] == [svc.instance_name(uav) for svc, uav in want]
    for spec, (svc, uav) in zip(plan, want):
        assert spec.where == svc.where and spec.simulated == svc.simulated
        assert spec.argv[0] == svc.command[0]
        assert (spec.alive_service, spec.alive_instance) == (svc.service, "*" if uav is None else str(uav))
        assert spec.needs == tuple(n.format(uav=uav) for n in svc.needs)
        assert spec.share_network_with == ((svc.share_network_with or "").format(uav=uav) or None)
    # a real deployment without the workstation: what `valun up --no-sim --no-remote` keeps
    land = [s for s in plan if s.where == "land unit"]
    assert {s.name for s in land} == {svc.instance_name(u) for svc, u in want if svc.host == manifest.LAND}


def test_compose_runs_the_manifest():
    services = YAML(typ="safe").load((REPO / "compose.yaml").read_text())["services"]
    plan = service_plan(SC, state_dir=COMPOSE_DATA_DIR, network=Network.compose(SC.ais_udp_port))
    assert list(services) == [svc.instance_name(u) for svc, u in _instances(planned_only=True)]
    for spec in plan:
        assert services[spec.name]["command"] == ["valun", *spec.argv]


def test_the_acl_is_the_manifest():
    roles = {r.user: r for r in topology.roles(SC.name, UAVS, simulation=True)}
    want = [(svc, u) for svc, u in _instances() if svc.user]
    assert list(roles) == [svc.instance_name(u) for svc, u in want]
    users = [i.user for i in topology.identities(list(roles.values()))]
    for svc, uav in want:
        r = roles[svc.instance_name(uav)]
        assert (r.service, r.host) == (svc.service, svc.host)
        declared = [k.expr(K, uav) for k in svc.writes]
        assert [w for w in r.writes if "/status/" not in w] == declared
        assert list(r.reads) == [k.expr(K, uav) for k in svc.reads]
        assert bool(r.tokens) == svc.token
        user = topology.WORKSTATION_USER if svc.host == manifest.WORKSTATION else r.user
        for key in declared:
            concrete = key.replace("*", "9")
            assert topology.may_write(SC.name, list(roles.values()), user, concrete), (user, key)
    # and nobody writes a key the manifest does not give them
    for builder in ("flow_field", "clock", "field_snapshot"):
        writers = {u for u in users if topology.may_write(SC.name, list(roles.values()), u, getattr(K, builder))}
        declared = {topology.WORKSTATION_USER if s.host == manifest.WORKSTATION else s.instance_name(u)
                    for s, u in want if any(k.builder == builder for k in s.writes)}
        assert writers == declared, builder


def _doc_rows() -> dict[str, list[str]]:
    rows = {}
    for line in messages_doc.DOC_PATH.read_text().splitlines():
        m = re.match(r"\| `(valun/<scenario>/[^`]*)` \|(.*)\|$", line)
        if m:
            rows[m.group(1)] = [c.strip() for c in m.group(2).split("|")]
    return rows


def test_the_messages_doc_is_the_manifest():
    rows = _doc_rows()
    k = Keys("<scenario>")
    for builder in messages_doc.key_builders():
        pattern = messages_doc._key_pattern(k, builder)
        _msg, published_by, used_by, _kind = rows[pattern]
        writers = {s.service if s.per_uav else s.name for s in manifest.SERVICES
                   if any(u.builder == builder for u in s.writes)}
        readers = {s.service if s.per_uav else s.name for s in manifest.SERVICES
                   if any(u.builder == builder for u in s.reads)}
        named = set(re.findall(r"[a-z][a-z-]+", published_by))
        assert writers <= named, (builder, published_by)
        assert readers <= set(re.findall(r"[a-z][a-z-]+", used_by)), (builder, used_by)
        others = {s.name for s in manifest.SERVICES if not s.per_uav} - writers
        if builder not in ("status", "alive"):
            assert not (others & named - {"land", "unit", "remote", "workstation", "simulator", "valun", "up",
                                          "listen"}), (builder, published_by)

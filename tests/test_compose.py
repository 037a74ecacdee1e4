"""compose.yaml is generated from the plan of ``valun up`` (deploy/manifest.py through
service_plan), is up to date, is valid against the compose specification and runs the
same services with the same command lines."""
import subprocess
import sys
from pathlib import Path

from ruamel.yaml import YAML

from conftest import REPO
from services.supervisor import compose
from services.supervisor.plan import COMPOSE_DATA_DIR, Network, service_plan
from shared.scenario import load_scenario

SC = load_scenario("valun_bay")


def _compose() -> dict:
    return YAML(typ="safe").load((REPO / "compose.yaml").read_text())


def test_committed_compose_is_the_generated_one():
    assert (REPO / "compose.yaml").read_text() == compose.render(SC), \
        "compose.yaml is stale: run python -m services.supervisor.compose"
    assert compose.main(["--check"]) == 0


def test_compose_is_valid_against_the_spec():
    tool = Path(sys.executable).parent / "check-jsonschema"
    r = subprocess.run([str(tool), "--builtin-schema", "vendor.compose-spec", str(REPO / "compose.yaml")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_compose_names_the_same_services_and_commands_as_valun_up():
    net = Network.compose(SC.ais_udp_port)
    plan = service_plan(SC, mission_id=1, state_dir=COMPOSE_DATA_DIR, network=net)
    services = _compose()["services"]
    assert list(services) == [s.name for s in plan]
    for spec in plan:
        svc = services[spec.name]
        assert svc["command"] == ["valun", *spec.argv], spec.name
        assert svc["environment"]["VALUN_ZENOH_CONNECT"] == net.router_connect
        assert f"valun-data:{COMPOSE_DATA_DIR}" in svc["volumes"]
        if spec.share_network_with:
            assert svc["network_mode"] == f"service:{spec.share_network_with}"
            assert "ports" not in svc
        else:
            assert sorted(svc.get("ports", [])) == sorted(spec.ports)
        if spec.name != "router":
            assert set(svc["depends_on"]) == {"router", *spec.needs}, spec.name


def test_dockerfile_installs_the_project_with_cpu_torch():
    text = (REPO / "deploy" / "Dockerfile").read_text()
    assert "\nFROM python:3.11-slim\n" in text
    assert "torch==2.13.0" in text and "download.pytorch.org/whl/cpu" in text
    assert "pip install -e ." in text

"""``valun up --credentials DIR``: the secure deployment under the supervisor, with real
credentials from deploy/make_credentials.py (openssl), the land router on TLS with
users and access control, the workstation router joining it, and real services each on
its own bundle; a client without credentials is refused."""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh

from conftest import REPO, Proc, eventually, free_port, zenoh_refused
from shared.bus import Bus
from shared.clock import MissionClock
from shared.keys import Keys
from shared.messages import ClockState, ServiceStatus
from shared.scenario import load_scenario
from services.supervisor import cli as supervisor
from services.supervisor.credentials import Credentials, CredentialsError
from services.supervisor.plan import Network, child_env, select, service_plan

pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(shutil.which("openssl") is None,
                                 reason="deploy/make_credentials.py needs the openssl command line tool")]

MISSION = "valun_bay"
K = Keys(MISSION)
SC = load_scenario(MISSION)
SCRIPT = REPO / "deploy" / "make_credentials.py"


def _make_credentials(out: Path, port: int, ws_port: int, *extra: str) -> Path:
    subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), "--mission", MISSION, "--uavs", "1",
                    "--land-ip", "127.0.0.1", "--port", str(port), "--listen-address", "127.0.0.1",
                    "--workstation-port", str(ws_port), *extra],
                   check=True, capture_output=True, text=True)
    return out


@pytest.fixture(scope="module")
def creds(tmp_path_factory) -> Path:
    port = free_port()
    ws_port = next(p for p in iter(free_port, None) if p != port)  # two routers on this host
    return _make_credentials(tmp_path_factory.mktemp("up-tls") / "creds", port, ws_port, "--simulation")


def _plan(only: list[str]):
    return select(service_plan(SC, state_dir="/st", network=Network.local(10110)), only)


# --- the plan with credentials (no processes) -------------------------------------------
def test_secure_plan_gives_each_service_its_bundle(creds):
    c = Credentials.load(creds)
    plan = {s.name: s for s in c.secure_plan(_plan(["gateway", "sea-sim", "flow-fit", "gcs", "uav-agent-1",
                                                     "sim-uav-1"]), MISSION)}
    assert list(plan) == ["router", "gateway", "sea-sim", "workstation-router", "flow-fit", "gcs", "uav-agent-1",
                          "sim-uav-1"]
    assert plan["router"].argv == ("router", "--config", str(creds / "land-router" / "zenoh.json5"))
    assert plan["workstation-router"].argv == ("router", "--config", str(creds / "workstation-router" / "zenoh.json5"))
    for name in ("gateway", "sea-sim", "flow-fit", "gcs", "uav-agent-1", "sim-uav-1"):
        assert plan[name].zenoh_config == str(creds / name / "zenoh.json5"), name
    # flow-fit is a loopback client of the workstation router, which joins the land router
    assert plan["flow-fit"].needs == ("workstation-router",)
    assert plan["sim-uav-1"].needs == ("uav-agent-1",)
    clock = MissionClock(SC.mission(1).start_s)
    env = child_env(clock, "tcp/127.0.0.1:1", {"VALUN_ZENOH_CONNECT": "tcp/x:1", "VALUN_ZENOH_MODE": "peer"},
                    plan["gcs"].zenoh_config)
    assert env["VALUN_ZENOH_CONFIG"] == str(creds / "gcs" / "zenoh.json5")
    assert "VALUN_ZENOH_CONNECT" not in env and "VALUN_ZENOH_MODE" not in env
    plain = child_env(clock, "tcp/127.0.0.1:7447", {"VALUN_ZENOH_CONFIG": "/etc/x.json5"})
    assert plain["VALUN_ZENOH_CONNECT"] == "tcp/127.0.0.1:7447" and "VALUN_ZENOH_CONFIG" not in plain


def test_credentials_that_do_not_fit_the_plan_are_refused_before_anything_starts(creds, tmp_path):
    c = Credentials.load(creds)
    with pytest.raises(CredentialsError, match="no bundle for uav-agent-2"):
        c.secure_plan(_plan(["uav-agent-2"]), MISSION)          # made with --uavs 1
    with pytest.raises(CredentialsError, match="for mission 'valun_bay', not 'other'"):
        c.secure_plan(_plan(["gcs"]), "other")
    with pytest.raises(CredentialsError, match="MANIFEST.json not found"):
        Credentials.load(tmp_path)
    partial = tmp_path / "partial"
    shutil.copytree(creds, partial)
    shutil.rmtree(partial / "supervisor")
    with pytest.raises(CredentialsError, match="no 'supervisor' bundle"):
        Credentials.load(partial).secure_plan(_plan(["gcs"]), MISSION)
    # default ports: the workstation router's loopback port is the land router's
    port = free_port()
    clash = _make_credentials(tmp_path / "clash", port, port)
    with pytest.raises(CredentialsError, match="--workstation-port"):
        Credentials.load(clash).secure_plan(_plan(["flow-fit"]), MISSION)
    assert [s.name for s in Credentials.load(clash).secure_plan(_plan(["gcs"]), MISSION)] == ["router", "gcs"]


def test_list_print_env_and_refusals_of_the_cli(creds, capsys):
    assert supervisor.main(["--credentials", str(creds), "--only", "gcs,flow-fit", "--list"]) == 0
    out = capsys.readouterr().out
    assert f"VALUN_ZENOH_CONFIG={creds}/gcs/zenoh.json5 valun gcs --scenario valun_bay" in out
    assert f"valun router --config {creds}/workstation-router/zenoh.json5" in out
    assert f"VALUN_ZENOH_CONFIG={creds}/supervisor/zenoh.json5 (valun up itself)" in out
    # the land unit of a real deployment: the workstation runs flow-fit and its router
    assert supervisor.main(["--credentials", str(creds), "--only", "gcs,flow-fit", "--no-remote", "--list"]) == 0
    assert [line.split()[0] for line in capsys.readouterr().out.splitlines()] == ["router", "gcs", "supervisor"]
    assert supervisor.main(["--credentials", str(creds), "--only", "gcs", "--print-env"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("VALUN_CLOCK='{") and line.endswith(f" VALUN_ZENOH_CONFIG={creds}/gcs/zenoh.json5")
    assert supervisor.main(["--credentials", str(creds), "--only", "gcs,gateway", "--print-env"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("VALUN_CLOCK=") and f"# gateway: VALUN_ZENOH_CONFIG={creds}/gateway/zenoh.json5" in lines
    assert supervisor.main(["--credentials", str(creds), "--backend", "docker"]) == 2
    assert "process backend only" in capsys.readouterr().err
    assert supervisor.main(["--credentials", str(creds), "--router-port", "7000", "--list"]) == 2
    assert "--router-port" in capsys.readouterr().err
    assert supervisor.main(["--credentials", str(creds), "--only", "uav-agent-2", "--list"]) == 2
    assert "no bundle for uav-agent-2" in capsys.readouterr().err


# --- the secure deployment running -------------------------------------------------------
def _status(state: Path) -> dict:
    try:
        return {r["name"]: r for r in json.loads((state / "supervisor.json").read_text())["services"]}
    except (OSError, ValueError, KeyError):
        return {}


def _environ(pid: int) -> dict[str, str]:
    raw = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    return dict(x.decode(errors="replace").split("=", 1) for x in raw if b"=" in x)


def _anonymous(endpoint: str, ca: Path | None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if ca is not None:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca)))
    return conf


def test_valun_up_runs_the_secure_deployment(creds, tmp_path):
    state = tmp_path / "state"
    manifest = json.loads((creds / "MANIFEST.json").read_text())
    land = manifest["land_router"]                                  # tls/127.0.0.1:<port>
    # a plain endpoint in the supervisor's environment must reach no child: it would
    # replace the TLS endpoint of their configurations
    env = dict(os.environ, PYTHONUNBUFFERED="1", VALUN_ZENOH_CONNECT="tcp/127.0.0.1:1", VALUN_ZENOH_MODE="peer")
    env.pop("VALUN_ZENOH_CONFIG", None)
    names = ["router", "gateway", "workstation-router", "flow-fit", "gcs"]
    up = Proc(["up", "--credentials", str(creds), "--only", "gateway,gcs,flow-fit", "--state-dir", str(state),
               "--ais-port", str(free_port(socket.SOCK_DGRAM)), "--status-interval-s", "0.5", "--time-scale", "10",
               "--stop-timeout-s", "5"], env, tmp_path / "up.log")
    obs: Bus | None = None
    try:
        up.wait_for("valun up ready", 30)
        assert eventually(lambda: all(r["alive"] for r in _status(state).values()) and len(_status(state)) == 5,
                          30), (_status(state), up.output()[-3000:])
        rows = _status(state)
        assert list(rows) == names
        for name in ("gateway", "flow-fit", "gcs"):
            e = _environ(rows[name]["pid"])
            assert e.get("VALUN_ZENOH_CONFIG") == str(creds / name / "zenoh.json5"), name
            assert "VALUN_ZENOH_CONNECT" not in e and "VALUN_ZENOH_MODE" not in e, name

        # the observer bundle: read-only user of the land router
        obs = Bus(config_file=str(creds / "observer" / "zenoh.json5"))
        seen: dict[str, ServiceStatus] = {}
        lock = threading.Lock()

        def on_status(key: str, msg: ServiceStatus) -> None:
            with lock:
                seen[msg.service] = msg

        obs.subscribe(K.status("*"), on_status, expect=ServiceStatus)
        # live statuses: the gateway's (every 2 s), flow-fit's through the workstation
        # router, and the supervisor's (user "supervisor") listing its children alive
        assert eventually(lambda: {"gateway", "flow-fit", "supervisor"} <= set(seen), 20), sorted(seen)
        sup = seen["supervisor"]
        assert set(sup.detail["services"]) == set(names)
        latest = {m.service for m in obs.get_latest(K.status("*"), ServiceStatus, timeout_s=2.0)}
        assert {"gateway", "gcs", "flow-fit", "supervisor"} <= latest, latest
        (clock,) = obs.get_latest(K.clock, ClockState)
        assert clock.scale == 10.0
        alive = {k.split("/")[-2] for k in obs.alive_now(K.alive("*", "*"))}
        assert {"gateway", "gcs", "flow-fit", "supervisor"} <= alive, alive

        # no credentials, no bus: plain TCP to the TLS listener, and TLS without a user
        port = land.rsplit(":", 1)[1]
        assert zenoh_refused(_anonymous(f"tcp/127.0.0.1:{port}", None)), "plain TCP got into the land router"
        assert zenoh_refused(_anonymous(land, creds / "ca" / "ca.pem")), "a client without user/password got in"

        up.p.send_signal(signal.SIGTERM)
        assert up.p.wait(30) == 0
        pids = [r["pid"] for r in rows.values()]
        assert eventually(lambda: not any(Path(f"/proc/{p}").exists() for p in pids), 10)
        assert {r["state"] for r in _status(state).values()} == {"stopped"}
    finally:
        if obs is not None:
            obs.close()
        up.stop()

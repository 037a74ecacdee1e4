"""The generated deployment (deploy/make_credentials.py, deploy/topology.py) with real
router processes: the land router over TLS with user/password and access control, and
the remote workstation's router joining it; real client sessions with the generated
client configurations."""
from __future__ import annotations

import json
import os
import re
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from conftest import REPO, Proc, free_port, zenoh_refused
from shared.bus import Bus
from shared.keys import Keys
from shared.messages import ClockState, DrifterFix, FlowField, GridSpec, ImageCapture, ServiceStatus, UavCommand, \
    UavTelemetry

sys.path.insert(0, str(REPO / "deploy"))
import topology  # noqa: E402

pytestmark = pytest.mark.integration

MISSION = "valun_bay"
K = Keys(MISSION)
SCRIPT = REPO / "deploy" / "make_credentials.py"


class Deployment:
    def __init__(self, out: Path, port: int) -> None:
        self.out, self.port = out, port
        self.buses: list[Bus] = []

    def config(self, bundle: str) -> Path:
        return self.out / bundle / "zenoh.json5"

    def bus(self, bundle: str) -> Bus:
        b = Bus(config_file=str(self.config(bundle)))
        self.buses.append(b)
        return b

    def close(self) -> None:
        for b in self.buses:
            b.close()
        self.buses.clear()


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("deploy")
    port, ws_port = free_port(), free_port()
    out = tmp / "creds"
    subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), "--mission", MISSION, "--uavs", "2",
                    "--land-host", "localhost", "--land-ip", "127.0.0.1", "--port", str(port),
                    "--listen-address", "127.0.0.1", "--workstation-port", str(ws_port)],
                   check=True, capture_output=True, text=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("VALUN_ZENOH_CONNECT", None)
    land = Proc(["router", "--config", str(out / "land-router" / "zenoh.json5")], env, tmp / "land-router.log")
    land.wait_for("valun router ready", 30)
    ws = Proc(["router", "--config", str(out / "workstation-router" / "zenoh.json5")], env, tmp / "ws-router.log")
    ws.wait_for("valun router ready", 30)
    d = Deployment(out, port)
    yield d
    d.close()
    ws.stop()
    land.stop()


@pytest.fixture
def dep(deployment):
    yield deployment
    deployment.close()


class Collector:
    """Everything a subscription receives, with a wait for one message."""

    def __init__(self, bus: Bus, key: str, expect: type | None = None) -> None:
        self.items: list[tuple[str, object]] = []
        self._cv = threading.Condition()
        bus.subscribe(key, self._on, expect=expect)

    def _on(self, key: str, msg: object) -> None:
        with self._cv:
            self.items.append((key, msg))
            self._cv.notify_all()

    def wait(self, pred, timeout_s: float = 10.0) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: any(pred(k, m) for k, m in self.items), timeout_s)


def _command(uav: int, seq: int) -> UavCommand:
    return UavCommand(uav_id=uav, t_s=time.time(), seq=seq, action="search", course_deg=90.0, speed_mps=10.0)


def _telemetry(uav: int, seq: int) -> UavTelemetry:
    return UavTelemetry(uav_id=uav, t_s=time.time(), lat=44.9, lon=14.35, alt_m=75.0, heading_deg=0.0,
                        speed_mps=10.0, battery_frac=0.9, battery_remaining_s=1500.0, mode="GUIDED", armed=True,
                        seq=seq)


def _capture(uav: int, index: int) -> ImageCapture:
    return ImageCapture(uav_id=uav, capture_id=f"{uav}-{index}", image_index=index, t_s=time.time(), lat=44.9,
                        lon=14.35, alt_m=75.0, q_wxyz=np.array([1.0, 0, 0, 0]), heading_deg=0.0, success=True)


def _fix(drifter: int) -> DrifterFix:
    return DrifterFix(drifter_id=drifter, mmsi=972000000 + drifter, t_s=time.time(), lat=44.9, lon=14.35, x_m=0.0,
                      y_m=0.0, sog_mps=0.2, cog_deg=10.0, ve_mps=0.03, vn_mps=0.2)


def _settle() -> None:
    time.sleep(0.5)  # declarations reach the router and back


# --- the topology and the generated files ----------------------------------------------
def _sample_keys(simulation: bool) -> dict[str, str]:
    """One concrete key for every key builder of shared.keys.Keys (new builders fail here
    until deploy/topology.py gives them a writer)."""
    out: dict[str, str] = {}
    for name in dir(Keys):
        if name.startswith("_") or name in ("everything", "alive"):
            continue
        attr = getattr(Keys, name)
        if isinstance(attr, property):
            out[name] = getattr(K, name)
        elif callable(attr):
            arg = {"status": "gcs", "operator_action": "gcs", "wind": "station"}.get(name, 1)
            out[name] = getattr(K, name)(arg)
    if not simulation:
        out.pop("sim_truth", None)
        out.pop("sim_current", None)
    return out


def test_topology_gives_every_key_a_writer_and_keeps_commands_to_the_gcs():
    roles = topology.roles(MISSION, [1, 2], simulation=True)
    users = [i.user for i in topology.identities(roles)]
    for name, key in _sample_keys(simulation=True).items():
        writers = [u for u in users if topology.may_write(MISSION, roles, u, key)]
        assert writers, f"no role writes {name} ({key}): add it to deploy/topology.py"
    def writers(key):
        return {u for u in users if topology.may_write(MISSION, roles, u, key)}
    assert writers(K.uav_command(1)) == writers(K.uav_command(2)) == {"gcs"}
    assert writers(K.uav_telemetry(1)) == writers(K.uav_capture(1)) == {"uav-agent-1"}
    assert writers(K.uav_telemetry(2)) == writers(K.uav_capture(2)) == {"uav-agent-2"}
    assert writers(K.drifter_fix(7)) == {"gateway"}
    assert writers(K.wind("station")) == {"gateway"} and writers(K.wind("operator")) == {"web"}
    assert writers(K.flow_field) == {topology.WORKSTATION_USER}
    assert writers(K.clock) == {"supervisor"}
    # the gateway and flow-fit write nothing else than their stream and their status
    for user, streams in (("gateway", [K.drifter_fix("*"), K.wind("station")]),
                          (topology.WORKSTATION_USER, [K.flow_field])):
        ident = next(i for i in topology.identities(roles) if i.user == user)
        assert [k for k in ident.writes() if "/status/" not in k] == streams


def test_generated_files(deployment):
    out = deployment.out
    manifest = json.loads((out / "MANIFEST.json").read_text())
    assert set(manifest["bundles"]) >= {"land-router", "workstation-router", "gateway", "gcs", "flow-fit",
                                        "uav-agent-1", "uav-agent-2", "detector", "supervisor", "web", "observer"}
    router_conf = json.loads(re.sub(r"^//.*$", "", (out / "land-router" / "zenoh.json5").read_text(), flags=re.M))
    assert router_conf["access_control"] == topology.access_control(MISSION, topology.roles(MISSION, [1, 2]))
    users = dict(line.split(":", 1) for line in (out / "land-router" / "users.txt").read_text().split())
    assert set(users) == {i.user for i in topology.identities(topology.roles(MISSION, [1, 2]))}
    for bundle in manifest["bundles"]:
        zenoh.Config.from_file(str(out / bundle / "zenoh.json5"))  # zenoh accepts every file
    for secret in ["ca/ca.key", "land-router/router.key", "land-router/users.txt", "gcs/zenoh.json5",
                   "workstation-router/zenoh.json5"]:
        assert stat.S_IMODE((out / secret).stat().st_mode) == 0o600, secret
    san = subprocess.run(["openssl", "x509", "-noout", "-ext", "subjectAltName", "-in",
                          str(out / "land-router" / "router.pem")], capture_output=True, text=True).stdout
    assert "DNS:localhost" in san and "IP Address:127.0.0.1" in san
    # an existing deployment is never overwritten by accident
    res = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), "--land-host", "x"],
                         capture_output=True, text=True)
    assert res.returncode == 1 and "not empty" in res.stderr


# --- TLS and authentication ------------------------------------------------------------
def _client_conf(dep: Deployment, endpoint: str, tls: bool = True, user: str | None = None,
                 password: str | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if tls:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(dep.out / "ca" / "ca.pem")))
    if user:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return conf


def test_tls_with_generated_certificates_and_credentials_required(dep):
    gcs = dep.bus("gcs")  # TLS to tls/localhost:<port>, certificate checked against the CA
    assert str(gcs.session.zid())
    by_ip = _client_conf(dep, f"tls/127.0.0.1:{dep.port}", user="gcs",
                         password=_password(dep, "gcs"))
    assert not zenoh_refused(by_ip), "the certificate SAN must cover the router address too"
    assert zenoh_refused(_client_conf(dep, f"tls/localhost:{dep.port}")), "a client without credentials got in"
    assert zenoh_refused(_client_conf(dep, f"tls/localhost:{dep.port}", user="gcs", password="wrong"))
    assert zenoh_refused(_client_conf(dep, f"tls/localhost:{dep.port}", user="intruder", password="x"))
    assert zenoh_refused(_client_conf(dep, f"tcp/127.0.0.1:{dep.port}", tls=False, user="gcs",
                                 password=_password(dep, "gcs"))), "plain TCP to the TLS listener"
    untrusting = _client_conf(dep, f"tls/localhost:{dep.port}", tls=False, user="gcs", password=_password(dep, "gcs"))
    assert zenoh_refused(untrusting), "a router certificate from an unknown CA must not be accepted"


def _password(dep: Deployment, user: str) -> str:
    users = dict(line.split(":", 1) for line in (dep.out / "land-router" / "users.txt").read_text().split())
    return users[user]


# --- access control ---------------------------------------------------------------------
def test_only_the_gcs_commands_and_agents_publish_only_their_own(dep):
    gcs, a1, a2, gw = dep.bus("gcs"), dep.bus("uav-agent-1"), dep.bus("uav-agent-2"), dep.bus("gateway")
    obs = dep.bus("observer")
    all_commands = Collector(obs, K.uav_command("*"), UavCommand)
    commands1 = Collector(a1, K.uav_command(1), UavCommand)
    commands2 = Collector(a2, K.uav_command(2), UavCommand)
    # forgeries are checked at the observer, which publishes nothing itself
    telemetry = Collector(obs, K.uav_telemetry("*"), UavTelemetry)
    captures = Collector(obs, K.uav_capture("*"), ImageCapture)
    fixes = Collector(obs, K.drifter_fix("*"), DrifterFix)
    gcs_telemetry = Collector(gcs, K.uav_telemetry("*"), UavTelemetry)
    _settle()

    # forbidden: agents commanding (themselves or another), the gateway commanding,
    # an agent speaking for another UAV, an agent or the GCS faking drifter fixes
    # (a session's own subscribers hear its puts without the router: agent 1's command
    # to itself is checked at the observer)
    a1.publish(K.uav_command(1), _command(1, 901))
    a1.publish(K.uav_command(2), _command(2, 901))
    a2.publish(K.uav_command(1), _command(1, 902))
    gw.publish(K.uav_command(2), _command(2, 903))
    a1.publish(K.uav_telemetry(2), _telemetry(2, 904))
    a1.publish(K.uav_capture(2), _capture(2, 905))
    a2.publish(K.drifter_fix(1), _fix(906))
    gcs.publish(K.uav_telemetry(1), _telemetry(1, 907))
    # allowed
    gcs.publish(K.uav_command(1), _command(1, 1))
    gcs.publish(K.uav_command(2), _command(2, 2))
    a1.publish(K.uav_telemetry(1), _telemetry(1, 3), block=False)
    a2.publish(K.uav_capture(2), _capture(2, 4))
    gw.publish(K.drifter_fix(5), _fix(5))

    assert commands1.wait(lambda k, m: m.seq == 1), "GCS command did not reach agent 1"
    assert commands2.wait(lambda k, m: m.seq == 2), "GCS command did not reach agent 2"
    assert telemetry.wait(lambda k, m: m.seq == 3)
    assert gcs_telemetry.wait(lambda k, m: m.seq == 3)
    assert captures.wait(lambda k, m: m.capture_id == "2-4")
    assert fixes.wait(lambda k, m: m.drifter_id == 5)
    time.sleep(0.5)  # forbidden ones went first; give them time to (not) arrive
    assert all_commands.wait(lambda k, m: m.seq == 2)
    assert [m.seq for _, m in commands1.items if m.seq != 901] == [1]
    assert [m.seq for _, m in commands2.items] == [2]
    assert sorted(m.seq for _, m in all_commands.items) == [1, 2]
    assert [(k, m.seq) for k, m in telemetry.items] == [(K.uav_telemetry(1), 3)]
    assert [m.capture_id for _, m in captures.items] == ["2-4"]
    assert [m.drifter_id for _, m in fixes.items] == [5]


def test_liveliness_and_latest_values_for_allowed_users(dep):
    gcs, a1, a2, sup, gw, obs = (dep.bus(u) for u in ("gcs", "uav-agent-1", "uav-agent-2", "supervisor",
                                                      "gateway", "observer"))
    changes: list[tuple[str, bool]] = []
    gcs.watch_alive(K.alive("uav-agent", "*"), lambda key, up: changes.append((key, up)))
    a1.alive(K.alive("uav-agent", "1"))
    a2.alive(K.alive("uav-agent", "2"))
    a2.alive(K.alive("uav-agent", "7"))          # not its own: refused
    gw.alive(K.alive("gcs", "forged"))           # not its own: refused
    gcs.alive(K.alive("gcs", "1"))
    _settle()
    assert sorted(gcs.alive_now(K.alive("uav-agent", "*"))) == [K.alive("uav-agent", "1"), K.alive("uav-agent", "2")]
    assert a1.alive_now(K.alive("gcs", "*")) == [K.alive("gcs", "1")], "agents must see the GCS (failsafe)"
    assert (K.alive("uav-agent", "2"), True) in changes

    # latest values: statuses, the clock, telemetry, fixes for those who may read them
    gcs.publish_state(K.status("gcs"), ServiceStatus("gcs", "1", time.time(), "running", {"steps": 3}))
    sup.publish_state(K.clock, ClockState(time.time(), 1.7e9, 10.0))
    a1.publish_state(K.uav_telemetry(1), _telemetry(1, 11), block=False)
    gw.publish_state(K.drifter_fix(4), _fix(4))
    a2.publish_state(K.uav_telemetry(1), _telemetry(1, 99), block=False)   # forged state: not served
    _settle()
    assert [m.counters for m in a1.get_latest(K.status("*"), ServiceStatus)] == [{"steps": 3}]
    assert [m.scale for m in a2.get_latest(K.clock, ClockState)] == [10.0]
    assert [m.seq for m in gcs.get_latest(K.uav_telemetry("*"), UavTelemetry)] == [11]
    assert [m.drifter_id for m in gcs.get_latest(K.drifter_fix("*"), DrifterFix)] == [4]
    assert [m.seq for m in obs.get_latest(K.uav_telemetry("*"), UavTelemetry)] == [11]
    assert gw.get_latest(K.uav_telemetry("*"), UavTelemetry, timeout_s=1.0) == [], "gateway may not read telemetry"

    a2.close()
    time.sleep(0.3)
    assert (K.alive("uav-agent", "2"), False) in changes
    assert gcs.alive_now(K.alive("uav-agent", "*")) == [K.alive("uav-agent", "1")]


def test_remote_workstation_joins_and_may_only_publish_the_flow(dep):
    gcs, gw, ff, a1 = dep.bus("gcs"), dep.bus("gateway"), dep.bus("flow-fit"), dep.bus("uav-agent-1")
    flows = Collector(gcs, K.flow_field, FlowField)
    fixes_remote = Collector(ff, K.drifter_fix("*"), DrifterFix)
    commands = Collector(a1, K.uav_command(1), UavCommand)
    statuses = Collector(gcs, K.status("*"), ServiceStatus)
    fixes_land = Collector(gcs, K.drifter_fix("*"), DrifterFix)
    ff.alive(K.alive("flow-fit", "1"))
    _settle()
    gw.publish_state(K.drifter_fix(2), _fix(2))
    assert fixes_remote.wait(lambda k, m: m.drifter_id == 2), "drifter fixes must reach the workstation"
    assert [m.drifter_id for m in ff.get_latest(K.drifter_fix("*"), DrifterFix)] == [2]

    ff.publish(K.uav_command(1), _command(1, 666))            # refused at the land router
    ff.publish(K.drifter_fix(9), _fix(9))                     # (so are fake drifter fixes)
    ff.publish_state(K.status("gcs"), ServiceStatus("gcs", "x", 0.0, "forged"))
    grid = GridSpec(0.0, 0.0, 20.0, 4, 3)
    u = np.full((3, 4), 0.1, np.float32)
    ff.publish_state(K.flow_field, FlowField(time.time(), grid, u, -u, window=1))
    ff.publish_state(K.status("flow-fit"), ServiceStatus("flow-fit", "1", time.time(), "running"))
    gcs.publish(K.uav_command(1), _command(1, 1))
    assert flows.wait(lambda k, m: m.window == 1), "flow field from the workstation did not reach the GCS"
    assert statuses.wait(lambda k, m: m.service == "flow-fit")
    assert commands.wait(lambda k, m: m.seq == 1)
    time.sleep(0.5)
    assert [m.seq for _, m in commands.items] == [1]
    assert [m.drifter_id for _, m in fixes_land.items] == [2]
    assert [m.state for _, m in statuses.items if m.service == "gcs"] == []
    (latest,) = gcs.get_latest(K.flow_field, FlowField)
    assert latest.u_mps.shape == (3, 4) and latest.window == 1
    assert gcs.alive_now(K.alive("flow-fit", "*")) == [K.alive("flow-fit", "1")]


def test_a_real_service_runs_with_its_generated_config(dep, tmp_path):
    """The drifter gateway as deployed: its own user over TLS, liveliness token and
    status through the access-control list."""
    env = {k: v for k, v in os.environ.items() if k not in ("VALUN_ZENOH_CONNECT", "VALUN_ZENOH_MODE")}
    env.update(VALUN_ZENOH_CONFIG=str(dep.config("gateway")), PYTHONUNBUFFERED="1")
    gw = Proc(["gateway", "--scenario", MISSION, "--udp", f"127.0.0.1:{free_port(socket.SOCK_DGRAM)}",
               "--log-dir", str(tmp_path / "nmea"), "--status-interval", "0.5"], env, tmp_path / "gateway.log")
    try:
        gw.wait_for("valun gateway ready", 60)
        obs = dep.bus("observer")
        deadline = time.time() + 10
        statuses: list[ServiceStatus] = []
        while time.time() < deadline and not statuses:
            statuses = obs.get_latest(K.status("gateway"), ServiceStatus, timeout_s=1.0)
            time.sleep(0.2)
        assert [s.service for s in statuses] == ["gateway"], gw.output()[-2000:]
        assert obs.alive_now(K.alive("gateway", "*")) == [K.alive("gateway", "1")]
    finally:
        gw.stop()

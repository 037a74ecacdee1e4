"""``valun up``: the service plan, and real supervised processes (start, ready, crash ->
restart with backoff, clean exit stays down, SIGTERM stops all, leftovers stopped)."""
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import REPO, Proc, free_port
from shared.clock import MissionClock
from shared.keys import Keys
from shared.scenario import load_scenario
from services.supervisor.backend_process import ProcessSupervisor
from services.supervisor.plan import Network, ServiceSpec, mission_start, select, service_plan

SC = load_scenario("valun_bay")


def _names(plan):
    return [s.name for s in plan]


def test_plan_has_the_agreed_command_lines():
    plan = {s.name: s for s in service_plan(SC, state_dir="/st", network=Network.local(10110))}
    assert list(plan) == ["router", "gateway", "sea-sim", "flow-fit", "gcs", "detector", "web",
                          "uav-agent-1", "uav-agent-2", "sim-uav-1", "sim-uav-2"]
    argv = {n: " ".join(s.argv) for n, s in plan.items()}
    assert argv["router"] == "router --listen tcp/0.0.0.0:7447"
    assert argv["sea-sim"] == "sea-sim --scenario valun_bay --ais-udp 127.0.0.1:10110"
    assert argv["gateway"] == "gateway --scenario valun_bay --udp 0.0.0.0:10110 --log-dir /st/gateway/nmea"
    assert argv["flow-fit"] == "flow-fit --scenario valun_bay --state-dir /st/flow-fit"
    assert argv["gcs"] == "gcs --scenario valun_bay --mission-id 1 --strategy hedac --state-dir /st/gcs"
    assert argv["sim-uav-2"] == "sim-uav --scenario valun_bay --id 2 --mavlink udpout:127.0.0.1:14570 --image-dir /st/sim-uav-2/images"
    assert argv["uav-agent-1"] == "uav-agent --scenario valun_bay --id 1 --mavlink udpin:127.0.0.1:14560 --state-dir /st/uav-agent-1"
    assert argv["detector"] == "detector serve --scenario valun_bay"
    assert argv["web"] == "web --scenario valun_bay --mission-id 1 --port 8080 --state-dir /st/web"
    assert plan["sea-sim"].needs == ("gateway",) and plan["sim-uav-1"].needs == ("uav-agent-1",)
    # every command is a registered valun subcommand
    for s in plan.values():
        assert s.module.startswith(("services.", "simulators."))


def test_plan_follows_mission_and_options():
    m3 = service_plan(SC, mission_id=3)
    assert [n for n in _names(m3) if "uav" in n] == ["uav-agent-1", "sim-uav-1"]  # mission 3 flies UAV 1 only
    real = service_plan(SC, simulate=False)
    assert not any(s.simulated for s in real) and "sea-sim" not in _names(real)
    compose = {s.name: s for s in service_plan(SC, network=Network.compose(10110))}
    assert compose["sea-sim"].argv[-1] == "gateway:10110"
    assert _names(select(service_plan(SC), ["gateway"])) == ["router", "gateway"]
    with pytest.raises(ValueError, match="unknown service"):
        select(service_plan(SC), ["nope"])
    with pytest.raises(KeyError):
        service_plan(SC, mission_id=9)


def test_mission_start_choices():
    assert SC.unix_to_clock(mission_start(SC, 1, "deployment")) == "10:10:00"
    assert SC.unix_to_clock(mission_start(SC, 3, "deployment")) == "14:12:00"
    assert SC.unix_to_clock(mission_start(SC, 2, "mission")) == "12:00:00"
    assert SC.unix_to_clock(mission_start(SC, 1, "09:30")) == "09:30:00"
    assert abs(mission_start(SC, 1, "now") - time.time()) < 5
    with pytest.raises(ValueError):
        mission_start(SC, 1, "tomorrow")


def _wait(cond, timeout_s, what):
    t_end = time.time() + timeout_s
    while time.time() < t_end:
        v = cond()
        if v:
            return v
        time.sleep(0.05)
    raise TimeoutError(what)


def _status(state_dir: Path) -> dict:
    try:
        doc = json.loads((state_dir / "supervisor.json").read_text())
    except (OSError, ValueError):
        return {}
    return {r["name"]: r for r in doc["services"]}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}").exists() and "Z" not in Path(f"/proc/{pid}/stat").read_text().split()[2]


def test_valun_up_restarts_a_killed_router_and_stops_on_sigterm(tmp_path):
    port = free_port()
    state = tmp_path / "state"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    up = Proc(["up", "--only", "router", "--router-port", str(port), "--router-host", "127.0.0.1",
               "--state-dir", str(state), "--restart-backoff-s", "0.2", "--status-interval-s", "0.5",
               "--time-scale", "10"], env, tmp_path / "up.log")
    try:
        up.wait_for("valun up ready", 30)
        first = _status(state)["router"]
        assert first["state"] == "ready" and _alive(first["pid"])
        assert (state / "logs" / "router.log").exists() and (state / "run" / "router.pid").exists()
        os.kill(first["pid"], signal.SIGKILL)
        again = _wait(lambda: (r := _status(state).get("router")) and r["restarts"] == 1 and r["state"] == "ready"
                      and r, 20, "router not restarted")
        assert again["pid"] != first["pid"]
        # the restarted router carries the bus: the supervisor's status and clock are there
        listen = subprocess.run([sys.executable, "-m", "valun", "listen", "valun/valun_bay/**", "--latest",
                                 "--count", "2", "--timeout", "15", "--connect", f"tcp/127.0.0.1:{port}"],
                                cwd=REPO, capture_output=True, text=True, timeout=30)
        docs = [json.loads(x) for x in listen.stdout.splitlines()]
        types = {d["msg"]["type"] for d in docs}
        assert types == {"ServiceStatus", "ClockState"}, listen.stdout + listen.stderr
        clock = next(d["msg"] for d in docs if d["msg"]["type"] == "ClockState")
        assert clock["scale"] == 10.0 and SC.unix_to_clock(clock["t0_mission_s"]) == "10:10:00"
        router_pid = again["pid"]
        up.p.send_signal(signal.SIGTERM)
        assert up.p.wait(20) == 0
        assert not _alive(router_pid)
        assert _status(state)["router"]["state"] == "stopped"
        assert "restart in 0.2 s" in up.output()
    finally:
        up.stop()


def _listen_spec(name, *args):
    # a key nobody publishes on: each child's lifetime is set by its own --count/--timeout
    return ServiceSpec(name, ("listen", "valun/sup_test/quiet", *args), "test", name)


def test_restart_policy_backoff_clean_exit_and_leftovers(tmp_path):
    port = free_port()
    state = tmp_path / "state"
    # a leftover of a SIGKILLed supervisor on this state dir: a child still running
    leftover = Proc(["listen", "valun/x/**", "--connect", f"tcp/127.0.0.1:{free_port()}"], dict(os.environ),
                    tmp_path / "leftover.log")
    (state / "run").mkdir(parents=True)
    (state / "run" / "old.pid").write_text(f"{leftover.p.pid}\n")
    plan = [ServiceSpec("router", ("router", "--listen", f"tcp/127.0.0.1:{port}"), "test", "router"),
            _listen_spec("steady"),                                 # runs until stopped
            _listen_spec("done", "--timeout", "0.5"),               # exits 0: stays down
            _listen_spec("flaky", "--count", "1", "--timeout", "0.5")]  # exits 1: restarted, then gives up
    sup = ProcessSupervisor(plan, Keys("sup_test"), MissionClock(0.0, 5.0), f"tcp/127.0.0.1:{port}", state,
                            restart_backoff_s=0.2, max_restarts=2, stop_timeout_s=5, status_interval_s=60)
    try:
        sup.start()
        assert leftover.p.wait(10) is not None  # stopped before anything started
        steady = sup.child("steady")

        def settled():
            sup.poll()
            return sup.child("flaky").state == "failed" and sup.child("done").state == "exited"
        _wait(settled, 40, "flaky/done did not settle")
        flaky, done = sup.child("flaky"), sup.child("done")
        assert flaky.restarts == 2 and flaky.starts == 3 and flaky.last_rc == 1
        assert done.restarts == 0 and done.last_rc == 0
        assert steady.state == "ready" and steady.restarts == 0
        old_pid = steady.pid
        os.kill(old_pid, signal.SIGKILL)

        def restarted():
            sup.poll()
            return steady.restarts == 1 and steady.state == "ready"
        _wait(restarted, 20, "steady not restarted")
        assert steady.pid != old_pid and steady.last_rc == -signal.SIGKILL
        log = steady.log_path.read_text()
        assert log.count("=== ") == 2 and "start 2: valun listen" in log  # one log per service, a header per start
        # every child saw the same mission clock and router
        env = Path(f"/proc/{steady.pid}/environ").read_bytes().split(b"\0")
        assert f"VALUN_ZENOH_CONNECT=tcp/127.0.0.1:{port}".encode() in env
        assert any(e.startswith(b"VALUN_CLOCK=") and b'"scale": 5.0' in e for e in env)
    finally:
        pids = [c.pid for c in sup.children if c.pid]
        sup.stop()
        leftover.stop()
    assert all(not _alive(p) for p in pids)
    assert {c.state for c in sup.children} == {"stopped"}
    assert not list((state / "run").glob("*.pid"))


def test_docker_backend_without_engine_fails_clearly(tmp_path):
    env = dict(os.environ, DOCKER_HOST=f"unix://{tmp_path}/no-docker.sock")
    r = subprocess.run([sys.executable, "-m", "valun", "up", "--backend", "docker", "--only", "router"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "no Docker engine reachable" in r.stderr and "--backend process" in r.stderr


def test_valun_up_runs_the_drifter_pipeline_and_restarts_a_killed_gateway(tmp_path):
    """router + gateway + sea-sim under `valun up`: liveliness of each, fixes on the bus,
    the gateway SIGKILLed and restarted (alive again, fixes again), SIGTERM stops all."""
    port, ais = free_port(), free_port(socket.SOCK_DGRAM)
    state = tmp_path / "state"
    up = Proc(["up", "--only", "gateway,sea-sim", "--router-port", str(port), "--router-host", "127.0.0.1",
               "--ais-port", str(ais), "--state-dir", str(state), "--restart-backoff-s", "0.2",
               "--status-interval-s", "0.5", "--time-scale", "30"], dict(os.environ, PYTHONUNBUFFERED="1"),
              tmp_path / "up.log")

    def listen_fixes(n):
        r = subprocess.run([sys.executable, "-m", "valun", "listen", "valun/valun_bay/drifters/*/fix",
                            "--count", str(n), "--timeout", "20", "--connect", f"tcp/127.0.0.1:{port}"],
                           cwd=REPO, capture_output=True, text=True, timeout=40)
        assert r.returncode == 0, r.stderr
        return [json.loads(x)["msg"] for x in r.stdout.splitlines()]

    try:
        up.wait_for("valun up ready", 30)
        all_alive = lambda: (st := _status(state)) and all(st[n]["alive"] and st[n]["state"] == "ready"  # noqa: E731
                                                           for n in ("router", "gateway", "sea-sim")) and st
        st = _wait(all_alive, 40, "services not alive")
        fixes = listen_fixes(12)
        assert all(f["type"] == "DrifterFix" and 1 <= f["drifter_id"] <= 12 for f in fixes)
        gw_pid = st["gateway"]["pid"]
        os.kill(gw_pid, signal.SIGKILL)
        _wait(lambda: not _status(state)["gateway"]["alive"] or _status(state)["gateway"]["restarts"] == 1,
              10, "gateway death not seen")
        st = _wait(lambda: (s := all_alive()) and s["gateway"]["restarts"] == 1 and s, 40, "gateway not back")
        assert st["gateway"]["pid"] != gw_pid and st["sea-sim"]["restarts"] == 0
        t_kill = max(f["t_s"] for f in fixes)
        after = listen_fixes(6)
        assert max(f["t_s"] for f in after) > t_kill
        pids = [st[n]["pid"] for n in ("router", "gateway", "sea-sim")]
        up.p.send_signal(signal.SIGTERM)
        assert up.p.wait(30) == 0
        assert not any(_alive(p) for p in pids)
        assert (state / "logs" / "gateway.log").read_text().count("=== ") == 2
    finally:
        up.stop()


def test_stop_escalates_to_sigkill(tmp_path, caplog):
    """A child that ignores SIGTERM (a wrapper shell that traps it and lingers) is
    SIGKILLed, with its whole process group, after the stop timeout."""
    wrapper = tmp_path / "stubborn.sh"
    wrapper.write_text(f"#!/bin/sh\ntrap '' TERM\n{sys.executable} \"$@\"\nsleep 60\n")
    wrapper.chmod(0o755)
    port = free_port()
    plan = [ServiceSpec("router", ("router", "--listen", f"tcp/127.0.0.1:{port}"), "test", "router"),
            _listen_spec("stubborn")]
    sup = ProcessSupervisor(plan, Keys("sup_test"), MissionClock(0.0), f"tcp/127.0.0.1:{port}", tmp_path / "st",
                            stop_timeout_s=1.0, status_interval_s=60, python=str(wrapper))
    try:
        sup.start()
        _wait(lambda: (sup.poll(), sup.child("stubborn").state == "ready")[1], 20, "not ready")
        pgid = sup.child("stubborn").pid
    finally:
        t0 = time.time()
        sup.stop()
    assert time.time() - t0 < 8
    assert "SIGKILL" in caplog.text
    def group_gone():
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        return False
    _wait(group_gone, 5, "process group still there")  # killed members are reaped by init

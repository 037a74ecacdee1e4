"""``valun gateway`` as a real process: the raw log survives SIGKILL and restarts (no
lost or partial lines), and a raw log replays through the service into the same fixes."""
import signal
import socket
import threading
import time

import pytest

from conftest import free_port
from services.drifter_gateway.rawlog import read_log
from shared.clock import MissionClock
from shared.keys import Keys
from shared.messages import DrifterFix, ServiceStatus
from shared.scenario import load_scenario
from simulators.sea.ais import encode_position

pytestmark = pytest.mark.integration

SCENARIO = load_scenario("valun_bay")
KEYS = Keys(SCENARIO.name)
T0 = SCENARIO.drifter_deployments[0].time_s


class Sender:
    """Unique, valid reports of the 12 drifters, stamped with the shared mission clock."""

    def __init__(self, port, clock):
        self.port, self.clock = port, clock
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent: list[str] = []
        self.k = 0

    def line(self):
        k = self.k
        self.k += 1
        d = SCENARIO.drifter_deployments[0].drifters[k % 12]
        x, y = SCENARIO.frame.to_enu(d.lat, d.lon)
        lat, lon = SCENARIO.frame.to_latlon(x + 1.0 * (k // 12), y)
        return encode_position(d.mmsi, lat, lon, 0.1, 90.0, self.clock.now(), 18)[0]

    def send(self, n, pace_s=0.002):
        for _ in range(n):
            s = self.line()
            self.sock.sendto((s + "\r\n").encode(), ("127.0.0.1", self.port))
            self.sent.append(s)
            time.sleep(pace_s)


def gateway_lines(bus, timeout_s=2.0):
    st = bus.get_latest(KEYS.status("gateway"), ServiceStatus, timeout_s=timeout_s)
    return st[0].counters.get("lines", -1) if st else -1


def wait_lines(bus, n, timeout_s=15.0):
    t_end = time.time() + timeout_s
    while time.time() < t_end:
        if gateway_lines(bus) == n:
            return True
        time.sleep(0.1)
    return False


def test_raw_log_survives_kill_and_restart(services, bus, tmp_path):
    clock = MissionClock(T0, 20.0)
    services.env["VALUN_CLOCK"] = clock.to_env()
    udp = free_port(socket.SOCK_DGRAM)
    logdir = tmp_path / "nmea"
    args = ("gateway", "--udp", f"127.0.0.1:{udp}", "--log-dir", str(logdir), "--status-interval", "0.2")
    fixes, lock = [], threading.Lock()

    def on_fix(key, m):
        with lock:
            fixes.append(m)

    bus.subscribe(KEYS.drifter_fix("*"), on_fix, DrifterFix)
    gw = services.start(*args)
    gw.wait_for("valun gateway ready")
    sender = Sender(udp, clock)
    sender.send(120)
    assert wait_lines(bus, 120)
    phase1 = list(sender.sent)
    # stream on while the gateway is killed mid-flight
    streaming = threading.Thread(target=sender.send, args=(400, 0.003))
    streaming.start()
    time.sleep(0.4)
    gw.p.send_signal(signal.SIGKILL)
    gw.p.wait(5)
    streaming.join()
    with lock:
        fixes_before_kill = list(fixes)
    n_before_restart = len(sender.sent)
    gw2 = services.start(*args)
    gw2.wait_for("valun gateway ready")
    time.sleep(0.3)
    sender.send(120)
    assert wait_lines(bus, 120)
    gw2.stop(signal.SIGTERM)
    phase3 = sender.sent[n_before_restart:]

    (path,) = logdir.iterdir()
    raw = path.read_bytes()
    assert raw.endswith(b"\n")
    recs = list(read_log(path))
    assert len(recs) == raw.count(b"\n")  # every line a whole record
    logged = [r.raw.decode() for r in recs]
    # phase 1 complete and in order, then a gap-free run of the stream up to the kill,
    # then everything sent to the restarted gateway
    assert logged[:len(phase1)] == phase1
    assert logged[-len(phase3):] == phase3
    middle = logged[len(phase1):len(logged) - len(phase3)]
    stream = sender.sent[len(phase1):n_before_restart]
    assert len(middle) > 0 and middle == stream[:len(middle)]
    # every fix the killed gateway published was logged first
    logged_set = set(logged)
    assert fixes_before_kill
    by_key = {}
    for s in sender.sent:
        from pyais import decode
        m = decode(s)
        by_key.setdefault((m.mmsi, round(m.lat, 5), round(m.lon, 5)), s)
    for f in fixes_before_kill:
        s = by_key[(f.mmsi, round(f.lat, 5), round(f.lon, 5))]
        assert s in logged_set


def test_replay_through_the_service(services, bus, tmp_path):
    """Record live, then replay the raw log fast: the same fixes come out."""
    clock = MissionClock(T0, 20.0)
    services.env["VALUN_CLOCK"] = clock.to_env()
    udp = free_port(socket.SOCK_DGRAM)
    live, replayed, lock = [], [], threading.Lock()
    gw = services.start("gateway", "--udp", f"127.0.0.1:{udp}", "--log-dir", str(tmp_path / "live"),
                        "--status-interval", "0.2")
    gw.wait_for("valun gateway ready")
    sub = bus.subscribe(KEYS.drifter_fix("*"), lambda k, m: live.append(m), DrifterFix)
    time.sleep(0.3)
    sender = Sender(udp, clock)
    sender.send(60, pace_s=0.02)
    sender.sock.sendto(b"garbage line\r\n", ("127.0.0.1", udp))
    assert wait_lines(bus, 61)
    gw.stop()
    sub.close()
    (path,) = (tmp_path / "live").iterdir()
    bus.subscribe(KEYS.drifter_fix("*"), lambda k, m: replayed.append(m), DrifterFix)
    time.sleep(0.3)
    rp = services.start("gateway", "--replay", str(path), "--fast", "--log-dir", str(tmp_path / "replay"),
                        "--instance", "replay")
    assert rp.p.wait(20) == 0  # a replay-only gateway ends with its file
    time.sleep(0.3)
    key = lambda f: (f.drifter_id, f.t_s, f.x_m, f.y_m)  # noqa: E731
    assert live and sorted(map(key, replayed)) == sorted(map(key, live))
    assert "rejected (malformed)" in rp.output()


def test_tcp_and_serial_sources_through_the_service(services, bus, tmp_path):
    """One gateway reading an AIS receiver over TCP (as its client) and a serial port."""
    import os

    clock = MissionClock(T0, 20.0)
    services.env["VALUN_CLOCK"] = clock.to_env()
    server = socket.socket()
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", 0))
    server.listen()
    master, slave = os.openpty()
    logdir = tmp_path / "nmea"
    gw = services.start("gateway", "--tcp", f"127.0.0.1:{server.getsockname()[1]}", "--serial",
                        f"{os.ttyname(slave)}:38400", "--log-dir", str(logdir), "--status-interval", "0.2")
    gw.wait_for("valun gateway ready")
    server.settimeout(10)
    conn, _ = server.accept()
    sender = Sender(0, clock)
    tcp_lines = [sender.line() for _ in range(12)]
    conn.sendall("".join(s + "\r\n" for s in tcp_lines).encode())
    time.sleep(0.5)  # the serial source opens the pty
    serial_lines = [sender.line() for _ in range(12)]
    os.write(master, "".join(s + "\r\n" for s in serial_lines).encode())
    assert wait_lines(bus, 24)
    (st,) = bus.get_latest(KEYS.status("gateway"), ServiceStatus)
    assert st.counters["accepted"] >= 12
    srcs = st.detail["sources"]
    assert any(k.startswith("tcp:") and v["lines"] == 12 for k, v in srcs.items())
    assert any(k.startswith("serial:") and v["lines"] == 12 for k, v in srcs.items())
    gw.stop()
    conn.close()
    server.close()
    os.close(master)
    os.close(slave)
    (path,) = logdir.iterdir()
    recs = list(read_log(path))
    assert sorted(r.raw.decode() for r in recs) == sorted(tcp_lines + serial_lines)
    assert {r.source.split(":")[0] for r in recs} == {"tcp", "serial"}

"""Hosts in network namespaces (tests/netns.py): a router, a publisher and a subscriber
on separate hosts; cutting the publisher's link stops delivery, restoring it resumes
with nothing lost; an outage past the Zenoh lease drops the session and the client
reconnects; a 30 % loss link still delivers every reliable message."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time

import pytest

import netns
from conftest import eventually

pytestmark = pytest.mark.integration

PROBE = "tests/deploy_probe.py"


def _skip_without_netns() -> None:
    reason = netns.unavailable()
    if reason:
        pytest.skip(f"network namespaces unavailable: {reason}")


def _received(proc: netns.HostProc) -> list[tuple[int, float]]:
    out = []
    for line in proc.output().splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == "recv":
            out.append((int(parts[1]), float(parts[2])))
    return out



def test_namespaces_are_removed_on_failure():
    _skip_without_netns()
    with pytest.raises(RuntimeError, match="boom"):
        with netns.Network(["a", "b"]) as net:
            names = [net.ns("a"), net.ns("b")]
            assert net.run("a", ["ip", "-o", "-4", "addr", "show", "eth0"]).stdout.count("10.203.1.1/24") == 1
            raise RuntimeError("boom")
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not any(n in listed for n in names)


def _udp_delivery(net: netns.Network, src: str, dst: str, log_dir, n: int = 1500) -> float:
    """Fraction of n UDP datagrams from src that reach dst (paced, large receive buffer)."""
    recv = net.popen(dst, [sys.executable, "-c", textwrap.dedent(f"""
        import socket
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        s.bind(("{net.addr(dst)}", 9999)); s.settimeout(1.0)
        print("ready", flush=True)
        k = 0
        try:
            while True:
                s.recv(64); k += 1
        except socket.timeout:
            pass
        print("count", k, flush=True)
    """)], log_dir / f"udp-{src}-{dst}-{time.monotonic_ns()}.log")
    recv.wait_for("ready", 20)
    net.run(src, [sys.executable, "-c", textwrap.dedent(f"""
        import socket, time
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for i in range({n}):
            s.sendto(b"x", ("{net.addr(dst)}", 9999))
            if i % 50 == 49:
                time.sleep(0.002)
    """)], check=True)
    recv.wait_for("count", 20)
    return int(recv.output().split("count")[1].split()[0]) / n


def _start_stream(net: netns.Network, tmp_path, lease_ms: int | None = None) -> tuple[netns.HostProc, netns.HostProc]:
    """Router on "land", a subscriber on "sub", a 20 Hz reliable publisher on "pub"."""
    if lease_ms is None:
        router = net.valun("land", ["router", "--listen", net.endpoint("land", 7447)], tmp_path / "router.log")
        env = {"VALUN_ZENOH_CONNECT": net.endpoint("land", 7447), "PYTHONUNBUFFERED": "1"}
    else:
        def conf(mode: str, where: str) -> str:
            path = tmp_path / f"{mode}.json5"
            path.write_text(json.dumps({"mode": mode, where: {"endpoints": [net.endpoint("land", 7447)]},
                                        "scouting": {"multicast": {"enabled": False}},
                                        "transport": {"link": {"tx": {"lease": lease_ms}}}}))
            return str(path)
        router = net.valun("land", ["router", "--config", conf("router", "listen")], tmp_path / "router.log")
        env = {"VALUN_ZENOH_CONFIG": conf("client", "connect"), "PYTHONUNBUFFERED": "1"}
    router.wait_for("valun router ready", 30)
    sub = net.popen("sub", [sys.executable, PROBE, "sub", "valun/t/probe"], tmp_path / "sub.log", env)
    sub.wait_for("probe ready", 30)
    pub = net.popen("pub", [sys.executable, PROBE, "pub", "valun/t/probe", "--period", "0.05"],
                    tmp_path / "pub.log", env)
    assert eventually(lambda: len(_received(sub)) >= 10, 30), sub.output()[-2000:]
    return pub, sub


def _assert_complete(pub: netns.HostProc, sub: netns.HostProc) -> None:
    pub.stop()
    time.sleep(0.5)
    seqs = [s for s, _ in _received(sub)]
    # reliable + BLOCK over TCP: nothing lost or reordered
    assert seqs == list(range(len(seqs))), "gaps or reordering in a reliable stream"
    assert len(seqs) > 60


def test_cutting_a_link_stops_delivery_and_restoring_resumes_it(tmp_path):
    _skip_without_netns()
    with netns.Network(["land", "pub", "sub"]) as net:
        pub, sub = _start_stream(net, tmp_path)
        net.cut("pub")
        t_cut = time.time()
        assert not net.link_up("pub")
        time.sleep(3.0)
        t_restore = time.time()
        net.restore("pub")
        assert net.link_up("pub")
        during = [r for r in _received(sub) if t_cut + 0.5 < r[1] < t_restore]
        assert during == [], f"delivered through a cut link: {during[:5]}"
        n_sent_in_cut = sum(1 for line in pub.output().splitlines()
                            if line.startswith("sent") and t_cut < float(line.split()[2]) < t_restore)
        assert n_sent_in_cut >= 20
        # delivery resumes, the messages published during the outage included
        assert eventually(lambda: any(r[1] > t_restore for r in _received(sub)), 15), "no delivery after restore"
        time.sleep(1.0)
        _assert_complete(pub, sub)


def test_an_outage_longer_than_the_lease_closes_the_session_and_the_client_reconnects(tmp_path):
    """What the mission fault tests build on: past the lease the session is dropped
    (data published meanwhile is lost for Zenoh: the agents' journals re-deliver it)
    and the client is back by itself soon after the link returns."""
    _skip_without_netns()
    with netns.Network(["land", "pub", "sub"]) as net:
        pub, sub = _start_stream(net, tmp_path, lease_ms=1500)
        with net.outage("pub"):
            time.sleep(4.0)
        t_restore = time.time()
        assert eventually(lambda: any(r[1] > t_restore for r in _received(sub)), 10), \
            f"the client did not reconnect:\n{pub.output()[-1500:]}"
        resumed = min(r[1] for r in _received(sub) if r[1] > t_restore) - t_restore
        assert resumed < 8.0
        seqs = [s for s, _ in _received(sub)]
        assert any(b > a + 1 for a, b in zip(seqs, seqs[1:])), "a session past its lease cannot keep its data"


def test_a_lossy_link_still_delivers_reliable_messages(tmp_path):
    _skip_without_netns()
    reason = netns.loss_unavailable()
    if reason:
        pytest.skip(f"link loss emulation unavailable: {reason}")
    with netns.Network(["land", "pub", "sub"]) as net:
        pub, sub = _start_stream(net, tmp_path)
        net.degrade("pub", loss_pct=30)
        delivered = _udp_delivery(net, "pub", "land", tmp_path)
        assert 0.6 < delivered < 0.8, f"30 % loss link delivered {delivered:.2f} of datagrams"
        n_before = len(_received(sub))
        # 10 more messages (20 per s are sent): TCP's retransmission backoff can stall a 30 %
        # loss link for a few seconds (a segment lost 4 times running: 0.2 + 0.4 + 0.8 + 1.6 s),
        # so wait for them rather than counting a fixed 3 s window (it flaked under load)
        assert eventually(lambda: len(_received(sub)) > n_before + 10, 15), "a lossy link must still deliver"
        net.clear("pub")
        assert _udp_delivery(net, "pub", "land", tmp_path) > 0.98
        _assert_complete(pub, sub)


def test_link_delay(tmp_path):
    _skip_without_netns()
    reason = netns.delay_unavailable()
    if reason:
        pytest.skip(f"link delay emulation unavailable: {reason}")
    with netns.Network(["a", "b"]) as net:
        code = textwrap.dedent(f"""
            import socket, time
            t = time.perf_counter()
            try:
                socket.create_connection(("{net.addr('b')}", 9), timeout=5).close()
            except ConnectionRefusedError:
                pass
            print(time.perf_counter() - t)
        """)
        base = float(net.run("a", [sys.executable, "-c", code], check=True).stdout)
        net.degrade("a", delay_ms=100)
        slow = float(net.run("a", [sys.executable, "-c", code], check=True).stdout)
        net.clear("a")
        # a refused connect is one round trip: 100 ms each way on a's link
        assert slow - base > 0.15

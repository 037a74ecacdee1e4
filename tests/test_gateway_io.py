"""Gateway adapters on real sockets, a real pseudo-terminal and real files: the raw log
(lossless, daily), UDP, TCP client with reconnect, serial (pyserial on a pty), replay at
original timing and fast."""
import os
import queue
import socket
import threading
import time

import numpy as np
import pytest

from conftest import free_port
from services.drifter_gateway.rawlog import LogRecord, RawLog, read_log
from services.drifter_gateway.sources import ReplaySource, SerialSource, TcpClientSource, UdpSource, split_lines
from shared.clock import MissionClock

T0 = 1749024600.0
LINE = "!AIVDM,1,1,,A,B>Nv;0@00P@KhP6KF;0L;wP40000,0*1E"


def collect(q, n, timeout_s=30.0):
    """The first ``n`` lines queued (returns as soon as they are there)."""
    got, t_end = [], time.time() + timeout_s
    while len(got) < n and time.time() < t_end:
        try:
            got.extend(q.get(timeout=0.1))
        except queue.Empty:
            pass
    return got


def test_rawlog_lossless_and_daily(tmp_path):
    log = RawLog(tmp_path)
    recs = [LogRecord(T0 + 1.25, 1000.5, "udp:1", LINE.encode()),
            LogRecord(T0 + 2, 1001.0, "udp:1", b"\x00\xff binary\tjunk\r"),
            LogRecord(T0 + 3, 1002.0, "udp:1", b"b64:looks encoded"),
            LogRecord(T0 + 86400, 1003.0, "tcp:x", b"$GPRMC,next day*00")]
    log.append(recs[:3])
    log.append(recs[3:])
    log.close()
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["nmea-20250604.log", "nmea-20250605.log"]
    back = list(read_log(tmp_path / files[0])) + list(read_log(tmp_path / files[1]))
    assert [r.raw for r in back] == [r.raw for r in recs]
    assert back[0].t_rx_s == pytest.approx(T0 + 1.25) and back[0].source == "udp:1"
    # a plain NMEA file replays too
    plain = tmp_path / "plain.nmea"
    plain.write_text(LINE + "\r\n" + LINE + "\n")
    assert [r.raw for r in read_log(plain)] == [LINE.encode()] * 2


def test_split_lines():
    assert split_lines(b"a\r\nb\n\r\nc") == [b"a", b"b", b"c"]


def sources_env():
    return queue.Queue(), MissionClock(T0, 1.0), threading.Event()


def test_udp_source():
    q, clock, stop = sources_env()
    port = free_port(socket.SOCK_DGRAM)
    src = UdpSource("127.0.0.1", port, q, clock, stop)
    src.start()
    t_sent = clock.now()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto((LINE + "\r\n" + LINE + "\r\n").encode(), ("127.0.0.1", port))
        s.sendto(b"!single", ("127.0.0.1", port))
    got = collect(q, 3)
    t_got = clock.now()
    stop.set()
    src.join(2)
    assert [g.raw for g in got] == [LINE.encode(), LINE.encode(), b"!single"]
    # stamped with the mission clock on arrival
    assert all(t_sent <= g.t_rx_s <= t_got for g in got), (t_sent, [g.t_rx_s for g in got], t_got)


def test_tcp_client_reconnects_and_frames_lines():
    q, clock, stop = sources_env()
    server = socket.socket()
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", 0))
    server.listen()
    port = server.getsockname()[1]
    src = TcpClientSource("127.0.0.1", port, q, clock, stop)
    src.start()
    conn, _ = server.accept()
    half = len(LINE) // 2
    conn.sendall(LINE[:half].encode())
    time.sleep(0.1)
    conn.sendall((LINE[half:] + "\r\n" + LINE + "\r\n!partial").encode())
    time.sleep(0.1)
    conn.close()  # the receiver goes away: the partial line still counts, then reconnect
    conn2, _ = server.accept()
    conn2.sendall((LINE + "\n").encode())
    got = collect(q, 4)
    stop.set()
    src.join(3)
    conn2.close()
    server.close()
    assert [g.raw for g in got] == [LINE.encode(), LINE.encode(), b"!partial", LINE.encode()]


def test_serial_source_on_a_pty():
    q, clock, stop = sources_env()
    master, slave = os.openpty()
    src = SerialSource(os.ttyname(slave), 38400, q, clock, stop)
    src.start()
    t_end = time.time() + 30.0
    while not src.connected and time.time() < t_end:   # opening the port flushes its input
        time.sleep(0.02)
    assert src.connected
    os.write(master, (LINE + "\r\n" + LINE[:10]).encode())
    time.sleep(0.05)
    os.write(master, (LINE[10:] + "\r\n").encode())
    got = collect(q, 2)
    stop.set()
    src.join(3)
    os.close(master)
    os.close(slave)
    assert [g.raw for g in got] == [LINE.encode(), LINE.encode()]


def _replay(path, fast, wait_s):
    q, clock, stop = sources_env()
    src = ReplaySource(path, fast, q, clock, stop)
    t = time.time()
    src.start()
    done = src.done.wait(wait_s)
    got = collect(q, 4)
    stop.set()
    src.join(5)
    return done, t, got


def test_replay_original_timing_and_fast(tmp_path):
    """Original timing: each line goes out no earlier than its logged wall offset from the
    first (0, 0.3, 0.6, 0.9 s), in order; fast: a log spanning 300 wall seconds replays at
    once. Lower bounds are exact (the replay waits at least that long), upper bounds are
    generous (a loaded machine only adds delay)."""
    originals = tmp_path / "original"
    log = RawLog(originals)
    log.append([LogRecord(T0 + 10 * k, 5000.0 + 0.3 * k, "udp:1", f"{LINE}{k}".encode()) for k in range(4)])
    log.close()
    slow = tmp_path / "slow"
    log = RawLog(slow)
    log.append([LogRecord(T0 + 10 * k, 5000.0 + 100.0 * k, "udp:1", f"{LINE}{k}".encode()) for k in range(4)])
    log.close()
    (original,), (long_log,) = originals.iterdir(), slow.iterdir()

    done, t_start, got = _replay(original, False, 60.0)
    assert done
    assert [g.raw for g in got] == [f"{LINE}{k}".encode() for k in range(4)]
    assert [g.t_rx_s for g in got] == [T0 + 10 * k for k in range(4)]  # the logged mission times
    assert all(g.replayed for g in got)
    sent = np.array([g.wall_s for g in got]) - t_start
    assert np.all(sent >= np.array([0.0, 0.3, 0.6, 0.9]) - 0.02), sent   # never ahead of the log
    assert np.all(np.diff(sent) >= 0)

    done, t_start, got = _replay(long_log, True, 60.0)   # honouring the timing would take 300 s
    assert done
    assert [g.raw for g in got] == [f"{LINE}{k}".encode() for k in range(4)]
    assert [g.t_rx_s for g in got] == [T0 + 10 * k for k in range(4)]
    assert all(g.replayed for g in got)

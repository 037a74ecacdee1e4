"""Where the gateway's NMEA comes from: UDP, a TCP AIS receiver (we are its client), a
serial port (pyserial), or a raw log replayed. Each source is a thread that timestamps
lines on arrival and hands batches (one datagram / read) to the service's queue; none
does any processing, so a slow consumer never makes a source miss data it can buffer.
"""
from __future__ import annotations

import logging
import math
import queue
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from shared.clock import MissionClock

from services.drifter_gateway.rawlog import read_log

log = logging.getLogger("valun.gateway.sources")


@dataclass(frozen=True)
class RawLine:
    source: str
    raw: bytes
    wall_s: float        # receive wall time
    t_rx_s: float        # receive mission time
    replayed: bool = False


def split_lines(data: bytes) -> list[bytes]:
    """NMEA lines of a datagram/chunk (CR/LF separated, empty lines dropped)."""
    return [ln for ln in data.replace(b"\r", b"\n").split(b"\n") if ln.strip()]


def parse_hostport(text: str, default_host: str = "0.0.0.0") -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return (host or default_host), int(port)


class Source(threading.Thread):
    """``on_receive`` (the raw log) runs on the source thread before a batch is queued:
    a line is on disk from the moment the process has read it, whatever happens later."""

    def __init__(self, name: str, out: "queue.Queue[list[RawLine]]", clock: MissionClock,
                 stop: threading.Event, on_receive: Callable[[list[RawLine]], None] | None = None) -> None:
        super().__init__(name=f"src:{name}", daemon=True)
        self.source_name, self.out, self.clock, self.stop_event = name, out, clock, stop
        self.on_receive = on_receive
        self.lines = 0
        self.errors = 0
        self.connected = False
        self._last_err_log = 0.0

    def emit(self, lines: list[bytes]) -> None:
        if not lines:
            return
        wall, t = time.time(), self.clock.now()
        batch = [RawLine(self.source_name, ln, wall, t) for ln in lines]
        if self.on_receive is not None:
            self.on_receive(batch)
        self.out.put(batch)
        self.lines += len(lines)

    def log_error(self, msg: str, *args) -> None:
        self.errors += 1
        now = time.monotonic()
        if now - self._last_err_log > 10.0:
            self._last_err_log = now
            log.warning(msg, *args)


class UdpSource(Source):
    def __init__(self, host: str, port: int, *args) -> None:
        super().__init__(f"udp:{port}", *args)
        # no SO_REUSEADDR: on Linux it would let a second gateway share the port and
        # silently take the datagrams; UDP has no TIME_WAIT to wait out
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        except OSError:
            pass
        self.sock.bind((host, port))  # bind now: the service is ready only once bound
        self.sock.settimeout(0.2)
        self.connected = True

    def run(self) -> None:
        while not self.stop_event.is_set():
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            except OSError as exc:
                if self.stop_event.is_set():
                    break
                self.log_error("UDP receive failed: %s", exc)
                time.sleep(0.1)
                continue
            self.emit(split_lines(data))
        self.sock.close()


class _StreamSource(Source):
    """Line framing for byte streams; a partial line at a disconnect is still a line."""

    def __init__(self, *args) -> None:
        super().__init__(*args)
        self._buf = b""

    def feed(self, data: bytes) -> None:
        self._buf += data
        if b"\n" not in self._buf and b"\r" not in self._buf:
            if len(self._buf) > 65536:  # a stream with no line ends: cut it, it is junk
                self.emit([self._buf])
                self._buf = b""
            return
        cut = max(self._buf.rfind(b"\n"), self._buf.rfind(b"\r"))
        done, self._buf = self._buf[:cut + 1], self._buf[cut + 1:]
        self.emit(split_lines(done))

    def flush_partial(self) -> None:
        if self._buf.strip():
            self.emit([self._buf.strip()])
        self._buf = b""


class TcpClientSource(_StreamSource):
    """Client of an AIS receiver's TCP NMEA server; reconnects with backoff."""

    def __init__(self, host: str, port: int, *args) -> None:
        super().__init__(f"tcp:{host}:{port}", *args)
        self.host, self.port = host, port

    def run(self) -> None:
        backoff = 0.2
        while not self.stop_event.is_set():
            try:
                sock = socket.create_connection((self.host, self.port), timeout=2.0)
            except OSError as exc:
                self.log_error("cannot connect to AIS receiver %s:%d: %s", self.host, self.port, exc)
                self.stop_event.wait(backoff)
                backoff = min(backoff * 2, 5.0)
                continue
            log.info("connected to AIS receiver %s:%d", self.host, self.port)
            self.connected, backoff = True, 0.2
            sock.settimeout(0.2)
            try:
                while not self.stop_event.is_set():
                    try:
                        data = sock.recv(65536)
                    except socket.timeout:
                        continue
                    if not data:
                        break
                    self.feed(data)
            except OSError as exc:
                self.log_error("AIS receiver connection lost: %s", exc)
            finally:
                self.flush_partial()
                self.connected = False
                sock.close()


class SerialSource(_StreamSource):
    """NMEA from a serial device (AIS receivers: 38400 baud 8N1)."""

    def __init__(self, device: str, baud: int, *args) -> None:
        super().__init__(f"serial:{device}", *args)
        self.device, self.baud = device, baud

    def run(self) -> None:
        import serial  # pyserial: only needed with --serial

        while not self.stop_event.is_set():
            try:
                port = serial.Serial(self.device, self.baud, timeout=0.2)
            except (serial.SerialException, OSError) as exc:
                self.log_error("cannot open serial %s: %s", self.device, exc)
                self.stop_event.wait(1.0)
                continue
            self.connected = True
            try:
                while not self.stop_event.is_set():
                    data = port.read(max(1, port.in_waiting or 1))
                    if data:
                        self.feed(data)
            except (serial.SerialException, OSError) as exc:
                self.log_error("serial %s failed: %s", self.device, exc)
            finally:
                self.flush_partial()
                self.connected = False
                port.close()


class ReplaySource(Source):
    """Replay a raw log (or a plain NMEA file) at its original wall timing or as fast as
    possible. Lines keep their logged receive mission time (so validation reproduces the
    original run); lines without one get the clock's time. ``done`` is set at the end."""

    def __init__(self, path: str | Path, fast: bool, *args) -> None:
        super().__init__(f"replay:{Path(path).name}", *args)
        self.path, self.fast = Path(path), fast
        self.done = threading.Event()

    def run(self) -> None:
        start = time.time()
        first_wall = None
        try:
            for rec in read_log(self.path):
                if self.stop_event.is_set():
                    break
                if not self.fast and math.isfinite(rec.wall_s):
                    if first_wall is None:
                        first_wall = rec.wall_s
                    wait = (rec.wall_s - first_wall) - (time.time() - start)
                    if wait > 0 and self.stop_event.wait(wait):
                        break
                t = rec.t_rx_s if math.isfinite(rec.t_rx_s) else self.clock.now()
                self.out.put([RawLine(self.source_name, rec.raw, time.time(), t, replayed=True)])
                self.lines += 1
        except OSError as exc:
            log.error("replay of %s failed: %s", self.path, exc)
            self.errors += 1
        finally:
            self.done.set()

"""MAVLink 2 link helpers shared by the UAV agent (services.uav_agent) and the vehicle
simulator (simulators.uav): open a connection from a URL (with message signing), record
a .tlog, and pace periodic messages in mission time (``Rate``). Importing this module
puts pymavlink on MAVLink 2.

URL forms: ``udpin:HOST:PORT`` (listen; the agent's side), ``udpout:HOST:PORT`` (send;
the vehicle's side), ``udp:HOST:PORT`` (= udpin), ``tcp:HOST:PORT`` (connect),
``tcpin:HOST:PORT`` (listen), ``serial:DEVICE[:BAUD]`` or a device path (``/dev/ttyUSB0``,
``COM3``) with ``baud``.
"""
from __future__ import annotations

import os
import struct
import threading
from pathlib import Path
from typing import Any, BinaryIO

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink picks its protocol version

from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    # something imported pymavlink before MAVLINK20 was set: switch it to MAVLink 2
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect(mavutil.current_dialect or "ardupilotmega")

mavlink = mavutil.mavlink


def parse_signing_key(hex_key: str) -> bytes:
    """A MAVLink 2 signing secret: 64 hex digits (32 bytes). ValueError otherwise."""
    try:
        key = bytes.fromhex(hex_key.strip())
    except ValueError:
        raise ValueError("signing key must be hexadecimal") from None
    if len(key) != 32:
        raise ValueError(f"signing key must be 32 bytes (64 hex digits), got {len(key)} bytes")
    return key


def open_mavlink(url: str, source_system: int, source_component: int, signing_key: bytes | None = None,
                 baud: int = 57600, link_id: int = 0) -> Any:
    """Open a pymavlink connection; with ``signing_key``, outgoing packets are signed and
    incoming unsigned or wrongly signed packets are rejected (they come out as BAD_DATA)."""
    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
        raise RuntimeError("pymavlink is set to MAVLink 1: MAVLink 2 is required (set MAVLINK20=1)")
    device = url
    if url.startswith("serial:"):
        parts = url[len("serial:"):].rsplit(":", 1)
        device = parts[0]
        if len(parts) == 2 and parts[1].isdigit():
            baud = int(parts[1])
    elif url.startswith("udp:"):
        device = "udpin:" + url[len("udp:"):]
    conn = mavutil.mavlink_connection(device, baud=baud, source_system=source_system,
                                      source_component=source_component, autoreconnect=True)
    if signing_key is not None:
        conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=None, link_id=link_id)
    return conn


class TlogWriter:
    """A telemetry log as Mission Planner / QGroundControl / pymavlink read it: for each
    packet an 8-byte big-endian timestamp (microseconds since the Unix epoch; here the
    mission clock's UTC time) followed by the raw MAVLink packet."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: BinaryIO = open(self.path, "ab")
        self._lock = threading.Lock()
        self.packets = 0

    def write(self, t_s: float, packet: bytes | bytearray) -> None:
        with self._lock:
            if self._f.closed:
                return
            self._f.write(struct.pack(">Q", int(t_s * 1e6)) + bytes(packet))
            self.packets += 1

    def flush(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.flush()

    def close(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.close()


class Rate:
    """Schedule for a periodic action at ``hz`` in mission time, but never more often
    than ``max_wall_hz`` in wall time (accelerated clocks would otherwise flood)."""

    def __init__(self, hz: float, max_wall_hz: float = 50.0) -> None:
        self.hz, self.max_wall_hz = float(hz), float(max_wall_hz)
        self.next_s: float | None = None

    def period_s(self, scale: float) -> float:
        p = 1.0 / self.hz if self.hz > 0 else float("inf")
        return max(p, scale / self.max_wall_hz) if scale > 0 else p

    def due(self, now_s: float, scale: float) -> bool:
        if self.hz <= 0:
            return False
        if self.next_s is None or now_s >= self.next_s:
            period = self.period_s(scale)
            nxt = (self.next_s if self.next_s is not None else now_s) + period
            self.next_s = nxt if nxt > now_s else now_s + period
            return True
        return False

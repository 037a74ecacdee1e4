"""Helpers for the UAV tests (tests/test_uav_*.py): a shared mission clock, a sim-uav +
uav-agent pair on a free UDP port, and an in-test GCS on the bus."""
from __future__ import annotations

import json
import socket
import threading
import time
from dataclasses import asdict

from conftest import free_port
from shared.bus import Bus
from shared.keys import Keys
from shared.messages import ClockState, ImageCapture, UavCommand, UavTelemetry

MISSION_T0 = 1_749_032_400.0   # 2025-06-04 10:20 UTC


def clock_env(scale: float) -> str:
    return json.dumps(asdict(ClockState(time.time(), MISSION_T0, float(scale))))


def mission_now(env: str) -> float:
    st = ClockState(**json.loads(env))
    return st.t0_mission_s + st.scale * (time.time() - st.t0_wall_s)


def udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


def start_pair(services, tmp_path, scale: float, uav_id: int = 1, sim_args=(), agent_args=()):
    port = udp_port()
    clock = clock_env(scale)
    env = {"VALUN_CLOCK": clock}
    agent = services.start("uav-agent", "--id", str(uav_id), "--mavlink", f"udpin:127.0.0.1:{port}",
                           "--state-dir", str(tmp_path / "state"), *agent_args, env=env)
    sim = services.start("sim-uav", "--id", str(uav_id), "--mavlink", f"udpout:127.0.0.1:{port}",
                         "--image-dir", str(tmp_path / "images"), "--render-w-px", "160", *sim_args, env=env)
    agent.wait_for("valun uav-agent ready", 30)
    sim.wait_for("valun sim-uav ready", 30)
    return sim, agent, clock


class Gcs:
    """A stand-in GCS: liveliness token, telemetry/capture collection, commands."""

    def __init__(self, endpoint: str, uav_id: int = 1, name: str = "test") -> None:
        self.keys = Keys("valun_bay")
        self.uav_id = uav_id
        self.bus = Bus(mode="client", connect=[endpoint])
        self.telemetry: list[UavTelemetry] = []
        self.captures: list[ImageCapture] = []
        self.lock = threading.Lock()
        self.bus.subscribe(self.keys.uav_telemetry(uav_id), self._on_tel, expect=UavTelemetry)
        self.bus.subscribe(self.keys.uav_capture(uav_id), self._on_cap, expect=ImageCapture)
        time.sleep(0.2)   # subscriptions reach the router before the agent sees us alive
        self.bus.alive(self.keys.alive("gcs", name))
        self.seq = 0

    def _on_tel(self, _k, m):
        with self.lock:
            self.telemetry.append(m)

    def _on_cap(self, _k, m):
        with self.lock:
            self.captures.append(m)

    def last(self) -> UavTelemetry | None:
        with self.lock:
            return self.telemetry[-1] if self.telemetry else None

    def live_telemetry(self) -> list[UavTelemetry]:
        with self.lock:
            return [t for t in self.telemetry if not t.late]

    def command(self, t_s: float, action: str = "search", course_deg: float = 0.0, speed_mps: float = 8.0,
                altitude_m: float = 75.0) -> None:
        self.seq += 1
        self.bus.publish(self.keys.uav_command(self.uav_id),
                         UavCommand(self.uav_id, t_s, self.seq, action, course_deg, speed_mps, altitude_m))

    def wait(self, pred, timeout_s: float, what: str):
        t_end = time.time() + timeout_s
        while time.time() < t_end:
            t = self.last()
            if t is not None and pred(t):
                return t
            time.sleep(0.02)
        raise AssertionError(f"timed out waiting for {what}; last telemetry {self.last()}")

    def close(self) -> None:
        self.bus.close()


class CommandStream:
    """Sends a course/speed command every 3 mission seconds from a thread."""

    def __init__(self, gcs: Gcs, env: str, period_s: float = 3.0) -> None:
        self.gcs, self.env, self.period_s = gcs, env, period_s
        self.course, self.speed, self.action = 0.0, 8.0, "search"
        self._stop = threading.Event()
        st = json.loads(env)
        self.scale = st["scale"]
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                self.gcs.command(mission_now(self.env), self.action, self.course, self.speed)
            except Exception:
                pass
            self._stop.wait(self.period_s / self.scale)

    def stop(self):
        self._stop.set()
        self._t.join(2)


def angle_diff(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def dist_m(lat1, lon1, lat2, lon2) -> float:
    from shared.geo import haversine_m
    return float(haversine_m(lat1, lon1, lat2, lon2))




def launch(gcs: Gcs, env: str, timeout_s: float = 30.0) -> UavTelemetry:
    """Order the search (the agent launches on the GCS's order only) and wait for the
    take-off to 75 m; the launch command stream stops once the UAV is up."""
    stream = CommandStream(gcs, env)
    try:
        return gcs.wait(lambda t: t.state in ("MISSION", "GCS_LOST") and t.alt_m > 73, timeout_s, "take-off to 75 m")
    finally:
        stream.stop()

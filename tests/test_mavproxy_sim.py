"""MAVProxy, ArduPilot's console ground station, flies ``valun sim-uav`` by its own console
commands (typed on its stdin, as an operator would): parameters (``param fetch``,
``param show``, ``param set``), mode changes, arm, take-off, ``guided LAT LON ALT`` (as
MAV_CMD_DO_REPOSITION in COMMAND_INT, and as MISSION_ITEM_INT current = 2), ``wp load``
of a QGC WPL 110 mission, ``wp list`` (download) and AUTO with the camera, RTL, then
``wp set`` (both ways) and ``wp clear``. The vehicle is watched
through MAVProxy's own output port (a passive pymavlink listener that sends nothing)."""
from __future__ import annotations

import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")

import shared.mavlink  # noqa: E402,F401  (puts pymavlink on MAVLink 2)
from pymavlink import mavutil  # noqa: E402

from conftest import Proc  # noqa: E402
from services.uav_agent import mission_files as mf  # noqa: E402
from shared.scenario import load_scenario  # noqa: E402
from uav_support import clock_env, dist_m, udp_port  # noqa: E402

MAVPROXY = Path(sys.executable).parent / "mavproxy.py"
pytestmark = [pytest.mark.integration, pytest.mark.heavy, pytest.mark.timeout(300),
              pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed (pyproject `test` extra)")]

SCALE = 5.0


class MavProxy:
    """mavproxy.py in a subprocess: commands on its stdin, its console lines collected."""

    def __init__(self, master: str, out: str, cwd: Path) -> None:
        env = dict(os.environ, MAVLINK20="1", PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen([sys.executable, str(MAVPROXY), f"--master={master}", f"--out={out}",
                                   "--no-state", "--default-modules=link,mode,param,wp,cmdlong,arm,misc"],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                  cwd=cwd, env=env, bufsize=1)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))

    def send(self, cmd: str) -> None:
        self.p.stdin.write(cmd + "\n")
        self.p.stdin.flush()

    def wait_line(self, text: str, timeout_s: float, start: int = 0) -> str:
        t_end = time.time() + timeout_s
        while time.time() < t_end:
            for ln in self.lines[start:]:
                if text in ln:
                    return ln
            time.sleep(0.05)
        raise AssertionError(f"MAVProxy never printed {text!r}; last lines:\n" + "\n".join(self.lines[-30:]))

    def close(self) -> None:
        try:
            self.send("exit")
            self.p.wait(5)
        except Exception:
            self.p.kill()
            self.p.wait(5)


class Watcher:
    """Reads the vehicle's stream that MAVProxy forwards (sends nothing itself)."""

    def __init__(self, port: int) -> None:
        self.m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=254)
        self.last: dict[str, object] = {}
        self.reached: list[int] = []
        self.images = 0
        self.q: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.m.recv_match(blocking=True, timeout=0.2)
            if msg is None or msg.get_srcSystem() != 1:
                continue
            t = msg.get_type()
            self.last[t] = msg
            if t == "MISSION_ITEM_REACHED":
                self.reached.append(int(msg.seq))
            elif t == "CAMERA_IMAGE_CAPTURED":
                self.images += 1

    def wait(self, pred, timeout_s: float, what: str):
        t_end = time.time() + timeout_s
        while time.time() < t_end:
            try:
                if pred(self):
                    return
            except (KeyError, AttributeError):
                pass
            time.sleep(0.05)
        raise AssertionError(f"timed out waiting for {what}; last heartbeat {self.last.get('HEARTBEAT')}, "
                             f"position {self.last.get('GLOBAL_POSITION_INT')}")

    def mode(self) -> int:
        return int(self.last["HEARTBEAT"].custom_mode)

    def armed(self) -> bool:
        return bool(self.last["HEARTBEAT"].base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def pos(self) -> tuple[float, float, float]:
        g = self.last["GLOBAL_POSITION_INT"]
        return g.lat / 1e7, g.lon / 1e7, g.relative_alt / 1000.0

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.m.close()


def test_mavproxy_flies_the_simulator(tmp_path):
    sc = load_scenario()
    frame = sc.frame
    home = sc.uav(1).launch
    hx, hy = frame.to_enu(home.lat, home.lon)
    port, out_port = udp_port(), udp_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("VALUN_ZENOH")}
    env.update(PYTHONUNBUFFERED="1", MAVLINK20="1", VALUN_CLOCK=clock_env(SCALE))
    sim = Proc(["sim-uav", "--id", "1", "--mavlink", f"udpout:127.0.0.1:{port}", "--image-dir", str(tmp_path / "img"),
                "--render-w-px", "160"], env, tmp_path / "sim.log")
    sim.wait_for("valun sim-uav ready", 30)
    watch = Watcher(out_port)
    mp = MavProxy(f"udpin:127.0.0.1:{port}", f"udpout:127.0.0.1:{out_port}", tmp_path)
    try:
        mp.wait_line("online system 1", 60)
        watch.wait(lambda w: "HEARTBEAT" in w.last, 20, "the vehicle through MAVProxy's output")
        # parameters: the ArduCopter subset, fetched, read and set in their units
        n0 = len(mp.lines)
        mp.send("param fetch")
        mp.wait_line("Received", 30, n0)
        n0 = len(mp.lines)
        mp.send("param show FS_GCS_ENABLE")
        assert mp.wait_line("FS_GCS_ENABLE", 10, n0).split()[-1] in ("0", "0.0")
        mp.send("param set RTL_ALT 4000")
        mp.send("param set WPNAV_SPEED 700")
        sim.wait_for("param WPNAV_SPEED = 700", 20)
        n0 = len(mp.lines)
        mp.send("param show RTL_ALT")
        assert float(mp.wait_line("RTL_ALT", 10, n0).split()[-1]) == 4000.0
        # GUIDED, arm, take off
        mp.send("mode guided")
        watch.wait(lambda w: w.mode() == 4, 20, "GUIDED")
        mp.send("arm throttle")
        watch.wait(lambda w: w.armed(), 20, "armed")
        mp.send("takeoff 30")
        watch.wait(lambda w: w.pos()[2] > 29.0, 40, "take-off to 30 m")
        # guided LAT LON ALT: DO_REPOSITION (COMMAND_INT) ...
        lat1, lon1 = frame.to_latlon(hx, hy + 150.0)
        mp.send(f"guided {lat1:.7f} {lon1:.7f} 30")
        watch.wait(lambda w: dist_m(*w.pos()[:2], lat1, lon1) < 3.0, 60, "guided go-to by DO_REPOSITION")
        # ... and MISSION_ITEM_INT with current = 2
        mp.send("set guided_use_reposition 0")
        lat2, lon2 = frame.to_latlon(hx + 150.0, hy + 150.0)
        mp.send(f"guided {lat2:.7f} {lon2:.7f} 35")
        watch.wait(lambda w: dist_m(*w.pos()[:2], lat2, lon2) < 3.0 and abs(w.pos()[2] - 35.0) < 1.0, 60,
                   "guided go-to by MISSION_ITEM_INT current 2")
        assert "Got MISSION_ACK: TYPE_MISSION: ACCEPTED" in "\n".join(mp.lines)
        # wp load of a mission file and AUTO, with the camera
        pts = [frame.to_latlon(hx + 300.0, hy + 150.0), frame.to_latlon(hx + 300.0, hy + 300.0)]
        items = [mf.takeoff(35.0), mf.camera_interval(2.0), mf.waypoint(*pts[0], 35.0), mf.change_speed(4.0),
                 mf.waypoint(*pts[1], 35.0), mf.camera_stop()]
        wp = tmp_path / "mission.waypoints"
        wp.write_text(mf.to_qgc_wpl(home.lat, home.lon, 0.0, items))
        n0 = len(mp.lines)
        mp.send(f"wp load {wp}")
        mp.wait_line("Sent all 7 waypoints", 30, n0)
        mp.wait_line("MISSION_ACK: TYPE_MISSION: ACCEPTED", 20, n0)
        n0 = len(mp.lines)
        mp.send("wp list")
        mp.wait_line("2001 2 ", 20, n0)       # the download lists the mission back, to its last item
        listed = [ln for ln in mp.lines[n0:] if ln.startswith("16 3 ")]
        assert len(listed) == 2 and abs(float(listed[1].split()[2]) - pts[1][0]) < 1e-6
        images0 = watch.images
        mp.send("mode auto")
        watch.wait(lambda w: w.mode() == 3, 20, "AUTO")
        watch.wait(lambda w: 5 in w.reached, 120, "the mission's last waypoint")
        assert [s for s in watch.reached if s in (1, 3, 5)] == [1, 3, 5]
        assert dist_m(*watch.pos()[:2], *pts[1]) < 5.0
        assert watch.images - images0 >= 5
        # RTL: home at RTL_ALT (40 m: set above), land, disarm
        mp.send("rtl")
        watch.wait(lambda w: w.mode() == 6, 20, "RTL")
        watch.wait(lambda w: w.pos()[2] > 39.0, 60, "the climb to RTL_ALT")
        watch.wait(lambda w: not w.armed(), 120, "landed and disarmed")
        assert dist_m(*watch.pos()[:2], home.lat, home.lon) < 5.0
        # the current item, by DO_SET_MISSION_CURRENT and by MISSION_SET_CURRENT; clear
        mp.send("wp set 2")
        watch.wait(lambda w: w.last["MISSION_CURRENT"].seq == 2, 20, "MISSION_CURRENT 2")
        mp.send("set wp_use_waypoint_set_current 1")
        mp.send("wp set 4")
        watch.wait(lambda w: w.last["MISSION_CURRENT"].seq == 4, 20, "MISSION_CURRENT 4")
        n0 = len(mp.lines)
        mp.send("wp clear")
        mp.wait_line("MISSION_ACK: TYPE_MISSION: ACCEPTED", 20, n0)
        n0 = len(mp.lines)
        mp.send("wp list")
        mp.wait_line("Requesting 1 waypoints", 20, n0)      # home only
    finally:
        mp.close()
        watch.close()
        sim.stop()
    log = sim.log_path.read_text()
    assert "mission of 7 items received" in log and "reposition to" in log and "guided go-to" in log
    assert "FAILSAFE" not in log

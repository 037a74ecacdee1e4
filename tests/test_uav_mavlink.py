"""The vehicle simulator as a plain MAVLink 2 vehicle (no Zenoh): signed links accept
only the right key, and a user's own pymavlink script flies it by the documented
commands (simulators/uav/README.md)."""
from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")

import shared.mavlink  # noqa: E402,F401  (puts pymavlink on MAVLink 2)
from pymavlink import mavutil  # noqa: E402

from conftest import REPO, Proc  # noqa: E402
from uav_support import clock_env, udp_port  # noqa: E402

pytestmark = pytest.mark.integration


def _sim(tmp_path, port: int, scale: float, *args: str) -> Proc:
    env = {k: v for k, v in os.environ.items() if not k.startswith("VALUN_ZENOH")}
    env.update(PYTHONUNBUFFERED="1", MAVLINK20="1", VALUN_CLOCK=clock_env(scale))
    p = Proc(["sim-uav", "--id", "1", "--mavlink", f"udpout:127.0.0.1:{port}", "--image-dir", str(tmp_path / "img"),
              "--render-w-px", "160", *args], env, tmp_path / f"sim-{port}.log")
    p.wait_for("valun sim-uav ready", 30)
    return p


def _client(port: int, key: bytes | None):
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    if key is not None:
        m.setup_signing(key, sign_outgoing=True)
    return m


def _arm_attempt(m, wait_s: float = 1.5, send: bool = True) -> tuple[int, int, bool | None]:
    """Send GUIDED + ARM for a while; returns (valid heartbeats, bad packets, last armed
    state seen)."""
    hb = bad = 0
    armed = None
    t_end = time.time() + wait_s
    last_cmd = 0.0
    while time.time() < t_end:
        if send and time.time() - last_cmd > 0.3:
            last_cmd = time.time()
            m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            m.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
            m.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        msg = m.recv_msg()
        if msg is None:
            time.sleep(0.01)
            continue
        if msg.get_type() == "BAD_DATA":
            bad += 1
        elif msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 1:
            hb += 1
            armed = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    return hb, bad, armed


def test_signed_link_accepts_only_the_right_key(tmp_path):
    key = bytes(range(32))
    port = udp_port()
    sim = _sim(tmp_path, port, 1.0, "--signing-key", key.hex())
    try:
        # unsigned: signing authenticates, it does not hide, so this client can read the
        # vehicle; but its commands are refused
        m = _client(port, None)
        hb, _, armed = _arm_attempt(m)
        m.close()
        assert hb > 0 and armed is False
        # a wrong key: it cannot even read the vehicle (bad signatures) and cannot arm it
        m = _client(port, bytes(32 * [7]))
        hb, bad, _ = _arm_attempt(m)
        m.close()
        assert hb == 0 and bad > 0, (hb, bad)
        m = _client(port, key)
        hb, bad, armed = _arm_attempt(m, 1.5, send=False)
        assert hb > 0 and bad == 0 and armed is False   # still disarmed after the wrong keys
        hb, bad, armed = _arm_attempt(m)
        m.close()
        assert hb > 0 and armed is True
    finally:
        sim.stop()
    out = sim.log_path.read_text()
    assert "rejected packet" in out and "arm: armed" in out
    assert out.count("arm: armed") == 1          # nothing from the wrong keys got through


def test_user_pymavlink_script_flies_the_simulator(tmp_path):
    """simulators/uav/examples/fly_box.py, run as a user would run it."""
    port = udp_port()
    sim = _sim(tmp_path, port, 8.0)
    try:
        r = subprocess.run([sys.executable, str(REPO / "simulators/uav/examples/fly_box.py"), "--connect",
                            f"udpin:127.0.0.1:{port}", "--alt", "20", "--leg-s", "3",
                            "--heartbeat-hz", "4"],
                           capture_output=True, text=True, timeout=90, env=dict(os.environ, MAVLINK20="1"))
    finally:
        sim.stop()
    out = r.stdout
    assert r.returncode == 0, out + r.stderr + sim.log_path.read_text()
    assert "heartbeat from system 1 type 2 autopilot 3" in out
    assert "armed" in out and "at 19" in out or "at 20" in out
    leg = next(line for line in out.splitlines() if line.startswith("leg flown"))
    assert "ground speed 6.0 m/s heading 45 deg" in leg
    images = int(next(line for line in out.splitlines() if line.startswith("images")).split()[1])
    assert images >= 6                           # 3 s wall x 8 = 24 mission s at one per 2 s
    assert "reached position target" in out and "landed and disarmed in mode 6" in out
    assert len(list((tmp_path / "img").glob("*.jpg"))) >= images


# heavy since 21 Dec (CI time): a user's pymavlink script stays covered by test_user_pymavlink_script_flies_the_simulator
@pytest.mark.heavy
def test_script_without_heartbeat_is_not_sent_home(tmp_path):
    """simulators/uav/examples/stream_velocity.py sends no HEARTBEAT (as most published
    pymavlink examples): with FS_GCS_ENABLE = 1 the vehicle still never heard a GCS, so,
    as ArduCopter, it has no GCS failsafe and flies the setpoints for 40 mission s (8 x
    the FS_GCS_TIMEOUT of 5 s)."""
    port = udp_port()
    sim = _sim(tmp_path, port, 4.0, "--param", "FS_GCS_ENABLE=1", "--failsafe-link-s", "5")
    try:
        r = subprocess.run([sys.executable, str(REPO / "simulators/uav/examples/stream_velocity.py"), "--connect",
                            f"udpin:127.0.0.1:{port}", "--alt", "15", "--vn", "4", "--stream-s", "10"],
                           capture_output=True, text=True, timeout=120, env=dict(os.environ, MAVLINK20="1"))
    finally:
        sim.stop()
    out = r.stdout
    assert r.returncode == 0, out + r.stderr + sim.log_path.read_text()
    assert "armed" in out and "at 1" in out
    last = next(line for line in out.splitlines() if line.startswith("mode "))
    assert last.startswith("mode GUIDED custom_mode 4"), last
    assert 3.5 < float(last.split()[-2]) < 4.5, last
    assert "FAILSAFE" not in sim.log_path.read_text()

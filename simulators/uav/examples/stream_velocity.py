"""A minimal pymavlink script as most published examples are written: it sends no
HEARTBEAT of its own. It sets GUIDED, arms, takes off and streams velocity setpoints
(SET_POSITION_TARGET_LOCAL_NED, 5 Hz) for a while, then prints the vehicle's mode.

ArduCopter (and ``valun sim-uav``) do not send such a script home: the GCS failsafe is
off unless FS_GCS_ENABLE is set, and even then it only counts a ground station that it
has heard a heartbeat from (SYSID_MYGCS).

    python simulators/uav/examples/stream_velocity.py --connect udpin:127.0.0.1:14560
"""
from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

GUIDED = 4
VELOCITY_ONLY = 0b0000_1101_1100_0111   # use vx, vy, vz; ignore position, acceleration, yaw, yaw rate


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--connect", default="udpin:127.0.0.1:14560")
    ap.add_argument("--alt", type=float, default=20.0)
    ap.add_argument("--vn", type=float, default=4.0, help="north velocity, m/s")
    ap.add_argument("--stream-s", type=float, default=10.0, help="wall seconds of velocity setpoints")
    args = ap.parse_args()
    m = mavutil.mavlink_connection(args.connect, source_system=255, source_component=190)
    hb = m.wait_heartbeat(timeout=30)
    if hb is None:
        print("no heartbeat")
        return 1
    sysid, comp = m.target_system, m.target_component
    m.mav.set_mode_send(sysid, mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
    m.mav.command_long_send(sysid, comp, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    m.motors_armed_wait()
    print("armed")
    m.mav.command_long_send(sysid, comp, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, args.alt)
    while True:
        pos = m.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=10)
        if pos is None:
            print("no position")
            return 1
        if pos.relative_alt / 1000.0 > args.alt - 1.0:
            break
    print(f"at {pos.relative_alt / 1000.0:.0f} m")
    t_end = time.time() + args.stream_s
    hb, speed = None, float("nan")
    while time.time() < t_end:
        m.mav.set_position_target_local_ned_send(0, sysid, comp, mavutil.mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY,
                                                 0, 0, 0, args.vn, 0, 0, 0, 0, 0, 0, 0)
        t_next = time.time() + 0.2
        while time.time() < t_next:     # read what the vehicle says while the setpoints stream
            msg = m.recv_match(type=["HEARTBEAT", "VFR_HUD"], blocking=True, timeout=max(0.0, t_next - time.time()))
            if msg is not None and msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == sysid:
                hb = msg
            elif msg is not None and msg.get_type() == "VFR_HUD":
                speed = msg.groundspeed
    if hb is None:
        print("no heartbeat while streaming")
        return 1
    print(f"mode {mavutil.mode_string_v10(hb)} custom_mode {hb.custom_mode} groundspeed {speed:.1f} m/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

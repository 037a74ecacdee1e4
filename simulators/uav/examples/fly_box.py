#!/usr/bin/env python3
"""Fly the Valun vehicle simulator (or an ArduCopter) with plain pymavlink, the way a
user's own script would: wait for the heartbeat, GUIDED, arm, take off, fly a leg by
velocity+yaw targets, photograph it, fly to a position, return to launch, wait for the
landing. Prints one line per step.

    MAVLINK20=1 python simulators/uav/examples/fly_box.py --connect udpin:127.0.0.1:14560

Times are wall-clock seconds; with an accelerated simulator (VALUN_CLOCK scale > 1) the
vehicle flies faster than the script's clock, which is fine as long as targets are
streamed more often than every 3 s of the vehicle's time.
"""
import argparse
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

GUIDED, RTL = 4, 6
_last_heartbeat = 0.0
HEARTBEAT_PERIOD_S = 1.0


def keepalive(m):
    """A GCS heartbeat once a second: the vehicle's link-loss failsafe watches for it."""
    global _last_heartbeat
    if time.time() - _last_heartbeat >= HEARTBEAT_PERIOD_S:
        _last_heartbeat = time.time()
        m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)


def recv(m, kind, timeout=5.0):
    """The next message of a type (None after ``timeout``), keeping the link alive."""
    t_end = time.time() + timeout
    while time.time() < t_end:
        keepalive(m)
        msg = m.recv_match(type=kind, blocking=True, timeout=0.2)
        if msg is not None:
            return msg
    return None


def wait_ack(m, command, timeout=5.0):
    t_end = time.time() + timeout
    while time.time() < t_end:
        ack = recv(m, "COMMAND_ACK", 0.5)
        if ack is not None and ack.command == command:
            return ack.result
    raise TimeoutError(f"no COMMAND_ACK for command {command}")


def command(m, cmd, *params):
    p = list(params) + [0.0] * (7 - len(params))
    m.mav.command_long_send(m.target_system, m.target_component, cmd, 0, *p)
    result = wait_ack(m, cmd)
    if result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
        raise RuntimeError(f"command {cmd} refused: result {result}")


def position(m):
    """The newest GLOBAL_POSITION_INT: drain what queued up while we were busy."""
    latest = None
    while (msg := m.recv_match(type="GLOBAL_POSITION_INT", blocking=False)) is not None:
        latest = msg
    return latest or recv(m, "GLOBAL_POSITION_INT")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", default="udpin:127.0.0.1:14560")
    ap.add_argument("--alt", type=float, default=20.0)
    ap.add_argument("--speed", type=float, default=6.0)
    ap.add_argument("--leg-s", type=float, default=4.0, help="wall seconds of the velocity leg")
    ap.add_argument("--heartbeat-hz", type=float, default=1.0,
                    help="GCS heartbeat rate; raise it for a simulator on an accelerated clock")
    args = ap.parse_args()
    global HEARTBEAT_PERIOD_S
    HEARTBEAT_PERIOD_S = 1.0 / args.heartbeat_hz

    m = mavutil.mavlink_connection(args.connect, source_system=255, source_component=190)
    hb = m.wait_heartbeat(timeout=30)
    if hb is None:
        sys.exit("no heartbeat")
    print(f"heartbeat from system {m.target_system} type {hb.type} autopilot {hb.autopilot}", flush=True)

    m.mav.set_mode_send(m.target_system, mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
    wait_ack(m, mavutil.mavlink.MAVLINK_MSG_ID_SET_MODE)
    command(m, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    print("armed", flush=True)
    command(m, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, args.alt)
    while True:
        p = position(m)
        if p.relative_alt / 1000 >= args.alt * 0.95:
            break
    print(f"at {p.relative_alt / 1000:.1f} m", flush=True)

    # photograph the leg: one image every 2 s (of the vehicle's time)
    command(m, mavutil.mavlink.MAV_CMD_IMAGE_START_CAPTURE, 0, 2.0, 0)
    images = 0
    # velocity + yaw target, north-east, streamed at 10 Hz
    course = math.radians(45.0)
    vn, ve = args.speed * math.cos(course), args.speed * math.sin(course)
    mask = 0b0000_1001_1100_0111   # use vx, vy, vz and yaw
    t_end = time.time() + args.leg_s
    while time.time() < t_end:
        m.mav.set_position_target_global_int_send(0, m.target_system, m.target_component,
                                                  mavutil.mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask,
                                                  0, 0, 0, vn, ve, 0, 0, 0, 0, course, 0)
        keepalive(m)
        while m.recv_match(type="CAMERA_IMAGE_CAPTURED", blocking=False) is not None:
            images += 1
        time.sleep(0.1)
    p = position(m)
    speed = math.hypot(p.vx, p.vy) / 100
    print(f"leg flown: ground speed {speed:.1f} m/s heading {p.hdg / 100:.0f} deg", flush=True)
    command(m, mavutil.mavlink.MAV_CMD_IMAGE_STOP_CAPTURE)
    while recv(m, "CAMERA_IMAGE_CAPTURED", 0.5) is not None:
        images += 1
    print(f"images {images}", flush=True)

    # a position target 30 m north of here, at a new altitude
    mask = 0b0000_1111_1111_1000   # use lat, lon, alt
    lat = p.lat + int(30 / 111_320 * 1e7)
    m.mav.set_position_target_global_int_send(0, m.target_system, m.target_component,
                                              mavutil.mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask,
                                              lat, p.lon, args.alt + 5, 0, 0, 0, 0, 0, 0, 0, 0)
    t_end = time.time() + 20
    while time.time() < t_end:
        q = position(m)
        if abs(q.lat - lat) < 270 and abs(q.relative_alt / 1000 - args.alt - 5) < 1:  # within ~3 m
            break
    print(f"reached position target: {abs(q.lat - lat) * 0.0111:.1f} m off, alt {q.relative_alt / 1000:.1f} m",
          flush=True)

    command(m, mavutil.mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    print("returning", flush=True)
    t_end = time.time() + 60
    while time.time() < t_end:
        hb = recv(m, "HEARTBEAT", 2)
        if hb is not None and hb.get_srcSystem() == m.target_system and not hb.base_mode & 128:
            print(f"landed and disarmed in mode {hb.custom_mode}", flush=True)
            return 0
    sys.exit("did not land")


if __name__ == "__main__":
    sys.exit(main())

"""The agent's and the vehicle's own safety over real UDP + a real router: battery return
with the reserve kept, the geofence holding a UAV commanded out of the box, and the
vehicle's failsafe RTL on a command-link outage (on a signed link)."""
from __future__ import annotations

import os
import re

import pytest

os.environ.setdefault("MAVLINK20", "1")

from services.uav_agent.guidance import Fence  # noqa: E402
from shared.keys import Keys  # noqa: E402
from shared.messages import ServiceStatus  # noqa: E402
from shared.scenario import load_scenario  # noqa: E402
from uav_support import CommandStream, Gcs, dist_m, start_pair  # noqa: E402

pytestmark = pytest.mark.integration


def test_battery_return_and_geofence(services, router, tmp_path):
    """Commanded east at 8 m/s towards the box's edge with a quarter charge: the agent
    stops at the geofence, then returns home when the charge left only covers the way
    back plus the reserve, and lands at home before the vehicle's own failsafe."""
    scenario = load_scenario()
    spec = scenario.uav(1)
    fence = Fence.from_scenario(scenario, 50.0)
    gcs = Gcs(router)
    sim, agent, clock = start_pair(services, tmp_path, 30.0, sim_args=["--battery-frac", "0.25"])
    stream = CommandStream(gcs, clock)
    stream.course = 90.0
    try:
        gcs.wait(lambda t: t.state == "LANDED", 40, "battery return and landing")
        status = gcs.bus.get_latest(Keys("valun_bay").status("uav-agent-1"), ServiceStatus)
    finally:
        stream.stop()
        agent.stop()
        sim.stop()
        gcs.close()
    tel = [t for t in gcs.telemetry if not t.late]
    frame = scenario.frame
    xs = [frame.to_enu(t.lat, t.lon)[0] for t in tel]
    # the geofence: never beyond the box, and it stopped near the inner edge
    assert max(xs) <= fence.x_max
    assert max(xs) >= fence.x_max - fence.margin_m - 30.0
    at_fence = [t for t, x in zip(tel, xs) if x > fence.x_max - fence.margin_m - 30.0 and t.state == "MISSION"]
    assert at_fence and all(t.speed_mps < 1.0 for t in at_fence[-3:])
    # the battery return: triggered by the agent with the reserve on top of the way home
    ret = next(t for t in tel if t.state == "RETURN")
    d_home = dist_m(ret.lat, ret.lon, spec.launch.lat, spec.launch.lon)
    need = d_home / 10.0 + ret.alt_m / 1.5 + spec.reserve_s
    assert need - 15.0 <= ret.battery_remaining_s <= need + 5.0, (ret.battery_remaining_s, need)
    assert ret.battery_remaining_s > 0.10 * spec.endurance_s     # before the vehicle's own failsafe
    assert status and status[0].detail["reason"] == "battery"
    # landed at home, disarmed, with most of the reserve left
    last = tel[-1]
    assert not last.armed and last.alt_m < 0.5
    assert dist_m(last.lat, last.lon, spec.launch.lat, spec.launch.lon) < 5.0
    assert last.battery_remaining_s > 0.5 * spec.reserve_s


# heavy since 21 Dec (CI time): the link-outage behaviour stays covered by test_uav_flight's router outage
@pytest.mark.heavy
def test_command_link_outage_vehicle_failsafe_signed(services, router, tmp_path):
    """A 40 s radio outage: the vehicle returns on its own after --failsafe-link-s, the
    agent does not fight it when the link is back, and the UAV lands at home. The link
    is MAVLink 2 signed on both sides. FS_GCS_TIMEOUT is real (wall) time: at the
    clock's 5x the 5 s timeout is 25 mission s, inside the 40 mission s outage."""
    key = "a5" * 32
    scenario = load_scenario()
    spec = scenario.uav(1)
    gcs = Gcs(router)
    sim, agent, clock = start_pair(services, tmp_path, 5.0,
                                   sim_args=["--signing-key", key, "--link-outage", "50:40", "--failsafe-link-s", "5"],
                                   agent_args=["--signing-key", key])
    t_start = float(re.search(r"ready 1 t0=([0-9.]+)", sim.output()).group(1))
    stream = CommandStream(gcs, clock)
    stream.course = 0.0
    try:
        gcs.wait(lambda t: t.state == "LANDED", 120, "failsafe return and landing")
    finally:
        stream.stop()
        agent.stop()
        sim.stop()
        gcs.close()
    sim_log = sim.log_path.read_text()
    assert "FAILSAFE failsafe_link_rtl" in sim_log
    assert "rejected packet" not in sim_log           # the signed link carried everything
    tel = [t for t in gcs.telemetry if not t.late]
    before = [t for t in tel if t.t_s < t_start + 50.0 and t.state == "MISSION"]
    after = [t for t in tel if t.t_s > t_start + 91.0]
    assert before and after
    # flying north under GCS command until the outage
    assert before[-1].speed_mps > 7.0 and before[-1].mode == "GUIDED"
    # the first report after the outage: the vehicle is already in RTL and closer to home
    first = after[0]
    assert first.mode == "RTL" and first.state == "RETURN"
    d_out = dist_m(before[-1].lat, before[-1].lon, spec.launch.lat, spec.launch.lon)
    d_back = dist_m(first.lat, first.lon, spec.launch.lat, spec.launch.lon)
    assert d_back < d_out - 100.0
    # no telemetry of the vehicle's own during the outage: link quality fell to 0
    gap = [t for t in tel if t_start + 52.0 < t.t_s < t_start + 88.0]
    assert all(t.link_quality == 0.0 for t in gap)
    last = tel[-1]
    assert not last.armed and dist_m(last.lat, last.lon, spec.launch.lat, spec.launch.lon) < 5.0
    assert "vehicle switched to RTL" in agent.log_path.read_text()
    # the capture records lost on the dead link were asked for again and all arrived
    idx = sorted(c.image_index for c in gcs.captures)
    assert idx == list(range(len(idx))) and len(idx) >= 15
    assert any(t_start + 50.0 < c.t_s < t_start + 90.0 for c in gcs.captures)

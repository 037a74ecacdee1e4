"""shared.clock: accelerated mission time, agreement through VALUN_CLOCK, speed changes
without jumps, pause, sleeping until a mission time."""
import json
import threading
import time

import pytest

from shared.clock import MissionClock
from shared.messages import ClockState


def test_scaled_time_and_env_round_trip(monkeypatch):
    c = MissionClock(1000.0, 60.0, t0_wall_s=time.time() - 2.0)
    assert c.now() == pytest.approx(1120.0, abs=1.0)
    monkeypatch.setenv("VALUN_CLOCK", c.to_env())
    other = MissionClock.from_env(default_mission_s=5.0)
    assert other.state == c.state            # the same anchor in every process
    assert abs(other.now() - c.now()) < 0.5
    assert json.loads(c.to_env())["scale"] == 60.0


def test_from_env_default_without_variable(monkeypatch):
    monkeypatch.delenv("VALUN_CLOCK", raising=False)
    c = MissionClock.from_env(default_mission_s=500.0, scale=2.0)
    assert c.scale == 2.0 and c.now() == pytest.approx(500.0, abs=0.5)
    real = MissionClock.from_env()
    assert real.now() == pytest.approx(time.time(), abs=0.5)


def test_set_scale_has_no_jump_and_pause_freezes():
    c = MissionClock(0.0, 10.0, t0_wall_s=time.time() - 1.0)
    before = c.now()
    c.set_scale(1000.0)
    assert c.now() == pytest.approx(before, abs=0.1 * 10 + 0.5)
    assert c.scale == 1000.0
    c.update(ClockState(time.time(), 42.0, 5.0, paused=True))
    t1 = c.now()
    time.sleep(0.05)
    assert c.now() == t1 == 42.0
    c.update(ClockState(time.time(), 42.0, 0.0))
    assert c.now() == 42.0 and c.wall_delay(10.0) == float("inf")
    assert MissionClock(0.0, 4.0).wall_delay(10.0) == 2.5


def test_sleep_until_and_stop():
    c = MissionClock(0.0, 100.0)
    t0 = time.time()
    assert c.sleep_until(20.0)      # 20 mission s at 100x: 0.2 wall s
    assert 0.15 < time.time() - t0 < 1.0 and c.now() >= 20.0
    stop = threading.Event()
    threading.Timer(0.1, stop.set).start()
    t0 = time.time()
    assert c.sleep_until(1e9, stop=stop) is False
    assert time.time() - t0 < 1.0
    assert c.sleep_until(-5.0)      # the past returns at once

"""Mission clock: mission time (UTC Unix seconds) runs ``scale`` times faster than the
wall clock from an anchor. All processes of a mission read the same anchor from
``VALUN_CLOCK`` (JSON of shared.messages.ClockState), set by the supervisor, or from the
clock key on the bus; so every process agrees on mission time without exchanging ticks.
The anchor can be moved (a new segment: e.g. the drift period before the search runs
faster than the search itself); a newer ClockState replaces the old one.
"""
from __future__ import annotations

import json
import os
import threading
import time
from dataclasses import asdict

from shared.messages import ClockState


class MissionClock:
    def __init__(self, t0_mission_s: float, scale: float = 1.0, t0_wall_s: float | None = None) -> None:
        self._lock = threading.Lock()
        self._state = ClockState(time.time() if t0_wall_s is None else t0_wall_s, float(t0_mission_s), float(scale))

    @classmethod
    def from_state(cls, st: ClockState) -> "MissionClock":
        c = cls(st.t0_mission_s, st.scale, st.t0_wall_s)
        c._state.paused = st.paused
        return c

    @classmethod
    def from_env(cls, default_mission_s: float | None = None, scale: float = 1.0) -> "MissionClock":
        raw = os.environ.get("VALUN_CLOCK")
        if raw:
            return cls.from_state(ClockState(**json.loads(raw)))
        return cls(default_mission_s if default_mission_s is not None else time.time(), scale)

    @property
    def state(self) -> ClockState:
        with self._lock:
            return ClockState(**asdict(self._state))

    def to_env(self) -> str:
        return json.dumps(asdict(self.state))

    def now(self) -> float:
        """Mission time now (UTC Unix seconds)."""
        with self._lock:
            st = self._state
            if st.paused or st.scale == 0:
                return st.t0_mission_s
            return st.t0_mission_s + st.scale * (time.time() - st.t0_wall_s)

    @property
    def scale(self) -> float:
        return self._state.scale

    def set_scale(self, scale: float) -> ClockState:
        """Change speed from now on without a jump in mission time."""
        now_m, now_w = self.now(), time.time()
        with self._lock:
            self._state = ClockState(now_w, now_m, float(scale))
            return ClockState(**asdict(self._state))

    def update(self, st: ClockState) -> None:
        with self._lock:
            self._state = ClockState(**asdict(st))

    def wall_delay(self, mission_dt_s: float) -> float:
        """Wall seconds that ``mission_dt_s`` of mission time takes at the current scale."""
        s = self._state.scale
        return mission_dt_s / s if s > 0 else float("inf")

    def sleep_until(self, t_mission_s: float, stop: threading.Event | None = None, max_wall_s: float = 0.5) -> bool:
        """Sleep until mission time reaches ``t_mission_s``; re-reads the clock every
        ``max_wall_s`` so a scale change takes effect. False if ``stop`` was set."""
        while True:
            dt = t_mission_s - self.now()
            if dt <= 0:
                return True
            wait = min(self.wall_delay(dt), max_wall_s)
            if stop is not None:
                if stop.wait(wait):
                    return False
            else:
                time.sleep(wait)


def follow_clock(clock: MissionClock, bus, keys) -> None:
    """Keep ``clock`` in step with the ClockState the supervisor publishes on
    ``keys.clock`` (a time-scale change mid-mission, a pause), and pick up the current
    one from its latest-value queryable at start."""
    def on_state(_key: str, st: ClockState) -> None:
        clock.update(st)

    bus.subscribe(keys.clock, on_state, expect=ClockState)
    try:
        for st in bus.get_latest(keys.clock, ClockState, timeout_s=1.0):
            clock.update(st)
    except Exception:  # no supervisor publishing a clock: the env anchor stands
        pass

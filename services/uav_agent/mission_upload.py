"""The ground side of the MAVLink mission upload (mavlink.io "Mission Protocol"), pure:
the agent's adapter sends what it says and feeds it what the vehicle answers.

    GCS: MISSION_COUNT(n)  ->  vehicle: MISSION_REQUEST_INT(0)  ->  GCS: MISSION_ITEM_INT(0)
    ... MISSION_REQUEST_INT(n-1) -> MISSION_ITEM_INT(n-1) -> vehicle: MISSION_ACK(ACCEPTED)

MISSION_COUNT is re-sent every ``retry_s`` until the first request (a lost datagram), up
to ``max_tries`` times; a MISSION_ACK other than ACCEPTED fails the upload (the caller
may start again). Items are ``WireItem`` (MISSION_ITEM_INT fields: positions in degE7,
item 0 the home position as ArduPilot expects).
"""
from __future__ import annotations

from dataclasses import dataclass

from services.uav_agent import mission_files as mf

MAV_MISSION_ACCEPTED = 0


@dataclass(frozen=True)
class WireItem:
    seq: int
    frame: int
    command: int
    autocontinue: int
    p1: float
    p2: float
    p3: float
    p4: float
    x: int          # latitude degE7 (or the command's integer parameter)
    y: int          # longitude degE7
    z: float


def wire_items(home: tuple[float, float, float], items: list[mf.WaypointItem]) -> list[WireItem]:
    """Home (lat, lon, alt AMSL) as item 0, then ``items`` (mission_files), as MISSION_ITEM_INT fields."""
    rows = [mf.WaypointItem(mf.CMD_NAV_WAYPOINT, mf.FRAME_GLOBAL, lat=home[0], lon=home[1], alt=home[2])] + list(items)
    return [WireItem(k, it.frame, it.command, int(it.autocontinue), it.p1, it.p2, it.p3, it.p4,
                     int(round(it.lat * 1e7)), int(round(it.lon * 1e7)), float(it.alt)) for k, it in enumerate(rows)]


class MissionUploader:
    """State: ``idle`` -> ``counting`` (MISSION_COUNT sent) -> ``sending`` -> ``done`` | ``failed``."""

    def __init__(self, items: list[WireItem], retry_s: float = 1.0, max_tries: int = 10) -> None:
        if not items:
            raise ValueError("an upload needs at least the home item")
        self.items, self.retry_s, self.max_tries = list(items), float(retry_s), int(max_tries)
        self.state = "idle"
        self.detail = ""
        self._sent_t = -1e18
        self._tries = 0
        self.requested: set[int] = set()

    @property
    def count(self) -> int:
        return len(self.items)

    def poll(self, t_s: float) -> bool:
        """True when MISSION_COUNT is to be sent now (start, or no request came in time)."""
        if self.state == "idle" or (self.state == "counting" and t_s - self._sent_t >= self.retry_s):
            if self._tries >= self.max_tries:
                self.state, self.detail = "failed", "the vehicle never asked for the items"
                return False
            self.state, self._sent_t = "counting", t_s
            self._tries += 1
            return True
        if self.state == "sending" and t_s - self._sent_t >= 10 * self.retry_s:
            self.state, self.detail = "failed", "the vehicle stopped asking for items"
        return False

    def on_request(self, seq: int, t_s: float) -> WireItem | None:
        """The item to send for a MISSION_REQUEST(_INT) of ``seq`` (None: not ours / out of range)."""
        if self.state not in ("counting", "sending") or not 0 <= seq < len(self.items):
            return None
        self.state, self._sent_t = "sending", t_s
        self.requested.add(seq)
        return self.items[seq]

    def on_ack(self, result: int) -> None:
        if self.state not in ("counting", "sending"):
            return
        if result == MAV_MISSION_ACCEPTED and len(self.requested) == len(self.items):
            self.state = "done"
        else:
            self.state, self.detail = "failed", f"MISSION_ACK {result} after {len(self.requested)} items"

    def restart(self) -> None:
        self.state, self.detail, self._tries, self.requested = "idle", "", 0, set()

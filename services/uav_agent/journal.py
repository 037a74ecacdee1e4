"""Append-only local journal of what the agent publishes, with in-order late delivery.

Every telemetry and capture record is appended to a file (a msgpack stream of
``{"seq", "key", "t", "msg"}`` entries, ``msg`` the shared.messages encoding) before it
is sent. Zenoh gives no end-to-end acknowledgement and a put while the router is
unreachable is simply lost, so delivery is judged by the GCS's liveliness:

- a record counts as delivered (acknowledged) once it was sent while the GCS was alive
  and the GCS then stayed alive for ``ack_grace_s`` wall seconds (longer than the Zenoh
  lease, the time a dead link takes to be noticed);
- when the GCS is lost, every unacknowledged record is kept, and when it is back they
  are sent again, oldest first, before anything new: delivery stays in order;
- records sent more than ``late_after_s`` mission seconds after their time, or sent
  again, are marked ``late`` (the GCS de-duplicates by capture_id / seq).

Acknowledgements are appended as ``{"ack": seq}`` entries, so a restarted agent re-sends
what was never acknowledged. ``DeliveryQueue`` is the pure core; ``Journal`` adds the file.
"""
from __future__ import annotations

import dataclasses
import logging
import threading
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack

from shared.messages import DecodeError, decode, encode

log = logging.getLogger("valun.uav_agent.journal")


@dataclass
class Entry:
    seq: int
    key: str
    t_s: float                    # mission time of the record
    msg: Any
    sent_wall_s: float | None = None
    sends: int = 0


class DeliveryQueue:
    """Pure ordering/acknowledgement logic (times passed in: mission ``t`` for lateness,
    wall ``wall`` for acknowledgement)."""

    def __init__(self, ack_grace_s: float = 12.0, late_after_s: float = 10.0, next_seq: int = 1) -> None:
        self.ack_grace_s, self.late_after_s = ack_grace_s, late_after_s
        self.pending: deque[Entry] = deque()      # unacknowledged, in seq order
        self.cursor = 0                           # index in pending of the next entry to send
        self.next_seq = next_seq
        self.gcs_alive = False
        self.alive_since_wall: float | None = None
        self.acked_upto = next_seq - 1

    def add(self, key: str, t_s: float, msg: Any) -> Entry:
        e = Entry(self.next_seq, key, t_s, msg)
        self.next_seq += 1
        self.pending.append(e)
        return e

    def restore(self, entries: list[Entry]) -> None:
        """Entries read back from a journal: all unacknowledged, to be sent again."""
        for e in entries:
            e.sends = max(e.sends, 1)   # may have been sent before the restart: late
            self.pending.append(e)
            self.next_seq = max(self.next_seq, e.seq + 1)

    def set_gcs(self, alive: bool, wall_s: float) -> None:
        if alive and not self.gcs_alive:
            self.alive_since_wall = wall_s
        elif not alive and self.gcs_alive:
            # everything not acknowledged goes out again when the GCS is back
            self.cursor = 0
            self.alive_since_wall = None
        self.gcs_alive = alive

    def to_send(self, t_s: float, wall_s: float, limit: int = 1000) -> list[tuple[Entry, bool]]:
        """Entries to send now, in order, each with its ``late`` flag."""
        if not self.gcs_alive:
            return []
        out = []
        while self.cursor < len(self.pending) and len(out) < limit:
            e = self.pending[self.cursor]
            late = e.sends > 0 or (t_s - e.t_s) > self.late_after_s
            e.sends += 1
            e.sent_wall_s = wall_s
            out.append((e, late))
            self.cursor += 1
        return out

    def acknowledge(self, wall_s: float) -> list[int]:
        """Drop entries the GCS has surely had; returns their seqs."""
        if not self.gcs_alive or self.alive_since_wall is None:
            return []
        done = []
        while self.cursor > 0 and self.pending:
            e = self.pending[0]
            if e.sent_wall_s is None or e.sent_wall_s < self.alive_since_wall or wall_s - e.sent_wall_s < self.ack_grace_s:
                break
            self.pending.popleft()
            self.cursor -= 1
            self.acked_upto = e.seq
            done.append(e.seq)
        return done

    @property
    def backlog(self) -> int:
        return len(self.pending) - self.cursor


class Journal:
    """DeliveryQueue + the append-only file. Thread-safe."""

    def __init__(self, path: str | Path, ack_grace_s: float = 12.0, late_after_s: float = 10.0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self.corrupt = 0
        self.last_by_key: dict[str, Any] = {}   # the newest record per key in the file
        entries, acked, last_seq = self._read_back()
        self.q = DeliveryQueue(ack_grace_s, late_after_s, next_seq=last_seq + 1)
        self.q.acked_upto = acked
        self.q.restore([e for e in entries if e.seq > acked])
        self.restored = len(self.q.pending)
        self._f = open(self.path, "ab")

    def _read_back(self) -> tuple[list[Entry], int, int]:
        entries: list[Entry] = []
        acked = last = 0
        if not self.path.exists():
            return entries, acked, last
        good_end = 0
        with open(self.path, "rb") as f:
            unpacker = msgpack.Unpacker(f, raw=False)
            try:
                for rec in unpacker:
                    good_end = unpacker.tell()
                    if not isinstance(rec, dict):
                        self.corrupt += 1
                        continue
                    if "ack" in rec:
                        acked = max(acked, int(rec["ack"]))
                        continue
                    try:
                        entries.append(Entry(int(rec["seq"]), str(rec["key"]), float(rec["t"]), decode(rec["msg"])))
                        last = max(last, int(rec["seq"]))
                        self.last_by_key[entries[-1].key] = entries[-1].msg
                    except (KeyError, TypeError, ValueError, DecodeError) as exc:
                        self.corrupt += 1
                        log.warning("journal %s: skipping a bad record: %s", self.path, exc)
            except Exception as exc:
                log.warning("journal %s: unreadable from byte %d (%s)", self.path, good_end, exc)
        size = self.path.stat().st_size
        if good_end < size:
            # a torn last write (crash): cut it off so that new records stay readable
            self.corrupt += 1
            log.warning("journal %s: dropping %d bytes of a torn record", self.path, size - good_end)
            with open(self.path, "r+b") as f:
                f.truncate(good_end)
        return entries, max(acked, 0), max(last, acked)

    def append(self, key: str, t_s: float, msg: Any) -> int:
        with self._lock:
            e = self.q.add(key, t_s, msg)
            self._f.write(msgpack.packb({"seq": e.seq, "key": key, "t": t_s, "msg": encode(msg)}, use_bin_type=True))
            self._f.flush()
            return e.seq

    def set_gcs(self, alive: bool, wall_s: float) -> None:
        with self._lock:
            self.q.set_gcs(alive, wall_s)

    def to_send(self, t_s: float, wall_s: float, limit: int = 1000) -> list[tuple[str, Any]]:
        """(key, message) pairs to publish now, in order, late ones marked late."""
        with self._lock:
            out = []
            for e, late in self.q.to_send(t_s, wall_s, limit):
                msg = dataclasses.replace(e.msg, late=True) if late and hasattr(e.msg, "late") else e.msg
                out.append((e.key, msg))
            return out

    def acknowledge(self, wall_s: float) -> int:
        with self._lock:
            done = self.q.acknowledge(wall_s)
            if done:
                self._f.write(msgpack.packb({"ack": done[-1]}, use_bin_type=True))
                self._f.flush()
            return len(done)

    @property
    def backlog(self) -> int:
        with self._lock:
            return self.q.backlog

    @property
    def pending(self) -> int:
        with self._lock:
            return len(self.q.pending)

    def close(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.close()

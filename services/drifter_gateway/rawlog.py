"""The gateway's raw NMEA log: every line received, accepted or not, before it is
processed, one file per (mission-time UTC) day: ``<dir>/nmea-YYYYMMDD.log``.

Line format (tab separated, one received line per log line)::

    <receive mission time, s>\\t<receive wall time, s>\\t<source>\\t<sentence>

The sentence is written as received when it is printable ASCII without tabs; anything
else (binary junk, non-ASCII) is written ``b64:<base64 of the raw bytes>`` so the log is
lossless and replayable (``read_log``). Each append is one ``os.write`` on an O_APPEND
descriptor, made by the source thread as soon as it has read the lines and before they
are queued for processing: a process killed at any instant (SIGKILL) has every line it
had read in the file, whole (the kernel keeps a completed write when the process dies).
``fsync`` (against a power cut) follows a write when ``fsync_interval_s`` has passed
since the last one (0: after every write), and ``sync_if_due``/``close`` catch the rest:
one fsync per line would cap the log at a few hundred lines a second on a plain disk.
"""
from __future__ import annotations

import base64
import datetime as dt
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator


@dataclass(frozen=True)
class LogRecord:
    t_rx_s: float        # receive time, mission clock (UTC Unix s)
    wall_s: float        # receive time, wall clock
    source: str
    raw: bytes


def encode_sentence(raw: bytes) -> str:
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        text = None
    if text is not None and text.isprintable() and "\t" not in text and not text.startswith("b64:"):
        return text
    return "b64:" + base64.b64encode(raw).decode("ascii")


def decode_sentence(field: str) -> bytes:
    if field.startswith("b64:"):
        return base64.b64decode(field[4:])
    return field.encode("ascii")


def format_record(rec: LogRecord) -> str:
    return f"{rec.t_rx_s:.3f}\t{rec.wall_s:.3f}\t{rec.source}\t{encode_sentence(rec.raw)}\n"


def parse_line(line: str) -> LogRecord | None:
    """One log line -> record; None for a line that is not a log record."""
    parts = line.rstrip("\n").split("\t")
    if len(parts) != 4:
        return None
    try:
        return LogRecord(float(parts[0]), float(parts[1]), parts[2], decode_sentence(parts[3]))
    except (ValueError, UnicodeEncodeError):
        return None


class RawLog:
    """Append-only daily NMEA log (see module docstring)."""

    def __init__(self, directory: str | Path, fsync: bool = True, fsync_interval_s: float = 0.2) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.fsync = fsync
        self.fsync_interval_s = fsync_interval_s
        self._last_sync = 0.0
        self._dirty = False
        self._fd: int | None = None
        self._day: str | None = None
        self.lines = 0
        self.bytes = 0
        self._lock = threading.Lock()  # several sources append

    def path_for(self, t_s: float) -> Path:
        day = dt.datetime.fromtimestamp(t_s, dt.timezone.utc).strftime("%Y%m%d")
        return self.dir / f"nmea-{day}.log"

    def _open(self, t_s: float) -> int:
        day = dt.datetime.fromtimestamp(t_s, dt.timezone.utc).strftime("%Y%m%d")
        if self._fd is None or day != self._day:
            self._close()
            path = self.dir / f"nmea-{day}.log"
            self._fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            self._day = day
        return self._fd

    def append(self, records: list[LogRecord]) -> None:
        """Write records (one datagram's lines, say) durably before they are processed."""
        if not records:
            return
        with self._lock:
            self._append(records)

    def _append(self, records: list[LogRecord]) -> None:
        by_day: dict[str, list[LogRecord]] = {}
        for r in records:
            by_day.setdefault(self.path_for(r.t_rx_s).name, []).append(r)
        for recs in by_day.values():
            fd = self._open(recs[0].t_rx_s)
            data = "".join(format_record(r) for r in recs).encode("ascii")
            view = memoryview(data)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            self._dirty = True
            self._sync(force=False)
            self.lines += len(recs)
            self.bytes += len(data)

    def _sync(self, force: bool) -> None:
        if not (self.fsync and self._dirty and self._fd is not None):
            return
        now = time.monotonic()
        if force or now - self._last_sync >= self.fsync_interval_s:
            os.fsync(self._fd)
            self._last_sync, self._dirty = now, False

    def sync_if_due(self) -> None:
        """fsync what was written since the last fsync if the interval has passed."""
        with self._lock:
            self._sync(force=False)

    def close(self) -> None:
        with self._lock:
            self._close()

    def _close(self) -> None:
        if self._fd is not None:
            try:
                os.fsync(self._fd)
            except OSError:
                pass
            os.close(self._fd)
            self._dirty = False
            self._fd = None


def read_log(path: str | Path) -> Iterator[LogRecord]:
    """Records of a raw log; plain NMEA files (one sentence per line, no tabs) are read
    too, with receive times NaN."""
    with open(path, "rb") as f:
        for raw_line in f:
            line = raw_line.decode("ascii", "replace")
            rec = parse_line(line)
            if rec is not None:
                yield rec
            elif "\t" not in line and line.strip():
                yield LogRecord(float("nan"), float("nan"), "file", raw_line.rstrip(b"\r\n"))


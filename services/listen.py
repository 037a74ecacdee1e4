"""``valun listen <key expression>``: print every message received on the bus as one
JSON line ``{"key": ..., "msg": {...}}`` (decoded with the shared codec, arrays as lists
or a summary when large). A payload that does not decode is printed as
``{"key": ..., "error": "...", "bytes": n}`` and counted. The operator's and the tests'
window into the bus.

``--count N`` exits after N lines, ``--timeout S`` after S seconds; ``--latest`` first
asks the state streams' latest-value queryables (a late joiner's view). Exit status 0,
or 1 when ``--count`` was given and not reached before the timeout. A line
``valun listen ready`` goes to stderr once subscribed; a summary at the end.
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from typing import Any, TextIO

from shared.messages import DecodeError, decode, to_jsonable

log = logging.getLogger("valun.listen")


class Printer:
    """Turns raw payloads into JSON lines; thread-safe, stops after ``count`` lines."""

    def __init__(self, out: TextIO, count: int | None = None) -> None:
        self.out, self.count = out, count
        self.lines = 0
        self.errors = 0
        self.done = threading.Event()
        self._lock = threading.Lock()

    def handle(self, key: str, payload: bytes) -> None:
        try:
            doc: dict[str, Any] = {"key": key, "msg": to_jsonable(decode(payload))}
        except DecodeError as exc:
            doc = {"key": key, "error": f"DecodeError: {exc}", "bytes": len(payload)}
            with self._lock:
                self.errors += 1
        line = json.dumps(doc, default=str, allow_nan=False)
        with self._lock:
            if self.done.is_set():
                return
            self.out.write(line + "\n")
            self.out.flush()
            self.lines += 1
            if self.count is not None and self.lines >= self.count:
                self.done.set()


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="valun listen", description=__doc__.split("\n\n")[0])
    ap.add_argument("key", help="Zenoh key expression, e.g. 'valun/valun_bay/drifters/*/fix' or 'valun/**'")
    ap.add_argument("--count", type=int, default=None, help="exit after N messages")
    ap.add_argument("--timeout", type=float, default=None, help="exit after S seconds")
    ap.add_argument("--latest", action="store_true", help="first print the latest values of state streams")
    ap.add_argument("--connect", action="append", default=None,
                    help="router endpoint (repeatable; default VALUN_ZENOH_CONNECT or tcp/127.0.0.1:7447)")
    args = ap.parse_args(argv)

    from shared.bus import Bus  # after argument parsing: --help needs no zenoh

    printer = Printer(sys.stdout, args.count)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    bus = Bus(mode="client", connect=args.connect)
    try:
        bus.subscribe(args.key, lambda k, payload: printer.handle(k, payload), raw=True)
        if args.latest:
            for reply in bus.session.get(args.key, timeout=2.0):
                ok = getattr(reply, "ok", None)
                if ok is not None:
                    printer.handle(str(ok.key_expr), ok.payload.to_bytes())
        print("valun listen ready", file=sys.stderr, flush=True)
        waiter = threading.Thread(target=lambda: (printer.done.wait(), stop.set()), daemon=True)
        waiter.start()
        stop.wait(args.timeout)
    finally:
        bus.close()
    print(f"valun listen: {printer.lines} messages, {printer.errors} undecodable", file=sys.stderr, flush=True)
    if args.count is not None and printer.lines < args.count:
        return 1
    return 0

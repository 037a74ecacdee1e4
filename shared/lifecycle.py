"""Process lifecycle shared by the services: SIGTERM and SIGINT set a stop event, so a
service finishes its loop, publishes its "stopping" status and closes its bus."""
from __future__ import annotations

import signal
import threading


def stop_on_signals(stop: threading.Event) -> threading.Event:
    """Set ``stop`` on SIGTERM or SIGINT (call from the main thread); returns it."""
    def handler(signum, frame) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop

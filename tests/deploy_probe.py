"""A tiny Zenoh publisher/subscriber process for the deployment tests (run inside a
network namespace or with a generated client config).

    python tests/deploy_probe.py pub KEY [--period S]   # publishes 0, 1, 2, ... until SIGTERM
    python tests/deploy_probe.py sub KEY                # prints "recv <seq> <unix time>"

The session comes from shared.bus (VALUN_ZENOH_CONNECT / VALUN_ZENOH_CONFIG). Puts are
reliable with congestion control BLOCK, as the services publish commands and captures.
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from shared.bus import Bus  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=["pub", "sub"])
    ap.add_argument("key")
    ap.add_argument("--period", type=float, default=0.05)
    args = ap.parse_args()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    bus = Bus()
    try:
        if args.mode == "sub":
            def on(key: str, payload: bytes) -> None:
                print(f"recv {int(payload)} {time.time():.3f}", flush=True)
            bus.subscribe(args.key, on, raw=True)
            print("probe ready", flush=True)
            stop.wait()
        else:
            print("probe ready", flush=True)
            seq = 0
            while not stop.is_set():
                bus.put_raw(args.key, str(seq).encode(), block=True)
                print(f"sent {seq} {time.time():.3f}", flush=True)
                seq += 1
                stop.wait(args.period)
    finally:
        bus.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

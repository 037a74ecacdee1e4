"""``valun router``: the mission's Zenoh router (eclipse-zenoh in router mode; there is
no zenohd on PyPI). Listens on ``--listen`` endpoints; ``--config`` takes a JSON5 router
configuration (TLS, user/password, access control: see deploy/)."""
from __future__ import annotations

import argparse
import json
import logging
import signal
import threading

import zenoh

log = logging.getLogger("valun.router")


def router_config(listen: list[str], connect: list[str] | None = None, config_file: str | None = None,
                  multicast: bool = False) -> zenoh.Config:
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", '"router"')
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if not config_file:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    return conf


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="valun router", description=__doc__)
    ap.add_argument("--listen", action="append", default=None,
                    help="endpoint to listen on (repeatable), default tcp/127.0.0.1:7447")
    ap.add_argument("--connect", action="append", default=None, help="another router to join (repeatable)")
    ap.add_argument("--config", default=None, help="JSON5 router configuration file")
    ap.add_argument("--multicast", action="store_true", help="enable multicast scouting")
    args = ap.parse_args(argv)
    listen = args.listen if args.listen is not None else ([] if args.config else ["tcp/127.0.0.1:7447"])
    session = zenoh.open(router_config(listen, args.connect, args.config, args.multicast))
    log.info("router %s listening on %s", session.zid(), listen or "(from config)")
    print(f"valun router ready {session.zid()}", flush=True)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    stop.wait()
    session.close()
    log.info("router stopped")
    return 0

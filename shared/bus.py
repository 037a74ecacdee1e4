"""Zenoh adapter: open a session, publish and subscribe Valun messages.

- ``open_session`` builds a Zenoh config from arguments or the ``VALUN_ZENOH_CONNECT``
  (comma-separated endpoints, e.g. ``tcp/127.0.0.1:7447``), ``VALUN_ZENOH_MODE``
  (client | peer | router), ``VALUN_ZENOH_CONFIG`` (a JSON5 file) environment variables.
  Multicast scouting is off unless asked for: deployments name their routers.
- ``Bus.subscribe`` never runs user code on Zenoh's callback thread (which is shared by
  all subscribers): samples are decoded and queued there, and a worker thread per
  subscription calls the handler. Payloads that do not decode are logged (once per
  interval) and counted in ``Bus.counters``; the service keeps running.
- ``Bus.publish_state`` publishes and remembers the last value of a state stream, served
  by a "latest value" queryable on the same key for late joiners (``Bus.get_latest``).
- ``Bus.alive`` declares the liveliness token of a running service.
"""
from __future__ import annotations

import json
import logging
import math
import os
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any, Callable

import zenoh

from shared.messages import DecodeError, decode, encode

log = logging.getLogger("valun.bus")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def make_config(mode: str | None = None, connect: list[str] | None = None, listen: list[str] | None = None,
                config_file: str | None = None, multicast: bool = False,
                extra: dict[str, Any] | None = None) -> zenoh.Config:
    """A Zenoh config. Explicit arguments override the environment."""
    config_file = config_file or os.environ.get("VALUN_ZENOH_CONFIG") or None
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    mode = mode or os.environ.get("VALUN_ZENOH_MODE") or ("client" if not config_file else None)
    if connect is None:
        env = os.environ.get("VALUN_ZENOH_CONNECT")
        connect = [e.strip() for e in env.split(",") if e.strip()] if env else ([] if config_file else [DEFAULT_ENDPOINT])
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if not config_file:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    for k, v in (extra or {}).items():
        conf.insert_json5(k, json.dumps(v))
    return conf


def open_session(**kwargs: Any) -> zenoh.Session:
    return zenoh.open(make_config(**kwargs))


class _RateLimitedLog:
    """Log a given reason at most once per ``interval_s``."""

    def __init__(self, logger: logging.Logger, interval_s: float = 10.0) -> None:
        self.logger, self.interval_s = logger, interval_s
        self._last: dict[str, float] = {}
        self._lock = threading.Lock()

    def warning(self, reason: str, msg: str, *args: Any) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(reason, -1e18) < self.interval_s:
                return
            self._last[reason] = now
        self.logger.warning(msg, *args)


@dataclass
class Received:
    key: str
    msg: Any


class Subscription:
    """A subscriber whose handler runs on its own worker thread."""

    def __init__(self, bus: "Bus", key: str, handler: Callable[[str, Any], None], expect: type | None,
                 maxsize: int, raw: bool) -> None:
        self.bus, self.key, self.handler, self.expect, self.raw = bus, key, handler, expect, raw
        self.queue: queue.Queue[Received | None] = queue.Queue(maxsize=maxsize)
        self.dropped = 0
        self._worker = threading.Thread(target=self._run, name=f"sub:{key}", daemon=True)
        self._worker.start()
        self._sub = bus.session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:  # zenoh thread: decode + enqueue only
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        if self.raw:
            item = Received(key, payload)
        else:
            try:
                item = Received(key, decode(payload, self.expect))
            except DecodeError as exc:
                self.bus.count("decode_errors")
                self.bus.rlog.warning(f"decode:{self.key}", "undecodable payload on %s: %s", key, exc)
                return
        try:
            self.queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1
            self.bus.count("queue_overflow")
            self.bus.rlog.warning(f"full:{self.key}", "subscriber queue full on %s, dropping", self.key)

    def _run(self) -> None:
        while True:
            item = self.queue.get()
            if item is None:
                return
            try:
                self.handler(item.key, item.msg)
            except Exception:  # a handler bug must not kill the subscription
                self.bus.count("handler_errors")
                log.exception("handler failed for %s", item.key)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass
        try:
            self.queue.put_nowait(None)
        except queue.Full:
            pass


class Bus:
    """A Zenoh session with Valun's codec, worker-thread subscribers and state streams."""

    def __init__(self, session: zenoh.Session | None = None, **open_kwargs: Any) -> None:
        self.session = session if session is not None else open_session(**open_kwargs)
        self.counters: Counter[str] = Counter()
        self.rlog = _RateLimitedLog(log)
        self._latest: dict[str, bytes] = {}
        self._queryables: dict[str, Any] = {}
        self._publishers: dict[str, Any] = {}
        self._subs: list[Subscription] = []
        self._tokens: list[Any] = []
        self._lock = threading.Lock()
        self._closed = False

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    # --- publishing ---------------------------------------------------------------
    def _publisher(self, key: str, reliable_block: bool) -> Any:
        pub = self._publishers.get(key)
        if pub is None:
            cc = zenoh.CongestionControl.BLOCK if reliable_block else zenoh.CongestionControl.DROP
            pub = self.session.declare_publisher(key, congestion_control=cc)
            self._publishers[key] = pub
        return pub

    def publish(self, key: str, msg: Any, block: bool = True) -> None:
        """Publish a message. ``block=False`` (telemetry) drops under congestion."""
        self.put_raw(key, encode(msg), block)

    def put_raw(self, key: str, payload: bytes, block: bool = True) -> None:
        if self._closed:
            return
        self._publisher(key, block).put(payload)
        self.count("published")

    def wait_subscribers(self, key: str, timeout_s: float = 10.0) -> bool:
        """True once some subscriber, anywhere on the network, matches ``key`` (Zenoh's
        matching status of this bus's publisher on it); False after ``timeout_s``. For a
        first message that must not go out before anyone can receive it."""
        pub = self._publisher(key, True)
        t_end = time.monotonic() + timeout_s
        while not pub.matching_status.matching:
            if time.monotonic() >= t_end:
                return False
            time.sleep(0.02)
        return True

    def publish_state(self, key: str, msg: Any, block: bool = True) -> None:
        """Publish and keep as the latest value served to late joiners on ``key``."""
        payload = encode(msg)
        with self._lock:
            self._latest[key] = payload
            if key not in self._queryables:
                self._queryables[key] = self.session.declare_queryable(key, self._serve_latest, complete=True)
        self.put_raw(key, payload, block)

    def _serve_latest(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        with self._lock:
            items = [(k, v) for k, v in self._latest.items() if zenoh.KeyExpr(k).intersects(query.key_expr)]
        for k, v in items:
            query.reply(k, v)

    def get_latest(self, key: str, expect: type | None = None, timeout_s: float = 2.0) -> list[Any]:
        """Ask the latest-value queryables matching ``key``; returns decoded messages."""
        out = []
        for reply in self.session.get(key, timeout=timeout_s):
            ok = getattr(reply, "ok", None)
            if ok is None:
                continue
            try:
                out.append(decode(ok.payload.to_bytes(), expect))
            except DecodeError as exc:
                self.count("decode_errors")
                self.rlog.warning(f"decode-get:{key}", "undecodable reply on %s: %s", key, exc)
        return out

    # --- subscribing ----------------------------------------------------------------
    def subscribe(self, key: str, handler: Callable[[str, Any], None], expect: type | None = None,
                  maxsize: int = 10_000, raw: bool = False) -> Subscription:
        sub = Subscription(self, key, handler, expect, maxsize, raw)
        self._subs.append(sub)
        return sub

    # --- liveliness -------------------------------------------------------------------
    def alive(self, key: str) -> Any:
        token = self.session.liveliness().declare_token(key)
        self._tokens.append(token)
        return token

    def watch_alive(self, key: str, on_change: Callable[[str, bool], None]) -> Any:
        """Call ``on_change(key, alive)`` for liveliness tokens under ``key`` (history included)."""
        def cb(sample: zenoh.Sample) -> None:
            on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
        sub = self.session.liveliness().declare_subscriber(key, cb, history=True)
        self._tokens.append(sub)
        return sub

    def alive_now(self, key: str, timeout_s: float = 1.0) -> list[str]:
        out = []
        for reply in self.session.liveliness().get(key, timeout=timeout_s):
            ok = getattr(reply, "ok", None)
            if ok is not None:
                out.append(str(ok.key_expr))
        return out

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for s in self._subs:
            s.close()
        for obj in list(self._queryables.values()) + list(self._publishers.values()) + self._tokens:
            try:
                obj.undeclare()
            except Exception:
                pass
        try:
            self.session.close()
        except Exception:
            pass

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def connect_bus(stop: threading.Event, timeout_s: float = math.inf, retry_s: float = 2.0) -> Bus | None:
    """A Bus, retrying while the router is unreachable (a UAV may boot before its radio
    link is up). None after ``timeout_s`` or when ``stop`` is set."""
    t_end = time.monotonic() + timeout_s
    attempt = 0
    while not stop.is_set():
        try:
            return Bus()
        except Exception as exc:   # zenoh.ZError: no router reachable yet
            attempt += 1
            if attempt == 1 or attempt % 15 == 0:
                log.warning("Zenoh router unreachable (%s); retrying every %.0f s", exc, retry_s)
            if time.monotonic() + retry_s > t_end:
                return None
            stop.wait(retry_s)
    return None

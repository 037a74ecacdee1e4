"""Which planned services are on the bus: liveliness tokens under ``keys.alive()`` seen
through a bus client (shared by both backends)."""
from __future__ import annotations

import threading

from services.supervisor.plan import ServiceSpec
from shared.keys import Keys


class AliveWatch:
    """Liveliness tokens under ``keys.alive()`` seen through a bus client."""

    def __init__(self, keys: Keys, connect: str, zenoh_config: str | None = None) -> None:
        from shared.bus import Bus  # zenoh only when a supervisor runs

        self.keys = keys
        # with a configuration (the supervisor's bundle) its endpoints count, never the environment's
        self.bus = Bus(mode="client", connect=[], config_file=zenoh_config) if zenoh_config else \
            Bus(mode="client", connect=[connect])
        self._tokens: set[tuple[str, str]] = set()
        self._lock = threading.Lock()
        self.bus.watch_alive(keys.alive("*", "*"), self._on_change)

    def _on_change(self, key: str, alive: bool) -> None:  # zenoh thread: set update only
        parts = key.split("/")
        tok = (parts[-2], parts[-1])
        with self._lock:
            (self._tokens.add if alive else self._tokens.discard)(tok)

    def is_alive(self, spec: ServiceSpec) -> bool | None:
        """Whether ``spec`` is on the bus; None when it shows nowhere on it (the
        workstation router: the land router's clients cannot see it)."""
        if not spec.alive_service:
            return None
        if spec.alive_service == "router":  # the router has no token: alive while our session reaches it
            try:
                return bool(self.bus.session.info.routers_zid())
            except Exception:
                return False
        with self._lock:
            return any(s == spec.alive_service and (spec.alive_instance in ("*", i)) for s, i in self._tokens)

    def close(self) -> None:
        self.bus.close()

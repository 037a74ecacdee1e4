"""The process backend of ``valun up``: each service an OS process in its own process
group, logs, readiness, restarts with backoff, pid files, the status table."""
from __future__ import annotations

import datetime as dt
import json
import logging
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from services.supervisor.liveliness import AliveWatch
from services.supervisor.plan import ServiceSpec, child_env
from shared.clock import MissionClock
from shared.keys import Keys

log = logging.getLogger("valun.up")

READY_RE = re.compile(rb"valun [\w-]+ ready")


@dataclass
class Child:
    spec: ServiceSpec
    log_path: Path
    state: str = "pending"            # pending | running | ready | backoff | exited | failed | missing | stopped
    proc: subprocess.Popen | None = None
    pid: int | None = None
    starts: int = 0
    restarts: int = 0
    failures_in_row: int = 0
    last_rc: int | None = None
    started_mono: float = 0.0
    restart_at_mono: float = 0.0
    alive: bool = False
    log_offset: int = 0
    _log_file: Any = field(default=None, repr=False)

    def row(self) -> dict[str, Any]:
        return {"name": self.spec.name, "state": self.state, "pid": self.pid, "alive": self.alive,
                "restarts": self.restarts, "last_rc": self.last_rc, "where": self.spec.where,
                "log": str(self.log_path)}


class ProcessSupervisor:
    """Runs a plan as OS processes. ``start()`` then ``run(stop_event)`` (blocking), or
    ``start()`` + ``poll()`` from the caller's loop, then ``stop()``."""

    def __init__(self, plan: list[ServiceSpec], keys: Keys, clock: MissionClock, connect: str,
                 state_dir: str | Path, restart_backoff_s: float = 1.0, max_backoff_s: float = 30.0,
                 stable_after_s: float = 30.0, max_restarts: int = -1, stop_timeout_s: float = 10.0,
                 status_interval_s: float = 10.0, python: str = sys.executable,
                 on_status: Callable[[list[dict[str, Any]]], None] | None = None,
                 zenoh_config: str | None = None) -> None:
        """``connect``: the router's endpoint (for the children without a bundle, and
        shown in the status); ``zenoh_config``: the supervisor's own client configuration
        (a secure deployment's ``supervisor`` bundle), else it connects to ``connect``."""
        self.plan, self.keys, self.clock, self.connect = plan, keys, clock, connect
        self.zenoh_config = zenoh_config
        self.state_dir = Path(state_dir).resolve()
        self.log_dir = self.state_dir / "logs"
        self.run_dir = self.state_dir / "run"
        self.restart_backoff_s, self.max_backoff_s = restart_backoff_s, max_backoff_s
        self.stable_after_s, self.max_restarts = stable_after_s, max_restarts
        self.stop_timeout_s, self.status_interval_s = stop_timeout_s, status_interval_s
        self.python = python
        self.on_status = on_status
        self.children = [Child(s, self.log_dir / f"{s.name}.log") for s in plan]
        self.watch: AliveWatch | None = None
        self.status_bus = None
        self._lock = threading.Lock()
        self._last_print = 0.0
        self._dirty = True
        self._t_start = time.monotonic()
        self.needs_timeout_s = 30.0

    # --- lifecycle -------------------------------------------------------------------
    def start(self, router_timeout_s: float = 30.0) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._t_start = time.monotonic()
        self._stop_leftovers()
        for c in self.children:
            if not c.spec.implemented():
                c.state = "missing"
                log.warning("%s: module %s is not in this checkout; not started", c.spec.name, c.spec.module)
        router = self.child("router")
        if router is not None:
            self._spawn(router)
            t_end = time.monotonic() + router_timeout_s
            while router.state != "ready":
                self._check(router)
                if router.state in ("backoff", "exited", "failed"):
                    raise RuntimeError(f"router did not start:\n{self.tail(router)}")
                if time.monotonic() > t_end:
                    raise TimeoutError(f"router not ready within {router_timeout_s}s:\n{self.tail(router)}")
                time.sleep(0.05)
        self.watch = AliveWatch(self.keys, self.connect, self.zenoh_config)
        self.status_bus = self.watch.bus
        self.status_bus.publish_state(self.keys.clock, self.clock.state)
        self.status_bus.alive(self.keys.alive("supervisor", socket.gethostname()))
        self._start_pending()
        self._publish_status(force=True)

    def _start_pending(self) -> None:
        """Start pending children whose ``needs`` are ready (or never will be)."""
        for c in self.children:
            if c.state != "pending":
                continue
            waiting = [n for n in c.spec.needs if (d := self.child(n)) is not None
                       and d.state in ("pending", "running", "backoff")]
            if waiting and time.monotonic() - self._t_start < self.needs_timeout_s:
                continue
            if waiting:
                log.warning("%s: starting although %s not ready after %.0f s", c.spec.name, waiting,
                            self.needs_timeout_s)
            self._spawn(c)

    def run(self, stop: threading.Event) -> None:
        """Supervise until ``stop`` is set, then stop everything."""
        try:
            while not stop.wait(0.1):
                self.poll()
        finally:
            self.stop()

    def poll(self) -> None:
        now = time.monotonic()
        self._start_pending()
        for c in self.children:
            try:
                if c.state == "backoff" and now >= c.restart_at_mono:
                    c.restarts += 1
                    log.info("%s: restarting (restart %d)", c.spec.name, c.restarts)
                    self._spawn(c)
                else:
                    self._check(c)
            except Exception:  # one child's trouble must not stop the supervision of the others
                log.exception("%s: supervision error", c.spec.name)
        try:
            self._publish_status()
        except OSError as exc:
            log.warning("cannot write status: %s", exc)

    def stop(self) -> None:
        """SIGTERM every child's process group (router last), SIGKILL after the timeout."""
        others = [c for c in self.children if c.spec.name != "router"]
        router = [c for c in self.children if c.spec.name == "router"]
        for group in (others, router):
            self._stop_group(group)
        if self.watch is not None:
            try:
                self._publish_status(force=True, state="stopping")
            except Exception:
                pass
            self.watch.close()
            self.watch = None
        self._write_status()
        log.info("all services stopped")

    # --- helpers ----------------------------------------------------------------------
    def child(self, name: str) -> Child | None:
        return next((c for c in self.children if c.spec.name == name), None)

    def tail(self, c: Child, n: int = 3000) -> str:
        try:
            return c.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def _spawn(self, c: Child) -> None:
        if c._log_file is None:
            c._log_file = open(c.log_path, "ab", buffering=0)
        c.log_offset = c.log_path.stat().st_size
        stamp = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
        argv = [*c.spec.prefix, self.python, "-m", "valun", *c.spec.argv]
        c._log_file.write(f"=== {stamp} start {c.starts + 1}: valun {shlex.join(c.spec.argv)}\n".encode())
        c.log_offset = c.log_path.stat().st_size
        try:
            # the clock as it is now: a child restarted after a change of time scale
            # must not start from the anchor of the first start (it would run ahead)
            env = child_env(self.clock, self.connect, zenoh_config=c.spec.zenoh_config)
            c.proc = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, stdout=c._log_file,
                                      stderr=subprocess.STDOUT, start_new_session=True)
        except OSError as exc:
            c.proc, c.state, c.restart_at_mono = None, "backoff", time.monotonic() + self.max_backoff_s
            c.starts += 1
            log.error("%s: cannot start: %s; retry in %.0f s", c.spec.name, exc, self.max_backoff_s)
            return
        c.pid, c.starts, c.started_mono, c.state, c.alive = c.proc.pid, c.starts + 1, time.monotonic(), "running", False
        (self.run_dir / f"{c.spec.name}.pid").write_text(f"{c.pid}\n")
        self._dirty = True
        log.info("%s: started pid %d", c.spec.name, c.pid)

    def _check(self, c: Child) -> None:
        if c.proc is None or c.state not in ("running", "ready"):
            return
        if c.state == "running" and self._saw_ready(c):
            c.state, self._dirty = "ready", True
            log.info("%s: ready", c.spec.name)
        alive = self.watch.is_alive(c.spec) if self.watch is not None else False
        if alive is None:  # nothing to watch on the bus: alive while the process is up and ready
            alive = c.state == "ready" and c.proc.poll() is None
        if alive != c.alive:
            c.alive, self._dirty = alive, True
        rc = c.proc.poll()
        if rc is None:
            return
        c.last_rc, c.alive, self._dirty = rc, False, True
        _signal_group(c.pid, signal.SIGKILL)  # helpers its leader left behind
        (self.run_dir / f"{c.spec.name}.pid").unlink(missing_ok=True)
        ran_s = time.monotonic() - c.started_mono
        if rc == 0:
            c.state = "exited"
            log.info("%s: exited cleanly; not restarted", c.spec.name)
            return
        c.failures_in_row = 1 if ran_s >= self.stable_after_s else c.failures_in_row + 1
        if 0 <= self.max_restarts <= c.restarts:
            c.state = "failed"
            log.error("%s: exited rc=%s after %d restarts; giving up\n%s", c.spec.name, rc, c.restarts,
                      self.tail(c, 1500))
            return
        delay = min(self.max_backoff_s, self.restart_backoff_s * 2 ** (c.failures_in_row - 1))
        c.state, c.restart_at_mono = "backoff", time.monotonic() + delay
        log.warning("%s: exited rc=%s after %.1f s; restart in %.1f s", c.spec.name, rc, ran_s, delay)

    def _saw_ready(self, c: Child) -> bool:
        """Scan the log written since the last look (with a little overlap, so a line
        split between two looks is still found)."""
        try:
            with open(c.log_path, "rb") as f:
                f.seek(c.log_offset)
                chunk = f.read(1 << 20)
        except OSError:
            return False
        if READY_RE.search(chunk):
            return True
        c.log_offset += max(0, len(chunk) - 64)
        return False

    def _stop_group(self, group: list[Child]) -> None:
        live = [c for c in group if c.proc is not None and c.proc.poll() is None]
        for c in live:
            _signal_group(c.pid, signal.SIGTERM)
        deadline = time.monotonic() + self.stop_timeout_s
        for c in live:
            try:
                c.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s: no exit %.0f s after SIGTERM; SIGKILL", c.spec.name, self.stop_timeout_s)
                _signal_group(c.pid, signal.SIGKILL)
                c.proc.wait(5)
        for c in live:
            _signal_group(c.pid, signal.SIGKILL)  # helpers that outlived their leader
        for c in group:
            if c.proc is not None:
                c.last_rc = c.proc.returncode
            if c.state not in ("missing",):
                c.state = "stopped"
            c.alive = False
            (self.run_dir / f"{c.spec.name}.pid").unlink(missing_ok=True)
            if c._log_file is not None:
                c._log_file.close()
                c._log_file = None

    def _stop_leftovers(self) -> None:
        """Stop process groups a previous (killed) supervisor left in this state dir."""
        for pidfile in self.run_dir.glob("*.pid"):
            try:
                pid = int(pidfile.read_text().strip())
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
            except (OSError, ValueError):
                pidfile.unlink(missing_ok=True)
                continue
            if b"-m\0valun\0" in cmdline:
                log.warning("stopping leftover %s (pid %d) from an earlier run", pidfile.stem, pid)
                _signal_group(pid, signal.SIGTERM)
                for _ in range(50):
                    if not _running(pid):
                        break
                    time.sleep(0.1)
                _signal_group(pid, signal.SIGKILL)
            pidfile.unlink(missing_ok=True)

    # --- status ----------------------------------------------------------------------
    def rows(self) -> list[dict[str, Any]]:
        return [c.row() for c in self.children]

    def _publish_status(self, force: bool = False, state: str = "running") -> None:
        now = time.monotonic()
        periodic = now - self._last_print >= self.status_interval_s
        if not (force or self._dirty or periodic):
            return
        rows = self.rows()
        if self._dirty or force or periodic:
            self._write_status(rows)
        if periodic or force:
            print(format_table(rows), flush=True)
            self._last_print = now
        if self.status_bus is not None:
            from shared.messages import ServiceStatus

            counters = {"restarts": sum(c.restarts for c in self.children),
                        "alive": sum(c.alive for c in self.children),
                        "running": sum(c.state in ("running", "ready") for c in self.children)}
            msg = ServiceStatus("supervisor", socket.gethostname(), self.clock.now(), state, counters,
                                {"services": {r["name"]: {k: v for k, v in r.items() if k != "name"} for r in rows}})
            try:
                self.status_bus.publish_state(self.keys.status("supervisor"), msg)
            except Exception as exc:  # the router may be restarting
                log.debug("status publish failed: %s", exc)
        if self.on_status is not None:
            self.on_status(rows)
        self._dirty = False

    def _write_status(self, rows: list[dict[str, Any]] | None = None) -> None:
        doc = {"t_wall_s": time.time(), "t_mission_s": self.clock.now(), "clock": asdict(self.clock.state),
               "connect": self.connect, "services": rows if rows is not None else self.rows()}
        tmp = self.state_dir / "supervisor.json.tmp"
        tmp.write_text(json.dumps(doc, indent=1))
        tmp.replace(self.state_dir / "supervisor.json")


def _running(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _signal_group(pid: int | None, sig: int) -> None:
    if pid is None:
        return
    try:
        os.killpg(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def format_table(rows: list[dict[str, Any]]) -> str:
    w = max([14] + [len(r["name"]) for r in rows])
    head = f"{'service':<{w}} {'state':<8} {'alive':<5} {'pid':>7} {'restarts':>8}  where"
    lines = [head]
    for r in rows:
        lines.append(f"{r['name']:<{w}} {r['state']:<8} {'yes' if r['alive'] else 'no':<5} "
                     f"{r['pid'] or '-':>7} {r['restarts']:>8}  {r['where']}")
    return "\n".join(lines)

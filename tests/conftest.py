"""Shared fixtures: free loopback ports, a real Zenoh router process, service processes.

Integration tests start real processes (``python -m valun <command>``) against a
real router on 127.0.0.1 with multicast scouting off, so parallel runs never meet.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def eventually(pred, timeout_s: float = 10.0) -> bool:
    """Poll ``pred`` until true or ``timeout_s`` (loaded CI machines deliver late, never
    wrongly); returns the last result."""
    t_end = time.time() + timeout_s
    while time.time() < t_end:
        if pred():
            return True
        time.sleep(0.05)
    return bool(pred())


def wait_for(cond, timeout_s: float = 20.0, step_s: float = 0.05):
    """Poll ``cond`` until it returns something true (returned) or raise TimeoutError."""
    t_end = time.time() + timeout_s
    while time.time() < t_end:
        v = cond()
        if v:
            return v
        time.sleep(step_s)
    raise TimeoutError("condition not met")


def zenoh_refused(conf) -> bool:
    """True when the router refuses a Zenoh session opened with ``conf``."""
    import zenoh

    try:
        session = zenoh.open(conf)
    except zenoh.ZError:
        return True
    session.close()
    return False


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """A child process running a ``valun`` subcommand, output captured to a log file."""

    def __init__(self, args: list[str], env: dict[str, str], log_path: Path) -> None:
        self.args, self.log_path = args, log_path
        self._log = open(log_path, "wb")
        self.p = subprocess.Popen([sys.executable, "-m", "valun", *args], cwd=REPO, env=env,
                                  stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def wait_for(self, text: str, timeout_s: float = 30.0) -> None:
        t_end = time.time() + timeout_s
        while time.time() < t_end:
            if text in self.output():
                return
            if self.p.poll() is not None:
                raise RuntimeError(f"{self.args[0]} exited {self.p.returncode}:\n{self.output()[-3000:]}")
            time.sleep(0.05)
        raise TimeoutError(f"{self.args[0]}: no {text!r} within {timeout_s}s:\n{self.output()[-3000:]}")

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        if self.p.poll() is None:
            try:
                os.killpg(self.p.pid, sig)
            except ProcessLookupError:
                pass
            try:
                self.p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.p.pid, signal.SIGKILL)
                self.p.wait(5)
        self._log.close()
        return self.p.returncode

    def kill(self) -> None:
        self.stop(signal.SIGKILL)


class Services:
    """Starts ``valun`` subcommands wired to one router; stops them all at teardown."""

    def __init__(self, tmp: Path, endpoint: str) -> None:
        self.tmp, self.endpoint = tmp, endpoint
        self.procs: list[Proc] = []
        self.env = dict(os.environ)
        self.env.update({"VALUN_ZENOH_CONNECT": endpoint, "VALUN_ZENOH_MODE": "client",
                         "PYTHONUNBUFFERED": "1", "MAVLINK20": "1"})

    def start(self, *args: str, env: dict[str, str] | None = None, name: str | None = None) -> Proc:
        e = dict(self.env)
        e.update(env or {})
        log = self.tmp / f"{name or args[0]}-{len(self.procs)}.log"
        p = Proc(list(args), e, log)
        self.procs.append(p)
        return p

    def stop_all(self) -> None:
        for p in reversed(self.procs):
            p.stop()


@pytest.fixture
def router(tmp_path):
    """A real Zenoh router process on a free loopback port; yields its endpoint."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = Proc(["router", "--listen", endpoint], env, tmp_path / "router.log")
    p.wait_for("valun router ready", 30)
    yield endpoint
    p.stop()


@pytest.fixture
def services(tmp_path, router):
    s = Services(tmp_path, router)
    yield s
    s.stop_all()


@pytest.fixture
def bus(router):
    """An in-test Bus client connected to the router."""
    from shared.bus import Bus

    b = Bus(mode="client", connect=[router])
    yield b
    b.close()


@pytest.fixture(scope="session")
def scenario():
    """The embedded Valun Bay scenario (test modules may define their own)."""
    from shared.scenario import load_scenario

    return load_scenario()


@pytest.fixture(scope="session")
def potential(scenario):
    """The HEDAC potential on the Valun Bay grid (factorised once per session)."""
    from services.gcs.hedac import HedacPotential

    h = scenario.hedac
    return HedacPotential(scenario.grid, h.alpha, h.beta)

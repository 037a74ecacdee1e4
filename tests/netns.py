"""Hosts in Linux network namespaces for fault tests: a virtual LAN whose links can be
cut and degraded like the paper's radio and internet links.

Each host is a network namespace with one interface ``eth0`` (address
``10.203.<subnet>.<i+1>/24``, in host order) on a veth pair whose other end is plugged
into a bridge inside a private "hub" namespace. Nothing is added to the machine's own
namespace, so the test traffic never leaves this sandbox and parallel ``Network``\\ s
(even with the same subnet) never meet. Needs root and ``ip`` (iproute2).

Usage::

    import netns
    reason = netns.unavailable()          # None, or why namespaces cannot be used here
    if reason:
        pytest.skip(reason)
    with netns.Network(["land", "gcs", "uav1"]) as net:
        land = net.addr("land")                            # "10.203.1.1"
        router = net.valun("land", ["router", "--listen", f"tcp/{land}:7447"], tmp_path / "router.log")
        router.wait_for("valun router ready")
        env = {"VALUN_ZENOH_CONNECT": net.endpoint("land", 7447)}
        gcs = net.valun("gcs", ["gcs", "--scenario", "valun_bay"], tmp_path / "gcs.log", env=env)
        net.cut("uav1")                     # the UAV's radio link goes down (ip link set down)
        net.restore("uav1")
        with net.outage("uav1"):            # the same as a block
            time.sleep(5)
        net.degrade("land", loss_pct=30)    # lossy link, both directions
        net.degrade("land", delay_ms=200, jitter_ms=20)   # needs tc netem
        net.clear("land")

API (all on ``Network``):

- ``Network(hosts, subnet=1)``: a context manager; ``close()`` (also on ``__exit__``, on
  failure, and at interpreter exit) kills every process it started and deletes the
  namespaces. Namespaces left by a killed test run are removed at the next ``Network``.
- ``ns(host)``: namespace name; ``addr(host)``: IPv4 address; ``endpoint(host, port,
  proto="tcp")``: a Zenoh endpoint such as ``tcp/10.203.1.1:7447``.
- ``cmd(host, argv)``: argv prefixed to run inside the host (``ip netns exec``);
  ``run(host, argv)``: run it to completion (``subprocess.run``, output captured).
- ``popen(host, argv, log_path, env=None)``: a ``HostProc`` (stdout+stderr to
  ``log_path``, own process group, killed at close); ``valun(host, args, log_path,
  env=None)``: the same for ``python -m valun <args>`` from the repository, with
  ``PYTHONUNBUFFERED=1`` and ``MAVLINK20=1``. ``HostProc`` has ``wait_for(text,
  timeout_s)``, ``output()``, ``stop(sig=SIGTERM)``, ``kill()``, ``alive()``, ``.p``
  (the ``Popen``).
- ``cut(host)`` / ``restore(host)`` / ``outage(host)``: the host's link down and up again
  (the bridge end of its veth: the host sees NO-CARRIER and its packets are lost, its
  sockets stay open). ``link_up(host)`` tells which.
- ``degrade(host, loss_pct=0, delay_ms=0, jitter_ms=0)``: random loss and delay on the
  host's link, each direction. Uses ``tc netem`` where the kernel has it; otherwise loss
  falls back to nftables (``numgen random`` drop on each end's ingress; needs the
  ``nft`` tool) and delay raises ``ShapingUnavailable``. ``clear(host)`` undoes it.
  ``netns.loss_unavailable()`` / ``netns.delay_unavailable()`` say beforehand.

``joined_host(name)``: one namespace joined to the machine's own namespace by a veth pair
(``10.204.<n>.2`` inside, ``10.204.<n>.1`` on the machine), for putting one service of an
otherwise ordinary mission run (the router listening on 0.0.0.0) on the far side of a
link: yields a ``JoinedHost`` with ``ns``, ``host_addr``, ``prefix(port, env=None)`` (argv that
runs a command inside it connected to the router at ``host_addr:port``), ``cut()`` and
``restore()`` (the machine's end of the veth down / up).

What Zenoh does across an outage: TCP keeps retransmitting, so an outage shorter than
the link lease (``transport/link/tx/lease``, 10 s by default) loses nothing published
reliably with congestion control BLOCK; after a longer one both ends close the session
(liveliness tokens vanish, unsent data is lost) and a client reconnects on its own
about 1-4 s after the link returns. A mission test with accelerated time should set the
lease (``VALUN_ZENOH_CONFIG`` or ``Bus(extra=...)``) relative to the wall-time outage.
The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
from __future__ import annotations

import atexit
import contextlib
import functools
import itertools
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator, Sequence

REPO = Path(__file__).resolve().parent.parent
PREFIX = "vln"           # namespace names: vln<pid>x<n>-<host>; <pid> tells stale from live
_counter = itertools.count()
_open: list["Network"] = []


class ShapingUnavailable(RuntimeError):
    """The kernel or tools here cannot emulate this link degradation."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    res = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and res.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {res.stderr.strip()}")
    return res


@functools.lru_cache(maxsize=None)
def unavailable() -> str | None:
    """None when network namespaces can be used here, else the reason."""
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add)"
    if shutil.which("ip") is None:
        return "the ip tool (iproute2) is not installed"
    name = f"{PREFIX}{os.getpid()}probe"
    res = _ip("netns", "add", name, check=False)
    if res.returncode != 0:
        return f"ip netns add is not permitted here: {res.stderr.strip()}"
    try:
        res = _ip("-n", name, "link", "add", "v0", "type", "veth", "peer", "name", "v1", check=False)
        if res.returncode != 0:
            return f"veth pairs are not permitted here: {res.stderr.strip()}"
    finally:
        _ip("netns", "del", name, check=False)
    return None


@functools.lru_cache(maxsize=None)
def _netem_reason() -> str | None:
    if unavailable():
        return unavailable()
    if shutil.which("tc") is None:
        return "the tc tool (iproute2) is not installed"
    name = f"{PREFIX}{os.getpid()}netem"
    _ip("netns", "add", name)
    try:
        res = subprocess.run(["ip", "netns", "exec", name, "tc", "qdisc", "add", "dev", "lo", "root", "netem",
                              "delay", "1ms"], capture_output=True, text=True)
        if res.returncode != 0:
            return f"tc netem is not available in this kernel: {res.stderr.strip()}"
    finally:
        _ip("netns", "del", name, check=False)
    return None


def delay_unavailable() -> str | None:
    """None when link delay can be emulated (tc netem), else the reason."""
    return _netem_reason()


@functools.lru_cache(maxsize=None)
def loss_unavailable() -> str | None:
    """None when random link loss can be emulated (tc netem, or nftables), else why."""
    if _netem_reason() is None:
        return None
    if shutil.which("nft") is None:
        return f"{_netem_reason()}; and no nft tool for a loss fallback (apt-get install nftables)"
    return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale() -> None:
    """Delete namespaces left by test processes that no longer run."""
    res = _ip("netns", "list", check=False)
    for line in res.stdout.splitlines():
        name = line.split()[0] if line.strip() else ""
        m = re.match(rf"{PREFIX}(\d+)\D", name)
        if m and not _pid_alive(int(m.group(1))):
            _delete_namespace(name)


def _delete_namespace(name: str) -> None:
    """Kill whatever still runs inside (deleting a namespace does not), then delete it."""
    pids = _ip("netns", "pids", name, check=False).stdout.split()
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, ValueError):
            os.kill(int(pid), signal.SIGKILL)
    _ip("netns", "del", name, check=False)


class HostProc:
    """A process running inside a host namespace, output to a log file."""

    def __init__(self, host: str, argv: list[str], env: dict[str, str], log_path: Path) -> None:
        self.host, self.argv, self.log_path = host, argv, Path(log_path)
        self._log = open(self.log_path, "wb")
        self.p = subprocess.Popen(argv, cwd=REPO, env=env, stdout=self._log, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL, start_new_session=True)

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.p.poll() is None

    def wait_for(self, text: str, timeout_s: float = 30.0) -> None:
        t_end = time.time() + timeout_s
        while time.time() < t_end:
            if text in self.output():
                return
            if self.p.poll() is not None:
                raise RuntimeError(f"{self.host}: {self.argv} exited {self.p.returncode}:\n{self.output()[-3000:]}")
            time.sleep(0.05)
        raise TimeoutError(f"{self.host}: no {text!r} within {timeout_s}s:\n{self.output()[-3000:]}")

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int | None:
        if self.p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.p.pid, sig)
            try:
                self.p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.p.pid, signal.SIGKILL)
                self.p.wait(5)
        if not self._log.closed:
            self._log.close()
        return self.p.returncode

    def kill(self) -> None:
        self.stop(signal.SIGKILL)


class Network:
    """Hosts in namespaces on one virtual bridge; see the module docstring."""

    def __init__(self, hosts: Sequence[str], subnet: int = 1) -> None:
        reason = unavailable()
        if reason:
            raise RuntimeError(reason)
        if len(set(hosts)) != len(hosts) or not hosts:
            raise ValueError(f"host names must be unique and non-empty: {hosts}")
        if not 0 <= subnet <= 255 or len(hosts) > 250:
            raise ValueError("subnet 0..255, at most 250 hosts")
        for h in hosts:
            if not re.fullmatch(r"[A-Za-z0-9_-]{1,32}", h):
                raise ValueError(f"bad host name {h!r}")
        remove_stale()
        self.hosts = list(hosts)
        self.subnet = subnet
        self._tag = f"{PREFIX}{os.getpid()}x{next(_counter)}"
        self._hub = f"{self._tag}-hub"
        self._procs: list[HostProc] = []
        self._shaped: dict[str, str] = {}      # host -> "netem" | "nft"
        self._made: list[str] = []
        self._closed = False
        _open.append(self)
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    # --- construction ----------------------------------------------------------------
    def _build(self) -> None:
        _ip("netns", "add", self._hub)
        self._made.append(self._hub)
        _ip("-n", self._hub, "link", "set", "lo", "up")
        _ip("-n", self._hub, "link", "add", "br0", "type", "bridge")
        _ip("-n", self._hub, "link", "set", "br0", "up")
        for i, host in enumerate(self.hosts):
            ns = self.ns(host)
            _ip("netns", "add", ns)
            self._made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            # created straight inside the namespaces: no names in the machine's own
            _ip("link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name", self._port(host),
                "netns", self._hub)
            _ip("-n", self._hub, "link", "set", self._port(host), "master", "br0")
            _ip("-n", self._hub, "link", "set", self._port(host), "up")
            _ip("-n", ns, "addr", "add", f"{self.addr(host)}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    def _port(self, host: str) -> str:
        return f"p{self.hosts.index(host)}"

    # --- names ------------------------------------------------------------------------
    def ns(self, host: str) -> str:
        if host not in self.hosts:
            raise KeyError(f"no host {host!r} (hosts: {self.hosts})")
        return f"{self._tag}-{host}"

    def addr(self, host: str) -> str:
        return f"10.203.{self.subnet}.{self.hosts.index(host) + 1}"

    def endpoint(self, host: str, port: int, proto: str = "tcp") -> str:
        return f"{proto}/{self.addr(host)}:{port}"

    # --- processes ----------------------------------------------------------------------
    def cmd(self, host: str, argv: Sequence[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns(host), *argv]

    def run(self, host: str, argv: Sequence[str], timeout_s: float = 30.0,
            check: bool = False) -> subprocess.CompletedProcess:
        return subprocess.run(self.cmd(host, argv), capture_output=True, text=True, timeout=timeout_s,
                              check=check, cwd=REPO)

    def popen(self, host: str, argv: Sequence[str], log_path: Path | str,
              env: dict[str, str] | None = None) -> HostProc:
        e = dict(os.environ)
        e.update(env or {})
        p = HostProc(host, self.cmd(host, argv), e, Path(log_path))
        self._procs.append(p)
        return p

    def valun(self, host: str, args: Sequence[str], log_path: Path | str,
              env: dict[str, str] | None = None) -> HostProc:
        e = {"PYTHONUNBUFFERED": "1", "MAVLINK20": "1"}
        e.update(env or {})
        return self.popen(host, [sys.executable, "-m", "valun", *args], log_path, e)

    # --- links ------------------------------------------------------------------------------
    def cut(self, host: str) -> None:
        """The host's link goes down (like a radio out of range)."""
        _ip("-n", self._hub, "link", "set", self._port(self._check(host)), "down")

    def restore(self, host: str) -> None:
        _ip("-n", self._hub, "link", "set", self._port(self._check(host)), "up")

    def link_up(self, host: str) -> bool:
        out = _ip("-n", self._hub, "-o", "link", "show", self._port(self._check(host))).stdout
        return "state UP" in out or ",UP" in out.split(">")[0]

    @contextlib.contextmanager
    def outage(self, host: str) -> Iterator[None]:
        self.cut(host)
        try:
            yield
        finally:
            self.restore(host)

    def degrade(self, host: str, loss_pct: float = 0.0, delay_ms: float = 0.0, jitter_ms: float = 0.0) -> None:
        """Random loss (percent of packets) and delay on the host's link, both ways."""
        self._check(host)
        if not 0 <= loss_pct <= 100 or delay_ms < 0 or jitter_ms < 0:
            raise ValueError("loss_pct in 0..100, delays >= 0")
        self.clear(host)
        if _netem_reason() is None:
            spec: list[str] = []
            if delay_ms > 0:
                spec += ["delay", f"{delay_ms}ms"] + ([f"{jitter_ms}ms"] if jitter_ms > 0 else [])
            if loss_pct > 0:
                spec += ["loss", f"{loss_pct}%"]
            if not spec:
                return
            for ns, dev in ((self.ns(host), "eth0"), (self._hub, self._port(host))):
                self._tc(ns, "qdisc", "add", "dev", dev, "root", "netem", *spec)
            self._shaped[host] = "netem"
            return
        if delay_ms > 0 or jitter_ms > 0:
            raise ShapingUnavailable(f"link delay needs tc netem: {_netem_reason()}")
        if loss_pct <= 0:
            return
        if shutil.which("nft") is None:
            raise ShapingUnavailable(str(loss_unavailable()))
        # drop on each end's ingress: one table per namespace, chain bound to the device
        threshold = int(round(loss_pct))
        for ns, dev in ((self.ns(host), "eth0"), (self._hub, self._port(host))):
            rules = (f"table netdev valun_loss_{dev} {{\n"
                     f"  chain in {{ type filter hook ingress device \"{dev}\" priority 0; policy accept;\n"
                     f"    numgen random mod 100 < {threshold} drop\n  }}\n}}\n")
            res = subprocess.run(["ip", "netns", "exec", ns, "nft", "-f", "-"], input=rules,
                                 capture_output=True, text=True)
            if res.returncode != 0:
                raise ShapingUnavailable(f"nft: {res.stderr.strip()}")
        self._shaped[host] = "nft"

    def clear(self, host: str) -> None:
        """Undo ``degrade`` on the host's link."""
        kind = self._shaped.pop(self._check(host), None)
        for ns, dev in ((self.ns(host), "eth0"), (self._hub, self._port(host))):
            if kind == "netem":
                subprocess.run(["ip", "netns", "exec", ns, "tc", "qdisc", "del", "dev", dev, "root"],
                               capture_output=True)
            elif kind == "nft":
                subprocess.run(["ip", "netns", "exec", ns, "nft", "delete", "table", "netdev",
                                f"valun_loss_{dev}"], capture_output=True)

    def _tc(self, ns: str, *args: str) -> None:
        res = subprocess.run(["ip", "netns", "exec", ns, "tc", *args], capture_output=True, text=True)
        if res.returncode != 0:
            raise ShapingUnavailable(f"tc {' '.join(args)}: {res.stderr.strip()}")

    def _check(self, host: str) -> str:
        self.ns(host)
        return host

    # --- teardown -------------------------------------------------------------------------
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for p in reversed(self._procs):
            with contextlib.suppress(Exception):
                p.stop(timeout_s=5)
        for ns in reversed(self._made):
            _delete_namespace(ns)
        if self in _open:
            _open.remove(self)

    def __enter__(self) -> "Network":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class JoinedHost:
    """A namespace reachable from the machine over one veth pair (see ``joined_host``)."""

    def __init__(self, ns: str, veth: str, host_addr: str) -> None:
        self.ns, self.veth, self.host_addr = ns, veth, host_addr

    def prefix(self, router_port: int, env: dict[str, str] | None = None) -> list[str]:
        extra = [f"{k}={v}" for k, v in (env or {}).items()]
        return ["ip", "netns", "exec", self.ns, "env", f"VALUN_ZENOH_CONNECT=tcp/{self.host_addr}:{router_port}", *extra]

    def cut(self) -> None:
        _ip("link", "set", self.veth, "down")

    def restore(self) -> None:
        _ip("link", "set", self.veth, "up")


@contextlib.contextmanager
def joined_host(name: str) -> Iterator[JoinedHost]:
    """A namespace ``vln<pid>j<n>-<name>`` joined to the machine's namespace (module doc);
    deleted, with its veth, on exit."""
    remove_stale()
    n = next(_counter)
    tag = f"{os.getpid()}j{n}"
    ns, veth = f"{PREFIX}{tag}-{name}"[:40], f"vj{tag}"[:15]
    subnet = (os.getpid() + 37 * n) % 200 + 20
    _ip("netns", "add", ns)
    try:
        _ip("-n", ns, "link", "set", "lo", "up")
        _ip("link", "add", veth, "type", "veth", "peer", "name", "eth0", "netns", ns)
        _ip("addr", "add", f"10.204.{subnet}.1/30", "dev", veth)
        _ip("link", "set", veth, "up")
        _ip("-n", ns, "addr", "add", f"10.204.{subnet}.2/30", "dev", "eth0")
        _ip("-n", ns, "link", "set", "eth0", "up")
        yield JoinedHost(ns, veth, f"10.204.{subnet}.1")
    finally:
        _delete_namespace(ns)   # its end of the veth goes with it
        _ip("link", "del", veth, check=False)


@atexit.register
def _close_all() -> None:
    for net in list(_open):
        net.close()

"""The Docker backend of ``valun up``: the same plan as containers of one image through
the Docker SDK."""
from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

from services.supervisor.backend_process import format_table
from services.supervisor.liveliness import AliveWatch
from services.supervisor.plan import COMPOSE_DATA_DIR, Network, ServiceSpec, child_env
from shared.clock import MissionClock
from shared.keys import Keys

log = logging.getLogger("valun.up")

REPO_ROOT = Path(__file__).resolve().parents[2]


class BackendUnavailable(RuntimeError):
    pass


class DockerSupervisor:
    """Runs the same plan as containers of one image through the Docker SDK: a network
    where service names resolve, one data volume at /data, restart policy on-failure."""

    def __init__(self, plan: list[ServiceSpec], keys: Keys, clock: MissionClock, image: str, project: str,
                 host_connect: str, max_restarts: int = -1, stop_timeout_s: float = 10.0,
                 status_interval_s: float = 10.0, build: bool = False) -> None:
        self.plan, self.keys, self.clock, self.image, self.project = plan, keys, clock, image, project
        self.host_connect, self.max_restarts = host_connect, max_restarts
        self.stop_timeout_s, self.status_interval_s, self.build = stop_timeout_s, status_interval_s, build
        self.client = None
        self.containers: dict[str, Any] = {}
        self.watch: AliveWatch | None = None

    def connect_engine(self) -> None:
        try:
            import docker

            self.client = docker.from_env(timeout=10)
            self.client.ping()
        except Exception as exc:
            raise BackendUnavailable(
                f"no Docker engine reachable ({type(exc).__name__}: {exc}); start one or set DOCKER_HOST, "
                "or use --backend process") from exc

    def start(self) -> None:
        import docker
        from docker.types import EndpointConfig

        self.connect_engine()
        c = self.client
        try:
            c.images.get(self.image)
        except docker.errors.ImageNotFound:
            if not self.build:
                raise BackendUnavailable(f"image {self.image} not found: pass --build or run "
                                         f"`docker build -f deploy/Dockerfile -t {self.image} .`")
            log.info("building %s from deploy/Dockerfile", self.image)
            c.images.build(path=str(REPO_ROOT), dockerfile="deploy/Dockerfile",
                           tag=self.image, rm=True)
        netname, volname = f"{self.project}_default", f"{self.project}_valun-data"  # as compose names them
        nets = c.networks.list(names=[netname])
        net = nets[0] if nets else c.networks.create(netname, driver="bridge")
        if not c.volumes.list(filters={"name": volname}):
            c.volumes.create(volname)
        env = child_env(self.clock, Network.compose(0).router_connect, base={})
        policy = {"Name": "on-failure", "MaximumRetryCount": max(self.max_restarts, 0)}
        for spec in self.plan:
            name = f"{self.project}-{spec.name}"
            for old in c.containers.list(all=True, filters={"name": f"^{name}$"}):
                old.remove(force=True)
            kw: dict[str, Any] = dict(image=self.image, command=["valun", *spec.argv], name=name, environment=env,
                                      volumes={volname: {"bind": COMPOSE_DATA_DIR, "mode": "rw"}},
                                      restart_policy=policy, detach=True, init=True,
                                      labels={"valun.service": spec.name})
            if spec.share_network_with:
                kw["network_mode"] = f"container:{self.project}-{spec.share_network_with}"
            else:
                # the service name is its host name on the network, as in compose
                kw["network"] = net.name
                kw["networking_config"] = {net.name: EndpointConfig(c.api._version, aliases=[spec.name])}
                kw["ports"] = {p.split(":", 1)[1]: int(p.split(":", 1)[0]) for p in spec.ports}
            ctr = c.containers.create(**kw)
            ctr.start()
            self.containers[spec.name] = ctr
            log.info("%s: container %s started", spec.name, name)
            if spec.name == "router":
                time.sleep(1.0)
                self.watch = AliveWatch(self.keys, self.host_connect)
                self.watch.bus.publish_state(self.keys.clock, self.clock.state)

    def rows(self) -> list[dict[str, Any]]:
        out = []
        for spec in self.plan:
            ctr = self.containers.get(spec.name)
            state, restarts, pid = "pending", 0, None
            if ctr is not None:
                try:
                    ctr.reload()
                    state = ctr.status
                    restarts = int(ctr.attrs.get("RestartCount", 0))
                    pid = ctr.attrs.get("State", {}).get("Pid") or None
                except Exception:
                    state = "gone"
            out.append({"name": spec.name, "state": state, "pid": pid, "restarts": restarts, "where": spec.where,
                        "alive": bool(self.watch and self.watch.is_alive(spec)), "last_rc": None, "log": ""})
        return out

    def run(self, stop: threading.Event) -> None:
        try:
            while not stop.wait(self.status_interval_s):
                print(format_table(self.rows()), flush=True)
        finally:
            self.stop()

    def stop(self) -> None:
        for spec in reversed(self.plan):
            ctr = self.containers.pop(spec.name, None)
            if ctr is None:
                continue
            try:
                ctr.stop(timeout=int(self.stop_timeout_s))  # SIGTERM, SIGKILL after the timeout
                ctr.remove()
            except Exception as exc:
                log.warning("%s: stop failed: %s", spec.name, exc)
        if self.watch is not None:
            self.watch.close()
            self.watch = None

"""Secure deployment: the credentials bundles of deploy/make_credentials.py, and the plan
with every service on its own bundle's Zenoh configuration (``valun up --credentials``)."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, replace
from pathlib import Path

from services.supervisor.plan import REMOTE, ServiceSpec

LAND_ROUTER_BUNDLE = "land-router"
WORKSTATION_ROUTER_BUNDLE = "workstation-router"
SUPERVISOR_BUNDLE = "supervisor"


class CredentialsError(ValueError):
    """The credentials folder does not fit the plan (found before anything starts)."""


@dataclass(frozen=True)
class Credentials:
    """The ``--out`` folder of deploy/make_credentials.py (or its install dir): one bundle
    per Zenoh user, and ``MANIFEST.json``, which names each bundle's service and instance
    as deploy/topology.py defines them. A planned service's bundle is the one with its
    liveliness service and instance: topology.py stays the one place mapping services to
    users."""

    root: Path
    manifest: dict

    @classmethod
    def load(cls, path: str | Path) -> "Credentials":
        root = Path(path).resolve()
        mf = root / "MANIFEST.json"
        try:
            manifest = json.loads(mf.read_text())
        except FileNotFoundError:
            raise CredentialsError(f"{mf} not found: --credentials takes the --out folder of "
                                   "deploy/make_credentials.py (or the --install-dir it was made for)") from None
        except (OSError, ValueError) as exc:
            raise CredentialsError(f"cannot read {mf}: {exc}") from exc
        if not isinstance(manifest, dict) or not isinstance(manifest.get("bundles"), dict) \
                or not manifest.get("land_router"):
            raise CredentialsError(f"{mf} is not a manifest of deploy/make_credentials.py (no bundles/land_router)")
        inst = Path(manifest.get("install_dir") or root)
        # the configurations name their certificates by absolute path under the install dir
        if inst.resolve() != root and not (inst / LAND_ROUTER_BUNDLE).is_dir():
            raise CredentialsError(f"the bundles in {root} were made for --install-dir {inst} and their "
                                   f"configurations name files there: copy them to {inst} and pass "
                                   f"--credentials {inst}")
        return cls(root, manifest)

    @property
    def bundles(self) -> dict[str, dict]:
        return self.manifest["bundles"]

    @property
    def land_router(self) -> str:
        """The endpoint the land unit's clients connect to (``tls/<land host>:<port>``)."""
        return self.manifest["land_router"]

    def config(self, bundle: str) -> str:
        """Path of ``bundle``'s zenoh.json5, checked to exist and be readable."""
        path = self.root / bundle / "zenoh.json5"
        if bundle not in self.bundles or not path.is_file():
            raise CredentialsError(f"no {bundle!r} bundle in {self.root} (bundles: {sorted(self.bundles)})")
        if not os.access(path, os.R_OK):
            raise CredentialsError(f"{path} is not readable by uid {os.getuid()}: bundles are mode 0600, "
                                   "for the account that runs the services")
        return str(path)

    def bundle_for(self, spec: ServiceSpec) -> str:
        """The bundle (user) of a planned service: the role with its service and instance."""
        instance = "" if spec.alive_instance == "*" else spec.alive_instance
        found = [name for name, b in self.bundles.items()
                 if b.get("service") == spec.alive_service and str(b.get("instance", "")) == instance]
        if len(found) != 1:
            what = f"{spec.alive_service}" + (f" {instance}" if instance else "")
            users = sorted(n for n, b in self.bundles.items() if "service" in b)
            raise CredentialsError(
                f"{'no' if not found else 'more than one'} bundle for {spec.name} ({what}) in {self.root} "
                f"(service users: {users}): regenerate with deploy/make_credentials.py (--uavs/--uav-id for the "
                "UAVs, --simulation for the simulators) or leave it out (--only, --no-sim, --no-remote)")
        return found[0]

    def workstation_router(self, land_listen: list[str]) -> ServiceSpec:
        """The remote workstation's router (paper topology: it joins the land router over
        TLS as one user; the workstation's services are its loopback clients)."""
        cfg = self.config(WORKSTATION_ROUTER_BUNDLE)
        ws_listen = self.bundles[WORKSTATION_ROUTER_BUNDLE].get("listen", [])
        for a in ws_listen:
            for b in land_listen:
                if _endpoints_clash(a, b):
                    raise CredentialsError(
                        f"the workstation router would listen on {a}, which the land router's {b} already "
                        "takes on this machine: regenerate the credentials with --workstation-port <other port>, "
                        "or leave flow-fit out (--no-remote, --only)")
        return ServiceSpec(WORKSTATION_ROUTER_BUNDLE, ("router", "--config", cfg), REMOTE,
                           alive_service="", zenoh_config=cfg)

    def secure_plan(self, plan: list[ServiceSpec], mission: str) -> list[ServiceSpec]:
        """``plan`` with every service on its bundle's configuration, the land router on
        the TLS/ACL configuration, and the workstation router before the services that
        are its clients. Raises :class:`CredentialsError` for anything missing."""
        if self.manifest.get("mission") != mission:
            # the ACL names the mission's keys: another mission's services would be denied everything
            raise CredentialsError(f"the credentials in {self.root} are for mission {self.manifest.get('mission')!r}, "
                                   f"not {mission!r}: make them with --mission {mission}")
        self.config(SUPERVISOR_BUNDLE)
        land_cfg = self.config(LAND_ROUTER_BUNDLE)
        land_listen = self.bundles[LAND_ROUTER_BUNDLE].get("listen", [])
        ws_endpoints = set(self.bundles.get(WORKSTATION_ROUTER_BUNDLE, {}).get("listen", []))
        out: list[ServiceSpec] = []
        for spec in plan:
            if spec.name == "router":
                out.append(replace(spec, argv=("router", "--config", land_cfg), zenoh_config=land_cfg))
                continue
            bundle = self.bundle_for(spec)
            if self.bundles[bundle].get("connect") in ws_endpoints:  # a client of the workstation router
                if not any(s.name == WORKSTATION_ROUTER_BUNDLE for s in out):
                    out.append(self.workstation_router(land_listen))
                spec = replace(spec, needs=spec.needs + (WORKSTATION_ROUTER_BUNDLE,))
            out.append(replace(spec, zenoh_config=self.config(bundle)))
        return out


def _endpoints_clash(a: str, b: str) -> bool:
    """True when two listen endpoints (``proto/host:port``) cannot both bind on one host."""
    try:
        ha, pa = a.split("/", 1)[1].split("#")[0].rsplit(":", 1)
        hb, pb = b.split("/", 1)[1].split("#")[0].rsplit(":", 1)
    except (IndexError, ValueError):
        return False
    wildcard = ("0.0.0.0", "[::]", "::", "")
    return pa == pb and (ha == hb or ha in wildcard or hb in wildcard)

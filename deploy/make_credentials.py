#!/usr/bin/env python3
"""Create the certificates, credentials and Zenoh configurations of a new Valun
deployment (see deploy/README.md).

    python3 deploy/make_credentials.py --out secrets/bay-2025 \\
        --land-host land.valun.lan --land-ip 192.168.8.10 \\
        --public-host valun-land.example.org --uavs 2

writes into ``--out`` one folder ("bundle") per machine identity:

- ``ca/``: ``ca.pem`` (the deployment's certificate authority) and ``ca.key`` (keep it
  off the field machines; only needed to issue more certificates);
- ``land-router/``: ``zenoh.json5`` (TLS listener, user/password dictionary, access
  control from deploy/topology.py), ``router.pem``/``router.key`` (SAN: every land host
  name and address and the public name), ``users.txt``, ``ca.pem``;
- ``workstation-router/``: ``zenoh.json5`` for the remote workstation's router, joining
  the land router over TLS as user ``workstation`` and listening on loopback;
- one bundle per service user (``gateway``, ``gcs``, ``detector``, ``supervisor``,
  ``web``, ``observer``, ``uav-agent-N``, and with ``--simulation`` ``sea-sim``,
  ``sim-uav-N``): ``zenoh.json5`` (client: land router endpoint, CA, user/password);
  ``flow-fit``: client of the workstation router on loopback;
- ``MANIFEST.json``: users, roles (service and instance), hosts, endpoints and the
  command each service runs; ``valun up --credentials <out>`` reads it to give each
  service it starts its bundle.

Paths inside the configurations point to ``--install-dir/<bundle>/`` (default: the
output folder itself), so copy each bundle there on its machine and start the service
with ``VALUN_ZENOH_CONFIG=<install-dir>/<bundle>/zenoh.json5``.

Standard library plus the ``openssl`` command line tool (OpenSSL 1.1.1 or later).
Secret files are written with mode 0600.
"""
from __future__ import annotations

import argparse
import ipaddress
import json
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import topology  # noqa: E402  (deploy/topology.py, next to this script)

DEFAULT_PORT = 7447


class CredentialsError(RuntimeError):
    pass


# --- certificates (openssl CLI) --------------------------------------------------------
def _openssl(*args: str, cwd: Path | None = None) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise CredentialsError("the openssl command line tool is needed (apt-get install openssl)")
    res = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True)
    if res.returncode != 0:
        raise CredentialsError(f"openssl {args[0]} failed: {res.stderr.strip()}")


def _san(names: list[str]) -> str:
    out = []
    for n in names:
        try:
            ipaddress.ip_address(n)
            out.append(f"IP:{n}")
        except ValueError:
            out.append(f"DNS:{n}")
    return ",".join(out)


def make_ca(ca_dir: Path, mission: str, days: int) -> None:
    ca_dir.mkdir(parents=True, exist_ok=True)
    _openssl("req", "-x509", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", str(ca_dir / "ca.key"), "-out", str(ca_dir / "ca.pem"), "-days", str(days),
             "-subj", f"/O=Valun/CN=Valun {mission} deployment CA",
             "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign",
             "-addext", "subjectKeyIdentifier=hash")
    os.chmod(ca_dir / "ca.key", 0o600)


def make_server_cert(ca_dir: Path, out_dir: Path, names: list[str], days: int, stem: str = "router") -> None:
    """A TLS server certificate signed by the CA; the SAN lists every name and address
    clients connect to (rustls checks the connect host against it)."""
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        _openssl("req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
                 "-keyout", str(out_dir / f"{stem}.key"), "-out", str(t / "req.csr"),
                 "-subj", f"/O=Valun/CN={names[0]}")
        (t / "ext.cnf").write_text(
            "basicConstraints=critical,CA:FALSE\n"
            "keyUsage=critical,digitalSignature\n"
            "extendedKeyUsage=serverAuth\n"
            f"subjectAltName={_san(names)}\n"
            "subjectKeyIdentifier=hash\n"
            "authorityKeyIdentifier=keyid\n")
        _openssl("x509", "-req", "-in", str(t / "req.csr"), "-CA", str(ca_dir / "ca.pem"),
                 "-CAkey", str(ca_dir / "ca.key"), "-set_serial", "0x" + secrets.token_hex(16),
                 "-days", str(days), "-sha256", "-extfile", str(t / "ext.cnf"),
                 "-out", str(out_dir / f"{stem}.pem"))
    os.chmod(out_dir / f"{stem}.key", 0o600)


# --- Zenoh configurations ----------------------------------------------------------------
def land_router_config(mission: str, roles: list[topology.Role], listen: list[str], files: Path) -> dict:
    return {
        "mode": "router",
        "listen": {"endpoints": listen},
        # deployments name their routers; no multicast discovery on the field network
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"listen_certificate": str(files / "router.pem"),
                             "listen_private_key": str(files / "router.key")}},
            "auth": {"usrpwd": {"dictionary_file": str(files / "users.txt")}},
        },
        "access_control": topology.access_control(mission, roles),
    }


def workstation_router_config(connect: str, listen: list[str], files: Path, password: str) -> dict:
    """The remote workstation's router. Once a Zenoh node has user/password set it
    also demands them from whoever connects to it, so its local services have their own
    users in its dictionary (``users.txt``)."""
    return {
        "mode": "router",
        "listen": {"endpoints": listen},
        # keep retrying the land router while the internet link is down
        "connect": {"endpoints": [connect], "timeout_ms": -1, "exit_on_failure": False},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"root_ca_certificate": str(files / "ca.pem")}},
            "auth": {"usrpwd": {"user": topology.WORKSTATION_USER, "password": password,
                                "dictionary_file": str(files / "users.txt")}},
        },
    }


def client_config(connect: str, files: Path | None, user: str | None, password: str | None) -> dict:
    conf: dict = {"mode": "client", "connect": {"endpoints": [connect]},
                  "scouting": {"multicast": {"enabled": False}}}
    transport: dict = {}
    if files is not None:
        transport["link"] = {"tls": {"root_ca_certificate": str(files / "ca.pem")}}
    if user is not None:
        transport["auth"] = {"usrpwd": {"user": user, "password": password}}
    if transport:
        conf["transport"] = transport
    return conf


def _write_json5(path: Path, conf: dict, comment: str, secret: bool) -> None:
    text = "".join(f"// {line}\n" for line in comment.splitlines()) + json.dumps(conf, indent=2) + "\n"
    path.write_text(text)
    if secret:
        os.chmod(path, 0o600)


def _endpoint(host: str, port: int, proto: str = "tls") -> str:
    try:
        if ipaddress.ip_address(host).version == 6:
            host = f"[{host}]"
    except ValueError:
        pass
    return f"{proto}/{host}:{port}"


def generate(out: Path, mission: str, uav_ids: list[int], land_names: list[str], public_names: list[str],
             port: int = DEFAULT_PORT, listen_address: str = "0.0.0.0", workstation_port: int = DEFAULT_PORT,
             install_dir: Path | None = None, simulation: bool = False, days: int = 825,
             force: bool = False) -> dict:
    """Write every bundle of a deployment into ``out``; returns the manifest."""
    if not land_names:
        raise CredentialsError("give at least one --land-host or --land-ip")
    out = out.resolve()
    inst = install_dir if install_dir is not None else out
    if not inst.is_absolute():
        raise CredentialsError(f"--install-dir must be absolute, got {inst}")
    if out.exists() and any(out.iterdir()) and not force:
        raise CredentialsError(f"{out} is not empty (use --force to replace a deployment's credentials)")
    if out.exists() and force:
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    try:
        return _write_bundles(out, inst, mission, uav_ids, land_names, public_names, port, listen_address,
                              workstation_port, simulation, days)
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)  # never leave half a deployment behind
        raise


def _write_bundles(out: Path, inst: Path, mission: str, uav_ids: list[int], land_names: list[str],
                   public_names: list[str], port: int, listen_address: str, workstation_port: int,
                   simulation: bool, days: int) -> dict:
    roles = topology.roles(mission, uav_ids, simulation)
    idents = topology.identities(roles)
    passwords = {i.user: secrets.token_urlsafe(24) for i in idents}
    # users of the workstation router (its local services), distinct from the land router's
    local_passwords = {r.user: secrets.token_urlsafe(24) for r in roles if r.host == topology.WORKSTATION}
    land_connect = _endpoint(land_names[0], port)
    public_connect = _endpoint((public_names or land_names)[0], port)

    make_ca(out / "ca", mission, days)
    ca_pem = (out / "ca" / "ca.pem").read_bytes()

    def bundle(name: str) -> Path:
        d = out / name
        d.mkdir(mode=0o700)
        (d / "ca.pem").write_bytes(ca_pem)
        return d

    manifest: dict = {"mission": mission, "uav_ids": uav_ids, "install_dir": str(inst),
                      "land_router": land_connect, "public_endpoint": public_connect, "bundles": {}}

    d = bundle("land-router")
    make_server_cert(out / "ca", d, _unique(land_names + public_names), days)
    (d / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in passwords.items()))
    os.chmod(d / "users.txt", 0o600)
    listen = [_endpoint(listen_address, port)]
    _write_json5(d / "zenoh.json5", land_router_config(mission, roles, listen, inst / "land-router"),
                 f"Valun land unit router, mission {mission}: `valun router --config {inst}/land-router/zenoh.json5`\n"
                 "Generated by deploy/make_credentials.py from deploy/topology.py; do not edit by hand.", False)
    manifest["bundles"]["land-router"] = {"host": topology.LAND, "listen": listen,
                                          "command": f"valun router --config {inst}/land-router/zenoh.json5"}

    ws_listen = [_endpoint("127.0.0.1", workstation_port, "tcp")]
    if any(r.host == topology.WORKSTATION for r in roles):
        d = bundle("workstation-router")
        (d / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in local_passwords.items()))
        os.chmod(d / "users.txt", 0o600)
        _write_json5(d / "zenoh.json5",
                     workstation_router_config(public_connect, ws_listen, inst / "workstation-router",
                                               passwords[topology.WORKSTATION_USER]),
                     f"Valun remote workstation router: joins {public_connect} as user {topology.WORKSTATION_USER}.\n"
                     "Generated by deploy/make_credentials.py; do not edit by hand.", True)
        manifest["bundles"]["workstation-router"] = {
            "host": topology.WORKSTATION, "user": topology.WORKSTATION_USER, "listen": ws_listen,
            "connect": public_connect,
            "command": f"valun router --config {inst}/workstation-router/zenoh.json5"}

    for r in roles:
        d = bundle(r.user)
        if r.host == topology.WORKSTATION:
            # behind the workstation router on loopback; the land router sees user "workstation"
            conf = client_config(ws_listen[0], None, r.user, local_passwords[r.user])
            user = topology.WORKSTATION_USER
        else:
            conf = client_config(land_connect, inst / r.user, r.user, passwords[r.user])
            user = r.user
        cfg = inst / r.user / "zenoh.json5"
        _write_json5(d / "zenoh.json5", conf,
                     f"Valun {r.service} ({r.user}) on the {r.host} host: VALUN_ZENOH_CONFIG={cfg} {r.command}\n"
                     "Generated by deploy/make_credentials.py; do not edit by hand.", True)
        # service + instance: how `valun up --credentials` finds each planned service's bundle
        manifest["bundles"][r.user] = {"host": r.host, "service": r.service, "instance": r.instance, "user": user,
                                       "connect": conf["connect"]["endpoints"][0],
                                       "writes": list(r.writes), "reads": list(r.reads),
                                       "command": f"VALUN_ZENOH_CONFIG={cfg} {r.command}"}
    (out / "MANIFEST.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def _unique(items: list[str]) -> list[str]:
    return list(dict.fromkeys(items))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, type=Path, help="output folder (must be empty or new)")
    ap.add_argument("--mission", default="valun_bay", help="mission (scenario) name, the key space root")
    ap.add_argument("--uavs", type=int, default=2, help="number of UAVs (ids 1..N)")
    ap.add_argument("--uav-id", type=int, action="append", default=None, help="explicit UAV id (repeatable)")
    ap.add_argument("--land-host", action="append", default=[], help="land router DNS name on the local network")
    ap.add_argument("--land-ip", action="append", default=[], help="land router address on the local network")
    ap.add_argument("--public-host", action="append", default=[],
                    help="name or address the remote workstation reaches the land router at (internet)")
    ap.add_argument("--port", type=int, default=DEFAULT_PORT, help="land router TLS port")
    ap.add_argument("--listen-address", default="0.0.0.0", help="address the land router listens on")
    ap.add_argument("--workstation-port", type=int, default=DEFAULT_PORT,
                    help="loopback port of the workstation router for its local services")
    ap.add_argument("--install-dir", type=Path, default=None,
                    help="where the bundles will live on the machines (default: --out)")
    ap.add_argument("--simulation", action="store_true", help="also users for the sea and vehicle simulators")
    ap.add_argument("--days", type=int, default=825, help="certificate validity")
    ap.add_argument("--force", action="store_true", help="replace an existing deployment in --out")
    args = ap.parse_args(argv)
    uav_ids = args.uav_id or list(range(1, args.uavs + 1))
    try:
        manifest = generate(args.out, args.mission, uav_ids, args.land_host + args.land_ip, args.public_host,
                            args.port, args.listen_address, args.workstation_port, args.install_dir,
                            args.simulation, args.days, args.force)
    except CredentialsError as exc:
        print(f"make_credentials: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {len(manifest['bundles'])} bundles to {args.out.resolve()} "
          f"(land router {manifest['land_router']}, public {manifest['public_endpoint']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

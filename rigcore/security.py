"""A secured bus: certificates (``rig certs``), the Zenoh TLS and user/password settings of each process,
and the router's access control (docs/architecture.md, "Securing the bus").

Off by default: on one machine the bus is plain TCP on loopback. ``[bus.security]``
(:class:`rigcore.config.BusSecurity`) turns on TLS with a CA of the rig's own (mutual TLS: the router
refuses a client without a certificate of that CA and knows it by its common name), user/password
authentication, and the router's access control: each role may put only its own keys
(:data:`PUTS`), every known role may read the rig's keys, and nothing else is allowed -- neither an
identity the policy does not name nor any key outside ``rig/**`` (Zenoh's admin space).

Every process presents its own role's identity: the service's name (``controller``, ``vehicle``, ...),
``orchestrator`` for a run's orchestrator attached to another router, ``router`` for the router it
hosts. No secret is ever a setting: the password is read from a file or an environment variable when
the session opens, and goes only into Zenoh's in-memory configuration.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import re
import secrets
import shutil
import stat
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from .config import REPO_ROOT, BusSecurity, ConfigError

log = logging.getLogger(__name__)

ROLES = ("router", "orchestrator", "controller", "vehicle", "mocap", "logger", "viz", "nxt_emulator", "qtm_emulator",
         "agent")
"""Every process of the rig that joins the bus: one certificate, one user, one policy each."""

ROLE = re.compile(r"^[a-z][a-z0-9_]{0,31}$")
"""A role name: a certificate's common name and a user name."""

PUTS: dict[str, tuple[str, ...]] = {
    "orchestrator": ("rig/*/orchestrator/**", "rig/*/clock/**"),
    "controller": ("rig/*/controller/**",),
    "vehicle": ("rig/*/vehicle/**",),
    "mocap": ("rig/*/mocap/**",),
    "logger": ("rig/*/logger/**",),
    "viz": ("rig/*/viz/**",),
    "nxt_emulator": ("rig/*/vehicle/truth",),
    "qtm_emulator": (),
    "agent": ("rig/*/agent/**",),
}
"""The keys each role may put (and delete) on the router; nobody else may. So only the controller's
identity commands the vehicle (``controller/command``) and only the orchestrator's controls the run
and stops it (``orchestrator/control``, ``orchestrator/estop``); the brick emulator stands in for the
plant and publishes its truth."""

TOKENS: dict[str, tuple[str, ...]] = {role: (f"rig/*/alive/{role}",) for role in PUTS}
"""The liveliness token each role may declare (the orchestrator's carries its run id)."""
TOKENS["orchestrator"] = ("rig/*/alive/orchestrator/**",)
TOKENS["agent"] = ("rig/*/alive/agent/*/*",)
QUERYABLES: dict[str, tuple[str, ...]] = {"orchestrator": ("rig/*/orchestrator/offer",)}
"""What a role may answer queries on: the orchestrator offers its run to the agents of other hosts."""

READ_KEYS = ("rig/**",)
"""What every known role may subscribe to, query, and receive."""

_READS = ("declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query")
_RECEIVES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
             "declare_liveliness_subscriber", "liveliness_query")

CA_FILES = ("ca.pem", "ca.key")
PASSWORDS_FILE = "passwords"
ROUTER_HOSTS = ("127.0.0.1", "::1", "localhost")
"""The router's certificate names these (its ``subjectAltName``); ``rig certs --host`` adds others."""


def substitute(text: str, role: str) -> str:
    return text.replace("{role}", role)


def certs_dir(sec: BusSecurity) -> Path:
    d = Path(sec.certs_dir)
    return d if d.is_absolute() else REPO_ROOT / d


def _path(sec: BusSecurity, name: str, role: str) -> Path:
    p = Path(substitute(name, role))
    return p if p.is_absolute() else certs_dir(sec) / p


def _existing(p: Path, key: str) -> str:
    try:
        st = p.stat()
    except OSError as exc:
        raise ConfigError(f"bus.security.{key}: {p}: {exc.strerror} (make the rig's with: rig certs DIR)") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"bus.security.{key}: {p}: not a regular file")
    return str(p)


@dataclass(frozen=True)
class Identity:
    """The files and user of one role, checked to exist."""

    role: str
    ca: str | None = None
    cert: str | None = None
    key: str | None = None
    user: str | None = None


def identity(sec: BusSecurity, role: str) -> Identity:
    """The TLS files and user name of ``role`` (``ConfigError`` naming a file that is not there)."""
    if not ROLE.fullmatch(role):
        raise ConfigError(f"role {role!r}: 1-32 lowercase letters, digits or '_', starting with a letter")
    ca = cert = key = None
    if sec.tls:
        ca = _existing(_path(sec, sec.ca_file, role), "ca_file")
        if sec.mtls or role == "router":
            cert = _existing(_path(sec, sec.cert_file, role), "cert_file")
            key = _existing(_path(sec, sec.key_file, role), "key_file")
    return Identity(role, ca, cert, key, substitute(sec.user, role) if sec.usrpwd else None)


def password(sec: BusSecurity, user: str, role: str) -> str:
    """``user``'s password: from ``password_env`` or its line of ``password_file``; ``ConfigError`` naming
    where it was looked for, never the password."""
    if sec.password_env:
        name = substitute(sec.password_env, role)
        value = os.environ.get(name)
        if not value:
            raise ConfigError(f"bus.security.password_env: the environment variable {name} is not set")
        return value
    p = _path(sec, sec.password_file, role)
    try:
        text = p.read_text(encoding="utf-8")
        mode = p.stat().st_mode
    except (OSError, UnicodeError) as exc:
        raise ConfigError(f"bus.security.password_file: {p}: {getattr(exc, 'strerror', None) or exc}") from None
    if mode & 0o077:
        log.warning("bus.security.password_file: %s is readable by others (chmod 600 it)", p)
    for line in text.splitlines():
        name, sep, value = line.partition(":")
        if sep and name == user and value:
            return value
    raise ConfigError(f"bus.security.password_file: {p} has no line for user {user!r}")


def tls_endpoint(endpoint: str, sec: BusSecurity) -> str:
    """``tcp/HOST:PORT`` as ``tls/HOST:PORT`` when TLS is on (what ``scenario run`` hands its services is
    its router's ``tcp/`` spelling); other endpoints as they are."""
    if sec.tls and endpoint.startswith("tcp/"):
        return "tls/" + endpoint[4:]
    return endpoint


def client_settings(sec: BusSecurity, role: str) -> dict[str, Any]:
    """Zenoh configuration paths and values of a client presenting ``role`` (the password included:
    they go into Zenoh's in-memory configuration only)."""
    out: dict[str, Any] = {}
    ident = identity(sec, role)
    if sec.tls:
        tls: dict[str, Any] = {"root_ca_certificate": ident.ca, "verify_name_on_connect": True}
        if sec.mtls:
            # the client sends its certificate only with enable_mtls on its own side too
            tls.update(enable_mtls=True, connect_certificate=ident.cert, connect_private_key=ident.key)
        out["transport/link/tls"] = tls
    if sec.usrpwd:
        assert ident.user is not None
        out["transport/auth/usrpwd"] = {"user": ident.user, "password": password(sec, ident.user, role)}
    return out


def router_settings(sec: BusSecurity) -> dict[str, Any]:
    """Zenoh configuration paths and values of the rig's router (role ``router``)."""
    out: dict[str, Any] = {}
    ident = identity(sec, "router")
    if sec.tls:
        out["transport/link/tls"] = {"root_ca_certificate": ident.ca, "listen_certificate": ident.cert,
                                     "listen_private_key": ident.key, "enable_mtls": sec.mtls}
    if sec.usrpwd:
        name = sec.dictionary_file or sec.password_file
        if not name:
            raise ConfigError("bus.security.dictionary_file: the router needs the user:password lines of every "
                              "user (with password_env, give dictionary_file)")
        out["transport/auth/usrpwd"] = {"dictionary_file": _existing(_path(sec, name, "router"),
                                                                     "dictionary_file" if sec.dictionary_file
                                                                     else "password_file")}
    if sec.access_control and sec.enabled:
        out["access_control"] = access_control(sec)
    return out


def subject(sec: BusSecurity, role: str) -> dict[str, Any]:
    """The ACL subject of ``role``: its certificate's common name and/or its user name (both must match)."""
    out: dict[str, Any] = {"id": role}
    if sec.tls and sec.mtls:
        out["cert_common_names"] = [role]
    if sec.usrpwd:
        out["usernames"] = [substitute(sec.user, role)]
    return out


def access_control(sec: BusSecurity) -> dict[str, Any]:
    """The router's ``access_control``: default deny; every role of :data:`PUTS` may read ``rig/**`` and
    receive what is routed to it, put on its own keys and declare its own liveliness token."""
    rules: list[dict[str, Any]] = [
        {"id": "read", "permission": "allow", "flows": ["ingress"], "messages": list(_READS),
         "key_exprs": list(READ_KEYS)},
        {"id": "receive", "permission": "allow", "flows": ["egress"], "messages": list(_RECEIVES),
         "key_exprs": list(READ_KEYS)},
    ]
    policies = []
    for role, keys in PUTS.items():
        own = [f"alive-{role}"]
        rules.append({"id": f"alive-{role}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["liveliness_token"], "key_exprs": list(TOKENS[role])})
        if keys:
            rules.append({"id": f"put-{role}", "permission": "allow", "flows": ["ingress"],
                          "messages": ["put", "delete"], "key_exprs": list(keys)})
            own.append(f"put-{role}")
        if role in QUERYABLES:
            rules.append({"id": f"answer-{role}", "permission": "allow", "flows": ["ingress"],
                          "messages": ["declare_queryable", "reply"], "key_exprs": list(QUERYABLES[role])})
            own.append(f"answer-{role}")
        policies.append({"id": role, "rules": ["read", "receive", *own], "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": [subject(sec, role) for role in PUTS], "policies": policies}


# -- rig certs ---------------------------------------------------------------------------------------------

CERT_DAYS = 825
"""Validity of the certificates ``rig certs`` makes [days] (the CA's: ten years)."""


def cert_files(roles: Iterable[str] = ROLES) -> list[str]:
    """The file names ``rig certs`` writes."""
    return [*CA_FILES, *(f"{r}{ext}" for r in roles for ext in (".pem", ".key")), PASSWORDS_FILE]


def _openssl() -> str:
    exe = shutil.which("openssl") or ("/usr/bin/openssl" if os.access("/usr/bin/openssl", os.X_OK) else None)
    if exe is None:
        raise ConfigError("rig certs: openssl is not installed (it makes the keys and certificates)")
    return exe


def _run(exe: str, *args: str) -> None:
    proc = subprocess.run([exe, *args], capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=60)
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise ConfigError(f"rig certs: openssl {args[0]} failed: {tail}")


def _san(hosts: Iterable[str]) -> str:
    names = []
    for h in hosts:
        try:
            names.append(f"IP:{ipaddress.ip_address(h)}")
        except ValueError:
            if not re.fullmatch(r"[A-Za-z0-9]([A-Za-z0-9.-]{0,251}[A-Za-z0-9])?", h):
                raise ConfigError(f"rig certs --host {h!r}: not an IP address or a host name") from None
            names.append(f"DNS:{h}")
    return ",".join(dict.fromkeys(names))


def _issue(exe: str, work: Path, ca_pem: Path, ca_key: Path, role: str, hosts: Iterable[str] | None, days: int) -> None:
    """``<role>.key`` and ``<role>.pem`` (common name ``role``, signed by the CA) in ``work``."""
    ext = work / f"{role}.ext"
    lines = ["basicConstraints=critical,CA:FALSE", "keyUsage=critical,digitalSignature",
             "extendedKeyUsage=serverAuth,clientAuth"]
    if hosts:
        lines.append(f"subjectAltName={_san(hosts)}")
    ext.write_text("\n".join(lines) + "\n")
    key, csr = work / f"{role}.key", work / f"{role}.csr"
    _run(exe, "req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", str(key),
         "-out", str(csr), "-subj", f"/CN={role}")
    os.chmod(key, 0o600)
    _run(exe, "x509", "-req", "-in", str(csr), "-CA", str(ca_pem), "-CAkey", str(ca_key), "-set_serial",
         f"0x{secrets.token_hex(16)}", "-days", str(days), "-extfile", str(ext), "-out", str(work / f"{role}.pem"))
    csr.unlink()
    ext.unlink()


def make_certs(directory: str | Path, *, force: bool = False, hosts: Iterable[str] = (), days: int = CERT_DAYS,
               roles: Iterable[str] = ROLES) -> list[Path]:
    """A CA (``ca.pem``, ``ca.key``) and, per role, a key and a certificate signed by it with the role as
    common name (``<role>.key``, ``<role>.pem``), and ``passwords`` (a random password per role, as
    ``user:password`` lines); keys and passwords 0600, the directory 0700 when made here.

    The router's certificate names 127.0.0.1, ::1, localhost and ``hosts`` (the addresses clients reach
    it at). Existing files are refused unless ``force``; nothing is written unless everything was made
    (the files are made in a private directory inside ``directory``, then moved). ``ConfigError`` on an
    unwritable directory, a missing openssl or a failure of it. Returns the files written."""
    roles = tuple(roles)
    for r in roles:
        if not ROLE.fullmatch(r):
            raise ConfigError(f"rig certs: role {r!r}: 1-32 lowercase letters, digits or '_'")
    exe = _openssl()
    out = Path(directory)
    names = cert_files(roles)
    existing = [n for n in names if (out / n).exists() or (out / n).is_symlink()]
    if existing and not force:
        raise ConfigError(f"rig certs: {out / existing[0]} exists ({len(existing)} of the files are there): "
                          "refusing to overwrite; --force makes a new CA and replaces them all")
    router_hosts = (*ROUTER_HOSTS, *hosts)
    _san(router_hosts)  # a bad --host before anything is made
    try:
        out.mkdir(parents=True, exist_ok=True, mode=0o700)
        work = Path(tempfile.mkdtemp(prefix=".rig-certs-", dir=out))
    except OSError as exc:
        raise ConfigError(f"rig certs: {out}: cannot write there: {exc.strerror or exc}") from None
    try:
        ca_pem, ca_key = work / "ca.pem", work / "ca.key"
        _run(exe, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", str(ca_key), "-out", str(ca_pem), "-days", "3650", "-subj", "/CN=trailer-rig CA",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign")
        os.chmod(ca_key, 0o600)
        for role in roles:
            _issue(exe, work, ca_pem, ca_key, role, router_hosts if role == "router" else None, days)
        pw = work / PASSWORDS_FILE
        fd = os.open(pw, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.writelines(f"{r}:{secrets.token_urlsafe(24)}\n" for r in roles)
        for n in names:
            os.chmod(work / n, 0o600 if n.endswith(".key") or n == PASSWORDS_FILE else 0o644)
        written = []
        for n in names:
            os.replace(work / n, out / n)
            written.append(out / n)
        return written
    except OSError as exc:
        raise ConfigError(f"rig certs: {exc.filename or out}: {exc.strerror or exc}") from None
    finally:
        shutil.rmtree(work, ignore_errors=True)


def issue(directory: str | Path, role: str, days: int = CERT_DAYS) -> Path:
    """One more certificate signed by the CA in ``directory`` (``<role>.key``, ``<role>.pem``): another
    machine's copy of a role, or (tests) an identity the access control does not know. Returns the
    certificate."""
    if not ROLE.fullmatch(role):
        raise ConfigError(f"role {role!r}: 1-32 lowercase letters, digits or '_'")
    out = Path(directory)
    work = Path(tempfile.mkdtemp(prefix=".rig-certs-", dir=out))
    try:
        _issue(_openssl(), work, out / "ca.pem", out / "ca.key", role, None, days)
        for ext in (".key", ".pem"):
            os.replace(work / f"{role}{ext}", out / f"{role}{ext}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return out / f"{role}.pem"

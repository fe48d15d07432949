"""Three Linux network namespaces on one bridge: the machines of a multi-host test (and its bench).

``hub`` holds a bridge with 10.231.0.1/24 (the router's machine, and the orchestrator's); ``ctl`` and
``veh`` each hold one end of a veth pair whose other end is on the bridge (10.231.0.2 and .3). Every
address lives only inside these namespaces; loopback is up in each. Needs root (``ip netns``);
:func:`lab` raises :class:`Unavailable` with the reason where namespaces are not permitted.
"""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

REPO = Path(__file__).resolve().parent.parent
SUBNET = "10.231.0"
HUB_IP = f"{SUBNET}.1"
TOPOLOGY = """version = 1
orchestrator = "hub"
[processes]
logger = { host = "hub" }
viz = { host = "hub" }
controller = { host = "ctl" }
vehicle = { host = "veh" }
mocap = { host = "veh" }
"""
"""The machines' topology of the test and the bench: the router's namespace runs the orchestrator, logger
and viz; ``ctl`` the controller; ``veh`` the vehicle and the mocap."""


class Unavailable(RuntimeError):
    """Network namespaces cannot be made here (not root, no ``ip``, a container without the right)."""


@dataclass
class Lab:
    """The namespaces' names by role and their addresses."""

    ns: dict[str, str]
    ip: dict[str, str]

    def argv(self, role: str, argv: list[str]) -> list[str]:
        """``argv`` run inside ``role``'s namespace."""
        return ["ip", "netns", "exec", self.ns[role], *argv]

    def popen(self, role: str, argv: list[str], cwd: Path, **kw) -> subprocess.Popen:
        env = dict(os.environ, PYTHONPATH=str(REPO), OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        return subprocess.Popen(self.argv(role, argv), cwd=cwd, env=env, start_new_session=True, **kw)


def _ip(*args: str) -> None:
    try:
        out = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise Unavailable(f"ip {' '.join(args)}: {exc}") from None
    if out.returncode != 0:
        raise Unavailable(f"ip {' '.join(args)}: {out.stderr.strip() or out.returncode}")


@contextlib.contextmanager
def lab(tag: str | None = None) -> Iterator[Lab]:
    """The three namespaces, removed (with their links) on exit."""
    if os.geteuid() != 0:
        raise Unavailable("network namespaces need root")
    tag = tag or str(os.getpid())
    ns = {role: f"rigt-{role}-{tag}" for role in ("hub", "ctl", "veh")}
    ip = {"hub": HUB_IP, "ctl": f"{SUBNET}.2", "veh": f"{SUBNET}.3"}
    made: list[str] = []
    try:
        for role, name in ns.items():
            _ip("netns", "add", name)
            made.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        _ip("-n", ns["hub"], "link", "add", "br0", "type", "bridge")
        _ip("-n", ns["hub"], "addr", "add", f"{HUB_IP}/24", "dev", "br0")
        _ip("-n", ns["hub"], "link", "set", "br0", "up")
        for role in ("ctl", "veh"):
            near, far = f"{role}0", f"{role}1"
            _ip("-n", ns["hub"], "link", "add", near, "type", "veth", "peer", "name", far, "netns", ns[role])
            _ip("-n", ns["hub"], "link", "set", near, "master", "br0")
            _ip("-n", ns["hub"], "link", "set", near, "up")
            _ip("-n", ns[role], "addr", "add", f"{ip[role]}/24", "dev", far)
            _ip("-n", ns[role], "link", "set", far, "up")
        yield Lab(ns, ip)
    finally:
        for name in made:
            subprocess.run(["ip", "netns", "del", name], capture_output=True)


def wait_line(proc: subprocess.Popen, pattern: str, timeout_s: float, sink: list[str]) -> re.Match:
    """The first line of ``proc``'s output (a pipe) matching ``pattern``; the lines read go to ``sink``,
    and a thread keeps draining it afterwards. ``TimeoutError`` with the output when it does not come."""
    found: list[re.Match] = []
    event = threading.Event()
    rx = re.compile(pattern)

    def drain() -> None:
        for raw in proc.stdout:
            line = raw.decode(errors="replace") if isinstance(raw, bytes) else raw
            sink.append(line)
            if not found and (m := rx.search(line)):
                found.append(m)
                event.set()
        event.set()

    threading.Thread(target=drain, daemon=True).start()
    if not event.wait(timeout_s) or not found:
        raise TimeoutError(f"no line matching {pattern!r} within {timeout_s} s:\n{''.join(sink[-20:])}")
    return found[0]


def stop(proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
    """SIGTERM the process group, SIGKILL after ``timeout_s``; its exit code."""
    from rigcore.service import reap_groups, terminate_groups

    terminate_groups([proc])
    reap_groups([proc], timeout_s)
    return proc.returncode


PY = sys.executable

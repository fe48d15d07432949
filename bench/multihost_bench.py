"""A lockstep run across three machines (network namespaces, bench/netns.py) against the same on loopback.

Three ways to run ``tests/data/short_reverse.toml`` in lockstep, interleaved, ``REPEATS`` times each:

- ``single_host``: ``scenario run`` as usual, every process its subprocess, its own router on loopback;
- ``agents_loopback``: the multi-host topology (controller on host ``ctl``, vehicle and mocap on ``veh``)
  with both agents and the router on this machine's loopback: the agents' share, without links;
- ``agents_netns``: the same across three namespaces joined by veth pairs on a bridge.

Each is the wall time of the ``scenario run`` process (start to exit; the agents already wait). The
ratios ``agents_netns / agents_loopback`` (the links' share) and ``agents_loopback / single_host`` are
of medians measured side by side. Skipped with the reason where namespaces cannot be made.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from . import netns

REPO = netns.REPO
SHORT = str(REPO / "tests" / "data" / "short_reverse.toml")
REPEATS = 3
QUIET = ("--set", "services.viz.live=none")
"""No live view: on loopback every run's viz would meet on one port (a soak's, a viewer's)."""


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO), OPENBLAS_NUM_THREADS="1")


def _timed(argv: list[str], cwd: Path) -> float:
    t0 = time.perf_counter()
    out = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=300, env=_env())
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: exit {out.returncode}\n{out.stderr[-2000:]}")
    return wall


class _Agents:
    """A router and the two agents, in namespaces (``lab``) or on loopback (``lab`` None)."""

    def __init__(self, lab: netns.Lab | None, endpoint: str, work: Path):
        self.procs: list[subprocess.Popen] = []
        self.lab, self.endpoint, self.work = lab, endpoint, work
        out: list[str] = []
        self.procs.append(self._popen("hub", [sys.executable, "-m", "rigcore.cli.rig", "router", endpoint]))
        netns.wait_line(self.procs[-1], "listening on", 30, out)
        for host in ("ctl", "veh"):
            self.procs.append(self._popen(host, [sys.executable, "-m", "rigcore.cli.rig", "agent", "--host", host,
                                                 "--connect", endpoint, "--runs-root", str(work / host)]))
            netns.wait_line(self.procs[-1], "waiting for runs", 30, out)

    def _popen(self, role: str, argv: list[str]) -> subprocess.Popen:
        if self.lab is not None:
            return self.lab.popen(role, argv, self.work, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        return subprocess.Popen(argv, cwd=self.work, env=_env(), start_new_session=True, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT)

    def run_argv(self, topo: Path) -> list[str]:
        argv = [sys.executable, "-m", "rigcore.cli.scenario", "run", SHORT, "--connect", self.endpoint,
                "--topology", str(topo), "--quiet", *QUIET]
        return self.lab.argv("hub", argv) if self.lab is not None else argv

    def close(self) -> None:
        for p in self.procs:
            netns.stop(p)


def run() -> dict:
    from rigcore.bus import free_tcp_port

    times: dict[str, list[float]] = {"single_host": [], "agents_loopback": [], "agents_netns": []}
    with tempfile.TemporaryDirectory(prefix="multihost-bench-") as tmp:
        work = Path(tmp)
        topo = work / "topology.toml"
        topo.write_text(netns.TOPOLOGY)
        try:
            lab_cm = netns.lab("bench")
            lab = lab_cm.__enter__()
        except netns.Unavailable as exc:
            return {"skipped": f"network namespaces: {exc}"}
        try:
            local = _Agents(None, f"tcp/127.0.0.1:{free_tcp_port()}", work)
            remote = _Agents(lab, f"tcp/{netns.HUB_IP}:7447", work)
            try:
                single = [sys.executable, "-m", "rigcore.cli.scenario", "run", SHORT, "--quiet", *QUIET]
                for _ in range(REPEATS):
                    times["single_host"].append(_timed(single, work))
                    times["agents_loopback"].append(_timed(local.run_argv(topo), work))
                    times["agents_netns"].append(_timed(remote.run_argv(topo), work))
            finally:
                local.close()
                remote.close()
        finally:
            lab_cm.__exit__(None, None, None)
    med = {k: statistics.median(v) for k, v in times.items()}
    out = {k: {"median_s": med[k], "repeats": len(v), "what": f"lockstep short_reverse, {k.replace('_', ' ')}"}
           for k, v in times.items()}
    out["agents_netns"]["ratio"] = med["agents_netns"] / med["agents_loopback"]
    out["agents_netns"]["what"] += " (ratio: against agents on loopback)"
    out["agents_loopback"]["ratio"] = med["agents_loopback"] / med["single_host"]
    out["agents_loopback"]["what"] += " (ratio: against the single-host run)"
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))

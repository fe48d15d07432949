"""The designer's HTTP server: the page, its static files and the JSON endpoints (standard library only).

Bound to 127.0.0.1 only. Requests whose ``Host`` is not this server's loopback address are refused
(a DNS-rebinding page cannot reach it), and so are POSTs from another origin or without a JSON
content type (a plain cross-site form cannot send one). Each request runs in its own thread; the page
keeps one simulate request in flight, so edits are served in order.

Endpoints (docs/designer.md has the bodies and answers):

==========================  ====  ==============================================================
``/``                       GET   the page
``/static/<file>``          GET   its script and style sheet
``/api/scenario``           GET   the scenario being designed, scene extent, first simulation
``/api/background``         GET   the scene's background image
``/api/simulate``           POST  a scenario -> the closed-loop simulation and its verdict
``/api/save``               POST  ``{scenario, file, overwrite}`` -> a validated TOML file
``/api/run``                POST  ``{scenario, clock}`` -> starts ``scenario run`` on it
``/api/runs/<id>``          GET   the run's state, exit code, summary
``/api/runs/<id>/events``   GET   Server-Sent Events: each output line, then ``done``
``/api/runs/<id>/stop``     POST  stops the run (the orchestrator stops its services)
==========================  ====  ==============================================================

Errors are ``{"error": "<field>: <why>", "field": "<field>"}`` with a 4xx status.
"""

from __future__ import annotations

import json
import re
import sys
import threading
import traceback
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import msgspec

from ..config import REPO_ROOT, RigConfig
from ..lab import LabEffects
from ..scenario import Scenario, load_scenario, resolve
from ..service import CLOCK_MODES
from .design import DesignError, DesignerSettings, DesignSimulator, scenario_json, scene_extent
from .files import check_target, rebase_background, scenario_text, write_text
from .runs import RunManager

STATIC_DIR = Path(__file__).resolve().parent / "static"
CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8",
    ".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".gif": "image/gif", ".webp": "image/webp",
    ".svg": "image/svg+xml",
}


class DesignerApp:
    """What the handlers share: the scenario being designed, the simulator, the runs.

    Loading the scenario and simulating it once happen here, before the server listens, so a bad
    file fails before any I/O and the first page load finds the compiled code warm.
    """

    def __init__(self, scenario: str, cfg: RigConfig, *, rig_config: str | None = None,
                 settings: DesignerSettings | None = None, work_dir: Path | None = None,
                 run_cwd: Path | None = None, keepalive_s: float = 15.0, verbose: bool = False,
                 effects: LabEffects | None = None):
        self.settings = settings or DesignerSettings()
        self.scenario_path = resolve(scenario).resolve()
        self.scenario: Scenario = load_scenario(str(self.scenario_path))
        self.extent = scene_extent(self.scenario, self.settings.content_margin_m)
        self.area = self.extent.grown(self.settings.far_margin_frac * self.extent.larger_side_m)
        self.simulator = DesignSimulator(cfg, self.settings, self.area, effects=effects)
        self.work_dir = (work_dir or REPO_ROOT / ".cache" / "designer").resolve()
        self.runs = RunManager(self.work_dir, (run_cwd or Path.cwd()).resolve(), rig_config)
        self.keepalive_s = keepalive_s
        self.verbose = verbose
        self.stopping = threading.Event()
        self.first_result = self.simulator.simulate(self.scenario)

    @property
    def source_dir(self) -> Path:
        return self.scenario_path.parent

    def background_file(self) -> Path | None:
        """The background image on disk, relative to the scenario file; None if there is none."""
        bg = self.scenario.scene.background
        if bg is None:
            return None
        p = Path(bg)
        return p if p.is_absolute() else (self.source_dir / p).resolve()

    def scenario_info(self) -> dict:
        """``GET /api/scenario``."""
        sc = self.scenario
        bg = self.background_file()
        background = None
        if bg is not None:
            background = {
                "url": "/api/background", "file": str(bg), "found": bg.is_file(),
                "origin_m": sc.scene.background_origin_m or [0.0, 0.0], "m_per_px": sc.scene.background_m_per_px,
            }
        return {
            "scenario": scenario_json(sc),
            "source": str(self.scenario_path),
            "save_file": str(self.source_dir / f"{sc.name}_design.toml"),
            "extent": self.extent.to_json(),
            "area": self.area.to_json(),
            "background": background,
            "clocks": list(CLOCK_MODES),
            "result": self.first_result,
        }

    def simulate(self, body: Any) -> dict:
        """``POST /api/simulate``: the body is the scenario."""
        return self.simulator.simulate(self.simulator.decode(body))

    def _design_of(self, body: Any) -> Scenario:
        if not isinstance(body, dict):
            raise DesignError("body", f"expected a JSON object, got {type(body).__name__}")
        if "scenario" not in body:
            raise DesignError("scenario", "missing: the design to write")
        try:
            return self.simulator.decode(body["scenario"])
        except DesignError as exc:
            # the scenario is nested here: name the field from the body's root
            raise DesignError(f"scenario.{exc.field}" if exc.field != "body" else "scenario", exc.message) from None

    def save(self, body: Any) -> dict:
        """``POST /api/save``: ``{"scenario", "file", "overwrite"}``; 409 if the file exists and overwrite is false."""
        sc = self._design_of(body)
        file = body.get("file")
        if not isinstance(file, str) or not file.strip():
            raise DesignError("file", "must be a file name (a string ending in .toml)")
        overwrite = body.get("overwrite", False)
        if not isinstance(overwrite, bool):
            raise DesignError("overwrite", f"must be true or false, got {overwrite!r}")
        path = Path(file).expanduser()
        if not path.is_absolute():
            path = self.source_dir / path
        path = path.resolve()
        check_target(path)
        text = scenario_text(rebase_background(sc, self.source_dir, path.parent), str(path))
        write_text(path, text, overwrite)
        return {"file": str(path), "toml": text, "overwritten": overwrite}

    def run(self, body: Any) -> dict:
        """``POST /api/run``: ``{"scenario", "clock"}``; the design is written to a snapshot and run."""
        sc = self._design_of(body)
        clock = body.get("clock", "lockstep")
        if not isinstance(clock, str) or clock not in CLOCK_MODES:
            raise DesignError("clock", f"unknown clock {clock!r}; valid: {', '.join(CLOCK_MODES)}")
        self.work_dir.mkdir(parents=True, exist_ok=True)
        path = self.runs.snapshot_path(sc)
        text = scenario_text(rebase_background(sc, self.source_dir, self.work_dir), str(path))
        write_text(path, text, overwrite=False)
        job = self.runs.start(path, clock)
        return {"id": job.id, "file": str(path), "events": f"/api/runs/{job.id}/events",
                "status": f"/api/runs/{job.id}"}

    def close(self) -> None:
        """Release readers of event streams and stop a run still going."""
        self.stopping.set()
        self.runs.wake_all()
        self.runs.close()


class _HttpServer(ThreadingHTTPServer):
    daemon_threads = True
    # a designer restarted on the same --port must not wait for TIME_WAIT sockets
    allow_reuse_address = True

    def __init__(self, address, app: DesignerApp):
        self.app = app
        super().__init__(address, _Handler)


class _Handler(BaseHTTPRequestHandler):
    """One request; routes are the table in :meth:`_route`."""

    server: _HttpServer
    protocol_version = "HTTP/1.1"
    server_version = "rig-designer/1"
    # headers and body are separate writes: without TCP_NODELAY, Nagle plus the client's delayed ACK
    # add ~40 ms to every keep-alive round trip, most of the page's edit-to-redraw budget
    disable_nagle_algorithm = True

    _ROUTES = (
        ("GET", re.compile(r"/"), "_get_page"),
        ("GET", re.compile(r"/static/([A-Za-z0-9_.-]+)"), "_get_static"),
        ("GET", re.compile(r"/api/scenario"), "_get_scenario"),
        ("GET", re.compile(r"/api/background"), "_get_background"),
        ("POST", re.compile(r"/api/simulate"), "_post_simulate"),
        ("POST", re.compile(r"/api/save"), "_post_save"),
        ("POST", re.compile(r"/api/run"), "_post_run"),
        ("GET", re.compile(r"/api/runs/(\d+)"), "_get_run"),
        ("GET", re.compile(r"/api/runs/(\d+)/events"), "_get_run_events"),
        ("POST", re.compile(r"/api/runs/(\d+)/stop"), "_post_run_stop"),
    )

    @property
    def app(self) -> DesignerApp:
        return self.server.app

    def log_message(self, format: str, *args) -> None:  # noqa: A002 - the base class's signature
        if self.app.verbose:
            super().log_message(format, *args)

    def do_GET(self) -> None:  # noqa: N802 - the base class's naming
        self._dispatch("GET")

    def do_POST(self) -> None:  # noqa: N802
        self._dispatch("POST")

    def _dispatch(self, method: str) -> None:
        try:
            self._check_origin(method)
            handler, args = self._route(method)
            getattr(self, handler)(*args)
        except DesignError as exc:
            self._send_json(exc.status, exc.to_json())
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True
        except Exception as exc:  # noqa: BLE001 - a bug answers 500 and is logged, the server keeps serving
            traceback.print_exc(file=sys.stderr)
            self._send_json(500, {"error": f"internal error: {exc}", "field": ""})

    def _route(self, method: str) -> tuple[str, tuple]:
        path = self.path.split("?", 1)[0]
        allowed = []
        for m, pattern, handler in self._ROUTES:
            match = pattern.fullmatch(path)
            if match:
                if m == method:
                    return handler, match.groups()
                allowed.append(m)
        if allowed:
            raise DesignError("method", f"{method} {path}: use {', '.join(allowed)}", status=405)
        raise DesignError("url", f"{path}: no such page or endpoint", status=404)

    def _check_origin(self, method: str) -> None:
        port = self.server.server_address[1]
        hosts = {f"127.0.0.1:{port}", f"localhost:{port}"}
        if self.headers.get("Host") not in hosts:
            raise DesignError("Host", f"this server answers only to 127.0.0.1:{port}", status=403)
        origin = self.headers.get("Origin")
        if method == "POST" and origin is not None and origin not in {f"http://{h}" for h in hosts}:
            raise DesignError("Origin", f"{origin}: requests from other pages are refused", status=403)

    def _read_json(self) -> Any:
        ctype = self.headers.get("Content-Type", "")
        if ctype.split(";", 1)[0].strip().lower() != "application/json":
            self.close_connection = True
            raise DesignError("Content-Type", f"must be application/json, got {ctype or 'none'}", status=415)
        length = self.headers.get("Content-Length")
        if length is None or not length.isdigit():
            self.close_connection = True
            raise DesignError("Content-Length", "required", status=411)
        n = int(length)
        if n > self.app.settings.max_body_bytes:
            # the body is not read: the connection cannot be reused
            self.close_connection = True
            raise DesignError("body", f"{n} bytes; at most {self.app.settings.max_body_bytes}", status=413)
        data = self.rfile.read(n)
        try:
            # Python's parser accepts NaN and Infinity, so they reach validation, which names the field
            return json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DesignError("body", f"not valid JSON: {exc}") from None

    def _send(self, status: int, body: bytes, ctype: str, extra: dict[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()
        self.wfile.write(body)

    def _send_json(self, status: int, obj: Any) -> None:
        self._send(status, msgspec.json.encode(obj), "application/json")

    def _send_file(self, path: Path) -> None:
        ctype = CONTENT_TYPES.get(path.suffix.lower())
        if ctype is None or not path.is_file():
            raise DesignError("url", f"{path.name}: not found", status=404)
        self._send(200, path.read_bytes(), ctype)

    def _get_page(self) -> None:
        self._send_file(STATIC_DIR / "index.html")

    def _get_static(self, name: str) -> None:
        self._send_file(STATIC_DIR / name)

    def _get_scenario(self) -> None:
        self._send_json(200, self.app.scenario_info())

    def _get_background(self) -> None:
        bg = self.app.background_file()
        if bg is None:
            raise DesignError("scene.background", "the scenario has no background image", status=404)
        if not bg.is_file():
            raise DesignError("scene.background", f"{bg}: no such file", status=404)
        self._send_file(bg)

    def _post_simulate(self) -> None:
        self._send_json(200, self.app.simulate(self._read_json()))

    def _post_save(self) -> None:
        self._send_json(200, self.app.save(self._read_json()))

    def _post_run(self) -> None:
        self._send_json(202, self.app.run(self._read_json()))

    def _get_run(self, job_id: str) -> None:
        job = self.app.runs.get(int(job_id))
        st = job.status()
        st["output"] = list(job.lines)
        self._send_json(200, st)

    def _post_run_stop(self, job_id: str) -> None:
        job = self.app.runs.get(int(job_id))
        job.stop()
        self._send_json(202, job.status())

    def _get_run_events(self, job_id: str) -> None:
        job = self.app.runs.get(int(job_id))
        last = self.headers.get("Last-Event-ID", "")
        since = int(last) + 1 if last.isdigit() else 0
        self.close_connection = True
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream; charset=utf-8")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        while not self.app.stopping.is_set():
            lines, done = job.wait_lines(since, self.app.keepalive_s)
            chunks = []
            for ln in lines:
                chunks.append(f"id: {since}\nevent: line\ndata: {json.dumps(ln)}\n\n")
                since += 1
            if done:
                chunks.append(f"event: done\ndata: {json.dumps(job.status())}\n\n")
            elif not chunks:
                chunks.append(": keep-alive\n\n")
            self.wfile.write("".join(chunks).encode())
            self.wfile.flush()
            if done:
                return


class DesignerServer:
    """The designer's HTTP server on 127.0.0.1, serving in a thread of its own.

    ``port=0`` picks a free port; :attr:`url` tells which. Use as a context manager or call
    :meth:`close`, which also stops a run still going.
    """

    def __init__(self, app: DesignerApp, port: int = 0):
        self.app = app
        self.httpd = _HttpServer(("127.0.0.1", port), app)
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="designer-http", daemon=True)

    @property
    def port(self) -> int:
        return self.httpd.server_address[1]

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/"

    def start(self) -> DesignerServer:
        self._thread.start()
        return self

    def close(self) -> None:
        self.app.close()
        if self._thread.is_alive():
            self.httpd.shutdown()
        self.httpd.server_close()

    def __enter__(self) -> DesignerServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

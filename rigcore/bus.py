"""Zenoh plumbing shared by every service: sessions, typed publishers and subscribers, liveliness.

Topology (docs/facts.md §2). The orchestrator hosts the rig's router, a router-mode session listening on
``tcp/127.0.0.1:PORT`` (:func:`host_router`); every service is a client of it (:func:`open_session`).
Peer mode does not forward between peers that only connect to a third one, so a ``peer`` session
must also listen on its own loopback port (gossip then completes the mesh). Multicast scouting is
always off: every endpoint is explicit.

Payloads are the JSON of a :mod:`rigcore.msgs` struct, with the encoding
``application/json;<schema name>`` (e.g. ``application/json;rig.MocapFrame.v1``). Publishers are
reliable and block under congestion (the default, DROP, loses samples under load). A payload that
does not decode is counted and reported with its key, schema and first bytes; it never raises into
Zenoh's thread.

Secured (``[bus.security]``, :mod:`rigcore.security`): TLS with the rig's own CA, mutual TLS, user/password
and the router's access control; each process presents its own role (:attr:`BusConfig.role`). Off by
default: on loopback the bus is plain TCP.

Readiness is liveliness: a service declares ``rig/<rig_id>/alive/<service>`` (:func:`declare_alive`)
once it is fully wired; :func:`wait_alive` blocks until named services are up and :func:`watch_alive`
reports them appearing and disappearing (a killed process within milliseconds, a hung one after the
transport lease, :attr:`BusConfig.lease_ms`).
"""

from __future__ import annotations

import json
import logging
import re
import socket
import threading
import time
from dataclasses import dataclass
from typing import Annotated, Callable, Generic, Iterable, Iterator, Literal, TypeVar

import msgspec
import zenoh

from . import msgs
from .config import BusSecurity, ConfigError, Range
from .keys import Keys, type_for_key
from .security import client_settings, router_settings, tls_endpoint

log = logging.getLogger(__name__)

M = TypeVar("M", bound=msgs.Msg)

_ENDPOINT = re.compile(r"^(?P<proto>tcp|udp|tls|quic|ws)/(?P<host>\[[0-9a-fA-F:.]+\]|[^/:\[\]]+):(?P<port>\d+)$")
_WILDCARD_HOSTS = frozenset({"0.0.0.0", "[::]", "[0:0:0:0:0:0:0:0]"})
_KEY_CHUNK = re.compile(r"^[^/*$?#]+$")


def _check_endpoint(endpoint: str, what: str, listening: bool) -> None:
    m = _ENDPOINT.fullmatch(endpoint)
    if m is None:
        raise ValueError(f"{what}: {endpoint!r} is not an endpoint like 'tcp/127.0.0.1:7447'")
    if not 0 < int(m["port"]) < 65536 and not (listening and int(m["port"]) == 0):
        raise ValueError(f"{what}: {endpoint!r}: port out of range")
    if listening and m["host"] in _WILDCARD_HOSTS:
        # A wildcard listener is reachable from every interface; the rig only ever listens on a named address.
        raise ValueError(f"{what}: {endpoint!r} listens on every interface; name the address, e.g. tcp/127.0.0.1:0")


class BusConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """How a service joins the rig's bus."""

    rig_id: str = "rig0"
    """Rig instance: the second chunk of every key, ``rig/<rig_id>/...``."""
    mode: Literal["client", "peer"] = "client"
    """``client`` of the rig's router (the normal case) or ``peer`` (then ``listen`` is required)."""
    connect: list[str] = msgspec.field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    """Endpoints to connect to, e.g. ``tcp/127.0.0.1:7447``; opening fails if none is reachable."""
    listen: list[str] = msgspec.field(default_factory=list)
    """Endpoints to listen on (peer mode); never a wildcard address."""
    lease_ms: Annotated[int, Range(100, 600000)] = 1000
    """Transport lease [ms]: a hung peer is declared gone after about this long (Zenoh default 10 s)."""
    connect_timeout_ms: Annotated[int, Range(1, 600000)] = 2000
    """How long opening the session waits for a connect endpoint before failing [ms]."""
    security: BusSecurity = msgspec.field(default_factory=BusSecurity)
    """TLS, user/password (``[bus.security]``); off by default. It holds no secret: the password is read
    from its file or environment variable when the session opens."""
    role: str = ""
    """Whose identity this process presents on a secured bus (its certificate, its user): the service's
    name, ``orchestrator``, ... (:data:`rigcore.security.ROLES`)."""

    def __post_init__(self) -> None:
        if not _KEY_CHUNK.fullmatch(self.rig_id):
            raise ValueError(f"rig_id {self.rig_id!r} must be one key chunk: non-empty, without / * $ ? #")
        for ep in self.connect:
            _check_endpoint(ep, "connect", listening=False)
        for ep in self.listen:
            _check_endpoint(ep, "listen", listening=True)
        if self.mode == "client" and not self.connect:
            raise ValueError("connect: a client needs at least one router endpoint")
        if self.mode == "peer" and not self.listen:
            raise ValueError("listen: a peer must listen on its own endpoint, else peers do not hear each other")
        if self.security.enabled:
            if not self.role:
                raise ValueError("a secured bus ([bus.security]) needs the role this process presents")
            if self.mode != "client":
                raise ValueError("a secured bus ([bus.security]) has clients of its router only, no peers")
            if self.security.tls:
                for ep in self.connect:
                    if not ep.startswith(("tcp/", "tls/")):
                        raise ValueError(f"connect: {ep!r}: with bus.security.tls on, endpoints are tls/HOST:PORT")

    @property
    def keys(self) -> Keys:
        """Key expressions of this rig instance."""
        return Keys(self.rig_id)


def _insert(conf: zenoh.Config, path: str, value: object) -> None:
    conf.insert_json5(path, json.dumps(value))


def _base_config(mode: str, connect: list[str], listen: list[str], lease_ms: int) -> zenoh.Config:
    conf = zenoh.Config()
    _insert(conf, "mode", mode)
    _insert(conf, "connect/endpoints", connect)
    # Always explicit: Zenoh's peer default is tcp/[::]:0, a listener on every interface.
    _insert(conf, "listen/endpoints", listen)
    _insert(conf, "listen/exit_on_failure", True)
    _insert(conf, "scouting/multicast/enabled", False)
    _insert(conf, "transport/link/tx/lease", lease_ms)
    return conf


def bus_from(section, connect: list[str] | None, rig_id: str | None, role: str = "") -> BusConfig:
    """The client bus of a service: the command line's ``--connect``/``--rig-id`` over the rig
    config's ``[bus]`` section (a :class:`rigcore.config.BusSection`), with its ``[bus.security]``;
    ``role`` is the identity the process presents on a secured bus (its name). Raises ``ValueError``."""
    return BusConfig(rig_id=rig_id or section.rig_id, mode="client", connect=list(connect or section.connect),
                     lease_ms=section.lease_ms, security=section.security, role=role)


def _endpoints(bus: BusConfig) -> list[str]:
    return [tls_endpoint(ep, bus.security) for ep in bus.connect]


def session_config(bus: BusConfig) -> zenoh.Config:
    """The Zenoh configuration of a service's session (see :func:`open_session`); on a secured bus with
    the TLS files and user/password of :attr:`BusConfig.role` (``ConfigError`` naming a file, or the
    variable, that is missing)."""
    conf = _base_config(bus.mode, _endpoints(bus), list(bus.listen), bus.lease_ms)
    # Without these, zenoh.open() returns a session that silently never connects (docs/facts.md §2).
    _insert(conf, "connect/exit_on_failure", True)
    _insert(conf, "connect/timeout_ms", bus.connect_timeout_ms)
    _insert(conf, "scouting/gossip/enabled", bus.mode == "peer")
    if bus.security.enabled:
        for path, value in client_settings(bus.security, bus.role).items():
            _insert(conf, path, value)
    return conf


def open_session(bus: BusConfig) -> zenoh.Session:
    """Open a service's session; raises ``ConnectionError`` naming the endpoints if none answers (on a
    secured bus also when the router refuses this process's certificate or password, or one of its
    files is missing)."""
    try:
        conf = session_config(bus)
    except ConfigError as exc:
        raise ConnectionError(f"zenoh {bus.mode} {bus.role}: {exc}") from None
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        where = ", ".join(_endpoints(bus)) or "(no connect endpoint)"
        why = ("is the rig's router running, and does it take this process's certificate and password "
               f"(role {bus.role!r})?" if bus.security.enabled else "is the rig's router running?")
        raise ConnectionError(
            f"zenoh {bus.mode}: cannot connect to {where} within {bus.connect_timeout_ms} ms ({why}): {exc}"
        ) from None


def is_loopback_endpoint(endpoint: str) -> bool:
    """An endpoint on this machine's loopback (127.x, ::1, localhost): nothing beyond it can reach it."""
    return any(h in endpoint for h in ("/127.", "/[::1]", "/localhost:"))


def loopback_endpoint(port: int) -> str:
    """``tcp/127.0.0.1:<port>``."""
    return f"tcp/127.0.0.1:{port}"


def router_config(listen_endpoint: str, *, lease_ms: int = 1000, security: BusSecurity | None = None) -> zenoh.Config:
    """The Zenoh configuration of the rig's router (see :func:`host_router`); ``ConfigError`` naming a
    security file that is missing."""
    _check_endpoint(listen_endpoint, "router listen", listening=True)
    sec = security or BusSecurity()
    conf = _base_config("router", [], [tls_endpoint(listen_endpoint, sec)], lease_ms)
    _insert(conf, "scouting/gossip/enabled", False)
    # A router otherwise waits scouting/delay (500 ms) in open() for scouting replies that, with
    # multicast off, never come.
    _insert(conf, "scouting/delay", 0)
    if sec.enabled:
        for path, value in router_settings(sec).items():
            _insert(conf, path, value)
    return conf


def host_router(listen_endpoint: str, *, lease_ms: int = 1000, security: BusSecurity | None = None) -> zenoh.Session:
    """Open a router-mode session listening on ``listen_endpoint`` (e.g. ``tcp/127.0.0.1:7447``).

    The orchestrator hosts the rig's router this way; services connect to it as clients. With
    ``security`` on (``[bus.security]``) it listens on TLS (a ``tcp/`` endpoint is taken as ``tls/`` on
    the same port), presents the ``router`` certificate, checks the clients' certificates and passwords
    and applies the access control of :mod:`rigcore.security`; the session itself (the orchestrator
    hosting it) is not a client and is not subject to it. Raises ``ConnectionError`` naming the endpoint
    when it cannot listen (port taken) or a security file is missing.
    """
    try:
        conf = router_config(listen_endpoint, lease_ms=lease_ms, security=security)
    except ConfigError as exc:
        raise ConnectionError(f"zenoh router: {exc}") from None
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ConnectionError(f"zenoh router: cannot listen on {listen_endpoint}: {exc}") from None


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (tests, the orchestrator's router)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def encoding_for(cls: type[msgs.Msg]) -> zenoh.Encoding:
    """``application/json;<schema name>`` of a message type."""
    return zenoh.Encoding.APPLICATION_JSON.with_schema(msgs.schema_name(cls))


def schema_of(sample: zenoh.Sample) -> str:
    """The schema carried by a sample's encoding (``""`` when it has none)."""
    return str(sample.encoding).partition(";")[2]


class Publisher(Generic[M]):
    """Typed, lossless publisher of one message type on one key.

    Reliable, with congestion control BLOCK: a slow link makes :meth:`put` wait rather than drop.
    """

    def __init__(self, session: zenoh.Session, key: str, cls: type[M]):
        self.key = key
        self.cls = cls
        self._pub = session.declare_publisher(
            key,
            encoding=encoding_for(cls),
            reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    def put(self, msg: M) -> None:
        """Publish one message; raises ``TypeError`` if it is not of this publisher's type."""
        if type(msg) is not self.cls:
            raise TypeError(f"{self.key} carries {self.cls.__name__}, got {type(msg).__name__}")
        self._pub.put(msgs.encode(msg))

    def wait_matched(self, timeout_s: float) -> None:
        """Block until at least one subscriber matches the key; ``TimeoutError`` after ``timeout_s`` [s]."""
        matched = threading.Event()

        def on_status(status: zenoh.MatchingStatus) -> None:
            if status.matching:
                matched.set()

        listener = self._pub.declare_matching_listener(on_status)
        try:
            if not (self._pub.matching_status.matching or matched.wait(timeout_s)):
                raise TimeoutError(f"no subscriber for {self.key} after {timeout_s:g} s")
        finally:
            listener.undeclare()

    def undeclare(self) -> None:
        self._pub.undeclare()

    def __enter__(self) -> Publisher[M]:
        return self

    def __exit__(self, *exc) -> None:
        self.undeclare()


@dataclass(frozen=True)
class DecodeFailure:
    """A payload that did not decode into the expected message."""

    key: str
    schema: str
    """Schema named by the sample's encoding (``""`` if none)."""
    head: bytes
    """First bytes of the payload."""
    error: str

    def __str__(self) -> str:
        schema = self.schema or "none"
        return f"{self.key}: undecodable payload (schema {schema}, first bytes {self.head!r}): {self.error}"


class DecodeErrors:
    """Counts decode failures and logs them: every one up to 10, then each 10th, 100th, ..."""

    HEAD_BYTES = 32
    """How many payload bytes a report shows."""

    def __init__(self, on_error: Callable[[DecodeFailure], None] | None = None):
        self.count = 0
        self.last: DecodeFailure | None = None
        self._on_error = on_error
        self._lock = threading.Lock()

    def report(self, key: str, schema: str, data: bytes | memoryview, error: str) -> DecodeFailure:
        """Record one failure; returns it."""
        failure = DecodeFailure(key, schema, bytes(data[: self.HEAD_BYTES]), error)
        with self._lock:
            self.count += 1
            self.last = failure
            n = self.count
        # Logging every failure of a flooding publisher would bury everything else in the log.
        if n <= 10 or n in (10**k for k in range(2, 12)):
            log.warning("%s (%d so far)", failure, n)
        if self._on_error is not None:
            self._on_error(failure)
        return failure


class StatusPublisher:
    """A service's ``<service>/status`` (:class:`~rigcore.msgs.ServiceStatus`), ``seq`` from 0.

    :meth:`put` publishes now; :meth:`put_every` at most once per period of the caller's clock (the
    tick time), for the health a service reports while it runs.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, service: str):
        self.service = service
        self._pub = Publisher(session, keys.status(service), msgs.ServiceStatus)
        self._seq = 0
        self._next_ns: int | None = None

    def put(self, state: str, counters: dict[str, float], stamp_ns: int | None = None) -> None:
        self._pub.put(msgs.ServiceStatus(stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns, seq=self._seq,
                                         service=self.service, state=state, counters=counters))
        self._seq += 1

    def due(self, t_ns: int, period_s: float) -> bool:
        """Whether a periodic status is due at ``t_ns``; if so, the next one is ``period_s`` later."""
        if self._next_ns is not None and t_ns < self._next_ns:
            return False
        self._next_ns = t_ns + int(period_s * 1e9)
        return True


def message_type(key: str, schema: str) -> type[msgs.Msg] | None:
    """The message type of a sample: the one its rig key carries, else the one its encoding names
    (a key the rig does not list), else None."""
    return type_for_key(key) or msgs.BY_SCHEMA.get(schema)


def decode_payload(key: str, schema: str, data: bytes, cls: type[M], errors: DecodeErrors) -> M | None:
    """Decode the payload of a sample on ``key`` whose encoding names ``schema`` into ``cls``; ``None``
    (reported to ``errors``) if the schema names another message or the bytes do not decode."""
    expected = msgs.schema_name(cls)
    if schema and schema != expected:
        errors.report(key, schema, data, f"schema is not {expected}")
        return None
    try:
        return msgs.decode(cls, data)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        errors.report(key, schema, data, str(exc))
        return None


def decode_sample(sample: zenoh.Sample, cls: type[M], errors: DecodeErrors) -> M | None:
    """Decode a sample into ``cls``; ``None`` (counted in ``errors``) if it does not decode."""
    return decode_payload(str(sample.key_expr), schema_of(sample), sample.payload.to_bytes(), cls, errors)


class SubscriptionClosed(Exception):
    """``recv()`` on a subscription that was closed."""


class Subscription(Generic[M]):
    """A typed subscription: a FIFO channel read with :meth:`recv`, or a handler called per message.

    Channel mode (no handler) is lossless: when the channel is full Zenoh waits, and with BLOCK
    publishers the back-pressure reaches the sender. Handler mode calls ``handler(msg)`` on Zenoh's
    thread, so the handler must be quick; its exceptions are logged, never raised into Zenoh.
    """

    def __init__(self, session: zenoh.Session, key: str, cls: type[M],
                 handler: Callable[[M], None] | None = None, *, capacity: int = 4096,
                 on_error: Callable[[DecodeFailure], None] | None = None):
        self.key = key
        self.cls = cls
        self.errors = DecodeErrors(on_error)
        self._handler = handler
        if handler is None:
            self._sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))
            # recv() on the Subscriber itself would hold it borrowed, and close() from another thread
            # would then fail; the channel object is separate and ends with ZError once closed.
            self._channel = self._sub.handler
        else:
            self._sub = session.declare_subscriber(key, self._on_sample)
            self._channel = None

    def _on_sample(self, sample: zenoh.Sample) -> None:
        msg = decode_sample(sample, self.cls, self.errors)
        if msg is None:
            return
        try:
            self._handler(msg)
        except Exception:
            log.exception("handler of %s failed on %s", self.key, type(msg).__name__)

    def recv(self) -> M:
        """The next message (channel mode), skipping undecodable ones; ``SubscriptionClosed`` once closed."""
        if self._channel is None:
            raise RuntimeError(f"subscription to {self.key} has a handler; recv() is for channel mode")
        while True:
            try:
                sample = self._channel.recv()
            except zenoh.ZError:
                raise SubscriptionClosed(self.key) from None
            msg = decode_sample(sample, self.cls, self.errors)
            if msg is not None:
                return msg

    def try_recv(self) -> M | None:
        """The next message if one is waiting, else ``None`` (channel mode)."""
        if self._channel is None:
            raise RuntimeError(f"subscription to {self.key} has a handler; try_recv() is for channel mode")
        while True:
            try:
                sample = self._channel.try_recv()
            except zenoh.ZError:
                raise SubscriptionClosed(self.key) from None
            if sample is None:
                return None
            msg = decode_sample(sample, self.cls, self.errors)
            if msg is not None:
                return msg

    def __iter__(self) -> Iterator[M]:
        """Messages until the subscription is closed."""
        while True:
            try:
                yield self.recv()
            except SubscriptionClosed:
                return

    def close(self) -> None:
        """Undeclare; a ``recv()`` blocked in another thread then ends with ``SubscriptionClosed``."""
        self._sub.undeclare()

    def __enter__(self) -> Subscription[M]:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def subscribe(session: zenoh.Session, key: str, cls: type[M], handler: Callable[[M], None] | None = None,
              *, capacity: int = 4096, on_error: Callable[[DecodeFailure], None] | None = None) -> Subscription[M]:
    """Subscribe to ``key`` decoding ``cls``: channel mode without ``handler``, else callback mode.

    ``capacity`` is the channel length [samples]; ``on_error`` is called with each
    :class:`DecodeFailure` (they are also counted in ``Subscription.errors`` and logged).
    """
    return Subscription(session, key, cls, handler, capacity=capacity, on_error=on_error)


class Expectation(Generic[M]):
    """Waits for a message on a key that satisfies a predicate.

    Create it *before* the action that causes the message (subscribing later could miss it), then
    call :meth:`wait`.
    """

    def __init__(self, session: zenoh.Session, key: str, cls: type[M], predicate: Callable[[M], bool]):
        self._predicate = predicate
        self._cond = threading.Condition()
        self._found: M | None = None
        self.last: M | None = None
        """The last message received, matching or not."""
        self._sub = subscribe(session, key, cls, self._on_msg)

    def _on_msg(self, msg: M) -> None:
        with self._cond:
            self.last = msg
            if self._found is None and self._predicate(msg):
                self._found = msg
                self._cond.notify_all()

    def wait(self, timeout_s: float) -> M:
        """The first matching message; ``TimeoutError`` (with the last one seen) after ``timeout_s`` [s]."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._found is not None, timeout_s):
                raise TimeoutError(f"{self._sub.key}: no matching message within {timeout_s:g} s; last: {self.last}")
            return self._found

    def close(self) -> None:
        self._sub.close()

    def __enter__(self) -> Expectation[M]:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def expect(session: zenoh.Session, key: str, cls: type[M],
           predicate: Callable[[M], bool] = lambda m: True) -> Expectation[M]:
    """An :class:`Expectation` of a message on ``key`` matching ``predicate``."""
    return Expectation(session, key, cls, predicate)


def declare_alive(session: zenoh.Session, keys: Keys, service: str) -> zenoh.LivelinessToken:
    """Declare ``service`` alive; call once it is fully wired. Keep the token: dropping it undeclares."""
    return session.liveliness().declare_token(keys.alive(service))


def watch_alive(session: zenoh.Session, keys: Keys, on_change: Callable[[str, bool], None]) -> zenoh.Subscriber:
    """Call ``on_change(service, alive)`` for every liveliness change of the rig, present tokens first.

    Runs on Zenoh's thread: keep ``on_change`` quick. Undeclare the returned subscriber to stop.
    """

    def on_sample(sample: zenoh.Sample) -> None:
        service = str(sample.key_expr).rsplit("/", 1)[-1]
        try:
            on_change(service, sample.kind == zenoh.SampleKind.PUT)
        except Exception:
            log.exception("liveliness watcher failed on %s", service)

    return session.liveliness().declare_subscriber(keys.alive_any, on_sample, history=True)


def wait_alive(session: zenoh.Session, keys: Keys, services: Iterable[str], timeout_s: float) -> None:
    """Block until every named service's token is present; ``TimeoutError`` naming the missing ones."""
    wanted = set(services)
    alive: set[str] = set()
    cond = threading.Condition()

    def on_change(service: str, up: bool) -> None:
        with cond:
            (alive.add if up else alive.discard)(service)
            cond.notify_all()

    sub = watch_alive(session, keys, on_change)
    try:
        with cond:
            if not cond.wait_for(lambda: wanted <= alive, timeout_s):
                missing = ", ".join(sorted(wanted - alive))
                present = ", ".join(sorted(alive)) or "none"
                raise TimeoutError(f"rig {keys.rig_id}: not alive after {timeout_s:g} s: {missing} (alive: {present})")
    finally:
        sub.undeclare()

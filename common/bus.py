"""Zenoh configuration and sessions: publishers, channel-drained subscribers, liveliness.

The default configuration keeps everything on this machine: a peer listening on a loopback port
chosen by the system, connecting to the loopback rendezvous ``tcp/127.0.0.1:7447`` (a ``magstep
router``, which ``magstep up`` starts), multicast scouting off. Peers learn of each other through
the rendezvous (gossip) and connect directly. Several machines: a router reachable by all and
``--connect tcp/HOST:7447``, or a json5 file from ``deploy/zenoh/``.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import ssl
import threading
import time
from collections.abc import Callable, Iterable, MutableMapping, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from common import backfill, keys, messages

log = logging.getLogger("magstep.bus")

DEFAULT_RENDEZVOUS = "tcp/127.0.0.1:7447"
DEFAULT_LISTEN = "tcp/127.0.0.1:0"
MODES = ("peer", "client", "router")


class BusConfigError(ValueError):
    """A zenoh configuration that cannot be used: missing or unreadable file, bad mode or key."""


class BusUnavailable(RuntimeError):
    """The session could not be opened; ``kind`` says why as far as a probe can tell (one of
    OPEN_FAILURES), the message names the endpoints and what to check."""

    def __init__(self, message: str, kind: str = "unknown") -> None:
        super().__init__(message)
        self.kind = kind


ROUTER_UNREACHABLE = "router unreachable"
TLS_FAILED = "TLS handshake failed"
AUTH_REFUSED = "authentication refused"
OPEN_FAILURES = (ROUTER_UNREACHABLE, TLS_FAILED, AUTH_REFUSED)
PROBE_TIMEOUT_S = 2.0

# Streams whose loss is not acceptable. On a session whose endpoints are all on loopback every
# subscriber is on this machine, so publishers block rather than drop (the recorder and the
# calibration keep up or slow the source). Anywhere else a publisher never blocks: one lost or slow
# host would stall everyone else. There they drop, and the counted streams are recovered through
# their backfill queryables (common/backfill.py).
BLOCKING_STREAMS = ("imu", "mag/raw", "mag/corrected", "pose", "nav/state")
LOOPBACK_HOSTS = ("localhost", "::1")


def make_config(
    mode: str | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    config_file: str | None = None,
    timestamps: bool = True,
) -> zenoh.Config:
    """A zenoh Config: from ``config_file`` (json5) if given, then mode and endpoints on top.

    Without a file, ``mode`` None means peer and ``listen``/``connect`` None mean the loopback
    defaults (peers listen on a free port and connect to the rendezvous; a router listens on it);
    an empty list means none. With a file, what is None is left as the file says. Multicast
    scouting is off unless the file turns it on.
    """
    if mode is None and not config_file:
        mode = "peer"
    if mode is not None and mode not in MODES:
        raise BusConfigError(f"zenoh mode must be one of {', '.join(MODES)}, got {mode!r}")
    if config_file:
        if not os.path.exists(config_file):
            raise BusConfigError(f"zenoh config file not found: {config_file}")
        try:
            conf = zenoh.Config.from_file(config_file)
        except Exception as exc:  # zenoh.ZError, or OSError for an unreadable file
            raise BusConfigError(f"zenoh config file {config_file} is not usable: {exc}") from None
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
    if mode is not None:
        conf.insert_json5("mode", json.dumps(mode))
    if listen is None and not config_file:
        listen = {"router": [DEFAULT_RENDEZVOUS], "client": []}.get(mode, [DEFAULT_LISTEN])
    if connect is None and not config_file:
        connect = [] if mode == "router" else [DEFAULT_RENDEZVOUS]
    try:
        if listen is not None:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect is not None:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    except zenoh.ZError as exc:
        raise BusConfigError(f"bad endpoint in {listen or []} / {connect or []}: {exc}") from None
    if timestamps:
        conf.insert_json5("timestamping/enabled", "true")
    _limit_message_size(conf)
    return conf


ZENOH_DEFAULT_MAX_MESSAGE = 1 << 30
LINK_MAX_MESSAGE_BYTES = 4 << 20
"""The largest message a magstep session takes from a link: zenoh drops bigger ones before any
service sees them (the link stays up). Above every kind's limit in common.limits, so payloads
between those limits and this one reach the services and are refused and counted there."""


def _limit_message_size(conf: zenoh.Config) -> None:
    """Set transport/link/rx/max_message_size unless a config file chose a value of its own."""
    key = "transport/link/rx/max_message_size"
    try:
        current = json.loads(conf.get_json(key))
    except Exception:
        current = ZENOH_DEFAULT_MAX_MESSAGE
    if current == ZENOH_DEFAULT_MAX_MESSAGE:
        conf.insert_json5(key, str(LINK_MAX_MESSAGE_BYTES))


@dataclass(frozen=True)
class BusSettings:
    """Where a process finds the bus: namespace, zenoh mode, endpoints, or a json5 file.

    ``mode`` None means the process's default (peer for services, client for short-lived
    commands that only ask); ``listen``/``connect`` None mean the loopback defaults.
    """

    namespace: str = keys.DEFAULT_NAMESPACE
    mode: str | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    config_file: str | None = None

    def __post_init__(self) -> None:
        keys.validate_name(self.namespace, "namespace")
        if self.mode is not None and self.mode not in MODES:
            raise BusConfigError(f"zenoh mode must be one of {', '.join(MODES)}, got {self.mode!r}")

    def config(self, default_mode: str = "peer") -> zenoh.Config:
        """The zenoh Config these settings describe.

        Long-running services default to peer mode; short-lived commands that only ask (status,
        calibration queries) pass ``default_mode="client"``, so that their first query already
        sees everything the router knows instead of a peer mesh that has not converged yet.
        """
        mode = self.mode or (None if self.config_file else default_mode)
        return make_config(
            mode=mode, listen=self.listen, connect=self.connect, config_file=self.config_file
        )


def endpoints(conf: zenoh.Config, which: str = "connect") -> list[str]:
    """The ``connect`` or ``listen`` endpoints a Config holds (for messages)."""
    try:
        value = json.loads(conf.get_json(f"{which}/endpoints"))
    except Exception:
        return []
    if isinstance(value, dict):  # per-mode form: {router: [...], peer: [...], client: [...]}
        mode = _config_value(conf, "mode") or "peer"
        return list(value.get(mode) or [])
    return list(value or [])


def endpoint_host_port(endpoint: str) -> tuple[str, str, int | None]:
    """``(protocol, host, port)`` of ``proto/host:port[?meta][#config]``; port None if absent."""
    protocol, _, address = endpoint.partition("/")
    address = address.split("?")[0].split("#")[0]
    host, sep, port = address.rpartition(":")
    if not sep:
        host, port = address, ""
    host = host.strip("[]")
    return protocol, host, int(port) if port.isdigit() else None


def is_loopback_only(conf: zenoh.Config) -> bool:
    """True when every listen and connect endpoint of ``conf`` is on loopback (and there is one)."""
    hosts = [endpoint_host_port(e)[1] for e in endpoints(conf) + endpoints(conf, "listen")]
    return bool(hosts) and all(h.startswith("127.") or h in LOOPBACK_HOSTS for h in hosts)


def _config_value(conf: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(conf.get_json(key))
    except Exception:
        return None


def classify_open_failure(
    tcp_error: str | None, tls_error: str | None, speaks_tls: bool, user: str | None
) -> tuple[str, str]:
    """``(kind, advice)`` for a session that would not open, from what probing its endpoint found:
    the TCP connect error, the TLS handshake error (tls/ endpoints), whether a tcp/ endpoint
    answered a TLS handshake, and the user name the config presents (None without usrpwd)."""
    if tcp_error is not None:
        return ROUTER_UNREACHABLE, f"no router answers ({tcp_error}); is `magstep router` running?"
    if tls_error is not None:
        return TLS_FAILED, (
            f"{tls_error}; check root_ca_certificate, the router name in the endpoint against its "
            "certificate, and the client certificate under mutual TLS"
        )
    if speaks_tls:
        return TLS_FAILED, "the router speaks TLS on this port: connect with a tls/ endpoint"
    if user is None:
        return AUTH_REFUSED, (
            "the router took the connection but refused the session: it may require user/password "
            "(transport/auth/usrpwd) or a client certificate"
        )
    return AUTH_REFUSED, f"the router refused user {user!r}: wrong password or unknown user"


def _probe_endpoint(conf: zenoh.Config, endpoint: str) -> tuple[str | None, str | None, bool]:
    """What :func:`classify_open_failure` needs about one endpoint, by connecting to it."""
    protocol, host, port = endpoint_host_port(endpoint)
    if port is None or protocol not in ("tcp", "tls"):
        return None, None, False
    try:
        sock = socket.create_connection((host, port), timeout=PROBE_TIMEOUT_S)
    except OSError as exc:
        return f"{host}:{port}: {exc.strerror or exc}", None, False
    with sock:
        context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
        tls = _config_value(conf, "transport/link/tls") or {}
        if protocol == "tcp":
            context.check_hostname = False
            context.verify_mode = ssl.CERT_NONE
        else:
            context.check_hostname = bool(tls.get("verify_name_on_connect", True))
            try:
                if tls.get("root_ca_certificate"):
                    context.load_verify_locations(tls["root_ca_certificate"])
                if tls.get("connect_certificate") and tls.get("connect_private_key"):
                    context.load_cert_chain(tls["connect_certificate"], tls["connect_private_key"])
            except (OSError, ssl.SSLError) as exc:
                return None, f"the TLS files of the config are not usable: {exc}", False
        try:
            with context.wrap_socket(sock, server_hostname=host) as tls_sock:
                tls_sock.version()
        except ssl.SSLCertVerificationError as exc:
            return None, (f"the router certificate is refused: {exc.verify_message}"), False
        except (ssl.SSLError, OSError) as exc:
            if protocol == "tls":
                return None, f"TLS handshake with {host}:{port} failed: {exc}", False
            return None, None, False
        return None, None, protocol == "tcp"


def diagnose_open_failure(conf: zenoh.Config) -> tuple[str, str]:
    """Probe the first connect endpoint of ``conf`` and classify why a session would not open."""
    user = _config_value(conf, "transport/auth/usrpwd/user")
    found = [ROUTER_UNREACHABLE, "no connect endpoint to probe"]
    for endpoint in endpoints(conf):
        kind, advice = classify_open_failure(*_probe_endpoint(conf, endpoint), user)
        found = [kind, f"{endpoint}: {advice}"]
        if kind != ROUTER_UNREACHABLE:
            break
    return found[0], found[1]


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """zenoh.open; when it cannot open, BusUnavailable saying which of "router unreachable",
    "TLS handshake failed" or "authentication refused" a probe of the endpoint points to."""
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        reason = str(exc).split("  at /")[0].strip().rstrip(".!")
        kind, advice = diagnose_open_failure(conf)
        log.error("session_open_failed kind=%s connect=%s reason=%s", kind, endpoints(conf), reason)
        raise BusUnavailable(
            f"cannot open the zenoh session (connect {endpoints(conf)}, listen "
            f"{endpoints(conf, 'listen')}): {kind}: {advice}",
            kind,
        ) from None


ROUTER_RX_THREADS = 8
"""Reader threads of a router's zenoh runtime (zenoh's default is 2). zenoh sets a 10 s SO_LINGER
on its TCP and TLS sockets, so closing the link of a host that cannot be reached (its lease ran
out) holds the thread that closes it inside close(2) until the peer answers or 10 s pass; with two
reader threads, two such links stop the router reading, and so forwarding, for every other host.
With eight, a lost host's few links leave most of them free."""


def prepare_router_runtime(environ: MutableMapping[str, str] = os.environ) -> str:
    """Ask for ROUTER_RX_THREADS reader threads through ``ZENOH_RUNTIME`` (read when zenoh starts
    its runtime, at the first session) unless the environment already sets it; the value used."""
    return environ.setdefault("ZENOH_RUNTIME", f"(rx: (worker_threads: {ROUTER_RX_THREADS}))")


def congestion_for(key: str, local: bool = True) -> zenoh.CongestionControl:
    """BLOCK for the device data streams when every subscriber is local, DROP otherwise."""
    if local and any(key.endswith("/" + stream) for stream in BLOCKING_STREAMS):
        return zenoh.CongestionControl.BLOCK
    return zenoh.CongestionControl.DROP


MESSAGE_ENCODING = zenoh.Encoding(messages.ENCODING)


def priority_for(key: str) -> zenoh.Priority:
    """DATA_HIGH for the device streams, so that on a shared link they pass bulk transfers at
    zenoh's default priority (a large replay block, a big query reply); DATA for the rest."""
    if any(key.endswith("/" + stream) for stream in BLOCKING_STREAMS):
        return zenoh.Priority.DATA_HIGH
    return zenoh.Priority.DATA


def declare_publisher(session: zenoh.Session, key: str, local: bool = True) -> zenoh.Publisher:
    """A publisher of magstep messages (msgpack, ``messages.ENCODING``) with the congestion
    control that its key and the session's reach call for, and the priority its key does."""
    return session.declare_publisher(
        key,
        congestion_control=congestion_for(key, local),
        priority=priority_for(key),
        encoding=MESSAGE_ENCODING,
    )


PRESENCE_STREAMS = ("imu",)
"""Streams whose source declares a liveliness token on the stream's own key while it publishes
(``{ns}/dev/{dev}/imu``): how a consumer that subscribes device by device learns which devices
there are without taking every device's samples off the bus."""


def declare_presence(session: zenoh.Session, key: str) -> zenoh.LivelinessToken | None:
    """The presence token of a device stream ``key`` (one of PRESENCE_STREAMS), None for any
    other key. The caller keeps it for as long as it publishes: dropped, it is undeclared."""
    if not any(key.endswith("/" + stream) for stream in PRESENCE_STREAMS):
        return None
    return session.liveliness().declare_token(key)


def sample_bytes(sample: zenoh.Sample) -> bytes:
    """The payload of a sample as bytes."""
    return sample.payload.to_bytes()


def query_params(query: zenoh.Query) -> dict[str, str]:
    """The selector parameters of a query as a dict (``?version=3;history`` -> ...)."""
    return dict(query.parameters)


def reply_backfill(query: zenoh.Query, between: Callable[[int, int], Iterable[bytes]]) -> int:
    """Answer a backfill query (``?from=A;to=B``, common.backfill) with the payloads
    ``between(A, B)`` gives, each on the asked key, or with an error reply naming what is wrong
    with the range; the number of payloads sent. The caller finishes the query."""
    try:
        first, last = backfill.parse_range(query_params(query))
    except ValueError as exc:
        query.reply_err(str(exc).encode())
        return 0
    sent = 0
    for payload in between(first, last):
        query.reply(query.key_expr, payload)
        sent += 1
    return sent


def _handle(
    handler: Callable[[zenoh.Sample], None],
    on_error: Callable[[zenoh.Sample, BaseException], None] | None,
    sample: zenoh.Sample,
) -> None:
    try:
        handler(sample)
    except Exception as exc:
        if on_error is not None:
            on_error(sample, exc)
        else:
            log.exception("handler_error key=%s", sample.key_expr)


class _Subscription:
    """A zenoh subscriber into ``channel`` whose samples go to ``handler`` through _handle."""

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        handler: Callable[[zenoh.Sample], None],
        channel: Any,
        on_error: Callable[[zenoh.Sample, BaseException], None] | None = None,
        remote_only: bool = False,
    ) -> None:
        self.key_expr = key_expr
        self._handler = handler
        self._on_error = on_error
        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        self._subscriber = session.declare_subscriber(key_expr, channel, allowed_origin=origin)
        self._channel = self._subscriber.handler

    def _undeclare(self) -> None:
        try:
            self._subscriber.undeclare()
        except Exception:
            log.debug("undeclare failed key=%s", self.key_expr, exc_info=True)


class ChannelSubscriber(_Subscription):
    """A subscriber whose samples queue in a bounded FifoChannel drained by its own thread.

    A slow handler fills the channel and back-pressures the publishers (BLOCK) instead of stalling
    the session's callback thread. A handler that raises is logged and counted through
    ``on_error``; the thread carries on. The thread takes what has queued in one go (at most
    ``max_batch`` samples) and calls ``flush()`` after each such batch, so that a consumer can
    do the work of several samples at once (and publish once) when it falls behind. With
    ``remote_only`` the session's own puts are not delivered (zenoh ``allowed_origin``).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        handler: Callable[[zenoh.Sample], None],
        capacity: int = 4096,
        on_error: Callable[[zenoh.Sample, BaseException], None] | None = None,
        name: str | None = None,
        flush: Callable[[], None] | None = None,
        max_batch: int = 256,
        remote_only: bool = False,
    ) -> None:
        super().__init__(
            session, key_expr, handler, zenoh.handlers.FifoChannel(capacity), on_error, remote_only
        )
        self._flush = flush
        self._max_batch = max(1, max_batch)
        self._thread = threading.Thread(
            target=self._drain, name=name or f"sub:{key_expr}", daemon=True
        )
        self._thread.start()

    def _drain(self) -> None:
        recv, try_recv = self._channel.recv, self._channel.try_recv
        handler, flush, most = self._handler, self._flush, self._max_batch
        while True:
            try:
                sample = recv()
            except Exception:  # the channel is closed when the subscriber is undeclared
                break
            taken = 0
            while sample is not None:
                _handle(handler, self._on_error, sample)
                taken += 1
                try:
                    sample = try_recv() if taken < most else None
                except Exception:
                    sample = None
            if flush is not None:
                try:
                    flush()
                except Exception:
                    log.exception("flush_error key=%s", self.key_expr)

    def close(self, timeout_s: float = 2.0) -> None:
        """Undeclare the subscriber and wait for the thread to finish what it holds."""
        self._undeclare()
        self._thread.join(timeout_s)


IDLE_POLL_S = 0.0005
"""How long a SubscriberGroup's thread sleeps after a round that found nothing: the most a
sample waits beyond its arrival while its streams flow."""
IDLE_BACKOFF_ROUNDS = 200
IDLE_BACKOFF_S = 0.005
"""After IDLE_BACKOFF_ROUNDS empty rounds in a row (0.1 s without a sample), the thread sleeps
IDLE_BACKOFF_S instead: polling every 0.5 ms costs about 5 % of a core with nothing coming."""


def _take_batch(
    channel: Any,
    handler: Callable[[list[zenoh.Sample]], None],
    on_error: Callable[[zenoh.Sample, BaseException], None] | None,
    most: int,
) -> int:
    """Take at most ``most`` samples waiting in ``channel`` and hand them to ``handler`` as one
    list (through ``on_error`` with the first when it raises); how many were taken."""
    samples: list[zenoh.Sample] = []
    try:
        while len(samples) < most:
            sample = channel.try_recv()
            if sample is None:
                break
            samples.append(sample)
    except Exception:  # closed: the subscriber was undeclared
        pass
    if not samples:
        return 0
    try:
        handler(samples)
    except Exception as exc:
        if on_error is not None:
            on_error(samples[0], exc)
        else:
            log.exception("handler_error key=%s samples=%d", samples[0].key_expr, len(samples))
    return len(samples)


class SubscriberGroup:
    """Subscribers of single keys, declared and undeclared while it runs, whose channels one
    thread takes in turn: one reader for many device keys, so that a process subscribes only to
    the devices it serves (each subscription costs a zenoh receive per sample; a wildcard makes
    it pay for every device's) without a thread per key.

    Each round the thread calls ``prepare()`` (where the owner may add or discard keys), takes
    what waits in every channel (at most ``max_batch`` per key), hands each sample to its
    handler through ``on_error`` as ChannelSubscriber does (a member added with ``batched``
    is handed the list of its key's samples of the round instead, in one call), and then calls
    ``flush()`` when it took any; after an empty round it sleeps IDLE_POLL_S (IDLE_BACKOFF_S
    once it has been idle for IDLE_BACKOFF_ROUNDS rounds). With ``min_round_s`` a round that
    took samples is followed by the next no sooner than that after its start, so that a flush
    holds what came in that time rather than the one or two samples that came during the last
    flush (a flush has a cost of its own; a sample waits at most ``min_round_s`` more). A
    FifoChannel holds a publisher back when it is full (BLOCK); a RingChannel drops its oldest
    instead.
    """

    def __init__(
        self,
        session: zenoh.Session,
        flush: Callable[[], None] | None = None,
        prepare: Callable[[], None] | None = None,
        name: str = "sub-group",
        max_batch: int = 256,
        min_round_s: float = 0.0,
    ) -> None:
        self._session = session
        self._flush = flush
        self._prepare = prepare
        self._max_batch = max(1, max_batch)
        self._min_round_s = max(0.0, min_round_s)
        self._lock = threading.Lock()
        self._members: dict[str, tuple[zenoh.Subscriber, Callable, Callable | None, bool]] = {}
        self._round: tuple[tuple[Any, Callable, Callable | None, bool], ...] = ()
        self._changed = False
        self._closed = threading.Event()
        self._woken = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def add(
        self,
        key_expr: str,
        handler: Callable[[zenoh.Sample], None],
        channel: Any,
        on_error: Callable[[zenoh.Sample, BaseException], None] | None = None,
        batched: bool = False,
    ) -> bool:
        """Subscribe to ``key_expr`` into ``channel``; False when it is already subscribed. A
        ``batched`` handler takes a round's samples of the key as one list (oldest first, at
        most ``max_batch``); when it raises, ``on_error`` gets the list's first sample."""
        with self._lock:
            if key_expr in self._members or self._closed.is_set():
                return False
            subscriber = self._session.declare_subscriber(key_expr, channel)
            self._members[key_expr] = (subscriber, handler, on_error, batched)
            self._changed = True
        self._woken.set()
        return True

    def discard(self, key_expr: str) -> bool:
        """Undeclare the subscription of ``key_expr`` (what waits in its channel is dropped);
        False when there was none."""
        with self._lock:
            member = self._members.pop(key_expr, None)
            self._changed = member is not None or self._changed
        if member is None:
            return False
        try:
            member[0].undeclare()
        except Exception:
            log.debug("undeclare failed key=%s", key_expr, exc_info=True)
        return True

    @property
    def keys(self) -> set[str]:
        """The key expressions subscribed now."""
        with self._lock:
            return set(self._members)

    def wake(self) -> None:
        """Make an idle thread run a round (and ``prepare``) now."""
        self._woken.set()

    def _members_now(self) -> tuple[tuple[Any, Callable, Callable | None, bool], ...]:
        with self._lock:
            if self._changed:
                self._round = tuple(
                    (subscriber.handler, handler, on_error, batched)
                    for subscriber, handler, on_error, batched in self._members.values()
                )
                self._changed = False
            return self._round

    def _run(self) -> None:
        most = self._max_batch
        min_round_s = self._min_round_s
        empty_rounds = 0
        while not self._closed.is_set():
            started = time.monotonic()
            if self._prepare is not None:
                try:
                    self._prepare()
                except Exception:
                    log.exception("prepare_error group=%s", self._thread.name)
            members = self._members_now()
            taken = 0
            for channel, handler, on_error, batched in members:
                if batched:
                    taken += _take_batch(channel, handler, on_error, most)
                    continue
                try:
                    sample = channel.try_recv()
                except Exception:  # closed: the subscriber was undeclared
                    continue
                if sample is None:
                    continue
                _handle(handler, on_error, sample)
                taken += 1
                for _ in range(most - 1):
                    try:
                        sample = channel.try_recv()
                    except Exception:
                        break
                    if sample is None:
                        break
                    _handle(handler, on_error, sample)
                    taken += 1
            if taken:
                empty_rounds = 0
                if self._flush is not None:
                    try:
                        self._flush()
                    except Exception:
                        log.exception("flush_error group=%s", self._thread.name)
                rest = started + min_round_s - time.monotonic()
                if rest > 0:
                    time.sleep(rest)
            elif members:
                empty_rounds += 1
                time.sleep(IDLE_POLL_S if empty_rounds < IDLE_BACKOFF_ROUNDS else IDLE_BACKOFF_S)
            else:
                self._woken.wait(0.1)
                self._woken.clear()

    def close(self, timeout_s: float = 2.0) -> None:
        """Undeclare every subscription and stop the thread (after its current round)."""
        self._closed.set()
        self._woken.set()
        self._thread.join(timeout_s)
        for key in list(self.keys):
            self.discard(key)


def reply_json(query: zenoh.Query, value: Any, key: str | None = None) -> None:
    """Answer a query with a JSON document and finish it."""
    with query:
        query.reply(key or query.key_expr, json.dumps(value).encode(), encoding="application/json")

"""The service runtime shared by every magstep service.

A Service opens the zenoh session, declares its liveliness token ``{ns}/alive/{service}/{instance}``
and its status queryable ``{ns}/status/{service}/{instance}`` (counters and uptime, as a
``messages.Status``), subscribes through bounded channels drained by its own threads, decodes
payloads (a malformed one is counted as ``rejected`` and logged, never fatal), and shuts down
cleanly on SIGINT and SIGTERM: subscriptions closed, closers run (files flushed), session closed.
"""

from __future__ import annotations

import gc
import logging
import os
import signal
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import zenoh

from common import backfill, bulk_decode, bus, keys, messages
from common.limits import DEFAULT_LIMITS, LimitExceeded, Limits, check_message, check_size

log = logging.getLogger("magstep.runtime")

LOG_DEFAULTS = {"service": "-", "instance": "-"}
"""What a log line says for service and instance once the service that set the format is gone."""
LOG_FORMAT = (
    "%(asctime)s %(levelname)s service=%(service)s instance=%(instance)s %(name)s: %(message)s"
)


class _ServiceLogFilter(logging.Filter):
    def __init__(self, service: str, instance: str) -> None:
        super().__init__()
        self.service, self.instance = service, instance

    def filter(self, record: logging.LogRecord) -> bool:
        record.service = self.service
        record.instance = self.instance
        return True


def default_instance() -> str:
    """``{host}-{pid}``, made into a valid key chunk."""
    host = "".join(c if c.isalnum() or c in "-_." else "-" for c in socket.gethostname())
    return f"{host or 'host'}-{os.getpid()}"


PERIODIC_S = 1.0
SWITCH_INTERVAL_S = 0.001
"""The interpreter's thread switch interval in a service (CPython's default is 5 ms): a thread
coming back from zenoh (a put, a channel's recv) waits at most this long for the GIL while
another Python thread of the process runs, so a pose is not held 5 ms behind a decode."""
DECLARED_KEYS_PER_DEVICE = 4
"""How many keys per ``limits.max_devices`` device a service declares on its session for the
samples of its wildcard subscriptions (``Service.subscribe``)."""
SHUTDOWN_GRACE_S = 20.0
"""How long a service stopped by a signal may take to close before it exits regardless."""
SIGNAL_POLL_S = 0.25
"""The longest a waiting main thread sleeps at once. The kernel may hand a SIGTERM to any thread
of the process (zenoh's among them); Python runs the handler only on the main thread, once it
runs bytecode again, so a main thread blocked without a timeout never saw such a signal."""


class RejectionLog:
    """Rejected payloads logged at a bounded rate.

    The first rejection of each (key, reason) is logged at once with its detail; later ones are
    counted and summed up in one line per (key, reason) every ``interval_s``. At most
    ``MAX_PAIRS`` pairs are told apart; keys beyond that are counted under ``*``.
    """

    MAX_PAIRS = 256

    def __init__(self, log: logging.Logger, interval_s: float) -> None:
        self.log = log
        self.interval_s = interval_s
        self._lock = threading.Lock()
        self._seen: set[tuple[str, str]] = set()
        self._pending: dict[tuple[str, str], list] = {}
        self._totals: Counter[str] = Counter()
        self._last_flush = time.monotonic()

    def record(self, key: str, reason: str, detail: str) -> None:
        """Count one rejection; log it now if its (key, reason) is new."""
        with self._lock:
            self._totals[reason] += 1
            pair = (key, reason)
            if pair not in self._seen and len(self._seen) >= self.MAX_PAIRS:
                pair = ("*", reason)
            if pair not in self._seen:
                self._seen.add(pair)
                self.log.warning("rejected key=%s reason=%s detail=%s", key, reason, detail)
                return
            entry = self._pending.setdefault(pair, [0, ""])
            entry[0] += 1
            entry[1] = detail
        self.flush()

    def flush(self, force: bool = False) -> None:
        """Log the summary lines when ``interval_s`` has passed (or now when ``force``)."""
        now = time.monotonic()
        with self._lock:
            if not self._pending or (not force and now - self._last_flush < self.interval_s):
                return
            pending, self._pending = self._pending, {}
            span, self._last_flush = now - self._last_flush, now
        for (key, reason), (count, detail) in sorted(pending.items()):
            self.log.warning(
                "rejected key=%s reason=%s count=%d over_s=%.1f last=%s",
                key, reason, count, span, detail,
            )  # fmt: skip

    def totals(self) -> dict[str, int]:
        """Rejections so far by reason."""
        with self._lock:
            return dict(self._totals)


class Service:
    """One running service instance: session, liveliness, status, counters, signals."""

    def __init__(
        self,
        name: str,
        settings: bus.BusSettings | None = None,
        *,
        instance: str | None = None,
        config: zenoh.Config | None = None,
        limits: Limits = DEFAULT_LIMITS,
    ) -> None:
        settings = settings or bus.BusSettings()
        self.limits = limits
        self.name = keys.validate_name(name, "service name")
        self.namespace = settings.namespace
        self.instance = keys.validate_name(instance or default_instance(), "instance name")
        self.host = socket.gethostname()
        self.started = time.time()
        self._started_monotonic = time.monotonic()
        self._config = config if config is not None else settings.config()
        self.local = bus.is_loopback_only(self._config)
        self._local = threading.local()
        self._thread_counters: list[dict[str, int]] = []
        self._lock = threading.Lock()
        self._declared_keys: dict[str, Any] = {}
        self._declared_keys_most = DECLARED_KEYS_PER_DEVICE * limits.max_devices
        self._details: list[Callable[[], dict[str, Any]]] = []
        self._closers: list[Callable[[], None]] = []
        self._subscribers: list[bus.ChannelSubscriber | bus.SubscriberGroup] = []
        self._signalled = False
        self._declared: list[Any] = []
        self._status_declared = False
        self.stopping = threading.Event()
        self.session: zenoh.Session | None = None
        self.log = logging.getLogger(f"magstep.{self.name}")
        self.rejections = RejectionLog(self.log, limits.rejection_log_interval_s)
        self._periodic: list[Callable[[], None]] = [self.rejections.flush]
        self._ticker: threading.Thread | None = None
        self._log_filter = _ServiceLogFilter(self.name, self.instance)
        self._formatters: dict[logging.Handler, logging.Formatter | None] = {}

    # counters -----------------------------------------------------------------------------
    def count(self, counter: str, amount: int = 1) -> None:
        """Add to a named counter (received, published, rejected, lost_samples, ...).

        Each thread adds to counters of its own (no lock on the per-sample path); ``counters``
        sums them."""
        mine = getattr(self._local, "counters", None)
        if mine is None:
            mine = self._local.counters = {}
            with self._lock:
                self._thread_counters.append(mine)
        mine[counter] = mine.get(counter, 0) + amount

    def counters(self) -> dict[str, int]:
        """The counters summed over the threads that count."""
        with self._lock:
            parts = [dict(part) for part in self._thread_counters]
        total: Counter[str] = Counter()
        for part in parts:
            total.update(part)
        return dict(total)

    def add_details(self, provider: Callable[[], dict[str, Any]]) -> None:
        """Add a provider of extra status fields (current file, active fit, ...)."""
        self._details.append(provider)

    def add_periodic(self, task: Callable[[], None]) -> None:
        """Run ``task`` about once a second while the service runs (expiry, summaries)."""
        self._periodic.append(task)

    def _tick(self) -> None:
        while not self.stopping.wait(PERIODIC_S):
            for task in list(self._periodic):
                try:
                    task()
                except Exception:
                    self.log.exception("periodic_task_failed")

    def add_closer(self, closer: Callable[[], None]) -> None:
        """Run ``closer`` at shutdown, after subscriptions stop and before the session closes."""
        self._closers.append(closer)

    def status(self) -> messages.Status:
        """What the status queryable answers."""
        details: dict[str, Any] = {}
        reasons = self.rejections.totals()
        if reasons:
            details["rejected_by_reason"] = reasons
        declared = len(self.declared_keys)
        if declared:
            details["declared_keys"] = declared
        for provider in self._details:
            try:
                details.update(provider())
            except Exception:
                self.log.exception("status_details_failed")
        return messages.Status(
            service=self.name,
            instance=self.instance,
            host=self.host,
            pid=os.getpid(),
            started=self.started,
            uptime_s=time.monotonic() - self._started_monotonic,
            counters=self.counters(),
            details=details,
        )

    # lifecycle ----------------------------------------------------------------------------
    def settle_heap(self) -> None:
        """Leave what the process made so far (modules, the compiled kernel, caches) out of the
        garbage collector's passes (``gc.freeze``): a full pass over them took 20 to 47 ms, a
        pause of every stream the process serves. Called once the service is set up, and again
        by a service that loads more (navigation, once its kernel is ready)."""
        gc.collect()
        gc.freeze()
        self.log.info("heap_settled frozen_objects=%d", gc.get_freeze_count())

    def start(self, announce: bool = True, status: bool = True) -> Service:
        """Open the session, declare status (and liveliness, unless ``announce`` is False: then
        ``announce()`` declares it once the service has subscribed to what it must see before
        others see it; with ``status`` False too, ``announce()`` declares status first, for a
        service that must answer its own queries as soon as status lists it), install logging
        and signals. The heap is settled before status and liveliness are declared: a service that
        adds its details just after ``start`` has them before any query can be answered, where
        before the collection (tens to hundreds of milliseconds under load) left a window
        answered without them."""
        root = logging.getLogger()
        self._formatters = {handler: handler.formatter for handler in root.handlers}
        for handler in root.handlers:
            handler.addFilter(self._log_filter)
            handler.setFormatter(logging.Formatter(LOG_FORMAT, defaults=LOG_DEFAULTS))
        sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self._on_signal)
            signal.signal(signal.SIGTERM, self._on_signal)
        self.session = bus.open_session(self._config)
        self.settle_heap()
        if status:
            self._declare_status()
        if announce:
            self.announce()
        self._ticker = threading.Thread(target=self._tick, name="periodic", daemon=True)
        self._ticker.start()
        self.log.info("started host=%s pid=%d namespace=%s", self.host, os.getpid(), self.namespace)
        return self

    def _declare_status(self) -> None:
        self._status_declared = True
        self._declared.append(
            self._require_session().declare_queryable(
                keys.status(self.namespace, self.name, self.instance), self._answer_status
            )
        )

    def announce(self) -> None:
        """Declare this instance's liveliness token ``{ns}/alive/{service}/{instance}`` (and its
        status first, when ``start`` left it out)."""
        if not self._status_declared:
            self._declare_status()
        self._declared.append(
            self._require_session()
            .liveliness()
            .declare_token(keys.alive(self.namespace, self.name, self.instance))
        )

    def _on_signal(self, signum: int, _frame: Any) -> None:
        """The first SIGINT/SIGTERM stops the service; later ones return at once: a handler that
        interrupted another one inside Event.set, which holds the event's lock, and called it
        again deadlocked the process (seen with a SIGKILLed `magstep up`'s children)."""
        if self._signalled:
            return
        self._signalled = True
        self.log.info("signal=%s stopping", signal.Signals(signum).name)
        threading.Thread(target=self._exit_if_stuck, name="shutdown-watchdog", daemon=True).start()
        self.stopping.set()

    def _exit_if_stuck(self) -> None:
        """A stop asked by a signal ends the process within SHUTDOWN_GRACE_S, even when a close
        hangs (a put blocked towards a router that is gone)."""
        time.sleep(SHUTDOWN_GRACE_S)
        self.log.error("shutdown_stuck grace_s=%.0f exiting", SHUTDOWN_GRACE_S)
        logging.shutdown()
        os._exit(1)

    def _answer_status(self, query: zenoh.Query) -> None:
        with query:
            query.reply(
                query.key_expr, messages.encode(self.status()), encoding=bus.MESSAGE_ENCODING
            )

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until a stop is asked for (signal or ``stop()``), at most ``timeout_s``; True
        if it was. Wakes every SIGNAL_POLL_S, so that a signal is handled wherever it landed."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            step = SIGNAL_POLL_S
            if deadline is not None:
                step = min(step, deadline - time.monotonic())
                if step <= 0:
                    return self.stopping.is_set()
            if self.stopping.wait(step):
                return True

    def stop(self) -> None:
        """Ask the service to stop; ``wait`` returns."""
        self.stopping.set()

    def close(self) -> None:
        """Stop subscriptions, run closers, undeclare and close the session."""
        self.stopping.set()
        for sub in self._subscribers:
            sub.close()
        for closer in reversed(self._closers):
            try:
                closer()
            except Exception:
                self.log.exception("closer_failed")
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:
                self.log.debug("undeclare_failed", exc_info=True)
        if self.session is not None:
            self.session.close()
            self.session = None
        self.rejections.flush(force=True)
        self.log.info("stopped counters=%s", self.counters())
        for handler in logging.getLogger().handlers:
            handler.removeFilter(self._log_filter)
            if handler in self._formatters:
                handler.setFormatter(self._formatters[handler])

    def __enter__(self) -> Service:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run_forever(self) -> int:
        """Start, wait for a stop signal, close; the exit status."""
        with self:
            self.wait()
        return 0

    # bus --------------------------------------------------------------------------------
    def _require_session(self) -> zenoh.Session:
        if self.session is None:
            raise RuntimeError("service not started")
        return self.session

    def subscribe(
        self,
        key_expr: str,
        handler: Callable[[str, Any], None],
        kind: str | None = None,
        capacity: int = 4096,
        admit: Callable[[str], None] | None = None,
        flush: Callable[[], None] | None = None,
        remote_only: bool = False,
    ) -> bus.ChannelSubscriber:
        """Subscribe; ``handler(key, message)`` gets decoded messages of ``kind`` (a message KIND,
        ``"any"`` for every type, None for the raw bytes).

        A payload larger than ``limits`` allow (checked before decoding), one that fails to
        decode, a block that breaks a limit (common.limits.check_message), or a handler that
        raises PayloadError or ValueError is counted as ``rejected`` (and by reason in the
        status details) and logged at a bounded rate; the subscription carries on. ``admit(key)``
        may refuse a sample by its key alone, before its payload is even decoded. ``flush()``
        runs after each batch of samples the subscription's thread took off its channel at once
        (see bus.ChannelSubscriber), for handlers that defer work to do it once per batch.
        With ``remote_only`` what this service's own session puts is not delivered.
        """

        on_sample, on_error = self._sample_handlers(handler, kind, admit, "*" in key_expr)
        sub = bus.ChannelSubscriber(
            self._require_session(),
            key_expr,
            on_sample,
            capacity=capacity,
            on_error=on_error,
            flush=flush,
            remote_only=remote_only,
        )
        self._subscribers.append(sub)
        return sub

    def subscriber_group(
        self,
        flush: Callable[[], None] | None = None,
        prepare: Callable[[], None] | None = None,
        name: str = "sub-group",
        min_round_s: float = 0.0,
    ) -> bus.SubscriberGroup:
        """A bus.SubscriberGroup on this session, closed with the service; its keys are added
        with ``follow``."""
        group = bus.SubscriberGroup(
            self._require_session(), flush, prepare, name, min_round_s=min_round_s
        )
        self._subscribers.append(group)
        return group

    def follow(
        self,
        group: bus.SubscriberGroup,
        key_expr: str,
        handler: Callable[[str, Any], None],
        kind: str | None = None,
        capacity: int = 4096,
        newest: bool = False,
        batched: bool = False,
    ) -> bool:
        """Subscribe to ``key_expr`` in ``group``, with the checks and counts of ``subscribe``;
        ``newest`` keeps only the newest ``capacity`` samples (a RingChannel, never holding a
        publisher back) rather than a FifoChannel. A ``batched`` handler takes
        ``(key_expr, payloads)``: the round's payloads of the key, as bytes, oldest first, each
        within its kind's size limit (``_batch_handlers``); ``kind`` then only names that
        limit. False when it is already followed."""
        if key_expr in group.keys:
            return False
        if batched:
            on_sample, on_error = self._batch_handlers(key_expr, handler, kind)
        else:
            on_sample, on_error = self._sample_handlers(handler, kind, None)
        channel = (
            zenoh.handlers.RingChannel(capacity) if newest else zenoh.handlers.FifoChannel(capacity)
        )
        return group.add(key_expr, on_sample, channel, on_error, batched=batched)

    def _batch_handlers(
        self, key: str, handler: Callable[[str, list[bytes]], None], kind: str | None
    ) -> tuple[Callable[[list[zenoh.Sample]], None], Callable[[zenoh.Sample, BaseException], None]]:
        """The wrapper of a batched member of a SubscriberGroup on the exact ``key``: the
        samples' payloads counted as received, those larger than ``kind`` may be rejected
        (check_size), the rest handed to ``handler`` in one call; and its error handler."""
        expected = None if kind in (None, "any") else kind
        limits = self.limits
        largest = limits.payload_limit(expected)

        def on_samples(samples: list[zenoh.Sample]) -> None:
            payloads = [sample.payload.to_bytes() for sample in samples]
            self.count("received", len(payloads))
            if any(len(payload) > largest for payload in payloads):
                kept = []
                for payload in payloads:
                    try:
                        check_size(expected, len(payload), limits)
                    except LimitExceeded as exc:
                        self.reject(key, exc)
                    else:
                        kept.append(payload)
                payloads = kept
            if payloads:
                handler(key, payloads)

        def on_error(sample: zenoh.Sample, exc: BaseException) -> None:
            self.reject(key, exc)

        return on_samples, on_error

    def _sample_handlers(
        self,
        handler: Callable[[str, Any], None],
        kind: str | None,
        admit: Callable[[str], None] | None,
        wildcard: bool = False,
    ) -> tuple[Callable[[zenoh.Sample], None], Callable[[zenoh.Sample, BaseException], None]]:
        """The per-sample wrapper of a subscription (limits, decoding, counting) and its error
        handler (rejections counted and logged at a bounded rate). For a ``wildcard``
        subscription, each new key of a sample the handler took is declared on the session
        (``declare_key``), so a refused sample's key takes none of the bound."""
        expected = None if kind in (None, "any") else kind
        limits = self.limits
        declared, most = self._declared_keys, self._declared_keys_most

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            raw = bus.sample_bytes(sample)
            self.count("received")
            if admit is not None:
                admit(key)
            check_size(expected, len(raw), limits)
            if kind is None:
                message: Any = raw
            else:
                message = messages.decode(raw, expected)
                check_message(message, limits)
            handler(key, message)
            if wildcard and key not in declared and len(declared) < most:
                self.declare_key(key)

        def on_error(sample: zenoh.Sample, exc: BaseException) -> None:
            self.reject(str(sample.key_expr), exc)

        return on_sample, on_error

    def declare_key(self, key: str) -> None:
        """Declare ``key`` on the session (``Session.declare_keyexpr``), at most
        DECLARED_KEYS_PER_DEVICE per ``limits.max_devices`` device: zenoh then routes the
        samples that come on it to this session's subscribers once, instead of matching each
        sample's key against every wildcard subscription (in calibration's receive threads
        that matching took about half their time for mag/raw)."""
        with self._lock:
            if key in self._declared_keys or self.session is None:
                return
            if len(self._declared_keys) >= self._declared_keys_most:
                return
            try:
                self._declared_keys[key] = self.session.declare_keyexpr(key)
            except zenoh.ZError as exc:
                self._declared_keys[key] = None
                self.log.debug("declare_keyexpr failed key=%s error=%s", key, exc)

    @property
    def declared_keys(self) -> set[str]:
        """The keys declared by ``declare_key``."""
        with self._lock:
            return {key for key, declared in self._declared_keys.items() if declared is not None}

    def blocks_of(
        self, arrived: list[tuple[str, bytes]], kind: str
    ) -> list[tuple[str, messages.Message]]:
        """Payloads (key, payload) taken off the bus in one batch as blocks per key
        (common.bulk_decode.decode_blocks), the refused ones rejected on their keys."""
        if not arrived:
            return []
        blocks, refused = bulk_decode.decode_blocks(arrived, kind, self.limits)
        for key, exc in refused:
            self.reject(key, exc)
        return blocks

    def reject(self, key: str, exc: BaseException, payloads: int = 1) -> None:
        """Count ``payloads`` refused on ``key``: a PayloadError or ValueError by its reason,
        logged at a bounded rate; anything else as a handler failure, logged with its trace."""
        self.count("rejected", payloads)
        if isinstance(exc, (messages.PayloadError, ValueError)):
            self.rejections.record(key, getattr(exc, "reason", "malformed"), str(exc))
        else:
            self.log.error("handler_failed key=%s error=%r", key, exc, exc_info=exc)

    def unsubscribe(self, subscriber: bus.ChannelSubscriber | bus.SubscriberGroup) -> None:
        """Close a subscription made by ``subscribe`` (what its thread holds is handled first)."""
        if subscriber in self._subscribers:
            self._subscribers.remove(subscriber)
        subscriber.close()

    def publisher(self, key: str, ring_samples: int = backfill.DEFAULT_RING_SAMPLES) -> Publisher:
        """A counting publisher of messages on ``key``: congestion control by key and reach (BLOCK
        only when every subscriber is local); a counted stream also keeps its last
        ``ring_samples`` samples behind the backfill queryable ``{key}/backfill``, and an imu
        stream declares its presence token (bus.declare_presence) for as long as it lasts."""
        session = self._require_session()
        zenoh_publisher = bus.declare_publisher(session, key, self.local)
        ring = backfill.CounterRing(ring_samples) if backfill.is_recoverable(key) else None
        pub = Publisher(self, zenoh_publisher, key, ring)
        pub.entities = [zenoh_publisher, zenoh_publisher.declare_matching_listener(pub.on_matching)]
        presence = bus.declare_presence(session, key)
        if presence is not None:
            pub.entities.append(presence)
        self._declared.extend(pub.entities)
        if ring is not None:
            pub.entities.append(self.queryable(backfill.backfill_key(key), pub.answer_backfill))
        return pub

    def put(self, key: str, message: messages.Message) -> None:
        """One message on ``key`` without a declared publisher (rare records such as a newly
        activated fit), with the congestion control and priority its key calls for."""
        self._require_session().put(
            key,
            messages.encode(message),
            encoding=bus.MESSAGE_ENCODING,
            congestion_control=bus.congestion_for(key, self.local),
            priority=bus.priority_for(key),
        )
        self.count("published")

    def drop_publisher(self, publisher: Publisher) -> None:
        """Undeclare a publisher made by ``publisher`` (a device that went away), with its
        matching listener and backfill queryable."""
        for entity in reversed(publisher.entities):
            try:
                self._declared.remove(entity)
            except ValueError:
                continue
            try:
                entity.undeclare()
            except Exception:
                self.log.debug("undeclare_failed key=%s", publisher.key, exc_info=True)
        publisher.entities = []

    def queryable(self, key_expr: str, handler: Callable[[zenoh.Query], None]) -> zenoh.Queryable:
        """Declare a queryable; a handler error is answered as a reply error, never fatal."""

        def guarded(query: zenoh.Query) -> None:
            with query:
                try:
                    handler(query)
                except Exception as exc:
                    self.count("query_errors")
                    self.log.warning("query_failed selector=%s reason=%s", query.selector, exc)
                    query.reply_err(str(exc).encode())

        queryable = self._require_session().declare_queryable(key_expr, guarded)
        self._declared.append(queryable)
        return queryable


class Publisher:
    """Publishes messages on one key, counting them in the service's ``published`` counter.

    Puts while no subscriber matches are counted as ``unmatched`` and logged when that starts and
    ends. (A put that a router's access control drops is not reported back to the publisher.)
    """

    def __init__(
        self,
        service: Service,
        zenoh_publisher: zenoh.Publisher,
        key: str,
        ring: backfill.CounterRing | None = None,
    ) -> None:
        self.service = service
        self.zenoh_publisher = zenoh_publisher
        self.key = key
        self.ring = ring
        self.matching = zenoh_publisher.matching_status.matching
        self._unmatched_run = 0
        self.entities: list[Any] = [zenoh_publisher]

    def on_matching(self, status: zenoh.MatchingStatus) -> None:
        """Matching listener: remember whether anyone subscribes."""
        self.matching = status.matching
        self.service.log.info("matching key=%s subscribers=%s", self.key, status.matching)

    def put(self, message: messages.Message | bytes, counter: int | None = None) -> None:
        """Encode (unless bytes), publish, then keep in the ring (counted streams: the
        message's counters, or for the payload of one sample its ``counter``). In that order a
        backfill reply holds only payloads already put live, so a subscriber that asks after
        subscribing has each live payload on its way before the reply that repeats it."""
        payload = message if isinstance(message, bytes) else messages.encode(message)
        self.zenoh_publisher.put(payload)
        if self.ring is not None:
            if counter is not None:
                self.ring.add_span(counter, counter, 1, payload)
            elif not isinstance(message, bytes):
                counters = getattr(message, "counter", None)
                if counters is not None:
                    self.ring.add(counters, payload)
        self.service.count("published")
        if self.matching:
            if self._unmatched_run:
                self.service.log.info(
                    "subscriber_back key=%s unmatched=%d", self.key, self._unmatched_run
                )
                self._unmatched_run = 0
            return
        self.service.count("unmatched")
        if not self._unmatched_run:
            self.service.log.warning(
                "no_subscriber key=%s (puts are counted as unmatched until one subscribes)",
                self.key,
            )
        self._unmatched_run += 1

    def answer_backfill(self, query: zenoh.Query) -> None:
        """Reply with every stored payload whose counters meet the query's ``from``..``to`` (an
        error reply for a bad range: bus.reply_backfill)."""
        assert self.ring is not None
        self.service.count("backfill_replies", bus.reply_backfill(query, self.ring.between))

"""`magstep status`: who is up on the bus, on which host, with their counters, and who was up and
is gone.

The router keeps a PresenceWatch: a liveliness subscriber that remembers every service it saw and,
when a token goes (the service stopped, or its host's link is down for longer than the lease), when
it went. The router's status carries that list (``details.gone``), so `magstep status` from any
host it reaches lists each service as ``up``, ``not-answering`` (token seen, no status reply) or
``unreachable`` (gone since N s, with the host it was on)."""

from __future__ import annotations

import argparse
import io
import json
import logging
import math
import sys
import threading
import time
from typing import Any

import zenoh

from common import bus, keys, messages
from common.strict_json import json_ready
from services.arguments import add_bus_arguments, bus_settings

SERVICE_FIGURES: dict[str, tuple[str, ...]] = {
    "acquisition": ("samples", "lost_samples", "disconnects"),
    "calibration": ("corrected_samples", "raw_without_fit", "fits_stored", "fits_refused"),
    "navigation": ("imu_samples", "poses", "filter_restarts"),
    "recorder": ("written", "lost_samples", "recorder_lost"),
    "up": ("restarts",),
    "router": (),
}
"""The few counters `magstep status` shows for each service (every one is in --json)."""
DEFAULT_FIGURES = ("received", "published")
ALWAYS_IF_NONZERO = ("rejected", "lost_samples", "unmatched")
"""Counters shown for any service whenever they are not zero: something went wrong there."""
GONE_KEPT_S = 24 * 3600.0
UPTIME_SHOWN_S = 100 * 365.25 * 86400.0
"""Uptimes from 0 up to this are shown; others (a clock gone wrong, a hostile status) as n/a."""
HOST_QUERY_TIMEOUT_S = 2.0
RECONCILE_S = 2.0
RECONCILE_MISSES = 2
EACH_REPLY = zenoh.ConsolidationMode.NONE
NEVER_BLOCK = zenoh.CongestionControl.DROP

log = logging.getLogger("magstep.status")


class PresenceWatch:
    """Every service whose liveliness token a session saw, and when the gone ones went.

    ``gone()`` lists ``{service, instance, host, gone_s}`` for tokens that were withdrawn less than
    GONE_KEPT_S ago and did not come back; a service that stopped on purpose is listed too (its
    token went the same way). The host is what the service's status answered when it appeared.
    """

    def __init__(self, session: zenoh.Session, namespace: str) -> None:
        self.session = session
        self.namespace = namespace
        self._lock = threading.Lock()
        self._hosts: dict[tuple[str, str], str | None] = {}
        self._gone: dict[tuple[str, str], float] = {}
        self._subscriber = session.liveliness().declare_subscriber(
            keys.all_alive(namespace), zenoh.handlers.FifoChannel(1024), history=True
        )
        self._closed = threading.Event()
        self._absent: dict[tuple[str, str], int] = {}
        self._thread = threading.Thread(target=self._drain, name="presence", daemon=True)
        self._thread.start()
        self._reconciler = threading.Thread(
            target=self._reconcile, name="presence-check", daemon=True
        )
        self._reconciler.start()

    def _drain(self) -> None:
        while True:
            try:
                sample = self._subscriber.handler.recv()
            except Exception:  # closed when the subscriber is undeclared
                break
            parsed = keys.parse_alive_key(self.namespace, str(sample.key_expr))
            if parsed is None:
                continue
            if sample.kind == zenoh.SampleKind.DELETE:
                self._went(parsed)
            else:
                self._came(parsed)

    def _came(self, who: tuple[str, str]) -> None:
        with self._lock:
            self._gone.pop(who, None)
            self._absent.pop(who, None)
            known = who in self._hosts
            self._hosts.setdefault(who, None)
        log.info("service_seen service=%s instance=%s", *who)
        if not known:
            threading.Thread(target=self._learn_host, args=(who,), daemon=True).start()

    def _went(self, who: tuple[str, str]) -> None:
        with self._lock:
            if who in self._gone:
                return
            self._gone[who] = time.time()
        log.warning("service_gone service=%s instance=%s", *who)

    def _reconcile(self) -> None:
        """Every RECONCILE_S, the live tokens as a liveliness query lists them: one never seen
        is taken as come, one seen and missing from RECONCILE_MISSES answers in a row as gone
        (a token declared while the subscriber was being set up can miss it)."""
        while not self._closed.wait(RECONCILE_S):
            try:
                replies = self.session.liveliness().get(
                    keys.all_alive(self.namespace), timeout=RECONCILE_S / 2
                )
                live = {
                    parsed
                    for reply in replies
                    if reply.ok is not None
                    and (parsed := keys.parse_alive_key(self.namespace, str(reply.ok.key_expr)))
                }
            except Exception:  # the session closing
                log.debug("presence_query_failed", exc_info=True)
                continue
            with self._lock:
                unseen = [w for w in live if w not in self._hosts or w in self._gone]
                missing = [w for w in self._hosts if w not in live and w not in self._gone]
                for who in list(self._absent):
                    if who in live:
                        del self._absent[who]
                for who in missing:
                    self._absent[who] = self._absent.get(who, 0) + 1
                went = [w for w in missing if self._absent[w] >= RECONCILE_MISSES]
            for who in unseen:
                self._came(who)
            for who in went:
                self._went(who)

    def _learn_host(self, who: tuple[str, str]) -> None:
        entry = {"uptime_s": None}
        try:
            replies = _ask_status(self.session, self.namespace, who, HOST_QUERY_TIMEOUT_S)
            _read_status(replies, {who: entry})
        except Exception:
            log.debug("host_query_failed service=%s instance=%s", *who, exc_info=True)
        with self._lock:
            self._hosts[who] = entry.get("host")

    def gone(self) -> list[dict[str, Any]]:
        """The services that went in the last GONE_KEPT_S, newest first."""
        now = time.time()
        with self._lock:
            for who in [w for w, t in self._gone.items() if now - t > GONE_KEPT_S]:
                del self._gone[who]
            items = sorted(self._gone.items(), key=lambda item: -item[1])
            return [
                {"service": s, "instance": i, "host": self._hosts.get((s, i)), "gone_s": now - t}
                for (s, i), t in items
            ]

    def close(self) -> None:
        """Undeclare the liveliness subscriber and stop the periodic check."""
        self._closed.set()
        try:
            self._subscriber.undeclare()
        except Exception:
            log.debug("presence_undeclare_failed", exc_info=True)
        self._thread.join(1.0)


def watch_presence(service: Any) -> PresenceWatch:
    """A PresenceWatch on a started runtime Service, its list in the service's status details:
    made before the service declares its status (``Service.start(status=False)``, then
    ``announce``), so that no answer lacks it."""
    watch = PresenceWatch(service.session, service.namespace)
    service.add_details(lambda: {"gone": watch.gone()})
    service.add_closer(watch.close)
    return watch


def _read_status(replies: Any, entries: dict[tuple[str, str], dict[str, Any]]) -> None:
    for reply in replies:
        if reply.ok is None:
            continue
        try:
            status = messages.decode(bus.sample_bytes(reply.ok), "status")
        except messages.PayloadError:
            continue
        entry = entries.get((status.service, status.instance))
        if entry is not None:
            entry.update(
                state="up",
                host=status.host,
                pid=status.pid,
                uptime_s=status.uptime_s,
                counters=status.counters,
                details=status.details,
            )


def _ask_status(
    session: zenoh.Session, namespace: str, who: tuple[str, str], timeout_s: float
) -> Any:
    """The replies of one service's status queryable, as they come."""
    return session.get(
        keys.status(namespace, *who),
        timeout=timeout_s,
        consolidation=EACH_REPLY,
        congestion_control=NEVER_BLOCK,
    )


def collect_status(session: zenoh.Session, namespace: str, timeout_s: float = 0.8) -> list[dict]:
    """Live services (liveliness tokens) joined with what their status queryables answer, then
    those the routers' presence watches name as gone.

    Each service is asked by its own key, all at once; one that has not answered (its queryable
    not yet known to this fresh session) is asked again until the timeout.
    """
    deadline = time.monotonic() + timeout_s
    alive: dict[tuple[str, str], dict[str, Any]] = {}
    for reply in session.liveliness().get(keys.all_alive(namespace), timeout=timeout_s):
        if reply.ok is None:
            continue
        parsed = keys.parse_alive_key(namespace, str(reply.ok.key_expr))
        if parsed:
            alive[parsed] = {
                "service": parsed[0],
                "instance": parsed[1],
                "host": None,
                "uptime_s": None,
                "counters": {},
                "details": {},
                "state": "not-answering",
            }
    # Each service is asked by its own key, all at once, so one behind a lost link holds back no
    # other answer; DROP: the router never waits on a lost link's queue to forward a query.
    pending = [_ask_status(session, namespace, who, timeout_s) for who in alive]
    for replies in pending:
        _read_status(replies, alive)
    while time.monotonic() < deadline:
        missing = [k for k, e in alive.items() if e["uptime_s"] is None]
        if not missing:
            break
        time.sleep(0.05)
        for service, instance in missing:
            remaining = max(0.05, deadline - time.monotonic())
            _read_status(_ask_status(session, namespace, (service, instance), remaining), alive)
    return sorted(alive.values(), key=lambda e: (e["service"], e["instance"])) + _unreachable(alive)


def _unreachable(alive: dict[tuple[str, str], dict[str, Any]]) -> list[dict[str, Any]]:
    """The entries the routers' presence watches name as gone and that are not up now."""
    found: dict[tuple[str, str], dict[str, Any]] = {}
    for entry in alive.values():
        if entry["service"] != "router":
            continue
        listed = entry["details"].get("gone")
        for gone in listed if isinstance(listed, list) else ():
            if not isinstance(gone, dict):
                continue
            who = (str(gone.get("service")), str(gone.get("instance")))
            if who in alive:
                continue
            found[who] = {
                "service": who[0],
                "instance": who[1],
                "host": gone.get("host"),
                "uptime_s": None,
                "counters": {},
                "details": {"gone_s": gone.get("gone_s")},
                "state": "unreachable",
            }
    return sorted(found.values(), key=lambda e: (e["service"], e["instance"]))


def figures(entry: dict) -> str:
    """The few figures that matter for one service, as ``name=value`` words."""
    counters, details = entry["counters"], entry["details"]
    names = list(SERVICE_FIGURES.get(entry["service"], DEFAULT_FIGURES))
    names += [n for n in ALWAYS_IF_NONZERO if counters.get(n) and n not in names]
    words = [f"{name}={counters.get(name, 0)}" for name in names]
    devices = details.get("devices")
    if isinstance(devices, dict):
        words.insert(0, f"devices={len(devices)}")
    sessions = _names(details.get("sessions"))
    if sessions:
        words.append(f"sessions={sessions}")
    stale = _names(details.get("calibration_stale"))
    if stale:
        words.append(f"CALIBRATION-STALE={stale}")
    if details.get("ready") is False:
        words.append("starting")
    return " ".join(words)


def _names(listed: Any) -> str:
    """Comma-joined names of a details list (or the keys of a map); anything else none."""
    if not isinstance(listed, (list, dict)):
        return ""
    return ",".join(str(name) for name in listed)


def _uptime(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    if not 0 <= seconds < UPTIME_SHOWN_S:
        return "n/a"
    minutes, secs = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{secs:02d}s"


def format_table(entries: list[dict]) -> str:
    """One row per service: service, instance, host, state, uptime and its own few figures;
    then one line per alert a service lists in its status details (e.g. `calibration stale`)."""
    rows = [["SERVICE", "INSTANCE", "HOST", "STATE", "UPTIME", "FIGURES"]]
    for e in entries:
        state = e["state"]
        gone_s = e["details"].get("gone_s")
        if state == "unreachable" and isinstance(gone_s, (int, float)) and math.isfinite(gone_s):
            state = f"unreachable {gone_s:.0f}s"
        shown = figures(e) if e["uptime_s"] is not None else "-"
        rows.append([e["service"], e["instance"], e["host"] or "?", state, _uptime(e["uptime_s"]),
                     shown])  # fmt: skip
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = [
        "  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip()
        for row in rows
    ]
    if not entries:
        lines.append("(no magstep service is up in this namespace)")
    for e in entries:
        alerts = (e.get("details") or {}).get("alerts")
        for alert in alerts if isinstance(alerts, list) else ():
            lines.append(f"ALERT {e['service']}/{e['instance']}: {alert}")
    return "\n".join(lines)


def run_status(args: argparse.Namespace) -> int:
    if isinstance(sys.stdout, io.TextIOWrapper):
        sys.stdout.reconfigure(errors="backslashreplace")
    conf = bus_settings(args).config(default_mode="client")
    try:
        with bus.open_session(conf) as session:
            entries = collect_status(session, args.namespace, args.timeout)
    except bus.BusUnavailable as exc:
        print(f"magstep status: cannot reach the bus: {exc}", file=sys.stderr)
        return 1
    gone = [e for e in entries if e["state"] == "unreachable"]
    if gone:
        names = ", ".join(f"{e['service']}/{e['instance']}@{e['host'] or '?'}" for e in gone)
        print(f"magstep status: unreachable: {names}", file=sys.stderr)
    if args.json:
        listed = entries if args.gone else [e for e in entries if e["state"] != "unreachable"]
        print(json.dumps(json_ready(listed), allow_nan=False))
    else:
        print(format_table(entries))
    return 0


def register(commands: argparse._SubParsersAction, reports: argparse._SubParsersAction) -> None:
    """`magstep status`."""
    p = commands.add_parser("status", help="list live services and their counters")
    add_bus_arguments(p)
    p.add_argument("--json", action="store_true", help="print JSON for scripts")
    p.add_argument(
        "--gone",
        action="store_true",
        help="with --json, also list the services the router saw go (state unreachable); the "
        "table always shows them, stderr always names them",
    )
    p.add_argument("--timeout", type=float, default=0.8, help="seconds to wait for answers")
    p.set_defaults(func=run_status)

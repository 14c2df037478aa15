"""Who is on the bus, from liveliness tokens: the live instances of one service
(``{ns}/alive/{service}/*``) and the devices whose imu stream has a source
(``{ns}/dev/*/imu``, bus.declare_presence).

Each watch asks who is there when it starts (a liveliness query, so the set is known before
samples are routed), then follows comings and goings with a liveliness subscriber. A token goes
when its process's connection closes, or after zenoh's lease when its host vanishes.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import zenoh

from common import keys

log = logging.getLogger("magstep.membership")

QUERY_TIMEOUT_S = 1.0
LOGGED_NAMES = 8
"""A change is logged with the count and at most this many of the names that came or went."""


class LiveTokens:
    """The names of the tokens on ``pattern`` alive on the bus (``name_of`` maps a token's key
    to its name, None for a key to ignore), ``always`` among them and at most ``most`` others;
    ``on_change`` is called with the new set after each change (from a zenoh thread, or from
    ``start``)."""

    def __init__(
        self,
        session: zenoh.Session,
        pattern: str,
        name_of: Callable[[str], str | None],
        on_change: Callable[[set[str]], None],
        *,
        always: frozenset[str] = frozenset(),
        most: int | None = None,
        what: str = "tokens",
    ) -> None:
        self.session = session
        self.pattern = pattern
        self.name_of = name_of
        self.on_change = on_change
        self.always = always
        self.most = most
        self.what = what
        self.ignored = 0
        self._lock = threading.Lock()
        self._names = set(always)
        self._subscriber: zenoh.Subscriber | None = None

    @property
    def names(self) -> set[str]:
        with self._lock:
            return set(self._names)

    def start(self) -> None:
        """Ask who is alive now, then follow the tokens."""
        found = set(self.always)
        for reply in self.session.liveliness().get(self.pattern, timeout=QUERY_TIMEOUT_S):
            if reply.ok is not None:
                name = self.name_of(str(reply.ok.key_expr))
                if name is not None and self._room(found, name):
                    found.add(name)
        self._set(found)
        self._subscriber = self.session.liveliness().declare_subscriber(
            self.pattern, self._on_token, history=True
        )

    def _room(self, names: set[str], name: str) -> bool:
        if self.most is None or name in names or len(names - self.always) < self.most:
            return True
        self.ignored += 1
        if self.ignored == 1:
            log.warning("too_many %s most=%d ignored=%s", self.what, self.most, name)
        return False

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = self.name_of(str(sample.key_expr))
        if name is None or name in self.always:
            return
        names = self.names
        if sample.kind == zenoh.SampleKind.DELETE:
            names.discard(name)
        elif self._room(names, name):
            names.add(name)
        self._set(names)

    def _set(self, names: set[str]) -> None:
        with self._lock:
            if names == self._names:
                return
            came, went = names - self._names, self._names - names
            self._names = set(names)
        log.info(
            "%s live=%d came=%s went=%s",
            self.what,
            len(names),
            ",".join(sorted(came)[:LOGGED_NAMES]) + ("..." if len(came) > LOGGED_NAMES else ""),
            ",".join(sorted(went)[:LOGGED_NAMES]) + ("..." if len(went) > LOGGED_NAMES else ""),
        )
        self.on_change(set(names))

    def close(self) -> None:
        """Stop following the tokens."""
        if self._subscriber is not None:
            try:
                self._subscriber.undeclare()
            except Exception:
                log.debug("membership_undeclare_failed", exc_info=True)
            self._subscriber = None


class LiveInstances(LiveTokens):
    """The instances of ``service`` alive on the bus, this one (``own``) always among them."""

    def __init__(
        self,
        session: zenoh.Session,
        namespace: str,
        service: str,
        own: str,
        on_change: Callable[[set[str]], None],
    ) -> None:
        def instance_of(key: str) -> str | None:
            parsed = keys.parse_alive_key(namespace, key)
            return parsed[1] if parsed is not None and parsed[0] == service else None

        super().__init__(
            session,
            f"{namespace}/alive/{service}/*",
            instance_of,
            on_change,
            always=frozenset({own}),
            what=f"instances service={service}",
        )
        self.service = service
        self.own = own

    @property
    def instances(self) -> set[str]:
        return self.names


class PresentDevices(LiveTokens):
    """The devices whose imu stream has a source on the bus (its presence token), at most
    ``most`` of them (the service's ``limits.max_devices``; beyond, a device is ignored and
    counted in ``ignored``)."""

    def __init__(
        self,
        session: zenoh.Session,
        namespace: str,
        on_change: Callable[[set[str]], None],
        most: int,
    ) -> None:
        def device_of(key: str) -> str | None:
            parsed = keys.parse_device_key(namespace, key)
            return parsed[0] if parsed is not None and parsed[1] == "imu" else None

        super().__init__(
            session,
            keys.all_devices(namespace, "imu"),
            device_of,
            on_change,
            most=most,
            what="devices",
        )

"""Per-device state of a service, bounded in count and forgotten when idle."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

from common.limits import LimitExceeded

State = TypeVar("State")


class DeviceTable(Generic[State]):
    """Devices by name, at most ``max_devices``; a device idle for ``idle_s`` (host clock) is
    dropped by ``expire``. A new device beyond the bound raises LimitExceeded ("too_many_devices"),
    so its payloads are rejected and counted like any other refusal."""

    def __init__(self, max_devices: int, idle_s: float) -> None:
        self.max_devices = max_devices
        self.idle_s = idle_s
        self._states: dict[str, State] = {}
        self._seen: dict[str, float] = {}
        self._lock = threading.Lock()
        self.expired = 0
        self.refused = 0

    def get(self, name: str, make: Callable[[], State]) -> tuple[State, bool]:
        """The state of ``name`` (made with ``make`` if new) and whether it is new."""
        now = time.monotonic()
        with self._lock:
            state = self._states.get(name)
            if state is not None:
                self._seen[name] = now
                return state, False
            if len(self._states) >= self.max_devices:
                self.refused += 1
                raise LimitExceeded(
                    "too_many_devices", f"{name}: already {self.max_devices} devices"
                )
            state = self._states[name] = make()
            self._seen[name] = now
            return state, True

    def admit(self, name: str) -> None:
        """LimitExceeded when ``name`` is new and the table is full: the cheap check made on a
        payload's key before it is decoded."""
        if name not in self._states and len(self._states) >= self.max_devices:
            with self._lock:
                self.refused += 1
            raise LimitExceeded("too_many_devices", f"{name}: already {self.max_devices} devices")

    def find(self, name: str) -> State | None:
        """The state of ``name`` (marked as heard from now), None when it has none."""
        state = self._states.get(name)
        if state is not None:
            self._seen[name] = time.monotonic()
        return state

    def heard(self, names: list[str]) -> None:
        """Mark the devices ``names`` that have a state as heard from now (``find`` for many)."""
        now = time.monotonic()
        states, seen = self._states, self._seen
        for name in names:
            if name in states:
                seen[name] = now

    def pop(self, name: str) -> State | None:
        """Forget ``name`` now; its state, or None."""
        with self._lock:
            self._seen.pop(name, None)
            return self._states.pop(name, None)

    def expire(self) -> list[tuple[str, State]]:
        """Forget the devices idle for longer than ``idle_s``; returns them."""
        cutoff = time.monotonic() - self.idle_s
        with self._lock:
            gone = [name for name, seen in self._seen.items() if seen < cutoff]
            out = [(name, self._states.pop(name)) for name in gone]
            for name in gone:
                del self._seen[name]
            self.expired += len(out)
        return out

    def items(self) -> list[tuple[str, State]]:
        """A snapshot of (name, state)."""
        with self._lock:
            return list(self._states.items())

    def __len__(self) -> int:
        return len(self._states)

    def __contains__(self, name: str) -> bool:
        return name in self._states
